//! What every trainer shares: the optimiser schedule, checkpoints that resume bit-identically,
//! and the JSON-lines training log.
//!
//! Determinism: every random choice of iteration `i` comes from `Rng::stream(seed, …i…)` and
//! per-patch gradients are summed in patch order, so a run is a pure function of its config
//! and seed; a checkpoint stores the parameters, the Adam moments and step count, the
//! iteration and the config, which is all the state there is. Resuming from a checkpoint
//! therefore continues exactly as if the run had never stopped.

use crate::error::{Error, Result};
use crate::train::params::{Adam, ParamSet, TensorFile};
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

/// Trainer state that is not parameters: where the run is.
#[derive(Clone, Debug, PartialEq)]
pub struct RunState {
    /// Optimiser steps completed.
    pub iteration: u64,
    /// Wall seconds spent training over all sittings.
    pub wall_s: f64,
    /// Sittings (process runs) so far, this one included.
    pub sittings: u32,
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
    meta.insert("config".into(), config_json.to_string());
    let bytes = params.to_bytes(&opt.as_tensors(params), &meta)?;
    crate::io::atomic::write_atomic(path, |w| {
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
    /// JSON-lines log.
    pub log: PathBuf,
}

impl RunFiles {
    /// `checkpoint.safetensors`, `weights_name` and `log.jsonl` inside `dir`.
    pub fn in_dir(dir: &Path, weights_name: &str) -> Self {
        RunFiles {
            checkpoint: dir.join("checkpoint.safetensors"),
            weights: dir.join(weights_name),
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
    /// Validation of the reference point (before any training: e.g. the backbone alone).
    fn baseline(&self) -> Result<Option<Self::Val>>;
    /// Facts logged when a sitting starts.
    fn start_info(&self) -> serde_json::Value;
    /// Writes the checkpoint and the weights file.
    fn save_files(&self, files: &RunFiles, provenance: &BTreeMap<String, String>) -> Result<()>;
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
        let loss = trainer.step()?;
        let it = trainer.state().iteration;
        trainer.state_mut().wall_s = wall_before + sitting_start.elapsed().as_secs_f64();
        log.write(&serde_json::json!({
            "event": "step", "iteration": it, "loss": loss,
            "lr": trainer.optim().lr_at(it - 1), "step_s": t0.elapsed().as_secs_f64(),
            "wall_s": trainer.state().wall_s,
        }))?;
        progress(it, loss);
        last_val = None;
        if val_every > 0 && it.is_multiple_of(val_every) {
            let v = trainer.validate()?;
            log.write(&serde_json::json!({"event": "val", "iteration": it, "val": v}))?;
            last_val = Some(v);
        }
        if ck_every > 0 && it.is_multiple_of(ck_every) {
            trainer.save_files(files, provenance)?;
        }
    }
    trainer.state_mut().wall_s = wall_before + sitting_start.elapsed().as_secs_f64();
    trainer.save_files(files, provenance)?;
    let v = match last_val {
        Some(v) => v,
        None => {
            let v = trainer.validate()?;
            log.write(&serde_json::json!({
                "event": "val", "iteration": trainer.state().iteration, "val": v
            }))?;
            v
        }
    };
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
}
