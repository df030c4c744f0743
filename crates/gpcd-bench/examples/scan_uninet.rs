//! What the tangential UniNet pass would do to a frame the scan model keeps on its beams
//! (LiDAR sweeps, organised images), or to an accumulated map: gpcd-scan as shipped, then
//! the pass forced on its output, measured like `gpcd bench-scan --shape` (RMS to the
//! surface and to each point's true position, uniformity, Chamfer).
//!
//! `cargo run --release -p gpcd-bench --example scan_uninet -- SCENE:SENSOR SIGMA SEEDS [STEP PASSES BOUND [FRAMES]]`
//! (e.g. `street:vlp16 0.01 2001`; training-split seeds ≥ 2000 for tuning). FRAMES > 1:
//! frames 0..FRAMES, each denoised in its sensor frame, merged in the world frame (a map),
//! then the pass on the map.
use gpcd_bench::scan::{ScanCase, measured, simulate_case, uniformity_and_chamfer};
use gpcd_core::geometry::Point3;
use gpcd_denoise::StepControl;
use gpcd_denoise::engine::{Engine, EngineConfig};
use gpcd_model::scan::uniform::TangentialUniNet;
use std::path::Path;
use std::sync::Arc;

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), d| (s + d * d, n + 1));
    (s / n.max(1) as f64).sqrt() * 1e3
}

fn dist(a: Point3, b: Point3) -> f64 {
    (0..3)
        .map(|k| ((a[k] - b[k]) as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        return Err("usage: SCENE:SENSOR SIGMA SEEDS [STEP PASSES BOUND [FRAMES]]".into());
    }
    let (scene, sensor) = args[0].split_once(':').ok_or("expected SCENE:SENSOR")?;
    let sigma: f64 = args[1].parse()?;
    let num = |i: usize, d: f32| args.get(i).map_or(Ok(d), |s| s.parse::<f32>());
    let (step, passes, bound) = (num(3, 1.0)?, num(4, 1.0)? as usize, num(5, 0.5)?);
    let frames = num(6, 1.0)? as usize;
    let p = Path::new(gpcd_model::scan::UNINET_WEIGHTS);
    let net = gpcd_model::uninet::UniNet::from_file(&gpcd_model::params::TensorFile::read(p)?, p)?;
    let pass = TangentialUniNet::new(Arc::new(net), step, passes, bound)?;
    let scan = gpcd_model::registry::build(&gpcd_denoise::spec::MethodSpec::parse("gpcd-scan")?)?;
    println!("| seed | output | points | RMS surface mm | RMS true point mm | Uni ×10³ | CD mm² |");
    println!("|---|---|---:|---:|---:|---:|---:|");
    for seed in args[2].split(',').map(str::parse::<u64>) {
        let seed = seed?;
        // Measured points of every frame in the world frame: output, clean; and the scene.
        let (mut out, mut clean, mut built) = (Vec::new(), Vec::new(), None);
        for frame in 0..frames.max(1) {
            let case = ScanCase {
                frame,
                ..ScanCase::first_frame(scene, sensor, sigma, seed)
            };
            let f = simulate_case(&case)?;
            let grid = f.grid.as_ref().map(|g| g.pos.as_slice());
            let o = Engine::run_grid(&*scan, &f.scan.noisy, grid, &EngineConfig::default())?;
            // One frame stays in the sensor frame (the pass runs where gpcd-scan ran).
            let to = |q: Point3| {
                if frames > 1 {
                    f.scan.pose.apply_f32(q)
                } else {
                    q
                }
            };
            for i in measured(&f.scan, &o.points) {
                out.push(to(o.points[i]));
                clean.push(to(f.scan.clean[i]));
            }
            let pose = if frames > 1 { None } else { Some(f.scan.pose) };
            built.get_or_insert((f.scene, pose));
        }
        let (world, pose) = built.ok_or("no frame")?;
        let mut moved = out.clone();
        pass.apply(&mut moved, None, &StepControl::UNLIMITED)?;
        let label = if frames > 1 {
            format!("map of {frames} frames: ")
        } else {
            String::new()
        };
        for (name, o) in [("gpcd-scan", &out), ("gpcd-scan + forced UniNet", &moved)] {
            let surf = rms(o.iter().map(|&q| {
                let w = pose.map_or(q, |p| p.apply_f32(q));
                world.bvh.closest(w).map_or(f64::NAN, |h| h.dist2.sqrt())
            }));
            let truth = rms(o.iter().zip(&clean).map(|(&a, &b)| dist(a, b)));
            let (u, cd) = uniformity_and_chamfer(o, &clean)?;
            println!(
                "| {seed} | {label}{name} | {} | {surf:.2} | {truth:.2} | {:.3} | {cd:.2} |",
                o.len(),
                u * 1e3
            );
        }
    }
    Ok(())
}
