//! `gpcd daemon`: the streaming denoiser (zenoh in → denoise under a deadline → zenoh out).

use anyhow::Context;
use gpcd::daemon::{self, DaemonConfig};
use std::path::PathBuf;

/// Run the streaming denoiser until SIGINT/SIGTERM (then drain in-flight frames and stop).
///
/// With no --config, the shipped config/daemon.toml (compiled in) runs one native stream
/// `lidar/front/raw` → `lidar/front/denoised` on an embedded zenoh peer listening on
/// tcp/127.0.0.1:7448. Stats: `gpcd daemon --query-stats`, the zenoh queryable
/// `gpcd/node/<name>/stats` (JSON), or --prometheus. Read like rmw_zenoh does:
/// ROS_DOMAIN_ID (ros2 streams without ros_domain), ZENOH_SESSION_CONFIG_URI (zenoh config
/// file when zenoh.config_file is unset), ZENOH_CONFIG_OVERRIDE (`k=v;k=v`, applied last).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// TOML config file (every key documented in config/daemon.toml).
    #[arg(long, short, env = "GPCD_DAEMON_CONFIG")]
    pub config: Option<PathBuf>,

    /// Override any config key: `key.path=value`, arrays by index or `*`
    /// (`--set stream.0.deadline_ms=50`). Repeatable; env entries are separated by ';'.
    #[arg(long = "set", env = "GPCD_DAEMON_SET", value_delimiter = ';')]
    pub set: Vec<String>,

    /// zenoh mode: `peer` (embedded, default) or `client` (connect to a router).
    #[arg(long, env = "GPCD_ZENOH_MODE")]
    pub mode: Option<String>,

    /// Endpoints to listen on, comma-separated (e.g. tcp/127.0.0.1:7448).
    #[arg(long, env = "GPCD_ZENOH_LISTEN", value_delimiter = ',')]
    pub listen: Option<Vec<String>>,

    /// Endpoints to connect to, comma-separated (e.g. tcp/127.0.0.1:7447 for rmw_zenohd).
    #[arg(long, env = "GPCD_ZENOH_CONNECT", value_delimiter = ',')]
    pub connect: Option<Vec<String>>,

    /// Per-frame deadline for every stream, milliseconds.
    #[arg(long, env = "GPCD_DEADLINE_MS")]
    pub deadline_ms: Option<f64>,

    /// Method for every stream (see `gpcd methods`).
    #[arg(long, env = "GPCD_METHOD")]
    pub method: Option<String>,

    /// Prometheus endpoint address, e.g. 127.0.0.1:9464.
    #[arg(long, env = "GPCD_PROMETHEUS")]
    pub prometheus: Option<String>,

    /// Validate the configuration, print it resolved (TOML) and exit.
    #[arg(long)]
    pub check: bool,

    /// Do not run a daemon: connect to running ones (at --connect, default
    /// tcp/127.0.0.1:7448), print their stats as JSON and exit.
    #[arg(long, conflicts_with = "check")]
    pub query_stats: bool,
}

/// The configuration used when no file is given: the shipped, documented config/daemon.toml
/// (one native stream `lidar/front/raw` → `lidar/front/denoised`), compiled in.
const DEFAULT: &str = include_str!("../../config/daemon.toml");

/// Resolves the file, the shorthand flags and `--set` overrides into one config.
pub fn resolve(args: &Args) -> anyhow::Result<DaemonConfig> {
    let text = match &args.config {
        Some(p) => std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?,
        None => DEFAULT.to_string(),
    };
    let q = |v: &str| toml::Value::String(v.to_string()).to_string();
    let list = |v: &[String]| {
        toml::Value::Array(v.iter().map(|s| toml::Value::String(s.clone())).collect()).to_string()
    };
    let mut sets = Vec::new();
    if let Some(m) = &args.mode {
        sets.push(format!("zenoh.mode={}", q(m)));
    }
    if let Some(l) = &args.listen {
        sets.push(format!("zenoh.listen={}", list(l)));
    }
    if let Some(c) = &args.connect {
        sets.push(format!("zenoh.connect={}", list(c)));
    }
    if let Some(d) = args.deadline_ms {
        sets.push(format!("stream.*.deadline_ms={d:?}"));
    }
    if let Some(m) = &args.method {
        sets.push(format!("stream.*.method={}", q(m)));
        sets.push("stream.*.params={}".into());
    }
    if let Some(p) = &args.prometheus {
        sets.push(format!("metrics.prometheus_listen={}", q(p)));
    }
    sets.extend(args.set.iter().filter(|s| !s.trim().is_empty()).cloned());
    let mut cfg = DaemonConfig::from_toml(&text, &sets).with_context(|| match &args.config {
        Some(p) => format!("config {}", p.display()),
        None => "built-in default config (config/daemon.toml)".into(),
    })?;
    // ROS_DOMAIN_ID, ZENOH_SESSION_CONFIG_URI, ZENOH_CONFIG_OVERRIDE, as rmw_zenoh reads them.
    cfg.apply_environment(&|k| std::env::var(k).ok())?;
    cfg.validate()?;
    Ok(cfg)
}

/// `--query-stats`: a short-lived peer that asks running nodes for their stats.
fn query_stats(args: &Args, cfg: &DaemonConfig) -> anyhow::Result<()> {
    let mut z = cfg.zenoh.clone();
    z.mode = daemon::ZenohMode::Peer;
    z.listen = Vec::new();
    if args.connect.is_none() {
        z.connect = vec!["tcp/127.0.0.1:7448".into()];
    }
    let zc = daemon::zenoh_config(&z)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let stats = rt.block_on(async {
        let s = zenoh::open(zc)
            .await
            .map_err(|e| anyhow::anyhow!("cannot open a zenoh session: {e}"))?;
        // Give the connection a moment to come up before asking.
        tokio::time::sleep(std::time::Duration::from_millis(300)).await;
        let r = daemon::query_stats(
            &s,
            &cfg.node.admin_prefix,
            std::time::Duration::from_secs(3),
        )
        .await;
        let _ = s.close().await;
        anyhow::Ok(r?)
    })?;
    anyhow::ensure!(
        !stats.is_empty(),
        "no gpcd node answered on {}/*/stats via {:?}",
        cfg.node.admin_prefix,
        z.connect
    );
    for s in stats {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = resolve(&args)?;
    if args.query_stats {
        return query_stats(&args, &cfg);
    }
    if args.check {
        print!("{}", toml::to_string_pretty(&cfg)?);
        return Ok(());
    }
    let snap = daemon::run(cfg)?;
    for s in &snap.streams {
        let c = &s.counters;
        let dropped = c.dropped_stale + c.dropped_overrun + c.dropped_shutdown;
        if super::json_logs() {
            let fields = serde_json::json!({
                "stream": s.name,
                "received": c.received,
                "published": c.published,
                "dropped": dropped,
                "malformed": c.malformed,
                "deadline_cut": c.deadline_cut,
                "p50_ms": s.e2e.p50_ms,
                "p99_ms": s.e2e.p99_ms,
            });
            eprintln!("{}", super::json_line("INFO", "stream summary", fields));
            continue;
        }
        eprintln!(
            "{}: received {} published {} dropped {dropped} malformed {} deadline-cut {} p50 {:.1} ms p99 {:.1} ms",
            s.name,
            c.received,
            c.published,
            c.malformed,
            c.deadline_cut,
            s.e2e.p50_ms,
            s.e2e.p99_ms
        );
    }
    Ok(())
}
