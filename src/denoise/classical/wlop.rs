//! Weighted locally optimal projection (WLOP; Huang, Li, Zhang, Ascher & Cohen-Or,
//! "Consolidation of unorganized point clouds for surface reconstruction", SIGGRAPH Asia 2009)
//! as a "denoise then resample" baseline that **keeps the point count**.
//!
//! The input points `P` stay fixed; a projected set `X` (initialised to `P`, one projected
//! point per input point) is iterated:
//!
//! ```text
//! x_i ← Σ_j p_j α_ij / v_j  /  Σ_j α_ij / v_j                        (data: local L1 median)
//!     + μ · Σ_i' (x_i − x_i') β_ii' w_i'  /  Σ_i' β_ii' w_i'          (repulsion)
//! θ(r) = exp(−16 r² / h²),  α_ij = θ(‖x_i − p_j‖) / max(‖x_i − p_j‖, ε),
//! β_ii' = θ(‖x_i − x_i'‖) / ‖x_i − x_i'‖,
//! v_j = 1 + Σ_j' θ(‖p_j − p_j'‖),  w_i = 1 + Σ_i' θ(‖x_i − x_i'‖)       (density weights)
//! ```
//!
//! The data term pulls each `x_i` to a density-normalised L1 median of the input around it
//! (denoising, robust to outliers); the repulsion term, weighted by the density of `X`,
//! spreads the projected points evenly (resampling). The sums run over the `k` nearest
//! neighbours (θ is below 1e-3 past ~0.65 h, so `k` should cover that radius). `ε` (a floor on
//! the L1 weights) keeps a projected point from locking onto the input sample it started
//! on.

use crate::denoise::classical::local::{
    median_spacing, model_length, par_fill, spec_at_least, spec_in_range, spec_length,
};
use crate::denoise::registry::MethodSpec;
use crate::denoise::{Denoiser, Patch, PatchReport, StepControl, TileSpec};
use crate::error::Result;
use crate::geometry::knn::{KnnIndex, knn_self};
use crate::geometry::{Point3, dist2};

/// WLOP parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wlop {
    /// Neighbours (self excluded for the repulsion) in both sums. Default 32.
    pub k: usize,
    /// Support radius h in the cloud's own units. Default: 5 × the patch's median
    /// nearest-neighbour distance.
    pub h: Option<f64>,
    /// Repulsion strength μ ∈ [0, 0.5). Default 0.45 (the paper's).
    pub mu: f64,
    /// Iterations. Default 10.
    pub iterations: u32,
}

impl Default for Wlop {
    fn default() -> Self {
        Wlop {
            k: 32,
            h: None,
            mu: 0.45,
            iterations: 10,
        }
    }
}

impl Wlop {
    /// Parameters from `key=value` pairs: `k`, `h` (cloud units), `mu`, `iterations`.
    pub fn from_spec(spec: &MethodSpec) -> Result<Self> {
        spec.check_keys(&["k", "h", "mu", "iterations"])?;
        let d = Wlop::default();
        Ok(Wlop {
            k: spec_at_least(spec, "k", d.k, 3)?,
            h: spec_length(spec, "h")?,
            mu: spec_in_range(spec, "mu", d.mu, 0.0, 0.5)?,
            iterations: spec.param("iterations", d.iterations)?,
        })
    }
}

impl Denoiser for Wlop {
    fn name(&self) -> &str {
        "wlop"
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
        let _span = tracing::debug_span!("wlop", points = n, k).entered();
        let mut done = 0;
        if k == 0 || !control.may_start(0) {
            return Ok(PatchReport {
                steps_done: 0,
                steps_planned: self.iterations,
            });
        }
        let input: Vec<Point3> = patch.points.to_vec();
        let index = KnnIndex::new(&input);
        let in_nb = index.knn_batch(&input, k, true);
        let spacing = median_spacing(&in_nb);
        let h = model_length(self.h, patch.units_per_model_unit, 5.0 * spacing);
        if !(h > 0.0) {
            return Ok(PatchReport {
                steps_done: 0,
                steps_planned: self.iterations,
            });
        }
        let inv_h2 = 16.0 / (h * h);
        let theta = |d2: f64| (-d2 * inv_h2).exp();
        let eps = 0.25 * spacing.max(1e-6 * h);

        // Input density v_j (fixed).
        let mut v: Vec<f64> = Vec::with_capacity(n);
        par_fill(&mut v, n, 0.0, |j| {
            1.0 + in_nb
                .row_dist2(j)
                .iter()
                .map(|&d| theta(d as f64))
                .sum::<f64>()
        });
        let mut w: Vec<f64> = Vec::with_capacity(n);
        let mut next: Vec<Point3> = Vec::with_capacity(n);
        while done < planned && control.may_start(done) {
            let x: &[Point3] = patch.points;
            let to_input = index.knn_batch(x, k, false);
            let among = knn_self(x, k, false);
            par_fill(&mut w, n, 0.0, |i| {
                1.0 + among
                    .row_dist2(i)
                    .iter()
                    .map(|&d| theta(d as f64))
                    .sum::<f64>()
            });
            par_fill(&mut next, n, [0.0; 3], |i| {
                let xi = x[i];
                // Data term.
                let (mut sa, mut acc) = (0.0f64, [0.0f64; 3]);
                for (&j, &dd) in to_input.row(i).iter().zip(to_input.row_dist2(i)) {
                    let dd = dd as f64;
                    let a = theta(dd) / dd.sqrt().max(eps) / v[j as usize];
                    let p = input[j as usize];
                    sa += a;
                    for c in 0..3 {
                        acc[c] += a * p[c] as f64;
                    }
                }
                let mut out = if sa > 0.0 {
                    [acc[0] / sa, acc[1] / sa, acc[2] / sa]
                } else {
                    [xi[0] as f64, xi[1] as f64, xi[2] as f64]
                };
                // Repulsion term.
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
                    for c in 0..3 {
                        out[c] += self.mu * rep[c] / sb;
                    }
                }
                [out[0] as f32, out[1] as f32, out[2] as f32]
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
