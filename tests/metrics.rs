//! Cross-module closed forms: noise models measured through the metrics.

use gpcd::geometry::primitives::plane;
use gpcd::geometry::sampling::{poisson_disk, sample_area_weighted};
use gpcd::metrics::{UniformityConfig, evaluate, p2m_parts};
use gpcd::noise::{NoiseKind, add_noise};

/// Points on the plane z = 0 away from its border, so noise never pushes a point past an edge.
fn interior_plane_sample(n: usize, seed: u64) -> (gpcd::geometry::TriMesh, Vec<[f32; 3]>) {
    let mesh = plane(2.0, 20);
    let (pts, _) = sample_area_weighted(&mesh, n, seed).unwrap();
    let pts = pts
        .into_iter()
        .filter(|p| p[0].abs() < 0.8 && p[1].abs() < 0.8)
        .collect();
    (mesh, pts)
}

#[test]
fn point_to_plane_distance_is_the_noise_z_variance() {
    // Distance to the plane is |z|, so the points→mesh half of P2M is E[z²] = Σ_zz:
    // s² (gaussian, anisotropic), 2s² (laplace), s²/5 (discrete, uniform ball), 0 (x only).
    let s = 0.01f32;
    let s2 = (s as f64).powi(2);
    let (mesh, clean) = interior_plane_sample(300_000, 1);
    for (kind, zz, tol) in [
        (NoiseKind::Gaussian, 1.0, 0.02),
        (NoiseKind::Anisotropic, 1.0, 0.02),
        (NoiseKind::Laplace, 2.0, 0.05),
        (NoiseKind::Discrete, 0.2, 0.01),
        (NoiseKind::Uniform, 0.2, 0.01),
        (NoiseKind::Unidirectional, 0.0, 1e-9),
    ] {
        let mut pts = clean.clone();
        add_noise(&mut pts, kind, s, 7);
        let parts = p2m_parts(&pts, &mesh).unwrap();
        let got = parts.point_to_mesh / s2;
        assert!(
            (got - zz).abs() < tol,
            "{kind:?}: E[z²]/s² = {got}, expected {zz}"
        );
    }
}

#[test]
fn noisier_predictions_score_worse_on_every_metric() {
    let mesh = gpcd::geometry::primitives::icosphere(1.0, 4);
    let gt = poisson_disk(&mesh, 10_000, 3).unwrap();
    let cfg = UniformityConfig::default();
    let mut last: Option<gpcd::metrics::EvalReport> = None;
    for level in [0.005f32, 0.01, 0.02, 0.03] {
        let mut pred = gt.clone();
        add_noise(&mut pred, NoiseKind::Gaussian, level, 4);
        let r = evaluate(&pred, &gt, Some(&mesh), &cfg).unwrap();
        if let Some(prev) = &last {
            assert!(r.cd > prev.cd, "{level}: {r:?} vs {prev:?}");
            assert!(r.p2m > prev.p2m, "{level}: {r:?} vs {prev:?}");
            assert!(r.uni > prev.uni, "{level}: {r:?} vs {prev:?}");
            assert!(r.hausdorff > prev.hausdorff, "{level}: {r:?} vs {prev:?}");
        }
        last = Some(r);
    }
}
