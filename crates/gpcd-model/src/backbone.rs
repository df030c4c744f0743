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
