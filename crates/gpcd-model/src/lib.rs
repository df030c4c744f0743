//! # gpcd-model — inference
//!
//! Learned models: inference kernels, layers, the Score-based and PSR backbones, UniNet and the
//! GPCD++ iteration that combines them.
//!
//! - [`tensor`], [`params`]: the row-major matrix and named tensor sets with their
//!   safetensors files (shared with the trainer one layer up).
//! - [`registry`]: method names → denoisers, for every method (classical from
//!   `gpcd-denoise`, learned from here).
//! - [`weights`]: strict safetensors loading (every expected name/shape/dtype, nothing else).
//! - `lanes` (crate-internal): one SIMD width as a type (AVX2, AVX-512) for kernels written once.
//! - [`kernels`]: the [`kernels::Dense`] layer on our AVX-512 f32 micro-kernel (runtime
//!   detected; `gemm` crate fallback), [`amx`] bf16 tiles on request; fused epilogues.
//! - [`layers`]: BatchNorm folding, 1×1 conv / linear loading, the densely connected EdgeConv
//!   encoder (factorised first layer, split dense layers).
//! - [`score`], [`psr`]: the two published backbones as [`GradientField`]s (features once per
//!   patch, then steps); [`dense_knn`] is the exact brute-force kNN they use in feature space.
//! - [`protocol`]: the papers' whole-cloud protocols and the point-preserving
//!   [`protocol::FieldDenoiser`], both over [`GradientField`]; [`methods`] wires `score`/`psr`
//!   into the registry.
//! - [`uninet`], [`gpcdpp`]: the uniformity network and the GPCD++ iteration.
//! - [`fit`]: `gpcd-fit`, our few-step field of learned mixes of multi-scale jet fits.
//! - [`scan`]: the sensor-frame scan model; [`head_mlp`] is its fused per-point MLP kernel.
//!
//! Every algebraic shortcut is stated, with why it is exact, in the module that takes it
//! ([`layers`], [`score`], [`psr`]); the parity tests (`tests/parity_score.rs`,
//! `tests/parity_psr.rs`) check the fast paths against the published reference vectors and a
//! literal f64 implementation.

pub mod amx;
pub mod backbone;
pub mod dense_knn;
pub mod epilogue;
pub mod fit;
pub mod gpcdpp;
pub mod head_mlp;
pub mod kernels;
#[cfg(target_arch = "x86_64")]
pub mod lanes;
pub mod layers;
pub mod methods;
pub mod params;
pub mod protocol;
pub mod psr;
pub mod registry;
pub mod scan;
pub mod score;
pub mod shipped;
pub mod simd;
pub mod tensor;
pub mod uninet;
pub mod weights;

pub use backbone::{GradientField, PatchFrame};
