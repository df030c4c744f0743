//! `gpcd train scan`: trains the `gpcd-scan` steps on replay-data-gen frames.
//!
//! Data: frames simulated in the sensor frame (training split only, see
//! `replay_data_gen::split`) for several sensors, scenes and range-noise levels, each with its
//! per-point ground truth (the clean range along the same beam). Step `s` is an MLP trained
//! to map a beam's features (`gpcd_model::scan::features`, computed exactly as inference
//! computes them, including the frame's estimated noise profile) to the remaining range
//! error in σ, `(r_clean − r) / σ`, clipped to ±`target_clip`, with a Huber loss. Step `s + 1`
//! is trained on the ranges that steps `0..=s` produce (unrolled, like inference).
//!
//! Mirror ghosts carry no usable truth and get no weight. Training is deterministic given the
//! config (seeded draws; gradients are summed in a fixed chunk order).

use crate::step_mlp::StepMlp;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{GridPos, Point3};
use gpcd_core::util::rng::Rng;
use gpcd_model::kernels::Precision;
use gpcd_model::params::ParamSet;
use gpcd_model::scan::features::{
    self, Beams, N_FEATURES, NeighbourhoodConfig, Neighbourhoods, NoiseProfile,
};
use gpcd_model::scan::net::{FORMAT, ScanNet};
use gpcd_model::scan::{BIAS_CROSS_META_KEY, FrameClass, IMAGE_META_KEYS, grid_neighbourhoods};
use gpcd_model::weights::WeightFile;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// One simulated run the data is drawn from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Source {
    /// Built-in scene name or TOML.
    pub scene: String,
    /// Built-in sensor preset or TOML.
    pub sensor: String,
    /// Range noise (1σ, metres; see `SensorSpec::with_range_sigma`).
    pub sigma_m: f64,
    /// Scene and noise seed (training split: ≥ 1000).
    pub seed: u64,
    /// Frame index along the scene's trajectory.
    pub frame: usize,
    /// Use 3-D k-NN neighbourhoods instead of the range image (depth clouds without a grid).
    #[serde(default)]
    pub knn: bool,
}

/// The training configuration (TOML; every key optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScanTrainConfig {
    /// Seed of initialisation, sampling and batch order.
    pub seed: u64,
    /// Steps (MLPs) to train.
    pub steps: usize,
    /// Hidden width of each MLP.
    pub hidden: usize,
    /// Epochs per step over the pooled samples.
    pub epochs: usize,
    /// Samples per optimiser step.
    pub batch: usize,
    /// Peak learning rate (cosine to lr/20).
    pub lr: f32,
    /// Points sampled per frame per step (balances sensors of different density).
    pub points_per_frame: usize,
    /// Targets clipped to ±this (σ units).
    pub target_clip: f32,
    /// Update bound at inference (σ units): training applies the same clamp between steps.
    pub bound: f32,
    /// Huber δ (σ units). 0.25 (nearly L1: the conditional median) gave lower validation
    /// error than 0.5, 1 and 3 (and than 0.1 on ToF) in models/gpcd-scan.md's search.
    pub huber: f32,
    /// Windows and bias rounds of depth cameras' images (`FrameClass::Image`; recorded in
    /// the model's metadata so inference uses the same).
    pub image: ImageWindows,
    /// Sweeps' per-row bias calibration: the range fraction of its loose plane fit
    /// (`NeighbourhoodConfig::bias_cross_fraction`; recorded in the model's metadata).
    pub bias_cross_fraction: f32,
    /// Rounds of the joint per-laser bias solve on sweeps and k-NN clouds
    /// (`scan::row_bias::calibrate_row_bias`); default as at inference (`scan::BIAS_ROUNDS`).
    pub bias_rounds: usize,
    /// Frames of the training set.
    pub sources: Vec<Source>,
    /// Frames used to report validation error (training split, never trained on).
    pub validation: Vec<Source>,
}

/// Range-image windows of the image class (see `NeighbourhoodConfig`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageWindows {
    pub half_rows: u32,
    pub half_cols: u32,
    pub half_cols_row: u32,
    /// Rounds of per-row bias calibration (0 = off).
    pub bias_rounds: usize,
}

impl Default for ImageWindows {
    fn default() -> Self {
        let d = NeighbourhoodConfig::default();
        ImageWindows {
            half_rows: d.half_rows,
            half_cols: d.half_cols,
            half_cols_row: d.half_cols_row,
            bias_rounds: gpcd_model::scan::IMAGE_BIAS_ROUNDS,
        }
    }
}

impl ImageWindows {
    /// The image class's neighbourhood settings (`sweep`'s otherwise).
    pub fn config(&self, sweep: &NeighbourhoodConfig) -> NeighbourhoodConfig {
        NeighbourhoodConfig {
            half_rows: self.half_rows,
            half_cols: self.half_cols,
            half_cols_row: self.half_cols_row,
            ..*sweep
        }
    }
}

fn lidar_sources(seeds: &[u64], sensors: &[&str], sigmas: &[f64]) -> Vec<Source> {
    let mut v = Vec::new();
    for (k, &seed) in seeds.iter().enumerate() {
        for sensor in sensors {
            for &sigma_m in sigmas {
                v.push(Source {
                    scene: "street".into(),
                    sensor: sensor.to_string(),
                    sigma_m,
                    seed,
                    frame: (k * 3) % 10,
                    knn: false,
                });
            }
        }
    }
    v
}

fn camera_sources(seeds: &[u64], scenes: &[&str], sigmas: &[f64]) -> Vec<Source> {
    let mut v = Vec::new();
    for (k, &seed) in seeds.iter().enumerate() {
        for scene in scenes {
            for sensor in ["kinect", "tof"] {
                for &sigma_m in sigmas {
                    for knn in [false, true] {
                        v.push(Source {
                            scene: scene.to_string(),
                            sensor: sensor.into(),
                            sigma_m,
                            seed,
                            frame: (k * 2) % 8,
                            knn,
                        });
                    }
                }
            }
        }
    }
    v
}

impl Default for ScanTrainConfig {
    fn default() -> Self {
        let lidars = ["vlp16", "hdl32", "hdl64"];
        let sigmas = [0.005, 0.01, 0.02, 0.03, 0.05];
        let mut sources = lidar_sources(&[1001, 1002, 1004, 1005], &lidars, &sigmas);
        sources.extend(camera_sources(
            &[1003],
            &["objects", "street"],
            &[0.005, 0.01, 0.02],
        ));
        // Frame 0 of seeds 1006–1008 (added 2026-12-23): VLP-16 validation error at σ 1 / 3 cm
        // 0.556 / 0.552 → 0.487 / 0.498 × noisy (models/gpcd-scan.md, "How this model was
        // chosen"; frames 2 / 5 / 8 of the same seeds gave 0.609 / 0.583).
        sources.extend(
            lidar_sources(&[1006, 1007, 1008], &lidars, &sigmas)
                .into_iter()
                .map(|s| Source { frame: 0, ..s }),
        );
        let mut validation = lidar_sources(&[2001], &lidars, &[0.01, 0.03]);
        validation.extend(camera_sources(&[2002], &["objects"], &[0.01]));
        ScanTrainConfig {
            seed: 1,
            steps: 2,
            hidden: 32,
            epochs: 30,
            batch: 1024,
            lr: 2e-3,
            points_per_frame: 12_000,
            target_clip: 4.0,
            bound: 3.0,
            huber: 0.25,
            image: ImageWindows::default(),
            bias_cross_fraction: features::CROSS_EDGE_FRACTION,
            bias_rounds: gpcd_model::scan::BIAS_ROUNDS,
            sources,
            validation,
        }
    }
}

/// One prepared frame: beams, fixed neighbourhoods and noise, truth.
pub struct TrainFrame {
    pub label: String,
    pub beams: Beams,
    pub nb: Neighbourhoods,
    pub noise: NoiseProfile,
    /// Input ranges (the clamp reference).
    pub r0: Vec<f32>,
    /// True ranges along the same beams.
    pub r_clean: Vec<f32>,
    /// Sample weight (0 for mirror ghosts).
    pub weight: Vec<f32>,
    /// The neighbourhood settings of the frame's class (as inference chooses them).
    pub cfg: NeighbourhoodConfig,
}

/// The finite points of a scan with their grid cells, true ranges and weights; the frame's
/// class (`FrameClass`) picks `image` or the default settings, as at inference; sweeps and
/// k-NN clouds get `sweep_bias_rounds` rounds of the per-laser bias solve.
pub fn prepare_scan(
    scan: &replay_data_gen::Scan,
    knn: bool,
    sweep: &NeighbourhoodConfig,
    sweep_bias_rounds: usize,
    image: &ImageWindows,
    label: String,
) -> Result<TrainFrame> {
    let sweep = *sweep;
    let image_cfg = image.config(&sweep);
    let layout = scan.grid();
    let keep: Vec<u32> = (0..scan.len() as u32)
        .filter(|&i| scan.noisy[i as usize].iter().all(|c| c.is_finite()))
        .collect();
    let pts: Vec<Point3> = keep.iter().map(|&i| scan.noisy[i as usize]).collect();
    let (nb, class) = match (&layout, knn) {
        (Some(l), false) => {
            let pos: Vec<GridPos> = l.select(&keep);
            grid_neighbourhoods(&pos, l.wrap_cols, &sweep, &image_cfg)
        }
        _ => (Neighbourhoods::from_knn(&pts, &sweep), FrameClass::Cloud),
    };
    let (cfg, rounds) = match class {
        FrameClass::Image => (image_cfg, image.bias_rounds),
        FrameClass::Sweep | FrameClass::Cloud => (sweep, sweep_bias_rounds),
    };
    let mut beams = Beams::new(&pts, [0.0; 3]);
    let noise = NoiseProfile::estimate(&beams, &nb, &cfg);
    gpcd_model::scan::row_bias::calibrate_row_bias(
        &mut beams,
        &nb,
        &noise,
        &cfg,
        rounds,
        features::BIAS_BOUND_M,
    );
    let r_clean = keep
        .iter()
        .map(|&i| {
            let c = scan.clean[i as usize];
            ((c[0] as f64).powi(2) + (c[1] as f64).powi(2) + (c[2] as f64).powi(2)).sqrt() as f32
        })
        .collect();
    let weight = keep
        .iter()
        .map(|&i| {
            let ghost = scan.return_type[i as usize] == replay_data_gen::sim::RETURN_GHOST;
            let clean_ok = scan.clean[i as usize].iter().all(|c| c.is_finite());
            if ghost || !clean_ok { 0.0 } else { 1.0 }
        })
        .collect();
    if pts.is_empty() {
        return Err(Error::Other(format!("{label}: no returns")));
    }
    Ok(TrainFrame {
        label,
        r0: beams.ranges.clone(),
        beams,
        nb,
        noise,
        r_clean,
        weight,
        cfg,
    })
}

/// Simulates and prepares one source (refusing held-out scenes and seeds).
pub fn load_source(
    src: &Source,
    sweep: &NeighbourhoodConfig,
    sweep_bias_rounds: usize,
    image: &ImageWindows,
) -> Result<TrainFrame> {
    let sim_err = |e: replay_data_gen::Error| Error::Other(e.to_string());
    replay_data_gen::split::check_training(&src.scene, src.seed).map_err(sim_err)?;
    let (_, scan) = replay_data_gen::sim::simulate_sensor_frame(
        &src.scene,
        &src.sensor,
        src.sigma_m,
        src.seed,
        src.frame,
    )
    .map_err(sim_err)?;
    let label = format!(
        "{}/{}/σ{:.0}mm/seed{}/f{}{}",
        src.scene,
        src.sensor,
        src.sigma_m * 1000.0,
        src.seed,
        src.frame,
        if src.knn { "/knn" } else { "" }
    );
    prepare_scan(&scan, src.knn, sweep, sweep_bias_rounds, image, label)
}

/// Huber loss sum over `rows` of `x` (features) against `t` (targets) with weights `wt`,
/// and its gradients added into `g` (aligned with `params`).
fn huber_loss_grad(
    mlp: &StepMlp,
    params: &ParamSet,
    x: &[f32],
    t: &[f32],
    wt: &[f32],
    huber: f32,
    g: &mut [Vec<f32>],
) -> f64 {
    let mut s = mlp.scratch();
    let mut loss = 0f64;
    for (r, (&target, &weight)) in t.iter().zip(wt).enumerate() {
        if weight == 0.0 {
            continue;
        }
        let xr = &x[r * N_FEATURES..(r + 1) * N_FEATURES];
        mlp.forward_row(params, xr, &mut s);
        let e = s.y[0] - target;
        let (l, dy) = if e.abs() <= huber {
            (0.5 * e * e, e)
        } else {
            (huber * (e.abs() - 0.5 * huber), huber * e.signum())
        };
        loss += (weight * l) as f64;
        mlp.backward_row(params, xr, &[weight * dy], &mut s, g);
    }
    loss
}

/// Per-step summary of a training run.
#[derive(Clone, Debug, Serialize)]
pub struct StepReport {
    pub step: usize,
    pub samples: usize,
    pub epochs: usize,
    pub final_loss: f64,
    /// RMS range error (mm) of the training frames before and after this step.
    pub train_rms_mm: (f64, f64),
    /// RMS range error (mm) of the validation frames before and after this step.
    pub val_rms_mm: (f64, f64),
    pub seconds: f64,
}

/// RMS range error (m) over weighted points of `frames`.
pub fn rms_error(frames: &[TrainFrame]) -> f64 {
    let (mut ss, mut n) = (0f64, 0f64);
    for f in frames {
        for i in 0..f.r0.len() {
            if f.weight[i] > 0.0 {
                let e = (f.beams.ranges[i] - f.r_clean[i]) as f64;
                ss += e * e;
                n += 1.0;
            }
        }
    }
    if n > 0.0 { (ss / n).sqrt() } else { 0.0 }
}

/// Applies step `s` of `net` to every frame (as inference does, with the same clamps).
pub fn apply_step(net: &ScanNet, s: usize, frames: &mut [TrainFrame], bound: f32) {
    for f in frames.iter_mut() {
        let x = gpcd_model::scan::pass::features(&f.beams, &f.nb, &f.noise, &f.cfg);
        let (y, _) = net.forward(s, &x, Precision::F32);
        for i in 0..f.r0.len() {
            let sigma = f.noise.at(f.r0[i]);
            let lim = bound * sigma;
            let step = y[i].clamp(-bound, bound) * sigma;
            f.beams.ranges[i] = (f.beams.ranges[i] + step).clamp(f.r0[i] - lim, f.r0[i] + lim);
        }
    }
}

/// Trains every step; `minutes` bounds the whole run (epochs are cut evenly when short).
/// Writes the weights to `out` and returns per-step reports. `log` sees one JSON line per
/// event.
pub fn train(
    cfg: &ScanTrainConfig,
    out: &Path,
    minutes: Option<f64>,
    mut log: impl FnMut(serde_json::Value),
) -> Result<(Vec<StepReport>, BTreeMap<String, String>)> {
    let started = Instant::now();
    let sweep = NeighbourhoodConfig {
        bias_cross_fraction: cfg.bias_cross_fraction,
        ..NeighbourhoodConfig::default()
    };
    let load = |srcs: &[Source]| -> Result<Vec<TrainFrame>> {
        srcs.iter()
            .map(|s| load_source(s, &sweep, cfg.bias_rounds, &cfg.image))
            .collect()
    };
    let mut frames = load(&cfg.sources)?;
    let mut val = load(&cfg.validation)?;
    log(serde_json::json!({
        "event": "data", "frames": frames.len(), "validation_frames": val.len(),
        "points": frames.iter().map(|f| f.r0.len()).sum::<usize>(),
        "seconds": started.elapsed().as_secs_f64(),
    }));
    let mut rng = Rng::new(cfg.seed);
    let mut params = ParamSet::new();
    let mut reports = Vec::new();
    let budget_s = minutes.map(|m| m * 60.0);
    for s in 0..cfg.steps {
        let t_step = Instant::now();
        let mlp = StepMlp::add(&mut params, s, N_FEATURES, cfg.hidden, 1, &mut rng)?;
        // Samples of this step: features at the current ranges.
        let mut x = Vec::new();
        let mut t = Vec::new();
        let mut w = Vec::new();
        for f in &frames {
            let feats = gpcd_model::scan::pass::features(&f.beams, &f.nb, &f.noise, &f.cfg);
            let n = f.r0.len();
            let take = cfg.points_per_frame.min(n);
            let mut idx: Vec<usize> = (0..n).collect();
            for k in 0..take {
                let j = k + rng.below(n - k);
                idx.swap(k, j);
            }
            for &i in &idx[..take] {
                x.extend_from_slice(&feats[i * N_FEATURES..(i + 1) * N_FEATURES]);
                let sigma = f.noise.at(f.r0[i]);
                t.push(
                    ((f.r_clean[i] - f.beams.ranges[i]) / sigma)
                        .clamp(-cfg.target_clip, cfg.target_clip),
                );
                w.push(f.weight[i]);
            }
        }
        let n = t.len();
        let mut adam = crate::optim::Adam::new(&params);
        let batches_per_epoch = n.div_ceil(cfg.batch).max(1);
        // Epochs this step may take within the budget left (measured on the first epoch).
        let mut epochs = cfg.epochs.max(1);
        let total_iters = (epochs * batches_per_epoch) as f64;
        let mut order: Vec<usize> = (0..n).collect();
        let mut it = 0usize;
        let mut last_loss = f64::NAN;
        let mut epoch = 0;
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
                let xb: Vec<f32> = b
                    .iter()
                    .flat_map(|&i| x[i * N_FEATURES..(i + 1) * N_FEATURES].iter().copied())
                    .collect();
                let tb: Vec<f32> = b.iter().map(|&i| t[i]).collect();
                let wb: Vec<f32> = b.iter().map(|&i| w[i]).collect();
                let chunk = 128;
                let parts: Vec<(f64, Vec<Vec<f32>>)> = (0..b.len().div_ceil(chunk))
                    .into_par_iter()
                    .map(|c| {
                        let r = c * chunk..((c + 1) * chunk).min(b.len());
                        let mut g: Vec<Vec<f32>> = params
                            .entries()
                            .iter()
                            .map(|e| vec![0.0; e.value.data.len()])
                            .collect();
                        let l = huber_loss_grad(
                            &mlp,
                            &params,
                            &xb[r.start * N_FEATURES..r.end * N_FEATURES],
                            &tb[r.clone()],
                            &wb[r],
                            cfg.huber,
                            &mut g,
                        );
                        (l, g)
                    })
                    .collect();
                let mut grads = crate::optim::GradBuf::zeros(&params);
                let wsum: f32 = wb.iter().sum::<f32>().max(1.0);
                let mut loss = 0f64;
                for (l, g) in parts {
                    loss += l;
                    for (id, gv) in g.into_iter().enumerate() {
                        for (a, v) in grads.g[id].data.iter_mut().zip(gv) {
                            *a += v / wsum;
                        }
                    }
                }
                adam.step(&mut params, &grads, lr);
                epoch_loss += loss;
                last_loss = loss / wsum as f64;
                it += 1;
            }
            epoch += 1;
            log(serde_json::json!({
                "event": "epoch", "step": s, "epoch": epoch, "loss": epoch_loss / w.iter().sum::<f32>().max(1.0) as f64,
                "seconds": t_epoch.elapsed().as_secs_f64(),
            }));
            if let Some(b) = budget_s {
                let left = b - started.elapsed().as_secs_f64();
                let per = t_epoch.elapsed().as_secs_f64();
                let steps_left = (cfg.steps - s) as f64;
                let allowed =
                    epoch + ((left / steps_left) / per.max(1e-3)).floor().max(0.0) as usize;
                epochs = epochs.min(allowed.max(epoch));
            }
        }
        // The net so far, as inference will load it.
        let meta = metadata(cfg, s + 1);
        let net = net_from_params(&params, &meta)?;
        let before = (rms_error(&frames), rms_error(&val));
        apply_step(&net, s, &mut frames, cfg.bound);
        apply_step(&net, s, &mut val, cfg.bound);
        let after = (rms_error(&frames), rms_error(&val));
        let rep = StepReport {
            step: s,
            samples: n,
            epochs: epoch,
            final_loss: last_loss,
            train_rms_mm: (before.0 * 1e3, after.0 * 1e3),
            val_rms_mm: (before.1 * 1e3, after.1 * 1e3),
            seconds: t_step.elapsed().as_secs_f64(),
        };
        log(serde_json::json!({"event": "step", "report": &rep}));
        reports.push(rep);
    }
    let mut meta = metadata(cfg, cfg.steps);
    meta.insert(
        "val_rms_mm".into(),
        reports
            .iter()
            .map(|r| format!("{:.3}->{:.3}", r.val_rms_mm.0, r.val_rms_mm.1))
            .collect::<Vec<_>>()
            .join(","),
    );
    meta.insert(
        "train_seconds".into(),
        format!("{:.1}", started.elapsed().as_secs_f64()),
    );
    params.save(out, &meta)?;
    Ok((reports, meta))
}

fn metadata(cfg: &ScanTrainConfig, steps: usize) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("format".into(), FORMAT.into());
    m.insert("steps".into(), steps.to_string());
    m.insert("hidden".into(), cfg.hidden.to_string());
    m.insert("features".into(), N_FEATURES.to_string());
    m.insert("seed".into(), cfg.seed.to_string());
    m.insert("trainer".into(), "gpcd train scan".into());
    let im = &cfg.image;
    for (k, v) in IMAGE_META_KEYS.iter().zip([
        im.half_rows as usize,
        im.half_cols as usize,
        im.half_cols_row as usize,
        im.bias_rounds,
    ]) {
        m.insert(k.to_string(), v.to_string());
    }
    m.insert(
        BIAS_CROSS_META_KEY.into(),
        cfg.bias_cross_fraction.to_string(),
    );
    m.insert("train_bias_rounds".into(), cfg.bias_rounds.to_string());
    m.insert(
        "data".into(),
        format!(
            "replay-data-gen training split: {} frames ({})",
            cfg.sources.len(),
            summarize_sources(&cfg.sources)
        ),
    );
    m
}

fn summarize_sources(s: &[Source]) -> String {
    let mut sensors: Vec<&str> = s.iter().map(|x| x.sensor.as_str()).collect();
    sensors.sort_unstable();
    sensors.dedup();
    let mut scenes: Vec<&str> = s.iter().map(|x| x.scene.as_str()).collect();
    scenes.sort_unstable();
    scenes.dedup();
    let lo = s.iter().map(|x| x.sigma_m).fold(f64::INFINITY, f64::min);
    let hi = s.iter().map(|x| x.sigma_m).fold(0.0, f64::max);
    format!(
        "sensors {}; scenes {}; sigma {:.1}-{:.1} mm",
        sensors.join(","),
        scenes.join(","),
        lo * 1e3,
        hi * 1e3
    )
}

/// The first `steps` steps of `params` as a loaded [`ScanNet`].
fn net_from_params(params: &ParamSet, meta: &BTreeMap<String, String>) -> Result<ScanNet> {
    let bytes = params.to_bytes(&[], meta)?;
    ScanNet::load(WeightFile::from_bytes(Path::new("(training)"), &bytes)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_get_their_class_windows_and_the_model_records_them() {
        let image = ImageWindows {
            half_rows: 2,
            half_cols: 4,
            half_cols_row: 6,
            bias_rounds: 0,
        };
        let sweep = NeighbourhoodConfig::default();
        let src = |scene: &str, sensor: &str, knn| Source {
            scene: scene.into(),
            sensor: sensor.into(),
            sigma_m: 0.01,
            seed: 1003,
            frame: 0,
            knn,
        };
        let tof = load_source(
            &src("objects", "tof", false),
            &sweep,
            features::BIAS_ROUNDS,
            &image,
        )
        .unwrap();
        assert_eq!(tof.cfg, image.config(&sweep));
        // No row bias on a camera image: the calibrated ranges are the measured ones.
        let (_, scan) =
            replay_data_gen::sim::simulate_sensor_frame("objects", "tof", 0.01, 1003, 0).unwrap();
        let finite: Vec<Point3> = scan
            .noisy
            .iter()
            .copied()
            .filter(|p| p.iter().all(|c| c.is_finite()))
            .collect();
        assert_eq!(tof.r0, Beams::new(&finite, [0.0; 3]).ranges);
        let knn = load_source(
            &src("objects", "tof", true),
            &sweep,
            features::BIAS_ROUNDS,
            &image,
        )
        .unwrap();
        assert!(!knn.nb.grid);
        assert_eq!(knn.cfg, sweep);
        let lidar = load_source(
            &src("street", "vlp16", false),
            &sweep,
            features::BIAS_ROUNDS,
            &image,
        )
        .unwrap();
        assert!(lidar.nb.grid);
        assert_eq!(lidar.cfg, sweep);
        let cfg = ScanTrainConfig {
            image,
            ..ScanTrainConfig::default()
        };
        let meta = metadata(&cfg, 1);
        let (got, rounds) = gpcd_model::scan::image_settings_of(&meta, &sweep);
        assert_eq!((got, rounds), (image.config(&sweep), 0));
        // Held-out seeds are refused.
        let held_out = Source {
            seed: 3,
            ..src("objects", "tof", false)
        };
        assert!(load_source(&held_out, &sweep, features::BIAS_ROUNDS, &image).is_err());
    }
}
