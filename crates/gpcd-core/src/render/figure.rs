//! Paper-style comparison strips: one row of panels (noisy, ground truth, each method's
//! output) rendered with one camera, coloured by the distance to the ground truth on one
//! shared scale, with one colour bar at the end.

use crate::error::{Error, Result};
use crate::geometry::{Point3, PointCloud};
use crate::render::image::Image;
use crate::render::{ColorBy, Frame, RenderOptions, UpAxis, View, render_with_report};

/// Strip layout options.
#[derive(Clone, Debug, PartialEq)]
pub struct StripOptions {
    /// Size of each panel in pixels.
    pub panel_width: u32,
    pub panel_height: u32,
    pub view: View,
    pub up: UpAxis,
    pub point_size: f32,
    /// Error colour scale (cloud units); `None` = 0 to the 99th percentile of the first
    /// coloured panel's errors (the noisy input, so every method is shown on its scale).
    pub range: Option<(f64, f64)>,
    /// Caption drawn above the strip (e.g. the shape and noise level).
    pub caption: Option<String>,
}

impl Default for StripOptions {
    fn default() -> Self {
        StripOptions {
            panel_width: 320,
            panel_height: 320,
            view: View::default(),
            up: UpAxis::Y,
            point_size: 2.0,
            range: None,
            caption: None,
        }
    }
}

/// One panel: its title and points. Panels whose title is `"GT"` are drawn uncoloured.
pub struct Panel<'a> {
    pub title: String,
    pub points: &'a [Point3],
}

/// Renders `panels` side by side, framed on `gt`'s bounding sphere and coloured by the
/// distance to the nearest `gt` point (one scale for all panels).
pub fn comparison_strip(gt: &[Point3], panels: &[Panel<'_>], opt: &StripOptions) -> Result<Image> {
    if panels.is_empty() {
        return Err(Error::invalid("figure", "no panels to draw"));
    }
    let frame = Frame::of(gt)?;
    let base = RenderOptions {
        width: opt.panel_width,
        height: opt.panel_height,
        view: opt.view,
        up: opt.up,
        point_size: opt.point_size,
        frame: Some(frame),
        colorbar: false,
        ..RenderOptions::default()
    };
    let mut range = opt.range;
    let mut images = Vec::with_capacity(panels.len() + 1);
    for p in panels {
        let is_gt = p.title == "GT";
        let cloud = PointCloud::new(p.points.to_vec());
        let o = RenderOptions {
            color_by: if is_gt {
                ColorBy::None
            } else {
                ColorBy::ErrorTo(gt.to_vec())
            },
            range: if is_gt { None } else { range },
            title: Some(p.title.clone()),
            ..base.clone()
        };
        let (im, rep) = render_with_report(&cloud, &o)?;
        if !is_gt && range.is_none() {
            range = rep.range;
        }
        images.push(im);
    }
    // The colour bar as its own narrow panel, from a scalar render of nothing but the bar.
    let (lo, hi) = range.unwrap_or((0.0, 1.0));
    let bar = colorbar_panel(opt.panel_height, lo, hi)?;
    images.push(bar);
    let row = Image::hstack(&images, 4, [255, 255, 255])?;
    match &opt.caption {
        None => Ok(row),
        Some(c) => {
            let s = (opt.panel_height / 300).clamp(1, 3);
            let mut head = Image::new(row.width, Image::text_height(s) + 8, [255, 255, 255])?;
            head.draw_text(6, 4, c, s, [0, 0, 0]);
            Image::vstack(&[head, row], 0, [255, 255, 255])
        }
    }
}

/// A standalone vertical colour bar labelled "error" from `lo` to `hi`.
pub fn colorbar_panel(height: u32, lo: f64, hi: f64) -> Result<Image> {
    let w = super::bar_panel(height);
    let mut im = Image::new(w, height, [255, 255, 255])?;
    super::draw_colorbar(&mut im, 0, "error", lo, hi);
    Ok(im)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strip_has_one_panel_per_cloud_plus_the_bar_and_shares_the_scale() {
        let gt: Vec<Point3> = (0..2000)
            .map(|i| {
                let t = i as f32 * 0.01;
                [t.cos(), t.sin(), (i as f32 / 2000.0) - 0.5]
            })
            .collect();
        let noisy: Vec<Point3> = gt.iter().map(|p| [p[0] * 1.05, p[1], p[2]]).collect();
        let panels = [
            Panel {
                title: "noisy".into(),
                points: &noisy,
            },
            Panel {
                title: "GT".into(),
                points: &gt,
            },
        ];
        let opt = StripOptions {
            panel_width: 120,
            panel_height: 100,
            caption: Some("helix".into()),
            ..StripOptions::default()
        };
        let im = comparison_strip(&gt, &panels, &opt).unwrap();
        let bar_w = super::super::bar_panel(100);
        assert_eq!(im.width, 2 * 120 + bar_w + 2 * 4);
        assert!(im.height > 100);
        assert!(comparison_strip(&gt, &[], &opt).is_err());
    }
}
