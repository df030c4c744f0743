//! Outlier flagging: statistical (mean k-NN distance far above the patch's distribution) and
//! radius (too few neighbours within a ball). Both only set `patch.flags`; points are not
//! moved.
//!
//! They report `steps_done = 0` (no movement step ran) so the engine hands every position
//! back bit for bit; a deadline that has already passed before the patch starts reports
//! `steps_planned = 1` (the flagging pass was cut, no flags set).

use crate::MethodSpec;
use crate::classical::local::{
    median_spacing, model_length, spec_at_least, spec_in_range, spec_length,
};
use crate::{Denoiser, Patch, PatchReport, StepControl, TileSpec};
use gpcd_core::error::Result;
use gpcd_core::geometry::knn::knn_self;

/// Statistical outlier flagging: point `i` is an outlier when its mean distance to its `k`
/// nearest neighbours `d_i` exceeds `μ + α·σ`, with μ and σ the mean and standard deviation
/// of `d` over the patch (owned points and halo, so statistics are local to a region of
/// `max_owned` points rather than global).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StatisticalOutliers {
    /// Neighbours per point (self excluded). Default 16.
    pub k: usize,
    /// Threshold in standard deviations above the mean. Default 1.0.
    pub alpha: f64,
}

impl Default for StatisticalOutliers {
    fn default() -> Self {
        StatisticalOutliers { k: 16, alpha: 1.0 }
    }
}

/// Radius outlier flagging: point `i` is an outlier when fewer than `min_neighbours` other
/// points lie within `radius` of it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RadiusOutliers {
    /// Ball radius in the cloud's own units. Default: 5 × the patch's median
    /// nearest-neighbour distance (≈ 17 neighbours expected on a surface sampled by a
    /// Poisson process, more on blue-noise samples).
    pub radius: Option<f64>,
    /// Fewest neighbours (self excluded) an inlier has within `radius`. Default 4.
    pub min_neighbours: usize,
}

impl Default for RadiusOutliers {
    fn default() -> Self {
        RadiusOutliers {
            radius: None,
            min_neighbours: 4,
        }
    }
}

impl StatisticalOutliers {
    /// Parameters from `key=value` pairs: `k`, `alpha`.
    pub fn from_spec(spec: &MethodSpec) -> Result<Self> {
        spec.check_keys(&["k", "alpha"])?;
        let d = StatisticalOutliers::default();
        Ok(StatisticalOutliers {
            k: spec_at_least(spec, "k", d.k, 1)?,
            alpha: spec_in_range(spec, "alpha", d.alpha, -10.0, 100.0)?,
        })
    }
}

impl RadiusOutliers {
    /// Parameters from `key=value` pairs: `radius` (cloud units), `min_neighbours`.
    pub fn from_spec(spec: &MethodSpec) -> Result<Self> {
        spec.check_keys(&["radius", "min_neighbours"])?;
        let d = RadiusOutliers::default();
        Ok(RadiusOutliers {
            radius: spec_length(spec, "radius")?,
            min_neighbours: spec_at_least(spec, "min_neighbours", d.min_neighbours, 1)?,
        })
    }
}

fn not_run() -> PatchReport {
    PatchReport {
        steps_done: 0,
        steps_planned: 1,
    }
}

const FLAGGED: PatchReport = PatchReport {
    steps_done: 0,
    steps_planned: 0,
};

impl Denoiser for StatisticalOutliers {
    fn name(&self) -> &str {
        "outlier-stat"
    }

    /// Larger patches than the engine default with a smaller halo: the statistics see more
    /// context and fewer halo points are searched (measured in BENCHMARKS.md, "Noise
    /// classification").
    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            max_owned: 16_384,
            halo: 0.1,
            min_points: self.k + 2,
        }
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        if !control.may_start(0) {
            return Ok(not_run());
        }
        let n = patch.points.len();
        let k = self.k.min(n.saturating_sub(1));
        let _span = tracing::debug_span!("outlier_stat", points = n, k).entered();
        if k == 0 {
            return Ok(FLAGGED);
        }
        let nb = knn_self(patch.points, k, false);
        // Mean neighbour distance per point, reusing one buffer.
        let mean_d: Vec<f64> = (0..n)
            .map(|i| {
                nb.row_dist2(i)
                    .iter()
                    .map(|&d| (d as f64).sqrt())
                    .sum::<f64>()
                    / k as f64
            })
            .collect();
        let mu = mean_d.iter().sum::<f64>() / n as f64;
        let var = mean_d.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / n as f64;
        let thr = mu + self.alpha * var.sqrt();
        for (f, d) in patch.flags.iter_mut().zip(&mean_d) {
            *f = *d > thr;
        }
        Ok(FLAGGED)
    }
}

impl Denoiser for RadiusOutliers {
    fn name(&self) -> &str {
        "outlier-radius"
    }

    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            min_points: self.min_neighbours + 2,
            ..TileSpec::default()
        }
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        if !control.may_start(0) {
            return Ok(not_run());
        }
        let n = patch.points.len();
        let m = self.min_neighbours;
        let _span = tracing::debug_span!("outlier_radius", points = n, m).entered();
        if m == 0 {
            return Ok(FLAGGED);
        }
        // "At least m neighbours within r" ⇔ "the m-th nearest other point is within r":
        // one fixed-size k-NN query instead of an unbounded ball query.
        let k = m.max(1);
        let nb = knn_self(patch.points, k, false);
        let r = match self.radius {
            Some(_) => model_length(self.radius, patch.units_per_model_unit, 0.0),
            None => {
                let first = knn_self(patch.points, 1, false);
                5.0 * median_spacing(&first)
            }
        };
        let r2 = (r * r) as f32;
        for (i, f) in patch.flags.iter_mut().enumerate() {
            // Rows of patches with fewer than m + 1 points are padded with ∞ or repeats;
            // a repeat of an in-radius point still means fewer than m distinct ones, so
            // count the distinct indices that are within r.
            let row = nb.row(i);
            let d2 = nb.row_dist2(i);
            let distinct_within = (0..k)
                .filter(|&t| d2[t] <= r2 && (t == 0 || row[t] != row[t - 1]))
                .count();
            *f = distinct_within < m;
        }
        Ok(FLAGGED)
    }
}
