//! The Point Set Resampling backbone (Chen et al., TPAMI 2022): a static-graph EdgeConv
//! encoder of the fixed noisy context (168 channels per point) and a k-NN vector field with
//! cosine-annealed feature fusion, run as 50 gradient-ascent steps on the query points.
//!
//! Frames: model frame (unit-sphere normalised cloud or patch); the fusion radius 0.2 is in
//! that frame.
//!
//! ## Algebraic shortcuts (exact in real arithmetic)
//! - **Lift fold.** Per neighbour the first layer sees `[R (p_j − q) + b_R, F_j]` (64-d lifted
//!   offset, 168-d encoder feature). With `W = [W_l | W_h]` and `bn_1` folded in
//!   (`diag(s) W`, `s ⊙ b + t`): `W_l (R d + b_R) + W_h F_j + b = (W_l R) d + G_j` with the
//!   3-column matrix `W_l R` (128 × 3) and `G_j = W_h F_j + W_l b_R + b` — a fixed 128-vector
//!   per *context point*, computed once in [`GradientField::prepare`]. Per neighbour only 3
//!   multiply-adds per channel remain before the ReLU.
//! - **BN folds.** Every Conv→BN pair is folded into the conv (`diag(s) W`, `s ⊙ b + t`).
//! - **Fusion before the last affine layers.** The last pointwise layer (128→256, BN, no
//!   ReLU) is affine: `y_j = A h_j + c`. The fused feature is `Σ_j w_j y_j = A z + W c` with
//!   `z = Σ_j w_j h_j` and `W = Σ_j w_j`, and the first global layer (256→128, BN) is affine
//!   too, so the two compose into one 128×128 matrix `M = W_g A` and a vector `m = W_g c`:
//!   `g_1 = relu(M z + W m + b_g)`. Per query this costs one 128×128 product instead of 24
//!   products 128→256 plus one 256→128.
//! - **Zero weights skipped.** Neighbours with `w(d) = 0` (`d = 0` or `d > 0.2`) contribute
//!   nothing to `z` or `W`, so their 128×128 product is never computed.

use crate::backbone::{GradientField, PatchFrame};
use crate::kernels::{Dense, Epilogue, Precision};
use crate::layers::{Affine, BatchNorm, EdgeConvConfig, EdgeConvNet, par_rows};
use crate::score::resolve_weights;
use crate::simd::{axpy, lift_relu};
use crate::weights::WeightFile;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{KnnIndex, Point3};
use rayon::prelude::*;
use std::path::Path;

/// Encoder channels per context point.
pub const FEAT: usize = 168;
/// Width of the pointwise MLP.
pub const WIDTH: usize = 128;
/// Context neighbours per query.
pub const KNN: usize = 24;
/// Cosine fusion radius (model frame).
pub const RADIUS: f32 = 0.2;

/// The PSR backbone with its published weights.
#[derive(Clone, Debug)]
pub struct PsrModel {
    encoder: EdgeConvNet,
    /// `W_l R` with `bn_1` folded, stored `[axis][channel]`.
    lift: Vec<f32>,
    /// `F_j ↦ G_j` (168 → 128), bias `W_l b_R + b` (BN folded).
    ctx_proj: Dense,
    /// Second pointwise layer (128 → 128) with its BN folded; ReLU.
    fc2: Dense,
    /// `M = W_g1 A` (128 → 128) with bias `b_g1` (BN folded); ReLU after adding `W m`.
    g1: Dense,
    /// `m = W_g1 c`, added `Σ w` times.
    g1_m: Vec<f32>,
    /// 128 → 64 (BN folded), ReLU.
    g2: Dense,
    /// 64 → 3.
    g3: Dense,
    prec: Precision,
    /// Step size at t = 0 (published 0.15).
    pub step_size: f32,
    /// Decay per step (published 0.98).
    pub step_decay: f32,
    /// Steps of the schedule (published 50).
    pub steps: u32,
    /// Frame of the patches it was trained on (weights metadata; published: as cut).
    pub patch_frame: PatchFrame,
}

/// What [`PsrModel::prepare`] computes once: the fixed context and its projected features.
///
/// The context is stored in Morton (Z-curve) order so that queries processed in that order
/// touch nearby rows of `G` (cache locality); `order[k]` is the original index of the `k`-th
/// point.
pub struct PsrContext {
    /// The noisy context (model frame, caller's order).
    pub noisy: Vec<Point3>,
    /// Context points in Morton order.
    sorted: Vec<Point3>,
    /// `order[k]` = original index of `sorted[k]`.
    order: Vec<u32>,
    index: KnnIndex,
    /// `G_j` per context point in Morton order (`n × 128`).
    g: Vec<f32>,
    /// Per-query candidate lists, slot `k` = query `order[k]` (used when the queries are the
    /// context's own points moving, the published setting).
    cache: std::sync::Mutex<Vec<Slot>>,
}

/// Candidates kept per query by the neighbour cache.
const CAND: usize = 48;

/// The neighbour cache of one query: its `CAND` nearest context points as seen from `anchor`,
/// and `rho`, the distance from `anchor` to the nearest context point not kept. For a query
/// now at `q`, every point not kept is at least `rho − |q − anchor|` away, so when the 24th of
/// the kept points is closer than that, the kept points contain the exact 24-NN of `q`.
#[derive(Clone, Copy, Debug)]
struct Slot {
    anchor: Point3,
    rho: f32,
    valid: bool,
    cand: [u32; CAND],
}

impl Default for Slot {
    fn default() -> Self {
        Slot {
            anchor: [0.0; 3],
            rho: 0.0,
            valid: false,
            cand: [0; CAND],
        }
    }
}

/// Indices of `points` sorted along a 30-bit Morton (Z-order) curve of their bounding box.
pub(crate) fn morton_order(points: &[Point3]) -> Vec<u32> {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let spread = |x: u32| -> u32 {
        let mut x = x & 0x3ff;
        x = (x | (x << 16)) & 0x030000ff;
        x = (x | (x << 8)) & 0x0300f00f;
        x = (x | (x << 4)) & 0x030c30c3;
        (x | (x << 2)) & 0x09249249
    };
    let mut keyed: Vec<(u32, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut code = 0;
            for a in 0..3 {
                let ext = (hi[a] - lo[a]).max(1e-12);
                let q = (((p[a] - lo[a]) / ext) * 1023.0).clamp(0.0, 1023.0) as u32;
                code |= spread(q) << a;
            }
            (code, i as u32)
        })
        .collect();
    keyed.sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

fn d2_points(a: Point3, b: Point3) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// `w(d) = ½(cos(π d / r) + 1)` for `0 < d ≤ r`, else 0 (`d` not squared).
#[inline]
pub fn cosine_weight(d: f32) -> f32 {
    if d > 0.0 && d <= RADIUS {
        0.5 * ((d * std::f32::consts::PI / RADIUS).cos() + 1.0)
    } else {
        0.0
    }
}

fn matmul_f64(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    // (m × k) · (k × n), row-major, accumulated in f64.
    let mut out = vec![0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0f64;
            for t in 0..k {
                s += a[i * k + t] as f64 * b[t * n + j] as f64;
            }
            out[i * n + j] = s as f32;
        }
    }
    out
}

impl PsrModel {
    /// Loads the published weights from `path` (a `psr-denoise.safetensors`).
    pub fn load(path: &Path, prec: Precision) -> Result<PsrModel> {
        let _s = tracing::info_span!("load_psr", path = %path.display()).entered();
        let mut w = WeightFile::open(path)?;
        let patch_frame = PatchFrame::from_metadata(w.metadata(), path)?;
        let encoder = EdgeConvNet::load(&mut w, "encoder", EdgeConvConfig::PSR, prec)?;
        let lift_ch = 64;
        let raise = Affine::load(&mut w, "vecfield.raise_xyz", 3, lift_ch, 0)?;
        let pw = "vecfield.pointwise_convmlp";
        let l0 = Affine::load(&mut w, &format!("{pw}.0"), lift_ch + FEAT, WIDTH, 2)?
            .then_bn(&BatchNorm::load(&mut w, &format!("{pw}.1"), WIDTH)?);
        let l3 = Affine::load(&mut w, &format!("{pw}.3"), WIDTH, WIDTH, 2)?
            .then_bn(&BatchNorm::load(&mut w, &format!("{pw}.4"), WIDTH)?);
        let l6 = Affine::load(&mut w, &format!("{pw}.6"), WIDTH, 256, 2)?
            .then_bn(&BatchNorm::load(&mut w, &format!("{pw}.7"), 256)?);
        let gl = "vecfield.global_convmlp";
        let g0 = Affine::load(&mut w, &format!("{gl}.0"), 256, WIDTH, 1)?
            .then_bn(&BatchNorm::load(&mut w, &format!("{gl}.1"), WIDTH)?);
        let g3 = Affine::load(&mut w, &format!("{gl}.3"), WIDTH, 64, 1)?.then_bn(&BatchNorm::load(
            &mut w,
            &format!("{gl}.4"),
            64,
        )?);
        let g6 = Affine::load(&mut w, &format!("{gl}.6"), 64, 3, 1)?;
        w.finish()?;

        // Lift fold: W_l R (128 × 3) and W_l b_R.
        let wl = l0.columns(0, lift_ch);
        let wh = l0.columns(lift_ch, lift_ch + FEAT);
        let wlr = matmul_f64(&wl, &raise.weight, WIDTH, lift_ch, 3);
        let mut lift = vec![0f32; 3 * WIDTH];
        for c in 0..WIDTH {
            for a in 0..3 {
                lift[a * WIDTH + c] = wlr[c * 3 + a];
            }
        }
        let wlb = matmul_f64(&wl, &raise.bias, WIDTH, lift_ch, 1);
        let ctx_bias: Vec<f32> = (0..WIDTH)
            .map(|c| (wlb[c] as f64 + l0.bias[c] as f64) as f32)
            .collect();
        // Fusion fold: M = W_g A, m = W_g c.
        let m = matmul_f64(&g0.weight, &l6.weight, WIDTH, 256, WIDTH);
        let g1_m = matmul_f64(&g0.weight, &l6.bias, WIDTH, 256, 1);
        Ok(PsrModel {
            encoder,
            lift,
            ctx_proj: Dense::new(FEAT, WIDTH, wh, Some(ctx_bias)),
            fc2: l3.dense(),
            g1: Dense::new(WIDTH, WIDTH, m, Some(g0.bias.clone())),
            g1_m,
            g2: g3.dense(),
            g3: g6.dense(),
            prec,
            step_size: 0.15,
            step_decay: 0.98,
            steps: 50,
            patch_frame,
        })
    }

    /// Loads `path`, or the shared published weights when `None`.
    pub fn load_default(path: Option<&Path>, prec: Precision) -> Result<PsrModel> {
        let p = resolve_weights(path, "models/psr-denoise.safetensors")?;
        PsrModel::load(&p, prec)
    }

    /// Encoder features of a context (`n × 168`, row-major).
    pub fn features(&self, points: &[Point3]) -> Vec<f32> {
        self.encoder.forward(points, None)
    }

    /// The vector field at `queries` given a prepared context (one 3-vector per query).
    ///
    /// When the queries are as many as the context points (the published setting: the noisy
    /// points themselves, moving), query `i` is assumed to start at context point `i`; it is
    /// then processed in the context's Morton order and its neighbours are found through the
    /// exact per-query cache. Any other query set uses a k-d tree search per query.
    pub fn field(&self, ctx: &PsrContext, queries: &[Point3]) -> Vec<Point3> {
        let n = queries.len();
        // 28 queries: the per-query layers run on two full 14-row f32 tiles.
        const Q: usize = 28;
        let mut vals = vec![[0f32; 3]; n];
        let same = n == ctx.noisy.len() && ctx.sorted.len() > CAND;
        if same {
            let mut guard = ctx.cache.lock().unwrap_or_else(|e| e.into_inner());
            if guard.len() != n {
                *guard = vec![Slot::default(); n];
            }
            let slots: &mut [Slot] = &mut guard;
            vals.par_chunks_mut(Q)
                .zip(slots.par_chunks_mut(Q))
                .enumerate()
                .for_each(|(ci, (o, sl))| {
                    let qs: Vec<Point3> = (0..o.len())
                        .map(|r| queries[ctx.order[ci * Q + r] as usize])
                        .collect();
                    self.field_chunk(ctx, &qs, Some(sl), o);
                });
            let mut out = vec![[0f32; 3]; n];
            for (k, v) in vals.into_iter().enumerate() {
                out[ctx.order[k] as usize] = v;
            }
            out
        } else {
            vals.par_chunks_mut(Q).enumerate().for_each(|(ci, o)| {
                let qs = &queries[ci * Q..ci * Q + o.len()];
                self.field_chunk(ctx, qs, None, o);
            });
            vals
        }
    }

    /// The 24 nearest context points of `q` (Morton-order indices and squared distances),
    /// through `slot` when given.
    fn neighbours(ctx: &PsrContext, q: Point3, slot: Option<&mut Slot>, out: &mut Vec<(u32, f32)>) {
        out.clear();
        let d2 = |j: u32| {
            let p = ctx.sorted[j as usize];
            let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
            d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        };
        let Some(slot) = slot else {
            out.extend(ctx.index.knn(&q, KNN));
            return;
        };
        if slot.valid {
            out.extend(slot.cand.iter().map(|&j| (j, d2(j))));
            out.select_nth_unstable_by(KNN - 1, |a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            out.truncate(KNN);
            let d24 = out[KNN - 1].1.sqrt();
            let moved = d2_points(q, slot.anchor).sqrt();
            if d24 < (slot.rho - moved) * (1.0 - 1e-5) {
                return;
            }
            out.clear();
        }
        // Refresh this query's candidates from the k-d tree.
        let hits = ctx.index.knn(&q, CAND + 1);
        for (m, &(j, _)) in hits.iter().take(CAND).enumerate() {
            slot.cand[m] = j;
        }
        slot.rho = hits.get(CAND).map_or(f32::INFINITY, |h| h.1.sqrt());
        slot.anchor = q;
        slot.valid = hits.len() > CAND;
        out.extend(hits.into_iter().take(KNN));
    }

    fn field_chunk(
        &self,
        ctx: &PsrContext,
        qs: &[Point3],
        mut slots: Option<&mut [Slot]>,
        out: &mut [Point3],
    ) {
        let h = WIDTH;
        let nq = qs.len();
        let mut h1 = Vec::with_capacity(nq * KNN * h);
        let mut wts = Vec::with_capacity(nq * KNN);
        let mut counts = Vec::with_capacity(nq);
        let mut hits = Vec::with_capacity(CAND + 1);
        for (qi, q) in qs.iter().enumerate() {
            let slot = slots.as_mut().map(|s| &mut s[qi]);
            Self::neighbours(ctx, *q, slot, &mut hits);
            let mut cnt = 0;
            for &(j, d2) in &hits {
                let w = cosine_weight(d2.sqrt());
                if w == 0.0 {
                    continue;
                }
                let p = ctx.sorted[j as usize];
                let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                let g = &ctx.g[j as usize * h..(j as usize + 1) * h];
                let base = h1.len();
                h1.resize(base + h, 0.0);
                lift_relu(&mut h1[base..], g, &self.lift, d);
                wts.push(w);
                cnt += 1;
            }
            counts.push(cnt);
        }
        let rows = wts.len();
        let mut h2 = vec![0f32; rows * h];
        self.fc2
            .forward_prec(self.prec, &h1, h, rows, &mut h2, h, Epilogue::RELU);
        // z = Σ w h2 per query; pre-fill g1's output with (Σ w) m.
        let mut z = vec![0f32; nq * h];
        let mut g1 = vec![0f32; nq * h];
        let mut r = 0;
        for qi in 0..nq {
            let zq = &mut z[qi * h..(qi + 1) * h];
            let mut wsum = 0.0f32;
            for _ in 0..counts[qi] {
                let w = wts[r];
                wsum += w;
                axpy(zq, w, &h2[r * h..(r + 1) * h]);
                r += 1;
            }
            for (gq, m) in g1[qi * h..(qi + 1) * h].iter_mut().zip(&self.g1_m) {
                *gq = wsum * m;
            }
        }
        self.g1
            .forward_prec(self.prec, &z, h, nq, &mut g1, h, Epilogue::ACCUMULATE_RELU);
        let mut g2 = vec![0f32; nq * 64];
        self.g2
            .forward_prec(self.prec, &g1, h, nq, &mut g2, 64, Epilogue::RELU);
        let mut v = vec![0f32; nq * 3];
        self.g3
            .forward_prec(self.prec, &g2, 64, nq, &mut v, 3, Epilogue::LINEAR);
        for qi in 0..nq {
            out[qi] = [v[3 * qi], v[3 * qi + 1], v[3 * qi + 2]];
        }
    }
}

impl GradientField for PsrModel {
    type Context = PsrContext;

    fn name(&self) -> &str {
        "psr"
    }

    fn default_steps(&self) -> u32 {
        self.steps
    }

    fn step_size(&self, t: u32) -> f32 {
        (self.step_size as f64 * (self.step_decay as f64).powi(t as i32)) as f32
    }

    fn patch_frame(&self) -> PatchFrame {
        self.patch_frame
    }

    fn prepare(&self, noisy: &[Point3]) -> Result<PsrContext> {
        let _s = tracing::debug_span!("psr_prepare", n = noisy.len()).entered();
        gpcd_core::geometry::cloud::check_points(noisy, "patch")?;
        let order = morton_order(noisy);
        let sorted: Vec<Point3> = order.iter().map(|&i| noisy[i as usize]).collect();
        let feat = self.features(&sorted);
        let n = noisy.len();
        let mut g = vec![0f32; n * WIDTH];
        par_rows(&feat, FEAT, &mut g, WIDTH, |xs, rows, ys| {
            self.ctx_proj
                .forward_prec(self.prec, xs, FEAT, rows, ys, WIDTH, Epilogue::LINEAR)
        });
        Ok(PsrContext {
            noisy: noisy.to_vec(),
            index: KnnIndex::new(&sorted),
            sorted,
            order,
            g,
            cache: std::sync::Mutex::new(Vec::new()),
        })
    }

    fn step(&self, ctx: &PsrContext, current: &mut [Point3], t: u32) -> Result<()> {
        if current.iter().any(|p| !p.iter().all(|c| c.is_finite())) {
            return Err(Error::Other("psr step: non-finite query point".into()));
        }
        let v = self.field(ctx, current);
        let s = self.step_size(t);
        for (p, g) in current.iter_mut().zip(&v) {
            for a in 0..3 {
                p[a] += s * g[a];
            }
        }
        Ok(())
    }
}
