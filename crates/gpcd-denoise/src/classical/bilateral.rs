//! Bilateral point-cloud filtering after Digne & de Franchis, "The Bilateral Filter for Point
//! Clouds" (IPOL 2017).
//!
//! Per iteration and per point `p`: estimate an (unoriented) normal `n` by PCA of its `k`
//! nearest neighbours, then move `p` along `n` by the weighted mean normal offset of the
//! neighbours,
//!
//! ```text
//! δ = Σ_q w_d(‖q − p‖) · w_n(⟨n, q − p⟩) · ⟨n, q − p⟩  /  Σ_q w_d · w_n,     p ← p + δ n,
//! w_d(t) = exp(−t² / 2σ_d²),   w_n(t) = exp(−t² / 2σ_n²).
//! ```
//!
//! The spatial Gaussian `w_d` localises the filter; the normal-offset ("range") Gaussian `w_n`
//! ignores neighbours far off the tangent plane (the other side of a sharp edge, outliers),
//! which is what keeps edges sharper than plain Laplacian smoothing. Points move only along
//! their normal, so the filter does not shrink flat regions or drift points tangentially.

use crate::MethodSpec;
use crate::classical::local::{Moments, dot64, model_length, par_fill, spec_at_least, spec_length};
use crate::{Denoiser, Patch, PatchReport, StepControl, TileSpec};
use gpcd_core::error::Result;
use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::knn_self;

/// Bilateral filter parameters. Lengths are in the **cloud's own units** (converted with the
/// patch's `units_per_model_unit`); `None` derives them from the local point spacing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bilateral {
    /// Neighbours per point (self excluded) used for the normal and the filter. Default 20.
    pub k: usize,
    /// Spatial standard deviation σ_d. Default: per point, half the distance to its k-th
    /// neighbour (adapts to density).
    pub sigma_d: Option<f64>,
    /// Normal-offset standard deviation σ_n. Default: per patch, the median over points of
    /// the RMS normal offset of their neighbours (noise plus curvature at the filter scale).
    pub sigma_n: Option<f64>,
    /// Iterations (normals are re-estimated each time). Default 3.
    pub iterations: u32,
}

impl Default for Bilateral {
    fn default() -> Self {
        Bilateral {
            k: 20,
            sigma_d: None,
            sigma_n: None,
            iterations: 3,
        }
    }
}

impl Bilateral {
    /// Parameters from `key=value` pairs: `k`, `sigma_d`, `sigma_n` (cloud units), `iterations`.
    pub fn from_spec(spec: &MethodSpec) -> Result<Self> {
        spec.check_keys(&["k", "sigma_d", "sigma_n", "iterations"])?;
        let d = Bilateral::default();
        Ok(Bilateral {
            k: spec_at_least(spec, "k", d.k, 3)?,
            sigma_d: spec_length(spec, "sigma_d")?,
            sigma_n: spec_length(spec, "sigma_n")?,
            iterations: spec.param("iterations", d.iterations)?,
        })
    }
}

impl Denoiser for Bilateral {
    fn name(&self) -> &str {
        "bilateral"
    }

    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            min_points: self.k + 1,
            ..TileSpec::default()
        }
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let n = patch.points.len();
        let k = self.k.min(n.saturating_sub(1));
        let planned = control.planned(self.iterations);
        let mut done = 0;
        let _span = tracing::debug_span!("bilateral", points = n, k).entered();
        if k == 0 {
            return Ok(PatchReport {
                steps_done: 0,
                steps_planned: self.iterations,
            });
        }
        let upm = patch.units_per_model_unit;
        let mut next: Vec<Point3> = Vec::with_capacity(n);
        let mut normals: Vec<[f64; 3]> = Vec::with_capacity(n);
        let mut rms: Vec<f32> = Vec::with_capacity(n);
        while done < planned && control.may_start(done) {
            let pts: &[Point3] = patch.points;
            // Row i: the point itself first, then its k neighbours.
            let nb = knn_self(pts, k + 1, true);
            par_fill(&mut normals, n, [0.0; 3], |i| {
                let mut m = Moments::new(pts[i]);
                for &j in nb.row(i) {
                    m.add(pts[j as usize], 1.0);
                }
                m.frame().map_or([0.0; 3], |f| f.n)
            });
            let sigma_n = match self.sigma_n {
                Some(_) => model_length(self.sigma_n, upm, 0.0),
                None => {
                    par_fill(&mut rms, n, 0.0, |i| {
                        let (p, nrm) = (pts[i], normals[i]);
                        let s: f64 = nb.row(i)[1..]
                            .iter()
                            .map(|&j| offset(pts[j as usize], p, nrm).powi(2))
                            .sum();
                        (s / k as f64).sqrt() as f32
                    });
                    let mid = n / 2;
                    let (_, m, _) = rms.select_nth_unstable_by(mid, f32::total_cmp);
                    *m as f64
                }
            };
            let inv_2sn2 = if sigma_n > 0.0 {
                1.0 / (2.0 * sigma_n * sigma_n)
            } else {
                0.0
            };
            par_fill(&mut next, n, [0.0; 3], |i| {
                let p = pts[i];
                let nrm = normals[i];
                let row = nb.row(i);
                let d2 = nb.row_dist2(i);
                let sd = model_length(self.sigma_d, upm, 0.5 * (d2[k] as f64).sqrt());
                if sd.is_nan() || sd <= 0.0 {
                    return p;
                }
                let inv_2sd2 = 1.0 / (2.0 * sd * sd);
                let (mut sw, mut swo) = (0.0f64, 0.0f64);
                for (&j, &dd) in row.iter().zip(d2) {
                    let o = offset(pts[j as usize], p, nrm);
                    let w = (-(dd as f64) * inv_2sd2 - o * o * inv_2sn2).exp();
                    sw += w;
                    swo += w * o;
                }
                if sw <= 0.0 {
                    return p;
                }
                let delta = swo / sw;
                [0, 1, 2].map(|a| (p[a] as f64 + delta * nrm[a]) as f32)
            });
            patch.points.copy_from_slice(&next);
            done += 1;
        }
        Ok(PatchReport {
            steps_done: done,
            steps_planned: self.iterations,
        })
    }
}

/// Signed offset of `q` from the plane through `p` with normal `n`.
#[inline]
fn offset(q: Point3, p: Point3, n: [f64; 3]) -> f64 {
    dot64(
        [
            q[0] as f64 - p[0] as f64,
            q[1] as f64 - p[1] as f64,
            q[2] as f64 - p[2] as f64,
        ],
        n,
    )
}
