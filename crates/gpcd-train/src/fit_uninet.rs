//! Trainer of the tangential UniNet that follows `gpcd-fit`'s steps (GPCD++'s uniformity
//! network, trained on top of our own frozen field instead of a published backbone).
//!
//! Data: the clean clouds of [`crate::data`] (procedural shapes and the non-test CGAL meshes,
//! unit sphere; never a PU-Net or PCNet test shape), each perturbed `draws` times with
//! Gaussian noise of σ log-uniform in `sigma`, then denoised once by the frozen `gpcd-fit`
//! steps (`uninet=off`, the inference engine): the UniNet's inputs are exactly what it sees
//! at inference.
//!
//! A training patch is the `context` points whose clean positions are nearest a random seed,
//! randomly rotated. Every pass runs as at inference ([`PassGeometry`]: per-point spacing
//! `h_i`, the move `step · h_i · UniNet_i` minus its normal component, the total move cut to
//! `bound · h_i`); the loss after each pass is the EMD (plus `cd_weight` × Chamfer) between
//! the `patch_size` innermost points and their clean positions, so points near the patch's
//! cut still have whole neighbourhoods. Each pass's input is detached (the spec's
//! per-step supervision); the gradient goes through the normal projection and the bound.
//!
//! Validation: the held-out clouds at fixed σ (`val_sigmas`), whole, through the same passes
//! ([`TangentialUniNet::apply`]): CD ×1e4 and uniformity ×1e3 against the clean cloud. The
//! score that picks the best weights is the mean over σ of CD / CD₀ + Uni / Uni₀, where ₀ is
//! the field's steps alone.

use crate::data::{CleanCloud, DataConfig, Dataset};
use crate::emd::{AuctionConfig, emd_loss};
use crate::graph::Graph;
use crate::nets::uninet_forward;
use crate::optim::{Adam, GradBuf};
use crate::trainer::{OptimConfig, RunState, Trainable, load_checkpoint, save_checkpoint};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{Point3, random_rotation};
use gpcd_core::noise::{NoiseKind, add_noise};
use gpcd_core::util::Rng;
use gpcd_denoise::{Engine, EngineConfig, MethodSpec, StepControl};
use gpcd_model::scan::uniform::{PassGeometry, TangentialUniNet, bounded_position};
use gpcd_model::tensor::Mat;
use gpcd_model::uninet::{UniNet, UniNetConfig};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Training configuration (TOML; every key optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitUniNetConfig {
    pub seed: u64,
    /// Clean clouds (the same keys as `gpcd train fit`'s, so one cache serves both).
    pub data: DataConfig,
    /// The frozen `gpcd-fit` weights whose steps the UniNet follows (default: the shipped
    /// models/gpcd-fit.safetensors, embedded).
    pub field: Option<PathBuf>,
    /// Coarse draws the field's steps average over (`coarse_draws`; 1, the default, is what
    /// stages 1–4 were trained on; the shipped inference default is
    /// [`gpcd_model::fit::COARSE_DRAWS`]). Absent from the serialised config when 1.
    #[serde(skip_serializing_if = "crate::data::is_one")]
    pub coarse_draws: usize,
    /// Noisy copies of every training cloud.
    pub draws: usize,
    /// Noise σ range (unit-sphere units), drawn log-uniformly per copy.
    pub sigma: [f32; 2],
    /// UniNet architecture.
    pub uninet: UniNetConfig,
    /// Starting weights: a UniNet file (default the shipped `uninet-psr`, trained on the
    /// published PSR backbone's steps) or `"identity"` for a fresh UniNet.
    pub init: String,
    /// Passes per patch, step per pass and bound of the total move (units of `h_i`), as at
    /// inference (`uninet_passes`, `uninet_step`, `uninet_bound`).
    pub passes: usize,
    pub step: f32,
    pub bound: f32,
    /// Points of a patch the loss sees (the innermost of the context).
    pub patch_size: usize,
    /// Points of a patch the passes run on.
    pub context: usize,
    /// Weight of the Chamfer term added to the EMD (0 = EMD alone).
    pub cd_weight: f32,
    pub optim: OptimConfig,
    /// Validation σ (unit-sphere units).
    pub val_sigmas: Vec<f32>,
    /// Validate every this many iterations (0 = only at the end).
    pub val_every: u64,
    /// Write a checkpoint every this many iterations (0 = only at the end).
    pub checkpoint_every: u64,
}

impl Default for FitUniNetConfig {
    fn default() -> Self {
        FitUniNetConfig {
            seed: 1,
            data: DataConfig::default(),
            field: None,
            coarse_draws: 1,
            draws: 2,
            sigma: [0.003, 0.035],
            uninet: UniNetConfig::default(),
            init: gpcd_model::scan::uniform::WEIGHTS.to_string(),
            passes: gpcd_model::fit::UNINET_PASSES,
            step: gpcd_model::scan::uniform::STEP,
            bound: gpcd_model::scan::uniform::BOUND,
            patch_size: 1000,
            context: 1500,
            cd_weight: 0.0,
            optim: OptimConfig {
                lr: 2e-4,
                decay_epochs: vec![20, 30],
                gamma: 0.5,
                epochs: 40,
                iters_per_epoch: 25,
                batch: 8,
                clip_norm: 0.0,
            },
            val_sigmas: vec![0.01, 0.02, 0.03],
            val_every: 100,
            checkpoint_every: 50,
        }
    }
}

impl FitUniNetConfig {
    /// The config without what may change between sittings (epochs, cadence).
    fn identity_json(&self) -> String {
        let mut c = self.clone();
        c.optim.epochs = 0;
        c.val_every = 0;
        c.checkpoint_every = 0;
        serde_json::to_string(&c).unwrap_or_default()
    }

    fn validate(&self) -> Result<()> {
        self.optim.validate()?;
        if self.draws == 0 || self.passes == 0 || self.passes > 8 {
            return Err(Error::invalid(
                "fit-uninet config",
                "draws ≥ 1 and passes 1..=8",
            ));
        }
        if !(self.sigma[0] > 0.0 && self.sigma[0] <= self.sigma[1]) {
            return Err(Error::invalid(
                "sigma",
                format!("{:?}: need 0 < lo ≤ hi", self.sigma),
            ));
        }
        let k = gpcd_model::scan::uniform::NORMAL_K.max(self.uninet.k);
        if self.patch_size <= k || self.context < self.patch_size {
            return Err(Error::invalid(
                "patch_size/context",
                format!(
                    "{} / {}: need patch_size > {k} and context ≥ patch_size",
                    self.patch_size, self.context
                ),
            ));
        }
        if !(self.step.is_finite() && self.step > 0.0 && self.bound.is_finite() && self.bound > 0.0)
        {
            return Err(Error::invalid("step/bound", "must be positive"));
        }
        Ok(())
    }
}

/// One noisy copy of a clean cloud after the frozen field's steps.
struct Instance {
    cloud: usize,
    sigma: f32,
    /// The field's output (the UniNet's input), same order as the clean cloud.
    start: Vec<Point3>,
}

/// Mean CD ×1e4 and uniformity ×1e3 per validation σ.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct FitUniNetVal {
    pub cd: Vec<f64>,
    pub uni: Vec<f64>,
}

/// The trainer (a [`Trainable`]: `crate::trainer::run` drives it).
pub struct FitUniNetTrainer<'a> {
    pub cfg: FitUniNetConfig,
    pub net: UniNet,
    pub opt: Adam,
    pub state: RunState,
    data: &'a Dataset,
    train: Vec<Instance>,
    val: Vec<Instance>,
    /// Validation of the field's steps alone (the score's reference).
    pub steps_only: FitUniNetVal,
    /// Where the field's weights came from.
    pub field_source: String,
    auction: AuctionConfig,
}

const PATCH_SALT: u64 = 0x6669_7475_6e69_7400;

impl<'a> FitUniNetTrainer<'a> {
    /// Denoises every noisy copy with the frozen field (minutes for the default data) and
    /// starts a fresh run from `cfg.init`. `log` sees one JSON line per event.
    pub fn new(
        data: &'a Dataset,
        cfg: FitUniNetConfig,
        mut log: impl FnMut(serde_json::Value),
    ) -> Result<Self> {
        cfg.validate()?;
        if data.train.is_empty() || data.val.is_empty() {
            return Err(Error::Empty {
                what: "training or validation clouds".into(),
            });
        }
        let started = std::time::Instant::now();
        let mut spec = MethodSpec::named("gpcd-fit");
        spec.params.push(("uninet".into(), "off".into()));
        // One coarse draw unless the config asks for the inference default's.
        spec.params
            .push(("coarse_draws".into(), cfg.coarse_draws.to_string()));
        spec.weights = cfg.field.clone();
        let field = gpcd_model::fit::FitDenoiser::from_spec(&spec)?;
        let field_source = field.source.clone();
        let mut rng = Rng::new(cfg.seed);
        let (lo, hi) = (cfg.sigma[0].ln(), cfg.sigma[1].ln());
        let train_sig: Vec<(usize, f32)> = (0..data.train.len())
            .flat_map(|c| (0..cfg.draws).map(move |_| c))
            .map(|c| (c, (lo + (hi - lo) * rng.uniform() as f32).exp()))
            .collect();
        let val_sig: Vec<(usize, f32)> = (0..data.val.len())
            .flat_map(|c| cfg.val_sigmas.iter().map(move |&s| (c, s)))
            .collect();
        let denoise = |clouds: &[CleanCloud], sig: &[(usize, f32)], salt: u64| {
            sig.iter()
                .enumerate()
                .map(|(i, &(c, sigma))| -> Result<Instance> {
                    let mut noisy = clouds[c].points.clone();
                    let s = Rng::stream(cfg.seed ^ salt, i as u64).next_u64();
                    add_noise(&mut noisy, NoiseKind::Gaussian, sigma, s);
                    let out = Engine::run(&field, &noisy, &EngineConfig::default())?;
                    Ok(Instance {
                        cloud: c,
                        sigma,
                        start: out.points,
                    })
                })
                .collect::<Result<Vec<_>>>()
        };
        let train = denoise(&data.train, &train_sig, 0x7472)?;
        let val = denoise(&data.val, &val_sig, 0x7661)?;
        let net = match cfg.init.as_str() {
            "identity" => UniNet::init(cfg.uninet.clone(), cfg.seed)?,
            path => {
                let p = Path::new(path);
                let net = UniNet::from_file(&gpcd_model::params::TensorFile::read(p)?, p)?;
                if net.cfg != cfg.uninet {
                    return Err(Error::Mismatch(format!(
                        "init {path}: UniNet architecture {:?} differs from the config's {:?}",
                        net.cfg, cfg.uninet
                    )));
                }
                net
            }
        };
        let opt = Adam::new(&net.params);
        let mut t = FitUniNetTrainer {
            cfg,
            net,
            opt,
            state: RunState::fresh(),
            data,
            train,
            val,
            steps_only: FitUniNetVal::default(),
            field_source,
            auction: AuctionConfig::default(),
        };
        t.steps_only = t.evaluate(None)?;
        log(serde_json::json!({
            "event": "data", "train_instances": t.train.len(), "val_instances": t.val.len(),
            "field": &t.field_source, "steps_only": &t.steps_only,
            "seconds": started.elapsed().as_secs_f64(),
        }));
        Ok(t)
    }

    /// Continues from a checkpoint of the same config (only `optim.epochs` and the cadence
    /// may differ).
    pub fn resume(&mut self, path: &Path) -> Result<()> {
        let (state, cfg_json) = load_checkpoint(path, &mut self.net.params, &mut self.opt)?;
        let stored: FitUniNetConfig =
            serde_json::from_str(&cfg_json).map_err(|e| Error::Weights {
                path: path.to_path_buf(),
                reason: format!("checkpoint config unreadable: {e}"),
            })?;
        if stored.identity_json() != self.cfg.identity_json() {
            return Err(Error::Mismatch(format!(
                "{} was trained with a different configuration; resume needs the same config \
                 (only optim.epochs, val_every and checkpoint_every may change)",
                path.display()
            )));
        }
        self.state = state;
        Ok(())
    }

    /// The pass the current weights make (as `gpcd-fit`'s `uninet=on` runs it).
    fn pass(&self) -> Result<TangentialUniNet> {
        TangentialUniNet::new(
            Arc::new(self.net.clone()),
            self.cfg.step,
            self.cfg.passes,
            self.cfg.bound,
        )
    }

    /// CD and uniformity of the validation clouds after `pass` (the steps alone when `None`).
    fn evaluate(&self, pass: Option<&TangentialUniNet>) -> Result<FitUniNetVal> {
        let per: Vec<(f32, f64, f64)> = self
            .val
            .par_iter()
            .map(|inst| -> Result<(f32, f64, f64)> {
                let mut pts = inst.start.clone();
                if let Some(p) = pass {
                    p.apply(&mut pts, None, &StepControl::UNLIMITED)?;
                }
                let clean = &self.data.val[inst.cloud].points;
                let cd = gpcd_core::metrics::chamfer(&pts, clean)? * 1e4;
                let uni = gpcd_core::metrics::uniformity(
                    &pts,
                    clean,
                    &gpcd_core::metrics::UniformityConfig::default(),
                )?
                .uni * 1e3;
                Ok((inst.sigma, cd, uni))
            })
            .collect::<Result<_>>()?;
        let mean = |s: f32, f: &dyn Fn(&(f32, f64, f64)) -> f64| {
            let v: Vec<f64> = per.iter().filter(|r| r.0 == s).map(f).collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        Ok(FitUniNetVal {
            cd: self
                .cfg
                .val_sigmas
                .iter()
                .map(|&s| mean(s, &|r| r.1))
                .collect(),
            uni: self
                .cfg
                .val_sigmas
                .iter()
                .map(|&s| mean(s, &|r| r.2))
                .collect(),
        })
    }

    /// Loss summed over the passes and the parameter gradients of training patch `global`.
    fn train_patch(&self, global: u64) -> Result<(f64, GradBuf)> {
        let cfg = &self.cfg;
        let mut rng = Rng::stream(cfg.seed ^ PATCH_SALT, global);
        let inst = &self.train[rng.below(self.train.len())];
        let cloud = &self.data.train[inst.cloud];
        let n = cloud.points.len();
        let ctx: Vec<u32> = cloud
            .index()
            .knn(&cloud.points[rng.below(n)], cfg.context.min(n))
            .into_iter()
            .map(|(i, _)| i)
            .collect();
        let inner = cfg.patch_size.min(ctx.len());
        let rot = random_rotation(&mut rng);
        let turn = |p: Point3| -> Point3 {
            std::array::from_fn(|r| rot[r][0] * p[0] + rot[r][1] * p[1] + rot[r][2] * p[2])
        };
        let start: Vec<Point3> = ctx.iter().map(|&i| turn(inst.start[i as usize])).collect();
        let clean: Vec<Point3> = ctx[..inner]
            .iter()
            .map(|&i| turn(cloud.points[i as usize]))
            .collect();
        let m = start.len();
        let mut cur = start.clone();
        let mut limit: Vec<f32> = Vec::new();
        let mut grads = GradBuf::zeros(&self.net.params);
        let mut loss = 0.0;
        for _ in 0..cfg.passes {
            let pass = PassGeometry::of(&cur, self.net.cfg.k);
            if limit.is_empty() {
                limit = pass.h.iter().map(|&h| cfg.bound * h).collect();
            }
            let mut g = Graph::new();
            let d = uninet_forward(&mut g, &self.net, &pass.geo);
            let dv = g.value(d).data.clone();
            let mut next = cur.clone();
            let mut cut = vec![1f32; m];
            for i in 0..m {
                let di = [dv[3 * i], dv[3 * i + 1], dv[3 * i + 2]];
                let mv = pass.tangential_move(i, di, cfg.step);
                (next[i], cut[i]) = bounded_position(start[i], cur[i], mv, limit[i]);
            }
            let (mut l, mut grad, _) = emd_loss(&next[..inner], &clean, &self.auction)?;
            if cfg.cd_weight != 0.0 {
                let (cd, cd_grad) = crate::chamfer::chamfer_loss(&next[..inner], &clean)?;
                l += cfg.cd_weight as f64 * cd;
                for (g, c) in grad.iter_mut().zip(&cd_grad) {
                    for a in 0..3 {
                        g[a] += cfg.cd_weight * c[a];
                    }
                }
            }
            if !l.is_finite() {
                return Err(Error::Other(format!("non-finite loss on patch {global}")));
            }
            // Back through the bound (a cut total move t keeps its length: the Jacobian is
            // f·(I − t̂t̂ᵀ)) and the normal projection, to UniNet's output (units of h_i).
            let mut seed = vec![0f32; m * 3];
            for i in 0..inner {
                let mut gi = grad[i];
                if cut[i] < 1.0 {
                    let t: Point3 = std::array::from_fn(|a| next[i][a] - start[i][a]);
                    let len = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
                    if len > 0.0 {
                        let dot = (gi[0] * t[0] + gi[1] * t[1] + gi[2] * t[2]) / (len * len);
                        gi = std::array::from_fn(|a| cut[i] * (gi[a] - dot * t[a]));
                    }
                }
                // tangential_move is linear in d: the same map applied to the gradient.
                let back = pass.tangential_move(i, gi, cfg.step);
                seed[3 * i..3 * i + 3].copy_from_slice(&back);
            }
            let back = g.backward(d, Mat::from_vec(m, 3, seed)?);
            grads.add(&back);
            loss += l;
            cur = next;
        }
        Ok((loss / cfg.passes as f64, grads))
    }

    /// One optimiser step; returns the mean patch loss.
    pub fn step(&mut self) -> Result<f64> {
        let it = self.state.iteration;
        let b = self.cfg.optim.batch;
        let parts: Vec<(f64, GradBuf)> = (0..b as u64)
            .into_par_iter()
            .map(|j| self.train_patch(it * b as u64 + j))
            .collect::<Result<_>>()?;
        let loss = crate::trainer::descend(
            &mut self.opt,
            &mut self.net.params,
            parts.iter().map(|(l, g)| (*l, g)),
            b,
            &self.cfg.optim,
            it,
        )?;
        self.state.iteration += 1;
        Ok(loss)
    }

    fn weights_metadata(&self, provenance: &BTreeMap<String, String>) -> BTreeMap<String, String> {
        let mut meta = provenance.clone();
        meta.insert("trained_on".into(), "gpcd-fit steps (uninet=off)".into());
        meta.insert("field".into(), self.field_source.clone());
        meta.insert(
            "field_coarse_draws".into(),
            self.cfg.coarse_draws.to_string(),
        );
        meta.insert("passes".into(), self.cfg.passes.to_string());
        meta.insert("step".into(), self.cfg.step.to_string());
        meta.insert("bound".into(), self.cfg.bound.to_string());
        meta.insert("iteration".into(), self.state.iteration.to_string());
        meta.insert("wall_s".into(), format!("{:.1}", self.state.wall_s));
        meta.insert("init".into(), self.cfg.init.clone());
        meta
    }
}

impl Trainable for FitUniNetTrainer<'_> {
    type Val = FitUniNetVal;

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
        (self.cfg.val_every, self.cfg.checkpoint_every)
    }

    fn step(&mut self) -> Result<f64> {
        FitUniNetTrainer::step(self)
    }

    fn validate(&self) -> Result<FitUniNetVal> {
        self.evaluate(Some(&self.pass()?))
    }

    fn val_score(&self, v: &FitUniNetVal) -> f64 {
        let ratio = |a: &[f64], b: &[f64]| {
            a.iter().zip(b).map(|(x, y)| x / y).sum::<f64>() / a.len().max(1) as f64
        };
        ratio(&v.cd, &self.steps_only.cd) + ratio(&v.uni, &self.steps_only.uni)
    }

    fn baseline(&self) -> Result<Option<FitUniNetVal>> {
        self.validate().map(Some)
    }

    fn start_info(&self) -> serde_json::Value {
        serde_json::json!({
            "params": self.net.parameter_count(), "field": &self.field_source,
            "steps_only": &self.steps_only, "config": &self.cfg,
        })
    }

    fn save_checkpoint(&self, path: &Path, provenance: &BTreeMap<String, String>) -> Result<()> {
        let mut meta = self.net.metadata();
        meta.extend(self.weights_metadata(provenance));
        save_checkpoint(
            path,
            &self.net.params,
            &self.opt,
            &self.state,
            &serde_json::to_string(&self.cfg).unwrap_or_default(),
            &meta,
        )
    }

    fn save_weights(&self, path: &Path, provenance: &BTreeMap<String, String>) -> Result<()> {
        self.net.save(path, &self.weights_metadata(provenance))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trainer::RunFiles;

    /// Two noisy spheres and a held-out one (Fibonacci points, unit radius).
    fn spheres() -> Dataset {
        let ball = |n: usize, squash: f32| -> Vec<Point3> {
            let ga = std::f32::consts::PI * (3.0 - 5f32.sqrt());
            (0..n)
                .map(|i| {
                    let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                    let r = (1.0 - z * z).sqrt();
                    let t = ga * i as f32;
                    [r * t.cos(), r * t.sin(), z * squash]
                })
                .collect()
        };
        Dataset {
            train: vec![
                CleanCloud::new("a", ball(3000, 1.0)).unwrap(),
                CleanCloud::new("b", ball(3000, 0.6)).unwrap(),
            ],
            val: vec![CleanCloud::new("c", ball(3000, 0.8)).unwrap()],
        }
    }

    fn scratch(what: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("gpcd-fit-uninet-{what}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn tiny() -> FitUniNetConfig {
        FitUniNetConfig {
            draws: 1,
            patch_size: 300,
            context: 400,
            optim: OptimConfig {
                lr: 1e-3,
                decay_epochs: vec![],
                gamma: 1.0,
                epochs: 3,
                iters_per_epoch: 4,
                batch: 2,
                clip_norm: 0.0,
            },
            val_sigmas: vec![0.02],
            val_every: 0,
            checkpoint_every: 0,
            ..FitUniNetConfig::default()
        }
    }

    #[test]
    fn a_short_run_lowers_the_loss_and_resumes_bit_identically() {
        let data = spheres();
        let dir = scratch("run");
        let mut t = FitUniNetTrainer::new(&data, tiny(), |_| {}).unwrap();
        assert!(t.steps_only.cd[0] > 0.0 && t.steps_only.uni[0] > 0.0);
        let first = t.step().unwrap();
        for _ in 1..6 {
            t.step().unwrap();
        }
        let files = RunFiles::in_dir(dir.as_path(), "uninet.safetensors");
        t.save_checkpoint(&files.checkpoint, &BTreeMap::new())
            .unwrap();
        let tail: Vec<f64> = (0..6).map(|_| t.step().unwrap()).collect();
        // The same patches again after training: the loss went down.
        let mut again = FitUniNetTrainer::new(&data, tiny(), |_| {}).unwrap();
        again.net = t.net.clone();
        again.state.iteration = 0;
        let after = again.step().unwrap();
        assert!(after < first, "loss {first} -> {after}");
        // Resumed from the checkpoint, the next six steps are bit-identical.
        let mut r = FitUniNetTrainer::new(&data, tiny(), |_| {}).unwrap();
        r.resume(&files.checkpoint).unwrap();
        assert_eq!(r.state.iteration, 6);
        let resumed: Vec<f64> = (0..6).map(|_| r.step().unwrap()).collect();
        assert_eq!(resumed, tail);
        assert_eq!(r.net.params, t.net.params);
        // The saved weights load as a gpcd-fit UniNet.
        t.save_weights(&files.weights, &BTreeMap::new()).unwrap();
        let spec = MethodSpec::parse(&format!(
            "gpcd-fit:uninet_weights={}",
            files.weights.display()
        ))
        .unwrap();
        assert!(gpcd_model::fit::FitDenoiser::from_spec(&spec).is_ok());
    }

    #[test]
    fn a_changed_config_does_not_resume_and_bad_configs_are_refused() {
        let data = spheres();
        let dir = scratch("resume");
        let t = FitUniNetTrainer::new(&data, tiny(), |_| {}).unwrap();
        let ck = dir.as_path().join("ck.safetensors");
        t.save_checkpoint(&ck, &BTreeMap::new()).unwrap();
        let mut other = FitUniNetTrainer::new(
            &data,
            FitUniNetConfig {
                bound: 0.25,
                ..tiny()
            },
            |_| {},
        )
        .unwrap();
        assert!(matches!(other.resume(&ck), Err(Error::Mismatch(_))));
        for bad in [
            FitUniNetConfig {
                passes: 0,
                ..tiny()
            },
            FitUniNetConfig {
                context: 100,
                ..tiny()
            },
            FitUniNetConfig {
                sigma: [0.02, 0.01],
                ..tiny()
            },
            FitUniNetConfig {
                init: "/no/such/uninet.safetensors".into(),
                ..tiny()
            },
            FitUniNetConfig {
                coarse_draws: 0,
                ..tiny()
            },
        ] {
            assert!(FitUniNetTrainer::new(&data, bad, |_| {}).is_err());
        }
    }

    #[test]
    fn the_fields_coarse_draws_are_configurable_and_old_configs_keep_their_identity() {
        // A config without the key (every stage so far) serialises as before, so its
        // checkpoints still resume; a config with it records it.
        let plain = FitUniNetConfig::default();
        assert_eq!(plain.coarse_draws, 1);
        assert!(!plain.identity_json().contains("coarse_draws"));
        let four: FitUniNetConfig = toml::from_str("coarse_draws = 4").unwrap();
        assert_eq!(four.coarse_draws, 4);
        assert!(four.identity_json().contains("\"coarse_draws\":4"));
        // The field runs with them: four draws give other steps than one.
        let data = spheres();
        let one = FitUniNetTrainer::new(&data, tiny(), |_| {}).unwrap();
        let many = FitUniNetTrainer::new(
            &data,
            FitUniNetConfig {
                coarse_draws: 4,
                ..tiny()
            },
            |_| {},
        )
        .unwrap();
        assert_ne!(one.steps_only.cd, many.steps_only.cd);
    }
}
