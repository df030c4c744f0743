//! `gpcd clean` on simulated mobile-mapping surveys with per-point ground truth: the
//! replay-data-gen street scene scanned along its trajectory (frames accumulated in the world
//! frame, written as LAS 1.4 with the true position of every return in extra bytes), cleaned
//! with each method, and scored against the scene mesh.
//!
//! - Smoothing methods: RMS distance of the normal returns to the true surface (the scene mesh),
//!   × the input's, overall and on façades (class 6) and on the small objects (class 1: poles,
//!   cars, signs), where edges are.
//! - The default classifier (`--method auto`): precision and recall of class 7 against the
//!   simulator's noise returns (mixed pixels at depth edges, mirror ghosts). The simulator marks
//!   those as class 7 itself; they are set to class 1 before cleaning so the cleaner cannot
//!   see the truth.
//!
//! - With the trajectory (`gpcd clean --method beam --trajectory`): the survey's trajectory
//!   is written beside the LAS file (`trajectory.txt`, `time x y z`). The simulator holds the
//!   sensor pose fixed during a sweep (Blensor's model) and moves it between sweeps, so the
//!   trajectory has two samples per sweep, at the GPS times of its first and last return,
//!   both at that sweep's pose: interpolated at a point's GPS time it gives the exact beam
//!   origin. The `beam` rows move points along their beams; the classifier table adds the
//!   `beam` method's mixed-pixel flags, alone and with the default classifier's.
//! - With the trajectory and each point's laser (`--laser-field ring`, the simulator's extra
//!   dimension): the `beam (trajectory, lasers)` rows also remove each laser's range offset
//!   per sweep (the presets' per-laser biases) before smoothing.
//!
//! Seeds: held-out (< 1000) to report, validation (≥ 2000) to tune on; the training seeds
//! (1000–1999) are refused. `GPCD_LASER_FIELD` (default `ring`; `none` leaves out the laser
//! rows) names the laser field. `GPCD_MAX_MOVE_SIGMAS` (a number or `inf`) overrides the
//! displacement bound; `GPCD_SMOOTHERS` (comma list, default `bilateral,jet,laplacian`)
//! chooses the smoothers without a trajectory (`none`: only the beam method); `GPCD_BEAM` the beam method and its
//! parameters (default `beam`, e.g. `beam:k=32`); `GPCD_CASES` a subset of the cases
//! (`vlp16-0.01,vlp16-0.03,hdl32-0.03,hdl64-extras-0`).
//!
//! ```sh
//! cargo run --release --example las_street_quality -- [FRAMES] [SEED...]
//! ```

use gpcd::denoise::Denoiser;
use gpcd::geometry::Point3;
use gpcd::geometry::bvh::Bvh;
use gpcd::las::format::{LasLayout, classification, set_classification, xyz_raw};
use gpcd::las::{CleanOptions, Trajectory, clean_file};
use gpcd::metrics::p2m::point_to_mesh_dist2;
use gpcd::model::registry::{MethodSpec, build, for_surveys};
use replay_data_gen::output::{Formats, run_to_dir};
use replay_data_gen::{OutputFrame, SceneSpec, SensorSpec, SimOptions, Simulator};
use std::path::Path;
use std::sync::Arc;

/// Mixed returns farther than this many σ of the range noise from their true position are
/// "floating" (the scan-frame tables' definition, `scan_rows`).
const FLOAT_SIGMAS: f64 = 10.0;

/// The true position of a return (replay-data-gen's first extra bytes: x, y, z as f64).
fn clean_position(rec: &[u8]) -> [f64; 3] {
    let f = |o: usize| f64::from_le_bytes(rec[36 + o..44 + o].try_into().expect("8 bytes"));
    [f(0), f(8), f(16)]
}

/// The measured range of a return (the extra f32 after the true position), metres.
fn rec_range(rec: &[u8]) -> f64 {
    f32::from_le_bytes(rec[60..64].try_into().expect("4 bytes")) as f64
}

/// Byte offsets in replay-data-gen's records (point format 7 = 36 bytes, then the extra
/// bytes: clean x/y/z f64, range f32, object id u32, ring u16, return type u8, azimuth f32).
const RETURN_TYPE: usize = 36 + 24 + 4 + 4 + 2;

struct Records {
    layout: LasLayout,
    bytes: Vec<u8>,
}

impl Records {
    fn read(path: &Path) -> anyhow::Result<Records> {
        let layout = LasLayout::open(path)?;
        let bytes = std::fs::read(path)?;
        Ok(Records { layout, bytes })
    }
    fn iter(&self) -> impl Iterator<Item = &[u8]> {
        let rl = self.layout.record_len as usize;
        let start = self.layout.offset_to_points as usize;
        self.bytes[start..start + rl * self.layout.n_points as usize].chunks_exact(rl)
    }
    /// Positions (absolute, metres).
    fn positions_f64(&self) -> Vec<[f64; 3]> {
        self.iter()
            .map(|r| self.layout.absolute(xyz_raw(r)))
            .collect()
    }
    /// Positions (absolute, metres) as f32.
    fn positions(&self) -> Vec<Point3> {
        self.iter()
            .map(|r| self.layout.absolute(xyz_raw(r)).map(|v| v as f32))
            .collect()
    }
}

/// Sets every class-7 record to class 1 in an uncompressed LAS file, in place.
fn hide_noise_truth(path: &Path) -> anyhow::Result<()> {
    let mut r = Records::read(path)?;
    let (rl, start, n) = (
        r.layout.record_len as usize,
        r.layout.offset_to_points as usize,
        r.layout.n_points as usize,
    );
    for rec in r.bytes[start..start + rl * n].chunks_exact_mut(rl) {
        if classification(7, rec) == 7 {
            set_classification(7, rec, 1);
        }
    }
    std::fs::write(path, &r.bytes)?;
    Ok(())
}

/// Writes the survey's trajectory for `las` (the simulated run of `frames` sweeps): two
/// samples per sweep, at the GPS times of its first and last return, both at the sweep's
/// pose (the simulator does not move the sensor within a sweep). Returns it parsed.
fn write_trajectory(
    las: &Path,
    sim: &Simulator,
    frames: usize,
    out: &Path,
) -> anyhow::Result<Arc<Trajectory>> {
    let r = Records::read(las)?;
    let off = gpcd::las::trajectory::gps_time_offset(r.layout.format)
        .ok_or_else(|| anyhow::anyhow!("the simulated LAS has no GPS time"))?;
    // point_source_id (bytes 20..22 in formats 6-10) is the sweep's sequence number k + 1.
    let mut span = vec![(f64::INFINITY, f64::NEG_INFINITY); frames];
    for rec in r.iter() {
        let seq = u16::from_le_bytes([rec[20], rec[21]]) as usize;
        let t = gpcd::las::trajectory::gps_time(rec, off);
        if let Some(s) = seq.checked_sub(1).and_then(|k| span.get_mut(k)) {
            *s = (s.0.min(t), s.1.max(t));
        }
    }
    let mut text =
        String::from("# time x y z (replay-data-gen sweeps: pose held during each sweep)\n");
    for (k, &(lo, hi)) in span.iter().enumerate().filter(|(_, s)| s.0 <= s.1) {
        let p = sim.pose(k).translation;
        text.push_str(&format!("{lo:.6} {:.4} {:.4} {:.4}\n", p[0], p[1], p[2]));
        if hi > lo {
            text.push_str(&format!("{hi:.6} {:.4} {:.4} {:.4}\n", p[0], p[1], p[2]));
        }
    }
    std::fs::write(out, &text)?;
    Ok(Arc::new(Trajectory::load(out)?))
}

fn rms(d2: &[f64], keep: impl Fn(usize) -> bool) -> f64 {
    let (s, n) = d2
        .iter()
        .enumerate()
        .filter(|(i, _)| keep(*i))
        .fold((0.0, 0usize), |(s, n), (_, d)| (s + d, n + 1));
    (s / n.max(1) as f64).sqrt()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let frames: usize = args.first().map_or(Ok(10), |a| a.parse())?;
    let seeds: Vec<u64> = if args.len() > 1 {
        args[1..]
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?
    } else {
        vec![1, 2]
    };
    anyhow::ensure!(
        seeds.iter().all(|&s| !(1000..2000).contains(&s)),
        "seeds are held-out (< 1000) or validation (>= 2000); 1000-1999 are training seeds"
    );
    let smoothers: Vec<(String, MethodSpec)> = match std::env::var("GPCD_SMOOTHERS") {
        Ok(v) if v.trim() == "none" => Vec::new(),
        Ok(v) => MethodSpec::parse_list(&v)?,
        Err(_) => MethodSpec::parse_list("bilateral,jet,laplacian")?,
    }
    .into_iter()
    .map(|m| {
        let params: Vec<String> = m.params.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let label = if params.is_empty() {
            m.name.clone()
        } else {
            format!("{}:{}", m.name, params.join(","))
        };
        (label, m)
    })
    .collect();
    let beam_spec =
        MethodSpec::parse(&std::env::var("GPCD_BEAM").unwrap_or_else(|_| "beam".into()))?;
    // The beam method again with each laser's range offset removed (the simulator's `ring`
    // extra dimension; `GPCD_LASER_FIELD=none` leaves the row out).
    let laser_field = match std::env::var("GPCD_LASER_FIELD") {
        Ok(v) if v == "none" => None,
        Ok(v) => Some(v),
        Err(_) => Some("ring".to_string()),
    };
    // GPCD_MAX_MOVE_SIGMAS=inf lifts the displacement bound (default: gpcd clean's, 3 σ).
    let max_move = match std::env::var("GPCD_MAX_MOVE_SIGMAS") {
        Ok(v) if v == "inf" => None,
        Ok(v) => Some(v.parse::<f64>()?),
        Err(_) => Some(gpcd::las::MAX_MOVE_SIGMAS),
    };
    let root = std::env::temp_dir().join(format!("gpcd-street-quality-{}", std::process::id()));
    let cases: [(&str, Option<f64>); 4] = [
        ("vlp16", Some(0.01)),
        ("vlp16", Some(0.03)),
        ("hdl32", Some(0.03)),
        ("hdl64-extras", None),
    ];
    println!(
        "| seed | sensor | σ | points | method | RMS to surface (mm) | × input | façades × | objects × | moved p99 / max (mm) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let mut pr_rows = Vec::new();
    for &seed in &seeds {
        let spec = SceneSpec::load("street")?;
        let scene = spec.build(seed)?;
        let bvh = Bvh::new(&scene.mesh);
        let only = std::env::var("GPCD_CASES").ok();
        for (sensor_name, sigma) in cases.into_iter().filter(|(n, s)| {
            only.as_deref().is_none_or(|o| {
                o.split(',')
                    .any(|c| c == format!("{n}-{}", s.unwrap_or(0.0)))
            })
        }) {
            let mut sensor = SensorSpec::load(sensor_name)?;
            if let Some(s) = sigma {
                sensor = sensor.with_range_sigma(s);
            }
            let noise_model = sensor.noise.clone();
            let sim = Simulator::new(
                &scene,
                sensor,
                SimOptions {
                    seed,
                    start_ns: replay_data_gen::sim::DEFAULT_START_NS,
                    output_frame: OutputFrame::World,
                    trajectory: spec.default_trajectory(),
                },
            )?;
            let dir = root.join(format!("{seed}-{sensor_name}-{}", sigma.unwrap_or(0.0)));
            let formats = Formats {
                native: false,
                pcd: false,
                las: true,
                laz: false,
            };
            run_to_dir(
                &sim,
                &scene,
                frames,
                seed,
                OutputFrame::World,
                formats,
                &dir,
                |_| {},
            )?;
            let input = dir.join("scan.las");
            let trajectory = write_trajectory(&input, &sim, frames, &dir.join("trajectory.txt"))?;
            let truth_records = Records::read(&input)?;
            let return_type: Vec<u8> = truth_records.iter().map(|r| r[RETURN_TYPE]).collect();
            // Mixed returns more than FLOAT_SIGMAS σ of the range noise off their true
            // position ("floating", as in the scan-frame tables): the ones a detector can tell
            // from the surface; the rest lie within a few σ of it (grazing footprints).
            let floating: Vec<bool> = truth_records
                .iter()
                .zip(truth_records.positions_f64())
                .zip(&return_type)
                .map(|((rec, p), &kind)| {
                    let c = clean_position(rec);
                    let off =
                        ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2))
                            .sqrt();
                    let range = rec_range(rec);
                    kind == 1 && off > FLOAT_SIGMAS * noise_model.mu_sigma(range).1
                })
                .collect();
            let noise_truth: Vec<bool> = return_type.iter().map(|&t| t != 0).collect();
            let classes: Vec<u8> = truth_records.iter().map(|r| classification(7, r)).collect();
            drop(truth_records);
            hide_noise_truth(&input)?;
            let noisy = Records::read(&input)?;
            let d2_in = point_to_mesh_dist2(&noisy.positions(), &bvh);
            let n = d2_in.len();
            let normal = |i: usize| !noise_truth[i];
            let rms_in = rms(&d2_in, normal);
            let rms_in_facade = rms(&d2_in, |i| normal(i) && classes[i] == 6);
            let rms_in_objects = rms(&d2_in, |i| normal(i) && classes[i] == 1);
            let sig = sigma.map_or("preset".to_string(), |s| format!("{:.0} mm", s * 1000.0));
            println!(
                "| {seed} | {sensor_name} | {sig} | {n} | input | {:.1} | 1 | 1 | 1 | — |",
                rms_in * 1000.0
            );
            let runs = smoothers
                .iter()
                .map(|(name, spec)| (name.clone(), spec.clone(), None, None))
                .chain([(
                    format!("{} (trajectory)", beam_spec.name),
                    beam_spec.clone(),
                    Some(trajectory.clone()),
                    None,
                )])
                .chain(laser_field.iter().map(|f| {
                    (
                        format!("{} (trajectory, lasers)", beam_spec.name),
                        beam_spec.clone(),
                        Some(trajectory.clone()),
                        Some(f.clone()),
                    )
                }));
            for (name, spec, traj, lasers) in runs {
                // As `gpcd clean --method` runs it (the method's survey defaults first).
                let method = build(&for_surveys(&spec)?)?;
                let out = dir.join("smoothed.las");
                let opts = CleanOptions {
                    max_move_sigmas: max_move,
                    trajectory: traj,
                    laser_field: lasers,
                    ..CleanOptions::default()
                };
                let s = clean_file(&input, &out, method.as_ref(), None, &opts)?;
                let d2 = point_to_mesh_dist2(&Records::read(&out)?.positions(), &bvh);
                let r = rms(&d2, normal);
                println!(
                    "| {seed} | {sensor_name} | {sig} | {n} | {name} | {:.1} | {:.3} | {:.3} | {:.3} | {:.1} / {:.1} |",
                    r * 1000.0,
                    r / rms_in,
                    rms(&d2, |i| normal(i) && classes[i] == 6) / rms_in_facade,
                    rms(&d2, |i| normal(i) && classes[i] == 1) / rms_in_objects,
                    s.p99_displacement * 1000.0,
                    s.max_displacement * 1000.0
                );
            }
            // The default classifier, as `gpcd clean` runs it; the beam method's flags (mixed
            // pixels) with the trajectory, alone and after the default classifier.
            let classifier = build(&MethodSpec::parse("outlier-stat:k=8,alpha=4")?)?;
            let beam = build(&beam_spec)?;
            let flaggers: [(&str, &dyn Denoiser, Option<&dyn Denoiser>, bool); 3] = [
                ("auto", classifier.as_ref(), None, false),
                ("beam", beam.as_ref(), None, true),
                (
                    "auto + beam",
                    beam.as_ref(),
                    Some(classifier.as_ref()),
                    true,
                ),
            ];
            for (label, method, flagger, with_traj) in flaggers {
                let out = dir.join("classified.las");
                let opts = CleanOptions {
                    classify_noise: true,
                    max_move_sigmas: max_move,
                    trajectory: with_traj.then(|| trajectory.clone()),
                    ..CleanOptions::default()
                };
                clean_file(&input, &out, method, flagger, &opts)?;
                let flagged: Vec<bool> = Records::read(&out)?
                    .iter()
                    .map(|r| classification(7, r) == 7)
                    .collect();
                let tp = (0..n).filter(|&i| flagged[i] && noise_truth[i]).count();
                let truth = noise_truth.iter().filter(|&&t| t).count();
                let fl = flagged.iter().filter(|&&f| f).count();
                // Recall per kind: 1 mixed pixels, 2 mirror ghosts.
                let recall_of = |kind: u8| {
                    let of: Vec<usize> = (0..n).filter(|&i| return_type[i] == kind).collect();
                    let hit = of.iter().filter(|&&i| flagged[i]).count();
                    format!("{} ({:.3})", of.len(), hit as f64 / of.len().max(1) as f64)
                };
                let floating_recall = {
                    let of = floating.iter().filter(|&&f| f).count();
                    let hit = (0..n).filter(|&i| floating[i] && flagged[i]).count();
                    format!("{of} ({:.3})", hit as f64 / of.max(1) as f64)
                };
                // Precision of the flags against the mixed pixels alone (what the beam test finds).
                let mixed_tp = (0..n)
                    .filter(|&i| flagged[i] && return_type[i] == 1)
                    .count();
                pr_rows.push(format!(
                "| {seed} | {sensor_name} | {sig} | {label} | {truth} | {} | {floating_recall} | {} | {fl} | {:.3} | {:.3} | {:.3} |",
                recall_of(1),
                recall_of(2),
                tp as f64 / fl.max(1) as f64,
                tp as f64 / truth.max(1) as f64,
                mixed_tp as f64 / fl.max(1) as f64
            ));
            }
            std::fs::remove_dir_all(&dir)?;
        }
    }
    println!();
    println!(
        "| seed | sensor | σ | flags | noise returns | mixed pixels (recall) | floating mixed (recall) | mirror ghosts (recall) | flagged | precision | recall | mixed-pixel precision |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for r in pr_rows {
        println!("{r}");
    }
    Ok(())
}
