//! Trainer of `gpcd-fit` (crates/gpcd-model/src/fit): one MLP per step, trained greedily.
//!
//! Data: the clean clouds of [`crate::data`] (procedural shapes and the non-test CGAL meshes,
//! unit sphere, 10K–50K Poisson-disk points; never a PU-Net or PCNet test shape), each
//! perturbed `draws` times with isotropic Gaussian noise of σ drawn log-uniformly from
//! `sigma` (unit-sphere units). Step `s` is trained on the positions steps `0..s` produce
//! (unrolled, with the inference code and clamps), so later steps learn to refine.
//!
//! Target of a point: the mean of its 4 nearest clean points minus its current position
//! (shared/spec/backbones.md's target), divided by the point's unit length (RMS distance
//! to its 16 nearest current points); prediction: the mixed candidate moves in the same
//! unit. Loss: Huber on the length of the error vector (`tangent_weight` < 1 shrinks its part
//! along the clean surface, for the first `tangent_steps` steps or all; runs m and n, not
//! shipped, BENCHMARKS.md).
//!
//! Validation: the held-out clouds of the data split at fixed σ (`val_sigmas`), Chamfer
//! distance to the clean cloud before and after every step; the shipped `default_steps` is
//! the step count with the lowest mean validation CD.
//!
//! Sittings: after every step the run so far is saved beside the output
//! ([`partial_path`]: the steps' weights, the generator's state, the step reports); the next
//! run of the same config replays those steps on the data and continues with the next.

use crate::data::{CleanCloud, DataConfig, Dataset};
use crate::optim::{Adam, GradBuf};
use crate::step_mlp::StepMlp;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::noise::{NoiseKind, add_noise};
use gpcd_core::util::Rng;
use gpcd_model::fit::FitDenoiser;
use gpcd_model::fit::features::{self, N_CANDIDATES, POOL_K, Pooling};
use gpcd_model::fit::net::FORMAT;
use gpcd_model::params::ParamSet;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Training configuration (TOML; every key optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitTrainConfig {
    pub seed: u64,
    /// Clean clouds (procedural shapes, CGAL meshes, split).
    pub data: DataConfig,
    /// Steps trained (one MLP each).
    pub steps: usize,
    /// Hidden width of each MLP.
    pub hidden: usize,
    /// Noisy copies of every training cloud.
    pub draws: usize,
    /// Noise σ range (unit-sphere units), drawn log-uniformly per copy.
    pub sigma: [f32; 2],
    /// Training samples per noisy copy per step.
    pub points_per_cloud: usize,
    pub epochs: usize,
    pub batch: usize,
    /// Adam learning rate (cosine to 5 % of it over each step).
    pub lr: f32,
    /// Huber δ, in unit lengths.
    pub huber: f32,
    /// Weight of the error's component along the clean surface (tangential) against its
    /// component along the clean normal (PCA of the 16 clean points nearest the target):
    /// the loss is Huber on `|e_n + w · e_t|`. 1 (the default, every run before this key) is
    /// the plain error vector. Absent from the serialised config when 1.
    #[serde(skip_serializing_if = "is_one_f32")]
    pub tangent_weight: f32,
    /// `tangent_weight` holds for the first this many steps, 1 for the others (default: all
    /// steps; absent from the serialised config then).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tangent_steps: Option<usize>,
    /// Take a point's target on the sheet of its nearest clean point: the mean of the 4
    /// clean points nearest *that* point, not of the 4 nearest the noisy one. Where two
    /// sheets of a thin part lie closer than the noise, the 4 nearest of a point between
    /// them mix both sheets and their mean lies between them, which teaches the later steps
    /// to leave points there (the sheets merge). Absent from the serialised config when
    /// false (the target of every earlier run).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub target_on_sheet: bool,
    /// Give every step its neighbours' features too ([`features::pool`]: the mean of the
    /// features of the point's 16 nearest neighbours beside its own), so that a point between
    /// two close sheets sees whether its neighbours find two sheets as well. Absent from the
    /// serialised config when false (every earlier run).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub pooled: bool,
    /// Pool over these neighbour counts (increasing, each below 64; at most three): the
    /// means of the features of the point's 16 and, say, 63 nearest neighbours beside its
    /// own, the wider scale seeing how the fits agree over a larger patch. `pooled = true` is
    /// `pool = [16]`; set one of the two. Absent from the serialised config when empty.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pool: Vec<usize>,
    /// A second pooling hop over this many nearest neighbours (0: none; needs `pool` or
    /// `pooled`): the mean of their widest-scale means, so a point sees how the fits agree
    /// about twice as far. Absent from the serialised config when 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pool_hop2: usize,
    /// A third pooling hop over this many nearest neighbours (0: none; needs `pool_hop2`):
    /// the mean of their second-hop means, about three times as far. Absent from the
    /// serialised config when 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pool_hop3: usize,
    /// Move bound per step, in unit lengths (as at inference).
    pub bound: f32,
    /// Validation σ (unit-sphere units).
    pub val_sigmas: Vec<f32>,
}

impl Default for FitTrainConfig {
    fn default() -> Self {
        FitTrainConfig {
            seed: 1,
            data: DataConfig::default(),
            steps: 4,
            hidden: 48,
            draws: 3,
            sigma: [0.003, 0.035],
            points_per_cloud: 4000,
            epochs: 8,
            batch: 1024,
            lr: 2e-3,
            huber: 0.5,
            tangent_weight: 1.0,
            tangent_steps: None,
            target_on_sheet: false,
            pooled: false,
            pool: Vec::new(),
            pool_hop2: 0,
            pool_hop3: 0,
            bound: 2.0,
            val_sigmas: vec![0.01, 0.02, 0.03],
        }
    }
}

fn is_one_f32(v: &f32) -> bool {
    *v == 1.0
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

impl FitTrainConfig {
    /// What the steps read beside a point's own features: the scales `pool` (or `[16]`
    /// for `pooled`; none: no pooling) and the further hops `pool_hop2`, `pool_hop3`.
    fn pooling(&self) -> Pooling {
        let scales = if self.pooled && self.pool.is_empty() {
            vec![POOL_K]
        } else {
            self.pool.clone()
        };
        Pooling::with_hops(&scales, &[self.pool_hop2, self.pool_hop3])
    }

    /// Features per training row.
    fn width(&self) -> usize {
        self.pooling().width()
    }

    /// The tangential weight of step `s` (0-based).
    fn tangent_weight_of(&self, s: usize) -> f32 {
        match self.tangent_steps {
            Some(n) if s >= n => 1.0,
            _ => self.tangent_weight,
        }
    }
}

/// One noisy copy of a clean cloud, moving through the steps.
struct Instance {
    cloud: usize,
    sigma: f32,
    noisy: Vec<Point3>,
    current: Vec<Point3>,
}

fn make_instances(clouds: &[CleanCloud], sigmas: &[(usize, f32)], seed: u64) -> Vec<Instance> {
    sigmas
        .par_iter()
        .enumerate()
        .map(|(i, &(c, sigma))| {
            let mut noisy = clouds[c].points.clone();
            add_noise(
                &mut noisy,
                NoiseKind::Gaussian,
                sigma,
                Rng::stream(seed, i as u64).next_u64(),
            );
            Instance {
                cloud: c,
                sigma,
                current: noisy.clone(),
                noisy,
            }
        })
        .collect()
}

/// How [`mix_loss_grad`] weighs an error vector: Huber δ and the tangential weight `w`, with
/// one clean unit normal per row (`rows × 3`; empty when `w` is 1).
struct LossShape<'a> {
    huber: f32,
    tangent_weight: f32,
    normals: &'a [f32],
}

impl LossShape<'_> {
    /// `e_n + w · e_t` of row `r`'s error (the same map takes the gradient back: it is
    /// symmetric).
    #[inline]
    fn weigh(&self, r: usize, e: [f32; 3]) -> [f32; 3] {
        if self.tangent_weight == 1.0 {
            return e;
        }
        let n = &self.normals[r * 3..r * 3 + 3];
        let along = e[0] * n[0] + e[1] * n[1] + e[2] * n[2];
        let w = self.tangent_weight;
        std::array::from_fn(|a| along * n[a] + w * (e[a] - along * n[a]))
    }
}

/// Huber loss (on the length of the weighted error vector, [`LossShape`]) summed over the
/// rows, and its gradients added into `g` (aligned with the parameters). `x`: rows × the
/// MLP's input features; `v`: rows × C × 3 candidates and `t`: rows × 3 targets, both in unit lengths.
fn mix_loss_grad(
    mlp: &StepMlp,
    params: &ParamSet,
    x: &[f32],
    v: &[f32],
    t: &[f32],
    shape: &LossShape<'_>,
    g: &mut [Vec<f32>],
) -> f64 {
    let huber = shape.huber;
    let (f, c) = (mlp.n_in, N_CANDIDATES);
    let mut s = mlp.scratch();
    let mut dy = vec![0f32; c];
    let mut loss = 0f64;
    for r in 0..t.len() / 3 {
        let xr = &x[r * f..(r + 1) * f];
        mlp.forward_row(params, xr, &mut s);
        let vr = &v[r * c * 3..(r + 1) * c * 3];
        let mut e = [-t[r * 3], -t[r * 3 + 1], -t[r * 3 + 2]];
        for j in 0..c {
            for a in 0..3 {
                e[a] += s.y[j] * vr[j * 3 + a];
            }
        }
        let e = shape.weigh(r, e);
        let len = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
        let (l, ge) = if len <= huber {
            (0.5 * len * len, e)
        } else {
            let k = huber / len;
            (huber * (len - 0.5 * huber), [e[0] * k, e[1] * k, e[2] * k])
        };
        let ge = shape.weigh(r, ge);
        loss += l as f64;
        for j in 0..c {
            dy[j] = ge[0] * vr[j * 3] + ge[1] * vr[j * 3 + 1] + ge[2] * vr[j * 3 + 2];
        }
        mlp.backward_row(params, xr, &dy, &mut s, g);
    }
    loss
}

/// Per-step summary of a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    pub step: usize,
    pub samples: usize,
    pub epochs: usize,
    pub final_loss: f64,
    /// Mean validation Chamfer distance (×1e4) per validation σ after this step.
    pub val_cd: Vec<f64>,
    pub seconds: f64,
}

/// Clean points whose PCA gives a target's normal ([`normal_at`]).
const NORMAL_K: usize = 16;

/// Unit normal of the clean surface at `q`: the smallest-variance axis of its
/// [`NORMAL_K`] nearest clean points (zero where they are degenerate).
fn normal_at(cloud: &CleanCloud, q: Point3) -> Point3 {
    let mut m = gpcd_denoise::classical::local::Moments::new(q);
    for (j, _) in cloud.index().knn(&q, NORMAL_K) {
        m.add(cloud.points[j as usize], 1.0);
    }
    match m.normal_frame() {
        Some(f) if f.n.iter().all(|v| v.is_finite()) => f.n.map(|x| x as f32),
        _ => [0.0; 3],
    }
}

/// Mean of the 4 nearest clean points of `q`, or with `on_sheet` of the 4 nearest clean
/// points of `q`'s nearest clean point (the nearest point itself among them).
fn target_of(cloud: &CleanCloud, q: Point3, on_sheet: bool) -> Point3 {
    let from = if on_sheet {
        let nearest = cloud.index().knn(&q, 1);
        nearest
            .first()
            .map_or(q, |&(j, _)| cloud.points[j as usize])
    } else {
        q
    };
    let hits = cloud.index().knn(&from, 4);
    let mut m = [0f32; 3];
    for &(j, _) in &hits {
        let p = cloud.points[j as usize];
        for a in 0..3 {
            m[a] += p[a] / hits.len().max(1) as f32;
        }
    }
    m
}

fn chamfer_e4(pred: &[Point3], gt: &[Point3]) -> f64 {
    gpcd_core::metrics::chamfer::chamfer(pred, gt).unwrap_or(f64::NAN) * 1e4
}

/// Mean validation CD per σ (in `val_sigmas` order).
fn val_cd(val: &[Instance], clouds: &[CleanCloud], sigmas: &[f32]) -> Vec<f64> {
    sigmas
        .iter()
        .map(|&s| {
            let v: Vec<f64> = val
                .iter()
                .filter(|i| i.sigma == s)
                .map(|i| chamfer_e4(&i.current, &clouds[i.cloud].points))
                .collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        })
        .collect()
}

/// Value of the `checkpoint` metadata key of [`partial_path`]'s file.
const CHECKPOINT: &str = "gpcd-fit-train/1";

/// Where a run writes its checkpoint after every completed step: beside `out`, as
/// `<out stem>.partial.safetensors` (removed once `out` is written). A run of the same
/// config that finds it continues from the step after the last completed one.
pub fn partial_path(out: &Path) -> PathBuf {
    out.with_extension("partial.safetensors")
}

/// What a checkpoint holds beyond its steps' weights.
struct Resume {
    /// The file (the completed steps' weights, as a `gpcd-fit` model).
    bytes: Vec<u8>,
    completed: usize,
    /// The generator as the next step begins.
    rng: Rng,
    reports: Vec<StepReport>,
    /// Training seconds of the earlier sittings.
    seconds: f64,
}

/// Reads `path` if it exists: a checkpoint of exactly `cfg` (another config's is an error,
/// not silently dropped: its steps took an hour).
fn read_partial(path: &Path, cfg: &FitTrainConfig) -> Result<Option<Resume>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    let meta = gpcd_model::params::TensorFile::parse(&bytes, path)?.metadata;
    let bad = |m: String| Error::invalid(path.display().to_string(), m);
    let get = |k: &str| {
        meta.get(k).ok_or_else(|| {
            bad(format!(
                "not a `gpcd train fit` checkpoint (no {k:?} metadata)"
            ))
        })
    };
    if get("checkpoint")? != CHECKPOINT {
        return Err(bad(format!("not a {CHECKPOINT} checkpoint")));
    }
    let want = serde_json::to_string(cfg).map_err(|e| Error::Other(e.to_string()))?;
    if *get("train_config")? != want {
        return Err(bad(
            "a checkpoint of another training config: run the config that wrote it to continue, or delete the file to start this one from its first step".into(),
        ));
    }
    let completed: usize = get("completed_steps")?
        .parse()
        .ok()
        .filter(|&c| (1..=cfg.steps).contains(&c))
        .ok_or_else(|| bad(format!("completed_steps must be 1..={}", cfg.steps)))?;
    let rng = Rng::from_state(get("rng")?).ok_or_else(|| bad("bad rng state".into()))?;
    let reports: Vec<StepReport> =
        serde_json::from_str(get("reports")?).map_err(|e| bad(format!("reports: {e}")))?;
    if reports.len() != completed {
        return Err(bad(format!(
            "{} step reports for {completed} completed steps",
            reports.len()
        )));
    }
    let seconds = get("train_seconds")?.parse().unwrap_or(0.0);
    Ok(Some(Resume {
        bytes,
        completed,
        rng,
        reports,
        seconds,
    }))
}

/// The model a trainer's weights run as while training: the config's bound and one draw of
/// the coarse subsample (the one the next step's features see).
fn training_model(bytes: &[u8], cfg: &FitTrainConfig) -> Result<FitDenoiser> {
    let file = gpcd_model::weights::WeightFile::from_bytes(Path::new("in-training"), bytes)?;
    let spec = gpcd_model::registry::MethodSpec {
        params: vec![
            ("bound".into(), cfg.bound.to_string()),
            ("coarse_draws".into(), "1".into()),
        ],
        ..gpcd_model::registry::MethodSpec::named("gpcd-fit")
    };
    FitDenoiser::from_file(file, "in-training".into(), &spec)
}

/// Moves every training and validation cloud by step `s` of `model`, as inference does.
fn apply_step(
    model: &FitDenoiser,
    s: usize,
    instances: &mut [&mut Vec<Instance>],
    bufs: &mut gpcd_model::fit::StepBuffers,
) {
    for inst in instances.iter_mut().flat_map(|v| v.iter_mut()) {
        model.step(s, &mut inst.current, &inst.noisy, bufs);
    }
}

/// Trains every step; `minutes` bounds this sitting (epochs are cut evenly when short).
/// Writes the weights to `out`; `cache` (optional) keeps the sampled clean clouds between
/// runs. After every step the run so far is saved to [`partial_path`]; a run of the same
/// config that finds that file replays its steps on the data (bit for bit what they gave)
/// and continues with the next one, so an interrupted run loses at most one step.
/// `log` sees one JSON line per event.
pub fn train(
    cfg: &FitTrainConfig,
    out: &Path,
    cache: Option<&Path>,
    minutes: Option<f64>,
    log: impl FnMut(serde_json::Value),
) -> Result<(Vec<StepReport>, BTreeMap<String, String>)> {
    train_steps(cfg, out, cache, minutes, None, log)
}

/// [`train`], stopping after `stop_after` steps of the run (counted from its first step)
/// with only the checkpoint written: an interrupted run, for the resume test.
fn train_steps(
    cfg: &FitTrainConfig,
    out: &Path,
    cache: Option<&Path>,
    minutes: Option<f64>,
    stop_after: Option<usize>,
    mut log: impl FnMut(serde_json::Value),
) -> Result<(Vec<StepReport>, BTreeMap<String, String>)> {
    let started = Instant::now();
    if cfg.steps == 0 || cfg.hidden == 0 || cfg.draws == 0 || cfg.batch == 0 {
        return Err(Error::invalid(
            "fit config",
            "steps, hidden, draws and batch must be ≥ 1",
        ));
    }
    if !(cfg.sigma[0] > 0.0 && cfg.sigma[0] <= cfg.sigma[1]) {
        return Err(Error::invalid(
            "sigma",
            format!("{:?}: need 0 < lo ≤ hi", cfg.sigma),
        ));
    }
    if cfg.pooled && !cfg.pool.is_empty() {
        return Err(Error::invalid(
            "pool",
            "set `pooled = true` (one scale of 16) or `pool = [...]`, not both",
        ));
    }
    features::check_pool_scales(&cfg.pool).map_err(|m| Error::invalid("pool", m))?;
    if cfg.pool_hop3 > 0 && cfg.pool_hop2 == 0 {
        return Err(Error::invalid(
            "pool_hop3",
            "a third pooling hop needs a second (`pool_hop2`)",
        ));
    }
    cfg.pooling()
        .check()
        .map_err(|m| Error::invalid("pool_hop2", m))?;
    if !(cfg.tangent_weight.is_finite() && cfg.tangent_weight >= 0.0) {
        return Err(Error::invalid(
            "tangent_weight",
            format!("{}: need a finite number ≥ 0", cfg.tangent_weight),
        ));
    }
    let ds: Dataset = match cache {
        Some(p) => crate::data::load_or_build(&cfg.data, cfg.seed, p)?,
        None => {
            crate::data::sample_sources(&crate::data::mesh_sources(&cfg.data, cfg.seed)?, cfg.seed)?
        }
    };
    if ds.train.is_empty() {
        return Err(Error::Empty {
            what: "training clouds".into(),
        });
    }
    let mut rng = Rng::new(cfg.seed);
    let (lo, hi) = (cfg.sigma[0].ln(), cfg.sigma[1].ln());
    let train_sig: Vec<(usize, f32)> = (0..ds.train.len())
        .flat_map(|c| (0..cfg.draws).map(move |d| (c, d)))
        .map(|(c, _)| (c, (lo + (hi - lo) * rng.uniform() as f32).exp()))
        .collect();
    let val_sig: Vec<(usize, f32)> = (0..ds.val.len())
        .flat_map(|c| cfg.val_sigmas.iter().map(move |&s| (c, s)))
        .collect();
    let mut train = make_instances(&ds.train, &train_sig, cfg.seed ^ 0x7472);
    let mut val = make_instances(&ds.val, &val_sig, cfg.seed ^ 0x7661);
    let noisy_cd = val_cd(&val, &ds.val, &cfg.val_sigmas);
    log(serde_json::json!({
        "event": "data", "train_clouds": ds.train.len(), "val_clouds": ds.val.len(),
        "train_instances": train.len(), "train_points": train.iter().map(|i| i.noisy.len()).sum::<usize>(),
        "val_cd_noisy": noisy_cd, "seconds": started.elapsed().as_secs_f64(),
    }));
    let mut params = ParamSet::new();
    let mut reports: Vec<StepReport> = Vec::new();
    let budget_s = minutes.map(|m| m * 60.0);
    let mut bufs = gpcd_model::fit::StepBuffers::default();
    let partial = partial_path(out);
    let mut earlier_s = 0.0;
    let mut first = 0;
    if let Some(r) = read_partial(&partial, cfg)? {
        // The completed steps' tensors (their initial values are overwritten by the file's).
        let mut init = Rng::new(0);
        for s in 0..r.completed {
            StepMlp::add(
                &mut params,
                s,
                cfg.width(),
                cfg.hidden,
                N_CANDIDATES,
                &mut init,
            )?;
        }
        params.load_from_bytes(&r.bytes, &partial, true)?;
        let model = training_model(&r.bytes, cfg)?;
        for s in 0..r.completed {
            apply_step(&model, s, &mut [&mut train, &mut val], &mut bufs);
        }
        log(serde_json::json!({
            "event": "resume", "checkpoint": partial.display().to_string(),
            "completed_steps": r.completed, "val_cd": val_cd(&val, &ds.val, &cfg.val_sigmas),
            "val_cd_checkpoint": r.reports.last().map(|x| x.val_cd.clone()),
            "seconds": started.elapsed().as_secs_f64(),
        }));
        (rng, reports, earlier_s, first) = (r.rng, r.reports, r.seconds, r.completed);
    }
    let last = stop_after.map_or(cfg.steps, |n| (first + n).min(cfg.steps));
    for s in first..last {
        let t_step = Instant::now();
        let mlp = StepMlp::add(
            &mut params,
            s,
            cfg.width(),
            cfg.hidden,
            N_CANDIDATES,
            &mut rng,
        )?;
        let tangent_weight = cfg.tangent_weight_of(s);
        let width = cfg.width();
        let pooling = cfg.pooling();
        // Samples at the current positions.
        let (mut x, mut v, mut t) = (Vec::new(), Vec::new(), Vec::new());
        let mut normals: Vec<f32> = Vec::new();
        for inst in &train {
            let nb = features::neighbourhoods(&inst.current);
            features::inputs(
                &inst.current,
                &inst.noisy,
                &nb,
                &mut bufs.features,
                &mut bufs.candidates,
                &mut bufs.references,
            );
            if pooling.is_pooled() {
                features::pool(
                    &nb,
                    &bufs.references,
                    &bufs.features,
                    &pooling,
                    &mut bufs.pooled,
                );
            }
            let rows = if pooling.is_pooled() {
                &bufs.pooled
            } else {
                &bufs.features
            };
            let unit = features::unit_lengths(&nb.fine);
            let n = inst.current.len();
            let take = cfg.points_per_cloud.min(n);
            let mut idx: Vec<usize> = (0..n).collect();
            for k in 0..take {
                let j = k + rng.below(n - k);
                idx.swap(k, j);
            }
            let cloud = &ds.train[inst.cloud];
            for &i in &idx[..take] {
                let u = unit[i];
                if u.is_nan() || u <= 0.0 {
                    continue;
                }
                x.extend_from_slice(&rows[i * width..(i + 1) * width]);
                v.extend(
                    bufs.candidates[i * N_CANDIDATES * 3..(i + 1) * N_CANDIDATES * 3]
                        .iter()
                        .map(|c| c / u),
                );
                let p = inst.current[i];
                let tg = target_of(cloud, p, cfg.target_on_sheet);
                for a in 0..3 {
                    t.push(((tg[a] - p[a]) / u).clamp(-4.0, 4.0));
                }
                if tangent_weight != 1.0 {
                    normals.extend_from_slice(&normal_at(cloud, tg));
                }
            }
        }
        let n = t.len() / 3;
        log(
            serde_json::json!({"event": "samples", "step": s, "samples": n, "seconds": t_step.elapsed().as_secs_f64()}),
        );
        let mut adam = Adam::new(&params);
        let mut epochs = cfg.epochs.max(1);
        let total_iters = (epochs * n.div_ceil(cfg.batch).max(1)) as f64;
        let mut order: Vec<usize> = (0..n).collect();
        let (mut it, mut epoch, mut last_loss) = (0usize, 0usize, f64::NAN);
        while epoch < epochs {
            let t_epoch = Instant::now();
            for k in (1..n).rev() {
                order.swap(k, rng.below(k + 1));
            }
            let mut epoch_loss = 0f64;
            for b in order.chunks(cfg.batch) {
                let lr = cfg.lr
                    * (0.05
                        + 0.95
                            * 0.5
                            * (1.0 + (std::f64::consts::PI * it as f64 / total_iters).cos()))
                        as f32;
                let chunk = 128;
                let parts: Vec<(f64, Vec<Vec<f32>>)> = b
                    .par_chunks(chunk)
                    .map(|rows| {
                        let mut g: Vec<Vec<f32>> = params
                            .entries()
                            .iter()
                            .map(|e| vec![0.0; e.value.data.len()])
                            .collect();
                        let xb: Vec<f32> = rows
                            .iter()
                            .flat_map(|&i| x[i * width..(i + 1) * width].iter().copied())
                            .collect();
                        let vb: Vec<f32> = rows
                            .iter()
                            .flat_map(|&i| {
                                v[i * N_CANDIDATES * 3..(i + 1) * N_CANDIDATES * 3]
                                    .iter()
                                    .copied()
                            })
                            .collect();
                        let tb: Vec<f32> = rows
                            .iter()
                            .flat_map(|&i| t[i * 3..i * 3 + 3].iter().copied())
                            .collect();
                        let nb: Vec<f32> = if tangent_weight == 1.0 {
                            Vec::new()
                        } else {
                            rows.iter()
                                .flat_map(|&i| normals[i * 3..i * 3 + 3].iter().copied())
                                .collect()
                        };
                        let shape = LossShape {
                            huber: cfg.huber,
                            tangent_weight,
                            normals: &nb,
                        };
                        let l = mix_loss_grad(&mlp, &params, &xb, &vb, &tb, &shape, &mut g);
                        (l, g)
                    })
                    .collect();
                let mut grads = GradBuf::zeros(&params);
                let mut loss = 0f64;
                let inv = 1.0 / b.len() as f32;
                for (l, g) in parts {
                    loss += l;
                    for (id, gv) in g.into_iter().enumerate() {
                        for (a, val) in grads.g[id].data.iter_mut().zip(gv) {
                            *a += val * inv;
                        }
                    }
                }
                adam.step(&mut params, &grads, lr);
                epoch_loss += loss;
                last_loss = loss / b.len() as f64;
                it += 1;
            }
            epoch += 1;
            log(serde_json::json!({
                "event": "epoch", "step": s, "epoch": epoch, "loss": epoch_loss / n.max(1) as f64,
                "seconds": t_epoch.elapsed().as_secs_f64(),
            }));
            if let Some(bud) = budget_s {
                let left = bud - started.elapsed().as_secs_f64();
                let per = t_epoch.elapsed().as_secs_f64();
                let steps_left = (cfg.steps - s) as f64;
                let allowed =
                    epoch + ((left / steps_left - per) / per.max(1e-3)).floor().max(0.0) as usize;
                epochs = epochs.min(allowed.max(epoch));
            }
        }
        // Apply the step as inference will (the saved-and-loaded model, same code).
        let mut meta = metadata(cfg, s + 1, None);
        let model = training_model(&params.to_bytes(&[], &meta)?, cfg)?;
        apply_step(&model, s, &mut [&mut train, &mut val], &mut bufs);
        let rep = StepReport {
            step: s,
            samples: n,
            epochs: epoch,
            final_loss: last_loss,
            val_cd: val_cd(&val, &ds.val, &cfg.val_sigmas),
            seconds: t_step.elapsed().as_secs_f64(),
        };
        log(serde_json::json!({"event": "step", "report": &rep}));
        reports.push(rep);
        meta.insert("checkpoint".into(), CHECKPOINT.into());
        meta.insert("completed_steps".into(), (s + 1).to_string());
        meta.insert("rng".into(), rng.state());
        meta.insert(
            "reports".into(),
            serde_json::to_string(&reports).map_err(|e| Error::Other(e.to_string()))?,
        );
        meta.insert(
            "train_seconds".into(),
            format!("{:.1}", earlier_s + started.elapsed().as_secs_f64()),
        );
        params.save(&partial, &meta)?;
    }
    if last < cfg.steps {
        return Ok((reports, BTreeMap::new()));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let best = reports
        .iter()
        .min_by(|a, b| mean(&a.val_cd).total_cmp(&mean(&b.val_cd)))
        .map_or(cfg.steps, |r| r.step + 1);
    let mut meta = metadata(cfg, cfg.steps, Some(best));
    meta.insert("val_cd_noisy".into(), format!("{noisy_cd:.4?}"));
    meta.insert(
        "val_cd".into(),
        reports
            .iter()
            .map(|r| format!("{:.4?}", r.val_cd))
            .collect::<Vec<_>>()
            .join(","),
    );
    meta.insert(
        "train_seconds".into(),
        format!("{:.1}", earlier_s + started.elapsed().as_secs_f64()),
    );
    params.save(out, &meta)?;
    match std::fs::remove_file(&partial) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            tracing::warn!(path = %partial.display(), error = %e, "cannot remove the run's checkpoint")
        }
        _ => {}
    }
    Ok((reports, meta))
}

fn metadata(
    cfg: &FitTrainConfig,
    steps: usize,
    default_steps: Option<usize>,
) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("format".into(), FORMAT.into());
    m.insert("steps".into(), steps.to_string());
    m.insert("hidden".into(), cfg.hidden.to_string());
    m.insert("features".into(), cfg.width().to_string());
    m.insert("candidates".into(), N_CANDIDATES.to_string());
    let pooling = cfg.pooling();
    if pooling.is_pooled() {
        let list: Vec<String> = pooling.scales.iter().map(usize::to_string).collect();
        m.insert("pool".into(), list.join(","));
    }
    for (key, k) in ["pool_hop2", "pool_hop3"].into_iter().zip(&pooling.hops) {
        m.insert(key.into(), k.to_string());
    }
    if let Some(d) = default_steps {
        m.insert("default_steps".into(), d.to_string());
    }
    m.insert(
        "train_config".into(),
        serde_json::to_string(cfg).unwrap_or_default(),
    );
    m.insert("trainer".into(), "gpcd train fit".into());
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_denoise::Denoiser;

    /// Procedural shapes only (no ../shared), every third held out.
    fn procedural_only(procedural: usize, points: [usize; 2]) -> DataConfig {
        DataConfig {
            procedural,
            cgal: false,
            points,
            val_every: 3,
            ..DataConfig::default()
        }
    }

    /// A finished training run of a test: its temporary folder, weights, step reports,
    /// metadata and the validation CD of the noisy clouds.
    struct TestRun {
        dir: PathBuf,
        out: PathBuf,
        reports: Vec<StepReport>,
        meta: BTreeMap<String, String>,
        noisy_cd: Vec<f64>,
    }

    /// Trains `cfg` into a fresh temporary folder named after `tag`.
    fn train_in_temp(cfg: &FitTrainConfig, tag: &str) -> TestRun {
        let dir = std::env::temp_dir().join(format!("gpcd-fit-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("fit.safetensors");
        let mut events = Vec::new();
        let (reports, meta) = train(cfg, &out, None, None, |v| events.push(v)).unwrap();
        let noisy_cd = events
            .iter()
            .find(|e| e["event"] == "data")
            .and_then(|e| serde_json::from_value(e["val_cd_noisy"].clone()).ok())
            .unwrap();
        TestRun {
            dir,
            out,
            reports,
            meta,
            noisy_cd,
        }
    }

    /// `gpcd-fit` on the weights at `path`.
    fn fit_spec(path: &Path) -> gpcd_model::registry::MethodSpec {
        gpcd_model::registry::MethodSpec {
            weights: Some(path.to_path_buf()),
            ..gpcd_model::registry::MethodSpec::named("gpcd-fit")
        }
    }

    /// A small run on procedural shapes only (no ../shared, ~10 s): its first step lowers the
    /// validation CD at every σ (clearly at 2 and 3 %), `default_steps` is the step count
    /// with the lowest mean validation CD, and the file it writes runs as `gpcd-fit`.
    #[test]
    fn a_short_run_denoises_held_out_shapes_and_writes_a_loadable_model() {
        let cfg = FitTrainConfig {
            data: procedural_only(9, [4000, 6000]),
            steps: 2,
            hidden: 32,
            draws: 2,
            points_per_cloud: 2000,
            epochs: 12,
            ..FitTrainConfig::default()
        };
        let TestRun {
            dir,
            out,
            reports,
            meta,
            noisy_cd,
        } = train_in_temp(&cfg, "train");
        assert_eq!(reports.len(), 2);
        for (s, (after, before)) in reports[0].val_cd.iter().zip(&noisy_cd).enumerate() {
            let limit = if s == 0 { 0.98 } else { 0.85 };
            assert!(*after < limit * before, "σ #{s}: CD {before} -> {after}");
        }
        assert_eq!(meta["format"], FORMAT);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let best = if mean(&reports[1].val_cd) < mean(&reports[0].val_cd) {
            2
        } else {
            1
        };
        assert_eq!(meta["default_steps"], best.to_string());
        let spec = fit_spec(&out);
        // Under the stop rule (the default) every trained step may run; without it the
        // trainer's choice does.
        let model = FitDenoiser::from_spec(&spec).unwrap();
        assert_eq!(model.steps, 2);
        assert_eq!(model.name(), "gpcd-fit");
        let no_rule = gpcd_model::registry::MethodSpec {
            params: vec![("stop_below".into(), "0".into())],
            ..spec.clone()
        };
        assert_eq!(FitDenoiser::from_spec(&no_rule).unwrap().steps, best);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// With `pool` the steps read their neighbours' features too: over two scales the file
    /// says 186 features and `pool = 16,32`, loads as a gpcd-fit pooling over both, and its
    /// step lowers the validation CD at 2 and 3 % (by ≥ 5 %: this tiny net, 16 wide, on
    /// 186 inputs gains less in six epochs than one on 124, 0.93× against 0.86× at 2 %).
    #[test]
    fn a_pooled_run_writes_a_model_that_reads_its_neighbours() {
        let cfg = FitTrainConfig {
            data: procedural_only(6, [3000, 4000]),
            steps: 1,
            hidden: 16,
            draws: 2,
            points_per_cloud: 1500,
            epochs: 6,
            pool: vec![POOL_K, 32],
            ..FitTrainConfig::default()
        };
        let TestRun {
            dir,
            out,
            reports,
            meta,
            noisy_cd,
        } = train_in_temp(&cfg, "pooled");
        assert_eq!(meta["features"], features::pooled_width(2).to_string());
        assert_eq!(meta["pool"], "16,32");
        for (after, before) in reports[0].val_cd.iter().zip(&noisy_cd).skip(1) {
            assert!(*after < 0.95 * before, "CD {before} -> {after}");
        }
        let model = FitDenoiser::from_spec(&fit_spec(&out)).unwrap();
        assert!(model.net.pooled());
        assert_eq!(model.net.pool, Pooling::scales(&[POOL_K, 32]));
        assert_eq!(model.net.features, 3 * features::N_FEATURES);
        // The config round-trips with the key; the unpooled default leaves it out.
        assert!(meta["train_config"].contains("\"pool\":[16,32]"));
        let plain = serde_json::to_string(&FitTrainConfig::default()).unwrap();
        assert!(!plain.contains("pool"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// `pool_hop2` adds the second hop's block, `pool_hop3` the third's: the files say 248
    /// and 310 features and their hops, and load as a gpcd-fit reading every hop.
    #[test]
    fn further_pooling_hops_are_written_and_read_back() {
        for (hop3, blocks) in [(0, 4), (24, 5)] {
            let cfg = FitTrainConfig {
                data: procedural_only(2, [2000, 2000]),
                steps: 1,
                hidden: 8,
                draws: 1,
                points_per_cloud: 500,
                epochs: 1,
                pool: vec![POOL_K, 63],
                pool_hop2: 40,
                pool_hop3: hop3,
                ..FitTrainConfig::default()
            };
            let TestRun { dir, out, meta, .. } = train_in_temp(&cfg, &format!("hop3-{hop3}"));
            assert_eq!(
                meta["features"],
                (blocks * features::N_FEATURES).to_string()
            );
            assert_eq!(
                (meta["pool"].as_str(), meta["pool_hop2"].as_str()),
                ("16,63", "40")
            );
            assert_eq!(
                meta.get("pool_hop3").map(String::as_str),
                (hop3 > 0).then_some("24")
            );
            let model = FitDenoiser::from_spec(&fit_spec(&out)).unwrap();
            let want = Pooling::with_hops(&[POOL_K, 63], &[40, hop3]);
            assert_eq!(
                (model.net.pool, model.net.features),
                (want, blocks * features::N_FEATURES)
            );
            assert!(meta["train_config"].contains("\"pool_hop2\":40"));
            assert_eq!(meta["train_config"].contains("pool_hop3"), hop3 > 0);
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }

    /// `pooled = true` is one scale of 16 (run q's config reads as it did); setting it with
    /// `pool`, or scales the fine neighbourhood cannot hold, is refused before any data is read.
    #[test]
    fn pooling_keys_are_checked() {
        let q = FitTrainConfig {
            pooled: true,
            ..FitTrainConfig::default()
        };
        assert_eq!(q.pooling(), Pooling::scales(&[POOL_K]));
        assert_eq!(q.width(), features::N_FEATURES_POOLED);
        assert_eq!(FitTrainConfig::default().width(), features::N_FEATURES);
        let out = std::env::temp_dir().join("gpcd-fit-never-written.safetensors");
        for (pooled, pool) in [
            (true, vec![16]),
            (false, vec![16, 64]),
            (false, vec![32, 16]),
        ] {
            let cfg = FitTrainConfig {
                pooled,
                pool: pool.clone(),
                ..FitTrainConfig::default()
            };
            let e = train(&cfg, &out, None, None, |_| {})
                .unwrap_err()
                .to_string();
            assert!(e.contains("pool"), "{pooled} {pool:?}: {e}");
        }
        // A second hop needs first-hop scales.
        let hop_alone = FitTrainConfig {
            pool_hop2: 16,
            ..FitTrainConfig::default()
        };
        let e = train(&hop_alone, &out, None, None, |_| {}).unwrap_err();
        assert!(e.to_string().contains("further pooling hops"), "{e}");
        // A third hop needs a second.
        let third_alone = FitTrainConfig {
            pool: vec![16],
            pool_hop3: 16,
            ..FitTrainConfig::default()
        };
        let e = train(&third_alone, &out, None, None, |_| {}).unwrap_err();
        assert!(e.to_string().contains("pool_hop3"), "{e}");
        assert!(!out.exists());
    }

    /// A run stopped after its first step leaves only its checkpoint; the next run of the
    /// same config replays that step, continues, and ends with the weights, reports and
    /// metadata of a run never stopped (training seconds aside), and removes the checkpoint.
    /// Another config's checkpoint is refused, not silently dropped.
    #[test]
    fn an_interrupted_run_resumes_from_its_checkpoint_to_the_same_weights() {
        let cfg = FitTrainConfig {
            data: procedural_only(6, [3000, 4000]),
            steps: 3,
            hidden: 16,
            draws: 1,
            points_per_cloud: 1000,
            epochs: 2,
            ..FitTrainConfig::default()
        };
        let dir = std::env::temp_dir().join(format!("gpcd-fit-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (whole, cut) = (dir.join("whole.safetensors"), dir.join("cut.safetensors"));
        let (reports_a, meta_a) = train(&cfg, &whole, None, None, |_| {}).unwrap();
        assert!(
            !partial_path(&whole).exists(),
            "a finished run leaves no checkpoint"
        );

        let (first, _) = train_steps(&cfg, &cut, None, None, Some(1), |_| {}).unwrap();
        assert_eq!(first.len(), 1);
        assert!(!cut.exists() && partial_path(&cut).exists());
        let mut events = Vec::new();
        let (reports_b, meta_b) = train(&cfg, &cut, None, None, |v| events.push(v)).unwrap();
        let resume = events
            .iter()
            .find(|e| e["event"] == "resume")
            .expect("resumed");
        assert_eq!(resume["completed_steps"], 1);
        assert_eq!(
            resume["val_cd"], resume["val_cd_checkpoint"],
            "replay = the step"
        );
        assert!(!partial_path(&cut).exists());

        let key = |r: &StepReport| (r.step, r.samples, r.epochs, r.final_loss, r.val_cd.clone());
        assert_eq!(
            reports_a.iter().map(key).collect::<Vec<_>>(),
            reports_b.iter().map(key).collect::<Vec<_>>()
        );
        let strip = |mut m: BTreeMap<String, String>| {
            m.remove("train_seconds");
            m
        };
        assert_eq!(strip(meta_a), strip(meta_b));
        let (a, b) = (
            gpcd_model::params::TensorFile::read(&whole).unwrap(),
            gpcd_model::params::TensorFile::read(&cut).unwrap(),
        );
        assert_eq!(a.names(), b.names());
        for n in a.names() {
            assert_eq!(a.get(&n), b.get(&n), "tensor {n}");
        }

        let other = dir.join("other.safetensors");
        train_steps(&cfg, &other, None, None, Some(1), |_| {}).unwrap();
        let changed = FitTrainConfig {
            lr: cfg.lr * 0.5,
            ..cfg.clone()
        };
        let err = train(&changed, &other, None, None, |_| {}).unwrap_err();
        assert!(err.to_string().contains("another training config"), "{err}");
        assert!(partial_path(&other).exists(), "the checkpoint is kept");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_configs_are_refused() {
        let dir = std::env::temp_dir();
        for cfg in [
            FitTrainConfig {
                steps: 0,
                ..FitTrainConfig::default()
            },
            FitTrainConfig {
                sigma: [0.02, 0.01],
                ..FitTrainConfig::default()
            },
            FitTrainConfig {
                sigma: [0.0, 0.01],
                ..FitTrainConfig::default()
            },
            FitTrainConfig {
                tangent_weight: -0.5,
                ..FitTrainConfig::default()
            },
            FitTrainConfig {
                tangent_weight: f32::NAN,
                ..FitTrainConfig::default()
            },
        ] {
            let e = train(&cfg, &dir.join("never.safetensors"), None, None, |_| {});
            assert!(e.is_err());
        }
    }

    /// The tangential weight scales only the error's component off the normal; 1 leaves the
    /// error as it is and is absent from the serialised config (earlier runs' identity).
    #[test]
    fn the_tangential_weight_scales_only_the_component_along_the_surface() {
        let n = [0.0f32, 0.0, 1.0];
        let e = [0.3f32, -0.4, 0.5];
        let plain = LossShape {
            huber: 0.5,
            tangent_weight: 1.0,
            normals: &[],
        };
        assert_eq!(plain.weigh(0, e), e);
        let half = LossShape {
            huber: 0.5,
            tangent_weight: 0.5,
            normals: &[1.0, 0.0, 0.0, n[0], n[1], n[2]],
        };
        let w = half.weigh(1, e);
        assert!(
            (w[0] - 0.15).abs() < 1e-6 && (w[1] + 0.2).abs() < 1e-6 && (w[2] - 0.5).abs() < 1e-6
        );
        // Along another normal (row 0: x) the x part stays and the rest halves.
        let w0 = half.weigh(0, e);
        assert!(
            (w0[0] - 0.3).abs() < 1e-6 && (w0[1] + 0.2).abs() < 1e-6 && (w0[2] - 0.25).abs() < 1e-6
        );
        assert!(
            !serde_json::to_string(&FitTrainConfig::default())
                .unwrap()
                .contains("tangent_weight")
        );
        let c: FitTrainConfig = toml::from_str("tangent_weight = 0.5").unwrap();
        assert_eq!(c.tangent_weight, 0.5);
        assert_eq!((c.tangent_weight_of(0), c.tangent_weight_of(3)), (0.5, 0.5));
        let first: FitTrainConfig =
            toml::from_str("tangent_weight = 0.5\ntangent_steps = 1").unwrap();
        assert_eq!(
            (first.tangent_weight_of(0), first.tangent_weight_of(1)),
            (0.5, 1.0)
        );
        assert!(
            serde_json::to_string(&c)
                .unwrap()
                .contains("tangent_weight")
        );
    }

    /// The clean normal of a plane's points is the plane's normal.
    #[test]
    fn the_clean_normal_of_a_plane_is_its_normal() {
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let (u, v) = (i as f32 * 0.05 - 0.5, j as f32 * 0.05 - 0.5);
                // The plane x + y + z = 0 through a grid.
                pts.push([u, v, -u - v]);
            }
        }
        let cloud = CleanCloud::new("plane", pts).unwrap();
        let q = cloud.points[210];
        let nrm = normal_at(&cloud, q);
        let s = 1.0 / 3f32.sqrt();
        let dot = (nrm[0] * s + nrm[1] * s + nrm[2] * s).abs();
        assert!(dot > 0.999, "normal {nrm:?}");
    }

    /// Two sheets 0.05 apart, each sampled every 0.02: the 4 clean points nearest a point
    /// just below the middle between them mix both sheets (their mean lies between them);
    /// `target_on_sheet` keeps the target on the nearer sheet.
    #[test]
    fn a_target_on_the_sheet_stays_on_the_nearer_of_two_close_sheets() {
        let mut pts = Vec::new();
        for z in [0.0f32, 0.05] {
            for i in 0..20 {
                for j in 0..20 {
                    pts.push([i as f32 * 0.02, j as f32 * 0.02, z]);
                }
            }
        }
        let cloud = CleanCloud::new("two sheets", pts).unwrap();
        // The cloud is normalised (same order): a point 48 % of the way from a lower-sheet
        // point to the upper-sheet point above it.
        let (lower, upper) = (cloud.points[210], cloud.points[610]);
        let q: Point3 = std::array::from_fn(|a| lower[a] + 0.48 * (upper[a] - lower[a]));
        let gap = upper[2] - lower[2];
        let mixed = target_of(&cloud, q, false);
        let sheet = target_of(&cloud, q, true);
        assert!(mixed[2] - lower[2] > 0.1 * gap, "mixed target {mixed:?}");
        assert!(
            (sheet[2] - lower[2]).abs() < 1e-6 * gap.abs().max(1.0),
            "on-sheet target {sheet:?}"
        );
    }
}
