//! `gpcd bench-scan`: denoising quality on held-out simulated sensor frames.
//!
//! Every case is one replay-data-gen frame from the held-out split (seeds < 1000, or the
//! held-out scenes), simulated in the sensor frame with per-point ground truth. Each method
//! runs through the same [`Engine`] call as the daemon, with the frame's declared grid
//! (organised cameras; LiDAR ring fields). Per method and case: RMS distance of the output
//! points to the true surface (the scene mesh), RMS and mean distance to each point's true
//! position (on the same beam), the largest and 99th-percentile displacement, and seconds.
//! Mirror ghosts and points without a finite truth are left out of the error sums.

use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{GridLayout, Point3};
use gpcd_denoise::{Engine, EngineConfig, MethodSpec};
use rayon::prelude::*;
use replay_data_gen::sim::RETURN_GHOST;
use std::time::Instant;

/// One held-out frame.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanCase {
    pub scene: String,
    pub sensor: String,
    /// Range noise, metres (see `SensorSpec::with_range_sigma`).
    pub sigma_m: f64,
    pub seed: u64,
    pub frame: usize,
}

impl ScanCase {
    /// `scene/sensor/σ/seed/frame`.
    pub fn label(&self) -> String {
        let split = if replay_data_gen::split::is_held_out(&self.scene, self.seed) {
            ""
        } else {
            " (training split)"
        };
        format!(
            "{}/{}/{:.0}mm/s{}/f{}{split}",
            self.scene,
            self.sensor,
            self.sigma_m * 1e3,
            self.seed,
            self.frame
        )
    }
}

/// One (case, method) result. Lengths in millimetres.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ScanRow {
    pub case: String,
    pub sensor: String,
    pub sigma_mm: f64,
    pub method: String,
    pub points: usize,
    pub rms_surface_mm: f64,
    pub rms_true_mm: f64,
    pub mean_true_mm: f64,
    pub max_move_mm: f64,
    pub p99_move_mm: f64,
    pub seconds: f64,
}

/// A simulated held-out frame: measured points (NaN where a camera pixel has no return),
/// truth, the declared grid and what is needed to measure surface distance.
pub struct CaseFrame {
    pub scan: replay_data_gen::Scan,
    pub scene: replay_data_gen::Scene,
    pub grid: Option<GridLayout>,
}

fn sim_err(e: replay_data_gen::Error) -> Error {
    Error::Other(e.to_string())
}

/// Simulates a case (held-out seeds < 1000 for reported numbers; seeds ≥ 2000 are the
/// trainer's validation frames, for tuning).
pub fn simulate_case(c: &ScanCase) -> Result<CaseFrame> {
    let (scene, scan) = replay_data_gen::sim::simulate_sensor_frame(
        &c.scene, &c.sensor, c.sigma_m, c.seed, c.frame,
    )
    .map_err(sim_err)?;
    let grid = scan.grid();
    Ok(CaseFrame { scan, scene, grid })
}

/// Error statistics of `out` (same order as the scan's points); points `out` has as NaN
/// (e.g. flagged points under `flagged = "nan"`) are left out like those without truth.
pub fn measure(f: &CaseFrame, out: &[Point3]) -> (usize, f64, f64, f64, f64, f64) {
    let s = &f.scan;
    let idx: Vec<usize> = (0..s.len())
        .filter(|&i| {
            s.noisy[i].iter().all(|c| c.is_finite())
                && out[i].iter().all(|c| c.is_finite())
                && s.clean[i].iter().all(|c| c.is_finite())
                && s.return_type[i] != RETURN_GHOST
        })
        .collect();
    let per: Vec<(f64, f64, f64)> = idx
        .par_iter()
        .map(|&i| {
            let p = out[i];
            let d = |a: Point3, b: Point3| {
                (0..3)
                    .map(|k| ((a[k] - b[k]) as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            };
            let world = s.pose.apply_f32(p);
            let surf = f
                .scene
                .bvh
                .closest(world)
                .map_or(f64::NAN, |h| h.dist2.sqrt());
            (surf, d(p, s.clean[i]), d(p, s.noisy[i]))
        })
        .collect();
    let n = per.len().max(1) as f64;
    let rms_s = (per.iter().map(|t| t.0 * t.0).sum::<f64>() / n).sqrt();
    let rms_t = (per.iter().map(|t| t.1 * t.1).sum::<f64>() / n).sqrt();
    let mean_t = per.iter().map(|t| t.1).sum::<f64>() / n;
    let mut moves: Vec<f64> = per.iter().map(|t| t.2).collect();
    moves.sort_by(f64::total_cmp);
    let max = moves.last().copied().unwrap_or(0.0);
    let p99 = moves
        .get(((moves.len() as f64 * 0.99) as usize).min(moves.len().saturating_sub(1)))
        .copied()
        .unwrap_or(0.0);
    (
        per.len(),
        rms_s * 1e3,
        rms_t * 1e3,
        mean_t * 1e3,
        max * 1e3,
        p99 * 1e3,
    )
}

/// A method's row label: its name, then the weights' file stem and parameters if any.
pub fn label(m: &MethodSpec) -> String {
    let mut t = m.name.clone();
    if let Some(stem) = m.weights.as_ref().and_then(|w| w.file_stem()) {
        t.push_str(&format!(" w={}", stem.to_string_lossy()));
    }
    for (k, v) in &m.params {
        t.push_str(&format!(" {}", MethodSpec::param_label(k, v)));
    }
    t
}

/// Runs `methods` (plus the noisy input, as method `noisy`) on every case; `each` sees each
/// row as it is measured.
pub fn run(
    cases: &[ScanCase],
    methods: &[MethodSpec],
    mut each: impl FnMut(&ScanRow),
) -> Result<Vec<ScanRow>> {
    let built = methods
        .iter()
        .map(|m| Ok((label(m), gpcd_model::registry::build(m)?)))
        .collect::<Result<Vec<_>>>()?;
    let mut rows = Vec::new();
    for c in cases {
        let f = simulate_case(c)?;
        let grid = f.grid.as_ref().map(|g| g.pos.as_slice());
        let mut push = |method: &str, out: &[Point3], seconds: f64| {
            let (points, rs, rt, mt, mx, p99) = measure(&f, out);
            let row = ScanRow {
                case: c.label(),
                sensor: c.sensor.clone(),
                sigma_mm: c.sigma_m * 1e3,
                method: method.to_string(),
                points,
                rms_surface_mm: rs,
                rms_true_mm: rt,
                mean_true_mm: mt,
                max_move_mm: mx,
                p99_move_mm: p99,
                seconds,
            };
            each(&row);
            rows.push(row);
        };
        push("noisy", &f.scan.noisy, 0.0);
        for (name, d) in &built {
            let t = Instant::now();
            let out = Engine::run_grid(&**d, &f.scan.noisy, grid, &EngineConfig::default())?;
            push(name, &out.points, t.elapsed().as_secs_f64());
        }
    }
    Ok(rows)
}

/// The held-out cases of the tables: each sensor at each σ, seeds as given, frame 0.
pub fn cases(scenes: &[(&str, &str)], sigmas: &[f64], seeds: &[u64]) -> Vec<ScanCase> {
    let mut v = Vec::new();
    for &(scene, sensor) in scenes {
        for &sigma_m in sigmas {
            for &seed in seeds {
                v.push(ScanCase {
                    scene: scene.into(),
                    sensor: sensor.into(),
                    sigma_m,
                    seed,
                    frame: 0,
                });
            }
        }
    }
    v
}

/// A markdown table averaged over seeds per (sensor, σ, method), with ratios to the noisy
/// input and to `reference` (e.g. bilateral).
pub fn markdown(rows: &[ScanRow], reference: &str) -> String {
    let mut keys: Vec<(String, u64, String)> = Vec::new();
    for r in rows {
        let k = (
            r.sensor.clone(),
            (r.sigma_mm * 1000.0) as u64,
            r.method.clone(),
        );
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    let avg = |sensor: &str, sig: u64, method: &str, f: &dyn Fn(&ScanRow) -> f64| {
        let v: Vec<f64> = rows
            .iter()
            .filter(|r| {
                r.sensor == sensor && (r.sigma_mm * 1000.0) as u64 == sig && r.method == method
            })
            .map(f)
            .collect();
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let mut s = format!(
        "| sensor | σ mm | method | RMS to surface mm | × noisy | × {reference} | RMS to true point mm | mean mm | max move mm | p99 move mm | s/frame |\n|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    );
    for (sensor, sig, method) in &keys {
        let rs = avg(sensor, *sig, method, &|r| r.rms_surface_mm);
        let noisy = avg(sensor, *sig, "noisy", &|r| r.rms_surface_mm);
        let refv = avg(sensor, *sig, reference, &|r| r.rms_surface_mm);
        s += &format!(
            "| {} | {:.1} | {} | {:.2} | {:.3} | {:.3} | {:.2} | {:.2} | {:.1} | {:.1} | {:.3} |\n",
            sensor,
            *sig as f64 / 1000.0,
            method,
            rs,
            rs / noisy,
            rs / refv,
            avg(sensor, *sig, method, &|r| r.rms_true_mm),
            avg(sensor, *sig, method, &|r| r.mean_true_mm),
            avg(sensor, *sig, method, &|r| r.max_move_mm),
            avg(sensor, *sig, method, &|r| r.p99_move_mm),
            avg(sensor, *sig, method, &|r| r.seconds),
        );
    }
    s
}
