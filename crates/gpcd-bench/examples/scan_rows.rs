//! Where the scan method's range error sits: per-row (per-laser) offsets vs the rest.
//!
//! `cargo run --release -p gpcd-bench --example scan_rows -- SCENE:SENSOR SIGMA SEEDS METHOD…`
//! (e.g. `street:vlp16 0.03 2001,2003 gpcd-scan`; use training-split seeds ≥ 2000 for
//! tuning). Prints, per method, the RMS range error to the same beam's true point, the RMS
//! of the per-row mean errors (what a per-laser bias leaves), the RMS after removing each
//! row's mean, the share of the squared error from points off by more than 3 σ, and the RMS
//! range error of the mixed pixels alone (returns averaged across a depth edge; sensors with
//! `mixed_pixels`, e.g. `hdl64-extras`) with their count.
use gpcd_bench::scan::{ScanCase, simulate_case};
use gpcd_denoise::engine::{Engine, EngineConfig};

fn norm(p: &[f32; 3]) -> f64 {
    p.iter().map(|&c| (c as f64).powi(2)).sum::<f64>().sqrt()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 4 {
        return Err("usage: SCENE:SENSOR SIGMA SEEDS METHOD…".into());
    }
    let (scene, sensor) = args[0].split_once(':').ok_or("expected SCENE:SENSOR")?;
    let sigma: f64 = args[1].parse()?;
    let seeds: Vec<u64> = args[2]
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    println!(
        "| method | RMS range err mm | row-mean RMS mm | within-row RMS mm | share > 3σ | mixed pixels: RMS mm (count) |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    let mut methods = vec!["noisy".to_string()];
    methods.extend(args[3..].iter().cloned());
    for m in &methods {
        let (mut ss, mut n, mut between, mut within, mut tail) = (0.0, 0usize, 0.0, 0.0, 0.0);
        let (mut mixed_ss, mut mixed_n) = (0.0, 0usize);
        for &seed in &seeds {
            let case = ScanCase {
                scene: scene.into(),
                sensor: sensor.into(),
                sigma_m: sigma,
                seed,
                frame: 0,
            };
            let f = simulate_case(&case)?;
            let grid = f.grid.as_ref();
            let out = if m == "noisy" {
                f.scan.noisy.clone()
            } else {
                let d = gpcd_model::registry::build(&gpcd_denoise::spec::MethodSpec::parse(m)?)?;
                Engine::run_grid(
                    &*d,
                    &f.scan.noisy,
                    grid.map(|g| g.pos.as_slice()),
                    &EngineConfig::default(),
                )?
                .points
            };
            let rows = grid.map_or(1, |g| g.rows as usize);
            let mut per_row = vec![(0.0f64, 0.0f64, 0usize); rows];
            for (i, (p, t)) in out.iter().zip(&f.scan.clean).enumerate() {
                if !p.iter().chain(t).all(|c| c.is_finite())
                    || f.scan.return_type[i] == replay_data_gen::sim::RETURN_GHOST
                {
                    continue;
                }
                let e = norm(p) - norm(t);
                let row = grid.map_or(0, |g| g.pos[i].row as usize).min(rows - 1);
                per_row[row].0 += e;
                per_row[row].1 += e * e;
                per_row[row].2 += 1;
                ss += e * e;
                n += 1;
                if e.abs() > 3.0 * sigma {
                    tail += e * e;
                }
                if f.scan.return_type[i] == replay_data_gen::sim::RETURN_MIXED {
                    mixed_ss += e * e;
                    mixed_n += 1;
                }
            }
            if std::env::var_os("SCAN_ROWS_VERBOSE").is_some() {
                let line: Vec<String> = per_row
                    .iter()
                    .map(|&(s, _, k)| format!("{:.0}", 1e3 * s / k.max(1) as f64))
                    .collect();
                println!("{m} seed {seed} row means mm: {}", line.join(" "));
            }
            for (s, s2, k) in per_row {
                if k > 0 {
                    let mean = s / k as f64;
                    between += mean * mean * k as f64;
                    within += s2 - mean * mean * k as f64;
                }
            }
        }
        let r = |v: f64| 1e3 * (v / n.max(1) as f64).sqrt();
        println!(
            "| {m} | {:.2} | {:.2} | {:.2} | {:.3} | {:.1} ({mixed_n}) |",
            r(ss),
            r(between),
            r(within),
            tail / ss.max(1e-30),
            1e3 * (mixed_ss / mixed_n.max(1) as f64).sqrt(),
        );
    }
    Ok(())
}
