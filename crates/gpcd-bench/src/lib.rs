//! # gpcd-bench — benchmark drivers
//!
//! The drivers behind the `gpcd bench-*` commands and their synthetic inputs: quality tables
//! on PU-Net-layout data ([`quality`]), kernel and method speed ([`speed`]), metric speed
//! ([`metrics`]) and the daemon's latency at sensor rate (`latency`, feature `daemon`). Each
//! driver returns plain records; the CLI prints them. Timings are wall clock
//! ([`gpcd_core::util::timing`]).

#[cfg(feature = "daemon")]
pub mod latency;
pub mod metrics;
pub mod quality;
pub mod scan;
pub mod speed;

pub use gpcd_core::util::timing::{Timing, process_cpu_seconds, time_best_of};
