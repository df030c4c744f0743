//! # gpcd-train — training, above the inference layer
//!
//! Depends on `gpcd-model` (the inference forms it checks against and the weight files it
//! writes), never the reverse. A compact reverse-mode tape for our layers, Adam, the EMD
//! (auction + Hungarian), the training data pipeline, procedural shapes and the trainers
//! (`gpcd train uninet`, `gpcd train backbone`).

pub mod backbones;
pub mod bench;
pub mod chamfer;
pub mod data;
pub mod distill;
pub mod emd;
pub mod fit_average;
pub mod fit_backbone;
pub mod fit_field;
pub mod fit_uninet;
pub mod graph;
pub mod nets;
pub mod optim;
pub mod scan;
pub mod shapes;
pub mod step_mlp;
pub mod trainer;
pub mod uninet;
pub mod valset;

pub use graph::{Graph, Var};
pub use optim::{Adam, GradBuf};
