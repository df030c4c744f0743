//! Memory budgets: parsing sizes like `2GiB`, and reading the process's resident memory.

use gpcd_core::error::{Error, Result};

/// Parses a byte size: a number with an optional unit, `B`, `K`/`KB`/`KiB`, `M`/`MB`/`MiB`,
/// `G`/`GB`/`GiB`, `T`/`TB`/`TiB` (case-insensitive). Decimal units (`KB`, `MB`, …) are powers
/// of 1000; binary and bare single-letter units (`KiB`, `M`, …) are powers of 1024.
pub fn parse_size(s: &str) -> Result<u64> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let value: f64 = num
        .parse()
        .map_err(|_| Error::invalid("size", format!("{s:?} is not a number with a unit")))?;
    let mult: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kib" => 1024.0,
        "kb" => 1e3,
        "m" | "mib" => 1024.0f64.powi(2),
        "mb" => 1e6,
        "g" | "gib" => 1024.0f64.powi(3),
        "gb" => 1e9,
        "t" | "tib" => 1024.0f64.powi(4),
        "tb" => 1e12,
        other => {
            return Err(Error::invalid(
                "size",
                format!(
                    "unknown unit {other:?} in {s:?} (use B, KiB, MiB, GiB, TiB, KB, MB, GB, TB)"
                ),
            ));
        }
    };
    let bytes = value * mult;
    if !bytes.is_finite() || bytes < 1.0 || bytes > u64::MAX as f64 {
        return Err(Error::invalid("size", format!("{s:?} is out of range")));
    }
    Ok(bytes as u64)
}

/// Formats bytes as MiB with one decimal.
pub fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1024.0 * 1024.0))
}

fn status_kib(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<u64>().ok())
}

/// Peak resident memory of this process so far (VmHWM), in bytes; `None` off Linux.
pub fn peak_rss() -> Option<u64> {
    status_kib("VmHWM:").map(|k| k * 1024)
}

/// Current resident memory of this process (VmRSS), in bytes; `None` off Linux.
pub fn current_rss() -> Option<u64> {
    status_kib("VmRSS:").map(|k| k * 1024)
}

/// Hands the heap's free pages back to the system (glibc's `malloc_trim`; a no-op
/// elsewhere). Returns the time it took.
///
/// glibc raises its mmap threshold each time a large block is freed, after which
/// tile-sized buffers come from its arenas and stay resident once freed, in each arena a
/// rayon worker or the writer thread used. Left alone that kept up to ~10 MiB more resident
/// than was live: a 40 MiB `--max-memory` clean peaked anywhere from 32 to 41 MiB. The
/// pipeline calls this between tiles and before the write pass, so resident memory follows
/// the live working set the plan counts.
pub fn release_freed_heap() -> std::time::Duration {
    let t = std::time::Instant::now();
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free pages of the allocator's own arenas to the
    // system; it takes each arena's lock, so other threads may be allocating meanwhile.
    unsafe {
        libc::malloc_trim(0);
    }
    t.elapsed()
}

/// Memory set aside for the process itself (code, libraries, allocator, thread stacks) when
/// a `--max-memory` limit is split into working budgets, bytes. `gpcd clean` starts at
/// about 7.5 MiB resident on Linux.
pub const RESERVED_BASELINE: u64 = 12 << 20;

/// The process baseline a memory limit is planned against, bytes: [`RESERVED_BASELINE`], or
/// the resident memory now where that is more.
///
/// A fixed floor rather than the measured figure keeps the plan (and so the tiling and the
/// output) the same from run to run: the measured resident size varies by a few hundred KiB
/// between identical runs.
pub fn planning_baseline() -> u64 {
    current_rss().unwrap_or(0).max(RESERVED_BASELINE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_units() {
        assert_eq!(parse_size("2GiB").unwrap(), 2 << 30);
        assert_eq!(parse_size("2g").unwrap(), 2 << 30);
        assert_eq!(parse_size("1.5 MiB").unwrap(), 1_572_864);
        assert_eq!(parse_size("500MB").unwrap(), 500_000_000);
        assert_eq!(parse_size("4096").unwrap(), 4096);
        assert!(parse_size("lots").is_err());
        assert!(parse_size("3 parsecs").is_err());
        assert!(parse_size("0").is_err());
        assert!(parse_size("").is_err());
    }

    #[test]
    fn rss_is_readable_and_peak_bounds_current() {
        if let (Some(cur), Some(peak)) = (current_rss(), peak_rss()) {
            assert!(cur > 0 && peak >= cur);
        }
    }

    #[test]
    fn planning_baseline_is_the_floor_or_more() {
        let b = planning_baseline();
        assert!(b >= RESERVED_BASELINE);
        if let Some(cur) = current_rss() {
            assert!(b >= cur);
        }
    }
}
