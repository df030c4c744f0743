//! Liveness of the stream workers: what `/readyz` answers and what keeps the systemd
//! watchdog fed ([`crate::notify`]).
//!
//! A worker is alive while its supervisor runs and it is either waiting for a frame or has
//! held the one in hand for less than its stall limit ([`stall_limit`]). A frame is bounded
//! by `overrun_factor × deadline` plus its publication, so a worker past the limit is stuck
//! (e.g. a `block` publisher behind a subscriber that stopped reading).

use crate::config::StreamConfig;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Nanoseconds since the first call in this process, plus one (so never 0).
fn now_ns() -> u64 {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    let e = EPOCH.get_or_init(Instant::now);
    e.elapsed().as_nanos().min(u64::MAX as u128 - 1) as u64 + 1
}

/// How long a worker may hold one frame before it counts as stalled: 4 × the stream's hard
/// limit (`overrun_factor × deadline_ms`), at least 10 s.
pub(crate) fn stall_limit(cfg: &StreamConfig) -> Duration {
    cfg.deadline()
        .mul_f64(4.0 * cfg.overrun_factor.max(1.0))
        .max(Duration::from_secs(10))
}

/// One stream worker's state, written by the worker and read by probes.
#[derive(Debug, Default)]
pub(crate) struct Liveness {
    /// [`now_ns`] when the frame in hand was taken; 0 while waiting for one.
    busy_since: AtomicU64,
    /// The worker's supervisor ended (its queue closed at shutdown, or it was aborted).
    exited: AtomicBool,
}

impl Liveness {
    /// The worker took a frame from its queue.
    pub fn take_frame(&self) {
        self.busy_since.store(now_ns(), Ordering::SeqCst);
    }

    /// The frame in hand is accounted for; returns whether one was in hand.
    pub fn release_frame(&self) -> bool {
        self.busy_since.swap(0, Ordering::SeqCst) != 0
    }

    /// The worker's supervisor ended.
    pub fn mark_exited(&self) {
        self.exited.store(true, Ordering::SeqCst);
    }

    /// Why the worker is not alive, or `None` when it is (see the module docs).
    pub fn problem(&self, stall: Duration) -> Option<String> {
        if self.exited.load(Ordering::SeqCst) {
            return Some("worker stopped".into());
        }
        let since = self.busy_since.load(Ordering::SeqCst);
        if since == 0 {
            return None;
        }
        let held = Duration::from_nanos(now_ns().saturating_sub(since));
        (held > stall).then(|| {
            format!(
                "worker stalled: one frame in hand for {:.1} s (limit {:.1} s)",
                held.as_secs_f64(),
                stall.as_secs_f64()
            )
        })
    }
}

/// Marks a worker exited when dropped: held by its supervisor, so an abort counts too.
pub(crate) struct ExitMark(pub std::sync::Arc<Liveness>);

impl Drop for ExitMark {
    fn drop(&mut self) {
        self.0.mark_exited();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idle_busy_stalled_and_exited_workers() {
        let l = Liveness::default();
        assert_eq!(l.problem(Duration::ZERO), None, "idle is alive");
        l.take_frame();
        assert_eq!(
            l.problem(Duration::from_secs(60)),
            None,
            "busy within the limit"
        );
        std::thread::sleep(Duration::from_millis(5));
        let why = l.problem(Duration::from_millis(1)).expect("stalled");
        assert!(why.contains("stalled"), "{why}");
        assert!(l.release_frame());
        assert!(!l.release_frame(), "nothing in hand any more");
        assert_eq!(l.problem(Duration::ZERO), None);
        let l = std::sync::Arc::new(Liveness::default());
        drop(ExitMark(l.clone()));
        assert_eq!(l.problem(Duration::MAX).as_deref(), Some("worker stopped"));
    }

    #[test]
    fn stall_limit_is_four_hard_limits_and_at_least_ten_seconds() {
        let mut c = StreamConfig::native("s", "a", "b");
        c.deadline_ms = 100.0;
        c.overrun_factor = 2.0;
        assert_eq!(stall_limit(&c), Duration::from_secs(10));
        c.deadline_ms = 5000.0;
        assert_eq!(stall_limit(&c), Duration::from_secs(40));
    }
}
