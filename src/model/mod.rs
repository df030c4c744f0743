//! Learned models: inference kernels, layers, the Score-based and PSR backbones, UniNet and the
//! GPCD++ iteration that combines them. (Backbones and UniNet being written.)

pub mod amx;
pub mod backbone;
pub mod kernels;
pub mod weights;

pub use backbone::GradientField;
