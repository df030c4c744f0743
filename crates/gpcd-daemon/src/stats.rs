//! Per-stream counters and latency histograms, their JSON snapshot (served on the stats
//! queryable) and the Prometheus text exposition.
//!
//! Histograms are lock-free log-bucketed (16 buckets per octave, ≤ 4.4 % relative error on
//! quantiles) from 1 µs to ~134 s, for the JSON quantiles; alongside, each keeps exact counts
//! for the fixed Prometheus buckets [`PROM_BOUNDS_NS`]. Recording is one atomic add per field.

use gpcd_core::io::frame::SourceSeq;
use serde::Serialize;
use std::collections::HashMap;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

const SUB: f64 = 16.0;
const BUCKETS: usize = 16 * 27 + 1;

/// Upper bounds (`le`) of the Prometheus latency buckets, ns: 0.5 ms to 2.5 s, dense around
/// the 10–100 ms of frame deadlines. A last `+Inf` bucket takes everything above.
pub const PROM_BOUNDS_NS: [u64; 18] = [
    500_000,
    1_000_000,
    2_500_000,
    5_000_000,
    7_500_000,
    10_000_000,
    15_000_000,
    20_000_000,
    30_000_000,
    50_000_000,
    75_000_000,
    100_000_000,
    150_000_000,
    200_000_000,
    300_000_000,
    500_000_000,
    1_000_000_000,
    2_500_000_000,
];

/// Prometheus buckets, `+Inf` included.
const PROM_BUCKETS: usize = PROM_BOUNDS_NS.len() + 1;

/// A latency histogram.
pub struct Histogram {
    buckets: Box<[AtomicU64]>,
    /// Samples per Prometheus bucket (not cumulative): `prom[i]` counts samples in
    /// `(PROM_BOUNDS_NS[i-1], PROM_BOUNDS_NS[i]]`, the last one those above every bound.
    prom: [AtomicU64; PROM_BUCKETS],
    count: AtomicU64,
    sum_ns: AtomicU64,
    max_ns: AtomicU64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            buckets: (0..BUCKETS).map(|_| AtomicU64::new(0)).collect(),
            prom: std::array::from_fn(|_| AtomicU64::new(0)),
            count: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
        }
    }
}

/// Bucket `i ≥ 1` holds values in `(2^((i-1)/16), 2^(i/16)]` µs; bucket 0 holds ≤ 1 µs.
fn bucket(ns: u64) -> usize {
    let us = ns as f64 / 1e3;
    if us <= 1.0 {
        return 0;
    }
    ((us.log2() * SUB).ceil() as usize).min(BUCKETS - 1)
}

fn upper_ms(i: usize) -> f64 {
    2f64.powf(i as f64 / SUB) / 1e3
}

/// Quantiles of a histogram in milliseconds.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LatencySummary {
    /// Samples recorded.
    pub count: u64,
    /// Mean (exact).
    pub mean_ms: f64,
    /// Median (bucket upper bound).
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest sample (exact).
    pub max_ms: f64,
    /// Samples per Prometheus bucket of [`PROM_BOUNDS_NS`] (not cumulative; the last is
    /// `+Inf`). Only for the Prometheus exposition, not in the JSON.
    #[serde(skip)]
    pub prom_buckets: [u64; PROM_BUCKETS],
    /// Sum of all samples, seconds (Prometheus `_sum`; not in the JSON).
    #[serde(skip)]
    pub sum_s: f64,
}

impl Histogram {
    /// Adds one sample.
    pub fn record(&self, d: Duration) {
        let ns = d.as_nanos().min(u64::MAX as u128) as u64;
        self.buckets[bucket(ns)].fetch_add(1, Ordering::Relaxed);
        self.prom[PROM_BOUNDS_NS.partition_point(|&b| b < ns)].fetch_add(1, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
    }

    /// The `q`-quantile (0..=1) in ms: the upper bound of the bucket holding that rank,
    /// capped at the exact maximum; 0 when empty.
    pub fn quantile_ms(&self, q: f64) -> f64 {
        let n = self.count.load(Ordering::Relaxed);
        if n == 0 {
            return 0.0;
        }
        let rank = ((q.clamp(0.0, 1.0) * n as f64).ceil() as u64).max(1);
        let max = self.max_ns.load(Ordering::Relaxed) as f64 / 1e6;
        let mut seen = 0;
        for (i, b) in self.buckets.iter().enumerate() {
            seen += b.load(Ordering::Relaxed);
            if seen >= rank {
                return upper_ms(i).min(max);
            }
        }
        max
    }

    /// Count, mean and quantiles.
    pub fn summary(&self) -> LatencySummary {
        let count = self.count.load(Ordering::Relaxed);
        let sum = self.sum_ns.load(Ordering::Relaxed) as f64 / 1e6;
        LatencySummary {
            count,
            mean_ms: if count > 0 { sum / count as f64 } else { 0.0 },
            p50_ms: self.quantile_ms(0.5),
            p90_ms: self.quantile_ms(0.9),
            p99_ms: self.quantile_ms(0.99),
            max_ms: self.max_ns.load(Ordering::Relaxed) as f64 / 1e6,
            prom_buckets: std::array::from_fn(|i| self.prom[i].load(Ordering::Relaxed)),
            sum_s: self.sum_s(),
        }
    }

    /// Sum of all samples in seconds.
    pub fn sum_s(&self) -> f64 {
        self.sum_ns.load(Ordering::Relaxed) as f64 / 1e9
    }
}

macro_rules! counters {
    ($( $(#[$doc:meta])* $name:ident ),* $(,)?) => {
        /// Monotonic per-stream counters.
        #[derive(Default)]
        pub struct Counters { $( $(#[$doc])* pub $name: AtomicU64, )* }

        /// A copy of [`Counters`] at one instant.
        #[derive(Clone, Debug, Default, Serialize, PartialEq, Eq)]
        pub struct CounterSnapshot { $( $(#[$doc])* pub $name: u64, )* }

        impl Counters {
            /// Reads every counter.
            pub fn snapshot(&self) -> CounterSnapshot {
                CounterSnapshot { $( $name: self.$name.load(Ordering::Relaxed), )* }
            }
        }

        impl CounterSnapshot {
            /// Counts since `earlier` (a snapshot of the same counters taken before).
            pub fn since(&self, earlier: &CounterSnapshot) -> CounterSnapshot {
                CounterSnapshot { $( $name: self.$name.saturating_sub(earlier.$name), )* }
            }

            /// `(name, value)` of every counter, in declaration order.
            pub fn pairs(&self) -> Vec<(&'static str, u64)> {
                vec![ $( (stringify!($name), self.$name), )* ]
            }
        }
    };
}

counters! {
    /// Samples received on the input key.
    received,
    /// Frames refused: undecodable, inconsistent layout, zero points, too many points, no
    /// return at all (every point NaN/inf or at zero range).
    malformed,
    /// Frames evicted from the full latest-wins queue by a newer one.
    dropped_stale,
    /// Frames abandoned past the hard limit with `on_overrun = "drop"`.
    dropped_overrun,
    /// Frames still queued when the drain timeout expired at shutdown, or arriving after.
    dropped_shutdown,
    /// Frames published on the output key.
    published,
    /// Published frames whose positions are the input's (overrun or method error).
    passthrough,
    /// Computations abandoned past `overrun_factor × deadline`.
    overrun,
    /// Method failures on well-formed frames (published as passthrough), panics included.
    method_errors,
    /// Panics caught in a frame's decode, method or encode (also counted in method_errors).
    panics,
    /// Stream workers restarted after a panic outside the frame's work; a frame in hand
    /// then is counted in method_errors (and not published).
    worker_restarts,
    /// zenoh put failures.
    publish_errors,
    /// Published frames where at least one tile stopped at the deadline.
    deadline_cut,
    /// Tiles stopped at the deadline, in total.
    cut_tiles,
    /// Steps down the degradation ladder.
    degraded,
    /// Steps back up the ladder.
    recovered,
    /// Frames processed by the fallback method.
    fallback_frames,
    /// Frames lost before the daemon: gaps in each publisher's sequence numbers, counted
    /// at arrival (native frames' seq, rmw_zenoh attachments' per-GID seq).
    seq_gaps,
    /// Non-finite points passed through untouched, in total.
    nonfinite_points,
    /// Zero-range points (a driver's (0, 0, 0) "no return") masked and passed through
    /// untouched, in total.
    no_return_points,
    /// Frames declared dense (`is_dense`) that carried NaN/inf points: processed as not
    /// dense and published with `is_dense = false`.
    dense_flag_lies,
    /// Points in published frames, in total.
    points,
    /// Points their method flagged (mixed pixels, outliers) in published frames, in total;
    /// published as the stream's `flagged` setting says (`nan` or `keep`).
    flagged_points,
    /// Times the compute threads were set spinning before a frame was due (`warm_ahead_ms`).
    warm_ups,
}

impl CounterSnapshot {
    /// Received frames that were not published, as `(reason, count)`: the `reason` label of
    /// `gpcd_frames_dropped_total`. Each cause is one counter: `stale` ([`dropped_stale`]),
    /// `overrun` ([`dropped_overrun`]), `shutdown` ([`dropped_shutdown`]), `malformed`
    /// ([`malformed`]) and `publish_error` ([`publish_errors`]).
    ///
    /// [`dropped_stale`]: CounterSnapshot::dropped_stale
    /// [`dropped_overrun`]: CounterSnapshot::dropped_overrun
    /// [`dropped_shutdown`]: CounterSnapshot::dropped_shutdown
    /// [`malformed`]: CounterSnapshot::malformed
    /// [`publish_errors`]: CounterSnapshot::publish_errors
    pub fn drops(&self) -> [(&'static str, u64); 5] {
        [
            ("stale", self.dropped_stale),
            ("overrun", self.dropped_overrun),
            ("shutdown", self.dropped_shutdown),
            ("malformed", self.malformed),
            ("publish_error", self.publish_errors),
        ]
    }
}

/// Everything the daemon tracks for one stream.
#[derive(Default)]
pub struct StreamStats {
    /// Counters.
    pub c: Counters,
    /// Arrival → publication.
    pub e2e: Histogram,
    /// Time waiting in the input queue.
    pub queue: Histogram,
    /// Decode + engine + encode on the compute pool.
    pub compute: Histogram,
    /// Source stamp (wall clock) → publication, when the stamp is within an hour of now.
    pub source_age: Histogram,
    /// Current degradation level (0 = full schedule).
    pub level: AtomicU32,
    /// Current step cap (0 = none).
    pub step_cap: AtomicU32,
    /// Whether any subscriber matches the output key right now.
    pub output_matched: AtomicBool,
}

/// One stream in a stats snapshot.
#[derive(Clone, Debug, Serialize)]
pub struct StreamSnapshot {
    pub name: String,
    pub input: String,
    pub output: String,
    pub method: String,
    pub deadline_ms: f64,
    /// 0 = full schedule, then step caps, last = fallback method.
    pub level: u32,
    /// 0 = none.
    pub step_cap: u32,
    /// Some subscriber matches the output key.
    pub output_matched: bool,
    pub counters: CounterSnapshot,
    pub e2e: LatencySummary,
    pub queue: LatencySummary,
    pub compute: LatencySummary,
    pub source_age: LatencySummary,
}

/// What was built and which CPU path runs (`gpcd_build_info`, and `build` in the JSON).
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct BuildInfo {
    /// The crate version (`CARGO_PKG_VERSION`).
    pub version: &'static str,
    /// `GPCD_GIT_SHA` at build time (the Dockerfile passes it), else the checkout's commit
    /// (`git rev-parse --short=12 HEAD`, from build.rs), else `unknown` (no git checkout).
    pub git_sha: &'static str,
    /// The SIMD level the kernels run at on this CPU
    /// ([`gpcd_core::util::cpu::simd_level`]: `avx512`, `avx2+fma` or `portable`).
    pub cpu_path: &'static str,
}

impl BuildInfo {
    /// This binary on this CPU.
    pub fn current() -> BuildInfo {
        BuildInfo {
            version: env!("CARGO_PKG_VERSION"),
            git_sha: option_env!("GPCD_GIT_SHA").unwrap_or("unknown"),
            cpu_path: gpcd_core::util::cpu::simd_level(),
        }
    }
}

/// The daemon's stats (the JSON the stats queryable returns).
#[derive(Clone, Debug, Serialize)]
pub struct StatsSnapshot {
    pub node: String,
    pub zid: String,
    pub uptime_s: f64,
    /// Whether the daemon is ready (`/readyz` answers 200): every stream subscribed and its
    /// worker alive, not shutting down.
    pub ready: bool,
    pub build: BuildInfo,
    pub streams: Vec<StreamSnapshot>,
}

/// A Prometheus label value with `\`, `"` and line breaks escaped.
fn label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl StreamStats {
    /// A snapshot labelled with the stream's identity.
    pub fn snapshot(
        &self,
        name: &str,
        input: &str,
        output: &str,
        method: &str,
        deadline_ms: f64,
    ) -> StreamSnapshot {
        StreamSnapshot {
            name: name.into(),
            input: input.into(),
            output: output.into(),
            method: method.into(),
            deadline_ms,
            level: self.level.load(Ordering::Relaxed),
            step_cap: self.step_cap.load(Ordering::Relaxed),
            output_matched: self.output_matched.load(Ordering::Relaxed),
            counters: self.c.snapshot(),
            e2e: self.e2e.summary(),
            queue: self.queue.summary(),
            compute: self.compute.summary(),
            source_age: self.source_age.summary(),
        }
    }
}

impl StatsSnapshot {
    /// The stream called `name`.
    pub fn stream(&self, name: &str) -> Option<&StreamSnapshot> {
        self.streams.iter().find(|s| s.name == name)
    }

    /// Prometheus text exposition (version 0.0.4): counters as `gpcd_<name>_total`, drops
    /// as `gpcd_frames_dropped_total{reason=…}` ([`CounterSnapshot::drops`]), latencies as
    /// histograms `gpcd_latency_seconds{stage=…}` (cumulative `_bucket{le=…}` over
    /// [`PROM_BOUNDS_NS`], `_sum`, `_count`; since start, so `rate()` gives windows), and
    /// `gpcd_build_info{version, git_sha, cpu_path} 1`.
    pub fn prometheus(&self) -> String {
        let mut out = String::new();
        let node = label(&self.node);
        let b = &self.build;
        let _ = writeln!(
            out,
            "# HELP gpcd_build_info Build and CPU path of this daemon (always 1).\n\
             # TYPE gpcd_build_info gauge\n\
             gpcd_build_info{{node=\"{node}\",version=\"{}\",git_sha=\"{}\",cpu_path=\"{}\"}} 1",
            label(b.version),
            label(b.git_sha),
            label(b.cpu_path)
        );
        let _ = writeln!(
            out,
            "# HELP gpcd_uptime_seconds Seconds since the daemon started.\n\
             # TYPE gpcd_uptime_seconds gauge\ngpcd_uptime_seconds{{node=\"{node}\"}} {}",
            self.uptime_s
        );
        let _ = writeln!(
            out,
            "# HELP gpcd_ready 1 while every stream is subscribed and its worker alive.\n\
             # TYPE gpcd_ready gauge\ngpcd_ready{{node=\"{node}\"}} {}",
            u8::from(self.ready)
        );
        if let Some(first) = self.streams.first() {
            for (i, (name, _)) in first.counters.pairs().iter().enumerate() {
                let _ = writeln!(out, "# TYPE gpcd_{name}_total counter");
                for s in &self.streams {
                    let v = s.counters.pairs()[i].1;
                    let _ = writeln!(out, "gpcd_{name}_total{{stream=\"{}\"}} {v}", s.name);
                }
            }
        }
        let _ = writeln!(
            out,
            "# HELP gpcd_frames_dropped_total Received frames not published, by reason.\n\
             # TYPE gpcd_frames_dropped_total counter"
        );
        for s in &self.streams {
            for (reason, v) in s.counters.drops() {
                let _ = writeln!(
                    out,
                    "gpcd_frames_dropped_total{{stream=\"{}\",reason=\"{reason}\"}} {v}",
                    s.name
                );
            }
        }
        let _ = writeln!(out, "# TYPE gpcd_degradation_level gauge");
        for s in &self.streams {
            let _ = writeln!(
                out,
                "gpcd_degradation_level{{stream=\"{}\"}} {}",
                s.name, s.level
            );
        }
        let _ = writeln!(
            out,
            "# HELP gpcd_latency_seconds Frame latency by stage: e2e (arrival to publication), \
             queue, compute, source_age (source stamp to publication).\n\
             # TYPE gpcd_latency_seconds histogram"
        );
        for s in &self.streams {
            for (stage, l) in [
                ("e2e", &s.e2e),
                ("queue", &s.queue),
                ("compute", &s.compute),
                ("source_age", &s.source_age),
            ] {
                let lab = format!("stream=\"{}\",stage=\"{stage}\"", s.name);
                let mut cumulative = 0;
                for (i, n) in l.prom_buckets.iter().enumerate() {
                    cumulative += n;
                    let le = match PROM_BOUNDS_NS.get(i) {
                        Some(&ns) => format!("{}", ns as f64 / 1e9),
                        None => "+Inf".into(),
                    };
                    let _ = writeln!(
                        out,
                        "gpcd_latency_seconds_bucket{{{lab},le=\"{le}\"}} {cumulative}"
                    );
                }
                let _ = writeln!(out, "gpcd_latency_seconds_sum{{{lab}}} {}", l.sum_s);
                // The +Inf bucket, so that _count matches the buckets even while recording.
                let _ = writeln!(out, "gpcd_latency_seconds_count{{{lab}}} {cumulative}");
            }
        }
        out
    }
}

/// Counts the frames lost before the daemon from each publisher's sequence numbers, as
/// samples arrive (before the latest-wins queue, so planned drops are not gaps).
#[derive(Debug, Default)]
pub struct SeqGaps {
    last: Mutex<HashMap<u128, u64>>,
}

impl SeqGaps {
    /// Publishers followed at most (bounded memory; frames of further ones are not
    /// followed).
    pub const MAX_SOURCES: usize = 64;

    /// Records one arrival; returns how many of its publisher's sequence numbers were
    /// skipped since the previous arrival (0 for a publisher's first frame, a repeat, or a
    /// lower number: a restarted publisher starts again from 1).
    pub fn observe(&self, s: SourceSeq) -> u64 {
        let mut last = self.last.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(prev) = last.get_mut(&s.source) {
            let gap = s.seq.saturating_sub(prev.saturating_add(1));
            *prev = s.seq;
            gap
        } else {
            if last.len() < Self::MAX_SOURCES {
                last.insert(s.source, s.seq);
            }
            0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn build_info_names_the_commit_of_a_git_checkout() {
        let sha = BuildInfo::current().git_sha;
        if std::env::var_os("GPCD_GIT_SHA").is_some() {
            eprintln!("GPCD_GIT_SHA is given from outside ({sha}); build.rs does not ask git");
            return;
        }
        let head = std::process::Command::new("git")
            .args(["-C", env!("CARGO_MANIFEST_DIR"), "rev-parse", "HEAD"])
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned());
        match head {
            Some(head) => assert!(
                sha.len() >= 7 && head.starts_with(sha),
                "build info git_sha {sha:?}, checkout at {head}"
            ),
            None => {
                eprintln!("not a git checkout (or no git): build info says {sha:?}");
                assert_eq!(sha, "unknown");
            }
        }
    }

    #[test]
    fn sequence_gaps_are_counted_per_publisher() {
        let g = SeqGaps::default();
        let at = |source, seq| g.observe(SourceSeq { source, seq });
        assert_eq!(at(1, 5), 0); // first frame of publisher 1
        assert_eq!(at(1, 6), 0);
        assert_eq!(at(1, 9), 2); // 7 and 8 lost
        assert_eq!(at(2, 1), 0); // another publisher has its own numbers
        assert_eq!(at(2, 4), 2);
        assert_eq!(at(1, 10), 0);
        assert_eq!(at(1, 1), 0); // publisher 1 restarted
        assert_eq!(at(1, 3), 1);
        assert_eq!(at(1, 3), 0); // a repeat
        for s in 3..(SeqGaps::MAX_SOURCES as u128 + 10) {
            at(s, 1);
        }
        assert!(g.last.lock().unwrap().len() <= SeqGaps::MAX_SOURCES);
        assert_eq!(at(10_000, 7), 0);
        assert_eq!(at(10_000, 9), 0, "publishers past the cap are not followed");
    }

    #[test]
    fn quantiles_are_within_bucket_resolution() {
        let h = Histogram::default();
        // 1..=1000 ms uniformly: p50 = 500 ms, p99 = 990 ms.
        for i in 1..=1000u64 {
            h.record(Duration::from_millis(i));
        }
        let s = h.summary();
        assert_eq!(s.count, 1000);
        assert!((s.mean_ms - 500.5).abs() < 1e-9);
        let tol = 2f64.powf(1.0 / 16.0);
        assert!(s.p50_ms >= 500.0 && s.p50_ms <= 500.0 * tol, "{}", s.p50_ms);
        assert!(s.p99_ms >= 990.0 && s.p99_ms <= 990.0 * tol, "{}", s.p99_ms);
        assert_eq!(s.max_ms, 1000.0);
        assert_eq!(h.quantile_ms(1.0), 1000.0);
        assert_eq!(Histogram::default().summary(), LatencySummary::default());
        // Extremes land in the end buckets without panicking.
        h.record(Duration::ZERO);
        h.record(Duration::from_secs(100_000));
        assert_eq!(h.quantile_ms(0.0), upper_ms(0).min(100_000_000.0));
    }

    fn one_stream(s: &StreamStats) -> StatsSnapshot {
        StatsSnapshot {
            node: "n".into(),
            zid: "z".into(),
            uptime_s: 1.0,
            ready: true,
            build: BuildInfo::current(),
            streams: vec![s.snapshot("front", "i", "o", "laplacian", 100.0)],
        }
    }

    #[test]
    fn prometheus_text_has_every_counter_per_stream() {
        let s = StreamStats::default();
        s.c.received.fetch_add(3, Ordering::Relaxed);
        s.c.dropped_stale.fetch_add(2, Ordering::Relaxed);
        s.c.publish_errors.fetch_add(1, Ordering::Relaxed);
        s.e2e.record(Duration::from_millis(10));
        let text = one_stream(&s).prometheus();
        assert!(text.contains("gpcd_received_total{stream=\"front\"} 3"));
        assert!(text.contains("gpcd_malformed_total{stream=\"front\"} 0"));
        assert!(text.contains("gpcd_dense_flag_lies_total{stream=\"front\"} 0"));
        assert!(text.contains("gpcd_no_return_points_total{stream=\"front\"} 0"));
        assert!(text.contains("gpcd_latency_seconds_count{stream=\"front\",stage=\"e2e\"} 1"));
        assert!(
            text.contains("# TYPE gpcd_latency_seconds histogram"),
            "{text}"
        );
        assert!(!text.contains("quantile="), "{text}");
        for (reason, n) in [
            ("stale", 2),
            ("overrun", 0),
            ("malformed", 0),
            ("publish_error", 1),
        ] {
            let line =
                format!("gpcd_frames_dropped_total{{stream=\"front\",reason=\"{reason}\"}} {n}");
            assert!(text.contains(&line), "{line} missing in {text}");
        }
        let info = format!(
            "gpcd_build_info{{node=\"n\",version=\"{}\",git_sha=\"{}\",cpu_path=\"{}\"}} 1",
            env!("CARGO_PKG_VERSION"),
            option_env!("GPCD_GIT_SHA").unwrap_or("unknown"),
            gpcd_core::util::cpu::simd_level()
        );
        assert!(text.contains(&info), "{info} missing in {text}");
        assert!(text.contains("gpcd_ready{node=\"n\"} 1"));
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let v = line.rsplit(' ').next().unwrap();
            assert!(v.parse::<f64>().is_ok(), "bad sample line {line:?}");
        }
    }

    #[test]
    fn prometheus_buckets_are_cumulative_with_inclusive_bounds() {
        let s = StreamStats::default();
        // 0.2 ms, exactly 1 ms (le is inclusive), 12 ms, 100 ms, 3 s (above every bound).
        for us in [200, 1_000, 12_000, 100_000, 3_000_000] {
            s.compute.record(Duration::from_micros(us));
        }
        let text = one_stream(&s).prometheus();
        let bucket = |le: &str| -> u64 {
            let key = format!(
                "gpcd_latency_seconds_bucket{{stream=\"front\",stage=\"compute\",le=\"{le}\"}} "
            );
            let line = text
                .lines()
                .find(|l| l.starts_with(&key))
                .unwrap_or_else(|| panic!("no {key} in {text}"));
            line[key.len()..].parse().unwrap()
        };
        let want = [
            ("0.0005", 1),
            ("0.001", 2),
            ("0.01", 2),
            ("0.015", 3),
            ("0.075", 3),
            ("0.1", 4),
            ("2.5", 4),
            ("+Inf", 5),
        ];
        for (le, n) in want {
            assert_eq!(bucket(le), n, "le={le}");
        }
        assert!(text.contains("gpcd_latency_seconds_count{stream=\"front\",stage=\"compute\"} 5"));
        let sum = text
            .lines()
            .find_map(|l| {
                l.strip_prefix("gpcd_latency_seconds_sum{stream=\"front\",stage=\"compute\"} ")
            })
            .unwrap();
        assert!((sum.parse::<f64>().unwrap() - 3.1132).abs() < 1e-9, "{sum}");
        // An empty stage still lists every bucket, all zero.
        assert!(
            text.contains(
                "gpcd_latency_seconds_bucket{stream=\"front\",stage=\"e2e\",le=\"+Inf\"} 0"
            )
        );
        assert_eq!(text.matches("stage=\"queue\",le=").count(), PROM_BUCKETS);
    }

    #[test]
    fn label_values_are_escaped() {
        assert_eq!(label("a\"b\\c\nd"), "a\\\"b\\\\c\\nd");
    }
}
