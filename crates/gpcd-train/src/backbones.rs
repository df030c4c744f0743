//! The Score-based and PSR backbones in training form (reverse-mode tape), their objectives
//! (shared/spec/backbones.md), and a [`GradientField`] over the same weights so a backbone
//! being trained can be validated — and used — without a separate inference port.
//!
//! Tensor names and shapes are exactly those of the published state dicts (1×1 convs kept
//! as `(out, in, 1)` / `(out, in, 1, 1)` in files, viewed as `(out, in)` matrices), so the
//! published weights load by name for fine-tuning and the files this trainer writes load in
//! the inference port. BatchNorm runs in training mode (batch statistics, running averages
//! updated with momentum 0.1) or frozen (running statistics), per [`BnMode`].
//!
//! Both networks' first dense layers are recorded factorised (per-point products gathered
//! per edge instead of per-edge products on concatenated features): the same function, a
//! fraction of the memory traffic. The Score network's conditioning code enters every
//! `[r, h]` layer the same way (code terms per frame centre, gathered per frame point).

use crate::data::TrainPatch;
use crate::graph::{BnMode as TapeBn, Graph, Var};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::KnnIndex;
use gpcd_core::util::Rng;
use gpcd_model::backbone::GradientField;
use gpcd_model::params::{ParamSet, TensorFile};
use gpcd_model::tensor::Mat;
use std::path::Path;

/// Which backbone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// Score-based denoising network (Luo & Hu 2021).
    Score,
    /// Point Set Resampling (Chen et al. 2022).
    Psr,
}

impl Arch {
    /// `score` / `psr`.
    pub fn name(self) -> &'static str {
        match self {
            Arch::Score => "score",
            Arch::Psr => "psr",
        }
    }
}

/// The dense EdgeConv encoder of either backbone.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderArch {
    /// Units (Score 4, PSR 7).
    pub units: usize,
    /// Transform width (Score 24, PSR 48).
    pub width: usize,
    /// Growth per dense layer (Score 12, PSR 24).
    pub growth: usize,
    /// Dense layers per unit (Score 3, PSR 5).
    pub layers: usize,
    /// Neighbours (Score 16, PSR 30), self excluded.
    pub k: usize,
    /// kNN in each unit's feature space (Score) instead of xyz once (PSR).
    pub dynamic: bool,
}

impl EncoderArch {
    /// The published Score feature extractor.
    pub const SCORE: EncoderArch = EncoderArch {
        units: 4,
        width: 24,
        growth: 12,
        layers: 3,
        k: 16,
        dynamic: true,
    };
    /// The published PSR encoder.
    pub const PSR: EncoderArch = EncoderArch {
        units: 7,
        width: 48,
        growth: 24,
        layers: 5,
        k: 30,
        dynamic: false,
    };

    /// Channels per point out of every unit.
    pub fn out_channels(&self) -> usize {
        self.width + self.layers * self.growth
    }
}

/// How BatchNorm layers run while training.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BnMode {
    /// Batch statistics; running statistics updated (momentum 0.1, unbiased variance).
    Train,
    /// Running statistics, never updated (fine-tuning with small batches).
    Frozen,
}

/// A backbone's weights in training form.
#[derive(Clone, Debug, PartialEq)]
pub struct TapeBackbone {
    /// Which network.
    pub arch: Arch,
    /// Encoder architecture.
    pub enc: EncoderArch,
    /// Every tensor (names as in the published files).
    pub params: ParamSet,
    /// Step schedule: `s_t = step0 · decay^t`, `steps` steps.
    pub step0: f32,
    /// Step decay per step.
    pub decay: f32,
    /// Steps of the schedule.
    pub steps: u32,
}

fn shapes_linear(
    v: &mut Vec<(String, Vec<usize>, bool)>,
    name: &str,
    out: usize,
    inp: usize,
    conv: usize,
) {
    let mut s = vec![out, inp];
    s.extend(std::iter::repeat_n(1, conv));
    v.push((format!("{name}.weight"), s, true));
    v.push((format!("{name}.bias"), vec![out], true));
}

fn shapes_bn(v: &mut Vec<(String, Vec<usize>, bool)>, name: &str, c: usize) {
    v.push((format!("{name}.weight"), vec![c], true));
    v.push((format!("{name}.bias"), vec![c], true));
    v.push((format!("{name}.running_mean"), vec![c], false));
    v.push((format!("{name}.running_var"), vec![c], false));
}

fn encoder_shapes(v: &mut Vec<(String, Vec<usize>, bool)>, prefix: &str, e: &EncoderArch) {
    let out = e.out_channels();
    for u in 0..e.units {
        let inp = if u == 0 { 3 } else { out };
        shapes_linear(
            v,
            &format!("{prefix}.transforms.{u}.linear"),
            e.width,
            inp,
            0,
        );
        let first_in = if u == 0 { e.width } else { 3 * e.width };
        shapes_linear(
            v,
            &format!("{prefix}.convs.{u}.layer_first.linear"),
            e.growth,
            first_in,
            0,
        );
        for d in 0..e.layers - 2 {
            shapes_linear(
                v,
                &format!("{prefix}.convs.{u}.layers.{d}.linear"),
                e.growth,
                e.growth * (d + 1) + e.width,
                0,
            );
        }
        shapes_linear(
            v,
            &format!("{prefix}.convs.{u}.layer_last.linear"),
            e.growth,
            e.growth * (e.layers - 1) + e.width,
            0,
        );
    }
}

/// Score network width.
const SCORE_W: usize = 128;
/// Score residual blocks.
const SCORE_BLOCKS: usize = 4;
/// PSR pointwise width.
const PSR_W: usize = 128;
/// PSR lift width.
const PSR_LIFT: usize = 64;
/// PSR context neighbours per query.
pub const PSR_KNN: usize = 24;
/// PSR fusion radius (model frame).
pub const PSR_RADIUS: f32 = 0.2;
/// Score frame neighbours at inference.
const SCORE_FRAME_K: usize = 4;

/// PSR's fusion weight `½(cos(π d / 0.2) + 1)` for `0 < d ≤ 0.2`, else 0 (`d` not squared).
pub fn cosine_weight(d: f32) -> f32 {
    if d > 0.0 && d <= PSR_RADIUS {
        0.5 * ((d * std::f32::consts::PI / PSR_RADIUS).cos() + 1.0)
    } else {
        0.0
    }
}

impl TapeBackbone {
    /// Every tensor name, shape and trainability of `arch` with encoder `enc`.
    pub fn tensor_shapes(arch: Arch, enc: &EncoderArch) -> Vec<(String, Vec<usize>, bool)> {
        let mut v = Vec::new();
        let f = enc.out_channels();
        match arch {
            Arch::Score => {
                encoder_shapes(&mut v, "feature_net", enc);
                let c = 3 + f;
                for b in 0..SCORE_BLOCKS {
                    let p = format!("score_net.blocks.{b}");
                    shapes_bn(&mut v, &format!("{p}.bn_0"), SCORE_W);
                    shapes_bn(&mut v, &format!("{p}.bn_1"), SCORE_W);
                    shapes_linear(&mut v, &format!("{p}.fc_0"), SCORE_W, SCORE_W, 1);
                    shapes_linear(&mut v, &format!("{p}.fc_1"), SCORE_W, SCORE_W, 1);
                    shapes_linear(&mut v, &format!("{p}.fc_c"), SCORE_W, c, 1);
                }
                shapes_bn(&mut v, "score_net.bn_out", SCORE_W);
                shapes_linear(&mut v, "score_net.conv_out", 3, SCORE_W, 1);
                shapes_linear(&mut v, "score_net.conv_p", SCORE_W, c, 1);
            }
            Arch::Psr => {
                encoder_shapes(&mut v, "encoder", enc);
                let pw = "vecfield.pointwise_convmlp";
                shapes_linear(&mut v, "vecfield.raise_xyz", PSR_LIFT, 3, 0);
                shapes_linear(&mut v, &format!("{pw}.0"), PSR_W, PSR_LIFT + f, 2);
                shapes_bn(&mut v, &format!("{pw}.1"), PSR_W);
                shapes_linear(&mut v, &format!("{pw}.3"), PSR_W, PSR_W, 2);
                shapes_bn(&mut v, &format!("{pw}.4"), PSR_W);
                shapes_linear(&mut v, &format!("{pw}.6"), 256, PSR_W, 2);
                shapes_bn(&mut v, &format!("{pw}.7"), 256);
                let gl = "vecfield.global_convmlp";
                shapes_linear(&mut v, &format!("{gl}.0"), PSR_W, 256, 1);
                shapes_bn(&mut v, &format!("{gl}.1"), PSR_W);
                shapes_linear(&mut v, &format!("{gl}.3"), 64, PSR_W, 1);
                shapes_bn(&mut v, &format!("{gl}.4"), 64);
                shapes_linear(&mut v, &format!("{gl}.6"), 3, 64, 1);
            }
        }
        v
    }

    /// The published architecture and schedule of `arch`.
    pub fn published_encoder(arch: Arch) -> EncoderArch {
        match arch {
            Arch::Score => EncoderArch::SCORE,
            Arch::Psr => EncoderArch::PSR,
        }
    }

    /// A freshly initialised network (PyTorch default init: weights and biases
    /// `U(±1/√fan_in)`, BN γ = 1, β = 0, running mean 0, variance 1), except that the Score
    /// decoder's residual blocks start with `fc_1.weight` = 0, as the reference
    /// `ResnetBlockConv1d` (Occupancy Networks' block, which Score reuses) initialises it: each
    /// block then starts as its shortcut plus the conditioning term.
    pub fn init(arch: Arch, enc: EncoderArch, seed: u64) -> Result<Self> {
        let mut params = ParamSet::new();
        let mut rng = Rng::new(seed);
        let shapes = Self::tensor_shapes(arch, &enc);
        for (i, (name, shape, trainable)) in shapes.iter().enumerate() {
            let n: usize = shape.iter().product();
            let is_bn = name.contains(".bn_") || {
                // PSR BN layers are the numbered entries without a 2-D weight.
                let w = shapes
                    .iter()
                    .find(|(nm, _, _)| nm == &format!("{}.weight", base(name)));
                w.is_some_and(|(_, s, _)| s.len() == 1)
            };
            let zero_residual = arch == Arch::Score
                && name.starts_with("score_net.blocks.")
                && name.ends_with(".fc_1.weight");
            let data = if zero_residual {
                vec![0.0; n]
            } else if name.ends_with("running_var") || (is_bn && name.ends_with(".weight")) {
                vec![1.0; n]
            } else if name.ends_with("running_mean") || (is_bn && name.ends_with(".bias")) {
                vec![0.0; n]
            } else {
                let fan_in = if name.ends_with(".weight") {
                    shape[1..].iter().product::<usize>()
                } else {
                    shapes[i - 1].1[1..].iter().product()
                };
                let bound = 1.0 / (fan_in as f64).sqrt();
                (0..n).map(|_| rng.range(-bound, bound) as f32).collect()
            };
            params.add(name, shape, data, *trainable)?;
        }
        let (step0, decay, steps) = match arch {
            Arch::Score => (0.2, 0.95, 30),
            Arch::Psr => (0.15, 0.98, 50),
        };
        Ok(TapeBackbone {
            arch,
            enc,
            params,
            step0,
            decay,
            steps,
        })
    }

    /// The published architecture with the weights of `path` (every tensor must be there).
    pub fn load(arch: Arch, path: &Path) -> Result<Self> {
        let file = TensorFile::read(path)?;
        let enc = match file.metadata.get("encoder") {
            Some(s) => serde_json::from_str(s).map_err(|e| Error::Weights {
                path: path.to_path_buf(),
                reason: format!("bad encoder metadata: {e}"),
            })?,
            None => Self::published_encoder(arch),
        };
        let mut net = Self::init(arch, enc, 0)?;
        net.params.load_from(path, true)?;
        Ok(net)
    }

    /// Writes the weights with exactly the published tensor names (no extras), plus metadata.
    pub fn save(
        &self,
        path: &Path,
        extra: &std::collections::BTreeMap<String, String>,
    ) -> Result<()> {
        let mut meta = extra.clone();
        meta.insert("arch".into(), self.arch.name().into());
        if self.enc != Self::published_encoder(self.arch) {
            meta.insert(
                "encoder".into(),
                serde_json::to_string(&self.enc).unwrap_or_default(),
            );
        }
        self.params.save(path, &meta)
    }

    fn p(&self, g: &mut Graph, name: &str) -> Result<Var> {
        let id = self.params.id(name)?;
        Ok(g.param(id, self.params.get(id)))
    }

    fn linear(&self, g: &mut Graph, x: Var, name: &str) -> Result<Var> {
        let w = self.p(g, &format!("{name}.weight"))?;
        let b = self.p(g, &format!("{name}.bias"))?;
        Ok(g.linear(x, w, Some(b)))
    }

    fn bn(
        &self,
        g: &mut Graph,
        x: Var,
        name: &str,
        mode: BnMode,
        stats: &mut Vec<BnStat>,
    ) -> Result<Var> {
        let gamma = self.p(g, &format!("{name}.weight"))?;
        let beta = self.p(g, &format!("{name}.bias"))?;
        match mode {
            BnMode::Train => {
                let y = g.batch_norm(x, gamma, beta, TapeBn::Train);
                stats.push(BnStat {
                    name: name.to_string(),
                    node: y,
                    rows: g.value(x).rows,
                });
                Ok(y)
            }
            BnMode::Frozen => {
                let m = self
                    .params
                    .get(self.params.id(&format!("{name}.running_mean"))?)
                    .data
                    .clone();
                let v = self
                    .params
                    .get(self.params.id(&format!("{name}.running_var"))?)
                    .data
                    .clone();
                Ok(g.batch_norm(x, gamma, beta, TapeBn::Eval { mean: &m, var: &v }))
            }
        }
    }

    /// Records the encoder on `points` (one patch) and returns its features (`n × C`).
    pub fn encoder_forward(&self, g: &mut Graph, points: &[Point3]) -> Result<Var> {
        let e = &self.enc;
        let prefix = match self.arch {
            Arch::Score => "feature_net",
            Arch::Psr => "encoder",
        };
        let n = points.len();
        if n <= e.k {
            return Err(Error::invalid(
                "backbone input",
                format!("needs more than {} points, got {n}", e.k),
            ));
        }
        let centre: Vec<u32> = (0..n as u32)
            .flat_map(|i| std::iter::repeat_n(i, e.k))
            .collect();
        let static_idx = if e.dynamic {
            None
        } else {
            Some(gpcd_core::geometry::knn::knn_self(points, e.k, false).idx)
        };
        let mut f = g.constant(Mat::from_points(points));
        for u in 0..e.units {
            let t = self.linear(g, f, &format!("{prefix}.transforms.{u}.linear"))?;
            let x = if u == 0 { t } else { g.relu(t) };
            let idx = match &static_idx {
                Some(i) => i.clone(),
                None => {
                    let xv = g.value(x);
                    gpcd_model::dense_knn::knn_brute(&xv.data, &xv.data, xv.cols, e.k, true)
                }
            };
            let conv = format!("{prefix}.convs.{u}");
            // layer_first on e = x_j − x_i (unit 0) or [x_i, x_j, x_j − x_i], factorised:
            //   W (x_j − x_i) = W x_j − W x_i;  W [x_i, x_j, x_j − x_i] = (W1 − W3) x_i + (W2 + W3) x_j.
            let w = self.p(g, &format!("{conv}.layer_first.linear.weight"))?;
            let b = self.p(g, &format!("{conv}.layer_first.linear.bias"))?;
            let c = e.width;
            let (wi, wj) = if u == 0 {
                let neg = g.scale(w, -1.0);
                (neg, w)
            } else {
                let w1 = g.columns(w, 0, c);
                let w2 = g.columns(w, c, 2 * c);
                let w3 = g.columns(w, 2 * c, 3 * c);
                (g.sub(w1, w3), g.add(w2, w3))
            };
            let qi = g.linear(x, wi, Some(b));
            let pj = g.linear(x, wj, None);
            let qe = g.gather(qi, centre.clone());
            let pe = g.gather(pj, idx.clone());
            let a = g.add(qe, pe);
            let mut news = vec![g.relu(a)]; // newest first
            let names: Vec<String> = (0..e.layers - 2)
                .map(|d| format!("{conv}.layers.{d}.linear"))
                .chain(std::iter::once(format!("{conv}.layer_last.linear")))
                .collect();
            for (li, name) in names.iter().enumerate() {
                // Input [new (newest first) …, x_i]: the x_i block is per point, gathered.
                let w = self.p(g, &format!("{name}.weight"))?;
                let b = self.p(g, &format!("{name}.bias"))?;
                let n_new = g.value(w).cols - c;
                let wx = g.columns(w, n_new, n_new + c);
                let xi = g.linear(x, wx, Some(b));
                let xe = g.gather(xi, centre.clone());
                let mut parts = Vec::new();
                let mut col = 0;
                for &nv in &news {
                    parts.push((nv, col));
                    col += g.value(nv).cols;
                }
                let r = g.linear_parts(&parts, w, None);
                let y = g.add(r, xe);
                let last = li + 1 == names.len();
                news.insert(0, if last { y } else { g.relu(y) });
            }
            let stacked = g.concat(&news);
            let pooled = g.group_max(stacked, e.k);
            f = g.concat(&[pooled, x]);
        }
        Ok(f)
    }

    /// ScoreNet on frame points: `rel` (`m × 3`, relative to each frame's centre), `owner[r]`
    /// = the row of `feat` holding the code of row `r`'s frame. Returns `m × 3` scores.
    pub fn score_forward(
        &self,
        g: &mut Graph,
        feat: Var,
        owner: Vec<u32>,
        rel: Mat,
        bn: BnMode,
        stats: &mut Vec<BnStat>,
    ) -> Result<Var> {
        let relv = g.constant(rel);
        // Layers on c = [r, h]: W c + b = W_r r + (W_h h + b) with the code part per owner.
        let cond = |g: &mut Graph, name: &str| -> Result<Var> {
            let w = self.p(g, &format!("{name}.weight"))?;
            let b = self.p(g, &format!("{name}.bias"))?;
            let cols = g.value(w).cols;
            let wh = g.columns(w, 3, cols);
            let h = g.linear(feat, wh, Some(b));
            let he = g.gather(h, owner.clone());
            let r = g.linear_parts(&[(relv, 0)], w, None);
            Ok(g.add(r, he))
        };
        let mut net = cond(g, "score_net.conv_p")?;
        for b in 0..SCORE_BLOCKS {
            let p = format!("score_net.blocks.{b}");
            let h = self.bn(g, net, &format!("{p}.bn_0"), bn, stats)?;
            let h = g.relu(h);
            let t = self.linear(g, h, &format!("{p}.fc_0"))?;
            let h = self.bn(g, t, &format!("{p}.bn_1"), bn, stats)?;
            let h = g.relu(h);
            let d = self.linear(g, h, &format!("{p}.fc_1"))?;
            let sc = cond(g, &format!("{p}.fc_c"))?;
            let s = g.add(net, d);
            net = g.add(s, sc);
        }
        let h = self.bn(g, net, "score_net.bn_out", bn, stats)?;
        let h = g.relu(h);
        self.linear(g, h, "score_net.conv_out")
    }

    /// PSR's gradient field at `queries` given the context features `feat` (rows = context
    /// points `ctx_points`, indexed by `ctx`). Returns `n_q × 3`.
    pub fn psr_field_forward(
        &self,
        g: &mut Graph,
        feat: Var,
        ctx: &KnnIndex,
        ctx_points: &[Point3],
        queries: &[Point3],
        bn: BnMode,
        stats: &mut Vec<BnStat>,
    ) -> Result<Var> {
        let nb = ctx.knn_batch(queries, PSR_KNN.min(ctx_points.len()), false);
        self.psr_field_rows(g, feat, ctx_points, queries, nb.idx, nb.dist2, bn, stats)
    }

    /// [`TapeBackbone::psr_field_forward`] with the neighbours given: `idx`/`dist2` hold
    /// `n_q × k` context rows and squared distances.
    pub fn psr_field_rows(
        &self,
        g: &mut Graph,
        feat: Var,
        ctx_points: &[Point3],
        queries: &[Point3],
        idx: Vec<u32>,
        dist2: Vec<f32>,
        bn: BnMode,
        stats: &mut Vec<BnStat>,
    ) -> Result<Var> {
        let nq = queries.len();
        if nq == 0 || !idx.len().is_multiple_of(nq) {
            return Err(Error::Mismatch("PSR field: neighbour rows".into()));
        }
        let k = idx.len() / nq;
        let mut rel = Mat::zeros(nq * k, 3);
        let mut w = vec![0f32; nq * k];
        for (r, (&j, &d2)) in idx.iter().zip(&dist2).enumerate() {
            let (p, q) = (ctx_points[j as usize], queries[r / k]);
            for a in 0..3 {
                rel.data[r * 3 + a] = p[a] - q[a];
            }
            w[r] = cosine_weight(d2.sqrt());
        }
        let relv = g.constant(rel);
        let lift = self.linear(g, relv, "vecfield.raise_xyz")?;
        let pw = "vecfield.pointwise_convmlp";
        // Layer 0 on [lift, F_j]: the F part per context point, gathered per neighbour.
        let w0 = self.p(g, &format!("{pw}.0.weight"))?;
        let b0 = self.p(g, &format!("{pw}.0.bias"))?;
        let cols = g.value(w0).cols;
        let wf = g.columns(w0, PSR_LIFT, cols);
        let fp = g.linear(feat, wf, Some(b0));
        let fe = g.gather(fp, idx);
        let lp = g.linear_parts(&[(lift, 0)], w0, None);
        let h = g.add(lp, fe);
        let h = self.bn(g, h, &format!("{pw}.1"), bn, stats)?;
        let h = g.relu(h);
        let h = self.linear(g, h, &format!("{pw}.3"))?;
        let h = self.bn(g, h, &format!("{pw}.4"), bn, stats)?;
        let h = g.relu(h);
        let h = self.linear(g, h, &format!("{pw}.6"))?;
        let h = self.bn(g, h, &format!("{pw}.7"), bn, stats)?;
        let fused = g.group_sum(h, k, Some(w));
        let gl = "vecfield.global_convmlp";
        let h = self.linear(g, fused, &format!("{gl}.0"))?;
        let h = self.bn(g, h, &format!("{gl}.1"), bn, stats)?;
        let h = g.relu(h);
        let h = self.linear(g, h, &format!("{gl}.3"))?;
        let h = self.bn(g, h, &format!("{gl}.4"), bn, stats)?;
        let h = g.relu(h);
        self.linear(g, h, &format!("{gl}.6"))
    }

    /// Folds the batch statistics of a training-mode forward into the running statistics:
    /// `r ← (1 − momentum) r + momentum · batch`, unbiased batch variance (PyTorch's
    /// training update is momentum 0.1; 1 / (b + 1) for batch `b` = 0, 1, … averages them).
    pub fn update_running_stats(
        &mut self,
        g: &Graph,
        stats: &[BnStat],
        momentum: f32,
    ) -> Result<()> {
        for s in stats {
            let Some((mean, var)) = g.batch_stats(s.node) else {
                continue;
            };
            let unbias = if s.rows > 1 {
                s.rows as f32 / (s.rows - 1) as f32
            } else {
                1.0
            };
            let mid = self.params.id(&format!("{}.running_mean", s.name))?;
            for (r, m) in self.params.get_mut(mid).data.iter_mut().zip(mean) {
                *r = (1.0 - momentum) * *r + momentum * m;
            }
            let vid = self.params.id(&format!("{}.running_var", s.name))?;
            for (r, v) in self.params.get_mut(vid).data.iter_mut().zip(var) {
                *r = (1.0 - momentum) * *r + momentum * v * unbias;
            }
        }
        Ok(())
    }
}

fn base(name: &str) -> &str {
    name.rsplit_once('.').map_or(name, |(b, _)| b)
}

/// A training-mode BatchNorm node whose statistics feed the running averages.
#[derive(Clone, Debug)]
pub struct BnStat {
    /// Layer name (prefix of `running_mean` / `running_var`).
    pub name: String,
    /// The BN output node.
    pub node: Var,
    /// Rows normalised (for the unbiased variance).
    pub rows: usize,
}

/// What [`TapeBackbone`] precomputes per patch for inference steps.
pub struct TapeContext {
    noisy: Vec<Point3>,
    feat: Mat,
    index: KnnIndex,
}

impl GradientField for TapeBackbone {
    type Context = TapeContext;

    fn name(&self) -> &str {
        self.arch.name()
    }

    fn default_steps(&self) -> u32 {
        self.steps
    }

    fn step_size(&self, t: u32) -> f32 {
        (self.step0 as f64 * (self.decay as f64).powi(t as i32)) as f32
    }

    fn prepare(&self, noisy: &[Point3]) -> Result<TapeContext> {
        gpcd_core::geometry::cloud::check_points(noisy, "patch")?;
        let mut g = Graph::new();
        let f = self.encoder_forward(&mut g, noisy)?;
        Ok(TapeContext {
            noisy: noisy.to_vec(),
            feat: g.value(f).clone(),
            index: KnnIndex::new(noisy),
        })
    }

    fn step(&self, ctx: &TapeContext, current: &mut [Point3], t: u32) -> Result<()> {
        if current.len() != ctx.noisy.len() {
            return Err(Error::Mismatch(format!(
                "step: {} current points for a patch of {}",
                current.len(),
                ctx.noisy.len()
            )));
        }
        let s = self.step_size(t);
        let mut g = Graph::new();
        let feat = g.constant(ctx.feat.clone());
        let mut none = Vec::new();
        match self.arch {
            Arch::Psr => {
                let out = self.psr_field_forward(
                    &mut g,
                    feat,
                    &ctx.index,
                    &ctx.noisy,
                    current,
                    BnMode::Frozen,
                    &mut none,
                )?;
                let o = g.value(out);
                for (i, p) in current.iter_mut().enumerate() {
                    for a in 0..3 {
                        p[a] += s * o.data[i * 3 + a];
                    }
                }
            }
            Arch::Score => {
                // 4 NN of every original point among the current points; the score of each
                // is added onto that neighbour.
                let k = SCORE_FRAME_K.min(current.len());
                let nb = KnnIndex::new(current).knn_batch(&ctx.noisy, k, false);
                let mut rel = Mat::zeros(ctx.noisy.len() * k, 3);
                let mut owner = Vec::with_capacity(ctx.noisy.len() * k);
                for (i, x) in ctx.noisy.iter().enumerate() {
                    for (jj, &j) in nb.row(i).iter().enumerate() {
                        let q = current[j as usize];
                        for a in 0..3 {
                            rel.data[(i * k + jj) * 3 + a] = q[a] - x[a];
                        }
                        owner.push(i as u32);
                    }
                }
                let out =
                    self.score_forward(&mut g, feat, owner, rel, BnMode::Frozen, &mut none)?;
                let o = g.value(out);
                let mut acc = vec![[0f32; 3]; current.len()];
                for (r, &j) in nb.idx.iter().enumerate() {
                    for a in 0..3 {
                        acc[j as usize][a] += o.data[r * 3 + a];
                    }
                }
                for (p, d) in current.iter_mut().zip(&acc) {
                    for a in 0..3 {
                        p[a] += s * d[a];
                    }
                }
            }
        }
        Ok(())
    }
}

/// Mean of the `m` nearest points of `index` to `q`, minus `q` (the spec's target).
fn target(index: &KnnIndex, pts: &[Point3], q: Point3, m: usize) -> Point3 {
    let hits = index.knn(&q, m);
    let mut c = [0f32; 3];
    for (j, _) in &hits {
        for a in 0..3 {
            c[a] += pts[*j as usize][a];
        }
    }
    let n = hits.len().max(1) as f32;
    [c[0] / n - q[0], c[1] / n - q[1], c[2] / n - q[2]]
}

/// The PSR objective's ground-truth target at every noisy point `q` of `p`: the mean of
/// the `m` nearest points of the clean context minus `q` (patch frame, one per noisy point).
pub fn psr_ground_targets(p: &TrainPatch, m: usize) -> Vec<Point3> {
    let clean_idx = KnnIndex::new(&p.context);
    p.noisy
        .iter()
        .map(|q| target(&clean_idx, &p.context, *q, m))
        .collect()
}

/// PyTorch's BatchNorm momentum: the weight of a training batch in the running statistics.
const BN_MOMENTUM: f32 = 0.1;

/// Settings of the backbone objectives.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjectiveConfig {
    /// Score: frame centres per patch (128).
    pub score_centres: usize,
    /// Score: frame size (32, includes the centre).
    pub score_frame: usize,
    /// Score: loss scale σ_dsm (0.01): loss = 0.5 · mean Σ‖·‖² / σ_dsm.
    pub score_dsm_sigma: f32,
    /// Clean neighbours averaged for the target (4).
    pub target_knn: usize,
    /// BatchNorm while training; absent = frozen when fine-tuning, train from scratch.
    /// (Batch statistics of a few centred patches differ strongly from the published running
    /// statistics: with 2 patches the Score objective of the published weights is 0.20 in
    /// train mode against 0.003 with running statistics, so fine-tuning freezes them.)
    pub bn: Option<BnMode>,
    /// Training batches whose mean BatchNorm statistics replace the initial running
    /// statistics before a fresh run's first step (0 = keep them). Meant for `bn = "frozen"`
    /// from scratch, whose layers would otherwise start as identities on unnormalised
    /// features. Not written when 0, so configs and checkpoints from before it still match.
    #[serde(skip_serializing_if = "is_zero")]
    pub bn_calibrate: usize,
}

/// serde's `skip_serializing_if` for counts whose 0 means "off".
pub(crate) fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl Default for ObjectiveConfig {
    fn default() -> Self {
        ObjectiveConfig {
            score_centres: 128,
            score_frame: 32,
            score_dsm_sigma: 0.01,
            target_knn: 4,
            bn: None,
            bn_calibrate: 0,
        }
    }
}

/// Loss and parameter gradients of one batch.
pub struct BatchLoss {
    /// Mean loss.
    pub loss: f64,
    /// Gradients (aligned with the parameter set); zeros where only the loss was asked for.
    pub grads: crate::optim::GradBuf,
}

impl TapeBackbone {
    /// The spec's objective on a batch of patches (one graph, so BatchNorm sees the whole
    /// batch); with [`BnMode::Train`] the running statistics are updated.
    pub fn train_batch(
        &mut self,
        batch: &[TrainPatch],
        cfg: &ObjectiveConfig,
        seed: u64,
    ) -> Result<BatchLoss> {
        self.objective_batch(batch, cfg, seed, 0, BN_MOMENTUM, true, None)
    }

    /// [`Self::train_batch`] with the targets given instead of the ground truth (PSR only):
    /// `targets[b][i]` is the target displacement at noisy point `i` of patch `b` (patch
    /// frame), e.g. a teacher's field mixed with [`psr_ground_targets`].
    pub fn train_batch_with_targets(
        &mut self,
        batch: &[TrainPatch],
        cfg: &ObjectiveConfig,
        seed: u64,
        targets: &[Vec<Point3>],
    ) -> Result<BatchLoss> {
        if self.arch != Arch::Psr {
            return Err(Error::invalid(
                "targets",
                "given targets (a teacher) are implemented for the PSR objective only",
            ));
        }
        if targets.len() != batch.len()
            || targets
                .iter()
                .zip(batch)
                .any(|(t, p)| t.len() != p.noisy.len())
        {
            return Err(Error::Mismatch(
                "given targets: one per noisy point of every patch".into(),
            ));
        }
        self.objective_batch(batch, cfg, seed, 0, BN_MOMENTUM, true, Some(targets))
    }

    /// Sets every BatchNorm layer's running statistics to the mean of the batch statistics
    /// of `batches` (each a training-mode forward of one batch; the objective's frames drawn
    /// from `seed`). Weights are not changed. Starting a from-scratch run with frozen
    /// BatchNorm this way makes the layers normalise at the start, as batch statistics do,
    /// while training and inference still compute the same function.
    pub fn calibrate_bn(
        &mut self,
        batches: &[Vec<TrainPatch>],
        cfg: &ObjectiveConfig,
        seed: u64,
    ) -> Result<()> {
        let obj = ObjectiveConfig {
            bn: Some(BnMode::Train),
            ..cfg.clone()
        };
        for (b, batch) in batches.iter().enumerate() {
            let momentum = 1.0 / (b + 1) as f32;
            let first = (b * batch.len()) as u64;
            self.objective_batch(batch, &obj, seed, first, momentum, false, None)?;
        }
        Ok(())
    }

    /// The objective of [`BnMode::Frozen`] (running statistics) over `patches`, evaluated
    /// `chunk` patches per graph so memory stays that of a training batch. Patch `i` draws
    /// its Score frame centres from the same random stream as in one graph of all patches,
    /// and every patch has the same number of rows, so the value equals that graph's (up to
    /// summation order). Parameters and statistics are not changed.
    pub fn frozen_objective(
        &self,
        patches: &[TrainPatch],
        cfg: &ObjectiveConfig,
        seed: u64,
        chunk: usize,
    ) -> Result<f64> {
        if patches.is_empty() {
            return Ok(0.0);
        }
        let obj = ObjectiveConfig {
            bn: Some(BnMode::Frozen),
            ..cfg.clone()
        };
        // Frozen BN leaves `self` untouched; the clone only satisfies `&mut self`.
        let mut net = self.clone();
        let mut sum = 0.0;
        for (c, part) in patches.chunks(chunk.max(1)).enumerate() {
            let first = (c * chunk.max(1)) as u64;
            sum += net
                .objective_batch(part, &obj, seed, first, BN_MOMENTUM, false, None)?
                .loss
                * part.len() as f64;
        }
        Ok(sum / patches.len() as f64)
    }

    /// [`Self::train_batch`] with patch `b` of `batch` drawing from random stream
    /// `first_stream + b`; in [`BnMode::Train`] the batch statistics enter the running ones
    /// with weight `momentum`; the backward pass only when `backward` (else the gradients are
    /// zeros); PSR targets from `given` when set (one per noisy point of every patch), else
    /// the ground truth.
    #[allow(clippy::too_many_arguments)]
    fn objective_batch(
        &mut self,
        batch: &[TrainPatch],
        cfg: &ObjectiveConfig,
        seed: u64,
        first_stream: u64,
        momentum: f32,
        backward: bool,
        given: Option<&[Vec<Point3>]>,
    ) -> Result<BatchLoss> {
        let bn = cfg.bn.unwrap_or(BnMode::Train);
        let mut g = Graph::new();
        let mut stats = Vec::new();
        let mut targets: Vec<f32> = Vec::new();
        let out = match self.arch {
            Arch::Score => {
                let mut feats = Vec::new();
                let mut owner = Vec::new();
                let mut rel_rows: Vec<f32> = Vec::new();
                let mut base_row = 0u32;
                for (b, p) in batch.iter().enumerate() {
                    let f = self.encoder_forward(&mut g, &p.noisy)?;
                    let mut rng = Rng::stream(seed, first_stream + b as u64);
                    let n = p.noisy.len();
                    let m = cfg.score_centres.min(n);
                    let mut order: Vec<usize> = (0..n).collect();
                    rng.shuffle(&mut order);
                    let centres: Vec<usize> = order[..m].to_vec();
                    let fi = g.gather(f, centres.iter().map(|&c| c as u32).collect());
                    feats.push(fi);
                    let idx = KnnIndex::new(&p.noisy);
                    let clean_idx = KnnIndex::new(&p.context);
                    for (ci, &c) in centres.iter().enumerate() {
                        let x = p.noisy[c];
                        for (j, _) in idx.knn(&x, cfg.score_frame) {
                            let q = p.noisy[j as usize];
                            rel_rows.extend_from_slice(&[q[0] - x[0], q[1] - x[1], q[2] - x[2]]);
                            owner.push(base_row + ci as u32);
                            targets.extend(target(&clean_idx, &p.context, q, cfg.target_knn));
                        }
                    }
                    base_row += m as u32;
                }
                let codes = g.concat_rows(&feats);
                let rows = owner.len();
                let rel = Mat::from_vec(rows, 3, rel_rows)?;
                self.score_forward(&mut g, codes, owner, rel, bn, &mut stats)?
            }
            Arch::Psr => {
                let mut outs = Vec::new();
                for (b, p) in batch.iter().enumerate() {
                    let f = self.encoder_forward(&mut g, &p.noisy)?;
                    let idx = KnnIndex::new(&p.noisy);
                    outs.push((f, idx));
                    match given.and_then(|t| t.get(b)) {
                        Some(t) => targets.extend(t.iter().flatten()),
                        None => {
                            targets.extend(psr_ground_targets(p, cfg.target_knn).iter().flatten())
                        }
                    }
                }
                // The field on every patch; BN over all patches' rows needs one forward, so
                // queries of all patches are stacked with their own contexts.
                self.psr_field_batch(&mut g, &outs, batch, bn, &mut stats)?
            }
        };
        let ov = g.value(out);
        let rows = ov.rows;
        if targets.len() != rows * 3 {
            return Err(Error::Other("target / output size mismatch".into()));
        }
        // Score: 0.5·mean_r Σ_a (t − y)² / σ; PSR: mean over rows and axes of (t − y)².
        let (scale, loss) = match self.arch {
            Arch::Score => {
                let c = 0.5 / cfg.score_dsm_sigma / rows as f32;
                (c, c as f64)
            }
            Arch::Psr => {
                let c = 1.0 / (rows * 3) as f32;
                (c, c as f64)
            }
        };
        let mut total = 0f64;
        let mut seed_grad = vec![0f32; rows * 3];
        for i in 0..rows * 3 {
            let d = ov.data[i] - targets[i];
            total += (d as f64) * (d as f64);
            seed_grad[i] = 2.0 * scale * d;
        }
        let mut buf = crate::optim::GradBuf::zeros(&self.params);
        if backward {
            buf.add(&g.backward(out, Mat::from_vec(rows, 3, seed_grad)?));
        }
        if bn == BnMode::Train {
            self.update_running_stats(&g, &stats, momentum)?;
        }
        Ok(BatchLoss {
            loss: total * loss,
            grads: buf,
        })
    }

    fn psr_field_batch(
        &self,
        g: &mut Graph,
        enc: &[(Var, KnnIndex)],
        batch: &[TrainPatch],
        bn: BnMode,
        stats: &mut Vec<BnStat>,
    ) -> Result<Var> {
        // Stack the patches' contexts: features rows and neighbour indices offset per patch.
        let feats: Vec<Var> = enc.iter().map(|e| e.0).collect();
        let feat = g.concat_rows(&feats);
        let mut all_q: Vec<Point3> = Vec::new();
        let mut all_ctx: Vec<Point3> = Vec::new();
        let mut idx_all = Vec::new();
        let mut dist_all = Vec::new();
        for (b, p) in batch.iter().enumerate() {
            let off = all_ctx.len() as u32;
            let nb = enc[b]
                .1
                .knn_batch(&p.noisy, PSR_KNN.min(p.noisy.len()), false);
            idx_all.extend(nb.idx.iter().map(|i| i + off));
            dist_all.extend(nb.dist2);
            all_q.extend_from_slice(&p.noisy);
            all_ctx.extend_from_slice(&p.noisy);
        }
        self.psr_field_rows(g, feat, &all_ctx, &all_q, idx_all, dist_all, bn, stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn architectures_have_the_published_parameter_counts() {
        let s = TapeBackbone::init(Arch::Score, EncoderArch::SCORE, 1).unwrap();
        assert_eq!(s.params.trainable_count(), 187_291);
        let p = TapeBackbone::init(Arch::Psr, EncoderArch::PSR, 1).unwrap();
        assert_eq!(p.params.trainable_count(), 266_539);
    }

    #[test]
    fn score_residual_blocks_start_with_zero_fc_1_and_the_rest_random() {
        let s = TapeBackbone::init(Arch::Score, EncoderArch::SCORE, 1).unwrap();
        let mut zeroed = 0;
        for e in s.params.entries() {
            let all_zero = e.value.data.iter().all(|&v| v == 0.0);
            if e.name.starts_with("score_net.blocks.") && e.name.ends_with(".fc_1.weight") {
                assert!(all_zero, "{}", e.name);
                zeroed += 1;
            } else if e.name.ends_with(".weight") && !e.name.contains(".bn_") {
                assert!(!all_zero, "{}", e.name);
            }
        }
        assert_eq!(zeroed, SCORE_BLOCKS);
    }
}

#[cfg(test)]
mod parity {
    use super::*;

    /// The reference input of shared/spec/reference-numbers.md, normalised.
    fn fib_noisy() -> Vec<Point3> {
        let n = 2000;
        let pts: Vec<Point3> = (0..n)
            .map(|i| {
                let fi = i as f64;
                let y = 1.0 - 2.0 * (fi + 0.5) / n as f64;
                let r = (1.0 - y * y).sqrt();
                let th = fi * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                let p = [r * th.cos(), y, r * th.sin()];
                let noise = [
                    0.02 * (12.9898 * fi).sin(),
                    0.02 * (78.233 * fi + 1.0).sin(),
                    0.02 * (37.719 * fi + 2.0).sin(),
                ];
                [
                    (p[0] + noise[0]) as f32,
                    (p[1] + noise[1]) as f32,
                    (p[2] + noise[2]) as f32,
                ]
            })
            .collect();
        gpcd_core::geometry::Normalization::unit_sphere(&pts)
            .unwrap()
            .applied(&pts)
    }

    #[test]
    fn score_training_form_reproduces_the_reference_vectors() {
        let Some(w) = gpcd_core::util::paths::shared_or_skip(
            "models/score-denoise.safetensors",
            "score_training_form_reproduces_the_reference_vectors",
        ) else {
            return;
        };
        let net = TapeBackbone::load(Arch::Score, &w).unwrap();
        let x = fib_noisy();
        let mut g = Graph::new();
        let f = net.encoder_forward(&mut g, &x).unwrap();
        let fv = g.value(f).clone();
        assert_eq!((fv.rows, fv.cols), (2000, 60));
        let want = [
            -0.121733f32,
            0.121079,
            0.007018,
            0.047417,
            -0.085304,
            -0.035204,
        ];
        for (a, b) in fv.row(0).iter().zip(&want) {
            assert!((a - b).abs() < 2e-5, "feat[0]: {:?}", &fv.row(0)[..6]);
        }
        let norm = fv.row(0).iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 2.041782).abs() < 2e-5, "norm {norm}");
        let mean = fv.data.iter().map(|v| *v as f64).sum::<f64>() / fv.data.len() as f64;
        assert!((mean - 0.146717).abs() < 2e-6, "mean {mean}");
        // ScoreNet on point 0's frame: its 4 NN (including itself), relative to it.
        let idx = KnnIndex::new(&x);
        let hits = idx.knn(&x[0], 4);
        let mut rel = Mat::zeros(4, 3);
        for (r, (j, _)) in hits.iter().enumerate() {
            for a in 0..3 {
                rel.data[r * 3 + a] = x[*j as usize][a] - x[0][a];
            }
        }
        let code = g.constant(Mat::from_vec(1, 60, fv.row(0).to_vec()).unwrap());
        let out = net
            .score_forward(
                &mut g,
                code,
                vec![0; 4],
                rel,
                BnMode::Frozen,
                &mut Vec::new(),
            )
            .unwrap();
        let want = [
            [0.001146f32, -0.020724, 0.000494],
            [0.000954, -0.014844, 0.001110],
            [-0.000506, 0.007286, -0.000867],
            [-0.000228, 0.004399, -0.000317],
        ];
        let o = g.value(out);
        for r in 0..4 {
            for a in 0..3 {
                assert!(
                    (o.at(r, a) - want[r][a]).abs() < 2e-6,
                    "score row {r}: {:?} vs {:?}",
                    o.row(r),
                    want[r]
                );
            }
        }
    }

    fn radial_sq(pts: &[Point3]) -> f64 {
        pts.iter()
            .map(|p| {
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() as f64;
                (r - 1.0).powi(2)
            })
            .sum::<f64>()
            / pts.len() as f64
    }

    #[test]
    fn score_training_form_as_a_field_reproduces_the_reference_pipeline() {
        let Some(w) = gpcd_core::util::paths::shared_or_skip(
            "models/score-denoise.safetensors",
            "score_training_form_as_a_field_reproduces_the_reference_pipeline",
        ) else {
            return;
        };
        let net = TapeBackbone::load(Arch::Score, &w).unwrap();
        // The un-normalised reference input (the protocol normalises and undoes it).
        let x: Vec<Point3> = {
            let n = 2000;
            (0..n)
                .map(|i| {
                    let fi = i as f64;
                    let y = 1.0 - 2.0 * (fi + 0.5) / n as f64;
                    let r = (1.0 - y * y).sqrt();
                    let th = fi * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                    [
                        (r * th.cos() + 0.02 * (12.9898 * fi).sin()) as f32,
                        (y + 0.02 * (78.233 * fi + 1.0).sin()) as f32,
                        (r * th.sin() + 0.02 * (37.719 * fi + 2.0).sin()) as f32,
                    ]
                })
                .collect()
        };
        let before = radial_sq(&x);
        assert!((before - 1.996e-4).abs() < 2e-6, "noisy {before}");
        let out = gpcd_model::protocol::run_paper(
            &net,
            &x,
            &gpcd_model::protocol::PaperConfig::score(),
            &gpcd_denoise::StepControl::UNLIMITED,
            &gpcd_model::protocol::Progress::default(),
        )
        .unwrap()
        .points;
        let after = radial_sq(&out);
        // Reference 4.02e-5 (printed to 3 digits); FPS/kNN ties may perturb the merge slightly.
        assert!((after / 4.02e-5 - 1.0).abs() < 0.02, "denoised {after}");
    }

    /// Max |a − b| over the displacements from `x`, relative to the largest displacement.
    fn relative_gap(x: &[Point3], a: &[Point3], b: &[Point3]) -> f64 {
        let mut gap = 0.0f64;
        let mut big = 0.0f64;
        for ((p, q), r) in x.iter().zip(a).zip(b) {
            for k in 0..3 {
                gap = gap.max((q[k] as f64 - r[k] as f64).abs());
                big = big.max((q[k] as f64 - p[k] as f64).abs());
            }
        }
        gap / big
    }

    /// The trainer's form (reverse-mode tape) and the inference port read the same
    /// safetensors file (`models/<file>`, the project's own shipped weights, so it runs
    /// without ../shared) and step the same cloud identically; `other` (the published weights
    /// where ../shared has them) must step it differently, so the check can fail.
    fn three_steps<G: GradientField>(field: &G, x: &[Point3]) -> Vec<Point3> {
        let ctx = field.prepare(x).unwrap();
        let mut y = x.to_vec();
        for t in 0..3 {
            field.step(&ctx, &mut y, t).unwrap();
        }
        y
    }

    fn training_form_matches_the_inference_port<F: GradientField>(
        arch: Arch,
        file: &str,
        load: impl Fn(Option<&std::path::Path>) -> Result<F>,
        frame: gpcd_model::PatchFrame,
    ) {
        let w = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models")
            .join(file);
        let tape = TapeBackbone::load(arch, &w).unwrap();
        let port = load(Some(&w)).unwrap();
        // The frame the file was trained in, which the protocols cut its patches in.
        assert_eq!(port.patch_frame(), frame, "{file}");
        let x: Vec<Point3> = fib_noisy().into_iter().step_by(2).collect();
        let (a, b) = (three_steps(&tape, &x), three_steps(&port, &x));
        let gap = relative_gap(&x, &a, &b);
        assert!(
            gap < 1e-3,
            "{arch:?} training form vs inference port: relative gap {gap:e}"
        );
        if let Ok(other) = load(None) {
            let c = three_steps(&other, &x);
            assert!(
                relative_gap(&x, &a, &c) > 1e-2,
                "{arch:?}: different weights gave the same steps"
            );
        }
    }

    #[test]
    fn psr_training_form_matches_the_inference_port() {
        training_form_matches_the_inference_port(
            Arch::Psr,
            "psr-scratch.safetensors",
            |p| gpcd_model::psr::PsrModel::load_default(p, gpcd_model::kernels::Precision::F32),
            gpcd_model::PatchFrame::Cloud,
        );
    }

    #[test]
    fn score_training_form_matches_the_inference_port() {
        training_form_matches_the_inference_port(
            Arch::Score,
            "score-scratch.safetensors",
            |p| gpcd_model::score::ScoreModel::load_default(p, gpcd_model::kernels::Precision::F32),
            gpcd_model::PatchFrame::Seed,
        );
    }

    #[test]
    fn psr_training_form_as_a_field_pulls_a_noisy_sphere_onto_it() {
        let Some(w) = gpcd_core::util::paths::shared_or_skip(
            "models/psr-denoise.safetensors",
            "psr_training_form_as_a_field_pulls_a_noisy_sphere_onto_it",
        ) else {
            return;
        };
        let net = TapeBackbone::load(Arch::Psr, &w).unwrap();
        assert_eq!(net.default_steps(), 50);
        let x = fib_noisy();
        let x: Vec<Point3> = x.into_iter().step_by(2).collect();
        // Spread of the radius (the normalised sphere's radius is ≈0.98, not 1).
        let spread = |p: &[Point3]| {
            let r: Vec<f64> = p
                .iter()
                .map(|q| (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() as f64)
                .collect();
            let m = r.iter().sum::<f64>() / r.len() as f64;
            r.iter().map(|v| (v - m).powi(2)).sum::<f64>() / r.len() as f64
        };
        let before = spread(&x);
        let ctx = net.prepare(&x).unwrap();
        let mut cur = x.clone();
        for t in 0..10 {
            net.step(&ctx, &mut cur, t).unwrap();
        }
        let after = spread(&cur);
        assert!(after < 0.5 * before, "PSR radial spread {before} → {after}");
    }
}
