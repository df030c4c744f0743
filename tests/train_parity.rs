//! The trainer's tape forms of the backbones against the inference port (same weights): the
//! features and one step must agree, so weights the trainer writes behave the same at
//! inference, and UniNet can be trained on the fast port.

use gpcd::geometry::Point3;
use gpcd::model::backbone::GradientField;
use gpcd::model::kernels::Precision;
use gpcd::model::psr::PsrModel;
use gpcd::model::score::ScoreModel;
use gpcd::train::backbones::{Arch, TapeBackbone};
use gpcd::util::Rng;

fn noisy_blob(n: usize, seed: u64) -> Vec<Point3> {
    let mut r = Rng::new(seed);
    let pts: Vec<Point3> = (0..n)
        .map(|_| {
            let v = r.unit_vector();
            let s = 1.0 + 0.1 * (3.0 * v[0]).sin() + 0.01 * r.normal();
            [
                (v[0] * s) as f32,
                (v[1] * s * 0.8) as f32,
                (v[2] * s) as f32,
            ]
        })
        .collect();
    gpcd::geometry::Normalization::unit_sphere(&pts)
        .unwrap()
        .applied(&pts)
}

fn max_rel_diff(a: &[Point3], b: &[Point3]) -> f32 {
    let scale = a
        .iter()
        .flatten()
        .map(|v| v.abs())
        .fold(0.0f32, f32::max)
        .max(1e-6);
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
        / scale
}

fn check<F: GradientField, G: GradientField>(fast: &F, tape: &G, pts: &[Point3], steps: u32) {
    let cf = fast.prepare(pts).unwrap();
    let ct = tape.prepare(pts).unwrap();
    let (mut a, mut b) = (pts.to_vec(), pts.to_vec());
    for t in 0..steps {
        fast.step(&cf, &mut a, t).unwrap();
        tape.step(&ct, &mut b, t).unwrap();
    }
    let da: Vec<Point3> = a
        .iter()
        .zip(pts)
        .map(|(p, q)| [p[0] - q[0], p[1] - q[1], p[2] - q[2]])
        .collect();
    let db: Vec<Point3> = b
        .iter()
        .zip(pts)
        .map(|(p, q)| [p[0] - q[0], p[1] - q[1], p[2] - q[2]])
        .collect();
    let d = max_rel_diff(&da, &db);
    assert!(
        d < 2e-3,
        "{}: displacement differs by {d} (relative)",
        fast.name()
    );
    assert_eq!(fast.default_steps(), tape.default_steps());
    assert_eq!(fast.step_size(7), tape.step_size(7));
}

#[test]
fn tape_psr_matches_the_inference_port() {
    let Some(w) = gpcd::util::paths::shared_or_skip(
        "models/psr-denoise.safetensors",
        "tape_psr_matches_the_inference_port",
    ) else {
        return;
    };
    let fast = PsrModel::load(&w, Precision::F32).unwrap();
    let tape = TapeBackbone::load(Arch::Psr, &w).unwrap();
    check(&fast, &tape, &noisy_blob(600, 1), 3);
}

#[test]
fn tape_score_matches_the_inference_port() {
    let Some(w) = gpcd::util::paths::shared_or_skip(
        "models/score-denoise.safetensors",
        "tape_score_matches_the_inference_port",
    ) else {
        return;
    };
    let fast = ScoreModel::load(&w, Precision::F32).unwrap();
    let tape = TapeBackbone::load(Arch::Score, &w).unwrap();
    check(&fast, &tape, &noisy_blob(600, 2), 3);
}
