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

/// Two independent pipelines agree: our Poisson-disk sampling + 2 % Gaussian noise on each
/// PU-Net test mesh scores the same CD and P2M as the published noisy inputs against their
/// GT (score-denoise data, read at run time from $PUNET_DIR or /work/data/PointCloudDenoise-data;
/// skipped when absent).
#[test]
fn matches_published_punet_noisy_inputs() {
    let root = std::path::PathBuf::from(
        std::env::var("PUNET_DIR").unwrap_or_else(|_| "/work/data/PointCloudDenoise-data".into()),
    );
    let meshes = root.join("PUNet/meshes/test");
    let Ok(dir) = std::fs::read_dir(&meshes) else {
        eprintln!(
            "SKIP matches_published_punet_noisy_inputs: {} not found",
            meshes.display()
        );
        return;
    };
    let mut shapes: Vec<String> = dir
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            e.file_name()
                .to_str()?
                .strip_suffix(".off")
                .map(String::from)
        })
        .collect();
    shapes.sort();
    let cfg = UniformityConfig::default();
    let (mut ours, mut theirs) = ((0.0, 0.0), (0.0, 0.0));
    let mut n = 0;
    for shape in &shapes {
        let noisy = root.join(format!("examples/PUNet_10000_poisson_0.02/{shape}.xyz"));
        let gt = root.join(format!("PUNet/pointclouds/test/10000_poisson/{shape}.xyz"));
        if !noisy.exists() || !gt.exists() {
            continue;
        }
        let mesh = gpcd::io::read_mesh(&meshes.join(format!("{shape}.off"))).unwrap();
        let noisy = gpcd::io::read_cloud(&noisy).unwrap().xyz;
        let gt = gpcd::io::read_cloud(&gt).unwrap().xyz;
        let pub_r = evaluate(&noisy, &gt, Some(&mesh), &cfg).unwrap();

        let unit = mesh.transformed(&mesh.unit_sphere().unwrap());
        let our_gt = poisson_disk(&unit, 10_000, 1).unwrap();
        let mut pred = our_gt.clone();
        add_noise(&mut pred, NoiseKind::Gaussian, 0.02, 2);
        let our_r = evaluate(&pred, &our_gt, Some(&unit), &cfg).unwrap();

        let (pc, pp) = (pub_r.cd, pub_r.p2m.unwrap());
        let (oc, op) = (our_r.cd, our_r.p2m.unwrap());
        assert!(
            (oc / pc - 1.0).abs() < 0.1,
            "{shape}: CD ours {oc} vs published {pc}"
        );
        assert!(
            (op / pp - 1.0).abs() < 0.1,
            "{shape}: P2M ours {op} vs published {pp}"
        );
        ours = (ours.0 + oc, ours.1 + op);
        theirs = (theirs.0 + pc, theirs.1 + pp);
        n += 1;
    }
    if n == 0 {
        eprintln!("SKIP matches_published_punet_noisy_inputs: no noisy inputs found");
        return;
    }
    assert!(
        (ours.0 / theirs.0 - 1.0).abs() < 0.05,
        "mean CD {ours:?} vs {theirs:?}"
    );
    assert!(
        (ours.1 / theirs.1 - 1.0).abs() < 0.05,
        "mean P2M {ours:?} vs {theirs:?}"
    );
}
