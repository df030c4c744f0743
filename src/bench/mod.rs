//! Benchmark drivers behind the `gpcd bench-*` commands. Each returns plain timing records;
//! the CLI prints them. Timings are wall clock, best of N repetitions after one warm-up.

pub mod metrics;

use std::time::Instant;

/// Wall-clock timings of one benchmarked operation.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Timing {
    /// What was measured.
    pub name: String,
    /// Fastest repetition, seconds.
    pub best_s: f64,
    /// Median repetition, seconds.
    pub median_s: f64,
    /// Timed repetitions (after one untimed warm-up).
    pub reps: usize,
}

/// Times `f` `reps` times (at least once) after one warm-up call; returns the timing and the
/// last result.
pub fn time_best_of<T>(name: &str, reps: usize, mut f: impl FnMut() -> T) -> (Timing, T) {
    let mut out = f();
    let reps = reps.max(1);
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = Instant::now();
        out = f();
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let t = Timing {
        name: name.to_string(),
        best_s: times[0],
        median_s: times[times.len() / 2],
        reps,
    };
    tracing::info!(name, best_s = t.best_s, median_s = t.median_s, "timed");
    (t, out)
}
