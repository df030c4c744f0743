//! `gpcd bench-latency`: frames replayed at a fixed rate through the real daemon pipeline
//! over loopback zenoh, end-to-end latency measured at a subscriber in the same process.
//!
//! Per (method, sensor class): an in-process daemon (its own peer session listening on a free
//! 127.0.0.1 port, multicast off) runs one native stream; a second session publishes frames
//! at `rate_hz` (best effort: `CongestionControl::Drop`, like ROS sensor QoS) and subscribes
//! to the output. Latency = publication instant (after encoding) → arrival of the denoised
//! frame (same clock). A warm-up period is run and drained before the measured window.
//!
//! Drops are split into *planned* (latest-wins evictions and overrun drops the daemon
//! counts) and *unplanned* (frames sent in the window with neither an output nor a counted
//! drop: lost in transport).

use gpcd_core::error::{Error, Result};
use gpcd_core::io::frame::{Frame, native};
use gpcd_daemon::config::{DaemonConfig, StreamConfig};
use gpcd_daemon::{Daemon, StreamSnapshot};
use gpcd_denoise::MethodSpec;
use replay_data_gen::analytic::{SensorClass, synthetic_scan};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};

/// A set of frames replayed in a loop: recorded (a folder of native frames, e.g. written by
/// `replay-data-gen scan --formats native`) or synthetic.
#[derive(Clone, Debug)]
pub struct FrameSet {
    /// Sensor class label in the results (`vlp16`, `hdl64`, …).
    pub label: String,
    /// Where the frames came from (for the report).
    pub source: String,
    /// The frames, replayed in order with increasing sequence numbers.
    pub frames: Vec<Frame>,
}

impl FrameSet {
    /// `n` synthetic scans of `class` ([`synthetic_scan`]).
    pub fn synthetic(class: SensorClass, n: usize, noise_m: f64, seed: u64) -> Result<FrameSet> {
        Ok(FrameSet {
            label: class.name().into(),
            source: format!("synthetic ring scan, σ = {noise_m} m"),
            frames: (0..n.max(1) as u64)
                .map(|i| synthetic_scan(class, i, noise_m, seed).map(|(f, _)| f))
                .collect::<Result<_>>()?,
        })
    }

    /// Every `*.gpcf` native frame in `dir`, in name order; the label is `sensor.name` from
    /// the folder's `meta.json` when present, else the folder name.
    pub fn from_dir(dir: &std::path::Path) -> Result<FrameSet> {
        let files = gpcd_core::io::files_with_extension(dir, &["gpcf"])?;
        if files.is_empty() {
            return Err(Error::invalid(
                "replay folder",
                format!("{}: no *.gpcf frames", dir.display()),
            ));
        }
        let frames = files
            .iter()
            .map(|p| {
                let b = std::fs::read(p).map_err(|e| Error::io(p, e))?;
                native::decode(&b)
                    .map_err(|e| Error::malformed(p, "gpcd native frame", e.to_string()))
            })
            .collect::<Result<Vec<_>>>()?;
        let meta: Option<serde_json::Value> = std::fs::read(dir.join("meta.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let label = meta
            .as_ref()
            .and_then(|m| m["sensor"]["name"].as_str().map(str::to_string))
            .or_else(|| dir.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "recorded".into());
        let scene = meta
            .as_ref()
            .and_then(|m| m["scene"].as_str().map(str::to_string))
            .unwrap_or_default();
        Ok(FrameSet {
            label,
            source: format!(
                "{} ({} frames{})",
                dir.display(),
                frames.len(),
                if scene.is_empty() {
                    String::new()
                } else {
                    format!(", scene {scene}")
                }
            ),
            frames,
        })
    }

    /// Mean points per frame.
    pub fn points(&self) -> usize {
        self.frames.iter().map(Frame::len).sum::<usize>() / self.frames.len().max(1)
    }
}

/// What to run.
#[derive(Clone, Debug)]
pub struct LatencyBenchConfig {
    /// Frame sets (sensor classes) to replay.
    pub sets: Vec<FrameSet>,
    /// Methods to run (each with its parameters).
    pub methods: Vec<MethodSpec>,
    /// Measured seconds per configuration.
    pub seconds: f64,
    /// Warm-up seconds per configuration (not measured).
    pub warmup_s: f64,
    /// Frames per second.
    pub rate_hz: f64,
    /// Stream template: deadline, queue depth, tiling, degradation, fallback…
    /// (`name`, `input`, `output`, `method`, `params` are set per run).
    pub stream: StreamConfig,
    /// Compute threads of the daemon (0 = all cores).
    pub compute_threads: usize,
}

impl Default for LatencyBenchConfig {
    fn default() -> Self {
        LatencyBenchConfig {
            sets: Vec::new(),
            // The shipped daemon config's method.
            methods: vec![MethodSpec {
                name: "gpcd-scan".into(),
                weights: None,
                params: vec![("steps".into(), "1".into())],
            }],
            seconds: 30.0,
            warmup_s: 3.0,
            rate_hz: 10.0,
            stream: StreamConfig::native("bench", "bench/raw", "bench/out"),
            compute_threads: 0,
        }
    }
}

/// One configuration's result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LatencyRow {
    /// Method with its parameters (`laplacian k=4 iterations=3`).
    pub method: String,
    /// Sensor class name.
    pub class: String,
    /// Points per frame (mean).
    pub points: usize,
    /// Frames sent in the measured window.
    pub sent: u64,
    /// Denoised frames received for them.
    pub received: u64,
    /// End-to-end latency quantiles over received frames, ms (exact, from all samples).
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Received frames whose latency exceeded the deadline.
    pub late: u64,
    /// Latest-wins evictions (planned).
    pub dropped_stale: u64,
    /// Overrun drops (planned, `on_overrun = "drop"`).
    pub dropped_overrun: u64,
    /// Sent frames with neither an output nor a counted drop.
    pub unplanned_drops: u64,
    /// Of those: sent frames the daemon never received (lost between the publisher and the
    /// daemon), and frames the daemon published that never reached the subscriber.
    pub lost_before_daemon: u64,
    pub lost_after_daemon: u64,
    /// Input sequence gaps the daemon counted (frames it knows it missed).
    pub seq_gaps: u64,
    /// Frames the daemon refused (should be 0).
    pub malformed: u64,
    /// Published frames with at least one tile stopped at the deadline.
    pub deadline_cut: u64,
    /// `deadline_cut / published`.
    pub cut_ratio: f64,
    /// Frames published unchanged after an overrun or method error.
    pub passthrough: u64,
    /// Steps down / up the degradation ladder, and frames run by the fallback.
    pub degraded: u64,
    pub recovered: u64,
    pub fallback_frames: u64,
    /// Degradation level and step cap at the end (0 = full schedule / no cap).
    pub final_level: u32,
    pub final_step_cap: u32,
    /// Daemon-side compute time (decode + engine + encode) quantiles, ms (histogram).
    pub compute_p50_ms: f64,
    pub compute_p99_ms: f64,
    /// Every received frame's end-to-end latency, ms, ascending (for histograms).
    #[serde(skip)]
    pub latencies_ms: Vec<f64>,
}

/// Nearest-rank quantile, NaN when empty (the one definition the figures use too).
fn quantile(values: &[f64], q: f64) -> f64 {
    gpcd_core::render::plot::quantile(values, q).unwrap_or(f64::NAN)
}

/// The sequence number of a native frame (bytes 8..16 after magic, version and flags; see
/// [`native`]), without decoding the points.
fn native_seq(b: &[u8]) -> Option<u64> {
    let s: [u8; 8] = b.get(8..16)?.try_into().ok()?;
    (b.get(..4)? == native::MAGIC).then(|| u64::from_le_bytes(s))
}

fn method_label(m: &MethodSpec) -> String {
    let mut s = m.name.clone();
    for (k, v) in &m.params {
        s.push_str(&format!(" {k}={v}"));
    }
    s
}

fn free_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(Error::IoPlain)?;
    Ok(l.local_addr().map_err(Error::IoPlain)?.port())
}

fn zerr(e: zenoh::Error) -> Error {
    Error::Zenoh(e.to_string())
}

/// Publishes `n` frames at one per `period` (cycling `frames`, sequence numbers continuing
/// from `seq`), recording each publication instant when asked.
async fn send(
    publ: &zenoh::pubsub::Publisher<'_>,
    frames: &[Frame],
    period: Duration,
    n: u64,
    seq: &mut u64,
    mut sent_at: Option<&mut HashMap<u64, Instant>>,
) -> Result<()> {
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    for _ in 0..n {
        tick.tick().await;
        *seq += 1;
        let mut f = frames[(*seq as usize) % frames.len()].clone();
        f.seq = *seq;
        let bytes = native::encode(&f);
        let t = Instant::now();
        publ.put(ZBytes::from(bytes)).await.map_err(zerr)?;
        if let Some(m) = sent_at.as_deref_mut() {
            m.insert(*seq, t);
        }
    }
    Ok(())
}

/// Runs one (method, class) configuration.
pub async fn run_one(
    cfg: &LatencyBenchConfig,
    method: &MethodSpec,
    set: &FrameSet,
) -> Result<LatencyRow> {
    let _span =
        tracing::info_span!("bench_latency", method = method.name, class = set.label).entered();
    let frames = &set.frames;
    if frames.is_empty() {
        return Err(Error::invalid(
            "bench",
            format!("frame set {} is empty", set.label),
        ));
    }
    let port = free_port()?;
    let mut dc = DaemonConfig::default();
    dc.node.name = "bench".into();
    dc.node.compute_threads = cfg.compute_threads;
    dc.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    dc.metrics.log_interval_s = 0;
    dc.streams = vec![StreamConfig {
        name: "bench".into(),
        input: "bench/raw".into(),
        output: "bench/out".into(),
        method: method.name.clone(),
        params: method
            .params
            .iter()
            .map(|(k, v)| (k.clone(), toml::Value::String(v.clone())))
            .collect(),
        weights: method.weights.clone(),
        ..cfg.stream.clone()
    }];
    let daemon = Daemon::start(dc).await?;

    let mut zc = zenoh::Config::default();
    let ins = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v)
            .map_err(|e| Error::Zenoh(format!("{k}: {e}")))
    };
    ins(&mut zc, "mode", "\"peer\"")?;
    ins(&mut zc, "scouting/multicast/enabled", "false")?;
    ins(&mut zc, "listen/endpoints", "[]")?;
    ins(
        &mut zc,
        "connect/endpoints",
        &format!("[\"tcp/127.0.0.1:{port}\"]"),
    )?;
    ins(&mut zc, "transport/link/tx/queue/size/real_time", "16")?;
    let z = zenoh::open(zc).await.map_err(zerr)?;

    type Arrivals = Arc<Mutex<HashMap<u64, Instant>>>;
    let arrivals: Arrivals = Arc::default();
    let sub = {
        let a = arrivals.clone();
        z.declare_subscriber("bench/out")
            .callback(move |s| {
                let t = Instant::now();
                if let Some(seq) = native_seq(&s.payload().to_bytes()) {
                    a.lock().unwrap_or_else(|p| p.into_inner()).insert(seq, t);
                }
            })
            .await
            .map_err(zerr)?
    };
    let publ = z
        .declare_publisher("bench/raw")
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::RealTime)
        .express(true)
        .await
        .map_err(zerr)?;
    let t0 = Instant::now();
    loop {
        let matched = publ.matching_status().await.map_err(zerr)?.matching();
        let out = daemon.snapshot().streams[0].output_matched;
        if matched && out {
            break;
        }
        if t0.elapsed() > Duration::from_secs(20) {
            return Err(Error::Zenoh(
                "bench sessions never matched the daemon".into(),
            ));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
    let mut sent_at: HashMap<u64, Instant> = HashMap::new();
    let mut seq = 0u64;
    let warm_n = (cfg.warmup_s * cfg.rate_hz).round() as u64;
    send(&publ, frames, period, warm_n, &mut seq, None).await?;
    // Drain the warm-up so its frames cannot land in the measured counters.
    let settle = |d: &Daemon, sent: u64| {
        let c = d.snapshot().streams[0].counters.clone();
        c.received >= sent
            && c.published + c.dropped_stale + c.dropped_overrun + c.malformed + c.publish_errors
                >= c.received
    };
    let t = Instant::now();
    while !settle(&daemon, warm_n) && t.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let before = daemon.snapshot().streams[0].counters.clone();
    let n = (cfg.seconds * cfg.rate_hz).round().max(1.0) as u64;
    send(&publ, frames, period, n, &mut seq, Some(&mut sent_at)).await?;
    let t = Instant::now();
    while !settle(&daemon, warm_n + n) && t.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let snap: StreamSnapshot = daemon.snapshot().streams[0].clone();
    let d = snap.counters.since(&before);
    drop(sub);
    let _ = daemon.shutdown().await?;
    let _ = z.close().await;

    let arr = arrivals.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let mut lat: Vec<f64> = sent_at
        .iter()
        .filter_map(|(s, t)| arr.get(s).map(|a| (*a - *t).as_secs_f64() * 1e3))
        .collect();
    lat.sort_by(f64::total_cmp);
    let received = lat.len() as u64;
    let late = lat.iter().filter(|&&l| l > cfg.stream.deadline_ms).count() as u64;
    let planned = d.dropped_stale + d.dropped_overrun + d.malformed;
    let unplanned = n.saturating_sub(received + planned);
    Ok(LatencyRow {
        method: method_label(method),
        class: set.label.clone(),
        points: set.points(),
        sent: n,
        received,
        p50_ms: quantile(&lat, 0.5),
        p90_ms: quantile(&lat, 0.9),
        p99_ms: quantile(&lat, 0.99),
        max_ms: lat.last().copied().unwrap_or(f64::NAN),
        late,
        dropped_stale: d.dropped_stale,
        dropped_overrun: d.dropped_overrun,
        unplanned_drops: unplanned,
        lost_before_daemon: n.saturating_sub(d.received),
        lost_after_daemon: d.published.saturating_sub(received),
        seq_gaps: d.seq_gaps,
        malformed: d.malformed,
        deadline_cut: d.deadline_cut,
        cut_ratio: if d.published > 0 {
            d.deadline_cut as f64 / d.published as f64
        } else {
            0.0
        },
        passthrough: d.passthrough,
        degraded: d.degraded,
        recovered: d.recovered,
        fallback_frames: d.fallback_frames,
        final_level: snap.level,
        final_step_cap: snap.step_cap,
        compute_p50_ms: snap.compute.p50_ms,
        compute_p99_ms: snap.compute.p99_ms,
        latencies_ms: lat,
    })
}

/// Runs every (method, class) pair in turn on a fresh tokio runtime; `each` sees every row
/// as it completes.
pub fn run(cfg: &LatencyBenchConfig, mut each: impl FnMut(&LatencyRow)) -> Result<Vec<LatencyRow>> {
    if !(cfg.rate_hz > 0.0 && cfg.rate_hz <= 1000.0) {
        return Err(Error::invalid("rate", "must be in (0, 1000] Hz"));
    }
    if !(cfg.seconds > 0.0 && cfg.warmup_s >= 0.0) {
        return Err(Error::invalid("seconds", "must be positive"));
    }
    if cfg.sets.is_empty() || cfg.methods.is_empty() {
        return Err(Error::invalid("bench", "no class or no method to run"));
    }
    // Fail on a bad method or stream template before spending minutes.
    for m in &cfg.methods {
        gpcd_model::registry::build(m)?;
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(Error::IoPlain)?;
    let mut rows = Vec::new();
    for m in &cfg.methods {
        for set in &cfg.sets {
            let row = rt.block_on(run_one(cfg, m, set))?;
            each(&row);
            rows.push(row);
        }
    }
    Ok(rows)
}

/// The rows as a Markdown table.
pub fn markdown(rows: &[LatencyRow]) -> String {
    let mut s = String::from(
        "| method | class | points | sent | p50 ms | p90 ms | p99 ms | max ms | late | stale drops | unplanned drops | deadline-cut | cut ratio | degraded/recovered | end level (cap) | compute p50/p99 ms |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {} | {} | {} | {:.2} | {}/{} | {} ({}) | {:.1}/{:.1} |\n",
            r.method,
            r.class,
            r.points,
            r.sent,
            r.p50_ms,
            r.p90_ms,
            r.p99_ms,
            r.max_ms,
            r.late,
            r.dropped_stale + r.dropped_overrun,
            r.unplanned_drops,
            r.deadline_cut,
            r.cut_ratio,
            r.degraded,
            r.recovered,
            r.final_level,
            r.final_step_cap,
            r.compute_p50_ms,
            r.compute_p99_ms
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_seq_peek() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert!(quantile(&[], 0.5).is_nan());
        let (mut f, _) = synthetic_scan(SensorClass::Vlp16, 0, 0.0, 0).unwrap();
        f.seq = 123_456_789;
        assert_eq!(native_seq(&native::encode(&f)), Some(123_456_789));
        assert_eq!(native_seq(b"GPCF"), None);
        assert_eq!(native_seq(&[0u8; 32]), None);
    }

    #[test]
    fn a_short_run_accounts_for_every_frame() {
        let cfg = LatencyBenchConfig {
            sets: vec![FrameSet::synthetic(SensorClass::Vlp16, 2, 0.03, 1).unwrap()],
            seconds: 1.0,
            warmup_s: 0.2,
            rate_hz: 10.0,
            stream: StreamConfig {
                deadline_ms: 5000.0,
                ..StreamConfig::native("bench", "bench/raw", "bench/out")
            },
            compute_threads: 2,
            ..LatencyBenchConfig::default()
        };
        let rows = run(&cfg, |_| {}).unwrap();
        let r = &rows[0];
        assert_eq!(r.sent, 10);
        assert_eq!(
            r.received + r.dropped_stale + r.dropped_overrun + r.malformed + r.unplanned_drops,
            r.sent
        );
        assert!(r.received > 0 && r.p50_ms > 0.0 && r.p50_ms <= r.p99_ms);
        assert!(markdown(&rows).contains("| vlp16 | 28800 | 10 |"));
    }
}
