//! The paper's synthetic noise models (shared/spec/noise.md), seeded and reproducible.
//! (Being written; signatures are fixed.)

use crate::geometry::Point3;

/// A synthetic noise model. `level` (s) is in the cloud's own units: for unit-sphere clouds
/// 0.01 / 0.02 / 0.03 are the papers' 1 % / 2 % / 3 %.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum NoiseKind {
    /// Each coordinate ~ N(0, s²).
    Gaussian,
    /// Each coordinate ~ Laplace(0, s).
    Laplace,
    /// ±s along one axis with probability 0.1 each (six moves), no move with probability 0.4.
    Discrete,
    /// N(0, Σ), Σ = s²·[[1, −½, −¼], [−½, 1, −¼], [−¼, −¼, 1]].
    Anisotropic,
    /// N(0, s²) along x only.
    Unidirectional,
    /// Uniform in the ball of radius s.
    Uniform,
}

/// Adds noise of `kind` and level `level` to every point, reproducibly from `seed`
/// (independent of the thread count).
pub fn add_noise(points: &mut [Point3], kind: NoiseKind, level: f32, seed: u64) {
    unimplemented!(
        "noise::add_noise is being written ({} points, {kind:?}, {level}, {seed})",
        points.len()
    )
}
