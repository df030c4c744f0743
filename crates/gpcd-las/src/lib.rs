//! # gpcd-las — out-of-core LAS/LAZ batch cleaning (`gpcd clean`)
//!
//! Depends on `gpcd-core` and `gpcd-denoise` only: it runs whatever [`Denoiser`](gpcd_denoise::Denoiser)
//! it is handed (the binary builds it from the method registry). [`batch`] turns a file or
//! folder argument into jobs and runs them under one memory limit.
//!
//! Survey files (tens to hundreds of millions of points) are cleaned in a bounded amount of
//! memory: a streaming scan, spatial tiles with halos spilled to scratch files, the
//! tiles run through the frame path ([`FramePath`](gpcd_denoise::FramePath): the tile files
//! are its source, the result file its sink), and a second streaming pass that rewrites
//! the records in input order. Only X/Y/Z (and, with `--classify-noise`, the classification
//! of flagged points) change; every other byte of every record, all VLRs and EVLRs, the point
//! format and the version are kept. See [`pipeline`] for the passes, [`format`](mod@format) for the
//! byte-level handling and [`relabel`] for classify-only LAZ (only the classification layer of
//! each chunk coded again).

pub mod batch;
/// Coordinate units from the file's CRS records (metres, feet, US survey feet, degrees).
pub mod crs;
pub mod format;
pub mod memory;
pub mod neighbours;
pub mod pipeline;
pub mod records;
pub mod relabel;
pub mod spill;
pub mod synth;
pub mod tiling;
pub mod trajectory;

pub use format::LasLayout;
pub use pipeline::{
    CleanOptions, CleanSummary, HIGH_NOISE_CLASS, Ignore, MAX_MOVE_SIGMAS, ModelFrame, NOISE_CLASS,
    NoiseMark, clean_file, clean_file_in, estimate_noise, estimate_spacing,
};
pub use trajectory::Trajectory;
