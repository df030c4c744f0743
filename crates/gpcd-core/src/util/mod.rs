//! Small shared utilities: a reproducible RNG, timing spans, progress bars.

pub mod cleanup;
pub mod cpu;
pub mod guard;
pub mod heap;
pub mod order;
pub mod paths;
pub mod progress;
pub mod rng;
pub mod timing;
pub mod unique;

pub use rng::Rng;
