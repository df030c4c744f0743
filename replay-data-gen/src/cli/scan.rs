//! `replay-data-gen scan`: simulate a sensor along a trajectory through a scene.

use anyhow::Context;
use replay_data_gen::output::{Formats, run_to_dir};
use replay_data_gen::sim::{DEFAULT_START_NS, OutputFrame, SimOptions, Simulator};
use replay_data_gen::{SceneSpec, SensorSpec};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Scene: a built-in name (street, street-small, objects, bunny-turntable) or a scene TOML.
    #[arg(long, default_value = "street")]
    scene: String,
    /// Sensor: a built-in preset (hdl64, hdl64-extras, hdl32, vlp16, hokuyo, tof, kinect) or a TOML.
    #[arg(long, default_value = "hdl64")]
    sensor: String,
    /// Number of frames (the sensor moves along the scene's trajectory between frames).
    #[arg(long, default_value_t = 10)]
    frames: usize,
    /// Seed of the procedural scene and of every noise draw (same seed, same output).
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Output folder (created if missing).
    #[arg(short, long)]
    out: PathBuf,
    /// Comma-separated output formats: native, pcd, las, laz.
    #[arg(long, default_value = "native")]
    formats: String,
    /// Coordinate frame of the points: world (lines up with scene.ply) or sensor.
    #[arg(long, value_enum, default_value = "world")]
    frame: FrameArg,
    /// Stamp of frame 0, ns since the Unix epoch (default: a fixed 2023-11-14 instant, so
    /// output is reproducible).
    #[arg(long, default_value_t = DEFAULT_START_NS)]
    start_ns: i64,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum FrameArg {
    World,
    Sensor,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if a.frames == 0 {
        anyhow::bail!("--frames must be at least 1");
    }
    let formats = Formats::parse(&a.formats)?;
    let spec = SceneSpec::load(&a.scene)?;
    let sensor = SensorSpec::load(&a.sensor)?;
    let t = Instant::now();
    let scene = spec.build(a.seed).context("building the scene")?;
    let build_s = t.elapsed().as_secs_f64();
    let output_frame = match a.frame {
        FrameArg::World => OutputFrame::World,
        FrameArg::Sensor => OutputFrame::Sensor,
    };
    let opts = SimOptions {
        seed: a.seed,
        start_ns: a.start_ns,
        output_frame,
        trajectory: spec.default_trajectory(),
    };
    let sim = Simulator::new(&scene, sensor, opts)?;
    let bar = gpcd_core::util::progress::bar(a.frames as u64, "frames");
    let summary = run_to_dir(
        &sim,
        &scene,
        a.frames,
        a.seed,
        output_frame,
        formats,
        &a.out,
        |done| bar.set_position(done as u64),
    )
    .with_context(|| format!("writing {}", a.out.display()))?;
    bar.finish_and_clear();
    let pts: Vec<usize> = summary.frames.iter().map(|f| f.returns).collect();
    let mean = pts.iter().sum::<usize>() as f64 / pts.len() as f64;
    eprintln!(
        "{} frames of {} over {} ({} triangles, built in {:.2} s) -> {}",
        a.frames,
        sim.sensor().name,
        scene.name,
        scene.triangles(),
        build_s,
        a.out.display()
    );
    eprintln!(
        "returns per frame: mean {:.0}, min {}, max {} of {} rays; simulate {:.3} s/frame, write {:.3} s/frame",
        mean,
        pts.iter().min().copied().unwrap_or(0),
        pts.iter().max().copied().unwrap_or(0),
        sim.rays().len(),
        summary.simulate_s / a.frames as f64,
        summary.write_s / a.frames as f64
    );
    Ok(())
}
