//! # gpcd — GPCD++ point-cloud denoising
//!
//! A learned gradient field (the Score-based or PSR backbone) pulls noisy points towards the
//! underlying surface by gradient ascent; after each step the small UniNet graph network
//! moves them along the surface so they end up uniformly spread.
//!
//! The crate reads like the pipeline:
//! - [`geometry`]: clouds, normalisation, kNN, FPS, meshes, BVH, sampling;
//! - [`io`]: point and mesh file formats;
//! - [`noise`]: the paper's noise models;
//! - [`metrics`]: CD, P2M, uniformity, Hausdorff;
//! - [`denoise`]: the one [`denoise::Denoiser`] interface and the tiling engine that drives it;
//! - `daemon` (feature `daemon`): the zenoh streaming denoiser.
//! - [`render`]: software point renderer and small plots (PNG) for figures.

pub mod bench;
#[cfg(feature = "daemon")]
pub mod daemon;
pub mod denoise;
pub mod error;
pub mod geometry;
pub mod io;
#[cfg(feature = "las")]
pub mod las;
pub mod metrics;
pub mod model;
pub mod noise;
pub mod render;
pub mod train;
pub mod util;

pub use error::{Error, Result};
