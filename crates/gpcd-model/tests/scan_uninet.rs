//! The tangential UniNet pass of `gpcd-scan` (crates/gpcd-model/src/scan/uniform.rs):
//! moves stay in the surface, stay within their bound, never touch LiDAR sweeps, and make a
//! clumped surface more uniform.

use gpcd_core::geometry::{GridPos, Point3};
use gpcd_core::metrics::uniformity::{UniformityConfig, uniformity};
use gpcd_core::util::Rng;
use gpcd_denoise::{MethodSpec, StepControl};
use gpcd_model::scan::uniform::{TangentialUniNet, local_spacing};
use gpcd_model::scan::{FrameClass, ScanDenoiser};
use gpcd_model::uninet::UniNet;
use std::path::Path;
use std::sync::Arc;

fn shipped_uninet() -> Arc<UniNet> {
    let p = Path::new(gpcd_model::scan::UNINET_WEIGHTS);
    let f = gpcd_model::params::TensorFile::read(p).unwrap();
    Arc::new(UniNet::from_file(&f, p).unwrap())
}

/// A tilted plane (unit normal `n`, through (0, 0, 2) metres) sampled on a `side`² grid of
/// `pitch` metres, each sample pushed in the plane by up to `clump` pitches towards the
/// nearest even grid node (clumps of four), plus in-plane jitter; and the even grid it
/// came from (the uniform truth). Returns (clumped, uniform, n).
fn clumped_plane(
    side: usize,
    pitch: f32,
    clump: f32,
    seed: u64,
) -> (Vec<Point3>, Vec<Point3>, Point3) {
    let n = {
        let v = [0.3f32, -0.2, 1.0];
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        [v[0] / l, v[1] / l, v[2] / l]
    };
    // An in-plane basis.
    let u = {
        let v = [n[2], 0.0, -n[0]];
        let l = (v[0] * v[0] + v[2] * v[2]).sqrt();
        [v[0] / l, 0.0, v[2] / l]
    };
    let w = [
        n[1] * u[2] - n[2] * u[1],
        n[2] * u[0] - n[0] * u[2],
        n[0] * u[1] - n[1] * u[0],
    ];
    let at = |a: f32, b: f32| -> Point3 {
        [
            a * u[0] + b * w[0],
            a * u[1] + b * w[1],
            2.0 + a * u[2] + b * w[2],
        ]
    };
    let mut rng = Rng::new(seed);
    let (mut clumped, mut uniform) = (Vec::new(), Vec::new());
    for i in 0..side {
        for j in 0..side {
            let (a, b) = (i as f32 * pitch, j as f32 * pitch);
            uniform.push(at(a, b));
            // Towards the even node of this 2 × 2 block.
            let (ta, tb) = (
                (i & !1) as f32 * pitch + 0.5 * pitch,
                (j & !1) as f32 * pitch + 0.5 * pitch,
            );
            let ja = rng.range(-0.1, 0.1) as f32 * pitch;
            let jb = rng.range(-0.1, 0.1) as f32 * pitch;
            clumped.push(at(a + clump * (ta - a) + ja, b + clump * (tb - b) + jb));
        }
    }
    (clumped, uniform, n)
}

fn dot(a: Point3, b: Point3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn sub(a: Point3, b: Point3) -> Point3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[test]
fn moves_on_a_plane_are_tangential() {
    let (mut pts, _, n) = clumped_plane(40, 0.01, 0.6, 1);
    let before = pts.clone();
    let pass = TangentialUniNet::new(shipped_uninet(), 1.0, 2, 0.5).unwrap();
    let rep = pass.apply(&mut pts, None, &StepControl::UNLIMITED).unwrap();
    assert_eq!(rep.passes, 2);
    let mut moved = 0;
    for (p, q) in pts.iter().zip(&before) {
        let d = sub(*p, *q);
        let along = dot(d, n).abs();
        // f32 round-off at 2 m: a few µm at most; the pitch is 10 mm.
        assert!(along < 5e-6, "normal component {along} m of a move {d:?}");
        if dot(d, d).sqrt() > 1e-4 {
            moved += 1;
        }
    }
    assert!(
        moved > pts.len() / 4,
        "only {moved} of {} points moved",
        pts.len()
    );
    assert!(rep.max_move > 1e-4, "{rep:?}");
}

#[test]
fn moves_stay_within_the_bound() {
    let (pts0, _, _) = clumped_plane(30, 0.01, 0.6, 2);
    let k = 8;
    let h = local_spacing(&pts0, k);
    let bound = 0.3;
    // Step 1: the network's own moves straddle the bound; step 200: the bound, not the
    // network, limits nearly every move.
    for (step, min_at_bound) in [(1.0f32, 1usize), (200.0, pts0.len() / 2)] {
        let mut pts = pts0.clone();
        let pass = TangentialUniNet::new(shipped_uninet(), step, 3, bound).unwrap();
        pass.apply(&mut pts, None, &StepControl::UNLIMITED).unwrap();
        let (mut at_bound, mut inside) = (0, 0);
        for ((p, q), h) in pts.iter().zip(&pts0).zip(&h) {
            let d = sub(*p, *q);
            let len = dot(d, d).sqrt();
            assert!(
                len <= bound * h * 1.0001 + 1e-7,
                "step {step}: moved {len} m > {bound} × {h} m"
            );
            if len > 0.99 * bound * h {
                at_bound += 1;
            } else if len > 0.1 * bound * h {
                inside += 1;
            }
        }
        assert!(
            at_bound >= min_at_bound,
            "step {step}: {at_bound} of {} at the bound",
            pts.len()
        );
        if step == 1.0 {
            assert!(inside > 0, "step 1: no move below the bound");
        }
    }
}

#[test]
fn masked_points_and_deadlines_keep_their_bits() {
    let (mut pts, _, _) = clumped_plane(20, 0.01, 0.6, 3);
    let before = pts.clone();
    let movable: Vec<bool> = (0..pts.len()).map(|i| i % 3 != 0).collect();
    let pass = TangentialUniNet::new(shipped_uninet(), 1.0, 1, 0.5).unwrap();
    pass.apply(&mut pts, Some(&movable), &StepControl::UNLIMITED)
        .unwrap();
    for (i, (p, q)) in pts.iter().zip(&before).enumerate() {
        if !movable[i] {
            assert_eq!(p.map(f32::to_bits), q.map(f32::to_bits), "point {i}");
        }
    }
    assert_ne!(pts, before);
    // A deadline already past: no pass starts.
    let past = StepControl {
        deadline: Some(std::time::Instant::now()),
        max_steps: None,
    };
    let mut again = before.clone();
    let rep = pass.apply(&mut again, None, &past).unwrap();
    assert_eq!((rep.passes, again == before), (0, true));
    // A wrong-sized mask is an error, not a panic.
    assert!(
        pass.apply(&mut again, Some(&movable[1..]), &StepControl::UNLIMITED)
            .is_err()
    );
}

#[test]
fn the_pass_makes_a_clumped_surface_more_uniform() {
    let (mut pts, uniform, _) = clumped_plane(60, 0.01, 0.6, 4);
    // The metric's radii (√0.004 … √0.01) over 3–5 pitches: pitch 0.02 in its frame.
    let scaled = |v: &[Point3]| -> Vec<Point3> { v.iter().map(|p| p.map(|c| c * 2.0)).collect() };
    let cfg = UniformityConfig::default();
    let before = uniformity(&scaled(&pts), &scaled(&uniform), &cfg)
        .unwrap()
        .uni;
    // Four passes of step 1 (one pass: 0.71×; measured with the shipped UniNet).
    let pass = TangentialUniNet::new(shipped_uninet(), 1.0, 4, 0.5).unwrap();
    pass.apply(&mut pts, None, &StepControl::UNLIMITED).unwrap();
    let after = uniformity(&scaled(&pts), &scaled(&uniform), &cfg)
        .unwrap()
        .uni;
    assert!(
        after < 0.8 * before,
        "uniformity {before:.3e} -> {after:.3e} (lower is better)"
    );
}

/// A synthetic 16-ring sweep: rings of a cylinder wall 8 m round the sensor, 2 cm range
/// noise, declared grid (row = ring, column = azimuth step).
fn sweep(seed: u64) -> (Vec<Point3>, Vec<GridPos>) {
    let mut rng = Rng::new(seed);
    let (mut pts, mut grid) = (Vec::new(), Vec::new());
    for row in 0..16u32 {
        let el = (-15.0 + 2.0 * row as f32).to_radians();
        for col in 0..900u32 {
            let az = (col as f32 * 0.4).to_radians();
            let r = 8.0 / el.cos() + 0.02 * rng.normal() as f32;
            pts.push([
                r * el.cos() * az.cos(),
                r * el.cos() * az.sin(),
                r * el.sin(),
            ]);
            grid.push(GridPos { row, col });
        }
    }
    (pts, grid)
}

fn scan(spec: &str) -> ScanDenoiser {
    ScanDenoiser::from_spec(&MethodSpec::parse(spec).unwrap()).unwrap()
}

#[test]
fn sweeps_are_bit_identical_with_the_pass_on() {
    let (noisy, grid) = sweep(5);
    let off = scan("gpcd-scan");
    let mut a = noisy.clone();
    let ra = off
        .denoise_frame(&mut a, Some(&grid), &StepControl::UNLIMITED)
        .unwrap();
    assert_eq!(ra.class, FrameClass::Sweep);
    for on in ["cloud", "image", "cloud+image"] {
        let d = scan(&format!("gpcd-scan:uninet={on}"));
        assert!(d.uninet.is_some(), "{on}: the pass is loaded");
        let mut b = noisy.clone();
        let rb = d
            .denoise_frame(&mut b, Some(&grid), &StepControl::UNLIMITED)
            .unwrap();
        assert_eq!(rb.uninet_passes, 0, "{on}");
        let bits = |v: &[Point3]| v.iter().map(|p| p.map(f32::to_bits)).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b), "uninet={on} changed a sweep");
    }
    // The same frame is changed by the steps (the comparison is not vacuous).
    assert_ne!(a, noisy);
}

#[test]
fn clouds_get_the_pass_only_when_asked() {
    let (pts, _, _) = clumped_plane(40, 0.01, 0.6, 6);
    let run = |spec: &str| {
        let mut p = pts.clone();
        let rep = scan(spec)
            .denoise_frame(&mut p, None, &StepControl::UNLIMITED)
            .unwrap();
        (p, rep)
    };
    let (off, r_off) = run("gpcd-scan");
    let (image_only, r_img) = run("gpcd-scan:uninet=image");
    let (on, r_on) = run("gpcd-scan:uninet=cloud");
    assert_eq!(r_on.class, FrameClass::Cloud);
    assert_eq!(
        (r_off.uninet_passes, r_img.uninet_passes, r_on.uninet_passes),
        (0, 0, 1)
    );
    assert_eq!(off, image_only);
    assert_ne!(off, on);
    assert!(
        ScanDenoiser::from_spec(&MethodSpec::parse("gpcd-scan:uninet=sweep").unwrap()).is_err()
    );
    for bad in [
        "gpcd-scan:uninet=cloud,uninet_step=-1",
        "gpcd-scan:uninet=cloud,uninet_bound=nan",
        "gpcd-scan:bias_bound=-0.01",
        "gpcd-scan:bias_bound=inf",
        "gpcd-scan:mixed_sigmas=-2",
    ] {
        let e = ScanDenoiser::from_spec(&MethodSpec::parse(bad).unwrap())
            .err()
            .unwrap_or_else(|| panic!("{bad} accepted"));
        assert!(e.to_string().contains("must be ≥ 0"), "{bad}: {e}");
    }
}
