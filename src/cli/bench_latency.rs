//! `gpcd bench-latency`: replays LiDAR-class frames at a fixed rate through the real daemon
//! pipeline over loopback zenoh and reports end-to-end latency, drops and deadline cuts.

use anyhow::{Context, bail};
use gpcd::bench::latency::{self, LatencyBenchConfig};
use gpcd::bench::scan::SensorClass;
use gpcd::daemon::config::{FrameModeName, StreamConfig};
use gpcd::denoise::registry::MethodSpec;

/// Replay frames at --rate Hz for --seconds per (method, sensor class) through an in-process
/// daemon (embedded zenoh peers on 127.0.0.1, multicast off) and print p50/p90/p99/max
/// end-to-end latency (publication → denoised frame received, ms), planned (stale) and
/// unplanned drops, and deadline-cut frames, as a Markdown table.
///
/// Frames are synthetic ring-structured scans (ground, wall, poles; range noise --noise m):
/// vlp16 = 16 × 1800 = 28 800 points, hdl32e = 32 × 2170 = 69 440, hdl64e = 64 × 2048 = 131 072.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Sensor classes, comma-separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "vlp16,hdl32e,hdl64e"
    )]
    pub classes: Vec<SensorClass>,
    /// Method as `name[:key=value,...]` (repeatable), e.g. `laplacian:k=4,iterations=3`.
    #[arg(long = "method", default_value = "laplacian:k=4,iterations=3")]
    pub methods: Vec<String>,
    /// Measured seconds per configuration (the issue asks for ≥ 30).
    #[arg(long, default_value_t = 30.0)]
    pub seconds: f64,
    /// Warm-up seconds per configuration, not measured.
    #[arg(long, default_value_t = 3.0)]
    pub warmup: f64,
    /// Frames per second.
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// Per-frame deadline, ms.
    #[arg(long, default_value_t = 100.0)]
    pub deadline_ms: f64,
    /// Input queue depth (latest wins).
    #[arg(long, default_value_t = 1)]
    pub queue_depth: usize,
    /// Fallback method for the last degradation level (`name[:key=value,...]`).
    #[arg(long)]
    pub fallback: Option<String>,
    /// Tile frame: tile-unit-sphere, cloud-unit-sphere or metric (needs --units-per-model-unit).
    #[arg(long, value_enum, default_value = "tile-unit-sphere")]
    pub frame_mode: FrameModeArg,
    /// Metres per model unit for --frame-mode metric.
    #[arg(long)]
    pub units_per_model_unit: Option<f64>,
    /// Owned points per tile (default: the method's).
    #[arg(long)]
    pub max_owned: Option<usize>,
    /// Halo fraction of the tile extent (config/daemon.toml's LiDAR value).
    #[arg(long, default_value_t = 0.05)]
    pub halo: f32,
    /// Range noise of the synthetic scans, metres.
    #[arg(long, default_value_t = 0.03)]
    pub noise: f64,
    /// Distinct frames generated per class (cycled).
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// Compute threads of the daemon (0 = all cores; the global --threads does not apply).
    #[arg(long, default_value_t = 0)]
    pub compute_threads: usize,
    /// Seed of the synthetic scans.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print the rows as JSON lines instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// Tile frame names (clap mirror of the config's `frame_mode`).
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum FrameModeArg {
    TileUnitSphere,
    CloudUnitSphere,
    Metric,
}

/// Parses `name[:key=value,...]`.
fn method_spec(s: &str) -> anyhow::Result<MethodSpec> {
    let (name, rest) = s.split_once(':').unwrap_or((s, ""));
    if name.is_empty() {
        bail!("method {s:?} has no name");
    }
    let mut params = Vec::new();
    for kv in rest.split(',').filter(|x| !x.is_empty()) {
        let Some((k, v)) = kv.split_once('=') else {
            bail!("method parameter {kv:?} in {s:?} is not key=value");
        };
        params.push((k.trim().to_string(), v.trim().to_string()));
    }
    Ok(MethodSpec {
        name: name.to_string(),
        weights: None,
        params,
    })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let methods = args
        .methods
        .iter()
        .map(|m| method_spec(m))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut stream = StreamConfig {
        deadline_ms: args.deadline_ms,
        queue_depth: args.queue_depth,
        frame_mode: match args.frame_mode {
            FrameModeArg::TileUnitSphere => FrameModeName::TileUnitSphere,
            FrameModeArg::CloudUnitSphere => FrameModeName::CloudUnitSphere,
            FrameModeArg::Metric => FrameModeName::Metric,
        },
        units_per_model_unit: args.units_per_model_unit,
        max_owned: args.max_owned,
        halo: Some(args.halo),
        ..StreamConfig::native("bench", "bench/raw", "bench/out")
    };
    if let Some(f) = &args.fallback {
        let f = method_spec(f)?;
        stream.fallback_method = Some(f.name);
        stream.fallback_params = f
            .params
            .into_iter()
            .map(|(k, v)| (k, toml::Value::String(v)))
            .collect();
    }
    // Validate the stream template exactly as the daemon will.
    let probe = gpcd::daemon::DaemonConfig {
        streams: vec![StreamConfig {
            method: methods.first().map(|m| m.name.clone()).unwrap_or_default(),
            ..stream.clone()
        }],
        ..Default::default()
    };
    probe.validate().context("bench stream settings")?;
    let cfg = LatencyBenchConfig {
        classes: args.classes.clone(),
        methods,
        seconds: args.seconds,
        warmup_s: args.warmup,
        rate_hz: args.rate,
        noise_m: args.noise,
        distinct_frames: args.frames.max(1),
        stream,
        compute_threads: args.compute_threads,
        seed: args.seed,
    };
    let total = cfg.methods.len() * cfg.classes.len();
    eprintln!(
        "bench-latency: {total} configuration(s) × {:.0} s (+{:.0} s warm-up) at {} Hz",
        cfg.seconds, cfg.warmup_s, cfg.rate_hz
    );
    let rows = latency::run(&cfg, |r| {
        if args.json {
            println!("{}", serde_json::to_string(r).unwrap_or_default());
        } else {
            eprintln!(
                "  {} {}: p50 {:.1} ms p99 {:.1} ms, {} sent, {} stale, {} unplanned, {} cut",
                r.method,
                r.class,
                r.p50_ms,
                r.p99_ms,
                r.sent,
                r.dropped_stale,
                r.unplanned_drops,
                r.deadline_cut
            );
        }
    })?;
    if !args.json {
        let cmd: Vec<String> = std::env::args().collect();
        println!("{}", latency::markdown(&rows));
        println!("Command: `{}`", cmd.join(" "));
    }
    Ok(())
}
