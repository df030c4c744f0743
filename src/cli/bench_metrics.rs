//! `gpcd bench-metrics`: times CD, P2M and uniformity at the papers' 50K scale.

use anyhow::Context;
use gpcd::bench::metrics::{self, MetricsBenchConfig};
use std::path::PathBuf;

/// Time the metrics (CD on N×N points, P2M on N points × a mesh, uniformity on N points).
///
/// The mesh is normalised to the unit sphere and Poisson-disk sampled to N points (the GT);
/// the prediction is the GT plus Gaussian noise. Each metric runs once untimed, then --reps
/// times; the best and median wall times are printed in seconds, with the median CPU time
/// (all threads) per repetition, which other jobs on a shared machine disturb less.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Mesh to sample (.off/.obj/.ply). Default: ../shared/data/cgal-meshes/ChineseDragon-10kv.off
    /// (19 994 faces) when the shared folder exists, else a procedural 20 000-face torus.
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Use the procedural 20 000-face torus even when the shared folder exists.
    #[arg(long, conflicts_with = "mesh")]
    pub procedural: bool,
    /// Points in the GT and in the prediction.
    #[arg(long, default_value_t = 50_000)]
    pub points: usize,
    /// Gaussian noise level of the prediction, in unit-sphere units (0.02 = the papers' 2 %).
    #[arg(long, default_value_t = 0.02)]
    pub noise: f32,
    /// Timed repetitions per metric (best and median reported).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Seed of the sampling and the noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    gpcd::noise::check_level(args.noise)?;
    anyhow::ensure!(args.points > 0, "--points must be > 0");
    anyhow::ensure!(args.reps > 0, "--reps must be > 0");
    let default_mesh = "data/cgal-meshes/ChineseDragon-10kv.off";
    let (mesh, source) = match (&args.mesh, args.procedural) {
        (Some(p), _) => (
            gpcd::io::read_mesh(p).with_context(|| format!("reading mesh {}", p.display()))?,
            p.display().to_string(),
        ),
        (None, false) if gpcd::util::paths::shared_path(default_mesh).is_some() => {
            let p = gpcd::util::paths::shared_path(default_mesh).unwrap_or_default();
            (gpcd::io::read_mesh(&p)?, p.display().to_string())
        }
        _ => (metrics::procedural_mesh(), "procedural torus".to_string()),
    };
    let cfg = MetricsBenchConfig {
        points: args.points,
        noise: args.noise,
        reps: args.reps,
        seed: args.seed,
        ..Default::default()
    };
    let r = metrics::run(&mesh, &cfg)?;
    if args.json {
        let mut v = serde_json::to_value(&r)?;
        v["mesh"] = serde_json::Value::String(source);
        println!("{v}");
        return Ok(());
    }
    println!(
        "bench-metrics: mesh {source} ({} faces), {} points, noise {}, {} threads, best of {}",
        r.faces, r.points, args.noise, r.threads, args.reps
    );
    println!(
        "{:<44} {:>10} {:>10} {:>10}",
        "operation", "best s", "median s", "cpu s"
    );
    for t in &r.timings {
        let cpu = t.cpu_s.map_or("-".to_string(), |c| format!("{c:.4}"));
        println!(
            "{:<44} {:>10.4} {:>10.4} {:>10}",
            t.name, t.best_s, t.median_s, cpu
        );
    }
    println!(
        "(cpu s: median CPU time of all threads per repetition; wall ≈ cpu / threads when idle)"
    );
    println!(
        "values (raw, unit sphere): CD {:.4e}  P2M {:.4e}  Uni {:.4e}  (x1e4: CD {:.3}, P2M {:.3}; Uni x1e3 {:.3})",
        r.cd,
        r.p2m,
        r.uni,
        r.cd * 1e4,
        r.p2m * 1e4,
        r.uni * 1e3
    );
    Ok(())
}
