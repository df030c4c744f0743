//! The noise and return model: statistics along the ray, per-laser bias, the drop rule,
//! mirrors, mixed pixels, dropouts and the structured-light quantisation.

mod common;
use common::*;
use gpcd_core::geometry::primitives::{cuboid, icosphere};
use replay_data_gen::noise::{BiasSpec, MixedPixels, NoiseSpec, ReflectivityRule};
use replay_data_gen::sensor::{SensorKind, SensorSpec, StructuredLightSpec};
use replay_data_gen::sim::{RETURN_GHOST, RETURN_MIXED, Simulator};

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

/// Measured minus true range, and the radial check, for every return of `s`.
fn range_errors(s: &replay_data_gen::Scan, origin: [f64; 3]) -> Vec<f64> {
    (0..s.len())
        .map(|i| {
            let (c, n) = (s.clean[i], s.noisy[i]);
            let dc = dist(c, origin);
            let dn = dist(n, origin);
            // Radial: the noisy point lies on the ray through the clean point.
            let u = [
                (c[0] as f64 - origin[0]) / dc,
                (c[1] as f64 - origin[1]) / dc,
                (c[2] as f64 - origin[2]) / dc,
            ];
            let along = (n[0] as f64 - origin[0]) * u[0]
                + (n[1] as f64 - origin[1]) * u[1]
                + (n[2] as f64 - origin[2]) * u[2];
            assert!((along - dn).abs() < 1e-4, "noise is not along the ray");
            assert!((s.range[i] as f64 - dn).abs() < 1e-3);
            dn - dc
        })
        .collect()
}

#[test]
fn gaussian_noise_along_the_ray_has_the_configured_sigma() {
    let scene = scene_of(&[(icosphere(10.0, 3), "plaster")], &[]);
    let mut spec = lidar(&[-20.0, -10.0, 0.0, 10.0, 20.0], (0.0, 360.0, 0.1), 120.0);
    spec.noise = NoiseSpec {
        sigma: 0.05,
        mu: 0.01,
        ..NoiseSpec::default()
    };
    let sim = Simulator::new(&scene, spec, standing([0.0; 3], 11)).unwrap();
    let s = sim.scan(0).unwrap();
    let e = range_errors(&s, [0.0; 3]);
    let n = e.len() as f64;
    assert_eq!(e.len(), 5 * 3600);
    let (m, sd) = mean_std(&e);
    // Standard errors: 0.05/√18000 = 3.7e-4 for the mean; σ/√(2n) = 2.6e-4 for σ.
    assert!((m - 0.01).abs() < 4.0 * 0.05 / n.sqrt(), "mean {m}");
    assert!(
        (sd - 0.05).abs() < 4.0 * 0.05 / (2.0 * n).sqrt(),
        "sigma {sd}"
    );
    // Gaussian: ≈ 68.3 % within one σ of the mean.
    let within = e.iter().filter(|x| (*x - 0.01).abs() < 0.05).count() as f64 / n;
    assert!((within - 0.6827).abs() < 0.015, "{within}");
}

#[test]
fn per_laser_bias_fixed_and_redrawn() {
    let scene = scene_of(&[(icosphere(10.0, 3), "plaster")], &[]);
    let elev = [-15.0, -5.0, 5.0, 15.0];
    let mut spec = lidar(&elev, (0.0, 360.0, 0.5), 120.0);
    spec.noise = NoiseSpec {
        sigma: 0.01,
        bias: BiasSpec::Fixed {
            values: vec![0.1, -0.05, 0.0, 0.2],
        },
        ..NoiseSpec::default()
    };
    let sim = Simulator::new(&scene, spec.clone(), standing([0.0; 3], 5)).unwrap();
    for k in 0..2 {
        let s = sim.scan(k).unwrap();
        let e = range_errors(&s, [0.0; 3]);
        for (laser, want) in [0.1, -0.05, 0.0, 0.2].into_iter().enumerate() {
            let l: Vec<f64> = e.iter().skip(laser).step_by(4).copied().collect();
            let (m, _) = mean_std(&l);
            assert!((m - want).abs() < 0.002, "frame {k} laser {laser}: {m}");
        }
    }
    // Redrawn per frame: Gaussian with σ_bias; the per-laser means change between frames and
    // over many lasers and frames spread with σ_bias.
    for bias in [
        BiasSpec::Gaussian {
            mu: 0.0,
            sigma: 0.078,
        },
        BiasSpec::Laplace {
            mu: 0.0,
            sigma: 0.078,
        },
    ] {
        let laplace = matches!(bias, BiasSpec::Laplace { .. });
        let elev: Vec<f64> = (0..64).map(|i| -30.0 + i as f64 * 0.9).collect();
        let mut spec = lidar(&elev, (0.0, 360.0, 30.0), 120.0);
        spec.noise = NoiseSpec {
            bias,
            ..NoiseSpec::default()
        };
        let sim = Simulator::new(&scene, spec, standing([0.0; 3], 9)).unwrap();
        let mut draws = Vec::new();
        let mut first = Vec::new();
        for k in 0..40 {
            let s = sim.scan(k).unwrap();
            let e = range_errors(&s, [0.0; 3]);
            // σ = 0: every ray of a laser carries exactly its bias.
            let b: Vec<f64> = (0..64).map(|l| e[l]).collect();
            assert!((e[64 + 3] - b[3]).abs() < 1e-4);
            if k == 0 {
                first = b.clone();
            }
            draws.extend(b);
        }
        assert_ne!(first, draws[64..128].to_vec(), "redrawn each frame");
        let (m, sd) = mean_std(&draws);
        // Laplace(b): std = √2·b.
        let want = if laplace { 0.078 * 2f64.sqrt() } else { 0.078 };
        assert!(m.abs() < 0.02, "mean {m}");
        assert!((sd - want).abs() / want < 0.12, "std {sd} vs {want}");
    }
}

#[test]
fn reflectivity_drop_rule_beyond_fifty_metres() {
    // min_refl(d) = 0.1 + 0.01 (d − 50): reflectivity 0.2 survives up to 60 m.
    let dark = material("dark", 0.2, false);
    let faint = material("faint", 0.01, false);
    let rule = ReflectivityRule {
        distance: 50.0,
        limit: 0.1,
        slope: 0.01,
    };
    let cases = [
        (40.0, "faint", true), // closer than 50 m: always kept
        (55.0, "dark", true),
        (58.0, "dark", true),
        (62.0, "dark", false),
        (80.0, "dark", false),
        (52.0, "faint", false),
    ];
    for (radius, mat, kept) in cases {
        let scene = scene_of(
            &[(icosphere(radius, 3), mat)],
            &[dark.clone(), faint.clone()],
        );
        let mut spec = lidar(&[0.0], (0.0, 360.0, 1.0), 120.0);
        spec.noise.reflectivity = Some(rule.clone());
        let sim = Simulator::new(&scene, spec, standing([0.0; 3], 1)).unwrap();
        let s = sim.scan(0).unwrap();
        assert_eq!(s.len(), if kept { 360 } else { 0 }, "r {radius} {mat}");
    }
}

#[test]
fn dropouts_remove_the_configured_fraction() {
    let scene = scene_of(&[(icosphere(10.0, 2), "plaster")], &[]);
    let mut spec = lidar(&[-10.0, 0.0, 10.0], (0.0, 360.0, 0.1), 120.0);
    spec.noise.dropout = 0.2;
    let sim = Simulator::new(&scene, spec, standing([0.0; 3], 4)).unwrap();
    let s = sim.scan(0).unwrap();
    let kept = s.len() as f64 / 10800.0;
    // Binomial: sd = √(0.16/10800) = 0.0038.
    assert!((kept - 0.8).abs() < 0.016, "{kept}");
}

#[test]
fn mirrors_make_ghosts_along_the_original_ray() {
    // A mirror plane x = 2 (facing −x) and a wall at y = 3 hit after reflection: a ray at
    // azimuth 45° reaches the mirror at (2, 2), reflects to (1, 3): path 2√2 + √2 = 3√2.
    let mirror = at(cuboid([0.01, 20.0, 20.0]), [2.01, 0.0, 0.0]);
    let wall = at(cuboid([20.0, 0.01, 20.0]), [0.0, 3.01, 0.0]);
    let glassy = material("silver", 0.9, true);
    let scene = scene_of(&[(mirror, "silver"), (wall, "plaster")], &[glassy]);
    let mut spec = lidar(&[0.0], (45.0, 45.0 + 1e-6, 1.0), 120.0);
    for ghosts in [false, true] {
        spec.noise.mirror_ghosts = ghosts;
        let sim = Simulator::new(&scene, spec.clone(), standing([0.0; 3], 1)).unwrap();
        let s = sim.scan(0).unwrap();
        assert_eq!(s.len(), 1);
        if ghosts {
            assert_eq!(s.return_type[0], RETURN_GHOST);
            assert!(
                (s.range[0] as f64 - 3.0 * 2f64.sqrt()).abs() < 1e-3,
                "{}",
                s.range[0]
            );
            assert_eq!(s.object_id[0], 2, "the ghost carries the wall's id");
            let p = s.clean[0];
            assert!(
                (p[0] - 3.0).abs() < 1e-3 && (p[1] - 3.0).abs() < 1e-3,
                "{p:?}"
            );
        } else {
            assert!((s.range[0] as f64 - 2.0 * 2f64.sqrt()).abs() < 1e-3);
            assert_eq!(s.object_id[0], 1);
        }
    }
}

#[test]
fn mixed_pixels_appear_at_depth_edges_only() {
    // A near box (x = 5) covering y < 0, a far wall at x = 20: the edge is at azimuth 0.
    let near = at(cuboid([0.5, 10.0, 10.0]), [5.5, -10.0, 0.0]);
    let far = at(cuboid([0.5, 50.0, 50.0]), [20.5, 0.0, 0.0]);
    let scene = scene_of(&[(near, "plaster"), (far, "plaster")], &[]);
    let mut spec = lidar(&[0.0], (-10.0, 10.0, 0.05), 120.0);
    spec.noise.mixed_pixels = Some(MixedPixels {
        divergence_mrad: 3.0,
        edge_threshold: 0.5,
    });
    let sim = Simulator::new(&scene, spec, standing([0.0; 3], 1)).unwrap();
    let s = sim.scan(0).unwrap();
    let mixed: Vec<usize> = (0..s.len())
        .filter(|&i| s.return_type[i] == RETURN_MIXED)
        .collect();
    assert!(!mixed.is_empty());
    for &i in &mixed {
        // Only within the beam half-angle (1.5 mrad) of the edge, with a range in between.
        assert!((s.azimuth[i] as f64).abs() < 1.6e-3, "{}", s.azimuth[i]);
        assert!(s.range[i] > 5.5 && s.range[i] < 19.5, "{}", s.range[i]);
    }
    let normal = s.len() - mixed.len();
    assert!(normal > 390);
}

#[test]
fn structured_light_quantises_disparity_and_casts_shadows() {
    let c = tof(64, 48, 50.0, 6.0, false).camera.unwrap();
    let sl = StructuredLightSpec {
        baseline: 0.075,
        disparity_step_px: 0.125,
        disparity_sigma_px: 0.0,
        window: 9,
        window_min_fraction: 0.6,
        inlier_px: 1.0,
    };
    let spec = SensorSpec {
        kind: SensorKind::StructuredLight,
        camera: Some(c.clone()),
        structured_light: Some(sl),
        ..tof(64, 48, 50.0, 6.0, false)
    };
    let (fx, _) = SensorSpec::focal_px(&c);
    let fb = fx * 0.075;
    // A wall at depth 2.345 m: quantised depths fb / (k/8).
    let wall = at(cuboid([0.05, 20.0, 20.0]), [2.395, 0.0, 0.0]);
    let scene = scene_of(&[(wall.clone(), "plaster")], &[]);
    let sim = Simulator::new(&scene, spec.clone(), standing([0.0; 3], 1)).unwrap();
    let s = sim.scan(0).unwrap();
    assert_eq!(s.len(), 64 * 48);
    assert!(s.returns() > 64 * 48 / 2);
    let depth_q = |i: usize| s.noisy[i][0] as f64; // x is depth for a camera looking along +x
    for i in (0..s.len()).filter(|&i| s.noisy[i][0].is_finite()) {
        let q = fb / depth_q(i);
        assert!(
            (q * 8.0 - (q * 8.0).round()).abs() < 1e-3,
            "disparity {q} not on 1/8 px"
        );
        assert!((depth_q(i) - 2.345).abs() < 2.345 * 2.345 / fb * 0.0625 + 1e-4);
        assert!((s.clean[i][0] as f64 - 2.345).abs() < 1e-4);
    }
    // A pole in front of the wall: the projector (to the right, −y) leaves a shadow on the
    // wall to the pole's left (+y side) that the camera sees but the projector does not light.
    let pole = at(cuboid([0.03, 0.03, 5.0]), [1.0, 0.0, 0.0]);
    let scene2 = scene_of(&[(wall, "plaster"), (pole, "plaster")], &[]);
    let sim2 = Simulator::new(&scene2, spec, standing([0.0; 3], 1)).unwrap();
    let s2 = sim2.scan(0).unwrap();
    assert!(
        s2.returns() < s.returns(),
        "shadow and pole edges invalidate pixels"
    );
    let row = 24 * 64;
    let centre =
        (0..64).filter(|&u| s2.object_id[row + u] == 1 && s2.noisy[row + u][0].is_finite());
    assert!(centre.count() > 20);
}
