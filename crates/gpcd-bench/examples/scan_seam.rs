//! The scan method's error at the ±180° seam of full sweeps, with range-image windows that
//! continue across it (`wrap=true`, the default) and that stop there (`wrap=false`).
//!
//! `cargo run --release -p gpcd-bench --example scan_seam -- [seeds]` (default 1,2: held
//! out); prints, per sensor and σ, the RMS distance to the true point of the points within
//! 8 columns of the seam, and of all points.
use gpcd_bench::scan::{ScanCase, simulate_case};
use gpcd_denoise::engine::{Engine, EngineConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let seeds: Vec<u64> = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "1,2".into())
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    println!(
        "| sensor | σ mm | points at the seam | wrap=false seam / all mm | wrap=true seam / all mm |"
    );
    println!("|---|---:|---:|---:|---:|");
    for sensor in ["vlp16", "hdl32", "hdl64"] {
        for sigma in [0.01, 0.03] {
            let mut sums = [[0.0f64; 2]; 2];
            let mut counts = [0usize; 2];
            for &seed in &seeds {
                let case = ScanCase {
                    scene: "street".into(),
                    sensor: sensor.into(),
                    sigma_m: sigma,
                    seed,
                    frame: 0,
                };
                let f = simulate_case(&case)?;
                let Some(grid) = f.grid.as_ref() else {
                    continue;
                };
                let near = |i: usize| {
                    let c = grid.pos[i].col as i64;
                    grid.pos[i].is_some() && (c < 8 || c >= grid.cols as i64 - 8)
                };
                for (k, wrap) in ["false", "true"].iter().enumerate() {
                    let spec =
                        gpcd_denoise::spec::MethodSpec::parse(&format!("gpcd-scan:wrap={wrap}"))?;
                    let d = gpcd_model::registry::build(&spec)?;
                    let out = Engine::run_grid(
                        &*d,
                        &f.scan.noisy,
                        Some(&grid.pos),
                        &EngineConfig::default(),
                    )?;
                    for (i, (p, t)) in out.points.iter().zip(&f.scan.clean).enumerate() {
                        if !p.iter().chain(t).all(|c| c.is_finite()) {
                            continue;
                        }
                        let e2 = (0..3).map(|a| ((p[a] - t[a]) as f64).powi(2)).sum::<f64>();
                        sums[k][1] += e2;
                        if near(i) {
                            sums[k][0] += e2;
                        }
                        if k == 0 {
                            counts[1] += 1;
                            counts[0] += usize::from(near(i));
                        }
                    }
                }
            }
            let rms = |s: f64, n: usize| 1e3 * (s / n.max(1) as f64).sqrt();
            println!(
                "| {sensor} | {:.0} | {} | {:.2} / {:.2} | {:.2} / {:.2} |",
                sigma * 1e3,
                counts[0],
                rms(sums[0][0], counts[0]),
                rms(sums[0][1], counts[1]),
                rms(sums[1][0], counts[0]),
                rms(sums[1][1], counts[1]),
            );
        }
    }
    Ok(())
}
