//! What the tangential UniNet pass would do to a frame the scan model keeps on its beams
//! (LiDAR sweeps, organised images): gpcd-scan as shipped, then the pass forced on its
//! output, measured like `gpcd bench-scan --shape` (RMS to the surface and to each point's
//! true position on its beam, uniformity, Chamfer).
//!
//! `cargo run --release -p gpcd-bench --example scan_uninet -- SCENE:SENSOR SIGMA SEEDS [STEP PASSES BOUND]`
//! (e.g. `street:vlp16 0.01 2001`; training-split seeds ≥ 2000 for tuning).
use gpcd_bench::scan::{ScanCase, measure, shape_metrics, simulate_case};
use gpcd_denoise::StepControl;
use gpcd_denoise::engine::{Engine, EngineConfig};
use gpcd_model::scan::uniform::TangentialUniNet;
use std::path::Path;
use std::sync::Arc;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        return Err("usage: SCENE:SENSOR SIGMA SEEDS [STEP PASSES BOUND]".into());
    }
    let (scene, sensor) = args[0].split_once(':').ok_or("expected SCENE:SENSOR")?;
    let sigma: f64 = args[1].parse()?;
    let num = |i: usize, d: f32| args.get(i).map_or(Ok(d), |s| s.parse::<f32>());
    let (step, passes, bound) = (num(3, 1.0)?, num(4, 1.0)? as usize, num(5, 0.5)?);
    let p = Path::new(gpcd_model::scan::UNINET_WEIGHTS);
    let net = gpcd_model::uninet::UniNet::from_file(&gpcd_model::params::TensorFile::read(p)?, p)?;
    let pass = TangentialUniNet::new(Arc::new(net), step, passes, bound)?;
    let scan = gpcd_model::registry::build(&gpcd_denoise::spec::MethodSpec::parse("gpcd-scan")?)?;
    println!("| seed | output | RMS surface mm | RMS true point mm | Uni ×10³ | CD mm² |");
    println!("|---|---|---:|---:|---:|---:|");
    for seed in args[2].split(',').map(str::parse::<u64>) {
        let seed = seed?;
        let f = simulate_case(&ScanCase::first_frame(scene, sensor, sigma, seed))?;
        let grid = f.grid.as_ref().map(|g| g.pos.as_slice());
        let out = Engine::run_grid(&*scan, &f.scan.noisy, grid, &EngineConfig::default())?.points;
        let mut moved = out.clone();
        let movable: Vec<bool> = moved
            .iter()
            .map(|p| p.iter().all(|c| c.is_finite()) && p.iter().any(|&c| c != 0.0))
            .collect();
        pass.apply(&mut moved, Some(&movable), &StepControl::UNLIMITED)?;
        for (name, o) in [("gpcd-scan", &out), ("gpcd-scan + forced UniNet", &moved)] {
            let (_, rs, rt, ..) = measure(&f, o);
            let (u, cd) = shape_metrics(&f, o)?;
            println!(
                "| {seed} | {name} | {rs:.2} | {rt:.2} | {:.3} | {cd:.2} |",
                u * 1e3
            );
        }
    }
    Ok(())
}
