//! One stream: zenoh samples → latest-wins queue → decode + engine + encode on the compute
//! pool under the frame's deadline → publish. Every received sample ends as exactly one of:
//! published (denoised or passthrough), malformed, dropped_stale, dropped_overrun,
//! dropped_shutdown or publish_errors.

use super::config::{OverrunPolicy, StreamConfig, WireEncoding};
use super::degrade::{Degrader, Level, Outcome};
use super::queue::LatestQueue;
use super::stats::StreamStats;
use gpcd_core::error::Error;
use gpcd_core::io::frame::ros2::{Attachment, POINTCLOUD2_TYPE, TopicKey};
use gpcd_denoise::{Denoiser, Engine, EngineConfig, RunReport, StepControl};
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
    seq: u64,
    stamp_ns: i64,
    decode: Duration,
    engine: Duration,
    encode: Duration,
}

/// Why a frame produced no denoised output.
enum JobError {
    /// The input is not a usable frame: counted as malformed, nothing published.
    Malformed(String),
    /// The frame is fine but the method failed: the input is published unchanged.
    Method(String),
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
    pub primary: Arc<dyn Denoiser>,
    pub fallback: Option<Arc<dyn Denoiser>>,
    pub gid: [u8; 16],
}

/// Logs at most one warning per second per stream, counting the ones it swallowed.
struct WarnLimiter {
    last: Option<Instant>,
    suppressed: u64,
}

impl WarnLimiter {
    fn warn(&mut self, stream: &str, what: &str, msg: &str) {
        let now = Instant::now();
        if self
            .last
            .is_none_or(|l| now.duration_since(l) >= Duration::from_secs(1))
        {
            tracing::warn!(
                stream,
                suppressed = self.suppressed,
                "{what}: {msg} (frame skipped)"
            );
            self.last = Some(now);
            self.suppressed = 0;
        } else {
            self.suppressed += 1;
        }
    }
}

fn wall_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// Decodes, checks, denoises and re-encodes one frame. Runs on the compute pool.
fn process(
    inc: &Incoming,
    enc: WireEncoding,
    max_points: u64,
    denoiser: &dyn Denoiser,
    engine: &EngineConfig,
) -> Result<Processed, JobError> {
    let t0 = Instant::now();
    let bytes = inc.payload.to_bytes();
    let malformed = |e: Error| JobError::Malformed(e.to_string());
    let mut frame = {
        let _s = tracing::debug_span!("decode", bytes = bytes.len()).entered();
        if enc == WireEncoding::Ros2 {
            let key = TopicKey::parse(&inc.key).map_err(malformed)?;
            if key.type_name != POINTCLOUD2_TYPE {
                return Err(JobError::Malformed(format!(
                    "type {:?} on {:?} is not PointCloud2",
                    key.type_name, inc.key
                )));
            }
        }
        let mut f = enc.decode(&bytes).map_err(malformed)?;
        if enc == WireEncoding::Ros2
            && let Some(a) = &inc.attachment
            // rmw_zenoh's attachment carries the sequence number; a missing or foreign
            // attachment does not make the cloud itself unusable.
            && let Ok(a) = Attachment::decode(&a.to_bytes())
        {
            f.seq = a.seq.max(0) as u64;
        }
        f
    };
    let n = frame.len();
    if n == 0 {
        return Err(JobError::Malformed("frame has zero points".into()));
    }
    if n as u64 > max_points {
        return Err(JobError::Malformed(format!(
            "{n} points exceeds the stream's max_points {max_points}"
        )));
    }
    let xyz = frame.xyz().map_err(malformed)?;
    let nonfinite = xyz
        .iter()
        .filter(|p| !p.iter().all(|c| c.is_finite()))
        .count();
    if frame.is_dense && nonfinite > 0 {
        return Err(JobError::Malformed(format!(
            "declared dense but {nonfinite} of {n} points are NaN/inf"
        )));
    }
    if nonfinite == n {
        return Err(JobError::Malformed(format!(
            "none of the {n} points is finite"
        )));
    }
    let grid = if denoiser.uses_grid() {
        let _s = tracing::debug_span!("grid").entered();
        frame.scan_grid(&xyz).map_err(malformed)?
    } else {
        None
    };
    let t1 = Instant::now();
    let out = Engine::run_grid(denoiser, &xyz, grid.as_ref().map(|g| &g.pos[..]), engine)
        .map_err(|e| JobError::Method(e.to_string()))?;
    let engine_end = Instant::now();
    frame
        .set_xyz(&out.points)
        .map_err(|e| JobError::Method(e.to_string()))?;
    let bytes = {
        let _s = tracing::debug_span!("encode").entered();
        enc.encode(&frame).map_err(malformed)?
    };
    let t3 = Instant::now();
    Ok(Processed {
        out: bytes,
        report: out.report,
        points: n,
        nonfinite,
        seq: frame.seq,
        stamp_ns: frame.stamp_ns,
        decode: t1 - t0,
        engine: engine_end - t1,
        encode: t3 - engine_end,
    })
}

/// Mutable per-stream state owned by the worker task.
struct State {
    degrader: Degrader,
    /// Time kept back before the deadline for what runs after the engine stops starting
    /// steps (the last tile steps, encode, publish), seconds, learned from past frames.
    tail_estimate: f64,
    /// A computation abandoned at the hard limit that may still occupy the pool.
    abandoned: Option<oneshot::Receiver<Result<Processed, JobError>>>,
    last_seq: Option<u64>,
    out_seq: i64,
    warn: WarnLimiter,
    cadence: crate::warm::Cadence,
    /// Payload size of the last frame, bytes.
    last_bytes: usize,
}

impl Worker {
    /// Runs until the queue is closed and drained.
    pub async fn run(self) {
        let mut st = State {
            degrader: Degrader::new(
                self.cfg.degrade.clone(),
                self.cfg.deadline(),
                self.fallback.is_some(),
            ),
            tail_estimate: 0.0,
            abandoned: None,
            last_seq: None,
            out_seq: 0,
            warn: WarnLimiter {
                last: None,
                suppressed: 0,
            },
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
            self.handle(inc, &mut st).await;
        }
        tracing::debug!(stream = self.cfg.name, "worker drained");
    }

    async fn publish(&self, bytes: Vec<u8>, st: &mut State) -> bool {
        let mut put = self.publisher.put(ZBytes::from(bytes));
        if self.cfg.encoding == WireEncoding::Ros2 {
            st.out_seq += 1;
            let a = Attachment {
                seq: st.out_seq,
                source_timestamp_ns: wall_ns(),
                gid: self.gid,
            };
            put = put.attachment(ZBytes::from(a.encode().to_vec()));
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

    /// Publishes the input unchanged (or drops it) after an overrun.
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
                    let t = st.degrader.observe(&Outcome {
                        overrun: true,
                        ..Outcome::default()
                    });
                    self.apply_transition(st, t);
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
            let (enc, max_points) = (self.cfg.encoding, self.cfg.max_points);
            let span = span.clone();
            self.pool.spawn(move || {
                let r =
                    span.in_scope(|| process(&inc, enc, max_points, denoiser.as_ref(), &engine));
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
                let t = st.degrader.observe(&Outcome {
                    overrun: true,
                    ..Outcome::default()
                });
                self.apply_transition(st, t);
                return;
            }
            Ok(Err(_)) => Err(JobError::Method("compute job vanished".into())),
            Ok(Ok(r)) => r,
        };
        match r {
            Err(JobError::Malformed(m)) => {
                c.malformed.fetch_add(1, Ordering::Relaxed);
                st.warn.warn(&self.cfg.name, "malformed frame", &m);
            }
            Err(JobError::Method(m)) => {
                c.method_errors.fetch_add(1, Ordering::Relaxed);
                st.warn.warn(&self.cfg.name, "method failed", &m);
                if self.publish(inc.payload.to_bytes().into_owned(), st).await {
                    c.passthrough.fetch_add(1, Ordering::Relaxed);
                    stats.e2e.record(inc.arrived.elapsed());
                }
            }
            Ok(p) => {
                span.record("seq", p.seq);
                if let Some(last) = st.last_seq
                    && p.seq > last + 1
                {
                    c.seq_gaps.fetch_add(p.seq - last - 1, Ordering::Relaxed);
                }
                if p.seq > 0 {
                    st.last_seq = Some(p.seq);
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

    #[test]
    fn a_stuck_method_never_blocks_the_stream() {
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
            type Outputs = Arc<Mutex<Vec<(Instant, Vec<u8>)>>>;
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
            let cfg = StreamConfig {
                deadline_ms: 50.0,
                overrun_factor: 1.0,
                queue_depth: 8,
                ..StreamConfig::native("s", "t/in", "t/out")
            };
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
                primary: Arc::new(Stuck { ms: 1500 }),
                fallback: None,
                gid: [0; 16],
            };
            let worker = tokio::spawn(w.run());
            let mut sent = Vec::new();
            for seq in 1..=4u64 {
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
            let c = stats.c.snapshot();
            // Frame 1 overran the 50 ms limit; frames 2–4 found the pool still busy. Each was
            // passed through at once instead of waiting 1.5 s for the stuck computation.
            assert_eq!((c.overrun, c.passthrough, c.published), (4, 4, 4), "{c:?}");
            let got = got.lock().unwrap();
            assert_eq!(got.len(), 4);
            for ((t_out, out), (t_in, inp)) in got.iter().zip(&sent) {
                assert_eq!(out, inp, "passthrough is the input, byte for byte");
                assert!(*t_out - *t_in < Duration::from_millis(1000));
            }
            assert!(c.degraded >= 1, "an overrun steps the ladder down: {c:?}");
        });
    }
}
