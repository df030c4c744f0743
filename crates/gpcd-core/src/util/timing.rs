//! Best-of-N wall-clock timing with the process's CPU seconds beside it, for benches and
//! trainers' speed reports.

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
    /// Median CPU seconds per repetition summed over all threads of the process (Linux
    /// `/proc/self/task/*/schedstat`; `None` elsewhere). Less sensitive than wall time to
    /// other jobs on a shared machine: on an idle machine wall ≈ CPU / threads used.
    pub cpu_s: Option<f64>,
}

/// CPU time consumed so far by every thread of this process, in seconds (Linux only).
///
/// Threads that already exited are not counted, so measure with a long-lived pool (rayon's).
pub fn process_cpu_seconds() -> Option<f64> {
    let mut total_ns = 0u64;
    for e in std::fs::read_dir("/proc/self/task").ok()? {
        let p = e.ok()?.path().join("schedstat");
        let s = std::fs::read_to_string(p).ok()?;
        total_ns += s.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total_ns as f64 * 1e-9)
}

/// Times `f` `reps` times (at least once) after one warm-up call; returns the timing and the
/// last result.
pub fn time_best_of<T>(name: &str, reps: usize, mut f: impl FnMut() -> T) -> (Timing, T) {
    let mut out = f();
    let reps = reps.max(1);
    let mut times = Vec::with_capacity(reps);
    let mut cpu = Vec::with_capacity(reps);
    for _ in 0..reps {
        let c0 = process_cpu_seconds();
        let t0 = Instant::now();
        out = f();
        times.push(t0.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (c0, process_cpu_seconds()) {
            cpu.push(b - a);
        }
    }
    times.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    let t = Timing {
        name: name.to_string(),
        best_s: times[0],
        median_s: times[times.len() / 2],
        reps,
        cpu_s: (cpu.len() == reps).then(|| cpu[cpu.len() / 2]),
    };
    tracing::info!(name, best_s = t.best_s, median_s = t.median_s, cpu_s = ?t.cpu_s, "timed");
    (t, out)
}
