//! # gpcd — GPCD++ point-cloud denoising
//!
//! A learned gradient field (the Score-based or PSR backbone) pulls noisy points towards the
//! underlying surface by gradient ascent; after each step the small UniNet graph network
//! moves them along the surface so they end up uniformly spread.
//!
//! This library target holds no code of its own: it names the layers (one crate each,
//! lowest first; docs/ARCHITECTURE.md) under one roof for the binary's integration tests
//! and the examples. The `gpcd` binary (`src/main.rs`, `src/cli/`) parses arguments and
//! wires these layers together.
//! - `gpcd-core`: [`error`], [`util`], [`geometry`], [`io`], [`noise`], [`metrics`], [`render`];
//! - [`denoise`] (`gpcd-denoise`): the one `Denoiser` interface, the engine, classical methods;
//! - [`model`] (`gpcd-model`): inference kernels, backbones, UniNet, GPCD++, the method registry;
//! - [`train`] (`gpcd-train`): the tape, data and trainers;
//! - `las` (`gpcd-las`, feature `las`) and `daemon` (`gpcd-daemon`, feature `daemon`);
//! - [`bench`] (`gpcd-bench`): benchmark drivers.

pub use gpcd_bench as bench;
pub use gpcd_core::{Error, Result, error, geometry, io, metrics, noise, render, util};
#[cfg(feature = "daemon")]
pub use gpcd_daemon as daemon;
pub use gpcd_denoise as denoise;
#[cfg(feature = "las")]
pub use gpcd_las as las;
pub use gpcd_model as model;
pub use gpcd_train as train;
