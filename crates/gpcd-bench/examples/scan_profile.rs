//! Repeats the shipped scan method on one simulated frame, for profilers (`perf record`).
//!
//! `cargo run --release -p gpcd-bench --example scan_profile -- [sensor] [repeats] [method]`
//! (defaults: hdl64, 50, gpcd-scan); prints the mean and minimum seconds per frame, and the
//! CPU time per frame of all the process's threads (Linux: from the scheduler's per-thread
//! counters, so other load on the machine does not count; A/B comparisons on a busy
//! machine use this one).
use gpcd_bench::scan::{ScanCase, simulate_case};
use gpcd_denoise::engine::{Engine, EngineConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let sensor = args.first().map_or("hdl64", String::as_str);
    let repeats: usize = args.get(1).map_or(Ok(50), |s| s.parse())?;
    let method = args.get(2).map_or("gpcd-scan", String::as_str);
    let case = ScanCase {
        scene: "street".into(),
        sensor: sensor.into(),
        sigma_m: 0.01,
        seed: 1,
        frame: 0,
    };
    let frame = simulate_case(&case)?;
    let spec = gpcd_denoise::spec::MethodSpec::parse(method)?;
    let d = gpcd_model::registry::build(&spec)?;
    let grid = frame.grid.as_ref().map(|g| g.pos.as_slice());
    // GPCD_PROFILE_IDLE_MS: idle between frames, as a 10 Hz stream leaves the cores.
    let idle: u64 = std::env::var("GPCD_PROFILE_IDLE_MS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let mut times = Vec::with_capacity(repeats);
    let mut cpu_ns = 0.0;
    for _ in 0..repeats {
        if std::env::var_os("GPCD_PROFILE_SPIN").is_some() {
            let t = std::time::Instant::now();
            while t.elapsed() < std::time::Duration::from_millis(idle) {
                std::hint::spin_loop();
            }
        } else {
            std::thread::sleep(std::time::Duration::from_millis(idle));
        }
        let warm: u64 = std::env::var("GPCD_PROFILE_PREWARM_MS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(0);
        if warm > 0 {
            rayon::broadcast(|_| {
                let t = std::time::Instant::now();
                while t.elapsed() < std::time::Duration::from_millis(warm) {
                    std::hint::spin_loop();
                }
            });
        }
        let c = process_cpu_ns();
        let t = std::time::Instant::now();
        let out = Engine::run_grid(&*d, &frame.scan.noisy, grid, &EngineConfig::default())?;
        times.push(t.elapsed().as_secs_f64());
        cpu_ns += process_cpu_ns() - c;
        std::hint::black_box(out);
    }
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let min = times.iter().copied().fold(f64::INFINITY, f64::min);
    eprintln!(
        "{sensor} {method}: {} points, mean {:.2} ms, min {:.2} ms, CPU {:.2} ms per frame over {repeats}",
        frame.scan.noisy.len(),
        mean * 1e3,
        min * 1e3,
        cpu_ns / 1e6 / repeats.max(1) as f64
    );
    Ok(())
}

/// Nanoseconds on CPU of every thread of this process (0 where /proc is not there).
fn process_cpu_ns() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    tasks
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .sum()
}
