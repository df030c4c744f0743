//! The step-wise interface of a gradient-field backbone.
//!
//! GPCD++ interleaves a backbone step with a UniNet step
//! (`X'(t) = X(t) + s_t·grad(X(t))`, then `X(t+1) = X'(t) + s_t·UniNet(X'(t))`), and UniNet's
//! trainer replays the frozen backbone step by step to make its inputs. So backbones expose
//! their schedule and a single step rather than only a whole-cloud `denoise`.

use crate::error::Result;
use crate::geometry::Point3;

/// A learned gradient field run as explicit gradient-ascent steps on one patch.
///
/// Points are in the model frame (the unit-sphere frame the backbone was trained in).
pub trait GradientField: Send + Sync {
    /// What is computed once per patch from the noisy input and reused by every step
    /// (features of the fixed noisy context, per-point conditioning codes, kNN graphs).
    type Context: Send + Sync;

    /// Short name (`score`, `psr`).
    fn name(&self) -> &str;

    /// Steps of the published schedule (Score 30, PSR 50).
    fn default_steps(&self) -> u32;

    /// Step size `s_t` of step `t` (Score 0.2·0.95^t, PSR 0.15·0.98^t).
    fn step_size(&self, t: u32) -> f32;

    /// Precomputes the per-patch context from the noisy patch.
    fn prepare(&self, noisy: &[Point3]) -> Result<Self::Context>;

    /// One step in place: `current ← current + s_t · grad(current)`. `current` starts as a
    /// copy of the noisy patch and has its length.
    fn step(&self, ctx: &Self::Context, current: &mut [Point3], t: u32) -> Result<()>;
}
