//! Benchmark drivers behind the `gpcd bench-*` commands, and their synthetic inputs.

pub mod scan;
