//! "Denoise then resample": a uniformity baseline that keeps the point count.
//!
//! Stage 1 denoises with a classical filter ([`Jet`] by default, or [`Bilateral`], or none)
//! and keeps the result `Q` as the reference surface. Stage 2 spreads the points over that
//! surface with the repulsion term of weighted locally optimal projection (WLOP; Huang et al.,
//! "Consolidation of unorganized point clouds for surface reconstruction", SIGGRAPH Asia 2009),
//! re-projecting after every step onto the PCA plane of the nearest reference points:
//!
//! ```text
//! x_i ← Π_Q( x_i + μ · Σ_i' (x_i − x_i') β_ii' w_i'  /  Σ_i' β_ii' w_i' ),
//! θ(r) = exp(−16 r² / h²),  β_ii' = θ(‖x_i − x_i'‖) / ‖x_i − x_i'‖,  w_i = 1 + Σ_i' θ(‖x_i − x_i'‖)
//! ```
//!
//! (sums over the `k` nearest projected points; `w` is WLOP's density weight, which pushes
//! harder out of crowded regions; `Π_Q` projects onto the degree-2 jet fitted to the `k_proj`
//! reference points nearest the moved point). Full WLOP also pulls `x` towards an L1 median of
//! the input, but at one projected point per input point that data term mostly returns each
//! point to its own noisy sample, so here the denoising is left to stage 1 and the projection
//! `Π_Q` plays the data term's role.

use crate::MethodSpec;
use crate::classical::local::{
    median_spacing, model_length, par_fill, spec_at_least, spec_in_range, spec_length,
};
use crate::classical::{Bilateral, Jet};
use crate::{Denoiser, Patch, PatchReport, StepControl, TileSpec};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::knn::{KnnIndex, knn_self};
use gpcd_core::geometry::{Point3, dist2};

/// The stage-1 filter of [`Resample`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Prefilter {
    /// No denoising: resample the input surface as it is.
    None,
    Jet(Jet),
    Bilateral(Bilateral),
}

/// Denoise-then-resample parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Resample {
    /// Stage 1. Default: [`Jet::default`].
    pub prefilter: Prefilter,
    /// Neighbours (self excluded) in the repulsion sums. Default 16.
    pub k: usize,
    /// Reference points in each re-projection fit (a degree-2 jet inside their extent, a
    /// plane outside it). Default 8.
    pub k_proj: usize,
    /// Repulsion support radius h, cloud units. Default: 4 × the patch's median
    /// nearest-neighbour distance (θ is below 1e-3 past 0.65 h, i.e. ≈ 2.6 spacings, which
    /// `k` = 16 neighbours cover on a surface).
    pub h: Option<f64>,
    /// Repulsion step μ ∈ [0, 0.5]. Default 0.45 (WLOP's).
    pub mu: f64,
    /// Resampling iterations. Default 10.
    pub iterations: u32,
}

impl Default for Resample {
    fn default() -> Self {
        Resample {
            prefilter: Prefilter::Jet(Jet::default()),
            k: 16,
            k_proj: 8,
            h: None,
            mu: 0.45,
            iterations: 10,
        }
    }
}

impl Resample {
    /// Parameters from `key=value` pairs: `denoise` (`jet`, `bilateral` or `none`, each with
    /// its defaults), `k`, `k_proj`, `h` (cloud units), `mu`, `iterations`.
    pub fn from_spec(spec: &MethodSpec) -> Result<Self> {
        spec.check_keys(&["denoise", "k", "k_proj", "h", "mu", "iterations"])?;
        let d = Resample::default();
        let prefilter = match spec.param("denoise", "jet".to_string())?.as_str() {
            "jet" => Prefilter::Jet(Jet::default()),
            "bilateral" => Prefilter::Bilateral(Bilateral::default()),
            "none" => Prefilter::None,
            other => {
                return Err(Error::invalid(
                    "resample.denoise",
                    format!("{other:?} is not one of jet, bilateral, none"),
                ));
            }
        };
        Ok(Resample {
            prefilter,
            k: spec_at_least(spec, "k", d.k, 3)?,
            k_proj: spec_at_least(spec, "k_proj", d.k_proj, 3)?,
            h: spec_length(spec, "h")?,
            mu: spec_in_range(spec, "mu", d.mu, 0.0, 0.5)?,
            iterations: spec.param("iterations", d.iterations)?,
        })
    }

    fn prefilter_k(&self) -> usize {
        match self.prefilter {
            Prefilter::None => 0,
            Prefilter::Jet(j) => j.k,
            Prefilter::Bilateral(b) => b.k,
        }
    }
}

impl Denoiser for Resample {
    fn name(&self) -> &str {
        "resample"
    }

    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            min_points: self.k.max(self.k_proj).max(self.prefilter_k()) + 1,
            ..TileSpec::default()
        }
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let n = patch.points.len();
        let k = self.k.min(n.saturating_sub(1));
        let kp = self.k_proj.min(n);
        let _span = tracing::debug_span!("resample", points = n, k).entered();
        // The prefilter's passes and ours share one step budget.
        let pre = match self.prefilter {
            Prefilter::None => PatchReport::default(),
            Prefilter::Jet(j) => j.denoise_patch(patch, control)?,
            Prefilter::Bilateral(b) => b.denoise_patch(patch, control)?,
        };
        let planned_total = pre.steps_planned + self.iterations;
        let mut done = pre.steps_done;
        if pre.was_cut() || k == 0 || kp < 3 {
            return Ok(PatchReport {
                steps_done: done,
                steps_planned: planned_total,
            });
        }
        let reference: Vec<Point3> = patch.points.to_vec();
        let ref_index = KnnIndex::new(&reference);
        let spacing = median_spacing(&ref_index.knn_batch(&reference, 1, true));
        let h = model_length(self.h, patch.units_per_model_unit, 4.0 * spacing);
        if h.is_nan() || h <= 0.0 {
            return Ok(PatchReport {
                steps_done: done,
                steps_planned: planned_total,
            });
        }
        let inv_h2 = 16.0 / (h * h);
        let theta = |d2: f64| (-d2 * inv_h2).exp();
        let planned = control.planned(planned_total);
        let mut w: Vec<f64> = Vec::with_capacity(n);
        let mut moved: Vec<Point3> = Vec::with_capacity(n);
        while done < planned && control.may_start(done) {
            let x: &[Point3] = patch.points;
            let among = knn_self(x, k, false);
            par_fill(&mut w, n, 0.0, |i| {
                1.0 + among
                    .row_dist2(i)
                    .iter()
                    .map(|&d| theta(d as f64))
                    .sum::<f64>()
            });
            // Repulsion step.
            par_fill(&mut moved, n, [0.0; 3], |i| {
                let xi = x[i];
                let (mut sb, mut rep) = (0.0f64, [0.0f64; 3]);
                for &j in among.row(i) {
                    let xj = x[j as usize];
                    let dd = dist2(xi, xj) as f64;
                    if dd <= 0.0 {
                        continue;
                    }
                    let b = theta(dd) / dd.sqrt() * w[j as usize];
                    sb += b;
                    for c in 0..3 {
                        rep[c] += b * (xi[c] as f64 - xj[c] as f64);
                    }
                }
                if sb > 0.0 {
                    [0, 1, 2].map(|c| (xi[c] as f64 + self.mu * rep[c] / sb) as f32)
                } else {
                    xi
                }
            });
            // Re-projection onto the reference surface.
            let near = ref_index.knn_batch(&moved, kp, false);
            let moved_ref: &[Point3] = &moved;
            let out: &mut [Point3] = patch.points;
            reproject(out, moved_ref, &reference, &near);
            done += 1;
        }
        Ok(PatchReport {
            steps_done: done,
            steps_planned: planned_total,
        })
    }
}

/// `out[i]` = `moved[i]` projected onto the degree-2 jet fitted to its neighbour row in
/// `reference` (a plane when the row is too small or degenerate for a quadric).
fn reproject(
    out: &mut [Point3],
    moved: &[Point3],
    reference: &[Point3],
    near: &gpcd_core::geometry::Neighbours,
) {
    use rayon::prelude::*;
    let jet = Jet::default();
    out.par_iter_mut()
        .enumerate()
        .with_min_len(crate::classical::local::PAR_MIN_LEN)
        .for_each(|(i, o)| {
            *o = jet.project_onto_fit(
                moved[i],
                reference,
                near.row(i),
                near.row_dist2(i),
                f64::INFINITY,
            );
        });
}
