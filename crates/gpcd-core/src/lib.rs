//! # gpcd-core — the bottom layer
//!
//! What every other layer of gpcd stands on; nothing here knows about models, training or
//! transports:
//! - [`error`]: the one error type ([`Error`], [`Result`]) all library layers return;
//! - [`util`]: seeded RNG, `../shared` lookup, progress bars, CPU feature detection;
//! - [`geometry`]: point clouds with attribute columns, normalisation, kNN, FPS, meshes, BVH,
//!   sampling;
//! - [`io`]: point and mesh files, atomic writes, wire-frame codecs (native, ROS 2 CDR),
//!   PyTorch checkpoint import;
//! - [`noise`]: the papers' synthetic noise models;
//! - [`metrics`]: CD, P2M, uniformity, Hausdorff;
//! - [`render`]: the software point renderer and small plots (PNG).

pub mod error;
pub mod geometry;
pub mod io;
pub mod metrics;
pub mod noise;
pub mod render;
pub mod util;

pub use error::{Error, Result};
