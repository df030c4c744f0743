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
    /// Frame 0 of `scene:sensor` at range noise `sigma_m` (metres) from `seed`.
    pub fn first_frame(scene: &str, sensor: &str, sigma_m: f64, seed: u64) -> ScanCase {
        ScanCase {
            scene: scene.into(),
            sensor: sensor.into(),
            sigma_m,
            seed,
            frame: 0,
        }
    }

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
    /// GPCD++'s uniformity against the clean frame (raw, not ×10³), on the scale of
    /// [`UNIFORMITY_SPACING`]; NaN unless [`RunOptions::shape`].
    pub uniformity: f64,
    /// Chamfer distance to the clean frame's points, mm² (squared distances, both ways);
    /// NaN unless [`RunOptions::shape`].
    pub chamfer_mm2: f64,
}

/// How [`run_with`] presents frames and what it measures beyond the surface distances.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RunOptions {
    /// Frames as unorganised clouds: points without a finite position (camera pixels with
    /// no return) removed and no grid declared, so the scan model runs its k-NN class.
    pub unorganised: bool,
    /// Also uniformity and Chamfer to the clean frame ([`shape_metrics`]).
    pub shape: bool,
}

/// The clean frame's median nearest-neighbour spacing is scaled to this before the
/// uniformity metric runs with its default ball fractions (radii √p = 0.063–0.1, i.e.
/// 3.2–5 spacings): about the spacing of a 10K-point object in its unit sphere, the scale
/// the metric was made for. A frame in metres has no unit sphere; its spacing does.
pub const UNIFORMITY_SPACING: f64 = 0.02;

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

/// Indices of the points that have a measurement and a truth (no ghosts) and a finite
/// position in `out` (same order as the scan's points): points `out` has as NaN (flagged
/// points under `flagged = "nan"`) are left out like those without truth.
pub fn measured(s: &replay_data_gen::Scan, out: &[Point3]) -> Vec<usize> {
    (0..s.len())
        .filter(|&i| {
            s.noisy[i].iter().all(|c| c.is_finite())
                && out[i].iter().all(|c| c.is_finite())
                && s.clean[i].iter().all(|c| c.is_finite())
                && s.return_type[i] != RETURN_GHOST
        })
        .collect()
}

/// Uniformity (GPCD++'s metric, frame scaled per [`UNIFORMITY_SPACING`]) and Chamfer
/// distance (mm²) of `out` against the clean frame, over the measured points (same order
/// as the scan's points).
pub fn shape_metrics(f: &CaseFrame, out: &[Point3]) -> Result<(f64, f64)> {
    let idx = measured(&f.scan, out);
    let pred: Vec<Point3> = idx.iter().map(|&i| out[i]).collect();
    let gt: Vec<Point3> = idx.iter().map(|&i| f.scan.clean[i]).collect();
    uniformity_and_chamfer(&pred, &gt)
}

/// [`shape_metrics`] of any finite cloud `pred` (metres) against its clean points `gt`.
pub fn uniformity_and_chamfer(pred: &[Point3], gt: &[Point3]) -> Result<(f64, f64)> {
    let cd = gpcd_core::metrics::chamfer::chamfer(pred, gt)? * 1e6;
    let nn = gpcd_core::geometry::knn::knn_self(gt, 1, false);
    let mut d: Vec<f32> = nn.dist2.iter().map(|d| d.sqrt()).collect();
    let mid = d.len() / 2;
    let spacing = *d.select_nth_unstable_by(mid, f32::total_cmp).1;
    if spacing <= 0.0 || !spacing.is_finite() {
        return Ok((f64::NAN, cd));
    }
    let scale = (UNIFORMITY_SPACING / spacing as f64) as f32;
    let scaled = |v: &[Point3]| -> Vec<Point3> {
        v.iter()
            .map(|p| [p[0] * scale, p[1] * scale, p[2] * scale])
            .collect()
    };
    let u = gpcd_core::metrics::uniformity::uniformity(
        &scaled(pred),
        &scaled(gt),
        &gpcd_core::metrics::uniformity::UniformityConfig::default(),
    )?;
    Ok((u.uni, cd))
}

/// Error statistics of `out` (same order as the scan's points; NaN points left out, see
/// [`measured`]).
pub fn measure(f: &CaseFrame, out: &[Point3]) -> (usize, f64, f64, f64, f64, f64) {
    let s = &f.scan;
    let idx = measured(s, out);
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
    each: impl FnMut(&ScanRow),
) -> Result<Vec<ScanRow>> {
    run_with(cases, methods, RunOptions::default(), each)
}

/// [`run`] with frames presented and measured per `opt`.
pub fn run_with(
    cases: &[ScanCase],
    methods: &[MethodSpec],
    opt: RunOptions,
    mut each: impl FnMut(&ScanRow),
) -> Result<Vec<ScanRow>> {
    let built = methods
        .iter()
        .map(|m| Ok((label(m), gpcd_model::registry::build(m)?)))
        .collect::<Result<Vec<_>>>()?;
    let mut rows = Vec::new();
    for c in cases {
        let f = simulate_case(c)?;
        let grid = f
            .grid
            .as_ref()
            .map(|g| g.pos.as_slice())
            .filter(|_| !opt.unorganised);
        // Unorganised: only the finite points go in; the rest keep their place in `out`.
        let keep: Vec<usize> = (0..f.scan.len())
            .filter(|&i| !opt.unorganised || f.scan.noisy[i].iter().all(|c| c.is_finite()))
            .collect();
        let input: Vec<Point3> = keep.iter().map(|&i| f.scan.noisy[i]).collect();
        let mut rows_err = None;
        let mut push = |method: &str, out: &[Point3], seconds: f64| {
            let (points, rs, rt, mt, mx, p99) = measure(&f, out);
            let (uniformity, chamfer_mm2) = if opt.shape {
                shape_metrics(&f, out).unwrap_or_else(|e| {
                    rows_err.get_or_insert(e);
                    (f64::NAN, f64::NAN)
                })
            } else {
                (f64::NAN, f64::NAN)
            };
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
                uniformity,
                chamfer_mm2,
            };
            each(&row);
            rows.push(row);
        };
        push("noisy", &f.scan.noisy, 0.0);
        for (name, d) in &built {
            let t = Instant::now();
            let out = Engine::run_grid(&**d, &input, grid, &EngineConfig::default())?;
            let secs = t.elapsed().as_secs_f64();
            let mut full = f.scan.noisy.clone();
            for (&i, p) in keep.iter().zip(&out.points) {
                full[i] = *p;
            }
            push(name, &full, secs);
        }
        if let Some(e) = rows_err {
            return Err(e);
        }
    }
    Ok(rows)
}

/// The held-out cases of the tables: each sensor at each σ, seeds and frames (indices along
/// each seed's trajectory; the tables use frame 0) as given.
pub fn cases(
    scenes: &[(&str, &str)],
    sigmas: &[f64],
    seeds: &[u64],
    frames: &[usize],
) -> Vec<ScanCase> {
    let mut v = Vec::new();
    for &(scene, sensor) in scenes {
        for &sigma_m in sigmas {
            for &seed in seeds {
                for &frame in frames {
                    v.push(ScanCase {
                        scene: scene.into(),
                        sensor: sensor.into(),
                        sigma_m,
                        seed,
                        frame,
                    });
                }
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
    // Uniformity and Chamfer columns only where they were measured (RunOptions::shape).
    let shape = rows.iter().any(|r| r.uniformity.is_finite());
    let (extra_head, extra_rule) = if shape {
        (" Uni ×10³ | CD mm² |", "---:|---:|")
    } else {
        ("", "")
    };
    let mut s = format!(
        "| sensor | σ mm | method | RMS to surface mm | × noisy | × {reference} | RMS to true point mm | mean mm | max move mm | p99 move mm | s/frame |{extra_head}\n|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|{extra_rule}\n"
    );
    for (sensor, sig, method) in &keys {
        let rs = avg(sensor, *sig, method, &|r| r.rms_surface_mm);
        let noisy = avg(sensor, *sig, "noisy", &|r| r.rms_surface_mm);
        let refv = avg(sensor, *sig, reference, &|r| r.rms_surface_mm);
        s += &format!(
            "| {} | {:.1} | {} | {:.2} | {:.3} | {:.3} | {:.2} | {:.2} | {:.1} | {:.1} | {:.3} |",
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
        if shape {
            s += &format!(
                " {:.3} | {:.2} |",
                avg(sensor, *sig, method, &|r| r.uniformity * 1e3),
                avg(sensor, *sig, method, &|r| r.chamfer_mm2),
            );
        }
        s.push('\n');
    }
    s
}
