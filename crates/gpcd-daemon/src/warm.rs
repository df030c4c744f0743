//! Keeping the compute threads awake just before a frame is due.
//!
//! On virtual machines and power-managed CPUs an idle core wakes slowly and runs the first
//! milliseconds of work cold: measured here (2-vCPU VM, gpcd-scan on a VLP-16 frame) a frame
//! that arrives after 75 ms of idle took about 1.3× as long as one that follows another
//! directly. A stream with `warm_ahead_ms > 0` learns its frame period from arrivals and,
//! that long before the next frame is due, has every compute thread spin until the frame
//! arrives (at most twice `warm_ahead_ms`), yielding so that other threads still run; after
//! frames over [`LARGE_FRAME_BYTES`] one compute thread stays idle, leaving its core to the
//! I/O threads that receive the next one (on 2 cores, spinning both slowed HDL-64E frames'
//! delivery: p99 109 ms against 90 ms unwarmed). It trades CPU time (`2 × warm_ahead_ms` per
//! period and compute thread at most) for latency; off by default in code.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Spinning compute threads, shared by every stream of a pool: any frame's work stops them,
/// and they never start while a frame is being computed (they would take its threads).
#[derive(Debug, Default)]
pub struct Warmer {
    state: Arc<WarmState>,
}

#[derive(Debug, Default)]
struct WarmState {
    spinning: AtomicBool,
    /// Frames submitted to the pool and not finished (abandoned ones included).
    in_flight: AtomicUsize,
}

impl Warmer {
    /// Has the threads of `pool` (all but `keep_free` of them, at least one) spin until a
    /// frame starts, [`Warmer::stop`], or `longest` has passed. Does nothing while a frame
    /// is in flight (returns whether it started).
    pub fn start(&self, pool: &rayon::ThreadPool, longest: Duration, keep_free: usize) -> bool {
        if self.state.in_flight.load(Ordering::Acquire) > 0 {
            return false;
        }
        self.state.spinning.store(true, Ordering::Release);
        let state = self.state.clone();
        pool.spawn_broadcast(move |ctx| {
            // Threads kept free leave their cores to the I/O threads delivering the frame.
            if ctx.index() < keep_free.min(ctx.num_threads() - 1) {
                return;
            }
            let t = Instant::now();
            while state.spinning.load(Ordering::Acquire)
                && state.in_flight.load(Ordering::Acquire) == 0
                && t.elapsed() < longest
            {
                // Yield rather than only spin: the core stays awake, yet the I/O threads
                // that deliver the very frame being waited for still get it (on 2 cores a
                // pure spin delayed HDL-64E frames' arrival).
                std::thread::yield_now();
            }
        });
        true
    }

    /// Stops the spinning threads (each notices within nanoseconds).
    pub fn stop(&self) {
        self.state.spinning.store(false, Ordering::Release);
    }

    /// A frame's work goes to the pool: spinning stops until [`FrameGuard`] is dropped.
    pub fn frame(&self) -> FrameGuard {
        self.state.in_flight.fetch_add(1, Ordering::AcqRel);
        self.stop();
        FrameGuard {
            state: self.state.clone(),
        }
    }

    /// Whether threads were asked to spin and not yet stopped.
    pub fn is_spinning(&self) -> bool {
        self.state.spinning.load(Ordering::Acquire)
    }
}

/// One frame in flight on the pool (see [`Warmer::frame`]); dropped when its work ends.
#[derive(Debug)]
pub struct FrameGuard {
    state: Arc<WarmState>,
}

impl Drop for FrameGuard {
    fn drop(&mut self) {
        self.state.in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Frames whose payload is larger than this (bytes) take a core to deliver: the warm-up
/// keeps one compute thread free after them.
pub const LARGE_FRAME_BYTES: usize = 4 << 20;

/// A stream's frame period, learned from arrivals (exponential average of the gaps).
#[derive(Clone, Debug, Default)]
pub struct Cadence {
    last: Option<Instant>,
    period: Option<Duration>,
}

/// Gaps longer than this are pauses in the stream, not its period.
const LONGEST_PERIOD: Duration = Duration::from_secs(2);

impl Cadence {
    /// Records a frame arrival.
    pub fn arrived(&mut self, at: Instant) {
        if let Some(last) = self.last {
            let gap = at.saturating_duration_since(last);
            if gap > Duration::ZERO && gap <= LONGEST_PERIOD {
                self.period = Some(match self.period {
                    Some(p) => p.mul_f64(0.8) + gap.mul_f64(0.2),
                    None => gap,
                });
            }
        }
        self.last = Some(at);
    }

    /// When to start warming for the next frame: `ahead` before it is due. `None` before
    /// two arrivals, when frames come faster than `2 × ahead` apart (the threads hardly
    /// idle) or when the stream has paused.
    pub fn warm_at(&self, ahead: Duration, now: Instant) -> Option<Instant> {
        let (last, period) = (self.last?, self.period?);
        if ahead.is_zero() || period <= ahead * 2 {
            return None;
        }
        let due = last + period;
        (due + ahead > now).then(|| due - ahead)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cadence_learns_the_period_and_warms_ahead_of_it() {
        let t0 = Instant::now();
        let mut c = Cadence::default();
        let ahead = Duration::from_millis(8);
        assert_eq!(c.warm_at(ahead, t0), None, "no period before two frames");
        c.arrived(t0);
        assert_eq!(c.warm_at(ahead, t0), None);
        for k in 1..=5u32 {
            c.arrived(t0 + Duration::from_millis(100) * k);
        }
        let last = t0 + Duration::from_millis(500);
        let at = c.warm_at(ahead, last).expect("a period");
        assert_eq!(at, last + Duration::from_millis(92));
        // Fast streams and paused ones are not warmed.
        assert_eq!(c.warm_at(Duration::from_millis(60), last), None);
        assert_eq!(c.warm_at(ahead, last + Duration::from_secs(1)), None);
        // A pause does not enter the period.
        c.arrived(last + Duration::from_secs(5));
        let at = c.warm_at(ahead, last + Duration::from_secs(5)).unwrap();
        assert_eq!(
            at,
            last + Duration::from_secs(5) + Duration::from_millis(92)
        );
    }

    #[test]
    fn warmer_spins_every_thread_until_stopped() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let w = Warmer::default();
        assert!(w.start(&pool, Duration::from_secs(10), 0));
        assert!(w.is_spinning());
        std::thread::sleep(Duration::from_millis(20));
        // Both threads are busy spinning: a job queued now waits until stop().
        let (tx, rx) = std::sync::mpsc::channel();
        pool.spawn(move || tx.send(()).unwrap());
        assert!(rx.recv_timeout(Duration::from_millis(50)).is_err());
        w.stop();
        assert!(rx.recv_timeout(Duration::from_secs(5)).is_ok());
        assert!(!w.is_spinning());
        // A frame in flight stops spinners and keeps new ones from starting.
        w.start(&pool, Duration::from_secs(10), 0);
        std::thread::sleep(Duration::from_millis(20));
        let guard = w.frame();
        let (tx, rx) = std::sync::mpsc::channel();
        pool.spawn(move || tx.send(()).unwrap());
        assert!(rx.recv_timeout(Duration::from_secs(5)).is_ok());
        assert!(!w.start(&pool, Duration::from_secs(10), 0));
        assert!(!w.is_spinning(), "no spinning while a frame is in flight");
        let (tx, rx) = std::sync::mpsc::channel();
        pool.spawn(move || tx.send(()).unwrap());
        assert!(rx.recv_timeout(Duration::from_secs(5)).is_ok());
        drop(guard);
    }
}
