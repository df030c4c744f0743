//! Plain Laplacian smoothing: each point moves towards the centroid of its k nearest
//! neighbours. The simplest baseline (it shrinks curved surfaces and rounds sharp edges)
//! and the engine's reference method in tests.

use crate::{Denoiser, Patch, PatchReport, StepControl, TileSpec};
use gpcd_core::error::Result;
use gpcd_core::geometry::knn::knn_self;

/// Laplacian smoothing parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Laplacian {
    /// Neighbours per point (self excluded).
    pub k: usize,
    /// Fraction of the way to the neighbour centroid moved per iteration, in (0, 1].
    pub lambda: f32,
    /// Iterations.
    pub iterations: u32,
}

impl Default for Laplacian {
    fn default() -> Self {
        Laplacian {
            k: 10,
            lambda: 0.5,
            iterations: 3,
        }
    }
}

impl Denoiser for Laplacian {
    fn name(&self) -> &str {
        "laplacian"
    }

    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            min_points: self.k + 1,
            ..TileSpec::default()
        }
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let planned = control.planned(self.iterations);
        let mut done = 0;
        while done < planned && control.may_start(done) {
            let nb = knn_self(patch.points, self.k, false);
            let old = patch.points.to_vec();
            for (i, p) in patch.points.iter_mut().enumerate() {
                let mut c = [0.0f32; 3];
                for &j in nb.row(i) {
                    let q = old[j as usize];
                    c[0] += q[0];
                    c[1] += q[1];
                    c[2] += q[2];
                }
                let inv = 1.0 / self.k as f32;
                for a in 0..3 {
                    p[a] += self.lambda * (c[a] * inv - old[i][a]);
                }
            }
            done += 1;
        }
        Ok(PatchReport {
            steps_done: done,
            steps_planned: self.iterations,
        })
    }
}
