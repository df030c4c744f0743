//! Classical methods on scenes with known ground truth: noise reduction (Chamfer distance),
//! edge sharpness against plain Laplacian smoothing, outlier recall/precision, uniformity.
//!
//! Every scene is generated here from closed-form surfaces with fixed seeds, so the tests
//! need no shared assets. Numbers are printed (`--nocapture`) so failures are diagnosable.

use gpcd::denoise::classical::{Bilateral, Jet, RadiusOutliers, Resample, StatisticalOutliers};
use gpcd::denoise::laplacian::Laplacian;
use gpcd::denoise::{Denoiser, Engine, EngineConfig};
use gpcd::geometry::Point3;
use gpcd::model::registry::{self, MethodSpec};
use gpcd::util::Rng;

/// Chamfer distance (squared, both directions, no ½) in the given frame.
fn chamfer(a: &[Point3], b: &[Point3]) -> f64 {
    gpcd::metrics::chamfer(a, b).unwrap()
}

fn add_noise(points: &[Point3], sigma: f64, seed: u64) -> Vec<Point3> {
    let mut r = Rng::new(seed);
    points
        .iter()
        .map(|p| {
            [
                p[0] + (sigma * r.normal()) as f32,
                p[1] + (sigma * r.normal()) as f32,
                p[2] + (sigma * r.normal()) as f32,
            ]
        })
        .collect()
}

fn plane(n: usize, seed: u64) -> Vec<Point3> {
    let mut r = Rng::new(seed);
    (0..n)
        .map(|_| [r.range(-1.0, 1.0) as f32, r.range(-1.0, 1.0) as f32, 0.0])
        .collect()
}

fn sphere(n: usize, seed: u64) -> Vec<Point3> {
    let mut r = Rng::new(seed);
    (0..n)
        .map(|_| {
            let u = r.unit_vector();
            [u[0] as f32, u[1] as f32, u[2] as f32]
        })
        .collect()
}

/// Uniform samples on the surface of the cube [-1, 1]³.
fn cube(n: usize, seed: u64) -> Vec<Point3> {
    let mut r = Rng::new(seed);
    (0..n)
        .map(|_| {
            let face = r.below(6);
            let (a, s) = (face / 2, if face.is_multiple_of(2) { -1.0 } else { 1.0 });
            let mut p = [r.range(-1.0, 1.0) as f32, r.range(-1.0, 1.0) as f32, 0.0];
            p.swap(a, 2);
            p[a] = s;
            p
        })
        .collect()
}

/// Exact distance from `p` to the surface of the cube [-1, 1]³.
fn cube_surface_distance(p: Point3) -> f64 {
    let q = p.map(|c| c.abs() as f64 - 1.0);
    if q.iter().all(|&c| c <= 0.0) {
        -q.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    } else {
        q.iter().map(|c| c.max(0.0).powi(2)).sum::<f64>().sqrt()
    }
}

/// Distance from a point on the cube's surface to the nearest of its 12 edges.
fn cube_edge_distance(p: Point3) -> f64 {
    let a = p.map(|c| 1.0 - c.abs() as f64);
    // On an edge two coordinates are ±1: distance to the edge along the face is the second
    // smallest of the gaps (the smallest is 0 on the face itself).
    let mut g = a;
    g.sort_by(f64::total_cmp);
    g[1]
}

fn run(d: &dyn Denoiser, pts: &[Point3]) -> Vec<Point3> {
    let out = Engine::run(d, pts, &EngineConfig::default()).unwrap();
    assert_eq!(out.points.len(), pts.len());
    assert_eq!(out.report.cut_tiles, 0);
    out.points
}

#[test]
fn bilateral_and_jet_reduce_chamfer_on_noisy_plane_and_sphere() {
    // 10K points, noise σ = 2 % of the shape's radius (plane: half-width 1; sphere: radius 1).
    for (name, clean, gt) in [
        ("plane", plane(10_000, 1), plane(20_000, 2)),
        ("sphere", sphere(10_000, 3), sphere(20_000, 4)),
    ] {
        let noisy = add_noise(&clean, 0.02, 5);
        let cd_noisy = chamfer(&noisy, &gt);
        let cd_clean = chamfer(&clean, &gt);
        let methods: [(&str, Box<dyn Denoiser>); 3] = [
            ("bilateral", Box::new(Bilateral::default())),
            ("jet", Box::new(Jet::default())),
            ("laplacian", Box::new(Laplacian::default())),
        ];
        for (m, d) in methods {
            let cd = chamfer(&run(d.as_ref(), &noisy), &gt);
            eprintln!(
                "{name:6} {m:9} CD {cd:.3e} (noisy {cd_noisy:.3e}, clean sample {cd_clean:.3e})"
            );
            if m != "laplacian" {
                // Most of the noise's share of the CD is removed.
                let noise_part = cd_noisy - cd_clean;
                assert!(
                    cd - cd_clean < 0.4 * noise_part,
                    "{name} {m}: CD {cd:.3e} vs noisy {cd_noisy:.3e}, clean {cd_clean:.3e}"
                );
            }
        }
    }
}

/// Mean distance to the true cube surface of the points whose clean origin lies at a
/// distance in `[lo, hi)` from the nearest cube edge.
fn band_error(clean: &[Point3], moved: &[Point3], lo: f64, hi: f64) -> (f64, usize) {
    let (mut s, mut n) = (0.0, 0usize);
    for (c, m) in clean.iter().zip(moved) {
        let e = cube_edge_distance(*c);
        if e >= lo && e < hi {
            s += cube_surface_distance(*m);
            n += 1;
        }
    }
    (s / n as f64, n)
}

/// Sharpness: on a noisy cube (24K points, spacing ≈ 0.032, noise σ = 0.01), the mean
/// distance to the true surface of points that started within 0.04 of an edge (≈ 1.3
/// spacings: where smoothing rounds the edge) must be clearly below plain Laplacian's, while
/// the method still denoises the flat parts (points ≥ 0.2 from any edge).
#[test]
fn bilateral_and_jet_keep_cube_edges_sharper_than_laplacian() {
    let clean = cube(24_000, 7);
    let noisy = add_noise(&clean, 0.01, 8);
    let edge = |m: &[Point3]| band_error(&clean, m, 0.0, 0.04);
    let flat = |m: &[Point3]| band_error(&clean, m, 0.2, 1.0).0;
    let (e_noisy, n_band) = edge(&noisy);
    let f_noisy = flat(&noisy);
    let lap = run(&Laplacian::default(), &noisy);
    let (e_lap, f_lap) = (edge(&lap).0, flat(&lap));
    eprintln!(
        "edge band ({n_band} points) / flat: noisy {e_noisy:.4e} / {f_noisy:.4e}, \
         laplacian {e_lap:.4e} / {f_lap:.4e}"
    );
    for (m, d) in [
        (
            "bilateral",
            Box::new(Bilateral::default()) as Box<dyn Denoiser>,
        ),
        ("jet", Box::new(Jet::default())),
    ] {
        let out = run(d.as_ref(), &noisy);
        let (e, f) = (edge(&out).0, flat(&out));
        eprintln!("{m}: edge band {e:.4e}, flat {f:.4e}");
        assert!(
            e < 0.85 * e_lap,
            "{m}: edge {e:.4e} vs laplacian {e_lap:.4e}"
        );
        assert!(
            f < 0.5 * f_noisy,
            "{m}: flat {f:.4e} vs noisy {f_noisy:.4e}"
        );
    }
}

/// A sphere with 3 % injected outliers: uniform in the box [-1.5, 1.5]³ but at least 0.1
/// from the surface. Returns the points and which are outliers.
fn sphere_with_outliers(seed: u64) -> (Vec<Point3>, Vec<bool>) {
    let mut pts = add_noise(&sphere(10_000, seed), 0.005, seed + 1);
    let mut truth = vec![false; pts.len()];
    let mut r = Rng::new(seed + 2);
    while truth.iter().filter(|&&t| t).count() < 300 {
        let p = [0, 1, 2].map(|_| r.range(-1.5, 1.5) as f32);
        let norm = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if (norm - 1.0).abs() > 0.1 {
            // Interleave so outliers are spread over the index range (and over tiles).
            let at = r.below(pts.len() + 1);
            pts.insert(at, p);
            truth.insert(at, true);
        }
    }
    (pts, truth)
}

fn recall_precision(flags: &[bool], truth: &[bool]) -> (f64, f64) {
    let tp = flags.iter().zip(truth).filter(|(f, t)| **f && **t).count() as f64;
    let fl = flags.iter().filter(|f| **f).count() as f64;
    let tr = truth.iter().filter(|t| **t).count() as f64;
    (tp / tr, if fl > 0.0 { tp / fl } else { 0.0 })
}

#[test]
fn outlier_flagging_finds_injected_outliers_without_moving_points() {
    let (pts, truth) = sphere_with_outliers(11);
    for (m, d) in [
        (
            "outlier-stat",
            Box::new(StatisticalOutliers::default()) as Box<dyn Denoiser>,
        ),
        ("outlier-radius", Box::new(RadiusOutliers::default())),
    ] {
        let out = Engine::run(d.as_ref(), &pts, &EngineConfig::default()).unwrap();
        assert!(out.points == pts, "{m} must not move points");
        let (recall, precision) = recall_precision(&out.flags, &truth);
        eprintln!("{m}: recall {recall:.4}, precision {precision:.4}");
        assert!(recall >= 0.95, "{m}: recall {recall}");
        assert!(precision >= 0.8, "{m}: precision {precision}");
    }
    // An explicit radius is in the cloud's units: the same cloud ×10 with radius ×10 flags
    // the same points.
    let big: Vec<Point3> = pts.iter().map(|p| p.map(|c| c * 10.0)).collect();
    let flags = |r: f64, p: &[Point3]| {
        let d = RadiusOutliers {
            radius: Some(r),
            min_neighbours: 4,
        };
        Engine::run(&d, p, &EngineConfig::default()).unwrap().flags
    };
    let small = flags(0.08, &pts);
    assert_eq!(small, flags(0.8, &big));
    let (recall, _) = recall_precision(&small, &truth);
    assert!(recall >= 0.95, "explicit radius: recall {recall}");
}

/// Coefficient of variation of nearest-neighbour distances: a uniformity proxy (0 for a
/// perfect lattice, ≈ 0.52 for a 2-D Poisson process).
fn nn_cv(pts: &[Point3]) -> f64 {
    let nb = gpcd::geometry::knn::knn_self(pts, 1, false);
    let d: Vec<f64> = nb.dist2.iter().map(|&x| (x as f64).sqrt()).collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64;
    var.sqrt() / mean
}

/// Mean |‖p‖ − 1|: distance to the unit sphere.
fn sphere_error(pts: &[Point3]) -> f64 {
    pts.iter()
        .map(|p| (((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) as f64).sqrt() - 1.0).abs())
        .sum::<f64>()
        / pts.len() as f64
}

#[test]
fn resample_makes_points_more_uniform_keeps_the_count_and_denoises() {
    let noisy = add_noise(&sphere(10_000, 22), 0.01, 23);
    let jet = run(&Jet::default(), &noisy);
    let out = run(&Resample::default(), &noisy);
    let (cv_in, cv_jet, cv_out) = (nn_cv(&noisy), nn_cv(&jet), nn_cv(&out));
    let (e_in, e_jet, e_out) = (sphere_error(&noisy), sphere_error(&jet), sphere_error(&out));
    eprintln!(
        "resample: NN-distance CV {cv_in:.3} -> {cv_out:.3} (jet alone {cv_jet:.3}); \
         surface error {e_in:.2e} -> {e_out:.2e} (jet alone {e_jet:.2e})"
    );
    assert_eq!(out.len(), noisy.len());
    assert!(cv_out < 0.5 * cv_in, "CV {cv_in} -> {cv_out}");
    assert!(cv_out < 0.5 * cv_jet, "CV after jet {cv_jet} -> {cv_out}");
    // Spreading along the surface must not undo the denoising.
    assert!(
        e_out < 0.5 * e_in && e_out <= 1.1 * e_jet,
        "{e_in} {e_jet} {e_out}"
    );
}

#[test]
fn length_parameters_are_in_the_clouds_units() {
    // The same cloud at two scales with parameters scaled alike gives the same result, scaled.
    let noisy = add_noise(&sphere(4000, 31), 0.02, 32);
    let big: Vec<Point3> = noisy.iter().map(|p| p.map(|c| c * 100.0)).collect();
    let cases = [
        (
            "bilateral",
            "sigma_d=0.04,sigma_n=0.02",
            "sigma_d=4,sigma_n=2",
        ),
        ("jet", "max_radius=0.1", "max_radius=10"),
        ("resample", "h=0.08,iterations=3", "h=8,iterations=3"),
    ];
    let spec = |name: &str, params: &str| MethodSpec {
        name: name.into(),
        weights: None,
        params: params
            .split(',')
            .map(|kv| {
                let (k, v) = kv.split_once('=').unwrap();
                (k.to_string(), v.to_string())
            })
            .collect(),
    };
    let mean_diff = |a: &[Point3], b: &[Point3], scale: f32| {
        a.iter()
            .zip(b)
            .map(|(p, q)| {
                (0..3)
                    .map(|k| (p[k] * scale - q[k]).abs() as f64)
                    .sum::<f64>()
            })
            .sum::<f64>()
            / a.len() as f64
    };
    for (name, small_p, big_p) in cases {
        let a = run(
            registry::build(&spec(name, small_p)).unwrap().as_ref(),
            &noisy,
        );
        let b = run(registry::build(&spec(name, big_p)).unwrap().as_ref(), &big);
        // The parameters matter: a 10× smaller length changes the result.
        let c = run(
            registry::build(&spec(name, &small_p.replace("0.", "0.0")))
                .unwrap()
                .as_ref(),
            &noisy,
        );
        let scaled = mean_diff(&a, &b, 100.0) / 100.0;
        let changed = mean_diff(&a, &c, 1.0);
        eprintln!(
            "{name}: mean |scaled run − run| {scaled:.2e}, effect of the length {changed:.2e}"
        );
        assert!(changed > 1e-4, "{name}: parameters had no effect");
        assert!(scaled < 0.01 * changed, "{name}: {scaled} vs {changed}");
    }
}

#[test]
fn registry_builds_classical_methods_and_rejects_bad_parameters() {
    for name in [
        "bilateral",
        "jet",
        "outlier-stat",
        "outlier-radius",
        "resample",
    ] {
        let d = registry::build(&MethodSpec::named(name)).unwrap();
        assert_eq!(d.name(), name);
        assert!(registry::METHODS.iter().any(|m| m.0 == name));
    }
    let bad = |name: &str, k: &str, v: &str| {
        let spec = MethodSpec {
            name: name.into(),
            weights: None,
            params: vec![(k.into(), v.into())],
        };
        registry::build(&spec).err().map(|e| e.to_string())
    };
    for (name, k, v) in [
        ("bilateral", "sigma_d", "-1"),
        ("bilateral", "sigma_n", "nan"),
        ("bilateral", "sigma", "0.1"),
        ("bilateral", "k", "1"),
        ("jet", "degree", "3"),
        ("jet", "k", "abc"),
        ("outlier-radius", "radius", "0"),
        ("outlier-radius", "min_neighbours", "0"),
        ("resample", "mu", "0.7"),
        ("resample", "h", "inf"),
        ("resample", "denoise", "median"),
    ] {
        let e = bad(name, k, v).unwrap_or_else(|| panic!("{name} {k}={v} was accepted"));
        assert!(e.contains(k), "{e}");
    }
}

#[test]
fn degenerate_inputs_pass_through() {
    for name in [
        "bilateral",
        "jet",
        "outlier-stat",
        "outlier-radius",
        "resample",
    ] {
        let d = registry::build(&MethodSpec::named(name)).unwrap();
        // Empty cloud.
        let out = Engine::run(d.as_ref(), &[], &EngineConfig::default()).unwrap();
        assert!(out.points.is_empty());
        // Fewer points than the neighbourhood: returned unchanged.
        let few: Vec<Point3> = (0..5).map(|i| [i as f32, 0.0, 0.0]).collect();
        let out = Engine::run(d.as_ref(), &few, &EngineConfig::default()).unwrap();
        assert_eq!(out.points, few, "{name}");
        // NaN points pass through, the rest is processed; all-duplicate clouds stay finite.
        let mut pts = add_noise(&plane(2000, 41), 0.01, 42);
        pts[7] = [f32::NAN, 0.0, 0.0];
        pts[8] = [0.0, f32::INFINITY, 0.0];
        pts.extend(std::iter::repeat_n([0.25f32, 0.25, 0.0], 300));
        let out = Engine::run(d.as_ref(), &pts, &EngineConfig::default()).unwrap();
        assert!(
            out.points[7][0].is_nan() && out.points[8][1].is_infinite(),
            "{name}"
        );
        assert_eq!(out.report.skipped_nonfinite, 2);
        assert!(
            out.points
                .iter()
                .enumerate()
                .all(|(i, p)| i == 7 || i == 8 || p.iter().all(|c| c.is_finite())),
            "{name} produced non-finite points"
        );
    }
}

#[test]
fn a_passed_deadline_returns_the_input_unchanged() {
    use gpcd::denoise::StepControl;
    let pts = add_noise(&sphere(3000, 51), 0.01, 52);
    let cfg = EngineConfig {
        control: StepControl {
            deadline: Some(std::time::Instant::now()),
            max_steps: None,
        },
        ..EngineConfig::default()
    };
    for name in [
        "bilateral",
        "jet",
        "outlier-stat",
        "outlier-radius",
        "resample",
    ] {
        let d = registry::build(&MethodSpec::named(name)).unwrap();
        let out = Engine::run(d.as_ref(), &pts, &cfg).unwrap();
        assert!(out.points == pts, "{name} moved points after its deadline");
        assert!(
            out.flags.iter().all(|f| !f),
            "{name} flagged after its deadline"
        );
        assert_eq!(out.report.cut_tiles, out.report.tiles, "{name}");
    }
    // A step cap of 1 runs exactly one resampling-pipeline step: the jet prefilter.
    let capped = EngineConfig {
        control: StepControl {
            deadline: None,
            max_steps: Some(1),
        },
        ..EngineConfig::default()
    };
    let a = Engine::run(&Resample::default(), &pts, &capped).unwrap();
    let b = Engine::run(&Jet::default(), &pts, &EngineConfig::default()).unwrap();
    assert_eq!(a.points, b.points);
    assert_eq!(a.report.cut_tiles, a.report.tiles);
}
