//! One stream: zenoh samples → latest-wins queue → decode + engine + encode on the compute
//! pool under the frame's deadline → publish. Every received sample ends as exactly one of:
//! published (denoised or passthrough), malformed, dropped_stale, dropped_overrun,
//! dropped_shutdown or publish_errors.

use super::config::{OverrunPolicy, StreamConfig};
use super::degrade::{Degrader, Level, Outcome};
use super::queue::LatestQueue;
use super::stats::StreamStats;
use gpcd_core::geometry::{GridPos, Point3};
use gpcd_core::io::frame::{Frame, FrameCodec, Outgoing, Positions, Received};
use gpcd_denoise::{
    Denoiser, EngineConfig, FlaggedPoints, FrameError, FramePath, RunReport, SourceFrame,
    StepControl,
};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tokio::sync::oneshot;
use zenoh::bytes::ZBytes;

/// A received sample waiting for the worker.
pub(crate) struct Incoming {
    pub payload: ZBytes,
    pub attachment: Option<ZBytes>,
    /// Key the sample arrived on (checked for ros2 streams: type name).
    pub key: String,
    pub arrived: Instant,
}

/// What the compute job made of one frame.
struct Processed {
    out: Vec<u8>,
    report: RunReport,
    points: usize,
    nonfinite: usize,
    no_returns: usize,
    /// Points the method flagged (published as the stream's `flagged` says).
    flagged: usize,
    /// Declared dense but carried NaN/inf (published with `is_dense = false`).
    dense_flag_lie: bool,
    seq: u64,
    stamp_ns: i64,
    decode: Duration,
    engine: Duration,
    encode: Duration,
}

/// Everything a stream worker owns.
pub(crate) struct Worker {
    pub cfg: StreamConfig,
    pub stats: Arc<StreamStats>,
    pub queue: Arc<LatestQueue<Incoming>>,
    pub publisher: zenoh::pubsub::Publisher<'static>,
    pub pool: Arc<rayon::ThreadPool>,
    /// Spins the pool's threads before a frame is due (`warm_ahead_ms`); shared by the
    /// streams of the pool.
    pub warmer: Arc<crate::warm::Warmer>,
    /// The stream's wire codec, chosen once from its `encoding`.
    pub codec: &'static dyn FrameCodec,
    pub primary: Arc<dyn Denoiser>,
    pub fallback: Option<Arc<dyn Denoiser>>,
    pub gid: [u8; 16],
    /// Whether a frame taken from the queue is not yet accounted for (set by `run`), and
    /// whether the supervisor still runs.
    pub live: Arc<crate::health::Liveness>,
}

/// Logs at most one warning per second per stream, counting the ones it swallowed.
struct WarnLimiter {
    last: Option<Instant>,
    suppressed: u64,
}

impl WarnLimiter {
    fn new() -> WarnLimiter {
        WarnLimiter {
            last: None,
            suppressed: 0,
        }
    }

    /// Logs `what: msg (then)` unless a warning went out less than a second ago.
    fn log(&mut self, stream: &str, what: &str, msg: &str, then: &str) {
        let now = Instant::now();
        if self
            .last
            .is_none_or(|l| now.duration_since(l) >= Duration::from_secs(1))
        {
            tracing::warn!(
                stream,
                suppressed = self.suppressed,
                "{what}: {msg} ({then})"
            );
            self.last = Some(now);
            self.suppressed = 0;
        } else {
            self.suppressed += 1;
        }
    }

    fn warn(&mut self, stream: &str, what: &str, msg: &str) {
        self.log(stream, what, msg, "frame skipped")
    }
}

fn wall_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// A decoded wire frame with its positions (FLOAT64 frames far from the origin relative to
/// their centre, zero-range no-returns listed), as the frame path takes it.
struct Decoded {
    frame: Frame,
    pos: Positions,
}

impl SourceFrame for Decoded {
    fn positions(&self) -> &[Point3] {
        &self.pos.xyz
    }
    fn scan_grid(&self, positions: &[Point3]) -> gpcd_core::error::Result<Option<Vec<GridPos>>> {
        Ok(self.frame.scan_grid(positions)?.map(|g| g.pos))
    }
    fn no_returns(&self) -> &[u32] {
        &self.pos.no_return
    }
    fn declared_dense(&self) -> bool {
        self.frame.is_dense
    }
}

/// Decodes (the stream's codec), runs the frame path, re-encodes one frame. Runs on the
/// compute pool.
fn process(
    inc: &Incoming,
    codec: &dyn FrameCodec,
    path: &FramePath<'_>,
    flagged: FlaggedPoints,
) -> Result<Processed, FrameError> {
    let t0 = Instant::now();
    let payload = inc.payload.to_bytes();
    let attachment = inc.attachment.as_ref().map(|a| a.to_bytes());
    let decoded = {
        let _s = tracing::debug_span!("decode", bytes = payload.len()).entered();
        // The size cap from the header, before decoding copies the point data.
        let declared = codec
            .declared_points(&payload)
            .map_err(FrameError::Malformed)?;
        if declared > path.max_points {
            return Err(FrameError::Malformed(gpcd_core::error::Error::Frame(
                format!(
                    "frame declares {declared} points, over the stream's max_points {}",
                    path.max_points
                ),
            )));
        }
        let frame = codec
            .decode(&Received {
                key: &inc.key,
                payload: &payload,
                attachment: attachment.as_deref(),
            })
            .map_err(FrameError::Malformed)?;
        let pos = frame.positions().map_err(FrameError::Malformed)?;
        Decoded { frame, pos }
    };
    let decode = t0.elapsed();
    let mut d = path.denoise(&decoded)?;
    let t_enc = Instant::now();
    let n_flagged = flagged.apply(&mut d.output.points, &d.output.flags);
    let mut frame = decoded.frame;
    // Unmoved points (NaN, no-returns, points the method left) keep their bytes; FLOAT64
    // points get the method's displacement added in f64.
    frame
        .write_moved(&decoded.pos, &d.output.points)
        .map_err(FrameError::Method)?;
    if d.dense_flag_lie || (n_flagged > 0 && flagged == FlaggedPoints::Nan) {
        // The output carries NaN entries (the input's, or flagged points): tell consumers.
        frame.is_dense = false;
    }
    let bytes = {
        let _s = tracing::debug_span!("encode").entered();
        codec.encode(&frame).map_err(FrameError::Malformed)?
    };
    Ok(Processed {
        out: bytes,
        report: d.output.report,
        points: decoded.pos.xyz.len(),
        nonfinite: d.nonfinite,
        no_returns: d.no_returns,
        flagged: n_flagged,
        dense_flag_lie: d.dense_flag_lie,
        seq: frame.seq,
        stamp_ns: frame.stamp_ns,
        decode: decode + d.prepare,
        engine: d.engine,
        encode: t_enc.elapsed(),
    })
}

/// Mutable per-stream state owned by the worker task.
struct State {
    degrader: Degrader,
    /// Time kept back before the deadline for what runs after the engine stops starting
    /// steps (the last tile steps, encode, publish), seconds, learned from past frames.
    tail_estimate: f64,
    /// A computation abandoned at the hard limit that may still occupy the pool.
    abandoned: Option<oneshot::Receiver<Result<Processed, FrameError>>>,
    out_seq: i64,
    warn: WarnLimiter,
    /// Warnings about dense flags that lie (the frames are processed, so apart from `warn`).
    lie_warn: WarnLimiter,
    cadence: crate::warm::Cadence,
    /// Payload size of the last frame, bytes.
    last_bytes: usize,
}

impl Worker {
    /// Runs until the queue is closed and drained.
    pub async fn run(self: Arc<Self>) {
        let mut st = State {
            degrader: Degrader::new(
                self.cfg.degrade.clone(),
                self.cfg.deadline(),
                self.fallback.is_some(),
            ),
            tail_estimate: 0.0,
            abandoned: None,
            out_seq: 0,
            warn: WarnLimiter::new(),
            lie_warn: WarnLimiter::new(),
            cadence: crate::warm::Cadence::default(),
            last_bytes: 0,
        };
        let ahead = Duration::from_secs_f64(self.cfg.warm_ahead_ms.max(0.0) / 1e3);
        loop {
            let next = match st.cadence.warm_at(ahead, Instant::now()) {
                // Pop is cancel-safe: an item leaves the queue only when returned.
                Some(at) => tokio::select! {
                    biased;
                    inc = self.queue.pop() => inc,
                    _ = tokio::time::sleep_until(at.into()) => {
                        let free = usize::from(st.last_bytes > crate::warm::LARGE_FRAME_BYTES);
                        if self.warmer.start(&self.pool, ahead * 2, free) {
                            self.stats.c.warm_ups.fetch_add(1, Ordering::Relaxed);
                        }
                        self.queue.pop().await
                    }
                },
                None => self.queue.pop().await,
            };
            let Some(inc) = next else { break };
            st.cadence.arrived(inc.arrived);
            st.last_bytes = inc.payload.len();
            self.live.take_frame();
            self.handle(inc, &mut st).await;
            self.live.release_frame();
        }
        tracing::debug!(stream = self.cfg.name, "worker drained");
    }

    async fn publish(&self, bytes: Vec<u8>, st: &mut State) -> bool {
        let mut put = self.publisher.put(ZBytes::from(bytes));
        st.out_seq += 1;
        if let Some(a) = self.codec.attachment(&Outgoing {
            seq: st.out_seq,
            stamp_ns: wall_ns(),
            gid: self.gid,
        }) {
            put = put.attachment(ZBytes::from(a));
        }
        match put.await {
            Ok(()) => {
                self.stats.c.published.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(e) => {
                self.stats.c.publish_errors.fetch_add(1, Ordering::Relaxed);
                st.warn
                    .warn(&self.cfg.name, "publish failed", &e.to_string());
                false
            }
        }
    }

    /// Publishes the input unchanged (or drops it) after an overrun, and tells the degrader.
    async fn overrun(&self, inc: &Incoming, st: &mut State, why: &str) {
        let c = &self.stats.c;
        c.overrun.fetch_add(1, Ordering::Relaxed);
        st.warn.warn(&self.cfg.name, "overrun", why);
        match self.cfg.on_overrun {
            OverrunPolicy::Drop => {
                c.dropped_overrun.fetch_add(1, Ordering::Relaxed);
            }
            OverrunPolicy::Passthrough => {
                if self.publish(inc.payload.to_bytes().into_owned(), st).await {
                    c.passthrough.fetch_add(1, Ordering::Relaxed);
                    self.stats.e2e.record(inc.arrived.elapsed());
                }
            }
        }
        let t = st.degrader.observe(&Outcome {
            overrun: true,
            ..Outcome::default()
        });
        self.apply_transition(st, t);
    }

    fn apply_transition(&self, st: &State, t: Option<super::degrade::Transition>) {
        let (level, cap) = st.degrader.gauges();
        self.stats.level.store(level, Ordering::Relaxed);
        self.stats.step_cap.store(cap, Ordering::Relaxed);
        let Some(t) = t else { return };
        if t.down {
            self.stats.c.degraded.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(stream = self.cfg.name, from = ?t.from, to = ?t.to, "degrading: frames keep missing the deadline");
        } else {
            self.stats.c.recovered.fetch_add(1, Ordering::Relaxed);
            tracing::info!(stream = self.cfg.name, from = ?t.from, to = ?t.to, "recovering: frames finish with slack");
        }
    }

    async fn handle(&self, inc: Incoming, st: &mut State) {
        let stats = &self.stats;
        let c = &stats.c;
        let deadline = self.cfg.deadline();
        stats.queue.record(inc.arrived.elapsed());
        let span = tracing::info_span!(
            "frame",
            stream = self.cfg.name.as_str(),
            seq = tracing::field::Empty
        );

        // The pool is still busy with an abandoned computation: do not queue behind it.
        if let Some(rx) = &mut st.abandoned {
            match rx.try_recv() {
                Err(oneshot::error::TryRecvError::Empty) => {
                    self.overrun(&inc, st, "compute pool still busy with an abandoned frame")
                        .await;
                    return;
                }
                _ => st.abandoned = None,
            }
        }

        let level = st.degrader.level();
        let denoiser = match (level, &self.fallback) {
            (Level::Fallback, Some(f)) => {
                c.fallback_frames.fetch_add(1, Ordering::Relaxed);
                f.clone()
            }
            _ => self.primary.clone(),
        };
        let cap = st.degrader.step_cap();
        let reserve = Duration::from_secs_f64(self.cfg.reserve_ms / 1e3 + st.tail_estimate);
        let engine_deadline = inc.arrived + deadline.saturating_sub(reserve);
        let engine = EngineConfig {
            frame: self.cfg.engine_frame(),
            max_owned: self.cfg.max_owned,
            halo: self.cfg.halo,
            control: StepControl {
                deadline: Some(engine_deadline),
                max_steps: cap,
            },
        };
        let hard = inc.arrived + deadline.mul_f64(self.cfg.overrun_factor);

        let (tx, mut rx) = oneshot::channel();
        let inc = Arc::new(inc);
        {
            let guard = self.warmer.frame();
            let inc = inc.clone();
            let (codec, max_points, flagged) = (self.codec, self.cfg.max_points, self.cfg.flagged);
            let span = span.clone();
            let stats = self.stats.clone();
            self.pool.spawn(move || {
                let path = FramePath {
                    denoiser: denoiser.as_ref(),
                    engine,
                    max_points,
                };
                // A panic in decode, method or encode fails this frame only.
                let r = span.in_scope(|| {
                    gpcd_core::util::guard::catch(|| process(&inc, codec, &path, flagged))
                        .unwrap_or_else(|msg| {
                            stats.c.panics.fetch_add(1, Ordering::Relaxed);
                            Err(FrameError::Method(gpcd_core::error::Error::Other(format!(
                                "panicked: {msg}"
                            ))))
                        })
                });
                drop(guard);
                let _ = tx.send(r);
            });
        }
        let result = tokio::time::timeout_at(hard.into(), &mut rx).await;
        let r = match result {
            Err(_) => {
                st.abandoned = Some(rx);
                self.overrun(
                    &inc,
                    st,
                    &format!(
                        "computation exceeded {:.0} ms",
                        (hard - inc.arrived).as_secs_f64() * 1e3
                    ),
                )
                .await;
                return;
            }
            Ok(Err(_)) => Err(FrameError::Method(gpcd_core::error::Error::Other(
                "compute job vanished".into(),
            ))),
            Ok(Ok(r)) => r,
        };
        match r {
            Err(FrameError::Malformed(m)) => {
                c.malformed.fetch_add(1, Ordering::Relaxed);
                st.warn
                    .warn(&self.cfg.name, "malformed frame", &m.to_string());
            }
            Err(FrameError::Method(m)) => {
                c.method_errors.fetch_add(1, Ordering::Relaxed);
                st.warn
                    .warn(&self.cfg.name, "method failed", &m.to_string());
                if self.publish(inc.payload.to_bytes().into_owned(), st).await {
                    c.passthrough.fetch_add(1, Ordering::Relaxed);
                    stats.e2e.record(inc.arrived.elapsed());
                }
            }
            Ok(p) => {
                span.record("seq", p.seq);
                if p.dense_flag_lie {
                    c.dense_flag_lies.fetch_add(1, Ordering::Relaxed);
                    st.lie_warn.log(
                        &self.cfg.name,
                        "frame declared dense",
                        &format!("{} of {} points are NaN/inf", p.nonfinite, p.points),
                        "processed as not dense",
                    );
                }
                stats.compute.record(p.decode + p.engine + p.encode);
                let rep = &p.report;
                // Under a step cap every tile reports "cut" (it did fewer steps than planned);
                // the deadline stopped one only if it got fewer steps than the cap allows.
                // (Engine passthrough tiles below min_points report 0 of 0 steps; they only
                // occur in clouds of a handful of points.)
                let deadline_cut = rep.cut_tiles > 0 && cap.is_none_or(|c| rep.steps_min < c);
                let t_pub = Instant::now();
                let ok = self.publish(p.out, st).await;
                let done = Instant::now();
                let e2e = done - inc.arrived;
                // Feedback for the next frame's engine deadline: how long after this frame's
                // engine deadline it was published (the last tile steps, encode, publish).
                // Fast attack when the deadline was binding or missed, slow decay otherwise.
                let tail = done
                    .saturating_duration_since(engine_deadline)
                    .as_secs_f64()
                    .min(deadline.as_secs_f64());
                let late = e2e.as_secs_f64() * 1e3 > self.cfg.deadline_ms - self.cfg.reserve_ms;
                st.tail_estimate = if deadline_cut || late {
                    tail.max(0.8 * st.tail_estimate + 0.2 * tail)
                } else {
                    0.95 * st.tail_estimate
                };
                if ok {
                    stats.e2e.record(e2e);
                    c.points.fetch_add(p.points as u64, Ordering::Relaxed);
                    c.nonfinite_points
                        .fetch_add(p.nonfinite as u64, Ordering::Relaxed);
                    c.no_return_points
                        .fetch_add(p.no_returns as u64, Ordering::Relaxed);
                    c.flagged_points
                        .fetch_add(p.flagged as u64, Ordering::Relaxed);
                    if deadline_cut {
                        c.deadline_cut.fetch_add(1, Ordering::Relaxed);
                        c.cut_tiles
                            .fetch_add(rep.cut_tiles as u64, Ordering::Relaxed);
                    }
                    let age = wall_ns() - p.stamp_ns;
                    if (0..3_600_000_000_000).contains(&age) {
                        stats.source_age.record(Duration::from_nanos(age as u64));
                    }
                }
                let _e = span.enter();
                tracing::debug!(
                    points = p.points,
                    flagged = p.flagged,
                    tiles = rep.tiles,
                    cut_tiles = rep.cut_tiles,
                    steps_min = rep.steps_min,
                    steps_max = rep.steps_max,
                    decode_ms = p.decode.as_secs_f64() * 1e3,
                    engine_ms = p.engine.as_secs_f64() * 1e3,
                    encode_ms = p.encode.as_secs_f64() * 1e3,
                    publish_ms = t_pub.elapsed().as_secs_f64() * 1e3,
                    e2e_ms = e2e.as_secs_f64() * 1e3,
                    "frame done"
                );
                drop(_e);
                let t = st.degrader.observe(&Outcome {
                    deadline_cut,
                    overrun: false,
                    steps_min: rep.steps_min,
                    steps_max: rep.steps_max,
                    latency: e2e,
                });
                self.apply_transition(st, t);
            }
        }
    }
}

/// Aborts the task when dropped (a supervisor that is itself aborted takes its task along).
pub(crate) struct AbortOnDrop(pub tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Runs `start()` as a task until it returns, starting it again each time it panics;
/// `restarted(message)` is called for every panic. Aborting the supervisor aborts the task.
pub(crate) async fn supervise<F, Fut>(start: F, restarted: impl Fn(String))
where
    F: Fn() -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    loop {
        let mut task = AbortOnDrop(tokio::spawn(start()));
        match (&mut task.0).await {
            Ok(()) => return,
            Err(e) if e.is_panic() => {
                restarted(gpcd_core::util::guard::message(e.into_panic().as_ref()))
            }
            Err(_) => return,
        }
    }
}

/// [`supervise`] for a stream worker: a panic outside the frame's compute job (which has its
/// own catch) restarts the worker with fresh state; a frame in hand then counts as a method
/// error.
pub(crate) async fn supervise_worker(worker: Arc<Worker>) {
    let _exit = crate::health::ExitMark(worker.live.clone());
    let w = worker.clone();
    supervise(
        move || w.clone().run(),
        |msg| {
            let c = &worker.stats.c;
            c.worker_restarts.fetch_add(1, Ordering::Relaxed);
            if worker.live.release_frame() {
                c.method_errors.fetch_add(1, Ordering::Relaxed);
            }
            tracing::error!(
                stream = worker.cfg.name,
                "stream worker panicked ({msg}); restarted"
            );
        },
    )
    .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::io::frame::Frame;
    use gpcd_denoise::{Patch, PatchReport};
    use std::sync::Mutex;

    /// A method that ignores the deadline and takes `ms` per patch (a stuck model).
    struct Stuck {
        ms: u64,
    }
    impl Denoiser for Stuck {
        fn name(&self) -> &str {
            "stuck"
        }
        fn denoise_patch(
            &self,
            _: &mut Patch<'_>,
            _: &StepControl,
        ) -> gpcd_core::Result<PatchReport> {
            std::thread::sleep(Duration::from_millis(self.ms));
            Ok(PatchReport {
                steps_done: 1,
                steps_planned: 1,
            })
        }
    }

    fn frame(seq: u64) -> Frame {
        let pts: Vec<[f32; 3]> = (0..64).map(|i| [i as f32, (i % 8) as f32, 0.0]).collect();
        Frame::from_cloud(&gpcd_core::geometry::PointCloud::new(pts), seq, 0, "t").unwrap()
    }

    /// A method that panics on every patch (a bug in a model).
    struct Panicking;
    impl Denoiser for Panicking {
        fn name(&self) -> &str {
            "panicking"
        }
        fn denoise_patch(
            &self,
            _: &mut Patch<'_>,
            _: &StepControl,
        ) -> gpcd_core::Result<PatchReport> {
            panic!("model bug")
        }
    }

    type Outputs = Arc<Mutex<Vec<(Instant, Vec<u8>)>>>;

    /// Runs a native stream "t/in" → "t/out" with `method` on one compute thread inside a
    /// fresh runtime and loopback-less zenoh session: pushes `frames` 100 ms apart, closes
    /// the queue, waits for the worker (supervised, as the daemon runs it) and returns the
    /// counters, what was sent (time, bytes) and what came out.
    fn run_stream(
        cfg: StreamConfig,
        method: Arc<dyn Denoiser>,
        frames: u64,
    ) -> (
        crate::stats::CounterSnapshot,
        Vec<(Instant, Vec<u8>)>,
        Vec<(Instant, Vec<u8>)>,
    ) {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let mut zc = zenoh::Config::default();
            zc.insert_json5("scouting/multicast/enabled", "false")
                .unwrap();
            zc.insert_json5("listen/endpoints", "[]").unwrap();
            let z = zenoh::open(zc).await.unwrap();
            let got: Outputs = Arc::default();
            let g = got.clone();
            let _sub = z
                .declare_subscriber("t/out")
                .callback(move |s| {
                    let b = s.payload().to_bytes().into_owned();
                    g.lock().unwrap().push((Instant::now(), b));
                })
                .await
                .unwrap();
            let stats = Arc::new(StreamStats::default());
            let queue = Arc::new(LatestQueue::new(8));
            let w = Worker {
                cfg,
                stats: stats.clone(),
                queue: queue.clone(),
                publisher: z.declare_publisher("t/out").await.unwrap(),
                pool: Arc::new(
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(1)
                        .build()
                        .unwrap(),
                ),
                warmer: Default::default(),
                codec: crate::WireEncoding::Native.codec(),
                primary: method,
                fallback: None,
                gid: [0; 16],
                live: Default::default(),
            };
            let worker = tokio::spawn(supervise_worker(Arc::new(w)));
            let mut sent = Vec::new();
            for seq in 1..=frames {
                let bytes = gpcd_core::io::frame::native::encode(&frame(seq));
                sent.push((Instant::now(), bytes.clone()));
                queue.push(Incoming {
                    payload: ZBytes::from(bytes),
                    attachment: None,
                    key: "t/in".into(),
                    arrived: Instant::now(),
                });
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            queue.close();
            worker.await.unwrap();
            tokio::time::sleep(Duration::from_millis(200)).await;
            let got = got.lock().unwrap().clone();
            (stats.c.snapshot(), sent, got)
        })
    }

    #[test]
    fn a_stuck_method_never_blocks_the_stream() {
        let cfg = StreamConfig {
            deadline_ms: 50.0,
            overrun_factor: 1.0,
            queue_depth: 8,
            ..StreamConfig::native("s", "t/in", "t/out")
        };
        let (c, sent, got) = run_stream(cfg, Arc::new(Stuck { ms: 1500 }), 4);
        // Frame 1 overran the 50 ms limit; frames 2–4 found the pool still busy. Each was
        // passed through at once instead of waiting 1.5 s for the stuck computation.
        assert_eq!((c.overrun, c.passthrough, c.published), (4, 4, 4), "{c:?}");
        assert_eq!(got.len(), 4);
        for ((t_out, out), (t_in, inp)) in got.iter().zip(&sent) {
            assert_eq!(out, inp, "passthrough is the input, byte for byte");
            assert!(*t_out - *t_in < Duration::from_millis(1000));
        }
        assert!(c.degraded >= 1, "an overrun steps the ladder down: {c:?}");
    }

    #[test]
    fn a_panicking_method_fails_its_frames_and_the_stream_goes_on() {
        let cfg = StreamConfig {
            deadline_ms: 2000.0,
            queue_depth: 8,
            ..StreamConfig::native("s", "t/in", "t/out")
        };
        // Without the catch the first panic would abort the whole process (rayon's default).
        let (c, sent, got) = run_stream(cfg, Arc::new(Panicking), 3);
        assert_eq!(
            (c.method_errors, c.panics, c.passthrough, c.published),
            (3, 3, 3, 3),
            "{c:?}"
        );
        assert_eq!(c.worker_restarts, 0);
        let outs: Vec<&Vec<u8>> = got.iter().map(|(_, b)| b).collect();
        let ins: Vec<&Vec<u8>> = sent.iter().map(|(_, b)| b).collect();
        assert_eq!(outs, ins, "each failed frame is published unchanged");
    }

    #[test]
    fn a_panicking_task_is_restarted_until_it_finishes() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let runs = Arc::new(std::sync::atomic::AtomicU32::new(0));
        let seen = Arc::new(Mutex::new(Vec::new()));
        let (r, s) = (runs.clone(), seen.clone());
        rt.block_on(supervise(
            move || {
                let r = r.clone();
                async move {
                    if r.fetch_add(1, Ordering::SeqCst) < 2 {
                        panic!("attempt failed");
                    }
                }
            },
            move |m| s.lock().unwrap().push(m),
        ));
        assert_eq!(runs.load(Ordering::SeqCst), 3);
        assert_eq!(*seen.lock().unwrap(), vec!["attempt failed"; 2]);
    }

    #[test]
    fn codec_content_types_are_the_zenoh_encodings_peers_expect() {
        use zenoh::bytes::Encoding;
        let native = Encoding::from(crate::WireEncoding::Native.content_type());
        assert_eq!(
            native,
            Encoding::APPLICATION_OCTET_STREAM.with_schema("gpcd/native-frame-v1")
        );
        let ros2 = Encoding::from(crate::WireEncoding::Ros2.content_type());
        assert_eq!(ros2, Encoding::APPLICATION_CDR);
    }
}
