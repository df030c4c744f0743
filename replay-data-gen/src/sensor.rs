//! Sensor presets (TOML, `config/sensors/*.toml`, compiled in) and their ray patterns.
//!
//! Three models share one noise/return pipeline:
//! - `lidar`: a table of vertical angles (firing order) swept over an azimuth range —
//!   rotating Velodynes (full 360°) and 2D/3D scanners such as the Hokuyo UTM-30LX (±135°).
//!   Rays are azimuth-major, laser-minor (ray i has laser `i mod n_lasers`), timestamp
//!   `step · azimuth_step / (360° · rate)`;
//! - `tof`: an organised W×H pinhole camera with radial noise and optional backfolding;
//! - `structured_light`: a Kinect-style camera + projector pair (disparity quantisation,
//!   window validity).
//!
//! Directions are in the sensor body frame (x forward, y left, z up). Azimuth is measured
//! counter-clockwise from +x about +z, in radians in [−π, π); elevation up from the xy plane.

use crate::error::{Error, Result};
use crate::noise::NoiseSpec;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Built-in sensor presets: (name, TOML text).
pub const BUILTIN_SENSORS: &[(&str, &str)] = &[
    ("hdl64", include_str!("../../config/sensors/hdl64.toml")),
    (
        "hdl64-extras",
        include_str!("../../config/sensors/hdl64-extras.toml"),
    ),
    ("hdl32", include_str!("../../config/sensors/hdl32.toml")),
    ("vlp16", include_str!("../../config/sensors/vlp16.toml")),
    ("hokuyo", include_str!("../../config/sensors/hokuyo.toml")),
    ("tof", include_str!("../../config/sensors/tof.toml")),
    ("kinect", include_str!("../../config/sensors/kinect.toml")),
];

/// Which model a preset describes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SensorKind {
    Lidar,
    Tof,
    StructuredLight,
}

/// A scanning LiDAR: vertical angle table × azimuth sweep.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarSpec {
    /// Elevation of each laser in firing order, degrees.
    pub vertical_deg: Vec<f64>,
    /// Azimuth increment between firings, degrees.
    pub azimuth_step_deg: f64,
    /// Sweep start, degrees.
    #[serde(default)]
    pub azimuth_start_deg: f64,
    /// Sweep end, degrees (a full 360° sweep excludes the end; a partial one includes it).
    #[serde(default = "full_turn")]
    pub azimuth_end_deg: f64,
    /// Maximum range, metres.
    pub max_range: f64,
    /// Minimum range, metres (closer hits are not returned).
    #[serde(default)]
    pub min_range: f64,
}

fn full_turn() -> f64 {
    360.0
}

/// A pinhole depth camera (ToF or structured light).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub width: u32,
    pub height: u32,
    /// Horizontal and vertical field of view, degrees.
    pub hfov_deg: f64,
    pub vfov_deg: f64,
    /// Range limits, metres (radial for ToF, depth along the optical axis for structured light).
    pub max_range: f64,
    #[serde(default)]
    pub min_range: f64,
    /// ToF only: ranges at or beyond `max_range / 2` wrap modulo `max_range / 2`.
    #[serde(default)]
    pub backfolding: bool,
}

/// Structured-light projector and matcher.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StructuredLightSpec {
    /// Camera–projector baseline, metres; the projector sits at body y = −baseline (to the
    /// camera's right).
    pub baseline: f64,
    /// Disparity quantisation step, pixels (Kinect: 1/8).
    #[serde(default = "eighth")]
    pub disparity_step_px: f64,
    /// Gaussian noise on the disparity before quantisation, pixels.
    #[serde(default)]
    pub disparity_sigma_px: f64,
    /// Odd validity window side (Kinect: 9).
    #[serde(default = "nine")]
    pub window: u32,
    /// Fraction of window pixels that must be lit, seen and agree with the centre.
    #[serde(default = "two_thirds")]
    pub window_min_fraction: f64,
    /// Disparity difference (pixels) under which a window pixel agrees with the centre.
    #[serde(default = "one")]
    pub inlier_px: f64,
}

fn eighth() -> f64 {
    0.125
}
fn nine() -> u32 {
    9
}
fn two_thirds() -> f64 {
    2.0 / 3.0
}
fn one() -> f64 {
    1.0
}
fn frame_id() -> String {
    "sensor".into()
}

/// A sensor preset file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub kind: SensorKind,
    /// Frames (turns, images) per second.
    pub rate_hz: f64,
    /// `header.frame_id` of the frames.
    #[serde(default = "frame_id")]
    pub frame_id: String,
    #[serde(default)]
    pub lidar: Option<LidarSpec>,
    #[serde(default)]
    pub camera: Option<CameraSpec>,
    #[serde(default)]
    pub structured_light: Option<StructuredLightSpec>,
    #[serde(default)]
    pub noise: NoiseSpec,
}

/// The rays of one frame, in firing order.
#[derive(Clone, Debug)]
pub struct RayPattern {
    /// Unit directions in the body frame.
    pub dirs: Vec<[f64; 3]>,
    /// Ring of each ray: elevation rank from the lowest laser (LiDAR), image row (cameras).
    pub ring: Vec<u16>,
    /// Laser (emitter) index: firing-order index (LiDAR), 0 (cameras).
    pub laser: Vec<u16>,
    /// Azimuth, radians in [−π, π).
    pub azimuth: Vec<f32>,
    /// Time offset from the frame stamp, seconds.
    pub t: Vec<f32>,
    /// Organised shape (rows, columns) for cameras; None for sparse LiDAR output.
    pub organized: Option<(u32, u32)>,
    /// Number of distinct lasers (the bias table length).
    pub n_lasers: usize,
    /// Azimuth steps per frame (LiDAR) or image width.
    pub steps: usize,
}

impl RayPattern {
    /// Number of rays.
    pub fn len(&self) -> usize {
        self.dirs.len()
    }
    /// True when there are no rays.
    pub fn is_empty(&self) -> bool {
        self.dirs.is_empty()
    }
}

/// Limit on rays per frame (a 4K depth image is 8.3 M).
pub const MAX_RAYS: usize = 16 << 20;

fn wrap_pi(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let w = (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI;
    if w >= std::f64::consts::PI {
        -std::f64::consts::PI
    } else {
        w
    }
}

/// Suffix of a sensor name that switches mixed pixels on ([`SensorSpec::load`]).
pub const MIXED_SUFFIX: &str = "+mixed";

/// The mixed-pixel model of the `hdl64-extras` preset: a 2 mrad beam footprint, mixed where
/// one of its samples is more than 0.3 m off the centre's range.
pub const MIXED_PIXELS_DEFAULT: crate::noise::MixedPixels = crate::noise::MixedPixels {
    divergence_mrad: 2.0,
    edge_threshold: 0.3,
};

impl SensorSpec {
    /// Parses preset TOML (`origin` names it in errors) and validates it.
    pub fn parse(text: &str, origin: &Path) -> Result<SensorSpec> {
        let s: SensorSpec = toml::from_str(text).map_err(|e| Error::Toml {
            path: origin.to_path_buf(),
            reason: e.to_string().replace('\n', " "),
        })?;
        s.validate()?;
        Ok(s)
    }

    /// A built-in preset by name, or a preset file by path. A name ending in
    /// [`MIXED_SUFFIX`] (`vlp16+mixed`, `tof+mixed`) is that preset with mixed pixels
    /// switched on as `hdl64-extras` has them ([`MIXED_PIXELS_DEFAULT`]); radial sensors
    /// only (LiDAR, ToF), since a structured-light camera's returns are not beam averages.
    pub fn load(name_or_path: &str) -> Result<SensorSpec> {
        if let Some(base) = name_or_path.strip_suffix(MIXED_SUFFIX) {
            let mut s = SensorSpec::load(base)?;
            if s.structured_light.is_some() {
                return Err(Error::config(
                    format!("sensor {name_or_path:?}"),
                    "mixed pixels need a radial sensor (LiDAR or ToF), not structured light",
                ));
            }
            s.noise.mixed_pixels = Some(MIXED_PIXELS_DEFAULT);
            s.name = format!("{}{MIXED_SUFFIX}", s.name);
            return Ok(s);
        }
        if let Some((_, text)) = BUILTIN_SENSORS.iter().find(|(n, _)| *n == name_or_path) {
            return SensorSpec::parse(
                text,
                Path::new(&format!("<built-in sensor {name_or_path}>")),
            );
        }
        let p = Path::new(name_or_path);
        if !p.exists() {
            let names: Vec<&str> = BUILTIN_SENSORS.iter().map(|(n, _)| *n).collect();
            return Err(Error::config(
                format!("sensor {name_or_path:?}"),
                format!(
                    "neither a built-in preset ({}) nor an existing file",
                    names.join(", ")
                ),
            ));
        }
        let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
        SensorSpec::parse(&text, p)
    }

    /// This preset with its range noise set to about `sigma_m` metres (1σ along the ray):
    /// the per-ray Gaussian of LiDAR and ToF presets (an error table is dropped), or for a
    /// structured-light camera the disparity noise that gives `sigma_m` at 2 m
    /// (σ_range ≈ range² · σ_disparity / (focal · baseline)). Bias and the other effects stay.
    pub fn with_range_sigma(mut self, sigma_m: f64) -> SensorSpec {
        match (&mut self.structured_light, &self.camera) {
            (Some(sl), Some(cam)) => {
                let (fx, _) = SensorSpec::focal_px(cam);
                let per_px = 2.0f64 * 2.0 / (fx * sl.baseline);
                sl.disparity_sigma_px = sigma_m / per_px;
            }
            _ => {
                self.noise.sigma = sigma_m;
                self.noise.error_table.clear();
            }
        }
        self
    }

    /// Checks that the section for `kind` exists and every parameter is in range.
    pub fn validate(&self) -> Result<()> {
        let what = format!("sensor {:?}", self.name);
        let bad = |why: String| Err(Error::config(what.clone(), why));
        if !(self.rate_hz > 0.0 && self.rate_hz.is_finite() && self.rate_hz <= 10_000.0) {
            return bad(format!(
                "rate_hz must be in (0, 10000], got {}",
                self.rate_hz
            ));
        }
        let n_lasers = match self.kind {
            SensorKind::Lidar => {
                let Some(l) = &self.lidar else {
                    return bad("kind = \"lidar\" needs a [lidar] section".into());
                };
                if l.vertical_deg.is_empty() || l.vertical_deg.len() > u16::MAX as usize {
                    return bad("lidar.vertical_deg needs 1–65535 angles".into());
                }
                if !l
                    .vertical_deg
                    .iter()
                    .all(|a| a.is_finite() && a.abs() <= 90.0)
                {
                    return bad("lidar.vertical_deg entries must be within ±90°".into());
                }
                if !(l.azimuth_step_deg > 0.0 && l.azimuth_step_deg.is_finite()) {
                    return bad("lidar.azimuth_step_deg must be > 0".into());
                }
                let span = l.azimuth_end_deg - l.azimuth_start_deg;
                if !(span > 0.0 && span <= 360.0) {
                    return bad(format!(
                        "lidar azimuth range must satisfy 0 < end − start ≤ 360°, got {span}"
                    ));
                }
                if !(l.max_range > l.min_range && l.min_range >= 0.0 && l.max_range.is_finite()) {
                    return bad("lidar needs 0 ≤ min_range < max_range".into());
                }
                l.vertical_deg.len()
            }
            SensorKind::Tof | SensorKind::StructuredLight => {
                let Some(c) = &self.camera else {
                    return bad("a camera sensor needs a [camera] section".into());
                };
                if c.width == 0 || c.height == 0 {
                    return bad("camera width and height must be ≥ 1".into());
                }
                if !(c.hfov_deg > 0.0
                    && c.hfov_deg < 180.0
                    && c.vfov_deg > 0.0
                    && c.vfov_deg < 180.0)
                {
                    return bad("camera fields of view must be in (0°, 180°)".into());
                }
                if !(c.max_range > c.min_range && c.min_range >= 0.0 && c.max_range.is_finite()) {
                    return bad("camera needs 0 ≤ min_range < max_range".into());
                }
                if self.kind == SensorKind::StructuredLight {
                    let Some(s) = &self.structured_light else {
                        return bad(
                            "kind = \"structured_light\" needs a [structured_light] section".into(),
                        );
                    };
                    if !(s.baseline > 0.0
                        && s.disparity_step_px > 0.0
                        && s.disparity_sigma_px >= 0.0)
                    {
                        return bad("structured_light needs baseline > 0, disparity_step_px > 0, disparity_sigma_px ≥ 0".into());
                    }
                    if s.window % 2 == 0 || s.window > 63 {
                        return bad("structured_light.window must be odd and ≤ 63".into());
                    }
                    if !((0.0..=1.0).contains(&s.window_min_fraction)
                        && s.inlier_px.is_finite()
                        && s.inlier_px >= 0.0)
                    {
                        return bad(
                            "structured_light.window_min_fraction must be in [0, 1], inlier_px ≥ 0"
                                .into(),
                        );
                    }
                }
                1
            }
        };
        let rays = self.ray_count();
        if rays > MAX_RAYS {
            return bad(format!(
                "{rays} rays per frame exceeds the limit {MAX_RAYS}"
            ));
        }
        self.noise.validate(n_lasers)
    }

    /// Rays per frame.
    pub fn ray_count(&self) -> usize {
        match (&self.lidar, &self.camera) {
            (Some(l), _) if self.kind == SensorKind::Lidar => {
                lidar_steps(l).saturating_mul(l.vertical_deg.len())
            }
            (_, Some(c)) => c.width as usize * c.height as usize,
            _ => 0,
        }
    }

    /// Maximum range (metres) of the model.
    pub fn max_range(&self) -> f64 {
        match self.kind {
            SensorKind::Lidar => self.lidar.as_ref().map_or(0.0, |l| l.max_range),
            _ => self.camera.as_ref().map_or(0.0, |c| c.max_range),
        }
    }

    /// Focal lengths `(fx, fy)` in pixels of a camera model.
    pub fn focal_px(c: &CameraSpec) -> (f64, f64) {
        (
            c.width as f64 / 2.0 / (c.hfov_deg.to_radians() / 2.0).tan(),
            c.height as f64 / 2.0 / (c.vfov_deg.to_radians() / 2.0).tan(),
        )
    }

    /// The ray pattern of one frame. The spec must be valid ([`SensorSpec::validate`]).
    pub fn rays(&self) -> Result<RayPattern> {
        self.validate()?;
        match self.kind {
            SensorKind::Lidar => {
                let l = self
                    .lidar
                    .as_ref()
                    .ok_or_else(|| Error::config("sensor", "no [lidar]"))?;
                Ok(lidar_rays(l, self.rate_hz))
            }
            _ => {
                let c = self
                    .camera
                    .as_ref()
                    .ok_or_else(|| Error::config("sensor", "no [camera]"))?;
                Ok(camera_rays(c))
            }
        }
    }
}

fn lidar_steps(l: &LidarSpec) -> usize {
    let span = l.azimuth_end_deg - l.azimuth_start_deg;
    let n = (span / l.azimuth_step_deg + 1e-9).floor() as usize;
    if span < 360.0 - 1e-9 { n + 1 } else { n.max(1) }
}

fn lidar_rays(l: &LidarSpec, rate_hz: f64) -> RayPattern {
    let steps = lidar_steps(l);
    let nl = l.vertical_deg.len();
    // Ring = rank of the elevation, 0 = lowest (ties by firing index).
    let mut order: Vec<usize> = (0..nl).collect();
    order.sort_by(|&a, &b| {
        l.vertical_deg[a]
            .total_cmp(&l.vertical_deg[b])
            .then(a.cmp(&b))
    });
    let mut ring_of = vec![0u16; nl];
    for (r, &i) in order.iter().enumerate() {
        ring_of[i] = r as u16;
    }
    let elev: Vec<(f64, f64)> = l
        .vertical_deg
        .iter()
        .map(|e| e.to_radians().sin_cos())
        .collect();
    let dt = l.azimuth_step_deg / (360.0 * rate_hz);
    let n = steps * nl;
    let mut p = RayPattern {
        dirs: Vec::with_capacity(n),
        ring: Vec::with_capacity(n),
        laser: Vec::with_capacity(n),
        azimuth: Vec::with_capacity(n),
        t: Vec::with_capacity(n),
        organized: None,
        n_lasers: nl,
        steps,
    };
    for s in 0..steps {
        let az = (l.azimuth_start_deg + s as f64 * l.azimuth_step_deg).to_radians();
        let (sa, ca) = az.sin_cos();
        for (k, &(se, ce)) in elev.iter().enumerate() {
            p.dirs.push([ce * ca, ce * sa, se]);
            p.ring.push(ring_of[k]);
            p.laser.push(k as u16);
            p.azimuth.push(wrap_pi(az) as f32);
            p.t.push((s as f64 * dt) as f32);
        }
    }
    p
}

fn camera_rays(c: &CameraSpec) -> RayPattern {
    let (fx, fy) = SensorSpec::focal_px(c);
    let (w, h) = (c.width as usize, c.height as usize);
    let mut p = RayPattern {
        dirs: Vec::with_capacity(w * h),
        ring: Vec::with_capacity(w * h),
        laser: vec![0; w * h],
        azimuth: Vec::with_capacity(w * h),
        t: vec![0.0; w * h],
        organized: Some((c.height, c.width)),
        n_lasers: 1,
        steps: w,
    };
    for v in 0..h {
        for u in 0..w {
            // Pixel centres; image u grows to the right (−y), v grows downwards (−z).
            let d = [
                1.0,
                -((u as f64 + 0.5) - w as f64 / 2.0) / fx,
                -((v as f64 + 0.5) - h as f64 / 2.0) / fy,
            ];
            let d = crate::pose::normalize3(d);
            p.dirs.push(d);
            p.ring.push(v.min(u16::MAX as usize) as u16);
            p.azimuth.push(d[1].atan2(d[0]) as f32);
        }
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_have_the_documented_ray_counts() {
        for (name, _) in BUILTIN_SENSORS {
            let s = SensorSpec::load(name).unwrap();
            assert_eq!(&s.name, name);
            let r = s.rays().unwrap();
            assert_eq!(r.len(), s.ray_count());
        }
        let h = SensorSpec::load("hdl64").unwrap();
        assert_eq!(h.ray_count(), 133_312);
        let r = h.rays().unwrap();
        assert_eq!(r.steps, 2083);
        // Laser = index mod 64, time = step / (steps per turn · rate).
        assert_eq!(r.laser[64 * 5 + 7], 7);
        let expect_t = 5.0 * 0.1728 / 3600.0;
        assert!((r.t[64 * 5 + 7] as f64 - expect_t).abs() < 1e-9);
        assert_eq!(SensorSpec::load("hdl32").unwrap().ray_count(), 32 * 2083);
        assert_eq!(SensorSpec::load("hokuyo").unwrap().ray_count(), 1081);
        assert_eq!(SensorSpec::load("tof").unwrap().ray_count(), 176 * 144);
        assert_eq!(SensorSpec::load("kinect").unwrap().ray_count(), 640 * 480);
    }

    #[test]
    fn a_mixed_suffix_switches_mixed_pixels_on_for_radial_sensors_only() {
        for name in ["vlp16", "tof", "hdl64"] {
            let plain = SensorSpec::load(name).unwrap();
            assert!(plain.noise.mixed_pixels.is_none(), "{name}");
            let s = SensorSpec::load(&format!("{name}{MIXED_SUFFIX}")).unwrap();
            assert_eq!(s.noise.mixed_pixels, Some(MIXED_PIXELS_DEFAULT), "{name}");
            assert_eq!(s.name, format!("{name}+mixed"));
            // Nothing else changes.
            assert_eq!(s.noise.sigma, plain.noise.sigma);
            assert_eq!(s.kind, plain.kind);
        }
        // The extras preset's own model is the one the suffix uses.
        let extras = SensorSpec::load("hdl64-extras").unwrap();
        assert_eq!(extras.noise.mixed_pixels, Some(MIXED_PIXELS_DEFAULT));
        let e = SensorSpec::load("kinect+mixed").unwrap_err().to_string();
        assert!(e.contains("radial"), "{e}");
        assert!(SensorSpec::load("nosuch+mixed").is_err());
    }

    #[test]
    fn bad_presets_are_refused_with_a_reason() {
        let base = include_str!("../../config/sensors/vlp16.toml");
        let p = Path::new("x.toml");
        for (from, to) in [
            ("rate_hz = 10.0", "rate_hz = -1.0"),
            ("azimuth_step_deg = 0.2", "azimuth_step_deg = 0.0"),
            ("max_range = 100.0", "max_range = nan"),
            ("sigma = 0.03", "sigma = -0.03"),
            ("kind = \"lidar\"", "kind = \"tof\""),
            ("rate_hz = 10.0", "rate_hz = 10.0\nbogus = 1"),
        ] {
            assert!(base.contains(from), "{from}");
            let text = base.replacen(from, to, 1);
            let e = SensorSpec::parse(&text, p);
            assert!(e.is_err(), "{to} accepted");
        }
        assert!(SensorSpec::load("no-such-sensor").is_err());
    }
}
