//! A software point renderer for before/after figures: a perspective camera looking at the
//! cloud's bounding sphere, z-buffered round splats with depth shading, scalar colour maps
//! with a labelled colour bar, PNG output. No GPU, no windowing; deterministic output
//! (same inputs → same bytes, whatever the thread count).
//!
//! Frames: points are in the cloud's own frame and units. The camera orbits the bounding
//! sphere (bounding-box centre, max distance) of the cloud — or of [`RenderOptions::frame`],
//! so several clouds (noisy / GT / denoised) can share one camera. Azimuth turns about the
//! up axis ([`UpAxis`]), elevation lifts towards it; distance is in bounding-sphere radii.

pub mod colormap;
pub mod figure;
pub mod font;
pub mod image;
pub mod plot;

pub use image::{Image, Rgb};

use crate::error::{Error, Result};
use crate::geometry::{KnnIndex, Normalization, Point3, PointCloud};
use rayon::prelude::*;
use std::str::FromStr;

/// The world axis that points up on screen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum UpAxis {
    /// +y up (mesh / object convention: "front" looks along −z).
    Y,
    /// +z up (LiDAR / map convention: "front" looks along +y).
    #[default]
    Z,
}

impl FromStr for UpAxis {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "y" | "Y" => Ok(UpAxis::Y),
            "z" | "Z" => Ok(UpAxis::Z),
            _ => Err(Error::invalid("up axis", format!("{s:?} (use y or z)"))),
        }
    }
}

/// Camera placement around the bounding sphere.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    /// Degrees about the up axis; 0 = looking from the front.
    pub azimuth_deg: f64,
    /// Degrees above the horizon; 90 = looking straight down.
    pub elevation_deg: f64,
    /// Eye distance from the sphere centre in bounding-sphere radii; `None` = just far
    /// enough for the sphere to fill the view (1.05 radii of margin at the field of view).
    pub distance: Option<f64>,
}

impl View {
    pub const FRONT: View = View {
        azimuth_deg: 0.0,
        elevation_deg: 0.0,
        distance: None,
    };
    pub const TOP: View = View {
        azimuth_deg: 0.0,
        elevation_deg: 90.0,
        distance: None,
    };
    /// Azimuth 45°, elevation 35.26° (the cube-diagonal view).
    pub const ISO: View = View {
        azimuth_deg: 45.0,
        elevation_deg: 35.264_389_682_754_654,
        distance: None,
    };
}

impl Default for View {
    fn default() -> Self {
        View::ISO
    }
}

impl FromStr for View {
    type Err = Error;
    /// `front`, `top`, `iso`, or `az,el[,dist]` (degrees, degrees, bounding radii > 1).
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "front" => return Ok(View::FRONT),
            "top" => return Ok(View::TOP),
            "iso" => return Ok(View::ISO),
            _ => {}
        }
        let bad = || {
            Error::invalid(
                "view",
                format!("{s:?} (use front, top, iso or az,el[,dist] in degrees and radii)"),
            )
        };
        let parts: Vec<f64> = s
            .split(',')
            .map(|p| p.trim().parse::<f64>().map_err(|_| bad()))
            .collect::<Result<_>>()?;
        if !(2..=3).contains(&parts.len()) || parts.iter().any(|v| !v.is_finite()) {
            return Err(bad());
        }
        let distance = parts.get(2).copied();
        if distance.is_some_and(|d| d <= 1.0) {
            return Err(Error::invalid(
                "view",
                format!(
                    "{s:?}: distance must exceed 1 bounding radius (the camera would be inside)"
                ),
            ));
        }
        Ok(View {
            azimuth_deg: parts[0],
            elevation_deg: parts[1].clamp(-90.0, 90.0),
            distance,
        })
    }
}

/// What the point colour encodes.
#[derive(Clone, Debug, PartialEq, Default)]
pub enum ColorBy {
    /// One colour, depth shading only.
    #[default]
    None,
    /// Height along the up axis (cloud units).
    Height,
    /// A per-point attribute column by name (e.g. `intensity`).
    Attribute(String),
    /// Distance (not squared, cloud units) from each point to the nearest point of this
    /// reference cloud (e.g. the ground truth).
    ErrorTo(Vec<Point3>),
    /// Precomputed per-point values with the colour-bar label to show.
    Scalars { values: Vec<f32>, label: String },
}

/// A bounding sphere (centre and radius in cloud units) the camera frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub center: [f64; 3],
    pub radius: f64,
}

impl Frame {
    /// The bounding sphere of `points` (bounding-box centre, max distance), finite points only.
    pub fn of(points: &[Point3]) -> Result<Frame> {
        let finite: Vec<Point3> = points
            .iter()
            .copied()
            .filter(|p| p.iter().all(|c| c.is_finite()))
            .collect();
        let n = Normalization::unit_sphere(&finite)?;
        Ok(Frame {
            center: n.center,
            radius: n.scale,
        })
    }
}

/// Rendering options. Sizes are pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderOptions {
    pub width: u32,
    pub height: u32,
    pub view: View,
    pub up: UpAxis,
    /// Vertical field of view, degrees (0, 120).
    pub fov_deg: f64,
    /// Splat diameter in pixels (constant on screen).
    pub point_size: f32,
    pub color_by: ColorBy,
    /// Colour-scale range; `None` = from the values (min–max; 0 to the 99th percentile for
    /// errors, so a few outliers do not wash the scale out).
    pub range: Option<(f64, f64)>,
    /// Camera frame; `None` = the rendered cloud's bounding sphere.
    pub frame: Option<Frame>,
    /// Draw the colour bar (when colouring by a scalar).
    pub colorbar: bool,
    /// Optional caption drawn at the top-left.
    pub title: Option<String>,
    pub background: Rgb,
    /// Colour when `color_by` is `None`.
    pub base_color: Rgb,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            width: 800,
            height: 600,
            view: View::default(),
            up: UpAxis::default(),
            fov_deg: 30.0,
            point_size: 3.0,
            color_by: ColorBy::None,
            range: None,
            frame: None,
            colorbar: true,
            title: None,
            background: [255, 255, 255],
            base_color: [120, 150, 200],
        }
    }
}

/// Scale of the colour-bar text for an image of this height.
fn bar_text_scale(height: u32) -> u32 {
    if height >= 900 { 2 } else { 1 }
}

/// Pixels reserved at the right for the colour bar: margin, bar, ticks and 9 characters.
fn bar_panel(height: u32) -> u32 {
    10 + 18 + 4 + 9 * 6 * bar_text_scale(height) + 4
}

/// What a render produced besides the image.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderReport {
    /// Points drawn (finite and in front of the camera).
    pub drawn: usize,
    /// Points skipped (non-finite coordinates, behind the eye).
    pub skipped: usize,
    /// The colour-scale range used, if colouring by a scalar.
    pub range: Option<(f64, f64)>,
}

struct Camera {
    eye: [f64; 3],
    right: [f64; 3],
    up: [f64; 3],
    fwd: [f64; 3],
    focal_px: f64,
    cx: f64,
    cy: f64,
    near: f64,
    far: f64,
}

/// Maps world coordinates so that the chosen up axis becomes +z (a proper rotation).
#[inline]
fn to_z_up(p: [f64; 3], up: UpAxis) -> [f64; 3] {
    match up {
        UpAxis::Z => p,
        UpAxis::Y => [p[0], -p[2], p[1]],
    }
}

impl Camera {
    fn new(frame: Frame, opt: &RenderOptions, plot_w: u32) -> Camera {
        let half_fov = (opt.fov_deg.to_radians() / 2.0).clamp(1e-3, 1.5);
        let dist_r = opt.view.distance.unwrap_or(1.05 / half_fov.sin());
        let d = dist_r * frame.radius;
        let (az, el) = (
            opt.view.azimuth_deg.to_radians(),
            opt.view.elevation_deg.to_radians(),
        );
        let c = to_z_up(frame.center, opt.up);
        let off = [az.sin() * el.cos(), -az.cos() * el.cos(), el.sin()];
        let eye = [c[0] + d * off[0], c[1] + d * off[1], c[2] + d * off[2]];
        let fwd = [-off[0], -off[1], -off[2]];
        let right = [az.cos(), az.sin(), 0.0];
        let up = [
            right[1] * fwd[2] - right[2] * fwd[1],
            right[2] * fwd[0] - right[0] * fwd[2],
            right[0] * fwd[1] - right[1] * fwd[0],
        ];
        let side = plot_w.min(opt.height) as f64;
        Camera {
            eye,
            right,
            up,
            fwd,
            focal_px: side / 2.0 / half_fov.tan(),
            cx: plot_w as f64 / 2.0,
            cy: opt.height as f64 / 2.0,
            near: (d - frame.radius).max(1e-9 * frame.radius),
            far: d + frame.radius,
        }
    }

    /// Screen x, y (pixels) and depth along the view axis, or `None` behind the eye.
    #[inline]
    fn project(&self, p: [f64; 3]) -> Option<(f64, f64, f64)> {
        let q = [p[0] - self.eye[0], p[1] - self.eye[1], p[2] - self.eye[2]];
        let dot = |a: [f64; 3]| a[0] * q[0] + a[1] * q[1] + a[2] * q[2];
        let z = dot(self.fwd);
        if z <= 1e-12 {
            return None;
        }
        Some((
            self.cx + self.focal_px * dot(self.right) / z,
            self.cy - self.focal_px * dot(self.up) / z,
            z,
        ))
    }
}

#[derive(Clone, Copy)]
struct Splat {
    x: f32,
    y: f32,
    z: f32,
    color: Rgb,
}

/// Per-point scalars for `color_by` and the colour-bar label, or `None` for plain colour.
fn scalars(cloud: &PointCloud, opt: &RenderOptions) -> Result<Option<(Vec<f32>, String)>> {
    Ok(match &opt.color_by {
        ColorBy::None => None,
        ColorBy::Height => {
            let v = cloud
                .xyz
                .iter()
                .map(|p| to_z_up(p.map(|c| c as f64), opt.up)[2] as f32)
                .collect();
            Some((v, "height".into()))
        }
        ColorBy::Attribute(name) => {
            let col = cloud.attribute(name).ok_or_else(|| {
                let have: Vec<&str> = cloud.attributes.iter().map(|a| a.name.as_str()).collect();
                let have = if have.is_empty() {
                    "it has no attributes".to_string()
                } else {
                    format!("it has: {}", have.join(", "))
                };
                Error::invalid(
                    "color-by",
                    format!("the cloud has no {name:?} attribute ({have})"),
                )
            })?;
            let v = (0..cloud.len()).map(|i| col.get_f64(i) as f32).collect();
            Some((v, name.clone()))
        }
        ColorBy::ErrorTo(reference) => {
            let finite: Vec<Point3> = reference
                .iter()
                .copied()
                .filter(|p| p.iter().all(|c| c.is_finite()))
                .collect();
            if finite.is_empty() {
                return Err(Error::Empty {
                    what: "reference cloud for error colouring".into(),
                });
            }
            let idx = KnnIndex::new(&finite);
            let v = cloud
                .xyz
                .par_iter()
                .map(|p| idx.nearest(p).map_or(f32::NAN, |h| h.1.sqrt()))
                .collect();
            Some((v, "error".into()))
        }
        ColorBy::Scalars { values, label } => {
            if values.len() != cloud.len() {
                return Err(Error::Mismatch(format!(
                    "{} colour values for {} points",
                    values.len(),
                    cloud.len()
                )));
            }
            Some((values.clone(), label.clone()))
        }
    })
}

fn auto_range(values: &[f32], is_error: bool) -> (f64, f64) {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return (0.0, 1.0);
    }
    v.sort_by(f32::total_cmp);
    let (lo, hi) = if is_error {
        (
            0.0,
            v[((v.len() - 1) as f64 * 0.99).round() as usize] as f64,
        )
    } else {
        (v[0] as f64, v[v.len() - 1] as f64)
    };
    if hi > lo { (lo, hi) } else { (lo, lo + 1.0) }
}

/// Renders `cloud` with `opt`. Fails on an empty or all-non-finite cloud, bad sizes, or a
/// colouring that does not fit the cloud (missing attribute, wrong value count).
pub fn render(cloud: &PointCloud, opt: &RenderOptions) -> Result<Image> {
    render_with_report(cloud, opt).map(|(im, _)| im)
}

/// [`render`], also returning what was drawn and the colour range used.
pub fn render_with_report(
    cloud: &PointCloud,
    opt: &RenderOptions,
) -> Result<(Image, RenderReport)> {
    let _span = tracing::debug_span!(
        "render",
        points = cloud.len(),
        w = opt.width,
        h = opt.height
    )
    .entered();
    if !(opt.point_size.is_finite() && opt.point_size > 0.0 && opt.point_size <= 256.0) {
        return Err(Error::invalid(
            "point size",
            format!("{} (must be in (0, 256] pixels)", opt.point_size),
        ));
    }
    if !(opt.fov_deg > 0.0 && opt.fov_deg < 120.0) {
        return Err(Error::invalid(
            "field of view",
            format!("{} degrees (must be in (0, 120))", opt.fov_deg),
        ));
    }
    let mut image = Image::new(opt.width, opt.height, opt.background)?;
    let frame = match opt.frame {
        Some(f) if f.radius > 0.0 && f.radius.is_finite() => f,
        Some(f) => {
            return Err(Error::invalid(
                "frame",
                format!("radius {} (must be finite and > 0)", f.radius),
            ));
        }
        None => Frame::of(&cloud.xyz)?,
    };
    let values = scalars(cloud, opt)?;
    let is_error = matches!(opt.color_by, ColorBy::ErrorTo(_));
    let range = values
        .as_ref()
        .map(|(v, _)| opt.range.unwrap_or_else(|| auto_range(v, is_error)));
    let show_bar = opt.colorbar && values.is_some() && opt.width > 2 * bar_panel(opt.height);
    let plot_w = if show_bar {
        opt.width - bar_panel(opt.height)
    } else {
        opt.width
    };
    let cam = Camera::new(frame, opt, plot_w);

    // Project every point (parallel, order kept).
    let splats: Vec<Option<Splat>> = cloud
        .xyz
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            if !p.iter().all(|c| c.is_finite()) {
                return None;
            }
            let (x, y, z) = cam.project(to_z_up(p.map(|c| c as f64), opt.up))?;
            let base = match (&values, range) {
                (Some((v, _)), Some((lo, hi))) => colormap::viridis_or_nan(v[i], lo, hi),
                _ => opt.base_color,
            };
            // Depth cue: nearest surface full brightness, farthest 55 %.
            let t = ((z - cam.near) / (cam.far - cam.near)).clamp(0.0, 1.0);
            let k = 1.0 - 0.45 * t;
            Some(Splat {
                x: x as f32,
                y: y as f32,
                z: z as f32,
                color: base.map(|c| (c as f64 * k).round() as u8),
            })
        })
        .collect();
    let drawn: Vec<Splat> = splats.iter().flatten().copied().collect();
    let report = RenderReport {
        drawn: drawn.len(),
        skipped: cloud.len() - drawn.len(),
        range,
    };
    rasterize(&mut image, plot_w, &drawn, opt.point_size);

    if let (true, Some((_, label)), Some((lo, hi))) = (show_bar, &values, range) {
        draw_colorbar(&mut image, plot_w, label, lo, hi);
    }
    if let Some(t) = &opt.title {
        let s = text_scale(opt.height);
        image.draw_text(6, 6, t, s, [0, 0, 0]);
    }
    Ok((image, report))
}

fn text_scale(height: u32) -> u32 {
    (height / 300).clamp(1, 4)
}

/// Z-buffered round splats, rows split into bands rendered in parallel. Within a band splats
/// are drawn in input order and a pixel only takes a strictly nearer splat, so the result
/// does not depend on scheduling.
fn rasterize(image: &mut Image, plot_w: u32, splats: &[Splat], size: f32) {
    const BAND: usize = 16;
    let (w, h) = (image.width as usize, image.height as usize);
    let r = size / 2.0;
    let bands = h.div_ceil(BAND);
    // Bucket splats by the bands they touch (CSR layout).
    let band_range = |s: &Splat| -> Option<(usize, usize)> {
        let y0 = (s.y - r).floor();
        let y1 = (s.y + r).ceil();
        let x0 = (s.x - r).floor();
        let x1 = (s.x + r).ceil();
        if y1 < 0.0 || y0 >= h as f32 || x1 < 0.0 || x0 >= plot_w as f32 {
            return None;
        }
        let b0 = (y0.max(0.0) as usize) / BAND;
        let b1 = ((y1.min(h as f32 - 1.0)) as usize) / BAND;
        Some((b0, b1.min(bands - 1)))
    };
    let mut counts = vec![0usize; bands + 1];
    for s in splats {
        if let Some((b0, b1)) = band_range(s) {
            for b in b0..=b1 {
                counts[b + 1] += 1;
            }
        }
    }
    for b in 0..bands {
        counts[b + 1] += counts[b];
    }
    let mut fill = counts.clone();
    let mut members = vec![0u32; counts[bands]];
    for (i, s) in splats.iter().enumerate() {
        if let Some((b0, b1)) = band_range(s) {
            for b in b0..=b1 {
                members[fill[b]] = i as u32;
                fill[b] += 1;
            }
        }
    }
    let r2 = r * r;
    image
        .rgb
        .par_chunks_mut(BAND * w * 3)
        .enumerate()
        .for_each(|(b, rows)| {
            let row0 = b * BAND;
            let nrows = rows.len() / (w * 3);
            let mut zbuf = vec![f32::INFINITY; nrows * w];
            for &si in &members[counts[b]..counts[b + 1]] {
                let s = splats[si as usize];
                let ys = ((s.y - r).floor().max(row0 as f32)) as usize;
                let ye = ((s.y + r).ceil().min((row0 + nrows) as f32)) as usize;
                let xs = (s.x - r).floor().max(0.0) as usize;
                let xe = (s.x + r).ceil().min(plot_w as f32) as usize;
                for py in ys..ye {
                    let dy = py as f32 + 0.5 - s.y;
                    for px in xs..xe {
                        let dx = px as f32 + 0.5 - s.x;
                        let d2 = dx * dx + dy * dy;
                        // A splat covers at least its centre pixel, however small.
                        let centre = px == s.x.floor() as usize && py == s.y.floor() as usize;
                        if d2 > r2 && !centre {
                            continue;
                        }
                        let zi = (py - row0) * w + px;
                        if s.z < zbuf[zi] {
                            zbuf[zi] = s.z;
                            // Spherical impostor shading towards the rim.
                            let rim = if r2 > 0.0 { (d2 / r2).min(1.0) } else { 0.0 };
                            let k = 1.0 - 0.25 * rim;
                            let o = zi * 3;
                            for c in 0..3 {
                                rows[o + c] = (s.color[c] as f32 * k).round() as u8;
                            }
                        }
                    }
                }
            }
        });
}

/// Formats a colour-bar number compactly.
pub fn format_value(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if !(1e-2..1e4).contains(&a) {
        format!("{v:.2e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.3}")
    }
}

fn draw_colorbar(image: &mut Image, plot_w: u32, label: &str, lo: f64, hi: f64) {
    let s = bar_text_scale(image.height);
    let th = Image::text_height(s) as i64;
    let top = 12 + th + 8;
    let bottom = image.height as i64 - 12 - th;
    let x = plot_w as i64 + 10;
    let bw = 18i64;
    if bottom - top < 10 {
        return;
    }
    for y in top..bottom {
        let t = 1.0 - (y - top) as f64 / (bottom - top - 1).max(1) as f64;
        image.fill_rect(x, y, bw, 1, colormap::viridis(t));
    }
    image.stroke_rect(x - 1, top - 1, bw + 2, bottom - top + 2, [0, 0, 0]);
    image.draw_text(plot_w as i64 + 4, 8, label, s, [0, 0, 0]);
    let tx = x + bw + 4;
    for (frac, v) in [(0.0, hi), (0.5, (lo + hi) / 2.0), (1.0, lo)] {
        let y = top + ((bottom - top - 1) as f64 * frac) as i64;
        image.fill_rect(x + bw, y, 3, 1, [0, 0, 0]);
        image.draw_text(tx, (y - th / 2).max(0), &format_value(v), s, [0, 0, 0]);
    }
}
