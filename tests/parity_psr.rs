//! PSR port checks (no published reference vectors exist for PSR):
//! 1. the fast path (factorised EdgeConv, lift/BN/fusion folds, skipped zero weights) against a
//!    literal f64 re-implementation of backbones.md §2 on a small cloud;
//! 2. self-consistency on the noisy Fibonacci sphere of reference-numbers.md: the radial
//!    error falls by a stated factor, and the point-preserving tiled run agrees with the
//!    whole-cloud run.
//!
//! Skips when the published weights are absent.

use gpcd::denoise::{Engine, EngineConfig, StepControl, TileSpec};
use gpcd::geometry::{Normalization, Point3};
use gpcd::model::GradientField;
use gpcd::model::kernels::Precision;
use gpcd::model::protocol::{FieldDenoiser, PaperConfig, Progress, run_paper};
use gpcd::model::psr::PsrModel;
use gpcd::model::weights::WeightFile;
use gpcd::util::paths::shared_or_skip;
use std::sync::Arc;

struct Lin {
    w: Vec<f64>,
    b: Vec<f64>,
    n_in: usize,
    n_out: usize,
}

impl Lin {
    fn load(wf: &mut WeightFile, name: &str, n_in: usize, n_out: usize, trailing: usize) -> Lin {
        let mut shape = vec![n_out, n_in];
        shape.extend(std::iter::repeat_n(1, trailing));
        let w = wf.take(&format!("{name}.weight"), &shape).unwrap();
        let b = wf.take(&format!("{name}.bias"), &[n_out]).unwrap();
        Lin {
            w: w.iter().map(|&v| v as f64).collect(),
            b: b.iter().map(|&v| v as f64).collect(),
            n_in,
            n_out,
        }
    }
    fn apply(&self, x: &[f64]) -> Vec<f64> {
        assert_eq!(x.len(), self.n_in);
        (0..self.n_out)
            .map(|o| {
                self.b[o]
                    + (0..self.n_in)
                        .map(|i| self.w[o * self.n_in + i] * x[i])
                        .sum::<f64>()
            })
            .collect()
    }
}

struct Bn {
    g: Vec<f64>,
    b: Vec<f64>,
    m: Vec<f64>,
    v: Vec<f64>,
}

impl Bn {
    fn load(wf: &mut WeightFile, name: &str, n: usize) -> Bn {
        let t = |wf: &mut WeightFile, s: &str| -> Vec<f64> {
            wf.take(&format!("{name}.{s}"), &[n])
                .unwrap()
                .iter()
                .map(|&v| v as f64)
                .collect()
        };
        Bn {
            g: t(wf, "weight"),
            b: t(wf, "bias"),
            m: t(wf, "running_mean"),
            v: t(wf, "running_var"),
        }
    }
    fn apply(&self, x: &mut [f64]) {
        for c in 0..x.len() {
            x[c] = (x[c] - self.m[c]) / (self.v[c] + 1e-5).sqrt() * self.g[c] + self.b[c];
        }
    }
}

fn relu(x: &mut [f64]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Literal PSR: encoder (7 units, static xyz 30-NN) and the k-NN vector field.
struct Naive {
    transforms: Vec<Lin>,
    convs: Vec<Vec<Lin>>,
    raise: Lin,
    pw: Vec<(Lin, Bn)>,
    gl: Vec<(Lin, Option<Bn>)>,
}

impl Naive {
    fn load(path: &std::path::Path) -> Naive {
        let mut wf = WeightFile::open(path).unwrap();
        let mut transforms = Vec::new();
        let mut convs = Vec::new();
        for u in 0..7 {
            let c_in = if u == 0 { 3 } else { 168 };
            transforms.push(Lin::load(
                &mut wf,
                &format!("encoder.transforms.{u}.linear"),
                c_in,
                48,
                0,
            ));
            let first_in = if u == 0 { 48 } else { 144 };
            let mut layers = vec![Lin::load(
                &mut wf,
                &format!("encoder.convs.{u}.layer_first.linear"),
                first_in,
                24,
                0,
            )];
            for l in 0..3 {
                layers.push(Lin::load(
                    &mut wf,
                    &format!("encoder.convs.{u}.layers.{l}.linear"),
                    48 + (l + 1) * 24,
                    24,
                    0,
                ));
            }
            layers.push(Lin::load(
                &mut wf,
                &format!("encoder.convs.{u}.layer_last.linear"),
                144,
                24,
                0,
            ));
            convs.push(layers);
        }
        let raise = Lin::load(&mut wf, "vecfield.raise_xyz", 3, 64, 0);
        let p = "vecfield.pointwise_convmlp";
        let pw = vec![
            (
                Lin::load(&mut wf, &format!("{p}.0"), 232, 128, 2),
                Bn::load(&mut wf, &format!("{p}.1"), 128),
            ),
            (
                Lin::load(&mut wf, &format!("{p}.3"), 128, 128, 2),
                Bn::load(&mut wf, &format!("{p}.4"), 128),
            ),
            (
                Lin::load(&mut wf, &format!("{p}.6"), 128, 256, 2),
                Bn::load(&mut wf, &format!("{p}.7"), 256),
            ),
        ];
        let g = "vecfield.global_convmlp";
        let gl = vec![
            (
                Lin::load(&mut wf, &format!("{g}.0"), 256, 128, 1),
                Some(Bn::load(&mut wf, &format!("{g}.1"), 128)),
            ),
            (
                Lin::load(&mut wf, &format!("{g}.3"), 128, 64, 1),
                Some(Bn::load(&mut wf, &format!("{g}.4"), 64)),
            ),
            (Lin::load(&mut wf, &format!("{g}.6"), 64, 3, 1), None),
        ];
        wf.finish().unwrap();
        Naive {
            transforms,
            convs,
            raise,
            pw,
            gl,
        }
    }

    fn knn(pts: &[Point3], q: [f64; 3], k: usize) -> Vec<(usize, f64)> {
        let mut d: Vec<(usize, f64)> = pts
            .iter()
            .enumerate()
            .map(|(j, p)| (j, (0..3).map(|a| (p[a] as f64 - q[a]).powi(2)).sum::<f64>()))
            .collect();
        d.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        d.truncate(k);
        d
    }

    fn encode(&self, pts: &[Point3]) -> Vec<Vec<f64>> {
        let n = pts.len();
        let graph: Vec<Vec<usize>> = pts
            .iter()
            .map(|p| {
                Self::knn(pts, [p[0] as f64, p[1] as f64, p[2] as f64], 31)[1..]
                    .iter()
                    .map(|x| x.0)
                    .collect()
            })
            .collect();
        let mut x: Vec<Vec<f64>> = pts
            .iter()
            .map(|p| p.iter().map(|&v| v as f64).collect())
            .collect();
        for u in 0..7 {
            let f: Vec<Vec<f64>> = x
                .iter()
                .map(|xi| {
                    let mut y = self.transforms[u].apply(xi);
                    if u > 0 {
                        relu(&mut y);
                    }
                    y
                })
                .collect();
            x = (0..n)
                .map(|i| {
                    let mut best = vec![f64::NEG_INFINITY; 168];
                    for &j in &graph[i] {
                        let rel: Vec<f64> = (0..48).map(|c| f[j][c] - f[i][c]).collect();
                        let e = if u == 0 {
                            rel
                        } else {
                            [f[i].clone(), f[j].clone(), rel].concat()
                        };
                        let mut a = self.convs[u][0].apply(&e);
                        relu(&mut a);
                        let mut y = [a, f[i].clone()].concat();
                        for l in 1..5 {
                            let mut o = self.convs[u][l].apply(&y);
                            if l < 4 {
                                relu(&mut o);
                            }
                            y = [o, y].concat();
                        }
                        for c in 0..168 {
                            best[c] = best[c].max(y[c]);
                        }
                    }
                    best
                })
                .collect();
        }
        x
    }

    fn field(&self, ctx: &[Point3], feat: &[Vec<f64>], q: Point3) -> [f64; 3] {
        let qd = [q[0] as f64, q[1] as f64, q[2] as f64];
        let mut fused = vec![0.0f64; 256];
        for (j, d2) in Self::knn(ctx, qd, 24) {
            let d = d2.sqrt();
            let w = if d > 0.0 && d <= 0.2 {
                0.5 * ((d * std::f64::consts::PI / 0.2).cos() + 1.0)
            } else {
                0.0
            };
            let rel: Vec<f64> = (0..3).map(|a| ctx[j][a] as f64 - qd[a]).collect();
            let mut h = [self.raise.apply(&rel), feat[j].clone()].concat();
            for (l, (lin, bn)) in self.pw.iter().enumerate() {
                h = lin.apply(&h);
                bn.apply(&mut h);
                if l < 2 {
                    relu(&mut h);
                }
            }
            for c in 0..256 {
                fused[c] += w * h[c];
            }
        }
        let mut y = fused;
        for (lin, bn) in &self.gl {
            y = lin.apply(&y);
            if let Some(bn) = bn {
                bn.apply(&mut y);
                relu(&mut y);
            }
        }
        [y[0], y[1], y[2]]
    }
}

fn fib_sphere(n: usize) -> Vec<Point3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let fi = i as f64;
            let y = 1.0 - 2.0 * (fi + 0.5) / n as f64;
            let r = (1.0 - y * y).sqrt();
            let th = fi * golden;
            [
                (r * th.cos() + 0.02 * (12.9898 * fi).sin()) as f32,
                (y + 0.02 * (78.233 * fi + 1.0).sin()) as f32,
                (r * th.sin() + 0.02 * (37.719 * fi + 2.0).sin()) as f32,
            ]
        })
        .collect()
}

fn radial_errors(p: &[Point3]) -> (f64, f64) {
    let e: Vec<f64> = p
        .iter()
        .map(|q| {
            ((q[0] as f64).powi(2) + (q[1] as f64).powi(2) + (q[2] as f64).powi(2)).sqrt() - 1.0
        })
        .collect();
    let n = e.len() as f64;
    (
        e.iter().map(|x| x * x).sum::<f64>() / n,
        e.iter().map(|x| x.abs()).sum::<f64>() / n,
    )
}

#[test]
fn fast_path_matches_literal_f64_implementation() {
    let Some(w) = shared_or_skip(
        "models/psr-denoise.safetensors",
        "fast_path_matches_literal_f64_implementation",
    ) else {
        return;
    };
    let model = PsrModel::load(&w, Precision::F32).unwrap();
    let naive = Naive::load(&w);
    // A small, dense cloud so that the 0.2 fusion radius covers the 24 neighbours.
    let x = fib_sphere(300);
    let xn = Normalization::unit_sphere(&x).unwrap().applied(&x);
    let fast = model.features(&xn);
    let slow = naive.encode(&xn);
    let mut worst = 0.0f64;
    for i in 0..xn.len() {
        let scale = slow[i]
            .iter()
            .map(|v| v.abs())
            .fold(0.0, f64::max)
            .max(1e-3);
        for c in 0..168 {
            worst = worst.max((fast[i * 168 + c] as f64 - slow[i][c]).abs() / scale);
        }
    }
    eprintln!("PSR encoder: worst |fast - f64| / row max = {worst:.2e}");
    assert!(worst < 1e-4, "encoder mismatch {worst}");
    // Field at the context points themselves (one zero-weight neighbour each) and off them:
    // 40 queries take the k-d tree path, 300 (one per context point) the cached path, twice
    // (the second call reuses or refreshes the per-query candidate lists).
    let ctx = model.prepare(&xn).unwrap();
    let few: Vec<Point3> = (0..40)
        .map(|i| {
            let p = xn[i * 7];
            if i % 2 == 0 {
                p
            } else {
                [p[0] * 1.02 + 0.003, p[1] * 0.99, p[2] - 0.004]
            }
        })
        .collect();
    let moved = |s: f32| -> Vec<Point3> {
        xn.iter()
            .enumerate()
            .map(|(i, p)| {
                let f = (i as f32 * 0.37).sin() * s;
                [p[0] + f, p[1] - 0.5 * f, p[2] + 0.25 * f]
            })
            .collect()
    };
    let mut worst = 0.0f64;
    for queries in [few, moved(0.0), moved(0.01), moved(0.03)] {
        let v = model.field(&ctx, &queries);
        for (q, got) in queries
            .iter()
            .zip(&v)
            .step_by(if queries.len() > 40 { 6 } else { 1 })
        {
            let want = naive.field(&xn, &slow, *q);
            let scale = want.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-4);
            for a in 0..3 {
                worst = worst.max((got[a] as f64 - want[a]).abs() / scale);
            }
        }
    }
    eprintln!("PSR field: worst |fast - f64| / max component = {worst:.2e}");
    assert!(worst < 1e-4, "field mismatch {worst}");
}

#[test]
fn sphere_self_consistency() {
    let Some(w) = shared_or_skip("models/psr-denoise.safetensors", "sphere_self_consistency")
    else {
        return;
    };
    let model = Arc::new(PsrModel::load(&w, Precision::F32).unwrap());
    let x = fib_sphere(2000);
    let (ms0, ma0) = radial_errors(&x);
    let whole = run_paper(
        &*model,
        &x,
        &PaperConfig::psr(),
        &StepControl::UNLIMITED,
        &Progress::default(),
    )
    .unwrap();
    assert!(whole.preserves_order);
    let (ms, ma) = radial_errors(&whole.points);
    eprintln!(
        "PSR whole cloud: mean (|p|-1)^2 {ms0:.4e} -> {ms:.4e} ({:.1}x); mean ||p|-1| {ma0:.5} -> {ma:.5}",
        ms0 / ms
    );
    assert!(
        ms < ms0 / 3.0,
        "PSR must cut the mean squared radial error at least 3x: {ms0} -> {ms}"
    );
    // Point-preserving tiles (4 tiles of ≤ 500 owned points + 25 % halo) vs the whole cloud.
    let d = FieldDenoiser {
        field: model.clone(),
        steps: 50,
        iterations: 1,
        tile: TileSpec {
            max_owned: 500,
            halo: 0.25,
            halo_neighbours: 0,
            min_points: 32,
        },
    };
    let tiled = Engine::run(&d, &x, &EngineConfig::default()).unwrap();
    assert!(tiled.report.tiles >= 4);
    let (mst, _) = radial_errors(&tiled.points);
    let mut diff = 0.0f64;
    let mut moved = 0.0f64;
    for i in 0..x.len() {
        diff += (0..3)
            .map(|a| (tiled.points[i][a] - whole.points[i][a]) as f64)
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt();
        moved += (0..3)
            .map(|a| (whole.points[i][a] - x[i][a]) as f64)
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt();
    }
    eprintln!(
        "PSR tiled ({} tiles): mean (|p|-1)^2 {mst:.4e}; mean |tiled - whole| / mean |whole - noisy| = {:.3}",
        tiled.report.tiles,
        diff / moved
    );
    assert!(
        mst < ms * 1.1,
        "tiled result much worse than whole: {mst} vs {ms}"
    );
    // Measured 0.093: the 7-unit encoder sees 7 hops of 30-NN, so features near a halo edge
    // differ from the whole-cloud ones; the radial error is unchanged.
    assert!(
        diff / moved < 0.15,
        "tiled and whole-cloud runs disagree: {}",
        diff / moved
    );
}
