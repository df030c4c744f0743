//! Distillation for the backbone trainer: a frozen teacher (a PSR weights file, normally the
//! published `psr-denoise.safetensors`) evaluated on each training patch, whose field at the
//! patch's query points replaces part or all of the ground-truth target.
//!
//! The PSR objective (shared/spec/backbones.md) regresses the field at every noisy patch
//! point `q` onto `t_gt(q) = mean(4 NN of q among the clean points) − q`. With a teacher of
//! weight `w ∈ [0, 1]` the target becomes `(1 − w) · t_gt(q) + w · f_T(q)`, where `f_T` is the
//! teacher's field with the noisy patch as its context (the published inference setting of
//! the first step). The squared error to that mix has the gradient of
//! `(1 − w) · MSE(t_gt) + w · MSE(f_T)`, so `w` weighs the two objectives.
//!
//! The teacher runs on the inference port ([`PsrModel`], f32, running BatchNorm statistics):
//! exactly the field `gpcd denoise --method psr --weights FILE` applies at its first step.
//! Units: targets are displacements in the patch frame (unit-sphere units times the patch's
//! random scale), like the ground truth.

use crate::data::TrainPatch;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_model::backbone::{GradientField, PatchFrame};
use gpcd_model::kernels::Precision;
use gpcd_model::psr::PsrModel;
use std::path::PathBuf;

/// The `[teacher]` section of a backbone training config.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeacherConfig {
    /// The teacher's weights (a PSR safetensors file with the published architecture).
    pub weights: PathBuf,
    /// Share `w` of the teacher's field in the target, `0 ≤ w ≤ 1` (1 = pure distillation,
    /// 0 = the ground-truth objective, bit-identical to training without a teacher).
    #[serde(default = "full_weight")]
    pub weight: f32,
}

fn full_weight() -> f32 {
    1.0
}

impl TeacherConfig {
    /// Checks the weight's range.
    pub fn validate(&self) -> Result<()> {
        if !(self.weight.is_finite() && (0.0..=1.0).contains(&self.weight)) {
            return Err(Error::invalid(
                "teacher.weight",
                format!("must be in [0, 1], got {}", self.weight),
            ));
        }
        Ok(())
    }
}

/// A loaded, frozen teacher.
pub struct Teacher {
    model: PsrModel,
    /// Where it was loaded from.
    pub path: PathBuf,
    /// XXH3-128 of the file's bytes, 32 hex digits (`xxhsum -H2 FILE` prints the same).
    pub xxh3: String,
    /// Its share of the target (see [`TeacherConfig::weight`]).
    pub weight: f32,
}

impl std::fmt::Debug for Teacher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Teacher")
            .field("path", &self.path)
            .field("xxh3", &self.xxh3)
            .field("weight", &self.weight)
            .finish()
    }
}

/// XXH3-128 of `bytes` as 32 lowercase hex digits (the canonical big-endian form).
pub fn xxh3_hex(bytes: &[u8]) -> String {
    format!("{:032x}", xxhash_rust::xxh3::xxh3_128(bytes))
}

impl Teacher {
    /// Loads the teacher of `cfg` for training patches cut in `frame`. Errors: the file is
    /// missing or not a PSR weights file, the weight is out of range, or the teacher was
    /// trained in another patch frame (its encoder sees absolute coordinates).
    pub fn load(cfg: &TeacherConfig, frame: PatchFrame) -> Result<Teacher> {
        cfg.validate()?;
        let path = &cfg.weights;
        if !path.is_file() {
            return Err(Error::Weights {
                path: path.clone(),
                reason: "teacher weights not found (the published PSR weights are \
                         ../shared/models/psr-denoise.safetensors)"
                    .into(),
            });
        }
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let model = PsrModel::load(path, Precision::F32)?;
        if model.patch_frame() != frame {
            return Err(Error::Mismatch(format!(
                "teacher {} expects patches in the {} frame, the training patches are cut in \
                 the {} frame (patch.centre)",
                path.display(),
                model.patch_frame().name(),
                frame.name()
            )));
        }
        Ok(Teacher {
            model,
            path: path.clone(),
            xxh3: xxh3_hex(&bytes),
            weight: cfg.weight,
        })
    }

    /// The teacher's field at every noisy point of `patch` (context = the noisy patch), one
    /// displacement per point, in the patch's order and frame.
    pub fn field(&self, patch: &TrainPatch) -> Result<Vec<Point3>> {
        let ctx = self.model.prepare(&patch.noisy)?;
        let f = self.model.field(&ctx, &patch.noisy);
        if f.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::Other(format!(
                "teacher {}: non-finite field on a training patch",
                self.path.display()
            )));
        }
        Ok(f)
    }

    /// The target of `patch`: `(1 − w) · ground + w · teacher field`, per point.
    pub fn target(&self, patch: &TrainPatch, ground: &[Point3]) -> Result<Vec<Point3>> {
        let t = self.field(patch)?;
        if t.len() != ground.len() {
            return Err(Error::Mismatch(format!(
                "teacher field of {} points for a target of {}",
                t.len(),
                ground.len()
            )));
        }
        Ok(mix(ground, &t, self.weight))
    }

    /// Facts for logs and weights metadata: `teacher`, `teacher_xxh3`, `teacher_weight`.
    pub fn metadata(&self) -> [(String, String); 3] {
        [
            ("teacher".into(), self.path.display().to_string()),
            ("teacher_xxh3".into(), self.xxh3.clone()),
            ("teacher_weight".into(), self.weight.to_string()),
        ]
    }

    /// What identifies the teacher for resuming: the weight and the file's hash (not its
    /// path, which may be spelled differently between sittings).
    pub fn identity(&self) -> String {
        format!("teacher={}:{}", self.weight, self.xxh3)
    }
}

/// `(1 − w) · a + w · b` per component (exactly `a` at `w = 0`, exactly `b` at `w = 1`).
pub fn mix(a: &[Point3], b: &[Point3], w: f32) -> Vec<Point3> {
    a.iter()
        .zip(b)
        .map(|(p, q)| std::array::from_fn(|k| (1.0 - w) * p[k] + w * q[k]))
        .collect()
}

/// The published PSR weights where ../shared has them.
pub fn published_psr() -> Option<PathBuf> {
    gpcd_core::util::paths::shared_path("models/psr-denoise.safetensors")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mix_is_exact_at_the_ends_and_linear_between() {
        let a = vec![[1.0f32, -2.0, 0.5], [0.1, 0.2, 0.3]];
        let b = vec![[3.0f32, 2.0, -0.5], [0.7, -0.2, 0.3]];
        assert_eq!(mix(&a, &b, 0.0), a);
        assert_eq!(mix(&a, &b, 1.0), b);
        let m = mix(&a, &b, 0.5);
        assert_eq!(m[0], [2.0, 0.0, 0.0]);
        assert!((m[1][0] - 0.4).abs() < 1e-7);
    }

    #[test]
    fn weight_out_of_range_is_refused() {
        for w in [-0.1f32, 1.5, f32::NAN] {
            let c = TeacherConfig {
                weights: "x".into(),
                weight: w,
            };
            assert!(c.validate().is_err(), "{w}");
        }
    }

    #[test]
    fn xxh3_hex_is_the_canonical_form() {
        // XXH3-128 of the empty input (xxhsum -H2 /dev/null).
        assert_eq!(xxh3_hex(b""), "99aa06d3014798d86001c324468d497f");
    }
}
