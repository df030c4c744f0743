//! `gpcd eval`: CD, P2M, uniformity and Hausdorff of a prediction against ground truth.

use crate::cli::common::{load_cloud, load_mesh};
use anyhow::bail;
use gpcd::metrics::{EvalReport, UniformityConfig};
use std::path::PathBuf;

/// Evaluate a predicted cloud against the ground-truth cloud (and mesh).
///
/// Convention of the papers (shared/spec/metrics.md): prediction and GT are normalised with
/// the GT's unit-sphere transform (bounding-box centre, max norm) for CD, uniformity and
/// Hausdorff; for P2M the prediction and mesh are normalised with the mesh vertices'
/// transform. So the three files must be in the same frame (e.g. all from `gpcd sample
/// --mesh-out`, or all in the mesh's units).
///
/// Printed values are raw (unscaled) in that normalised frame: CD and P2M are mean squared
/// distances (no square root, no 0.5), Hausdorff is a distance. The papers' tables show
/// CD and P2M ×10⁴ and Uni ×10³; those columns are labelled as such.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Predicted (denoised) cloud: .xyz/.txt, .ply, .pcd or .npy.
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground-truth cloud (same formats).
    #[arg(long)]
    pub gt: PathBuf,
    /// Ground-truth mesh for P2M (.off, .obj, .ply), in the same frame as the clouds.
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Print one JSON object with raw values (keys cd, p2m, uni, hausdorff, n_pred, n_gt, …).
    #[arg(long)]
    pub json: bool,
    /// Uniformity: fraction of GT points used as ball seeds (FPS from index 0).
    #[arg(long, default_value_t = 0.05)]
    pub uni_seed_fraction: f64,
    /// Uniformity: ball area fractions p, comma separated; ball radius = √p in the unit sphere.
    #[arg(long, value_delimiter = ',', default_values_t = [0.004, 0.006, 0.008, 0.010])]
    pub uni_p: Vec<f64>,
    /// Uniformity: balls with fewer predicted points than this are skipped (and counted).
    #[arg(long, default_value_t = 5)]
    pub uni_min_points: usize,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let f = args.uni_seed_fraction;
    if !(f > 0.0 && f <= 1.0) {
        bail!("invalid --uni-seed-fraction {f}: need 0 < f <= 1");
    }
    if args.uni_p.is_empty() || args.uni_p.iter().any(|p| !(p.is_finite() && *p > 0.0)) {
        bail!("invalid --uni-p {:?}: need positive values", args.uni_p);
    }
    let uni = UniformityConfig {
        seed_fraction: f,
        ps: args.uni_p.clone(),
        min_pred_points: args.uni_min_points,
    };
    let pred = load_cloud(&args.pred, "--pred")?;
    let gt = load_cloud(&args.gt, "--gt")?;
    let mesh = match &args.mesh {
        Some(m) => Some(load_mesh(m, "--mesh")?),
        None => None,
    };
    if pred.len() != gt.len() && !args.json {
        eprintln!(
            "note: --pred has {} points and --gt {}; uniformity compares counts per ball",
            pred.len(),
            gt.len()
        );
    }
    let r = gpcd::metrics::evaluate(&pred.xyz, &gt.xyz, mesh.as_ref(), &uni)?;
    if args.json {
        println!("{}", json(&r, &uni)?);
    } else {
        print!(
            "{}",
            table(&args, &r, &uni, mesh.as_ref().map(|m| m.faces.len()))
        );
    }
    Ok(())
}

/// One JSON object: the report's raw values plus the uniformity settings used.
pub fn json(r: &EvalReport, uni: &UniformityConfig) -> anyhow::Result<String> {
    let mut v = serde_json::to_value(r)?;
    if let Some(o) = v.as_object_mut() {
        o.insert("uni_seed_fraction".into(), uni.seed_fraction.into());
        o.insert("uni_p".into(), uni.ps.clone().into());
        o.insert("uni_min_pred_points".into(), uni.min_pred_points.into());
    }
    Ok(serde_json::to_string(&v)?)
}

/// A value with its paper scaling, e.g. `1.234e-4` → `1.2340`.
fn scaled(v: f64, k: f64) -> String {
    format!("{:.4}", v * k)
}

fn table(args: &Args, r: &EvalReport, uni: &UniformityConfig, faces: Option<usize>) -> String {
    let mut s = format!(
        "pred {} ({} points)\ngt   {} ({} points)\n",
        args.pred.display(),
        r.n_pred,
        args.gt.display(),
        r.n_gt
    );
    if let (Some(m), Some(f)) = (&args.mesh, faces) {
        s += &format!("mesh {} ({f} triangles)\n", m.display());
    }
    s += &format!("{:<10} {:>14}  {:>12}\n", "metric", "raw", "paper scale");
    s += &format!(
        "{:<10} {:>14.6e}  {:>12} ×1e4\n",
        "CD",
        r.cd,
        scaled(r.cd, 1e4)
    );
    match r.p2m {
        Some(p) => s += &format!("{:<10} {:>14.6e}  {:>12} ×1e4\n", "P2M", p, scaled(p, 1e4)),
        None => s += &format!("{:<10} {:>14}\n", "P2M", "(no --mesh)"),
    }
    if r.uni.is_finite() {
        s += &format!(
            "{:<10} {:>14.6e}  {:>12} ×1e3\n",
            "Uni",
            r.uni,
            scaled(r.uni, 1e3)
        );
    } else {
        s += &format!("{:<10} {:>14}\n", "Uni", "n/a (every ball skipped)");
    }
    s += &format!(
        "{:<10} {:>14.6e}  {:>12}\n",
        "Hausdorff", r.hausdorff, "(raw)"
    );
    s += &format!(
        "frame: unit sphere of the GT (CD, Uni, Hausdorff) and of the mesh vertices (P2M)\n\
uniformity: seeds {} % of GT by FPS, p = {:?}, {} ball(s) skipped with < {} predicted points\n",
        uni.seed_fraction * 100.0,
        uni.ps,
        r.uni_skipped,
        uni.min_pred_points
    );
    s
}
