//! `gpcd bench-latency`: replays LiDAR-class frames at a fixed rate through the real daemon
//! pipeline over loopback zenoh and reports end-to-end latency, drops and deadline cuts.

use anyhow::Context;
use gpcd::bench::latency::{self, FrameSet, LatencyBenchConfig};
use gpcd::daemon::config::{FrameModeName, StreamConfig};
use gpcd::denoise::MethodSpec;
use replay_data_gen::analytic::SensorClass;

/// Replay frames at --rate Hz for --seconds per (method, sensor class) through an in-process
/// daemon (embedded zenoh peers on 127.0.0.1, multicast off) and print p50/p90/p99/max
/// end-to-end latency (publication → denoised frame received, ms), planned (stale) and
/// unplanned drops, and deadline-cut frames, as a Markdown table.
///
/// Frames: --replay folders of native frames (e.g. simulated with
/// `replay-data-gen scan --sensor hdl64 --formats native -o DIR`), one sensor class each;
/// without --replay, synthetic ring-structured scans (ground, wall, poles; range noise
/// --noise m): vlp16 = 16 × 1800 = 28 800 points, hdl32e = 32 × 2170 = 69 440,
/// hdl64e = 64 × 2048 = 131 072.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Folder of native frames (`*.gpcf`, label from its meta.json), repeatable.
    #[arg(long)]
    pub replay: Vec<std::path::PathBuf>,
    /// Synthetic sensor classes when no --replay is given, comma-separated.
    #[arg(
        long,
        value_parser = super::common::named::<SensorClass>(),
        value_delimiter = ',',
        default_value = "vlp16,hdl32e,hdl64e"
    )]
    pub classes: Vec<SensorClass>,
    /// Method as `name[:key=value,...]` (repeatable), e.g. `laplacian:k=4,iterations=3`;
    /// the default is the shipped config/daemon.toml method.
    #[arg(long = "method", default_value = "gpcd-scan:steps=1")]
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
    /// Stream setting `warm_ahead_ms`: compute threads spin this long before each frame is
    /// due (0 = off; the default is the shipped config/daemon.toml value).
    #[arg(long, default_value_t = 10.0)]
    pub warm_ahead_ms: f64,
    /// Compute threads of the daemon (0 = all cores; the global --threads does not apply).
    #[arg(long, default_value_t = 0)]
    pub compute_threads: usize,
    /// Stream setting `congestion_control` of the daemon's output: `drop` (the shipped
    /// default: shed a frame when the link is congested) or `block` (wait: no loss after the
    /// daemon, a slow subscriber delays the stream).
    #[arg(long, value_enum, default_value_t = CongestionArg::Drop)]
    pub congestion: CongestionArg,
    /// Seed of the synthetic scans.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write `latency.png` into this folder: a histogram of end-to-end latency (ms) per
    /// method and sensor class, with P50/P99 marked.
    #[arg(long)]
    pub figures: Option<std::path::PathBuf>,
    /// Print the rows as JSON lines instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// Output congestion control (clap mirror of the config's `congestion_control`).
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum CongestionArg {
    Drop,
    Block,
}

/// Tile frame names (clap mirror of the config's `frame_mode`).
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum FrameModeArg {
    TileUnitSphere,
    CloudUnitSphere,
    Metric,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let methods = args
        .methods
        .iter()
        .map(|m| MethodSpec::parse(m))
        .collect::<gpcd::Result<Vec<_>>>()?;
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
        warm_ahead_ms: args.warm_ahead_ms,
        congestion_control: match args.congestion {
            CongestionArg::Drop => gpcd::daemon::config::Congestion::Drop,
            CongestionArg::Block => gpcd::daemon::config::Congestion::Block,
        },
        ..StreamConfig::native("bench", "bench/raw", "bench/out")
    };
    if let Some(f) = &args.fallback {
        let f = MethodSpec::parse(f)?;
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
    let sets = if args.replay.is_empty() {
        args.classes
            .iter()
            .map(|&c| FrameSet::synthetic(c, args.frames.max(1), args.noise, args.seed))
            .collect::<gpcd::Result<Vec<_>>>()?
    } else {
        args.replay
            .iter()
            .map(|d| FrameSet::from_dir(d))
            .collect::<gpcd::Result<Vec<_>>>()?
    };
    for s in &sets {
        eprintln!(
            "frames {}: {} points/frame, {}",
            s.label,
            s.points(),
            s.source
        );
    }
    let cfg = LatencyBenchConfig {
        sets,
        methods,
        seconds: args.seconds,
        warmup_s: args.warmup,
        rate_hz: args.rate,
        stream,
        compute_threads: args.compute_threads,
    };
    let total = cfg.methods.len() * cfg.sets.len();
    eprintln!(
        "bench-latency: {total} configuration(s) × {:.0} s (+{:.0} s warm-up) at {} Hz",
        cfg.seconds, cfg.warmup_s, cfg.rate_hz
    );
    let rows = latency::run(&cfg, |r| {
        if args.json {
            println!("{}", serde_json::to_string(r).unwrap_or_default());
        } else {
            eprintln!(
                "  {} {}: p50 {:.1} ms p99 {:.1} ms, {} sent, {} stale, {} unplanned \
                 ({} never reached the daemon, of which it counted {} as sequence gaps; \
                 {} published but not received), {} cut",
                r.method,
                r.class,
                r.p50_ms,
                r.p99_ms,
                r.sent,
                r.dropped_stale,
                r.unplanned_drops,
                r.lost_before_daemon,
                r.seq_gaps,
                r.lost_after_daemon,
                r.deadline_cut
            );
        }
    })?;
    if let Some(dir) = &args.figures {
        let series: Vec<(String, Vec<f64>)> = rows
            .iter()
            .map(|r| (format!("{} {}", r.method, r.class), r.latencies_ms.clone()))
            .collect();
        let opt = gpcd::render::plot::HistogramOptions {
            height: 200,
            title: "end-to-end latency".into(),
            x_label: "ms".into(),
            ..Default::default()
        };
        std::fs::create_dir_all(dir)?;
        let png = dir.join("latency.png");
        gpcd::render::plot::histogram_stack(&series, &opt)?.write_png(&png)?;
        eprintln!("figure {}", png.display());
    }
    if !args.json {
        let cmd: Vec<String> = std::env::args().collect();
        println!("{}", latency::markdown(&rows));
        println!("Command: `{}`", cmd.join(" "));
        println!("gpcd-scan CPU paths: {}", gpcd::model::scan::cpu_paths());
    }
    Ok(())
}
