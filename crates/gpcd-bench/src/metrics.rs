//! `gpcd bench-metrics`: CD on N×N points, P2M on N points × a mesh, uniformity on N points,
//! plus the Poisson-disk sampling that builds the inputs.
//!
//! Inputs: the mesh is normalised to the unit sphere, Poisson-disk sampled to N points (the
//! GT), and the prediction is the GT plus Gaussian noise — the papers' setting.

use crate::{Timing, time_best_of};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::TriMesh;
use gpcd_core::geometry::sampling::poisson_disk;
use gpcd_core::metrics::{UniformityConfig, chamfer, evaluate, p2m, uniformity};
use gpcd_core::noise::{NoiseKind, add_noise};

/// What to benchmark.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsBenchConfig {
    /// Points in the GT and in the prediction (50 000).
    pub points: usize,
    /// Gaussian noise level of the prediction, unit-sphere units (0.02).
    pub noise: f32,
    /// Timed repetitions per metric, best reported (5).
    pub reps: usize,
    /// Timed repetitions of the Poisson-disk sampling (1).
    pub sampling_reps: usize,
    /// Seed of the sampling and the noise.
    pub seed: u64,
}

impl Default for MetricsBenchConfig {
    fn default() -> Self {
        MetricsBenchConfig {
            points: 50_000,
            noise: 0.02,
            reps: 5,
            sampling_reps: 1,
            seed: 1,
        }
    }
}

/// Timings plus the metric values they produced (so a run can be sanity-checked).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct MetricsBench {
    pub points: usize,
    pub faces: usize,
    pub threads: usize,
    pub timings: Vec<Timing>,
    /// Raw CD, P2M and Uni of the noisy prediction (unit-sphere frame).
    pub cd: f64,
    pub p2m: f64,
    pub uni: f64,
}

/// The procedural stand-in mesh when no file is given: a torus of 100 × 100 quads (20 000 faces).
pub fn procedural_mesh() -> TriMesh {
    gpcd_core::geometry::primitives::torus(1.0, 0.35, 100, 100)
}

/// Runs the benchmark on `mesh` (any frame; normalised here).
pub fn run(mesh: &TriMesh, cfg: &MetricsBenchConfig) -> Result<MetricsBench> {
    let _span = tracing::info_span!("bench_metrics", points = cfg.points).entered();
    if cfg.points == 0 {
        return Err(Error::invalid("points", "must be > 0"));
    }
    mesh.check("mesh")?;
    let mesh = mesh.transformed(&mesh.unit_sphere()?);
    let mut timings = Vec::new();

    let (t, gt) = time_best_of("poisson_disk", cfg.sampling_reps, || {
        poisson_disk(&mesh, cfg.points, cfg.seed)
    });
    let gt = gt?;
    timings.push(Timing {
        name: format!(
            "poisson_disk {} pts from {} faces",
            cfg.points,
            mesh.faces.len()
        ),
        ..t
    });
    let mut pred = gt.clone();
    add_noise(
        &mut pred,
        NoiseKind::Gaussian,
        cfg.noise,
        cfg.seed.wrapping_add(1),
    );

    let n = cfg.points;
    let (t, cd) = time_best_of("cd", cfg.reps, || chamfer(&pred, &gt));
    timings.push(Timing {
        name: format!("cd {n}x{n}"),
        ..t
    });
    let (t, pm) = time_best_of("p2m", cfg.reps, || p2m(&pred, &mesh));
    timings.push(Timing {
        name: format!("p2m {n} pts x {} faces", mesh.faces.len()),
        ..t
    });
    let ucfg = UniformityConfig::default();
    let (t, u) = time_best_of("uni", cfg.reps, || uniformity(&pred, &gt, &ucfg));
    timings.push(Timing {
        name: format!("uni {n} vs {n}"),
        ..t
    });
    let (t, _) = time_best_of("evaluate", cfg.reps, || {
        evaluate(&pred, &gt, Some(&mesh), &ucfg)
    });
    timings.push(Timing {
        name: "evaluate (cd+hausdorff+uni+p2m)".into(),
        ..t
    });
    Ok(MetricsBench {
        points: n,
        faces: mesh.faces.len(),
        threads: rayon::current_num_threads(),
        timings,
        cd: cd?,
        p2m: pm?,
        uni: u?.uni,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_bench_runs_and_reports_sane_values() {
        let cfg = MetricsBenchConfig {
            points: 3000,
            reps: 1,
            ..Default::default()
        };
        let r = run(&gpcd_core::geometry::primitives::icosphere(2.0, 3), &cfg).unwrap();
        assert_eq!(r.timings.len(), 5);
        assert!(
            r.timings
                .iter()
                .all(|t| t.best_s >= 0.0 && t.best_s <= t.median_s)
        );
        // 2 % noise: P2M's points→mesh half ≈ 3·0.02²·(normal share) — order 1e-4..1e-3.
        assert!(r.p2m > 1e-4 && r.p2m < 2e-3, "{r:?}");
        assert!(r.cd > r.p2m * 0.5, "{r:?}");
        assert!(run(&TriMesh::default(), &cfg).is_err());
    }
}
