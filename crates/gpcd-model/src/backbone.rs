//! The step-wise interface of a gradient-field backbone.
//!
//! GPCD++ interleaves a backbone step with a UniNet step
//! (`X'(t) = X(t) + s_t·grad(X(t))`, then `X(t+1) = X'(t) + s_t·UniNet(X'(t))`), and UniNet's
//! trainer replays the frozen backbone step by step to make its inputs. So backbones expose
//! their schedule and a single step rather than only a whole-cloud `denoise`.

use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use std::collections::BTreeMap;
use std::path::Path;

/// Where a field expects the points of a patch: recorded by the trainer in the weights'
/// `patch_frame` metadata from the training patches' frame (`patch.centre`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PatchFrame {
    /// As cut from the (unit-sphere) cloud frame. The published weights were trained on
    /// uncentred patches; a file without the metadata key gets this.
    #[default]
    Cloud,
    /// Translated so that the patch's centre is the origin (its FPS seed in the paper
    /// layouts, the bounding-box centre of an engine tile's owned points): weights trained
    /// on patches centred on their seed, whose encoder never saw a patch away from the origin.
    Seed,
}

impl PatchFrame {
    /// Metadata key of the weights files.
    pub const METADATA_KEY: &'static str = "patch_frame";

    /// The metadata value (`cloud`, `seed`).
    pub fn name(self) -> &'static str {
        match self {
            PatchFrame::Cloud => "cloud",
            PatchFrame::Seed => "seed",
        }
    }

    /// The frame recorded in a weights file's metadata (`path` only names it in errors).
    pub fn from_metadata(meta: &BTreeMap<String, String>, path: &Path) -> Result<PatchFrame> {
        match meta.get(Self::METADATA_KEY).map(String::as_str) {
            None | Some("cloud") => Ok(PatchFrame::Cloud),
            Some("seed") => Ok(PatchFrame::Seed),
            Some(other) => Err(Error::Weights {
                path: path.to_path_buf(),
                reason: format!(
                    "metadata {} = {other:?}: expected \"cloud\" or \"seed\"",
                    Self::METADATA_KEY
                ),
            }),
        }
    }
}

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

    /// The frame the patches given to [`prepare`](Self::prepare) and [`step`](Self::step)
    /// must be in; the protocols translate them (default: as cut).
    fn patch_frame(&self) -> PatchFrame {
        PatchFrame::Cloud
    }
}

/// A translation- and rotation-invariant stand-in backbone for tests of what is built on a
/// [`GradientField`] (GPCD++, UniNet training): each point
/// moves towards the centroid of its 8 nearest neighbours among the current points
/// (Laplacian smoothing as a "gradient field"), 10 steps of 0.5·0.9^t.
pub struct LaplacianField;

impl GradientField for LaplacianField {
    type Context = ();
    fn name(&self) -> &str {
        "laplacian"
    }
    fn default_steps(&self) -> u32 {
        10
    }
    fn step_size(&self, t: u32) -> f32 {
        0.5 * 0.9f32.powi(t as i32)
    }
    fn prepare(&self, _noisy: &[Point3]) -> Result<()> {
        Ok(())
    }
    fn step(&self, _ctx: &(), current: &mut [Point3], t: u32) -> Result<()> {
        let s = self.step_size(t);
        let nb = gpcd_core::geometry::knn::knn_self(current, 8, false);
        let old = current.to_vec();
        for (i, p) in current.iter_mut().enumerate() {
            let mut c = [0f32; 3];
            for &j in nb.row(i) {
                for a in 0..3 {
                    c[a] += old[j as usize][a] / 8.0;
                }
            }
            for a in 0..3 {
                p[a] += s * (c[a] - old[i][a]);
            }
        }
        Ok(())
    }
}

/// A stand-in backbone for tests of what is built on a [`GradientField`]: the gradient of
/// −½(‖x‖ − radius)², pulling every point onto the sphere of `radius` about the origin, with
/// step sizes `step0 · decay^t` over `steps` steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SphereField {
    /// What [`GradientField::name`] reports (methods key some defaults on it).
    pub name: &'static str,
    /// Radius of the attracting sphere, model units.
    pub radius: f32,
    /// Default step count.
    pub steps: u32,
    /// First step size.
    pub step0: f32,
    /// Step-size decay per step.
    pub decay: f32,
}

impl SphereField {
    /// The unit sphere with the Score schedule (30 steps, 0.2 · 0.95^t), named `score`.
    pub const UNIT_SCORE: SphereField = SphereField {
        name: "score",
        radius: 1.0,
        steps: 30,
        step0: 0.2,
        decay: 0.95,
    };
}

impl GradientField for SphereField {
    type Context = ();
    fn name(&self) -> &str {
        self.name
    }
    fn default_steps(&self) -> u32 {
        self.steps
    }
    fn step_size(&self, t: u32) -> f32 {
        self.step0 * self.decay.powi(t as i32)
    }
    fn prepare(&self, _noisy: &[Point3]) -> Result<()> {
        Ok(())
    }
    fn step(&self, _ctx: &(), current: &mut [Point3], t: u32) -> Result<()> {
        let s = self.step_size(t);
        for p in current {
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().max(1e-12);
            let g = (self.radius - r) / r;
            for a in 0..3 {
                p[a] += s * g * p[a];
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patch_frame_is_read_from_the_weights_metadata() {
        let path = Path::new("w.safetensors");
        let meta = |v: Option<&str>| {
            let mut m = BTreeMap::from([("arch".to_string(), "score".to_string())]);
            if let Some(v) = v {
                m.insert(PatchFrame::METADATA_KEY.into(), v.into());
            }
            PatchFrame::from_metadata(&m, path)
        };
        assert_eq!(meta(None).unwrap(), PatchFrame::Cloud);
        for f in [PatchFrame::Cloud, PatchFrame::Seed] {
            assert_eq!(meta(Some(f.name())).unwrap(), f);
        }
        let err = meta(Some("centred")).unwrap_err().to_string();
        assert!(
            err.contains("patch_frame") && err.contains("centred"),
            "{err}"
        );
    }
}
