//! Learned models: inference kernels, layers, the Score-based and PSR backbones, UniNet and the
//! GPCD++ iteration that combines them. (Backbones and UniNet being written.)

pub mod amx;
pub mod backbone;
pub mod dense_knn;
pub mod kernels;
pub mod layers;
pub mod methods;
pub mod protocol;
pub mod psr;
pub mod score;
pub mod simd;
pub mod weights;

pub use backbone::GradientField;
pub mod gpcdpp;
pub mod uninet;
