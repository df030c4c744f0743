//! Small shared utilities: a reproducible RNG, timing spans, progress bars.

pub mod cpu;
pub mod heap;
pub mod paths;
pub mod progress;
pub mod rng;
pub mod timing;

pub use rng::Rng;
