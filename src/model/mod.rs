//! Learned models: inference kernels, layers, the Score-based and PSR backbones, UniNet and the
//! GPCD++ iteration that combines them. (Backbones and UniNet being written.)

pub mod backbone;

pub use backbone::GradientField;
pub mod gpcdpp;
pub mod uninet;
