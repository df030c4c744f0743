//! `gpcd train bench`: timings of the trainer's building blocks on this machine — EMD
//! (auction and Hungarian), the UniNet inference forward and its tape forward+backward, and
//! a few backbone steps of the inference port beside the tape form (published weights from
//! `../shared`, skipped when absent).

use crate::backbones::{Arch, TapeBackbone};
use crate::emd::{AuctionConfig, auction, hungarian};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::util::Rng;
use gpcd_core::util::timing::{Timing, time_best_of};
use gpcd_model::backbone::GradientField;
use gpcd_model::kernels::Precision;
use gpcd_model::psr::PsrModel;
use gpcd_model::score::ScoreModel;
use gpcd_model::uninet::{UniGeometry, UniNet, UniNetConfig};

/// What [`run`] measured.
#[derive(Clone, Debug)]
pub struct TrainBench {
    /// One row per timed item, in the order run.
    pub rows: Vec<Timing>,
    /// EMD of the auction and of the exact Hungarian matching on the same pair, and the
    /// auction's guaranteed bound `n · ε` on their difference.
    pub auction_cost: f64,
    /// Optimal (Hungarian) EMD.
    pub optimal_cost: f64,
    /// `n · ε` of the auction run.
    pub auction_bound: f64,
    /// Backbones whose published weights were not found (their rows are missing).
    pub skipped: Vec<&'static str>,
}

/// `n` points on a wavy sheet of radius 0.3, a noisy shuffled copy of it (1 % noise).
fn patch_pair(n: usize, rng: &mut Rng) -> (Vec<Point3>, Vec<Point3>) {
    let y: Vec<Point3> = (0..n)
        .map(|_| {
            let (u, v) = (rng.range(-0.3, 0.3), rng.range(-0.3, 0.3));
            [u as f32, v as f32, (0.05 * (8.0 * u).sin()) as f32]
        })
        .collect();
    let mut x = jitter(&y, 0.01, rng);
    rng.shuffle(&mut x);
    (x, y)
}

/// `points` with Gaussian noise of `sigma` on every coordinate.
fn jitter(points: &[Point3], sigma: f32, rng: &mut Rng) -> Vec<Point3> {
    points
        .iter()
        .map(|p| p.map(|c| c + sigma * rng.normal() as f32))
        .collect()
}

fn sphere(m: usize, rng: &mut Rng) -> Vec<Point3> {
    (0..m)
        .map(|_| rng.unit_vector().map(|c| c as f32))
        .collect()
}

/// Prepare plus five steps of `field` from `noisy`.
fn five_steps<G: GradientField>(field: &G, noisy: &[Point3]) -> Result<Vec<Point3>> {
    let ctx = field.prepare(noisy)?;
    let mut x = noisy.to_vec();
    for t in 0..5 {
        field.step(&ctx, &mut x, t)?;
    }
    Ok(x)
}

/// Times every item with `reps` repetitions (the slow exact ones with at most 3) on sets of
/// `points` points (16..=20,000).
pub fn run(points: usize, reps: usize) -> Result<TrainBench> {
    if !(16..=20_000).contains(&points) {
        return Err(Error::invalid(
            "--points",
            format!("must be in 16..=20000, got {points}"),
        ));
    }
    let n = points;
    let mut rng = Rng::new(7);
    let (x, y) = patch_pair(n, &mut rng);
    let mut rows: Vec<Timing> = Vec::new();
    let (t, a) = time_best_of(&format!("emd auction n={n}"), reps, || {
        auction(&x, &y, &AuctionConfig::default())
    });
    rows.push(t);
    let (t, h) = time_best_of(&format!("emd hungarian n={n}"), reps.min(3), || {
        hungarian(&x, &y)
    });
    rows.push(t);
    let (a, h) = (a?, h?);
    let net = {
        let mut net = UniNet::init(UniNetConfig::default(), 1)?;
        let last = net.ids.mlp_out[1].0;
        for v in &mut net.params.get_mut(last).data {
            *v = rng.range(-0.1, 0.1) as f32;
        }
        net
    };
    for m in [n, 10_000, 50_000] {
        let pts = sphere(m, &mut rng);
        let name = format!("uninet forward n={m} (incl. kNN)");
        rows.push(time_best_of(&name, reps, || net.forward(&pts)).0);
    }
    let pts = sphere(n, &mut rng);
    let geo = UniGeometry::new(&pts, 8)?;
    let (t, _) = time_best_of(&format!("uninet tape fwd+bwd n={n}"), reps, || {
        let mut g = crate::Graph::new();
        let out = crate::nets::uninet_forward(&mut g, &net, &geo);
        let seed = g.value(out).clone();
        g.backward(out, seed)
            .params()
            .map(|(_, m)| m.data.len())
            .sum::<usize>()
    });
    rows.push(t);
    let mut skipped = Vec::new();
    for arch in [Arch::Psr, Arch::Score] {
        let name = arch.name();
        let Some(w) =
            gpcd_core::util::paths::shared_path(&format!("models/{name}-denoise.safetensors"))
        else {
            skipped.push(name);
            continue;
        };
        let noisy = jitter(&sphere(n, &mut rng), 0.01, &mut rng);
        let tape = TapeBackbone::load(arch, &w)?;
        let port = format!("{name} port prepare+5 steps n={n}");
        rows.push(match arch {
            Arch::Psr => {
                let fast = PsrModel::load(&w, Precision::F32)?;
                time_best_of(&port, reps, || five_steps(&fast, &noisy)).0
            }
            Arch::Score => {
                let fast = ScoreModel::load(&w, Precision::F32)?;
                time_best_of(&port, reps, || five_steps(&fast, &noisy)).0
            }
        });
        let label = format!("{name} tape prepare+5 steps n={n}");
        rows.push(time_best_of(&label, reps.min(3), || five_steps(&tape, &noisy)).0);
    }
    Ok(TrainBench {
        rows,
        auction_cost: a.cost,
        optimal_cost: h.cost,
        auction_bound: n as f64 * a.eps,
        skipped,
    })
}
