//! Training UniNet on top of a frozen backbone (shared/spec/gpcdpp.md, "Training").
//!
//! Per patch: the backbone prepares its context on the noisy patch, then the GPCD++
//! iteration runs with the *current* UniNet ([`gpcd_model::gpcdpp::iterate`], the same
//! schedule inference uses). At a supervised activated step `t` the input `X'(t)` is taken as
//! a constant (detached from earlier steps), UniNet is recorded on the tape,
//! `X(t+1) = X'(t) + s_t·UniNet(X'(t))`, and the loss `EMD(X(t+1), Y)` (auction, φ fixed) is
//! back-propagated; the patch loss is the sum over its supervised steps. The trajectory then
//! continues from `X(t+1)`, so UniNet is trained on the inputs it will meet at inference.
//!
//! `supervised_steps` (ours, for CPU budget) supervises a random subset of the activated
//! steps per patch (0 = all, the spec's choice); the other activated steps still apply the
//! current UniNet so the trajectory is the inference one. Patches of a batch run in parallel
//! and their gradients are summed in patch order (deterministic).

use crate::data::{Dataset, PatchConfig, Split, TrainPatch};
use crate::emd::{AuctionConfig, emd_loss};
use crate::graph::Graph;
use crate::nets::uninet_forward;
use crate::optim::{Adam, GradBuf};
use crate::trainer::{OptimConfig, RunState, Trainable, load_checkpoint, save_checkpoint};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::util::Rng;
use gpcd_model::backbone::{GradientField, PatchFrame};
use gpcd_model::gpcdpp::{apply_uninet, default_activation, iterate};
use gpcd_model::tensor::Mat;
use gpcd_model::uninet::{UniGeometry, UniNet};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// The GPCD++ schedule during training.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    /// Steps per patch; 0 = the backbone's published schedule (Score 30, PSR 50).
    pub steps: u32,
    /// Activation step; negative = the paper's (Score 20, PSR 0).
    pub activation: i64,
    /// Supervised activated steps per patch, drawn at random; 0 = all.
    pub supervised_steps: u32,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig {
            steps: 0,
            activation: -1,
            supervised_steps: 10,
        }
    }
}

/// Validation and checkpoint cadence.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Validate every this many iterations (0 = only at the end).
    pub val_every: u64,
    /// Fixed validation patches (from the held-out clouds).
    pub val_patches: u64,
    /// Write a checkpoint every this many iterations (and always at the end).
    pub checkpoint_every: u64,
    /// Compute CD and uniformity in validation (EMD is always computed).
    pub val_metrics: bool,
}

/// The validation number that picks the best weights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Selection {
    /// EMD to the clean patch (the training loss).
    #[default]
    Emd,
    /// Chamfer distance to the clean patch (what the benchmarks report).
    Cd,
}

impl Selection {
    fn is_emd(&self) -> bool {
        *self == Selection::Emd
    }
}

/// The per-step training loss beyond the paper's EMD (shared/spec/gpcdpp.md: EMD alone).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// Weight λ of a Chamfer term: loss = EMD + λ·CD(X(t+1), clean patch), nearest
    /// neighbours held fixed for the gradient. 0 = the paper's EMD alone.
    pub cd_weight: f32,
}

impl LossConfig {
    fn is_paper(&self) -> bool {
        self.cd_weight == 0.0
    }
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            val_every: 50,
            val_patches: 8,
            checkpoint_every: 10,
            val_metrics: true,
        }
    }
}

/// Everything that determines a UniNet training run (config/train-uninet.toml).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UniNetTrainConfig {
    /// Master seed.
    pub seed: u64,
    /// UniNet architecture.
    pub uninet: gpcd_model::uninet::UniNetConfig,
    /// Clean clouds (used by the caller that builds the [`Dataset`]; part of the run's
    /// identity for resuming).
    pub data: crate::data::DataConfig,
    /// Patches.
    pub patch: PatchConfig,
    /// Optimiser.
    pub optim: OptimConfig,
    /// GPCD++ schedule.
    pub schedule: ScheduleConfig,
    /// Loss terms beyond EMD. Absent from the serialised config when it is the paper's, so
    /// older runs still resume.
    #[serde(skip_serializing_if = "LossConfig::is_paper")]
    pub loss: LossConfig,
    /// Cadence.
    pub log: LogConfig,
    /// What ranks validations for `uninet.best.safetensors`: `emd` (the paper's loss) or
    /// `cd` (needs `log.val_metrics`). May change between sittings.
    #[serde(skip_serializing_if = "Selection::is_emd")]
    pub select: Selection,
}

impl Default for UniNetTrainConfig {
    fn default() -> Self {
        UniNetTrainConfig {
            seed: 1,
            uninet: Default::default(),
            data: Default::default(),
            patch: Default::default(),
            optim: Default::default(),
            schedule: Default::default(),
            loss: Default::default(),
            log: Default::default(),
            select: Selection::Emd,
        }
    }
}

impl UniNetTrainConfig {
    /// The config as the JSON stored in checkpoints, with the fields that may change between
    /// sittings (`optim.epochs`, cadence) blanked, for the resume compatibility check.
    fn identity_json(&self) -> String {
        let mut c = self.clone();
        c.optim.epochs = 0;
        c.log = LogConfig::default();
        c.select = Selection::Emd;
        serde_json::to_string(&c).unwrap_or_default()
    }
}

/// One validation pass.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Validation {
    /// Mean EMD (`Σ‖x − y_φ‖²/N`) of the final output to the GT patch.
    pub emd: f64,
    /// Mean Chamfer distance to the GT patch (when computed).
    pub cd: Option<f64>,
    /// Mean uniformity against the GT patch (when computed).
    pub uni: Option<f64>,
    /// Patches evaluated.
    pub patches: usize,
}

/// What one training patch produced.
struct PatchOutcome {
    loss: f64,
    supervised: u32,
    grads: GradBuf,
}

/// A UniNet trainer on a frozen backbone.
pub struct UniNetTrainer<'a, B: GradientField> {
    /// Frozen backbone.
    pub backbone: &'a B,
    /// Clean clouds.
    pub data: &'a Dataset,
    /// Run configuration.
    pub cfg: UniNetTrainConfig,
    /// The UniNet being trained.
    pub net: UniNet,
    /// Optimiser state.
    pub opt: Adam,
    /// Progress.
    pub state: RunState,
    steps: u32,
    activation: u32,
    auction: AuctionConfig,
}

impl<'a, B: GradientField> UniNetTrainer<'a, B> {
    /// A fresh run (UniNet initialised as the identity from the seed).
    pub fn new(backbone: &'a B, data: &'a Dataset, cfg: UniNetTrainConfig) -> Result<Self> {
        cfg.optim.validate()?;
        cfg.patch.validate()?;
        if cfg.select == Selection::Cd && !(cfg.log.val_metrics && cfg.log.val_patches > 0) {
            return Err(Error::invalid(
                "select",
                "\"cd\" ranks by validation CD: needs log.val_metrics = true and val_patches > 0",
            ));
        }
        if backbone.patch_frame() == PatchFrame::Seed && !cfg.patch.centre {
            return Err(Error::invalid(
                "patch.centre",
                "the backbone was trained on seed-centred patches (its weights' patch_frame = \"seed\") and sees them so at inference: set patch.centre = true",
            ));
        }
        let net = UniNet::init(cfg.uninet.clone(), cfg.seed)?;
        let opt = Adam::new(&net.params);
        let steps = if cfg.schedule.steps == 0 {
            backbone.default_steps()
        } else {
            cfg.schedule.steps
        };
        let activation = if cfg.schedule.activation < 0 {
            default_activation(backbone.name())
        } else {
            cfg.schedule.activation as u32
        };
        if activation >= steps {
            return Err(Error::invalid(
                "schedule.activation",
                format!("activation {activation} leaves no UniNet step of {steps}"),
            ));
        }
        Ok(UniNetTrainer {
            backbone,
            data,
            cfg,
            net,
            opt,
            state: RunState::fresh(),
            steps,
            activation,
            auction: AuctionConfig::default(),
        })
    }

    /// Continues from a checkpoint written by [`UniNetTrainer::save`]; the stored config must
    /// match this one (except `optim.epochs` and the cadence, which may change).
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let (state, cfg_json) = load_checkpoint(path, &mut self.net.params, &mut self.opt)?;
        let stored: UniNetTrainConfig =
            serde_json::from_str(&cfg_json).map_err(|e| Error::Weights {
                path: path.to_path_buf(),
                reason: format!("checkpoint config unreadable: {e}"),
            })?;
        if stored.identity_json() != self.cfg.identity_json() {
            return Err(Error::Mismatch(format!(
                "{} was trained with a different configuration; resume needs the same config \
                 (only optim.epochs and [log] may change)",
                path.display()
            )));
        }
        self.state = state;
        Ok(())
    }

    /// Steps per patch and the activation step in use.
    pub fn schedule(&self) -> (u32, u32) {
        (self.steps, self.activation)
    }

    /// Total iterations of the configured run.
    pub fn total_iters(&self) -> u64 {
        self.cfg.optim.total_iters()
    }

    /// The activated steps supervised for training patch `global` (sorted).
    fn supervised_set(&self, global: u64) -> Vec<u32> {
        let mut steps: Vec<u32> = (self.activation..self.steps).collect();
        let want = self.cfg.schedule.supervised_steps as usize;
        if want > 0 && want < steps.len() {
            let mut rng = Rng::stream(self.cfg.seed ^ 0x5355_5045_5256_4953, global);
            rng.shuffle(&mut steps);
            steps.truncate(want);
            steps.sort_unstable();
        }
        steps
    }

    /// Runs the GPCD++ trajectory on one patch with supervision at `supervised` steps.
    fn train_patch(&self, patch: &TrainPatch, supervised: &[u32]) -> Result<PatchOutcome> {
        let ctx = self.backbone.prepare(&patch.noisy)?;
        let mut x = patch.noisy.clone();
        let mut grads = GradBuf::zeros(&self.net.params);
        let mut loss = 0.0;
        let mut count = 0;
        let k = self.net.cfg.k;
        iterate(
            self.backbone,
            &ctx,
            &mut x,
            self.steps,
            self.activation,
            &gpcd_denoise::StepControl::UNLIMITED,
            |t, xp, s| {
                if supervised.binary_search(&t).is_err() {
                    return apply_uninet(&self.net, xp, s);
                }
                let geo = UniGeometry::new(xp, k)?;
                let mut g = Graph::new();
                let d = uninet_forward(&mut g, &self.net, &geo);
                let dv = g.value(d);
                for (i, p) in xp.iter_mut().enumerate() {
                    for a in 0..3 {
                        p[a] += s * dv.data[i * 3 + a];
                    }
                }
                let (mut l, mut grad, _) = emd_loss(xp, &patch.clean, &self.auction)?;
                let lambda = self.cfg.loss.cd_weight;
                if lambda != 0.0 {
                    let (cd, cd_grad) = crate::chamfer::chamfer_loss(xp, &patch.clean)?;
                    l += lambda as f64 * cd;
                    for (g, c) in grad.iter_mut().zip(&cd_grad) {
                        for a in 0..3 {
                            g[a] += lambda * c[a];
                        }
                    }
                }
                if !l.is_finite() {
                    return Err(Error::Other(format!("non-finite loss at step {t}")));
                }
                let seed: Vec<f32> = grad.iter().flatten().map(|v| v * s).collect();
                let back = g.backward(d, Mat::from_vec(xp.len(), 3, seed)?);
                grads.add(&back);
                loss += l;
                count += 1;
                Ok(())
            },
        )?;
        Ok(PatchOutcome {
            loss,
            supervised: count,
            grads,
        })
    }

    /// One optimiser step on batch `self.state.iteration`; returns the mean patch loss.
    pub fn step(&mut self) -> Result<f64> {
        let it = self.state.iteration;
        let b = self.cfg.optim.batch;
        let outcomes: Vec<PatchOutcome> = (0..b as u64)
            .into_par_iter()
            .map(|j| -> Result<PatchOutcome> {
                let global = it * b as u64 + j;
                let patch =
                    self.data
                        .patch(Split::Train, &self.cfg.patch, self.cfg.seed, global)?;
                self.train_patch(&patch, &self.supervised_set(global))
            })
            .collect::<Result<_>>()?;
        debug_assert!(outcomes.iter().all(|o| o.supervised > 0));
        let loss = crate::trainer::descend(
            &mut self.opt,
            &mut self.net.params,
            outcomes.iter().map(|o| (o.loss, &o.grads)),
            b,
            &self.cfg.optim,
            it,
        )?;
        self.state.iteration += 1;
        Ok(loss)
    }

    /// GPCD++ with the current UniNet (or, with `uninet_off`, the backbone alone) on the
    /// fixed validation patches.
    pub fn validate(&self, uninet_off: bool) -> Result<Validation> {
        let n = self.cfg.log.val_patches;
        if n == 0 {
            return Ok(Validation::default());
        }
        type Row = (f64, Option<f64>, Option<f64>);
        let per: Vec<Row> = (0..n)
            .into_par_iter()
            .map(|i| -> Result<Row> {
                let patch = self
                    .data
                    .patch(Split::Val, &self.cfg.patch, self.cfg.seed, i)?;
                let out = self.denoise(&patch.noisy, uninet_off)?;
                let emd = emd_loss(&out, &patch.clean, &self.auction)?.0;
                let (cd, uni) = if self.cfg.log.val_metrics {
                    let cd = gpcd_core::metrics::chamfer(&out, &patch.clean)?;
                    let uni = gpcd_core::metrics::uniformity(
                        &out,
                        &patch.clean,
                        &gpcd_core::metrics::UniformityConfig::default(),
                    )?
                    .uni;
                    (Some(cd), Some(uni))
                } else {
                    (None, None)
                };
                Ok((emd, cd, uni))
            })
            .collect::<Result<_>>()?;
        let m = per.len() as f64;
        let mean_opt =
            |f: &dyn Fn(&Row) -> Option<f64>| per.iter().map(f).sum::<Option<f64>>().map(|s| s / m);
        Ok(Validation {
            emd: per.iter().map(|p| p.0).sum::<f64>() / m,
            cd: mean_opt(&|p| p.1),
            uni: mean_opt(&|p| p.2),
            patches: per.len(),
        })
    }

    /// The GPCD++ output for one patch with the current weights.
    pub fn denoise(&self, noisy: &[Point3], uninet_off: bool) -> Result<Vec<Point3>> {
        let ctx = self.backbone.prepare(noisy)?;
        let mut x = noisy.to_vec();
        iterate(
            self.backbone,
            &ctx,
            &mut x,
            self.steps,
            if uninet_off {
                u32::MAX
            } else {
                self.activation
            },
            &gpcd_denoise::StepControl::UNLIMITED,
            |_, xp, s| apply_uninet(&self.net, xp, s),
        )?;
        Ok(x)
    }

    /// Starts from trained UniNet weights (e.g. ones trained on another backbone) instead of
    /// the identity initialisation; the architecture must match the config's. Call before
    /// the first step (a later `resume` overrides it with the checkpoint's parameters).
    pub fn start_from(&mut self, weights: &Path) -> Result<()> {
        let net = UniNet::load(weights)?;
        if net.cfg != self.cfg.uninet {
            return Err(Error::Mismatch(format!(
                "{}: UniNet architecture {:?} differs from the config's {:?}",
                weights.display(),
                net.cfg,
                self.cfg.uninet
            )));
        }
        self.net = net;
        self.opt = Adam::new(&self.net.params);
        Ok(())
    }

    /// Writes the checkpoint (weights + optimiser + state + config) to `path`.
    pub fn save(&self, path: &Path, extra: &BTreeMap<String, String>) -> Result<()> {
        let mut meta = self.net.metadata();
        meta.extend(extra.clone());
        meta.insert("backbone".into(), self.backbone.name().to_string());
        save_checkpoint(
            path,
            &self.net.params,
            &self.opt,
            &self.state,
            &serde_json::to_string(&self.cfg).unwrap_or_default(),
            &meta,
        )
    }
}

impl<B: GradientField> Trainable for UniNetTrainer<'_, B> {
    type Val = Validation;

    fn state(&self) -> &RunState {
        &self.state
    }

    fn state_mut(&mut self) -> &mut RunState {
        &mut self.state
    }

    fn optim(&self) -> &OptimConfig {
        &self.cfg.optim
    }

    fn cadence(&self) -> (u64, u64) {
        (self.cfg.log.val_every, self.cfg.log.checkpoint_every)
    }

    fn step(&mut self) -> Result<f64> {
        UniNetTrainer::step(self)
    }

    fn validate(&self) -> Result<Validation> {
        UniNetTrainer::validate(self, false)
    }

    fn baseline(&self) -> Result<Option<Validation>> {
        if self.cfg.log.val_patches == 0 {
            return Ok(None);
        }
        UniNetTrainer::validate(self, true).map(Some)
    }

    fn start_info(&self) -> serde_json::Value {
        serde_json::json!({
            "steps": self.steps, "activation": self.activation,
            "backbone": self.backbone.name(), "params": self.net.parameter_count(),
            "config": &self.cfg,
        })
    }

    fn val_score(&self, v: &Validation) -> f64 {
        match self.cfg.select {
            Selection::Emd => v.emd,
            Selection::Cd => v.cd.unwrap_or(f64::NAN),
        }
    }

    fn save_checkpoint(&self, path: &Path, provenance: &BTreeMap<String, String>) -> Result<()> {
        self.save(path, provenance)
    }

    fn save_weights(&self, path: &Path, provenance: &BTreeMap<String, String>) -> Result<()> {
        let mut meta = provenance.clone();
        meta.insert("backbone".into(), self.backbone.name().to_string());
        meta.insert("iteration".into(), self.state.iteration.to_string());
        meta.insert("wall_s".into(), format!("{:.1}", self.state.wall_s));
        // Inference starts UniNet at the step it was trained from (gpcd-* read this).
        meta.insert("activation".into(), self.activation.to_string());
        self.net.save(path, &meta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::CleanCloud;
    use crate::trainer::RunFiles;
    use gpcd_model::backbone::LaplacianField;

    fn fib_sphere(n: usize) -> Vec<Point3> {
        (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - y * y).sqrt();
                let th = i as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                [(r * th.cos()) as f32, y as f32, (r * th.sin()) as f32]
            })
            .collect()
    }

    pub(crate) fn sphere_data() -> Dataset {
        Dataset {
            train: vec![CleanCloud::new("s1", fib_sphere(3000)).unwrap()],
            val: vec![CleanCloud::new("s2", fib_sphere(2500)).unwrap()],
        }
    }

    fn tiny_cfg() -> UniNetTrainConfig {
        UniNetTrainConfig {
            seed: 3,
            patch: PatchConfig {
                patch_size: 200,
                sigma: [0.01, 0.02],
                ..PatchConfig::default()
            },
            optim: OptimConfig {
                lr: 2e-3,
                epochs: 2,
                iters_per_epoch: 10,
                batch: 2,
                decay_epochs: vec![1],
                ..OptimConfig::default()
            },
            schedule: ScheduleConfig {
                steps: 6,
                activation: 2,
                supervised_steps: 2,
            },
            log: LogConfig {
                val_every: 0,
                val_patches: 4,
                checkpoint_every: 5,
                val_metrics: false,
            },
            ..UniNetTrainConfig::default()
        }
    }

    #[test]
    fn tiny_training_run_lowers_the_loss_and_validation_emd() {
        let data = sphere_data();
        let field = LaplacianField;
        let mut t = UniNetTrainer::new(&field, &data, tiny_cfg()).unwrap();
        let base = t.validate(false).unwrap();
        let backbone_only = t.validate(true).unwrap();
        // Untrained UniNet is the identity: same as the backbone alone.
        assert_eq!(base, backbone_only);
        let mut losses = Vec::new();
        for _ in 0..20 {
            losses.push(t.step().unwrap());
        }
        let first: f64 = losses[..4].iter().sum();
        let last: f64 = losses[16..].iter().sum();
        assert!(last < 0.9 * first, "loss did not fall: {losses:?}");
        let after = t.validate(false).unwrap();
        assert!(
            after.emd < base.emd,
            "validation EMD {} → {}",
            base.emd,
            after.emd
        );
    }

    #[test]
    fn chamfer_term_trains_and_cd_selection_ranks_by_cd() {
        let data = sphere_data();
        let field = LaplacianField;
        let mut cfg = tiny_cfg();
        cfg.log.val_metrics = true;
        cfg.select = Selection::Cd;
        // The paper's loss keeps the config's serialised form (old checkpoints resume).
        assert!(!serde_json::to_string(&cfg).unwrap().contains("cd_weight"));
        let paper = UniNetTrainer::new(&field, &data, cfg.clone()).unwrap();
        cfg.loss.cd_weight = 1.0;
        assert!(serde_json::to_string(&cfg).unwrap().contains("cd_weight"));
        let mut t = UniNetTrainer::new(&field, &data, cfg).unwrap();
        let base = t.validate(false).unwrap();
        let mut p = paper;
        let (l_paper, l_mixed) = (p.step().unwrap(), t.step().unwrap());
        // Same patches, same initial weights: the extra term adds λ·CD > 0 to the loss.
        assert!(l_mixed > l_paper, "{l_mixed} vs {l_paper}");
        for _ in 0..19 {
            t.step().unwrap();
        }
        let after = t.validate(false).unwrap();
        let (cd0, cd1) = (base.cd.unwrap(), after.cd.unwrap());
        assert!(cd1 < cd0, "validation CD {cd0} → {cd1}");
        assert_eq!(t.val_score(&after), cd1);
        assert_eq!(p.val_score(&after), cd1);
        let mut emd_cfg = tiny_cfg();
        emd_cfg.select = Selection::Emd;
        let e = UniNetTrainer::new(&field, &data, emd_cfg.clone()).unwrap();
        assert_eq!(e.val_score(&after), after.emd);
        // CD selection without CD in validation is refused, not silently never "best".
        emd_cfg.select = Selection::Cd;
        assert!(UniNetTrainer::new(&field, &data, emd_cfg).is_err());
    }

    #[test]
    fn resume_continues_bit_identically() {
        let data = sphere_data();
        let field = LaplacianField;
        let dir = std::env::temp_dir().join(format!("gpcd-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ck = dir.join("ck.safetensors");
        // Straight run of 6 steps.
        let mut a = UniNetTrainer::new(&field, &data, tiny_cfg()).unwrap();
        for _ in 0..6 {
            a.step().unwrap();
        }
        // 3 steps, checkpoint, new trainer resumes, 3 more.
        let mut b = UniNetTrainer::new(&field, &data, tiny_cfg()).unwrap();
        for _ in 0..3 {
            b.step().unwrap();
        }
        b.save(&ck, &BTreeMap::new()).unwrap();
        let mut c = UniNetTrainer::new(&field, &data, tiny_cfg()).unwrap();
        c.resume(&ck).unwrap();
        assert_eq!(c.state.iteration, 3);
        assert_eq!(c.state.sittings, 2);
        for _ in 0..3 {
            c.step().unwrap();
        }
        assert_eq!(a.net.params, c.net.params);
        assert_eq!(a.opt, c.opt);
        // A different config refuses to resume.
        let mut other = tiny_cfg();
        other.optim.lr = 1e-3;
        let mut d = UniNetTrainer::new(&field, &data, other).unwrap();
        assert!(d.resume(&ck).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn run_writes_weights_checkpoint_and_log() {
        let data = sphere_data();
        let field = LaplacianField;
        let dir = std::env::temp_dir().join(format!("gpcd-run-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let files = RunFiles::in_dir(&dir, "uninet.safetensors");
        let mut cfg = tiny_cfg();
        cfg.optim.epochs = 1;
        cfg.optim.iters_per_epoch = 3;
        let mut t = UniNetTrainer::new(&field, &data, cfg).unwrap();
        let mut seen = 0;
        let v = crate::trainer::run(&mut t, &files, &BTreeMap::new(), |_, _| seen += 1, &|| {
            false
        })
        .unwrap();
        assert_eq!(seen, 3);
        assert_eq!(v.patches, 4);
        let net = UniNet::load(&files.weights).unwrap();
        assert_eq!(net.params, t.net.params);
        let log = std::fs::read_to_string(&files.log).unwrap();
        assert_eq!(log.lines().filter(|l| l.contains("\"step\"")).count(), 3);
        assert!(log.contains("val_baseline"));
        // The end-of-run validation is the best so far: its weights are the .best file.
        assert_eq!(t.state.best.map(|b| b.0), Some(3));
        assert_eq!(UniNet::load(&files.best).unwrap().params, t.net.params);
        // Starting a new run from these weights (fine-tuning on another backbone).
        let mut u = UniNetTrainer::new(&field, &data, tiny_cfg()).unwrap();
        assert_ne!(u.net.params, t.net.params);
        u.start_from(&files.weights).unwrap();
        assert_eq!(u.net.params, t.net.params);
        assert_eq!(u.opt, Adam::new(&u.net.params), "fresh optimiser state");
        let mut wider = tiny_cfg();
        wider.uninet.out_hidden += 8;
        let mut w = UniNetTrainer::new(&field, &data, wider).unwrap();
        assert!(
            w.start_from(&files.weights).is_err(),
            "architecture mismatch"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
