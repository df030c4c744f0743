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
//! Held-out seeds (< 1000) only: this measures, nothing is tuned on it.
//! `GPCD_MAX_MOVE_SIGMAS` (a number or `inf`) overrides the displacement bound.
//!
//! ```sh
//! cargo run --release --example las_street_quality -- [FRAMES] [SEED...]
//! ```

use gpcd::geometry::Point3;
use gpcd::geometry::bvh::Bvh;
use gpcd::las::format::{LasLayout, classification, set_classification, xyz_raw};
use gpcd::las::{CleanOptions, clean_file};
use gpcd::metrics::p2m::point_to_mesh_dist2;
use gpcd::model::registry::{MethodSpec, build};
use replay_data_gen::output::{Formats, run_to_dir};
use replay_data_gen::{OutputFrame, SceneSpec, SensorSpec, SimOptions, Simulator};
use std::path::Path;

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
        seeds.iter().all(|&s| s < 1000),
        "evaluation seeds are the held-out ones (< 1000)"
    );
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
    let smoothers = ["bilateral", "jet", "laplacian"];
    println!(
        "| seed | sensor | σ | points | method | RMS to surface (mm) | × input | façades × | objects × | moved p99 / max (mm) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let mut pr_rows = Vec::new();
    for &seed in &seeds {
        let spec = SceneSpec::load("street")?;
        let scene = spec.build(seed)?;
        let bvh = Bvh::new(&scene.mesh);
        for (sensor_name, sigma) in cases {
            let mut sensor = SensorSpec::load(sensor_name)?;
            if let Some(s) = sigma {
                sensor = sensor.with_range_sigma(s);
            }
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
            let truth_records = Records::read(&input)?;
            let return_type: Vec<u8> = truth_records.iter().map(|r| r[RETURN_TYPE]).collect();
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
            for name in smoothers {
                let method = build(&MethodSpec::named(name))?;
                let out = dir.join(format!("{name}.las"));
                let opts = CleanOptions {
                    max_move_sigmas: max_move,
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
            // The default classifier, as `gpcd clean` runs it.
            let method = build(&MethodSpec::parse("outlier-stat:k=8,alpha=4")?)?;
            let out = dir.join("auto.las");
            let opts = CleanOptions {
                classify_noise: true,
                max_move_sigmas: None,
                ..CleanOptions::default()
            };
            clean_file(&input, &out, method.as_ref(), None, &opts)?;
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
            pr_rows.push(format!(
                "| {seed} | {sensor_name} | {sig} | {truth} | {} | {} | {fl} | {:.3} | {:.3} |",
                recall_of(1),
                recall_of(2),
                tp as f64 / fl.max(1) as f64,
                tp as f64 / truth.max(1) as f64
            ));
            std::fs::remove_dir_all(&dir)?;
        }
    }
    println!();
    println!(
        "| seed | sensor | σ | noise returns | mixed pixels (recall) | mirror ghosts (recall) | flagged | precision | recall |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in pr_rows {
        println!("{r}");
    }
    Ok(())
}
