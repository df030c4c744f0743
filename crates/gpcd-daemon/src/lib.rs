//! # gpcd-daemon — the streaming denoiser (`gpcd daemon`)
//!
//! zenoh in, the frame path ([`gpcd_denoise::pipeline::FramePath`]) under a per-frame
//! deadline, zenoh out. Depends on `gpcd-core` (frames and their codecs,
//! [`FrameCodec`](gpcd_core::io::frame::FrameCodec), chosen once per stream from its
//! [`WireEncoding`]), `gpcd-denoise` and `gpcd-model` (the method registry).
//!
//! I/O runs on tokio (the zenoh session, one worker task per stream, the stats queryable,
//! the optional Prometheus endpoint); compute runs on a dedicated rayon pool shared by all
//! streams. Each stream ([`config::StreamConfig`]) has its own latest-wins input queue,
//! deadline, method (from [`gpcd_model::registry`], so every registered method works),
//! degradation ladder ([`degrade`]) and stats ([`stats`]).
//!
//! Admin keys (prefix `node.admin_prefix`, default `gpcd/node`): a liveliness token
//! `<prefix>/<name>` while the node runs, one `<prefix>/<name>/serves/<output key>` per
//! stream (a daemon refuses to start on an output another node serves), and the queryable
//! `<prefix>/<name>/stats` answering a JSON [`stats::StatsSnapshot`]. With
//! `metrics.prometheus_listen`, one HTTP listener serves `/metrics`, `/healthz` and `/readyz`;
//! under systemd [`run`] reports readiness and feeds the watchdog ([`notify`]).
//!
//! `ros2` streams also join the ROS 2 graph ([`graph`], `[ros]`): rmw_zenoh liveliness tokens
//! for the node, each stream's subscription and publisher, publisher GIDs as rmw_zenoh derives
//! them, and on Rolling/Lyrical the CPU buffer channel `<data key>/_buf_cpu` as a second
//! input.

pub mod config;
pub mod degrade;
mod graph;
mod health;
mod http;
#[cfg(unix)]
pub mod notify;
pub mod queue;
pub mod stats;
mod stream;
pub mod warm;

pub use config::{DaemonConfig, RosConfig, StreamConfig, WireEncoding, ZenohConfig, ZenohMode};
pub use stats::{StatsSnapshot, StreamSnapshot};

use gpcd_core::error::{Error, Result};
use gpcd_model::registry;
use queue::{LatestQueue, Pushed};
use stats::StreamStats;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use stream::{Incoming, Worker};
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

fn zerr(what: &str) -> impl FnOnce(zenoh::Error) -> Error + '_ {
    move |e| Error::Zenoh(format!("{what}: {e}"))
}

/// Builds the zenoh session config from `[zenoh]`.
pub fn zenoh_config(z: &ZenohConfig) -> Result<zenoh::Config> {
    let mut c = match &z.config_file {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| Error::invalid("zenoh.config_file", format!("{}: {e}", p.display())))?,
        None => zenoh::Config::default(),
    };
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    let mode = match z.mode {
        ZenohMode::Peer => "\"peer\"",
        ZenohMode::Client => "\"client\"",
    };
    let mut set = |k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| Error::invalid(format!("zenoh {k}"), format!("{v}: {e}")))
    };
    set("mode", mode.into())?;
    set(
        "scouting/multicast/enabled",
        z.multicast_scouting.to_string(),
    )?;
    if z.mode == ZenohMode::Peer {
        set("listen/endpoints", json(&z.listen))?;
    }
    set("connect/endpoints", json(&z.connect))?;
    set(
        "transport/shared_memory/enabled",
        z.shared_memory.to_string(),
    )?;
    set(
        "transport/link/rx/max_message_size",
        z.max_message_bytes.to_string(),
    )?;
    set(
        "transport/link/tx/queue/size/real_time",
        z.tx_queue_batches.to_string(),
    )?;
    set(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        z.drop_wait_us.to_string(),
    )?;
    set(
        "transport/link/tx/queue/congestion_control/drop/max_wait_before_drop_fragments",
        z.drop_wait_fragments_us.to_string(),
    )?;
    // Last, as rmw_zenoh applies ZENOH_CONFIG_OVERRIDE (validate() checked the form).
    for o in &z.overrides {
        if let Some((k, v)) = o.split_once('=') {
            set(k.trim(), v.trim().to_string())?;
        }
    }
    // Client certificates guard tls/ endpoints only; say so rather than let a tcp/ one
    // beside them quietly admit anyone.
    let mtls = c.get_json("transport/link/tls/enable_mtls");
    if z.mode == ZenohMode::Peer && mtls.is_ok_and(|v| v == "true") {
        for e in z.listen.iter().filter(|e| !e.starts_with("tls/")) {
            tracing::warn!(endpoint = %e, "mTLS is on, but this listen endpoint is not tls/: peers reach it without a certificate");
        }
    }
    Ok(c)
}

/// Stream identity and shared state, as the stats queryable sees it.
struct StreamEntry {
    cfg: StreamConfig,
    keys: (String, String),
    stats: Arc<StreamStats>,
    queue: Arc<LatestQueue<Incoming>>,
    /// The worker's liveness ([`health`]) and how long it may hold one frame.
    live: Arc<health::Liveness>,
    stall: Duration,
}

struct Shared {
    node: String,
    zid: String,
    started: Instant,
    /// Set once every stream, the queryable and the token are up; cleared when shutdown begins.
    serving: AtomicBool,
    streams: Vec<StreamEntry>,
}

impl Shared {
    /// Why the daemon is not ready (`/readyz` 503, no watchdog ping), or `None` when it is.
    fn not_ready(&self) -> Option<String> {
        if !self.serving.load(Ordering::SeqCst) {
            return Some("not serving: starting or shutting down".into());
        }
        self.streams.iter().find_map(|s| {
            s.live
                .problem(s.stall)
                .map(|p| format!("stream {}: {p}", s.cfg.name))
        })
    }

    fn snapshot(&self) -> StatsSnapshot {
        StatsSnapshot {
            node: self.node.clone(),
            zid: self.zid.clone(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            ready: self.not_ready().is_none(),
            build: stats::BuildInfo::current(),
            streams: self
                .streams
                .iter()
                .map(|s| {
                    s.stats.snapshot(
                        &s.cfg.name,
                        &s.keys.0,
                        &s.keys.1,
                        &s.cfg.method,
                        s.cfg.deadline_ms,
                    )
                })
                .collect(),
        }
    }
}

/// A running daemon. Dropping it without [`Daemon::shutdown`] stops intake abruptly.
pub struct Daemon {
    session: zenoh::Session,
    owns_session: bool,
    shared: Arc<Shared>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    workers: Vec<tokio::task::JoinHandle<()>>,
    queryable: Option<zenoh::query::Queryable<()>>,
    /// ROS subscription tokens: withdrawn with the subscribers when intake stops.
    intake_tokens: Vec<zenoh::liveliness::LivelinessToken>,
    /// The admin, serves, ROS node and ROS publisher tokens: withdrawn last.
    tokens: Vec<zenoh::liveliness::LivelinessToken>,
    background: Vec<tokio::task::JoinHandle<()>>,
    http: Option<http::Endpoint>,
    drain_timeout: Duration,
}

/// The callback of a stream's input subscriber: counts the sample and queues it (latest
/// wins). Samples of a CPU buffer channel (`buffer_channel`) are queued under their data key.
fn intake(
    q: Arc<LatestQueue<Incoming>>,
    st: Arc<StreamStats>,
    name: String,
    buffer_channel: bool,
    codec: &'static dyn gpcd_core::io::frame::FrameCodec,
) -> impl Fn(zenoh::sample::Sample) + Send + Sync + 'static {
    let gaps = stats::SeqGaps::default();
    move |sample: zenoh::sample::Sample| {
        if sample.kind() != zenoh::sample::SampleKind::Put {
            return;
        }
        st.c.received.fetch_add(1, Ordering::Relaxed);
        // Frames the publisher numbered but that never arrived (counted here, before the
        // latest-wins queue evicts any).
        let mut head = [0u8; 16];
        let mut filled = 0;
        for s in sample.payload().slices() {
            let take = (head.len() - filled).min(s.len());
            head[filled..filled + take].copy_from_slice(&s[..take]);
            filled += take;
            if filled == head.len() {
                break;
            }
        }
        let attachment = sample.attachment().map(|a| a.to_bytes());
        if let Some(s) = codec.source_seq(&head[..filled], attachment.as_deref()) {
            let lost = gaps.observe(s);
            if lost > 0 {
                st.c.seq_gaps.fetch_add(lost, Ordering::Relaxed);
            }
        }
        let key = sample.key_expr().as_str();
        let key = if buffer_channel {
            gpcd_core::io::frame::ros2_graph::data_key_of(key)
        } else {
            key
        };
        let inc = Incoming {
            payload: sample.payload().clone(),
            attachment: sample.attachment().cloned(),
            key: key.to_string(),
            arrived: Instant::now(),
        };
        match q.push(inc) {
            Pushed::Queued => {}
            Pushed::Evicted(_) => {
                st.c.dropped_stale.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(stream = name, "stale frame dropped");
            }
            Pushed::Closed(_) => {
                st.c.dropped_shutdown.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

impl Daemon {
    /// Validates `cfg`, opens the zenoh session it describes and starts every stream.
    pub async fn start(cfg: DaemonConfig) -> Result<Daemon> {
        cfg.validate()?;
        // The HTTP endpoint first: probes get 503 (not a refused connection) while starting.
        let http = Self::bind_http(&cfg).await?;
        let session = zenoh::open(zenoh_config(&cfg.zenoh)?)
            .await
            .map_err(zerr("cannot open the zenoh session"))?;
        let mut d = Self::start_on(cfg, session, http).await?;
        d.owns_session = true;
        Ok(d)
    }

    /// Starts every stream on an existing session (which the caller keeps owning).
    pub async fn start_with_session(cfg: DaemonConfig, session: zenoh::Session) -> Result<Daemon> {
        cfg.validate()?;
        let http = Self::bind_http(&cfg).await?;
        Self::start_on(cfg, session, http).await
    }

    /// The `/metrics`, `/healthz`, `/readyz` endpoint, if `metrics.prometheus_listen` is set.
    async fn bind_http(cfg: &DaemonConfig) -> Result<Option<http::Endpoint>> {
        let addr = &cfg.metrics.prometheus_listen;
        if addr.is_empty() {
            return Ok(None);
        }
        let e = http::Endpoint::bind(addr).await?;
        let a = e.addr();
        tracing::info!(addr = %a, "http://{a}/metrics, /healthz and /readyz");
        Ok(Some(e))
    }

    async fn start_on(
        cfg: DaemonConfig,
        session: zenoh::Session,
        http: Option<http::Endpoint>,
    ) -> Result<Daemon> {
        let _span = tracing::info_span!("daemon_start", node = cfg.node.name).entered();
        let zid = session.zid().to_string();
        let plan = graph::plan(&cfg, &zid)?;
        let outputs = cfg
            .streams
            .iter()
            .map(|s| s.zenoh_keys().map(|k| k.1))
            .collect::<Result<Vec<_>>>()?;
        graph::check_outputs_free(&session, &cfg.node.admin_prefix, &cfg.node.name, &outputs)
            .await?;
        let threads = cfg.node.compute_threads;
        let pool = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("gpcd-compute-{i}"))
                // Frame jobs catch their own panics; anything else must not abort the daemon.
                .panic_handler(|p| {
                    tracing::error!(
                        "compute job panicked: {}",
                        gpcd_core::util::guard::message(p.as_ref())
                    )
                })
                .build()
                .map_err(|e| {
                    Error::Other(format!("cannot start {threads} compute threads: {e}"))
                })?,
        );
        let warmer = Arc::new(warm::Warmer::default());
        let mut entries = Vec::new();
        let mut subscribers = Vec::new();
        let mut workers = Vec::new();
        for (s, sg) in cfg.streams.iter().zip(&plan.streams) {
            let keys = s.zenoh_keys()?;
            let stats = Arc::new(StreamStats::default());
            let live = Arc::new(health::Liveness::default());
            let queue = Arc::new(LatestQueue::new(s.queue_depth));
            let primary: Arc<dyn gpcd_denoise::Denoiser> =
                Arc::from(registry::build(&s.method_spec())?);
            let fallback = match s.fallback_spec() {
                Some(f) => Some(Arc::from(registry::build(&f)?)),
                None => None,
            };
            let codec = s.encoding.codec();
            let encoding = zenoh::bytes::Encoding::from(s.encoding.content_type());
            let publisher = session
                .declare_publisher(keys.1.clone())
                .encoding(encoding)
                .congestion_control(match s.congestion_control {
                    config::Congestion::Drop => CongestionControl::Drop,
                    config::Congestion::Block => CongestionControl::Block,
                })
                .priority(Priority::RealTime)
                .express(true)
                .await
                .map_err(zerr("cannot declare publisher"))?;
            {
                let st = stats.clone();
                publisher
                    .matching_listener()
                    .callback(move |m| st.output_matched.store(m.matching(), Ordering::Relaxed))
                    .background()
                    .await
                    .map_err(zerr("cannot declare a matching listener"))?;
            }
            let inputs = std::iter::once((keys.0.clone(), false))
                .chain(sg.buffer_input.clone().map(|k| (k, true)));
            for (key, buffer_channel) in inputs {
                let cb = intake(
                    queue.clone(),
                    stats.clone(),
                    s.name.clone(),
                    buffer_channel,
                    codec,
                );
                subscribers.push(
                    session
                        .declare_subscriber(key)
                        .callback(cb)
                        .await
                        .map_err(zerr("cannot declare subscriber"))?,
                );
            }
            let worker = Worker {
                cfg: s.clone(),
                stats: stats.clone(),
                queue: queue.clone(),
                publisher,
                pool: pool.clone(),
                warmer: warmer.clone(),
                codec,
                primary,
                fallback,
                gid: sg.gid,
                live: live.clone(),
            };
            workers.push(tokio::spawn(stream::supervise_worker(Arc::new(worker))));
            tracing::info!(
                stream = s.name,
                input = keys.0,
                output = keys.1,
                method = s.method,
                deadline_ms = s.deadline_ms,
                "stream started"
            );
            entries.push(StreamEntry {
                cfg: s.clone(),
                keys,
                stats,
                queue,
                live,
                stall: health::stall_limit(s),
            });
        }
        let shared = Arc::new(Shared {
            node: cfg.node.name.clone(),
            zid: zid.clone(),
            started: Instant::now(),
            serving: AtomicBool::new(false),
            streams: entries,
        });
        let admin = format!("{}/{}", cfg.node.admin_prefix, cfg.node.name);
        let queryable = if cfg.metrics.stats_queryable {
            let sh = shared.clone();
            let key = format!("{admin}/stats");
            Some(
                session
                    .declare_queryable(key.clone())
                    .callback(move |q: zenoh::query::Query| {
                        let json = serde_json::to_string(&sh.snapshot())
                            .unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"));
                        if let Err(e) = q
                            .reply(q.key_expr().clone(), json)
                            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                            .wait()
                        {
                            tracing::warn!("stats reply failed: {e}");
                        }
                    })
                    .await
                    .map_err(zerr("cannot declare the stats queryable"))?,
            )
        } else {
            None
        };
        let declare = |key: String| {
            let session = session.clone();
            async move {
                session
                    .liveliness()
                    .declare_token(key)
                    .await
                    .map_err(zerr("cannot declare a liveliness token"))
            }
        };
        let mut tokens = Vec::new();
        let mut intake_tokens = Vec::new();
        let streams_tokens = outputs.iter().map(|o| graph::serves_token(&admin, o));
        let ros_tokens = plan
            .node_tokens
            .iter()
            .cloned()
            .chain(plan.streams.iter().filter_map(|sg| sg.pub_token.clone()));
        for key in std::iter::once(admin.clone())
            .chain(streams_tokens)
            .chain(ros_tokens)
        {
            tokens.push(declare(key).await?);
        }
        for key in plan.streams.iter().filter_map(|sg| sg.sub_token.clone()) {
            intake_tokens.push(declare(key).await?);
        }
        let mut background = Vec::new();
        if let Some(h) = &http {
            h.attach(shared.clone());
        }
        if cfg.metrics.log_interval_s > 0 {
            let sh = shared.clone();
            let every = Duration::from_secs(cfg.metrics.log_interval_s);
            background.push(tokio::spawn(async move {
                let mut tick = tokio::time::interval(every);
                tick.tick().await;
                loop {
                    tick.tick().await;
                    for s in sh.snapshot().streams {
                        let c = &s.counters;
                        tracing::info!(
                            stream = s.name,
                            received = c.received,
                            published = c.published,
                            dropped = c.dropped_stale + c.dropped_overrun,
                            malformed = c.malformed,
                            deadline_cut = c.deadline_cut,
                            level = s.level,
                            p50_ms = s.e2e.p50_ms,
                            p99_ms = s.e2e.p99_ms,
                            "stream stats"
                        );
                    }
                }
            }));
        }
        shared.serving.store(true, Ordering::SeqCst);
        tracing::info!(
            node = cfg.node.name,
            %zid,
            streams = cfg.streams.len(),
            liveliness = admin,
            ros_tokens = plan.node_tokens.len() + 2 * intake_tokens.len(),
            "daemon running"
        );
        Ok(Daemon {
            session,
            owns_session: false,
            shared,
            subscribers,
            workers,
            queryable,
            intake_tokens,
            tokens,
            background,
            http,
            drain_timeout: Duration::from_millis(cfg.node.drain_timeout_ms),
        })
    }

    /// Current stats of every stream.
    pub fn snapshot(&self) -> StatsSnapshot {
        self.shared.snapshot()
    }

    /// The zenoh session id.
    pub fn zid(&self) -> String {
        self.shared.zid.clone()
    }

    /// The bound address of the HTTP endpoint (`/metrics`, `/healthz`, `/readyz`), if enabled.
    pub fn prometheus_addr(&self) -> Option<SocketAddr> {
        self.http.as_ref().map(|h| h.addr())
    }

    /// Why the daemon is not ready (what `/readyz` answers with 503), or `None` when it is:
    /// serving, and every stream's worker alive.
    pub fn not_ready(&self) -> Option<String> {
        self.shared.not_ready()
    }

    /// The session the daemon runs on.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Stops intake, lets every stream finish its queued and in-flight frames (up to
    /// `node.drain_timeout_ms`), withdraws the admin keys and closes an owned session.
    /// Returns the final stats.
    pub async fn shutdown(mut self) -> Result<StatsSnapshot> {
        let _span = tracing::info_span!("daemon_shutdown").entered();
        self.shared.serving.store(false, Ordering::SeqCst);
        for s in self.subscribers.drain(..) {
            if let Err(e) = s.undeclare().await {
                tracing::warn!("undeclaring a subscriber failed: {e}");
            }
        }
        for t in self.intake_tokens.drain(..) {
            let _ = t.undeclare().await;
        }
        for e in &self.shared.streams {
            e.queue.close();
        }
        let drain = async {
            for w in self.workers.drain(..) {
                let _ = w.await;
            }
        };
        if tokio::time::timeout(self.drain_timeout, drain)
            .await
            .is_err()
        {
            for e in &self.shared.streams {
                let left = e.queue.len() as u64;
                e.stats
                    .c
                    .dropped_shutdown
                    .fetch_add(left, Ordering::Relaxed);
            }
            tracing::warn!(
                timeout_ms = self.drain_timeout.as_millis() as u64,
                "drain timed out; queued frames dropped"
            );
        }
        for w in self.workers.drain(..) {
            w.abort();
        }
        for b in self.background.drain(..) {
            b.abort();
        }
        if let Some(q) = self.queryable.take() {
            let _ = q.undeclare().await;
        }
        for t in self.tokens.drain(..) {
            let _ = t.undeclare().await;
        }
        let snap = self.shared.snapshot();
        self.http.take();
        if self.owns_session {
            self.session
                .close()
                .await
                .map_err(zerr("closing the zenoh session"))?;
        }
        tracing::info!("daemon stopped");
        Ok(snap)
    }
}

/// Asks every node matching `<admin_prefix>/*/stats` for its stats (JSON) over `session`,
/// waiting at most `timeout`.
pub async fn query_stats(
    session: &zenoh::Session,
    admin_prefix: &str,
    timeout: Duration,
) -> Result<Vec<serde_json::Value>> {
    let replies = session
        .get(format!("{admin_prefix}/*/stats"))
        .timeout(timeout)
        .await
        .map_err(zerr("stats query"))?;
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        match r.result() {
            Ok(sample) => {
                let v = serde_json::from_slice(&sample.payload().to_bytes())
                    .map_err(|e| Error::Other(format!("stats from {}: {e}", sample.key_expr())))?;
                out.push(v);
            }
            Err(e) => tracing::warn!("stats query error reply: {e:?}"),
        }
    }
    Ok(out)
}

/// Runs the daemon until SIGINT or SIGTERM, then drains and stops (blocking; builds the
/// tokio runtime with `node.io_threads` workers).
pub fn run(cfg: DaemonConfig) -> Result<StatsSnapshot> {
    cfg.validate()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(cfg.node.io_threads)
        .thread_name("gpcd-io")
        .enable_all()
        .build()
        .map_err(Error::IoPlain)?;
    rt.block_on(async move {
        #[cfg(unix)]
        let notifier = notify::Notifier::from_env()?.map(Arc::new);
        let d = Daemon::start(cfg).await?;
        #[cfg(unix)]
        let watchdog = notifier.as_ref().and_then(|n| {
            let streams = d.shared.streams.len();
            n.send_or_warn(&format!("READY=1\nSTATUS=serving {streams} stream(s)"));
            let every = n.watchdog_interval()?;
            tracing::info!(
                every_ms = every.as_millis() as u64,
                "feeding the systemd watchdog"
            );
            Some(stream::AbortOnDrop(tokio::spawn(feed_watchdog(
                n.clone(),
                every,
                d.shared.clone(),
            ))))
        });
        wait_for_signal().await?;
        tracing::info!("signal received: draining");
        #[cfg(unix)]
        {
            drop(watchdog);
            if let Some(n) = &notifier {
                n.send_or_warn("STOPPING=1\nSTATUS=draining");
            }
        }
        d.shutdown().await
    })
}

/// Sends `WATCHDOG=1` every `every` while the daemon is ready ([`Shared::not_ready`]): a
/// stalled or stopped worker stops the pings, so systemd restarts the service after
/// `WatchdogSec`.
#[cfg(unix)]
async fn feed_watchdog(n: Arc<notify::Notifier>, every: Duration, shared: Arc<Shared>) {
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut starving = false;
    loop {
        tick.tick().await;
        match shared.not_ready() {
            None => {
                n.send_or_warn("WATCHDOG=1");
                if starving {
                    tracing::warn!("ready again: feeding the systemd watchdog");
                    n.send_or_warn("STATUS=ready again");
                    starving = false;
                }
            }
            Some(why) if !starving => {
                tracing::error!(%why, "not ready: no longer feeding the systemd watchdog");
                n.send_or_warn(&format!("STATUS=not ready: {why}"));
                starving = true;
            }
            Some(_) => {}
        }
    }
}

async fn wait_for_signal() -> Result<()> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate()).map_err(Error::IoPlain)?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r.map_err(Error::IoPlain),
            _ = term.recv() => Ok(()),
        }
    }
    #[cfg(not(unix))]
    {
        tokio::signal::ctrl_c().await.map_err(Error::IoPlain)
    }
}
