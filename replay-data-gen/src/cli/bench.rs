//! `replay-data-gen bench`: BVH build time, one frame's worth of bare ray casts (first hit
//! only), and one fully simulated frame (noise, drop rule, assembly), best and median of N.

use rayon::prelude::*;
use replay_data_gen::pose::to32;
use replay_data_gen::sim::{DEFAULT_START_NS, OutputFrame, SimOptions, Simulator};
use replay_data_gen::{SceneSpec, SensorSpec};
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Scene (built-in name or TOML).
    #[arg(long, default_value = "street")]
    scene: String,
    /// Sensor (built-in preset or TOML).
    #[arg(long, default_value = "hdl64")]
    sensor: String,
    /// Seed of the scene.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Repetitions of each timed step.
    #[arg(long, default_value_t = 5)]
    repeat: usize,
}

/// Process CPU time (user + system) in seconds, from /proc/self/stat (Linux; 0 elsewhere).
/// The machine may be shared: wall time alone over-states the cost when cores are busy.
fn cpu_s() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let Some(rest) = s.rfind(')').map(|i| &s[i + 2..]) else {
        return 0.0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn stats(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[0], v[v.len() / 2])
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let repeat = a.repeat.max(1);
    let spec = SceneSpec::load(&a.scene)?;
    let sensor = SensorSpec::load(&a.sensor)?;
    let t = Instant::now();
    let scene = spec.build(a.seed)?;
    let build = t.elapsed().as_secs_f64();
    let opts = SimOptions {
        seed: a.seed,
        start_ns: DEFAULT_START_NS,
        output_frame: OutputFrame::World,
        trajectory: spec.default_trajectory(),
    };
    let sim = Simulator::new(&scene, sensor, opts)?;
    let pose = sim.pose(0);
    let o = to32(pose.translation);
    let dirs: Vec<[f32; 3]> = sim
        .rays()
        .dirs
        .iter()
        .map(|d| to32(pose.rotate(*d)))
        .collect();
    let max_r = sim.sensor().max_range() as f32;
    let mut cast = Vec::new();
    let mut hits = 0;
    let c0 = cpu_s();
    for _ in 0..repeat {
        let t = Instant::now();
        hits = dirs
            .par_iter()
            .with_min_len(256)
            .filter(|d| scene.bvh.intersect(o, **d, max_r).is_some())
            .count();
        cast.push(t.elapsed().as_secs_f64());
    }
    let cast_cpu = (cpu_s() - c0) / repeat as f64;
    let mut full = Vec::new();
    let mut returns = 0;
    let c0 = cpu_s();
    for _ in 0..repeat {
        let t = Instant::now();
        returns = sim.scan(0)?.returns();
        full.push(t.elapsed().as_secs_f64());
    }
    let full_cpu = (cpu_s() - c0) / repeat as f64;
    let (cb, cm) = stats(cast);
    let (fb, fm) = stats(full);
    println!(
        "scene {} (seed {}): {} triangles, {} objects; BVH build {:.3} s (scene build incl. BVH)",
        scene.name,
        a.seed,
        scene.triangles(),
        scene.objects.len(),
        build
    );
    println!(
        "sensor {}: {} rays/frame, threads {}",
        sim.sensor().name,
        dirs.len(),
        rayon::current_num_threads()
    );
    println!(
        "ray cast (first hit)   wall best {:.4} s  median {:.4} s  ({:.2} Mrays/s best); CPU {:.4} s/frame; {} hits",
        cb,
        cm,
        dirs.len() as f64 / cb / 1e6,
        cast_cpu,
        hits
    );
    println!(
        "full frame (sim.scan)  wall best {:.4} s  median {:.4} s; CPU {:.4} s/frame; {} returns",
        fb, fm, full_cpu, returns
    );
    Ok(())
}
