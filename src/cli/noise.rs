//! `gpcd noise`: adds one of the papers' synthetic noise models to a cloud.

use crate::cli::common::{check_cloud_output, load_cloud, save_cloud};
use anyhow::bail;
use gpcd::geometry::Normalization;
use gpcd::noise::NoiseKind;
use std::path::PathBuf;

/// Add synthetic noise (shared/spec/noise.md) to every point of a cloud.
///
/// `--level` is relative to the input's bounding-sphere radius R (centre = bounding-box
/// centre, R = largest distance from it): the noise scale is s = level × R in the cloud's
/// own units, so 0.01 / 0.02 / 0.03 are the papers' 1 % / 2 % / 3 % on unit-sphere clouds.
/// With `--absolute`, s = level directly. Attributes are kept; the point order is unchanged.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input cloud: .xyz/.txt, .ply, .pcd or .npy. NaN/inf coordinates are rejected.
    pub input: PathBuf,
    /// Noise model (s = noise scale, see --level).
    #[arg(long, value_parser = super::common::named::<NoiseKind>(), default_value = "gaussian")]
    pub kind: NoiseKind,
    /// Noise level as a fraction of the bounding-sphere radius (0.02 = 2 %).
    #[arg(long, default_value_t = 0.02)]
    pub level: f64,
    /// Treat --level as an absolute scale in the cloud's own units.
    #[arg(long)]
    pub absolute: bool,
    /// Random seed; the same seed and input give the same output.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output cloud: .xyz/.txt, .ply, .pcd or .npy.
    #[arg(long, short = 'o')]
    pub output: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if !args.level.is_finite() || args.level < 0.0 {
        bail!("invalid --level {}: need a finite value >= 0", args.level);
    }
    check_cloud_output(&args.output)?;
    let mut cloud = load_cloud(&args.input, "input")?;
    let radius = if args.absolute {
        1.0
    } else {
        Normalization::unit_sphere(&cloud.xyz)?.scale
    };
    let s = args.level * radius;
    if !(s as f32).is_finite() {
        bail!("noise scale {s} is out of range for f32 coordinates");
    }
    gpcd::noise::add_noise(&mut cloud.xyz, args.kind, s as f32, args.seed);
    save_cloud(&args.output, &cloud)?;
    let how = if args.absolute {
        "absolute".to_string()
    } else {
        format!("{} × radius {radius:.6}", args.level)
    };
    eprintln!(
        "wrote {} points with {} noise, s = {s:.6} ({how}) to {}",
        cloud.len(),
        args.kind.name(),
        args.output.display()
    );
    Ok(())
}
