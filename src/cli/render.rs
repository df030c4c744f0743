//! `gpcd render`: draws a point cloud to a PNG with the software renderer.

use anyhow::{Context, bail};
use gpcd::render::{self, ColorBy, Frame, RenderOptions, UpAxis, View};
use std::path::PathBuf;

/// What the point colour shows.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColorChoice {
    /// Distance to the nearest ground-truth point (cloud units; needs --gt).
    Error,
    /// Height along the up axis (cloud units).
    Height,
    /// The `intensity` attribute (LAS, PLY/PCD with an intensity column).
    Intensity,
    /// One colour; depth shading only.
    None,
}

/// Render a point cloud to PNG: perspective camera on the cloud's bounding sphere, round
/// z-buffered splats with depth shading, optional colour map with a labelled colour bar.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Point cloud to draw; the format comes from the extension (xyz/txt, ply, pcd, npy, …).
    pub input: PathBuf,
    /// Output PNG file (written atomically).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Ground-truth cloud. Enables `--color-by error` (the default then) and frames the
    /// camera on the GT's bounding sphere, so renders of several methods line up.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Colouring. Default: `error` with --gt, otherwise `height`.
    #[arg(long, value_enum)]
    pub color_by: Option<ColorChoice>,
    /// Camera: `front`, `top`, `iso`, or `az,el[,dist]` (degrees about the up axis, degrees
    /// above the horizon, eye distance in bounding-sphere radii; default distance fits the
    /// sphere to the view).
    #[arg(long, default_value = "iso")]
    pub view: String,
    /// Up axis of the data: `z` (LiDAR, maps) or `y` (meshes, most object datasets).
    #[arg(long, default_value = "z")]
    pub up: String,
    /// Image size in pixels, `WIDTHxHEIGHT`.
    #[arg(long, default_value = "800x600")]
    pub size: String,
    /// Splat diameter in pixels.
    #[arg(long, default_value_t = 3.0)]
    pub point_size: f32,
    /// Colour-scale range `LO,HI` in the coloured quantity's units (default: from the data;
    /// 0 to the 99th percentile for errors). Fix it to compare renders of several clouds.
    #[arg(long)]
    pub range: Option<String>,
    /// Caption drawn at the top-left.
    #[arg(long)]
    pub title: Option<String>,
    /// Leave out the colour bar.
    #[arg(long)]
    pub no_colorbar: bool,
}

fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--size {s:?}: expected WIDTHxHEIGHT, e.g. 800x600"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("--size {s:?}: bad width"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("--size {s:?}: bad height"))?;
    if w < 16 || h < 16 {
        bail!("--size {s:?}: each side must be at least 16 pixels");
    }
    Ok((w, h))
}

fn parse_range(s: &str) -> anyhow::Result<(f64, f64)> {
    let (a, b) = s
        .split_once(',')
        .with_context(|| format!("--range {s:?}: expected LO,HI"))?;
    let (a, b): (f64, f64) = (
        a.trim()
            .parse()
            .with_context(|| format!("--range {s:?}: bad LO"))?,
        b.trim()
            .parse()
            .with_context(|| format!("--range {s:?}: bad HI"))?,
    );
    if !(a.is_finite() && b.is_finite() && b > a) {
        bail!("--range {s:?}: need finite LO < HI");
    }
    Ok((a, b))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (width, height) = parse_size(&args.size)?;
    let view: View = args.view.parse()?;
    let up: UpAxis = args.up.parse()?;
    let range = args.range.as_deref().map(parse_range).transpose()?;
    let cloud = gpcd::io::read_cloud(&args.input)?;
    let gt = args.gt.as_deref().map(gpcd::io::read_cloud).transpose()?;
    let choice = args.color_by.unwrap_or(if gt.is_some() {
        ColorChoice::Error
    } else {
        ColorChoice::Height
    });
    let color_by = match choice {
        ColorChoice::Error => match &gt {
            Some(g) => ColorBy::ErrorTo(g.xyz.clone()),
            None => bail!("--color-by error needs --gt GROUND_TRUTH"),
        },
        ColorChoice::Height => ColorBy::Height,
        ColorChoice::Intensity => ColorBy::Attribute("intensity".into()),
        ColorChoice::None => ColorBy::None,
    };
    let frame = gt.as_ref().map(|g| Frame::of(&g.xyz)).transpose()?;
    let opt = RenderOptions {
        width,
        height,
        view,
        up,
        point_size: args.point_size,
        color_by,
        range,
        frame,
        colorbar: !args.no_colorbar,
        title: args.title.clone(),
        ..RenderOptions::default()
    };
    let (image, report) = render::render_with_report(&cloud, &opt)?;
    image.write_png(&args.output)?;
    eprintln!(
        "{}: {} points drawn, {} skipped{} -> {} ({}x{})",
        args.input.display(),
        report.drawn,
        report.skipped,
        report
            .range
            .map(|(a, b)| format!(
                ", colour range {} .. {}",
                render::format_value(a),
                render::format_value(b)
            ))
            .unwrap_or_default(),
        args.output.display(),
        width,
        height
    );
    Ok(())
}
