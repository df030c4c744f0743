//! What every trainer shares: the optimiser schedule, checkpoints that resume bit-identically,
//! and the JSON-lines training log.
//!
//! Determinism: every random choice of iteration `i` comes from `Rng::stream(seed, …i…)` and
//! per-patch gradients are summed in patch order, so a run is a pure function of its config
//! and seed; a checkpoint stores the parameters, the Adam moments and step count, the
//! iteration and the config, which is all the state there is. Resuming from a checkpoint
//! therefore continues exactly as if the run had never stopped.

use crate::optim::Adam;
use gpcd_core::error::{Error, Result};
use gpcd_model::params::{ParamSet, TensorFile};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Adam with a step decay at given epochs (paper: lr 2e-4, ×0.8 at epochs 30, 60, 90).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Initial learning rate.
    pub lr: f32,
    /// Epochs at which the learning rate is multiplied by `gamma`.
    pub decay_epochs: Vec<u32>,
    /// Decay factor.
    pub gamma: f32,
    /// Epochs to train.
    pub epochs: u32,
    /// Optimiser steps per epoch (an "epoch" is this many batches of fresh random patches).
    pub iters_per_epoch: u32,
    /// Patches per optimiser step.
    pub batch: usize,
    /// Clip the global gradient norm to this value (0 = no clipping).
    pub clip_norm: f32,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig {
            lr: 2e-4,
            decay_epochs: vec![30, 60, 90],
            gamma: 0.8,
            epochs: 120,
            iters_per_epoch: 10,
            batch: 2,
            clip_norm: 0.0,
        }
    }
}

impl OptimConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::invalid("optim.lr", "must be positive"));
        }
        if !(self.gamma.is_finite() && self.gamma > 0.0) {
            return Err(Error::invalid("optim.gamma", "must be positive"));
        }
        if self.iters_per_epoch == 0 || self.batch == 0 {
            return Err(Error::invalid(
                "optim",
                "iters_per_epoch and batch must be positive",
            ));
        }
        if !(self.clip_norm.is_finite() && self.clip_norm >= 0.0) {
            return Err(Error::invalid("optim.clip_norm", "must be ≥ 0"));
        }
        Ok(())
    }

    /// Total optimiser steps.
    pub fn total_iters(&self) -> u64 {
        self.epochs as u64 * self.iters_per_epoch as u64
    }

    /// Learning rate at iteration `it`.
    pub fn lr_at(&self, it: u64) -> f32 {
        let epoch = (it / self.iters_per_epoch as u64) as u32;
        let decays = self.decay_epochs.iter().filter(|&&e| epoch >= e).count();
        self.lr * self.gamma.powi(decays as i32)
    }
}

/// One optimiser step on the mean of `batch` per-patch `(loss, gradient)` parts: their
/// gradients summed in order, the mean clipped to `optim.clip_norm` (when positive), refused
/// when not finite, and applied at the learning rate of iteration `it`. Returns the mean loss.
pub fn descend<'a>(
    opt: &mut Adam,
    params: &mut ParamSet,
    parts: impl IntoIterator<Item = (f64, &'a crate::optim::GradBuf)>,
    batch: usize,
    optim: &OptimConfig,
    it: u64,
) -> Result<f64> {
    let mut total = crate::optim::GradBuf::zeros(params);
    let mut loss = 0.0;
    for (l, g) in parts {
        total.add_buf(g);
        loss += l;
    }
    total.scale(1.0 / batch.max(1) as f32);
    let clip = optim.clip_norm;
    if clip > 0.0 {
        let norm = total.norm() as f32;
        if norm > clip {
            total.scale(clip / norm);
        }
    }
    if total.g.iter().any(|m| !m.all_finite()) {
        return Err(Error::Other(format!(
            "non-finite gradient at iteration {it}"
        )));
    }
    opt.step(params, &total, optim.lr_at(it));
    Ok(loss / batch.max(1) as f64)
}

/// Trainer state that is not parameters: where the run is.
#[derive(Clone, Debug, PartialEq)]
pub struct RunState {
    /// Optimiser steps completed.
    pub iteration: u64,
    /// Wall seconds spent training over all sittings.
    pub wall_s: f64,
    /// Sittings (process runs) so far, this one included.
    pub sittings: u32,
    /// Best validation so far: `(iteration, score)`, lower score is better (see
    /// [`Trainable::val_score`]); its weights are in [`RunFiles::best`].
    pub best: Option<(u64, f64)>,
}

impl RunState {
    /// A run that has not started.
    pub fn fresh() -> Self {
        RunState {
            iteration: 0,
            wall_s: 0.0,
            sittings: 1,
            best: None,
        }
    }
}

/// Writes a checkpoint: parameters, Adam moments, run state and `config` (JSON) plus `extra`
/// metadata, atomically.
pub fn save_checkpoint(
    path: &Path,
    params: &ParamSet,
    opt: &Adam,
    state: &RunState,
    config_json: &str,
    extra: &BTreeMap<String, String>,
) -> Result<()> {
    let mut meta = extra.clone();
    meta.insert("checkpoint".into(), "gpcd-train-v1".into());
    meta.insert("iteration".into(), state.iteration.to_string());
    meta.insert("adam_t".into(), opt.t.to_string());
    meta.insert("wall_s".into(), format!("{:.1}", state.wall_s));
    meta.insert("sittings".into(), state.sittings.to_string());
    if let Some((it, score)) = state.best {
        meta.insert("best_iteration".into(), it.to_string());
        meta.insert("best_score".into(), format!("{score:e}"));
    }
    meta.insert("config".into(), config_json.to_string());
    let bytes = params.to_bytes(&opt.as_tensors(params), &meta)?;
    gpcd_core::io::atomic::write_atomic(path, |w| {
        w.write_all(&bytes).map_err(|e| Error::io(path, e))
    })
}

/// Restores a checkpoint into `params` and `opt`; returns the run state and the stored
/// config JSON.
pub fn load_checkpoint(
    path: &Path,
    params: &mut ParamSet,
    opt: &mut Adam,
) -> Result<(RunState, String)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let meta = params.load_from_bytes(&bytes, path, true)?;
    let file = TensorFile::parse(&bytes, path)?;
    let get = |k: &str| -> Result<&String> {
        meta.get(k).ok_or_else(|| Error::Weights {
            path: path.to_path_buf(),
            reason: format!("not a training checkpoint (no {k:?} metadata)"),
        })
    };
    let num = |k: &str| -> Result<f64> {
        get(k)?.parse::<f64>().map_err(|_| Error::Weights {
            path: path.to_path_buf(),
            reason: format!("bad {k:?} metadata"),
        })
    };
    let state = RunState {
        iteration: num("iteration")? as u64,
        wall_s: num("wall_s")?,
        sittings: num("sittings")? as u32 + 1,
        best: match (
            meta.contains_key("best_iteration"),
            meta.contains_key("best_score"),
        ) {
            (true, true) => Some((num("best_iteration")? as u64, num("best_score")?)),
            _ => None,
        },
    };
    opt.restore(params, &file, num("adam_t")? as u64)?;
    Ok((state, get("config")?.clone()))
}

/// Append-only JSON-lines log (one object per line), flushed per line so a background run
/// can be followed with `tail -f`.
pub struct JsonLog {
    path: PathBuf,
    file: std::fs::File,
}

impl JsonLog {
    /// Opens (appending) or creates `path`.
    pub fn open(path: &Path) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        Ok(JsonLog {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Appends one record.
    pub fn write(&mut self, value: &serde_json::Value) -> Result<()> {
        writeln!(self.file, "{value}").map_err(|e| Error::io(&self.path, e))
    }
}

/// Files of a run folder.
pub struct RunFiles {
    /// Latest checkpoint (resume from here).
    pub checkpoint: PathBuf,
    /// Latest weights alone (what inference loads).
    pub weights: PathBuf,
    /// Weights of the best validation so far (`<weights stem>.best.safetensors`).
    pub best: PathBuf,
    /// JSON-lines log.
    pub log: PathBuf,
}

impl RunFiles {
    /// `checkpoint.safetensors`, `weights_name`, its `.best` sibling and `log.jsonl` inside
    /// `dir`.
    pub fn in_dir(dir: &Path, weights_name: &str) -> Self {
        let stem = weights_name
            .strip_suffix(".safetensors")
            .unwrap_or(weights_name);
        RunFiles {
            checkpoint: dir.join("checkpoint.safetensors"),
            weights: dir.join(weights_name),
            best: dir.join(format!("{stem}.best.safetensors")),
            log: dir.join("log.jsonl"),
        }
    }
}

/// A trainer the generic loop [`run`] can drive.
pub trait Trainable {
    /// What a validation pass reports.
    type Val: serde::Serialize + Clone;
    /// Progress.
    fn state(&self) -> &RunState;
    /// Progress, mutable.
    fn state_mut(&mut self) -> &mut RunState;
    /// The optimiser schedule.
    fn optim(&self) -> &OptimConfig;
    /// `(validate every, checkpoint every)` iterations (0 = never / only at the end).
    fn cadence(&self) -> (u64, u64);
    /// One optimiser step; returns the batch loss.
    fn step(&mut self) -> Result<f64>;
    /// Validation of the current weights.
    fn validate(&self) -> Result<Self::Val>;
    /// The number that ranks validations (lower is better; NaN never counts as best).
    fn val_score(&self, val: &Self::Val) -> f64;
    /// Validation of the reference point (before any training: e.g. the backbone alone).
    fn baseline(&self) -> Result<Option<Self::Val>>;
    /// Facts logged when a sitting starts.
    fn start_info(&self) -> serde_json::Value;
    /// Writes the checkpoint (parameters, optimiser, state, config) to `path`.
    fn save_checkpoint(&self, path: &Path, provenance: &BTreeMap<String, String>) -> Result<()>;
    /// Writes the current weights alone (what inference loads) to `path`.
    fn save_weights(&self, path: &Path, provenance: &BTreeMap<String, String>) -> Result<()>;
}

/// Checkpoint and latest weights.
fn save_files<T: Trainable>(
    trainer: &T,
    files: &RunFiles,
    provenance: &BTreeMap<String, String>,
) -> Result<()> {
    trainer.save_checkpoint(&files.checkpoint, provenance)?;
    trainer.save_weights(&files.weights, provenance)
}

/// Logs a validation and, when it beats the best so far, records it and writes its weights
/// to `files.best`.
fn record_validation<T: Trainable>(
    trainer: &mut T,
    log: &mut JsonLog,
    files: &RunFiles,
    provenance: &BTreeMap<String, String>,
    v: &T::Val,
) -> Result<()> {
    let it = trainer.state().iteration;
    log.write(&serde_json::json!({"event": "val", "iteration": it, "val": v}))?;
    let score = trainer.val_score(v);
    let better = score.is_finite() && trainer.state().best.is_none_or(|(_, b)| score < b);
    if better {
        trainer.state_mut().best = Some((it, score));
        let mut meta = provenance.clone();
        meta.insert("best_iteration".into(), it.to_string());
        meta.insert("best_score".into(), format!("{score:e}"));
        trainer.save_weights(&files.best, &meta)?;
        log.write(&serde_json::json!({"event": "best", "iteration": it, "score": score}))?;
    }
    Ok(())
}

/// Runs (or continues) training until the configured epochs are done or `stop` says so,
/// validating and checkpointing per the cadence, logging to `files.log`; `progress(it,
/// loss)` is called after every step. Returns the final validation.
pub fn run<T: Trainable>(
    trainer: &mut T,
    files: &RunFiles,
    provenance: &BTreeMap<String, String>,
    mut progress: impl FnMut(u64, f64),
    stop: &dyn Fn() -> bool,
) -> Result<T::Val> {
    let mut log = JsonLog::open(&files.log)?;
    let total = trainer.optim().total_iters();
    let sitting_start = std::time::Instant::now();
    let wall_before = trainer.state().wall_s;
    let (val_every, ck_every) = trainer.cadence();
    log.write(&serde_json::json!({
        "event": "start", "iteration": trainer.state().iteration, "total": total,
        "sitting": trainer.state().sittings, "info": trainer.start_info(),
    }))?;
    if trainer.state().iteration == 0
        && let Some(base) = trainer.baseline()?
    {
        log.write(&serde_json::json!({"event": "val_baseline", "iteration": 0, "val": base}))?;
    }
    let mut last_val = None;
    while trainer.state().iteration < total && !stop() {
        let t0 = std::time::Instant::now();
        let c0 = gpcd_core::util::timing::process_cpu_seconds();
        let loss = trainer.step()?;
        // CPU seconds of the step over all threads (Linux; absent elsewhere): on a shared
        // machine the cost of a step, where step_s also counts waiting for a core.
        let cpu_s = c0.zip(gpcd_core::util::timing::process_cpu_seconds());
        let it = trainer.state().iteration;
        trainer.state_mut().wall_s = wall_before + sitting_start.elapsed().as_secs_f64();
        log.write(&serde_json::json!({
            "event": "step", "iteration": it, "loss": loss,
            "lr": trainer.optim().lr_at(it - 1), "step_s": t0.elapsed().as_secs_f64(),
            "cpu_s": cpu_s.map(|(a, b)| b - a), "wall_s": trainer.state().wall_s,
        }))?;
        progress(it, loss);
        last_val = None;
        if val_every > 0 && it.is_multiple_of(val_every) {
            let v = trainer.validate()?;
            record_validation(trainer, &mut log, files, provenance, &v)?;
            last_val = Some(v);
        }
        if ck_every > 0 && it.is_multiple_of(ck_every) {
            save_files(trainer, files, provenance)?;
        }
    }
    trainer.state_mut().wall_s = wall_before + sitting_start.elapsed().as_secs_f64();
    let v = match last_val {
        Some(v) => v,
        None => {
            let v = trainer.validate()?;
            record_validation(trainer, &mut log, files, provenance, &v)?;
            v
        }
    };
    // After the validation so that the checkpoint knows the best so far.
    save_files(trainer, files, provenance)?;
    log.write(&serde_json::json!({
        "event": "end", "iteration": trainer.state().iteration, "wall_s": trainer.state().wall_s
    }))?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_decays_at_the_given_epochs() {
        let c = OptimConfig {
            iters_per_epoch: 10,
            ..OptimConfig::default()
        };
        assert_eq!(c.lr_at(0), 2e-4);
        assert_eq!(c.lr_at(299), 2e-4);
        assert!((c.lr_at(300) - 1.6e-4).abs() < 1e-10);
        assert!((c.lr_at(905) - 2e-4 * 0.8f32.powi(3)).abs() < 1e-10);
        assert_eq!(c.total_iters(), 1200);
        assert!(
            OptimConfig {
                lr: f32::NAN,
                ..c.clone()
            }
            .validate()
            .is_err()
        );
        assert!(OptimConfig { batch: 0, ..c }.validate().is_err());
    }

    /// Minimises (w − 3)² by gradient steps; validation reports a scripted score sequence so
    /// the best is known in advance.
    struct Toy {
        params: ParamSet,
        opt: Adam,
        state: RunState,
        optim: OptimConfig,
        script: Vec<f64>,
    }

    impl Toy {
        fn new(script: Vec<f64>) -> Self {
            let mut params = ParamSet::new();
            params.add("w", &[1], vec![0.0], true).unwrap();
            let opt = Adam::new(&params);
            Toy {
                params,
                opt,
                state: RunState::fresh(),
                optim: OptimConfig {
                    lr: 0.1,
                    decay_epochs: vec![],
                    epochs: 8,
                    iters_per_epoch: 1,
                    ..OptimConfig::default()
                },
                script,
            }
        }
        fn w(&self) -> f32 {
            self.params.get(0).data[0]
        }
    }

    impl Trainable for Toy {
        type Val = f64;
        fn state(&self) -> &RunState {
            &self.state
        }
        fn state_mut(&mut self) -> &mut RunState {
            &mut self.state
        }
        fn optim(&self) -> &OptimConfig {
            &self.optim
        }
        fn cadence(&self) -> (u64, u64) {
            (2, 2)
        }
        fn step(&mut self) -> Result<f64> {
            let w = self.w();
            let mut g = crate::optim::GradBuf::zeros(&self.params);
            g.g[0].data[0] = 2.0 * (w - 3.0);
            let lr = self.optim.lr_at(self.state.iteration);
            self.opt.step(&mut self.params, &g, lr);
            self.state.iteration += 1;
            Ok(((w - 3.0) * (w - 3.0)) as f64)
        }
        fn validate(&self) -> Result<f64> {
            Ok(self.script[(self.state.iteration / 2) as usize])
        }
        fn val_score(&self, v: &f64) -> f64 {
            *v
        }
        fn baseline(&self) -> Result<Option<f64>> {
            Ok(None)
        }
        fn start_info(&self) -> serde_json::Value {
            serde_json::Value::Null
        }
        fn save_checkpoint(&self, path: &Path, extra: &BTreeMap<String, String>) -> Result<()> {
            save_checkpoint(path, &self.params, &self.opt, &self.state, "{}", extra)
        }
        fn save_weights(&self, path: &Path, extra: &BTreeMap<String, String>) -> Result<()> {
            self.params.save(path, extra)
        }
    }

    #[test]
    fn best_validation_weights_are_kept_across_sittings() {
        let dir = std::env::temp_dir().join(format!("gpcd-best-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let files = RunFiles::in_dir(&dir, "toy.safetensors");
        assert_eq!(files.best, dir.join("toy.best.safetensors"));
        // Validations at iterations 2, 4, 6, 8 score 5, 2, NaN, 4: the best is iteration 4.
        let script = vec![9.0, 5.0, 2.0, f64::NAN, 4.0];
        let mut a = Toy::new(script.clone());
        let stop_after_4 = std::cell::Cell::new(false);
        run(
            &mut a,
            &files,
            &BTreeMap::new(),
            |it, _| stop_after_4.set(it >= 4),
            &|| stop_after_4.get(),
        )
        .unwrap();
        assert_eq!(a.state.best, Some((4, 2.0)));
        let w4 = a.w();
        // Second sitting: the best survives the checkpoint and NaN / worse scores do not
        // replace it.
        let mut b = Toy::new(script);
        let (state, _) = load_checkpoint(&files.checkpoint, &mut b.params, &mut b.opt).unwrap();
        assert_eq!(state.best, Some((4, 2.0)));
        b.state = state;
        run(&mut b, &files, &BTreeMap::new(), |_, _| {}, &|| false).unwrap();
        assert_eq!(b.state.iteration, 8);
        assert_eq!(b.state.best, Some((4, 2.0)));
        let mut best = ParamSet::new();
        best.add("w", &[1], vec![0.0], true).unwrap();
        let meta = best.load_from(&files.best, true).unwrap();
        assert_eq!(best.get(0).data[0], w4);
        assert_ne!(b.w(), w4, "the latest weights moved on");
        assert_eq!(meta.get("best_iteration").map(String::as_str), Some("4"));
        let log = std::fs::read_to_string(&files.log).unwrap();
        assert_eq!(log.matches(r#""event":"best""#).count(), 2, "{log}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
