//! The Score-based denoising backbone (Luo & Hu, ICCV 2021): a dynamic-graph EdgeConv feature
//! extractor (60 channels per point) and a conditional score network evaluated on the 4-NN
//! frames of every noisy point, run as gradient ascent on the scatter-summed scores.
//!
//! Frames and units: everything here works in the *model frame* — the patch (or cloud) after
//! unit-sphere normalisation. Scores are displacements in that frame.
//!
//! ## Algebraic shortcuts (exact in real arithmetic; f32 rounding differs by ~1e-7 relative)
//! - **Code split.** The network input is `c = [r, h_i]` (relative position, 60-d code of the
//!   original point `i`). `conv_p` and every block's `fc_c` are linear in `c`, so
//!   `W c + b = W_r r + (W_h h_i + b)`. The code parts `W_h h_i + b` (one 128-vector for
//!   `conv_p` and one per block) are computed once per point in [`GradientField::prepare`]
//!   and reused by its 4 frame rows at all 30 steps; per row only the 3-column `W_r r` remains.
//! - **fc_1 bias** is folded into the block's code vector (both are added to `net`).
//! - **BatchNorm.** `bn_1` follows `fc_0` directly, so it is folded into `fc_0`'s weights and
//!   bias (`diag(s) W`, `s ⊙ b + t`). `bn_0` and `bn_out` act on the residual stream, which is
//!   also used unnormalised, so they stay as a fused scale-shift-ReLU pass.
//! - The 4 frames of a step are the 4 nearest *current* points of each original point, found
//!   by an exact SIMD brute-force scan (small patches) or a k-d tree (large ones).

use crate::backbone::{GradientField, PatchFrame};
use crate::dense_knn::{Soa, knn_brute};
use crate::kernels::{Dense, Epilogue, Precision};
use crate::layers::{Affine, BatchNorm, EdgeConvConfig, EdgeConvNet};
use crate::simd::residual_bn_relu;
use crate::weights::WeightFile;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{KnnIndex, Point3};
use rayon::prelude::*;
use std::path::Path;

/// Hidden width of the score network.
pub const HIDDEN: usize = 128;
/// Residual blocks.
pub const BLOCKS: usize = 4;
/// Code (feature) channels.
pub const CODE: usize = 60;
/// Score functions ensembled per point (its 4-NN among the current points).
pub const FRAME_K: usize = 4;
/// Per-point precomputed vectors: `conv_p` code part plus one per block.
const TERMS: usize = 1 + BLOCKS;
/// Patches up to this many points use the brute-force 4-NN scan per step.
const BRUTE_MAX: usize = 4096;

#[derive(Clone, Debug)]
struct Block {
    bn0: BatchNorm,
    /// `fc_0` with `bn_1` folded in.
    fc0: Dense,
    /// `fc_1` without bias (its bias lives in the code term).
    fc1: Dense,
    /// xyz columns of `fc_c`, stored `[axis][channel]`.
    c_xyz: Vec<f32>,
    /// Code columns of `fc_c`, bias = `fc_c.bias + fc_1.bias`.
    c_code: Dense,
}

/// The conditional score network (175,747 parameters).
#[derive(Clone, Debug)]
pub struct ScoreNet {
    /// xyz columns of `conv_p`, `[axis][channel]`.
    p_xyz: Vec<f32>,
    /// Code columns of `conv_p` with its bias.
    p_code: Dense,
    blocks: Vec<Block>,
    bn_out: BatchNorm,
    conv_out: Dense,
    prec: Precision,
}

fn xyz_columns(a: &Affine) -> Vec<f32> {
    let mut out = vec![0f32; 3 * a.n_out];
    for c in 0..a.n_out {
        for ax in 0..3 {
            out[ax * a.n_out + c] = a.weight[c * a.n_in + ax];
        }
    }
    out
}

/// Scratch buffers for one chunk of rows.
struct Scratch {
    net: Vec<f32>,
    u: Vec<f32>,
    t: Vec<f32>,
    out: Vec<f32>,
}

impl Scratch {
    fn new(rows: usize) -> Scratch {
        Scratch {
            net: vec![0f32; rows * HIDDEN],
            u: vec![0f32; rows * HIDDEN],
            t: vec![0f32; rows * HIDDEN],
            out: vec![0f32; rows * 3],
        }
    }
}

impl ScoreNet {
    fn load(w: &mut WeightFile, prec: Precision) -> Result<ScoreNet> {
        let c_dim = 3 + CODE;
        let conv_p = Affine::load(w, "score_net.conv_p", c_dim, HIDDEN, 1)?;
        let mut blocks = Vec::with_capacity(BLOCKS);
        for b in 0..BLOCKS {
            let pre = format!("score_net.blocks.{b}");
            let bn0 = BatchNorm::load(w, &format!("{pre}.bn_0"), HIDDEN)?;
            let bn1 = BatchNorm::load(w, &format!("{pre}.bn_1"), HIDDEN)?;
            let fc0 = Affine::load(w, &format!("{pre}.fc_0"), HIDDEN, HIDDEN, 1)?.then_bn(&bn1);
            let fc1 = Affine::load(w, &format!("{pre}.fc_1"), HIDDEN, HIDDEN, 1)?;
            let fcc = Affine::load(w, &format!("{pre}.fc_c"), c_dim, HIDDEN, 1)?;
            let bias: Vec<f32> = fcc.bias.iter().zip(&fc1.bias).map(|(a, b)| a + b).collect();
            blocks.push(Block {
                bn0,
                fc0: fc0.dense(),
                fc1: Dense::new(HIDDEN, HIDDEN, fc1.weight.clone(), None),
                c_xyz: xyz_columns(&fcc),
                c_code: Dense::new(CODE, HIDDEN, fcc.columns(3, c_dim), Some(bias)),
            });
        }
        let bn_out = BatchNorm::load(w, "score_net.bn_out", HIDDEN)?;
        let conv_out = Affine::load(w, "score_net.conv_out", HIDDEN, 3, 1)?;
        Ok(ScoreNet {
            p_xyz: xyz_columns(&conv_p),
            p_code: Dense::new(
                CODE,
                HIDDEN,
                conv_p.columns(3, c_dim),
                Some(conv_p.bias.clone()),
            ),
            blocks,
            bn_out,
            conv_out: conv_out.dense(),
            prec,
        })
    }

    /// Per-point code terms (`n × TERMS × HIDDEN`) from codes `h` (`n × CODE`).
    fn code_terms(&self, h: &[f32]) -> Vec<f32> {
        let n = h.len() / CODE;
        let mut terms = vec![0f32; n * TERMS * HIDDEN];
        const PTS: usize = 64;
        terms
            .par_chunks_mut(PTS * TERMS * HIDDEN)
            .enumerate()
            .for_each(|(ci, tt)| {
                let np = tt.len() / (TERMS * HIDDEN);
                let hs = &h[ci * PTS * CODE..(ci * PTS + np) * CODE];
                let ld = TERMS * HIDDEN;
                self.p_code
                    .forward_prec(self.prec, hs, CODE, np, tt, ld, Epilogue::LINEAR);
                for (b, blk) in self.blocks.iter().enumerate() {
                    let dst = &mut tt[(1 + b) * HIDDEN..];
                    blk.c_code
                        .forward_prec(self.prec, hs, CODE, np, dst, ld, Epilogue::LINEAR);
                }
            });
        terms
    }

    /// Scores of `rows` relative positions; row `r` uses the code terms of point `owner[r]`.
    fn eval_rows(
        &self,
        rel: &[Point3],
        owner: &[u32],
        terms: &[f32],
        s: &mut Scratch,
        out: &mut [Point3],
    ) {
        let rows = rel.len();
        let h = HIDDEN;
        let term = |r: usize, t: usize| {
            let i = owner[r] as usize;
            &terms[(i * TERMS + t) * h..(i * TERMS + t + 1) * h]
        };
        // net = W_r r + (W_h h_i + b), then u = relu(bn_0(net)).
        let bn = &self.blocks[0].bn0;
        for r in 0..rows {
            let (net, u) = (&mut s.net[r * h..(r + 1) * h], &mut s.u[r * h..(r + 1) * h]);
            residual_bn_relu(
                net,
                u,
                term(r, 0),
                &self.p_xyz,
                rel[r],
                &bn.scale,
                &bn.shift,
                false,
            );
        }
        for (b, blk) in self.blocks.iter().enumerate() {
            // t = relu(bn_1(fc_0(u)));  net += fc_1(t).
            blk.fc0
                .forward_prec(self.prec, &s.u, h, rows, &mut s.t, h, Epilogue::RELU);
            blk.fc1.forward_prec(
                self.prec,
                &s.t,
                h,
                rows,
                &mut s.net,
                h,
                Epilogue {
                    bias: false,
                    accumulate: true,
                    relu: false,
                },
            );
            // net += W_c,r r + (W_c,h h_i + b_c + b_1); u = relu(bn(net)) for the next stage.
            let next_bn = match self.blocks.get(b + 1) {
                Some(nb) => &nb.bn0,
                None => &self.bn_out,
            };
            for r in 0..rows {
                let (net, u) = (&mut s.net[r * h..(r + 1) * h], &mut s.u[r * h..(r + 1) * h]);
                residual_bn_relu(
                    net,
                    u,
                    term(r, 1 + b),
                    &blk.c_xyz,
                    rel[r],
                    &next_bn.scale,
                    &next_bn.shift,
                    true,
                );
            }
        }
        // out = conv_out(relu(bn_out(net))).
        self.conv_out
            .forward_prec(self.prec, &s.u, h, rows, &mut s.out, 3, Epilogue::LINEAR);
        for r in 0..rows {
            out[r] = [s.out[3 * r], s.out[3 * r + 1], s.out[3 * r + 2]];
        }
    }
}

/// The Score-based backbone with its published weights.
#[derive(Clone, Debug)]
pub struct ScoreModel {
    features: EdgeConvNet,
    net: ScoreNet,
    /// Step size at t = 0 (published 0.2).
    pub step_size: f32,
    /// Step decay per step (published 0.95).
    pub step_decay: f32,
    /// Steps of the schedule (published 30).
    pub steps: u32,
    /// Frame of the patches it was trained on (weights metadata; published: as cut).
    pub patch_frame: PatchFrame,
}

/// What [`ScoreModel::prepare`] computes once per patch.
#[derive(Debug)]
pub struct ScoreContext {
    /// The noisy patch (model frame); frames are centred on these points.
    pub noisy: Vec<Point3>,
    /// Per-point code terms (`n × (1 + BLOCKS) × 128`).
    terms: Vec<f32>,
    /// Frame-neighbour cache carried from step to step.
    frames: std::sync::Mutex<FrameSearch>,
}

impl ScoreModel {
    /// Loads the published weights from `path` (a `score-denoise.safetensors`).
    pub fn load(path: &Path, prec: Precision) -> Result<ScoreModel> {
        let _s = tracing::info_span!("load_score", path = %path.display()).entered();
        let mut w = WeightFile::open(path)?;
        let patch_frame = PatchFrame::from_metadata(w.metadata(), path)?;
        let features = EdgeConvNet::load(&mut w, "feature_net", EdgeConvConfig::SCORE, prec)?;
        let net = ScoreNet::load(&mut w, prec)?;
        w.finish()?;
        Ok(ScoreModel {
            features,
            net,
            step_size: 0.2,
            step_decay: 0.95,
            steps: 30,
            patch_frame,
        })
    }

    /// Loads `path`, or the shared published weights when `None`.
    pub fn load_default(path: Option<&Path>, prec: Precision) -> Result<ScoreModel> {
        let p = resolve_weights(path, "models/score-denoise.safetensors")?;
        ScoreModel::load(&p, prec)
    }

    /// The 60-channel features of `points` (one patch, model frame), `n × 60` row-major.
    pub fn features(&self, points: &[Point3]) -> Vec<f32> {
        self.features.forward(points, None)
    }

    /// ScoreNet outputs for relative positions `rel` sharing the code `code` (60 values).
    pub fn scores(&self, code: &[f32], rel: &[Point3]) -> Vec<Point3> {
        assert_eq!(code.len(), CODE, "Score code size");
        let terms = self.net.code_terms(code);
        let owner = vec![0u32; rel.len()];
        let mut s = Scratch::new(rel.len());
        let mut out = vec![[0f32; 3]; rel.len()];
        self.net.eval_rows(rel, &owner, &terms, &mut s, &mut out);
        out
    }
}

/// `path` if given (must exist), else the shared asset `rel`.
pub(crate) fn resolve_weights(path: Option<&Path>, rel: &str) -> Result<std::path::PathBuf> {
    match path {
        Some(p) => Ok(p.to_path_buf()),
        None => gpcd_core::util::paths::shared_path(rel).ok_or_else(|| Error::Weights {
            path: std::path::PathBuf::from(format!("../shared/{rel}")),
            reason: "not found (the published weights are not shipped); set GPCD_SHARED_DIR, \
                     pass a weights file, or use our own: --weights embedded:psr-scratch.safetensors \
                     / embedded:score-scratch.safetensors (`gpcd methods` lists them)"
                .into(),
        }),
    }
}

/// Candidates kept per original point by the frame search (see [`FrameSearch`]).
const CAND: usize = 16;

/// Exact 4-NN of the fixed original points among the moving current points, step after step.
///
/// At a *refresh* the `CAND` nearest current points of every original point `x_i` are stored
/// with `ρ_i`, the distance to the nearest point *not* kept, and the current positions are
/// remembered as anchors. At a later step let `D = max_j |cur_j − anchor_j|`; every point not
/// kept is at least `ρ_i − D` away from `x_i`, so when the 4th-nearest kept point is closer
/// than that, the 4 kept ones are the exact answer. Queries that fail the test are answered by
/// a full scan; the lists are refreshed when `D` passes 0.6 × the median `ρ` or more than
/// 2 % of the queries needed a full scan at the previous step.
/// Ties are ordered by (distance, index) exactly as the full scan orders them.
#[derive(Debug, Default)]
pub(crate) struct FrameSearch {
    anchor: Vec<Point3>,
    cand: Vec<u32>,
    rho: Vec<f32>,
    rho_median: f32,
    last_fallbacks: usize,
    /// Statistics: full-scan fallbacks and refreshes so far.
    pub fallbacks: usize,
    pub refreshes: usize,
}

fn d2(a: Point3, b: Point3) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

impl FrameSearch {
    /// The `FRAME_K` nearest `current` points of every `queries` point (`n × FRAME_K`).
    pub(crate) fn knn(&mut self, queries: &[Point3], current: &[Point3]) -> Vec<u32> {
        let n = current.len();
        let k = FRAME_K;
        let flat_c: Vec<f32> = current.iter().flatten().copied().collect();
        let flat_q: Vec<f32> = queries.iter().flatten().copied().collect();
        if n <= CAND + 1 {
            return knn_brute(&flat_q, &flat_c, 3, k, false);
        }
        if n > BRUTE_MAX {
            return KnnIndex::new(current).knn_batch(queries, k, false).idx;
        }
        let mut dmax = if self.anchor.len() == n && self.rho.len() == queries.len() {
            self.anchor
                .iter()
                .zip(current)
                .map(|(a, c)| d2(*a, *c))
                .fold(0.0f32, f32::max)
                .sqrt()
        } else {
            f32::INFINITY
        };
        // Refresh when the bound gets loose: large movement, or many full scans last time.
        if dmax > 0.6 * self.rho_median || self.last_fallbacks * 50 > queries.len() {
            tracing::trace!(
                dmax,
                rho_median = self.rho_median,
                last = self.last_fallbacks,
                "frame search refresh"
            );
            let all = knn_brute(&flat_q, &flat_c, 3, CAND + 1, false);
            self.cand.clear();
            self.rho.clear();
            for (qi, row) in all.chunks_exact(CAND + 1).enumerate() {
                self.cand.extend_from_slice(&row[..CAND]);
                self.rho
                    .push(d2(current[row[CAND] as usize], queries[qi]).sqrt());
            }
            let mut r = self.rho.clone();
            let mid = r.len() / 2;
            r.select_nth_unstable_by(mid, f32::total_cmp);
            self.rho_median = r[mid];
            self.anchor = current.to_vec();
            self.refreshes += 1;
            dmax = 0.0;
        }
        let soa = Soa::new(&flat_c, 3);
        let mut out = vec![0u32; queries.len() * k];
        const CHUNK: usize = 64;
        let fallbacks: usize = out
            .par_chunks_mut(CHUNK * k)
            .enumerate()
            .map(|(ci, rows)| {
                let mut fb = 0;
                let mut scratch = [0f32; FRAME_K];
                for (r, row) in rows.chunks_exact_mut(k).enumerate() {
                    let qi = ci * CHUNK + r;
                    let q = queries[qi];
                    let mut best = [(f32::INFINITY, u32::MAX); FRAME_K];
                    for &j in &self.cand[qi * CAND..(qi + 1) * CAND] {
                        let d = d2(current[j as usize], q);
                        if d < best[k - 1].0 || (d == best[k - 1].0 && j < best[k - 1].1) {
                            let mut pos = k - 1;
                            while pos > 0
                                && (best[pos - 1].0 > d
                                    || (best[pos - 1].0 == d && best[pos - 1].1 > j))
                            {
                                best[pos] = best[pos - 1];
                                pos -= 1;
                            }
                            best[pos] = (d, j);
                        }
                    }
                    let bound = self.rho[qi] - dmax;
                    if bound > 0.0 && best[k - 1].0.sqrt() < bound * (1.0 - 1e-5) {
                        for (slot, b) in row.iter_mut().zip(&best) {
                            *slot = b.1;
                        }
                    } else {
                        soa.knn_into(&flat_q[qi * 3..qi * 3 + 3], row, &mut scratch);
                        fb += 1;
                    }
                }
                fb
            })
            .sum();
        self.fallbacks += fallbacks;
        self.last_fallbacks = fallbacks;
        out
    }
}

impl GradientField for ScoreModel {
    type Context = ScoreContext;

    fn name(&self) -> &str {
        "score"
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

    fn prepare(&self, noisy: &[Point3]) -> Result<ScoreContext> {
        let _s = tracing::debug_span!("score_prepare", n = noisy.len()).entered();
        gpcd_core::geometry::cloud::check_points(noisy, "patch")?;
        let feat = self.features(noisy);
        let terms = self.net.code_terms(&feat);
        Ok(ScoreContext {
            noisy: noisy.to_vec(),
            terms,
            frames: std::sync::Mutex::new(FrameSearch::default()),
        })
    }

    fn step(&self, ctx: &ScoreContext, current: &mut [Point3], t: u32) -> Result<()> {
        let n = ctx.noisy.len();
        if current.len() != n {
            return Err(Error::Mismatch(format!(
                "score step: {} current points for a patch of {n}",
                current.len()
            )));
        }
        let nn = {
            let mut fs = ctx
                .frames
                .lock()
                .map_err(|_| Error::Other("score frame cache poisoned".into()))?;
            fs.knn(&ctx.noisy, current)
        };
        // 56 points = 224 rows: 16 full 14-row f32 tiles and 7 full 32-row AMX blocks.
        const PTS: usize = 56;
        let mut scores = vec![[0f32; 3]; n * FRAME_K];
        scores
            .par_chunks_mut(PTS * FRAME_K)
            .enumerate()
            .for_each(|(ci, out)| {
                let rows = out.len();
                let r0 = ci * PTS * FRAME_K;
                let mut rel = Vec::with_capacity(rows);
                let mut owner = Vec::with_capacity(rows);
                for r in 0..rows {
                    let i = (r0 + r) / FRAME_K;
                    let q = current[nn[r0 + r] as usize];
                    let x = ctx.noisy[i];
                    rel.push([q[0] - x[0], q[1] - x[1], q[2] - x[2]]);
                    owner.push(i as u32);
                }
                let mut s = Scratch::new(rows);
                self.net.eval_rows(&rel, &owner, &ctx.terms, &mut s, out);
            });
        // Scatter-sum in row order (deterministic), then move all points at once.
        let mut acc = vec![[0f32; 3]; n];
        for (r, sc) in scores.iter().enumerate() {
            let j = nn[r] as usize;
            for a in 0..3 {
                acc[j][a] += sc[a];
            }
        }
        let s = self.step_size(t);
        for (p, g) in current.iter_mut().zip(&acc) {
            for a in 0..3 {
                p[a] += s * g[a];
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    #[test]
    fn frame_search_is_exact_while_points_move() {
        let mut r = Rng::new(9);
        let noisy: Vec<Point3> = (0..1500)
            .map(|_| {
                let u = r.unit_vector();
                [u[0] as f32, u[1] as f32, (u[2] * 0.3) as f32]
            })
            .collect();
        let mut cur = noisy.clone();
        let mut fs = FrameSearch::default();
        for step in 0..25 {
            let got = fs.knn(&noisy, &cur);
            let qf: Vec<f32> = noisy.iter().flatten().copied().collect();
            let cf: Vec<f32> = cur.iter().flatten().copied().collect();
            assert_eq!(got, knn_brute(&qf, &cf, 3, FRAME_K, false), "step {step}");
            // Move every point a little, a few points a lot.
            let scale = 0.02 * 0.9f64.powi(step);
            for (i, p) in cur.iter_mut().enumerate() {
                let big = if i % 97 == 0 { 5.0 } else { 1.0 };
                for a in 0..3 {
                    p[a] += (big * scale * r.normal()) as f32;
                }
            }
        }
        assert!(fs.refreshes >= 1);
        assert!(fs.fallbacks < 25 * 1500 / 2, "fallbacks {}", fs.fallbacks);
    }
}
