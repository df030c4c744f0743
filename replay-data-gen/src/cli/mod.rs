//! Subcommands. One file each, with a clap `Args` struct and `run(args)`.

use clap::{Parser, Subcommand};

mod bench;
#[cfg(feature = "zenoh")]
mod replay;
mod scan;

/// Blensor-style LiDAR / depth-camera simulator with ground truth, and frame replay over zenoh.
///
/// World frame: Z up, metres. Built-in sensors: hdl64, hdl64-extras, hdl32, vlp16, hokuyo,
/// tof, kinect. Built-in scenes: street, street-small, objects, bunny-turntable. Both also
/// accept a TOML path (see config/sensors and config/scenes).
#[derive(Parser, Debug)]
#[command(name = "replay-data-gen", version, about, long_about = None)]
struct Cli {
    /// Log filter (tracing EnvFilter syntax), e.g. `info`. Also read from RUST_LOG.
    #[arg(long, global = true, env = "GPCD_LOG", default_value = "warn")]
    log: String,
    /// Worker threads for ray casting (rayon). Default: all cores.
    #[arg(long, global = true, env = "GPCD_THREADS")]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Simulate frames and write them (native frames, PCD pairs, LAS/LAZ, scene mesh, meta.json).
    Scan(scan::Args),
    /// Publish the native frames of a folder over zenoh at sensor rate.
    #[cfg(feature = "zenoh")]
    Replay(replay::Args),
    /// Time BVH building, one frame of ray casting and one full simulated frame.
    Bench(bench::Args),
}

pub fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let filter = std::env::var("RUST_LOG").unwrap_or(cli.log.clone());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_new(&filter)
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .try_init();
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .map_err(|e| anyhow::anyhow!("cannot set up {n} threads: {e}"))?;
    }
    match cli.command {
        Command::Scan(a) => scan::run(a),
        #[cfg(feature = "zenoh")]
        Command::Replay(a) => replay::run(a),
        Command::Bench(a) => bench::run(a),
    }
}
