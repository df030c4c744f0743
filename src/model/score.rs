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

use crate::error::{Error, Result};
use crate::geometry::{KnnIndex, Point3};
use crate::model::backbone::GradientField;
use crate::model::dense_knn::knn_brute;
use crate::model::kernels::{Dense, Epilogue, Precision};
use crate::model::simd::residual_bn_relu;
use crate::model::layers::{Affine, BatchNorm, EdgeConvConfig, EdgeConvNet};
use crate::model::weights::WeightFile;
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
            p_code: Dense::new(CODE, HIDDEN, conv_p.columns(3, c_dim), Some(conv_p.bias.clone())),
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
                self.p_code.forward_prec(self.prec, hs, CODE, np, tt, ld, Epilogue::LINEAR);
                for (b, blk) in self.blocks.iter().enumerate() {
                    let dst = &mut tt[(1 + b) * HIDDEN..];
                    blk.c_code.forward_prec(self.prec, hs, CODE, np, dst, ld, Epilogue::LINEAR);
                }
            });
        terms
    }

    /// Scores of `rows` relative positions; row `r` uses the code terms of point `owner[r]`.
    fn eval_rows(&self, rel: &[Point3], owner: &[u32], terms: &[f32], s: &mut Scratch, out: &mut [Point3]) {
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
            residual_bn_relu(net, u, term(r, 0), &self.p_xyz, rel[r], &bn.scale, &bn.shift, false);
        }
        for (b, blk) in self.blocks.iter().enumerate() {
            // t = relu(bn_1(fc_0(u)));  net += fc_1(t).
            blk.fc0.forward_prec(self.prec, &s.u, h, rows, &mut s.t, h, Epilogue::RELU);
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
                residual_bn_relu(net, u, term(r, 1 + b), &blk.c_xyz, rel[r], &next_bn.scale, &next_bn.shift, true);
            }
        }
        // out = conv_out(relu(bn_out(net))).
        self.conv_out.forward_prec(self.prec, &s.u, h, rows, &mut s.out, 3, Epilogue::LINEAR);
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
}

/// What [`ScoreModel::prepare`] computes once per patch.
#[derive(Clone, Debug)]
pub struct ScoreContext {
    /// The noisy patch (model frame); frames are centred on these points.
    pub noisy: Vec<Point3>,
    /// Per-point code terms (`n × (1 + BLOCKS) × 128`).
    terms: Vec<f32>,
}

impl ScoreModel {
    /// Loads the published weights from `path` (a `score-denoise.safetensors`).
    pub fn load(path: &Path, prec: Precision) -> Result<ScoreModel> {
        let _s = tracing::info_span!("load_score", path = %path.display()).entered();
        let mut w = WeightFile::open(path)?;
        let features = EdgeConvNet::load(&mut w, "feature_net", EdgeConvConfig::SCORE, prec)?;
        let net = ScoreNet::load(&mut w, prec)?;
        w.finish()?;
        Ok(ScoreModel {
            features,
            net,
            step_size: 0.2,
            step_decay: 0.95,
            steps: 30,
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
        None => crate::util::paths::shared_path(rel).ok_or_else(|| Error::Weights {
            path: std::path::PathBuf::from(format!("../shared/{rel}")),
            reason: "not found; pass a weights file or set GPCD_SHARED_DIR".into(),
        }),
    }
}

/// `k` nearest `cands` of each query point (exact; brute force for small sets).
pub(crate) fn knn_points(queries: &[Point3], cands: &[Point3], k: usize) -> Vec<u32> {
    if cands.len() <= BRUTE_MAX {
        let q: Vec<f32> = queries.iter().flatten().copied().collect();
        let c: Vec<f32> = cands.iter().flatten().copied().collect();
        knn_brute(&q, &c, 3, k, false)
    } else {
        KnnIndex::new(cands).knn_batch(queries, k, false).idx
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

    fn prepare(&self, noisy: &[Point3]) -> Result<ScoreContext> {
        let _s = tracing::debug_span!("score_prepare", n = noisy.len()).entered();
        crate::geometry::cloud::check_points(noisy, "patch")?;
        let feat = self.features(noisy);
        let terms = self.net.code_terms(&feat);
        Ok(ScoreContext {
            noisy: noisy.to_vec(),
            terms,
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
        let nn = knn_points(&ctx.noisy, current, FRAME_K);
        const PTS: usize = 32;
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
