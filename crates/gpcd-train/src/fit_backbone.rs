//! Training a backbone (Score or PSR) with the objectives of shared/spec/backbones.md, from
//! scratch or fine-tuning existing weights (the published ones or a user's file).
//!
//! One step: `batch` fresh random patches from the training clouds, the objective of
//! [`TapeBackbone::train_batch`] on all of them in one graph (BatchNorm sees the batch),
//! Adam. Validation on fixed held-out patches: the objective (running BN statistics), and the
//! denoised patch (the backbone's full schedule through its [`GradientField`]) against the
//! noise-free positions of the same points (CD, optional uniformity).

use crate::backbones::{Arch, BnMode, ObjectiveConfig, TapeBackbone, psr_ground_targets};
use crate::data::{DataConfig, Dataset, PatchConfig, Split, TrainPatch};
use crate::distill::{Teacher, TeacherConfig};
use crate::optim::{Adam, GradBuf};
use crate::trainer::{OptimConfig, RunState, Trainable, load_checkpoint, save_checkpoint};
use crate::uninet::LogConfig;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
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
    /// Distillation (PSR only): the training target mixes the ground truth with a frozen
    /// teacher's field ([`crate::distill`]). Absent = the ground-truth objective; not
    /// written when absent, so configs and checkpoints from before it still match.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub teacher: Option<TeacherConfig>,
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
            teacher: None,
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
    /// The teacher's objective on the same patches (its field against the ground-truth
    /// target; only in the baseline of a run with a teacher).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub teacher_loss: Option<f64>,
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
    /// The frozen teacher of `cfg.teacher`, loaded.
    pub teacher: Option<Teacher>,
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
        let teacher = match &cfg.teacher {
            None => None,
            Some(_) if net.arch != Arch::Psr => {
                return Err(Error::invalid(
                    "teacher",
                    "distillation is implemented for the PSR backbone only",
                ));
            }
            Some(t) => Some(Teacher::load(t, patch_frame(&cfg.patch))?),
        };
        let opt = Adam::new(&net.params);
        Ok(BackboneTrainer {
            data,
            cfg,
            net,
            opt,
            state: RunState::fresh(),
            init: init.to_string(),
            teacher,
            precise: Default::default(),
        })
    }

    /// What a checkpoint must match to be resumed: architecture, starting point and config
    /// except `optim.epochs`, `[log]` and `precise_bn`; a teacher by weight and file hash
    /// (not path). Without a teacher, the string of the trainer before distillation existed.
    fn identity_json(&self) -> String {
        let mut c = self.cfg.clone();
        c.optim.epochs = 0;
        c.log = LogConfig::default();
        c.precise_bn = 0;
        c.teacher = None;
        let mut id = format!(
            "{}|{}|{}",
            self.net.arch.name(),
            self.init,
            serde_json::to_string(&c).unwrap_or_default()
        );
        if let Some(t) = &self.teacher {
            id.push('|');
            id.push_str(&t.identity());
        }
        id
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
        if cfg_json != self.identity_json() {
            return Err(Error::Mismatch(format!(
                "{} was trained with a different configuration, architecture, starting \
                 point or teacher; resume needs the same (only optim.epochs and [log] may \
                 change)",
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

    /// The training targets of `batch` (PSR): per patch, one displacement per noisy point,
    /// the ground truth mixed with the teacher's field by the teacher's weight; `None`
    /// without a teacher or at weight 0 (the ground-truth objective, teacher not run).
    pub fn targets(&self, batch: &[TrainPatch]) -> Result<Option<Vec<Vec<Point3>>>> {
        let Some(t) = self.teacher.as_ref().filter(|t| t.weight > 0.0) else {
            return Ok(None);
        };
        let knn = self.cfg.objective.target_knn;
        batch
            .par_iter()
            .map(|p| t.target(p, &psr_ground_targets(p, knn)))
            .collect::<Result<Vec<_>>>()
            .map(Some)
    }

    /// One optimiser step; returns the batch objective (against the mixed target when a
    /// teacher is set).
    pub fn train_step(&mut self) -> Result<f64> {
        let it = self.state.iteration;
        let b = self.cfg.optim.batch as u64;
        let batch = self.patches(Split::Train, it * b, b)?;
        let seed = gpcd_core::util::Rng::stream(self.cfg.seed ^ 0x4f42_4a45_4354, it).next_u64();
        let mut out = match self.targets(&batch)? {
            Some(t) => self
                .net
                .train_batch_with_targets(&batch, &self.cfg.objective, seed, &t)?,
            None => self.net.train_batch(&batch, &self.cfg.objective, seed)?,
        };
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
            teacher_loss: None,
        })
    }

    /// The teacher's objective on the validation patches: mean over points and axes of
    /// (teacher field − ground-truth target)², the PSR objective's scale.
    pub fn teacher_validation(&self) -> Result<Option<f64>> {
        let Some(t) = &self.teacher else {
            return Ok(None);
        };
        let patches = self.patches(Split::Val, 0, self.cfg.log.val_patches)?;
        let knn = self.cfg.objective.target_knn;
        let sums: Vec<(f64, usize)> = patches
            .par_iter()
            .map(|p| -> Result<(f64, usize)> {
                let f = t.field(p)?;
                let g = psr_ground_targets(p, knn);
                let s = f
                    .iter()
                    .zip(&g)
                    .flat_map(|(a, b)| (0..3).map(move |k| (a[k] as f64 - b[k] as f64).powi(2)))
                    .sum::<f64>();
                Ok((s, 3 * g.len()))
            })
            .collect::<Result<_>>()?;
        let n: usize = sums.iter().map(|s| s.1).sum();
        Ok((n > 0).then(|| sums.iter().map(|s| s.0).sum::<f64>() / n as f64))
    }
}

/// The frame training patches are cut in (`patch.centre`).
fn patch_frame(p: &PatchConfig) -> PatchFrame {
    if p.centre {
        PatchFrame::Seed
    } else {
        PatchFrame::Cloud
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
        let frame = patch_frame(&self.cfg.patch);
        meta.insert(PatchFrame::METADATA_KEY.into(), frame.name().into());
        if let Some(t) = &self.teacher {
            meta.extend(t.metadata());
        }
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
        let mut v = self.validation()?;
        v.teacher_loss = self.teacher_validation()?;
        Ok(Some(v))
    }

    fn start_info(&self) -> serde_json::Value {
        let teacher = self.teacher.as_ref().map(|t| {
            serde_json::json!({"path": t.path.display().to_string(), "xxh3": &t.xxh3,
                "weight": t.weight})
        });
        serde_json::json!({
            "arch": self.net.arch.name(), "init": &self.init,
            "params": self.net.params.trainable_count(), "config": &self.cfg,
            "teacher": teacher,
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
            &self.identity_json(),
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

    /// The project's own PSR weights (in the repository, so these tests need no ../shared;
    /// trained on uncentred patches).
    fn own_psr() -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models/psr-scratch.safetensors")
    }

    /// [`tiny`] PSR in the cloud frame with a teacher of `weight` (`None` = no teacher).
    fn tiny_distil(
        teacher: Option<&std::path::Path>,
        weight: f32,
    ) -> (Dataset, BackboneTrainConfig, TapeBackbone) {
        let (data, mut cfg, net) = tiny(Arch::Psr);
        cfg.patch.centre = false;
        cfg.teacher = teacher.map(|p| TeacherConfig {
            weights: p.to_path_buf(),
            weight,
        });
        (data, cfg, net)
    }

    /// The inference port's field of `file` on `p` (context = queries = the noisy patch).
    fn port_field(file: &std::path::Path, p: &TrainPatch) -> Vec<Point3> {
        let m = gpcd_model::psr::PsrModel::load(file, gpcd_model::kernels::Precision::F32).unwrap();
        let ctx = m.prepare(&p.noisy).unwrap();
        m.field(&ctx, &p.noisy)
    }

    fn check_targets_follow_the_teacher(file: &std::path::Path) {
        let (data, cfg, net) = tiny_distil(Some(file), 1.0);
        let t = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        let batch = t.patches(Split::Train, 0, 2).unwrap();
        let got = t.targets(&batch).unwrap().expect("weight 1 has targets");
        let knn = cfg.objective.target_knn;
        for (p, g) in batch.iter().zip(&got) {
            let want = port_field(file, p);
            assert_eq!(g, &want, "weight 1: the target is the teacher's field");
            let ground = psr_ground_targets(p, knn);
            let gap = ground
                .iter()
                .zip(&want)
                .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).abs()).fold(0f32, f32::max))
                .fold(0f32, f32::max);
            assert!(
                gap > 1e-4,
                "teacher field equals the ground truth: the check could not fail"
            );
        }
        // Half and half; at weight 0 the teacher is not run.
        let mut cfg_half = cfg.clone();
        cfg_half.teacher.as_mut().unwrap().weight = 0.5;
        let half = BackboneTrainer::new(&data, cfg_half, net.clone(), "scratch").unwrap();
        let got = half.targets(&batch).unwrap().unwrap();
        for (p, g) in batch.iter().zip(&got) {
            let (f, gt) = (port_field(file, p), psr_ground_targets(p, knn));
            for i in 0..g.len() {
                for k in 0..3 {
                    assert_eq!(g[i][k], 0.5 * gt[i][k] + 0.5 * f[i][k]);
                }
            }
        }
        let mut cfg0 = cfg;
        cfg0.teacher.as_mut().unwrap().weight = 0.0;
        let zero = BackboneTrainer::new(&data, cfg0, net, "scratch").unwrap();
        assert!(zero.targets(&batch).unwrap().is_none());
    }

    #[test]
    fn teacher_targets_are_the_inference_ports_field_at_the_query_points() {
        check_targets_follow_the_teacher(&own_psr());
    }

    #[test]
    fn published_teacher_targets_are_the_inference_ports_field() {
        let Some(w) = crate::distill::published_psr() else {
            eprintln!(
                "SKIP published_teacher_targets_are_the_inference_ports_field: \
                 ../shared/models/psr-denoise.safetensors not found"
            );
            return;
        };
        check_targets_follow_the_teacher(&w);
    }

    /// A student that is its own teacher (same file, running BN statistics) has almost no
    /// distillation loss, far below its ground-truth loss: the loss is taken against the
    /// teacher's targets.
    #[test]
    fn a_student_equal_to_its_teacher_has_almost_no_distillation_loss() {
        let file = own_psr();
        let (data, mut cfg, _) = tiny_distil(Some(&file), 1.0);
        cfg.objective.bn = Some(BnMode::Frozen);
        let student = TapeBackbone::load(Arch::Psr, &file).unwrap();
        let t = BackboneTrainer::new(&data, cfg.clone(), student.clone(), "x").unwrap();
        let batch = t.patches(Split::Train, 0, 2).unwrap();
        let targets = t.targets(&batch).unwrap().unwrap();
        let distil = student
            .clone()
            .train_batch_with_targets(&batch, &t.cfg.objective, 0, &targets)
            .unwrap()
            .loss;
        let ground = student
            .clone()
            .train_batch(&batch, &t.cfg.objective, 0)
            .unwrap()
            .loss;
        assert!(
            ground > 0.0 && distil < 1e-4 * ground,
            "{distil:e} vs {ground:e}"
        );
        // And one optimiser step of the trainer uses them.
        let mut t = t;
        let step = t.train_step().unwrap();
        assert!(
            (step - distil).abs() <= 1e-9 * ground,
            "{step:e} vs {distil:e}"
        );
    }

    #[test]
    fn teacher_weight_zero_trains_bit_identically_to_no_teacher() {
        let file = own_psr();
        let run = |teacher: Option<&std::path::Path>, w: f32| {
            let (data, cfg, net) = tiny_distil(teacher, w);
            let mut t = BackboneTrainer::new(&data, cfg, net, "scratch").unwrap();
            let losses: Vec<f64> = (0..3).map(|_| t.train_step().unwrap()).collect();
            (losses, t.net.params.clone(), t.opt.clone())
        };
        let plain = run(None, 0.0);
        let zero = run(Some(&file), 0.0);
        assert_eq!(plain.0, zero.0);
        assert_eq!(plain.1, zero.1, "parameters and running statistics");
        assert_eq!(plain.2, zero.2);
        // A teacher with weight changes training, so the comparison can fail.
        let half = run(Some(&file), 0.5);
        assert_ne!(plain.1, half.1);
    }

    fn refusal(r: Result<BackboneTrainer<'_>>) -> String {
        match r {
            Ok(_) => panic!("accepted"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn a_missing_or_unsuitable_teacher_is_refused_clearly() {
        let missing = std::env::temp_dir().join("gpcd-no-such-teacher.safetensors");
        let (data, cfg, net) = tiny_distil(Some(&missing), 1.0);
        let e = refusal(BackboneTrainer::new(&data, cfg, net, "scratch"));
        assert!(
            e.contains("teacher weights not found") && e.contains("gpcd-no-such-teacher"),
            "{e}"
        );
        // Patches centred on their seed, a teacher trained in the cloud frame.
        let (data, mut cfg, net) = tiny_distil(Some(&own_psr()), 1.0);
        cfg.patch.centre = true;
        let e = refusal(BackboneTrainer::new(&data, cfg, net, "scratch"));
        assert!(e.contains("frame"), "{e}");
        // Score has no teacher objective.
        let (data, mut cfg, net) = tiny(Arch::Score);
        cfg.teacher = Some(TeacherConfig {
            weights: own_psr(),
            weight: 1.0,
        });
        let e = refusal(BackboneTrainer::new(&data, cfg, net, "scratch"));
        assert!(e.contains("PSR"), "{e}");
        // Not a PSR file.
        let score = own_psr().with_file_name("score-scratch.safetensors");
        let (data, cfg, net) = tiny_distil(Some(&score), 1.0);
        assert!(BackboneTrainer::new(&data, cfg, net, "scratch").is_err());
    }

    /// The generic loop stopped after 2 steps (as `--minutes` stops it) and resumed from its
    /// checkpoint ends where an uninterrupted run with the teacher ends; the checkpoint
    /// refuses another teacher weight or none, and files and log name the teacher.
    #[test]
    fn resume_with_a_teacher_is_bit_identical_and_checks_the_teacher() {
        let file = own_psr();
        let hash = crate::distill::xxh3_hex(&std::fs::read(&file).unwrap());
        let (data, cfg, net) = tiny_distil(Some(&file), 0.5);
        let base = std::env::temp_dir().join(format!("gpcd-distil-resume-{}", std::process::id()));
        let (whole, parts) = (base.join("whole"), base.join("parts"));
        for d in [&whole, &parts] {
            std::fs::create_dir_all(d).unwrap();
        }
        let meta = BTreeMap::new();
        let mut a = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        let fa = RunFiles::in_dir(&whole, "psr.safetensors");
        crate::trainer::run(&mut a, &fa, &meta, |_, _| {}, &|| false).unwrap();
        let fb = RunFiles::in_dir(&parts, "psr.safetensors");
        let mut b = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        let stop = std::cell::Cell::new(false);
        crate::trainer::run(&mut b, &fb, &meta, |it, _| stop.set(it >= 2), &|| {
            stop.get()
        })
        .unwrap();
        assert_eq!(b.state.iteration, 2);
        let mut c = BackboneTrainer::new(&data, cfg.clone(), net.clone(), "scratch").unwrap();
        c.resume(&fb.checkpoint).unwrap();
        crate::trainer::run(&mut c, &fb, &meta, |_, _| {}, &|| false).unwrap();
        assert_eq!(c.state.iteration, a.state.iteration);
        assert_eq!(a.net.params, c.net.params);
        assert_eq!(a.opt, c.opt);
        // Another weight, or no teacher, is another run.
        for other in [Some(1.0f32), None] {
            let (_, mut cfg2, _) = tiny_distil(Some(&file), 0.5);
            match other {
                Some(w) => cfg2.teacher.as_mut().unwrap().weight = w,
                None => cfg2.teacher = None,
            }
            let mut d = BackboneTrainer::new(&data, cfg2, net.clone(), "scratch").unwrap();
            assert!(d.resume(&fb.checkpoint).is_err(), "{other:?}");
        }
        for f in [&fb.checkpoint, &fb.weights] {
            let w = gpcd_model::weights::WeightFile::open(f).unwrap();
            assert_eq!(
                w.metadata().get("teacher_xxh3"),
                Some(&hash),
                "{}",
                f.display()
            );
            assert_eq!(
                w.metadata().get("teacher_weight").map(String::as_str),
                Some("0.5")
            );
        }
        let log = std::fs::read_to_string(&fb.log).unwrap();
        assert!(log.contains(&hash) && log.contains("\"cpu_s\""), "{log}");
        assert!(
            log.contains("\"teacher_loss\""),
            "baseline has the teacher's objective"
        );
        std::fs::remove_dir_all(&base).unwrap();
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
