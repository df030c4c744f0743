//! Benchmark drivers behind the `gpcd bench-*` commands; the CLI prints their records.

pub mod quality;
pub mod speed;
