//! Subcommand definitions and dispatch. One file per subcommand; each exposes an `Args`
//! struct (clap) and a `run(args) -> anyhow::Result<()>`.

use clap::{Parser, Subcommand};

#[cfg(feature = "las")]
mod bench_las;
#[cfg(feature = "daemon")]
mod bench_latency;
mod bench_metrics;
mod bench_quality;
mod bench_scan;
mod bench_speed;
#[cfg(feature = "las")]
mod clean;
mod common;
#[cfg(feature = "daemon")]
mod daemon;
mod demo;
mod denoise;
mod eval;
mod import_weights;
mod methods;
mod noise;
mod render;
mod sample;
mod signals;
pub use signals::wait_if_interrupted;
mod train;
mod weights;

/// GPCD++ point-cloud denoising: gradient-field backbones (Score, PSR) with UniNet
/// uniformity refinement, classical baselines, metrics, LAS batch cleaning and a zenoh daemon.
///
/// Points are f32 xyz. Object clouds are evaluated in the unit-sphere frame of the ground
/// truth (bounding-box centre, max norm); metrics print raw values unless a flag says otherwise.
#[derive(Parser, Debug)]
#[command(name = "gpcd", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    /// Log filter (tracing `EnvFilter` syntax), e.g. `info`, `gpcd=debug`. Also read from RUST_LOG.
    #[arg(long, global = true, env = "GPCD_LOG", default_value = "warn")]
    pub log: String,

    /// Log line format on stderr: `text` (human-readable) or `json` (one JSON object per
    /// line: timestamp, level, target, fields, span; for log collectors).
    #[arg(long, global = true, env = "GPCD_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,

    /// Worker threads for compute (rayon). Default: all cores.
    #[arg(long, global = true, env = "GPCD_THREADS")]
    pub threads: Option<usize>,

    #[command(subcommand)]
    pub command: Command,
}

/// `--log-format`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogFormat {
    Text,
    Json,
}

/// The log format chosen at start (text until [`run`] parsed the arguments).
static LOG_FORMAT: std::sync::OnceLock<LogFormat> = std::sync::OnceLock::new();

/// Whether stderr carries JSON lines (`--log-format json`): lines the binary writes there
/// itself (the final error, the daemon's summary) are then JSON objects too.
pub fn json_logs() -> bool {
    LOG_FORMAT.get() == Some(&LogFormat::Json)
}

/// One JSON log line shaped like the subscriber's (`level`, `target`, `fields`), for what
/// the binary writes to stderr itself under `--log-format json`.
pub fn json_line(level: &str, message: &str, fields: serde_json::Value) -> String {
    let mut f = match fields {
        serde_json::Value::Object(m) => m,
        _ => serde_json::Map::new(),
    };
    f.insert("message".into(), message.into());
    serde_json::json!({ "level": level, "target": "gpcd", "fields": f }).to_string()
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Convert an original PyTorch backbone checkpoint into safetensors.
    ImportWeights(import_weights::Args),
    /// List the denoising methods `--method` accepts.
    Methods(methods::Args),
    Denoise(denoise::Args),
    BenchQuality(bench_quality::Args),
    BenchSpeed(bench_speed::Args),
    /// Denoising quality on held-out simulated LiDAR/depth frames (error to the true surface).
    BenchScan(bench_scan::Args),
    /// Run the streaming denoiser on zenoh (native frames or ROS 2 PointCloud2).
    #[cfg(feature = "daemon")]
    Daemon(daemon::Args),
    /// Render a point cloud to PNG (perspective splats, colour by error/height/intensity).
    Render(render::Args),
    /// Replay LiDAR-class frames at 10 Hz through the daemon over loopback zenoh: latency, drops, cuts.
    #[cfg(feature = "daemon")]
    BenchLatency(bench_latency::Args),
    /// Clean LAS/LAZ files out of core (only X/Y/Z change; every other byte is kept).
    #[cfg(feature = "las")]
    Clean(Box<clean::Args>),
    /// Benchmark `clean` on a generated street scan (LAS and LAZ).
    #[cfg(feature = "las")]
    BenchLas(bench_las::Args),
    /// Time CD, P2M and uniformity at the papers' 50K-point scale.
    BenchMetrics(bench_metrics::Args),
    Sample(sample::Args),
    Noise(noise::Args),
    Eval(eval::Args),
    Demo(demo::Args),
    /// Train UniNet on a frozen backbone, or fine-tune / train a backbone.
    Train(train::Args),
    /// Show a weights file's tensors and metadata, or edit its metadata.
    Weights(weights::Args),
}

impl Command {
    /// Whether the command handles SIGINT/SIGTERM itself (the daemon drains through tokio)
    /// or must leave them to its children (`bench-las` runs PDAL, which would inherit the
    /// blocked signals and outlive an interrupted bench).
    fn handles_signals(&self) -> bool {
        #[cfg(feature = "daemon")]
        if matches!(self, Command::Daemon(_) | Command::BenchLatency(_)) {
            return true;
        }
        #[cfg(feature = "las")]
        if matches!(self, Command::BenchLas(_)) {
            return true;
        }
        false
    }
}

/// Parses arguments, sets up logging and the thread pool, and runs the subcommand.
pub fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let _ = LOG_FORMAT.set(cli.log_format);
    init_logging(&cli.log, cli.log_format);
    // Before the first thread: batch commands remove their scratch and temporary files on
    // SIGINT/SIGTERM; the daemon and its bench handle those signals themselves.
    if !cli.command.handles_signals() {
        signals::clean_up_on_signal();
    }
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .map_err(|e| anyhow::anyhow!("cannot set up {n} threads: {e}"))?;
    }
    match cli.command {
        Command::ImportWeights(a) => import_weights::run(a),
        Command::Weights(a) => weights::run(a),
        Command::Methods(a) => methods::run(a),
        Command::Denoise(a) => denoise::run(a),
        Command::BenchQuality(a) => bench_quality::run(a),
        Command::BenchSpeed(a) => bench_speed::run(a),
        Command::BenchScan(a) => bench_scan::run(a),
        #[cfg(feature = "daemon")]
        Command::Daemon(a) => daemon::run(a),
        Command::Render(a) => render::run(a),
        #[cfg(feature = "daemon")]
        Command::BenchLatency(a) => bench_latency::run(a),
        #[cfg(feature = "las")]
        Command::Clean(a) => clean::run(*a),
        #[cfg(feature = "las")]
        Command::BenchLas(a) => bench_las::run(a),
        Command::BenchMetrics(a) => bench_metrics::run(a),
        Command::Sample(a) => sample::run(a),
        Command::Noise(a) => noise::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Train(a) => train::run(a),
    }
}

fn init_logging(filter: &str, format: LogFormat) {
    use std::io::IsTerminal;
    use tracing_subscriber::EnvFilter;
    let filter = std::env::var("RUST_LOG")
        .ok()
        .and_then(|f| EnvFilter::try_new(f).ok())
        .or_else(|| EnvFilter::try_new(filter).ok())
        .unwrap_or_else(|| EnvFilter::new("warn"));
    // GPCD_LOG_SPANS=1 also logs every span's busy/idle time when it closes (stage timings).
    let spans = if std::env::var_os("GPCD_LOG_SPANS").is_some_and(|v| v != "0") {
        tracing_subscriber::fmt::format::FmtSpan::CLOSE
    } else {
        tracing_subscriber::fmt::format::FmtSpan::NONE
    };
    let fmt = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_span_events(spans)
        .with_writer(std::io::stderr);
    let _ = match format {
        // Colours only on a terminal: journald and `docker logs` get plain text.
        LogFormat::Text => fmt.with_ansi(std::io::stderr().is_terminal()).try_init(),
        LogFormat::Json => fmt.json().try_init(),
    };
}
