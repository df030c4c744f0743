//! Classical (non-learned) point-cloud filters behind the [`Denoiser`](crate::Denoiser)
//! interface: the baselines the paper compares with, a fast fallback for the daemon, and the
//! outlier flaggers.
//!
//! | method | moves points | module |
//! |---|---|---|
//! | `bilateral` (Digne & de Franchis 2017) | along the PCA normal | [`bilateral`] |
//! | `beam` (robust plane fit of the k-NN, each point moved along its own beam; needs beam origins) | along its beam | [`beam`] |
//! | `jet` (Cazals & Pouget 2003, order-2 osculating jets) | onto the fitted jet | [`jet`] |
//! | `outlier-stat` (mean k-NN distance > μ + α·σ) | no, sets flags | [`outlier`] |
//! | `outlier-radius` (fewer than m neighbours within r) | no, sets flags | [`outlier`] |
//! | `resample` (jet/bilateral, then WLOP repulsion on the denoised surface; keeps the count) | denoise + spread | [`resample`] |
//!
//! Every length parameter is given in the **cloud's own units** and converted to the patch
//! frame with `Patch::units_per_model_unit`; when left out it is derived from the local point
//! spacing of the patch. Per-point work runs on rayon inside a patch (the engine already runs
//! tiles in parallel) and writes into buffers reused across iterations: the inner loops do
//! not allocate.

pub mod beam;
pub mod bilateral;
pub mod jet;
pub mod local;
pub mod outlier;
pub mod resample;

pub use beam::BeamSmooth;
pub use bilateral::Bilateral;
pub use jet::Jet;
pub use outlier::{RadiusOutliers, StatisticalOutliers};
pub use resample::{Prefilter, Resample};
