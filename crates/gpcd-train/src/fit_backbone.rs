//! Training a backbone (Score or PSR) with the objectives of shared/spec/backbones.md, from
//! scratch or fine-tuning existing weights (the published ones or a user's file).
//!
//! One step: `batch` fresh random patches from the training clouds, the objective of
//! [`TapeBackbone::train_batch`] on all of them in one graph (BatchNorm sees the batch),
//! Adam. Validation on fixed held-out patches: the objective (running BN statistics), and the
//! denoised patch (the backbone's full schedule through its [`GradientField`]) against the
//! noise-free positions of the same points (CD, optional uniformity).

use crate::backbones::{Arch, BnMode, ObjectiveConfig, TapeBackbone};
use crate::data::{DataConfig, Dataset, PatchConfig, Split, TrainPatch};
use crate::optim::{Adam, GradBuf};
use crate::trainer::{OptimConfig, RunState, Trainable, load_checkpoint, save_checkpoint};
use crate::uninet::LogConfig;
use gpcd_core::error::{Error, Result};
use gpcd_model::backbone::{GradientField, PatchFrame};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// Everything that determines a backbone training run (config/train-backbone.toml).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BackboneTrainConfig {
    /// Master seed.
    pub seed: u64,
    /// Clean clouds.
    pub data: DataConfig,
    /// Patches (σ range: Score [0.005, 0.02], PSR [0.005, 0.03] in the papers).
    pub patch: PatchConfig,
    /// Optimiser (papers: Score Adam 1e-4, batch 32; PSR Adam 5e-4, batch 4).
    pub optim: OptimConfig,
    /// Objective details.
    pub objective: ObjectiveConfig,
    /// Cadence (`val_metrics` adds uniformity).
    pub log: LogConfig,
    /// "Precise BatchNorm" for what is validated and saved: with `bn = "train"`, the weights
    /// are evaluated and written with running statistics recomputed as the mean batch
    /// statistics of this many fixed training batches, instead of the moving averages the
    /// steps keep (0 = the moving averages). While the weights still change quickly the
    /// moving averages lag them, and validation then measures the lag rather than the
    /// network. Checkpoints keep the moving averages, so this may change between sittings.
    #[serde(skip_serializing_if = "crate::backbones::is_zero")]
    pub precise_bn: usize,
}

impl Default for BackboneTrainConfig {
    fn default() -> Self {
        BackboneTrainConfig {
            seed: 1,
            data: DataConfig::default(),
            patch: PatchConfig::default(),
            optim: OptimConfig {
                lr: 2e-5,
                decay_epochs: vec![],
                gamma: 1.0,
                epochs: 30,
                iters_per_epoch: 10,
                batch: 4,
                clip_norm: 0.0,
            },
            objective: ObjectiveConfig::default(),
            log: LogConfig {
                val_every: 50,
                val_patches: 8,
                checkpoint_every: 10,
                val_metrics: true,
            },
            precise_bn: 0,
        }
    }
}

/// Validation of a backbone.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct BackboneValidation {
    /// Mean objective on the validation patches (running BN statistics).
    pub loss: f64,
    /// Mean CD of the denoised patches to the noise-free positions of the same points.
    pub cd: f64,
    /// Mean CD of the noisy input (reference).
    pub cd_noisy: f64,
    /// Mean uniformity of the denoised patches (when computed).
    pub uni: Option<f64>,
    /// Patches evaluated.
    pub patches: usize,
}

/// A backbone trainer.
pub struct BackboneTrainer<'a> {
    /// Clean clouds.
    pub data: &'a Dataset,
    /// Run configuration.
    pub cfg: BackboneTrainConfig,
    /// The network being trained.
    pub net: TapeBackbone,
    /// Optimiser state.
    pub opt: Adam,
    /// Progress.
    pub state: RunState,
    /// Where the starting weights came from (`published`, `scratch`, a path).
    pub init: String,
    /// [`Self::inference_net`] of the iteration it was computed at (validation, best and
    /// latest weights at the same iteration share it).
    precise: std::sync::Mutex<Option<(u64, TapeBackbone)>>,
}

impl<'a> BackboneTrainer<'a> {
    /// A run starting from `net` (fresh or loaded weights).
    pub fn new(
        data: &'a Dataset,
        mut cfg: BackboneTrainConfig,
        net: TapeBackbone,
        init: &str,
    ) -> Result<Self> {
        if cfg.objective.bn.is_none() {
            cfg.objective.bn = Some(if init == "scratch" {
                BnMode::Train
            } else {
                BnMode::Frozen
            });
        }
        cfg.optim.validate()?;
        cfg.patch.validate()?;
        let opt = Adam::new(&net.params);
        Ok(BackboneTrainer {
            data,
            cfg,
            net,
            opt,
            state: RunState::fresh(),
            init: init.to_string(),
            precise: Default::default(),
        })
    }

    fn identity_json(cfg: &BackboneTrainConfig, arch: Arch, init: &str) -> String {
        let mut c = cfg.clone();
        c.optim.epochs = 0;
        c.log = LogConfig::default();
        c.precise_bn = 0;
        format!(
            "{}|{init}|{}",
            arch.name(),
            serde_json::to_string(&c).unwrap_or_default()
        )
    }

    /// Before a fresh run's first step: when `objective.bn_calibrate` > 0, sets the
    /// BatchNorm running statistics to the mean batch statistics of that many training
    /// batches (patches drawn apart from the training stream; see
    /// [`TapeBackbone::calibrate_bn`]). Deterministic; a no-op once training has begun, so a
    /// resumed run keeps its checkpoint's statistics.
    pub fn calibrate_bn(&mut self) -> Result<()> {
        let n = self.cfg.objective.bn_calibrate as u64;
        if n == 0 || self.state.iteration > 0 {
            return Ok(());
        }
        let _span = tracing::info_span!("calibrate_bn", batches = n).entered();
        let mut net = self.net.clone();
        self.set_bn_statistics(&mut net, n, 1 << 40, 0x424e_4341_4c49)?;
        self.net = net;
        self.forget_inference_net();
        Ok(())
    }

    /// Drops the cached [`Self::inference_net`]: for changes to the weights that do not
    /// advance the iteration (calibration, resume).
    fn forget_inference_net(&self) {
        if let Ok(mut c) = self.precise.lock() {
            *c = None;
        }
    }

    /// Sets `net`'s BatchNorm running statistics to the mean batch statistics of `n`
    /// training batches starting at patch index `first` (far beyond any training stream
    /// position), their Score frames drawn from a stream keyed by `salt`.
    fn set_bn_statistics(
        &self,
        net: &mut TapeBackbone,
        n: u64,
        first: u64,
        salt: u64,
    ) -> Result<()> {
        let b = self.cfg.optim.batch as u64;
        let batches: Vec<Vec<TrainPatch>> = (0..n)
            .map(|i| self.patches(Split::Train, first + i * b, b))
            .collect::<Result<_>>()?;
        let seed = gpcd_core::util::Rng::stream(self.cfg.seed ^ salt, 0).next_u64();
        net.calibrate_bn(&batches, &self.cfg.objective, seed)
    }

    /// The network as validated and saved: `self.net`, or with `precise_bn` > 0 and
    /// BatchNorm in training mode, a copy whose running statistics are the mean batch
    /// statistics of `precise_bn` fixed training batches (the same batches at every call,
    /// drawn apart from the training stream and from [`Self::calibrate_bn`]'s).
    pub fn inference_net(&self) -> Result<std::borrow::Cow<'_, TapeBackbone>> {
        let n = self.cfg.precise_bn as u64;
        if n == 0 || self.cfg.objective.bn != Some(BnMode::Train) {
            return Ok(std::borrow::Cow::Borrowed(&self.net));
        }
        let it = self.state.iteration;
        let cached = |c: &Option<(u64, TapeBackbone)>| match c {
            Some((at, net)) if *at == it => Some(net.clone()),
            _ => None,
        };
        if let Some(net) = self.precise.lock().ok().and_then(|c| cached(&c)) {
            return Ok(std::borrow::Cow::Owned(net));
        }
        let _span = tracing::info_span!("precise_bn", batches = n).entered();
        let mut net = self.net.clone();
        self.set_bn_statistics(&mut net, n, 3 << 40, 0x5052_4543_4953)?;
        if let Ok(mut c) = self.precise.lock() {
            *c = Some((it, net.clone()));
        }
        Ok(std::borrow::Cow::Owned(net))
    }

    /// Continues from a checkpoint of the same config, architecture and starting point.
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let (state, cfg_json) = load_checkpoint(path, &mut self.net.params, &mut self.opt)?;
        if cfg_json != Self::identity_json(&self.cfg, self.net.arch, &self.init) {
            return Err(Error::Mismatch(format!(
                "{} was trained with a different configuration, architecture or starting \
                 point; resume needs the same (only optim.epochs and [log] may change)",
                path.display()
            )));
        }
        self.state = state;
        self.forget_inference_net();
        Ok(())
    }

    fn patches(&self, split: Split, first: u64, count: u64) -> Result<Vec<TrainPatch>> {
        (first..first + count)
            .into_par_iter()
            .map(|i| self.data.patch(split, &self.cfg.patch, self.cfg.seed, i))
            .collect()
    }

    /// One optimiser step; returns the batch objective.
    pub fn train_step(&mut self) -> Result<f64> {
        let it = self.state.iteration;
        let b = self.cfg.optim.batch as u64;
        let batch = self.patches(Split::Train, it * b, b)?;
        let seed = gpcd_core::util::Rng::stream(self.cfg.seed ^ 0x4f42_4a45_4354, it).next_u64();
        let mut out = self.net.train_batch(&batch, &self.cfg.objective, seed)?;
        if !out.loss.is_finite() || out.grads.g.iter().any(|m| !m.all_finite()) {
            return Err(Error::Other(format!(
                "non-finite loss or gradient at iteration {it}"
            )));
        }
        clip(&mut out.grads, self.cfg.optim.clip_norm);
        let lr = self.cfg.optim.lr_at(it);
        self.opt.step(&mut self.net.params, &out.grads, lr);
        self.state.iteration += 1;
        Ok(out.loss)
    }

    /// Objective and denoising quality on the fixed validation patches.
    pub fn validation(&self) -> Result<BackboneValidation> {
        let n = self.cfg.log.val_patches;
        if n == 0 {
            return Ok(BackboneValidation::default());
        }
        let patches = self.patches(Split::Val, 0, n)?;
        let net = self.inference_net()?;
        // Objective with running statistics, no update, a training batch per graph (the
        // reverse-mode tape of all validation patches at once peaked at ≈ 15 GB for 16 PSR
        // patches).
        let loss = net.frozen_objective(&patches, &self.cfg.objective, 0, self.cfg.optim.batch)?;
        type Row = (f64, f64, Option<f64>);
        let rows: Vec<Row> = patches
            .par_iter()
            .map(|p| -> Result<Row> {
                let ctx = net.prepare(&p.noisy)?;
                let mut x = p.noisy.clone();
                for t in 0..net.default_steps() {
                    net.step(&ctx, &mut x, t)?;
                }
                let cd = gpcd_core::metrics::chamfer(&x, &p.clean)?;
                let cd0 = gpcd_core::metrics::chamfer(&p.noisy, &p.clean)?;
                let uni = if self.cfg.log.val_metrics {
                    Some(
                        gpcd_core::metrics::uniformity(
                            &x,
                            &p.clean,
                            &gpcd_core::metrics::UniformityConfig::default(),
                        )?
                        .uni,
                    )
                } else {
                    None
                };
                Ok((cd, cd0, uni))
            })
            .collect::<Result<_>>()?;
        let m = rows.len() as f64;
        Ok(BackboneValidation {
            loss,
            cd: rows.iter().map(|r| r.0).sum::<f64>() / m,
            cd_noisy: rows.iter().map(|r| r.1).sum::<f64>() / m,
            uni: rows.iter().map(|r| r.2).sum::<Option<f64>>().map(|s| s / m),
            patches: rows.len(),
        })
    }
}

fn clip(g: &mut GradBuf, max: f32) {
    if max > 0.0 {
        let norm = g.norm() as f32;
        if norm > max {
            g.scale(max / norm);
        }
    }
}

impl BackboneTrainer<'_> {
    fn metadata(&self, provenance: &BTreeMap<String, String>) -> BTreeMap<String, String> {
        let mut meta = provenance.clone();
        meta.insert("arch".into(), self.net.arch.name().into());
        meta.insert("init".into(), self.init.clone());
        meta.insert("iteration".into(), self.state.iteration.to_string());
        meta.insert("wall_s".into(), format!("{:.1}", self.state.wall_s));
        // What the inference port needs to cut patches the way this run trained on them.
        let frame = if self.cfg.patch.centre {
            PatchFrame::Seed
        } else {
            PatchFrame::Cloud
        };
        meta.insert(PatchFrame::METADATA_KEY.into(), frame.name().into());
        meta
    }
}

impl Trainable for BackboneTrainer<'_> {
    type Val = BackboneValidation;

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
        self.train_step()
    }

    fn validate(&self) -> Result<BackboneValidation> {
        self.validation()
    }

    fn baseline(&self) -> Result<Option<BackboneValidation>> {
        if self.cfg.log.val_patches == 0 {
            return Ok(None);
        }
        self.validation().map(Some)
    }

    fn start_info(&self) -> serde_json::Value {
        serde_json::json!({
            "arch": self.net.arch.name(), "init": &self.init,
            "params": self.net.params.trainable_count(), "config": &self.cfg,
        })
    }

    /// CD of the denoised validation patches when computed, else the objective.
    fn val_score(&self, v: &BackboneValidation) -> f64 {
        if v.cd.is_finite() && v.cd > 0.0 {
            v.cd
        } else {
            v.loss
        }
    }

    fn save_checkpoint(&self, path: &Path, provenance: &BTreeMap<String, String>) -> Result<()> {
        save_checkpoint(
            path,
            &self.net.params,
            &self.opt,
            &self.state,
            &Self::identity_json(&self.cfg, self.net.arch, &self.init),
            &self.metadata(provenance),
        )
    }

    fn save_weights(&self, path: &Path, provenance: &BTreeMap<String, String>) -> Result<()> {
        let mut meta = self.metadata(provenance);
        if self.cfg.precise_bn > 0 {
            meta.insert("precise_bn".into(), self.cfg.precise_bn.to_string());
        }
        self.inference_net()?.save(path, &meta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backbones::EncoderArch;
    use crate::data::CleanCloud;
    use crate::trainer::RunFiles;

    fn fib_sphere(n: usize) -> Vec<gpcd_core::geometry::Point3> {
        (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - y * y).sqrt();
                let th = i as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                [(r * th.cos()) as f32, y as f32, (r * th.sin()) as f32]
            })
            .collect()
    }

    fn tiny(arch: Arch) -> (Dataset, BackboneTrainConfig, TapeBackbone) {
        let data = Dataset {
            train: vec![CleanCloud::new("a", fib_sphere(4000)).unwrap()],
            val: vec![CleanCloud::new("b", fib_sphere(3000)).unwrap()],
        };
        let cfg = BackboneTrainConfig {
            seed: 2,
            patch: PatchConfig {
                patch_size: 120,
                sigma: [0.01, 0.02],
                ..PatchConfig::default()
            },
            optim: OptimConfig {
                lr: 2e-3,
                epochs: 1,
                iters_per_epoch: 12,
                batch: 2,
                ..BackboneTrainConfig::default().optim
            },
            objective: ObjectiveConfig {
                score_centres: 16,
                score_frame: 8,
                ..ObjectiveConfig::default()
            },
            log: LogConfig {
                val_every: 0,
                val_patches: 2,
                checkpoint_every: 0,
                val_metrics: false,
            },
            ..BackboneTrainConfig::default()
        };
        // A narrow encoder keeps the test fast; the heads are the published ones.
        let enc = EncoderArch {
            units: 2,
            k: 8,
            ..TapeBackbone::published_encoder(arch)
        };
        let net = TapeBackbone::init(arch, enc, 3).unwrap();
        (data, cfg, net)
    }

    #[test]
    fn both_objectives_fall_from_scratch_on_a_sphere() {
        for arch in [Arch::Score, Arch::Psr] {
            let (data, cfg, net) = tiny(arch);
            let mut t = BackboneTrainer::new(&data, cfg, net, "scratch").unwrap();
            let losses: Vec<f64> = (0..12).map(|_| t.train_step().unwrap()).collect();
            let first = losses[..3].iter().sum::<f64>();
            let last = losses[9..].iter().sum::<f64>();
            assert!(last < 0.8 * first, "{arch:?}: {losses:?}");
        }
    }

    #[test]
    fn bn_calibration_sets_running_statistics_to_the_batch_means_and_only_at_the_start() {
        let (data, mut cfg, net) = tiny(Arch::Score);
        cfg.objective.bn = Some(BnMode::Frozen);
        cfg.objective.bn_calibrate = 3;
        let mut t = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        let var_name = "score_net.blocks.0.bn_0.running_var";
        let before = t
            .net
            .params
            .get(t.net.params.id(var_name).unwrap())
            .data
            .clone();
        assert!(before.iter().all(|&v| v == 1.0));
        t.calibrate_bn().unwrap();
        let after = t
            .net
            .params
            .get(t.net.params.id(var_name).unwrap())
            .data
            .clone();
        // Relative xyz of a unit-sphere patch: variances far below the initial 1.
        assert!(after.iter().all(|&v| v > 0.0 && v < 0.5), "{after:?}");
        // Weights untouched.
        for (id, e) in t.net.params.entries().iter().enumerate() {
            if !e.name.contains("running_") {
                assert_eq!(e.value.data, net.params.get(id).data, "{}", e.name);
            }
        }
        // Deterministic, and a no-op after the first step.
        let mut u = BackboneTrainer::new(&data, cfg, net, "scratch").unwrap();
        u.calibrate_bn().unwrap();
        assert_eq!(u.net.params, t.net.params);
        u.train_step().unwrap();
        let stepped = u.net.params.clone();
        u.calibrate_bn().unwrap();
        assert_eq!(u.net.params, stepped);
    }

    #[test]
    fn precise_bn_changes_only_what_is_validated_and_saved() {
        let (data, mut cfg, net) = tiny(Arch::Score);
        cfg.objective.bn = Some(BnMode::Train);
        let mut plain = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        cfg.precise_bn = 3;
        let mut precise = BackboneTrainer::new(&data, cfg, net, "scratch").unwrap();
        for _ in 0..3 {
            plain.train_step().unwrap();
            precise.train_step().unwrap();
        }
        // Training itself (weights and moving averages) is unaffected.
        assert_eq!(plain.net.params, precise.net.params);
        let var = "score_net.blocks.0.bn_0.running_var";
        let id = precise.net.params.id(var).unwrap();
        let inf = precise.inference_net().unwrap();
        assert_ne!(inf.params.get(id).data, precise.net.params.get(id).data);
        // Only statistics differ.
        for (i, e) in inf.params.entries().iter().enumerate() {
            if !e.name.contains("running_") {
                assert_eq!(e.value.data, precise.net.params.get(i).data, "{}", e.name);
            }
        }
        let (vp, vq) = (plain.validation().unwrap(), precise.validation().unwrap());
        assert_ne!(vp.loss, vq.loss);
        // What is saved is what was validated; the checkpoint identity ignores precise_bn.
        let dir = std::env::temp_dir().join(format!("gpcd-precisebn-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let files = RunFiles::in_dir(&dir, "score.safetensors");
        precise
            .save_weights(&files.weights, &BTreeMap::new())
            .unwrap();
        let back = TapeBackbone::load(Arch::Score, &files.weights).unwrap();
        assert_eq!(back.params, inf.params);
        precise
            .save_checkpoint(&files.checkpoint, &BTreeMap::new())
            .unwrap();
        plain.resume(&files.checkpoint).unwrap();
        assert_eq!(plain.net.params, precise.net.params);
        // Deterministic: a resumed copy recomputes the same statistics.
        let mut again =
            BackboneTrainer::new(&data, precise.cfg.clone(), plain.net.clone(), "scratch");
        let again = again.as_mut().unwrap();
        again.resume(&files.checkpoint).unwrap();
        assert_eq!(again.inference_net().unwrap().params, inf.params);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn saved_weights_and_checkpoints_record_the_patch_frame() {
        let dir = std::env::temp_dir().join(format!("gpcd-patchframe-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (centre, frame) in [(true, PatchFrame::Seed), (false, PatchFrame::Cloud)] {
            let (data, mut cfg, net) = tiny(Arch::Psr);
            cfg.patch.centre = centre;
            let t = BackboneTrainer::new(&data, cfg, net, "scratch").unwrap();
            let files = RunFiles::in_dir(&dir, "psr.safetensors");
            t.save_weights(&files.weights, &BTreeMap::new()).unwrap();
            t.save_checkpoint(&files.checkpoint, &BTreeMap::new())
                .unwrap();
            for f in [&files.weights, &files.checkpoint] {
                let w = gpcd_model::weights::WeightFile::open(f).unwrap();
                assert_eq!(PatchFrame::from_metadata(w.metadata(), f).unwrap(), frame);
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn chunked_validation_objective_equals_one_graph() {
        for arch in [Arch::Score, Arch::Psr] {
            let (data, cfg, net) = tiny(arch);
            let t = BackboneTrainer::new(&data, cfg.clone(), net, "scratch").unwrap();
            let patches = t.patches(Split::Val, 0, 5).unwrap();
            let frozen = ObjectiveConfig {
                bn: Some(BnMode::Frozen),
                ..cfg.objective.clone()
            };
            let whole = t
                .net
                .clone()
                .train_batch(&patches, &frozen, 7)
                .unwrap()
                .loss;
            for chunk in [1, 2, 5] {
                let parts = t
                    .net
                    .frozen_objective(&patches, &cfg.objective, 7, chunk)
                    .unwrap();
                assert!(
                    (parts - whole).abs() <= 1e-9 * whole.abs().max(1e-30) + 1e-12,
                    "{arch:?} chunk {chunk}: {parts} vs {whole}"
                );
            }
            // A different stream draws different frames (Score) — the check can fail.
            if arch == Arch::Score {
                let other = t
                    .net
                    .frozen_objective(&patches, &cfg.objective, 8, 2)
                    .unwrap();
                assert_ne!(other, whole);
            }
        }
    }

    #[test]
    fn backbone_resume_is_bit_identical_and_checks_the_config() {
        let (data, cfg, net) = tiny(Arch::Psr);
        let dir = std::env::temp_dir().join(format!("gpcd-bbresume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let files = RunFiles::in_dir(&dir, "psr.safetensors");
        let mut a = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        for _ in 0..4 {
            a.train_step().unwrap();
        }
        let mut b = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        for _ in 0..2 {
            b.train_step().unwrap();
        }
        b.save_checkpoint(&files.checkpoint, &BTreeMap::new())
            .unwrap();
        b.save_weights(&files.weights, &BTreeMap::new()).unwrap();
        let mut c = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        c.resume(&files.checkpoint).unwrap();
        for _ in 0..2 {
            c.train_step().unwrap();
        }
        assert_eq!(a.net.params, c.net.params, "running statistics included");
        assert_eq!(a.opt, c.opt);
        let mut d = BackboneTrainer::new(&data, cfg, net, "published").unwrap();
        assert!(d.resume(&files.checkpoint).is_err());
        // The weights file holds exactly the network's tensors.
        let back = TapeBackbone::load(Arch::Psr, &files.weights).unwrap();
        assert_eq!(back.params, b.net.params);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
