//! Parity of the Score-based port with the published reference numbers
//! (shared/spec/reference-numbers.md, Fibonacci-sphere input). Skips when the published
//! weights are absent.

use gpcd::geometry::{Normalization, Point3};
use gpcd::model::kernels::Precision;
use gpcd::model::score::ScoreModel;
use gpcd::util::paths::shared_or_skip;

/// The spec's deterministic noisy Fibonacci sphere (N = 2000).
fn fib_sphere() -> Vec<Point3> {
    let n = 2000usize;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let fi = i as f64;
            let y = 1.0 - 2.0 * (fi + 0.5) / n as f64;
            let r = (1.0 - y * y).sqrt();
            let th = fi * golden;
            let p = [r * th.cos(), y, r * th.sin()];
            let nz = [
                0.02 * (12.9898 * fi).sin(),
                0.02 * (78.233 * fi + 1.0).sin(),
                0.02 * (37.719 * fi + 2.0).sin(),
            ];
            [
                (p[0] + nz[0]) as f32,
                (p[1] + nz[1]) as f32,
                (p[2] + nz[2]) as f32,
            ]
        })
        .collect()
}

fn rel_close(got: f64, want: f64, tol: f64) -> bool {
    (got - want).abs() <= tol * want.abs().max(1e-3)
}

#[test]
fn features_and_scores_match_reference() {
    let Some(w) = shared_or_skip(
        "models/score-denoise.safetensors",
        "features_and_scores_match_reference",
    ) else {
        return;
    };
    let model = ScoreModel::load(&w, Precision::F32).unwrap();
    let x = fib_sphere();
    let norm = Normalization::unit_sphere(&x).unwrap();
    let xn = norm.applied(&x);
    let feat = model.features(&xn);
    assert_eq!(feat.len(), 2000 * 60);
    let want0 = [
        -0.121733, 0.121079, 0.007018, 0.047417, -0.085304, -0.035204,
    ];
    for (c, &w) in want0.iter().enumerate() {
        let g = feat[c] as f64;
        // Six printed decimals: allow 1e-4 relative or half a unit of the last digit.
        assert!(
            rel_close(g, w, 1e-4) || (g - w).abs() <= 1e-6,
            "feat[0][{c}] = {g}, want {w}"
        );
    }
    let norm0 = feat[..60]
        .iter()
        .map(|v| (*v as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let mean = feat.iter().map(|v| *v as f64).sum::<f64>() / feat.len() as f64;
    eprintln!("‖feat[0]‖ = {norm0:.6}, mean = {mean:.6}");
    assert!(rel_close(norm0, 2.041782, 1e-4), "‖feat[0]‖ = {norm0}");
    assert!(rel_close(mean, 0.146717, 1e-4), "mean = {mean}");

    // ScoreNet on point 0's frame: its 4 NN (self included), relative to it, code feat[0].
    let mut d: Vec<(f32, usize)> = xn
        .iter()
        .enumerate()
        .map(|(j, p)| {
            let v = [p[0] - xn[0][0], p[1] - xn[0][1], p[2] - xn[0][2]];
            (v[0] * v[0] + v[1] * v[1] + v[2] * v[2], j)
        })
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let rel: Vec<Point3> = d[..4]
        .iter()
        .map(|&(_, j)| {
            [
                xn[j][0] - xn[0][0],
                xn[j][1] - xn[0][1],
                xn[j][2] - xn[0][2],
            ]
        })
        .collect();
    let sc = model.scores(&feat[..60], &rel);
    let want = [
        [0.001146, -0.020724, 0.000494],
        [0.000954, -0.014844, 0.001110],
        [-0.000506, 0.007286, -0.000867],
        [-0.000228, 0.004399, -0.000317],
    ];
    for r in 0..4 {
        for a in 0..3 {
            let (g, w) = (sc[r][a] as f64, want[r][a]);
            assert!(
                rel_close(g, w, 1e-4) || (g - w).abs() <= 5e-7,
                "score[{r}][{a}] = {g}, want {w}"
            );
        }
    }
    eprintln!("scores {sc:?}");
}

fn radial_errors(p: &[Point3]) -> (f64, f64) {
    let n = p.len() as f64;
    let e: Vec<f64> = p
        .iter()
        .map(|q| {
            ((q[0] as f64).powi(2) + (q[1] as f64).powi(2) + (q[2] as f64).powi(2)).sqrt() - 1.0
        })
        .collect();
    (
        e.iter().map(|x| x * x).sum::<f64>() / n,
        e.iter().map(|x| x.abs()).sum::<f64>() / n,
    )
}

#[test]
fn full_patch_pipeline_matches_reference_radial_errors() {
    use gpcd::denoise::StepControl;
    use gpcd::model::protocol::{PaperConfig, Progress, run_paper};
    let Some(w) = shared_or_skip(
        "models/score-denoise.safetensors",
        "full_patch_pipeline_matches_reference_radial_errors",
    ) else {
        return;
    };
    let model = ScoreModel::load(&w, Precision::F32).unwrap();
    let x = fib_sphere();
    let (ms0, ma0) = radial_errors(&x);
    assert!(
        rel_close(ms0, 1.996e-4, 5e-3) && rel_close(ma0, 0.01190, 5e-3),
        "noisy input {ms0} {ma0}"
    );
    let t = std::time::Instant::now();
    let out = run_paper(
        &model,
        &x,
        &PaperConfig::score(),
        &StepControl::UNLIMITED,
        &Progress::default(),
    )
    .unwrap();
    let (ms, ma) = radial_errors(&out.points);
    eprintln!(
        "Score pipeline: mean (|p|-1)^2 {ms0:.4e} -> {ms:.4e} (ref 4.02e-5); mean ||p|-1| {ma0:.5} -> {ma:.5} (ref 0.00502); {} patches, {:.2} s",
        out.report.patches,
        t.elapsed().as_secs_f64()
    );
    assert_eq!(out.points.len(), 2000);
    assert_eq!(out.report.patches, 6);
    assert!(
        rel_close(ms, 4.02e-5, 0.05),
        "mean squared radial error {ms}"
    );
    assert!(rel_close(ma, 0.00502, 0.05), "mean abs radial error {ma}");
}
