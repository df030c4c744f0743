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
use crate::{Denoiser, Patch, PatchReport, ScoredFlagger, StepControl, TileSpec};
use gpcd_core::error::Result;
use gpcd_core::geometry::knn::{knn_self, knn_self_rows};
use gpcd_core::geometry::{Neighbours, Point3};

/// Statistical outlier flagging: point `i` is an outlier when its mean distance to its `k`
/// nearest neighbours `d_i` exceeds `μ + α·σ`, with μ and σ the mean and standard deviation
/// of `d` over the patch, owned points and halo (statistics local to a region of `max_owned`
/// points rather than global). Under the [`crate::Engine`] it runs as a [`ScoredFlagger`]
/// (same flags, each point searched about once instead of once per patch holding it).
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

/// Mean neighbour distance of every row of `nb` (its `k` squared distances, square-rooted
/// and averaged in f64).
fn mean_distances(nb: &Neighbours) -> Vec<f64> {
    let k = nb.k as f64;
    nb.dist2
        .chunks_exact(nb.k)
        .map(|row| row.iter().map(|&d| (d as f64).sqrt()).sum::<f64>() / k)
        .collect()
}

/// The `best.len()` smallest values of `d2` (`best.len() ≤ d2.len()`, no NaN), ascending,
/// into `best`: the values a full sort's first `best.len()` entries would have.
fn k_smallest(d2: &[f32], best: &mut [f32]) {
    best.fill(f32::INFINITY);
    let last = best.len() - 1;
    for &d in d2 {
        if d < best[last] {
            let mut j = last;
            while j > 0 && best[j - 1] > d {
                best[j] = best[j - 1];
                j -= 1;
            }
            best[j] = d;
        }
    }
}

/// Sets `flags[i]` when `scores[i] > μ + α·σ`, μ and σ the mean and population standard
/// deviation of the finite `scores` (`flags` may be shorter: the first scores' flags only;
/// a NaN score is never flagged). Nothing is set when no score is finite.
fn flag_above(scores: &[f64], alpha: f64, flags: &mut [bool]) {
    let finite = || scores.iter().filter(|d| d.is_finite());
    let m = finite().count();
    if m == 0 {
        return;
    }
    let mu = finite().sum::<f64>() / m as f64;
    let var = finite().map(|d| (d - mu).powi(2)).sum::<f64>() / m as f64;
    let thr = mu + alpha * var.sqrt();
    for (f, d) in flags.iter_mut().zip(scores) {
        *f = *d > thr;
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
            halo_neighbours: 0,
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
        // One patch on its own: every point is scored (the halo's scores enter the
        // statistics). The engine runs the two-pass form instead ([`Denoiser::scored`]).
        let mean_d = mean_distances(&knn_self(patch.points, k, false));
        flag_above(&mean_d, self.alpha, patch.flags);
        Ok(FLAGGED)
    }

    fn scored(&self) -> Option<&dyn ScoredFlagger> {
        Some(self)
    }
}

impl ScoredFlagger for StatisticalOutliers {
    /// The mean distance of each queried point to its `k` nearest other points; the reach
    /// is the k-th distance.
    fn scores(&self, points: &[Point3], rows: usize) -> (Vec<f64>, Vec<f32>) {
        let n = points.len();
        let rows = rows.min(n);
        let k = self.k.min(n.saturating_sub(1));
        let _span = tracing::debug_span!("outlier_stat_scores", points = n, rows, k).entered();
        if k == 0 {
            return (vec![f64::NAN; rows], vec![0.0; rows]);
        }
        let nb = knn_self_rows(points, rows, k, false);
        let reach = nb.dist2.chunks_exact(k).map(|r| r[k - 1].sqrt()).collect();
        (mean_distances(&nb), reach)
    }

    /// Every distance from each row, the `k` smallest ascending: the grid's values and
    /// summation order, so the same scores bit for bit.
    fn scores_exhaustive(&self, points: &[Point3], rows: usize) -> Vec<f64> {
        let n = points.len();
        let k = self.k.min(n.saturating_sub(1));
        if k == 0 {
            return vec![f64::NAN; rows.min(n)];
        }
        let mut d2 = vec![0f32; n];
        let mut best = vec![f32::INFINITY; k];
        (0..rows.min(n))
            .map(|q| {
                let p = points[q];
                for (d, r) in d2.iter_mut().zip(points) {
                    let (dx, dy, dz) = (r[0] - p[0], r[1] - p[1], r[2] - p[2]);
                    *d = dx * dx + dy * dy + dz * dz;
                }
                // Not its own neighbour: with k ≤ n − 1 others, an ∞ here never displaces
                // a value the result needs (another ∞ has the same value).
                d2[q] = f32::INFINITY;
                k_smallest(&d2, &mut best);
                best.iter().map(|&d| (d as f64).sqrt()).sum::<f64>() / k as f64
            })
            .collect()
    }

    fn flags_from(&self, scores: &[f64], flags: &mut [bool]) {
        flag_above(scores, self.alpha, flags);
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
        // Flags depend on each point's own row: only the owned points are queried.
        let owned = patch.n_owned.min(n);
        let nb = knn_self_rows(patch.points, owned, k, false);
        let r = match self.radius {
            Some(_) => model_length(self.radius, patch.units_per_model_unit, 0.0),
            None => {
                let first = knn_self(patch.points, 1, false);
                5.0 * median_spacing(&first)
            }
        };
        let r2 = (r * r) as f32;
        for (i, f) in patch.flags[..owned].iter_mut().enumerate() {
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use gpcd_core::geometry::{Point3, dist2};
    use gpcd_core::util::Rng;

    /// A noisy plane of `owned + halo` points with a few points lifted off it (some owned,
    /// some in the halo); the owned points come first.
    fn patch_points(owned: usize, halo: usize, seed: u64) -> Vec<Point3> {
        let mut r = Rng::new(seed);
        (0..owned + halo)
            .map(|i| {
                let lift = if i % 97 == 5 { 0.3 } else { 0.0 };
                [
                    r.uniform() as f32,
                    r.uniform() as f32,
                    (0.002 * r.normal() + lift) as f32,
                ]
            })
            .collect()
    }

    /// Brute-force mean distance of point `i` to its `k` nearest other points of `pts`.
    pub(crate) fn brute_mean_d(pts: &[Point3], i: usize, k: usize) -> f64 {
        let mut d: Vec<f32> = (0..pts.len())
            .filter(|&j| j != i)
            .map(|j| dist2(pts[i], pts[j]))
            .collect();
        d.sort_by(f32::total_cmp);
        d[..k].iter().map(|&x| (x as f64).sqrt()).sum::<f64>() / k as f64
    }

    /// The straightforward reference: `scores[i] > mean + alpha * sd` over all of `scores`.
    pub(crate) fn reference_flags(scores: &[f64], alpha: f64) -> Vec<bool> {
        let n = scores.len() as f64;
        let mu = scores.iter().sum::<f64>() / n;
        let sd = (scores.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / n).sqrt();
        scores.iter().map(|&d| d > mu + alpha * sd).collect()
    }

    /// Runs `d` on one patch; returns the flags of every patch point.
    fn run(d: &dyn Denoiser, pts: &[Point3], owned: usize) -> Vec<bool> {
        let mut points = pts.to_vec();
        let mut flags = vec![false; pts.len()];
        let mut patch = Patch::new(&mut points, owned, &mut flags);
        d.denoise_patch(&mut patch, &StepControl::UNLIMITED)
            .unwrap();
        assert_eq!(points, pts, "flaggers move nothing");
        flags
    }

    #[test]
    fn statistical_flags_match_a_brute_force_reference() {
        for (owned, halo, k, alpha) in [(1500, 600, 8, 4.0), (900, 0, 8, 2.0), (700, 300, 17, 1.0)]
        {
            let pts = patch_points(owned, halo, owned as u64);
            let d = StatisticalOutliers { k, alpha };
            let scores: Vec<f64> = (0..pts.len()).map(|i| brute_mean_d(&pts, i, k)).collect();
            // One patch handed over directly: every point scored and flagged.
            let want = reference_flags(&scores, alpha);
            let got = run(&d, &pts, owned);
            assert_eq!(
                got, want,
                "owned {owned}, halo {halo}, k {k}, alpha {alpha}"
            );
            let flagged = want.iter().filter(|&&f| f).count();
            assert!(flagged >= 5, "the lifted points are found ({flagged})");
            // The scored form: the owned points' scores against all points.
            let sc = d.scored().unwrap();
            let (owned_scores, reach) = sc.scores(&pts, owned);
            assert_eq!(owned_scores, scores[..owned]);
            assert_eq!(reach.len(), owned);
            assert_eq!(sc.scores_exhaustive(&pts, owned), scores[..owned]);
            let mut owned_flags = vec![false; owned];
            sc.flags_from(&scores, &mut owned_flags);
            assert_eq!(owned_flags, want[..owned]);
        }
    }

    #[test]
    fn k_smallest_equals_the_sorted_prefix() {
        let mut r = Rng::new(12);
        for (n, k) in [(1, 1), (9, 8), (50, 8), (300, 1), (300, 16), (1000, 40)] {
            // Coarse values: many ties.
            let d2: Vec<f32> = (0..n)
                .map(|_| (r.uniform() * 30.0).round() as f32)
                .collect();
            let mut best = vec![0f32; k];
            k_smallest(&d2, &mut best);
            let mut want = d2.clone();
            want.sort_by(f32::total_cmp);
            assert_eq!(best, want[..k], "n {n}, k {k}");
        }
        let mut best = [0f32; 3];
        k_smallest(&[2.0, f32::INFINITY, 1.0, f32::INFINITY], &mut best);
        assert_eq!(best, [1.0, 2.0, f32::INFINITY]);
    }

    #[test]
    fn radius_flags_match_a_brute_force_reference() {
        let (owned, halo) = (1200, 500);
        let pts = patch_points(owned, halo, 3);
        let (radius, m) = (0.03, 4);
        let d = RadiusOutliers {
            radius: Some(radius),
            min_neighbours: m,
        };
        let mut got = run(&d, &pts, owned);
        assert!(
            got[owned..].iter().all(|&f| !f),
            "halo points are not queried"
        );
        got.truncate(owned);
        let r2 = (radius * radius) as f32;
        let want: Vec<bool> = (0..owned)
            .map(|i| {
                let within = (0..pts.len())
                    .filter(|&j| j != i && dist2(pts[i], pts[j]) <= r2)
                    .count();
                within < m
            })
            .collect();
        assert_eq!(got, want);
        assert!(want.iter().any(|&f| f) && want.iter().any(|&f| !f));
    }
}
