//! Quality metrics per shared/spec/metrics.md: Chamfer distance, point-to-mesh distance
//! (exact point–triangle distance through a BVH), GPCD++'s uniformity metric and Hausdorff.
//! (Being written; signatures are fixed.)
//!
//! The `chamfer`/`p2m`/`hausdorff`/`uniformity` functions take points **already in the frame
//! to measure in**; [`evaluate`] applies the convention of the papers first (normalise
//! prediction, GT and mesh with the reference's unit-sphere transform).

use crate::error::Result;
use crate::geometry::{Point3, TriMesh};

/// Chamfer distance: mean over pred of the squared distance to the nearest GT point, plus the
/// same from GT to pred. Squared distances, no 0.5 factor.
pub fn chamfer(pred: &[Point3], gt: &[Point3]) -> Result<f64> {
    unimplemented!(
        "metrics::chamfer is being written ({} vs {})",
        pred.len(),
        gt.len()
    )
}

/// Point-to-mesh: mean over points of the squared distance to the nearest triangle, plus the
/// mean over triangles of the squared distance to the nearest point.
pub fn p2m(pred: &[Point3], mesh: &TriMesh) -> Result<f64> {
    unimplemented!(
        "metrics::p2m is being written ({} points, {} faces)",
        pred.len(),
        mesh.faces.len()
    )
}

/// Symmetric Hausdorff distance (not squared): max of both directed maxima of NN distances.
pub fn hausdorff(pred: &[Point3], gt: &[Point3]) -> Result<f64> {
    unimplemented!(
        "metrics::hausdorff is being written ({} vs {})",
        pred.len(),
        gt.len()
    )
}

/// Switches of the uniformity metric (defaults are the spec's).
#[derive(Clone, Debug, PartialEq)]
pub struct UniformityConfig {
    /// Fraction of GT points used as FPS ball seeds (0.05).
    pub seed_fraction: f64,
    /// Ball area fractions p; radius r = √p (0.004, 0.006, 0.008, 0.010).
    pub ps: Vec<f64>,
    /// Balls with fewer predicted points than this are skipped (5).
    pub min_pred_points: usize,
}

impl Default for UniformityConfig {
    fn default() -> Self {
        UniformityConfig {
            seed_fraction: 0.05,
            ps: vec![0.004, 0.006, 0.008, 0.010],
            min_pred_points: 5,
        }
    }
}

/// Result of the uniformity metric.
#[derive(Clone, Debug, PartialEq)]
pub struct UniformityReport {
    /// Σ_p U(p) — the reported "Uni" (raw; papers print ×10³).
    pub uni: f64,
    /// U(p) per ball fraction, in `UniformityConfig::ps` order.
    pub per_p: Vec<f64>,
    /// Balls evaluated in total (seeds × ps).
    pub balls: usize,
    /// Balls skipped for having too few predicted points (holes hide there).
    pub skipped: usize,
}

/// GPCD++'s modified PU-GAN uniformity of `pred` against `gt` (same frame).
pub fn uniformity(
    pred: &[Point3],
    gt: &[Point3],
    cfg: &UniformityConfig,
) -> Result<UniformityReport> {
    unimplemented!(
        "metrics::uniformity is being written ({} vs {}, {cfg:?})",
        pred.len(),
        gt.len()
    )
}

/// Every metric of a prediction, raw (unscaled) values.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EvalReport {
    pub cd: f64,
    pub p2m: Option<f64>,
    pub uni: f64,
    pub hausdorff: f64,
    pub n_pred: usize,
    pub n_gt: usize,
    /// Uniformity balls skipped (too few predicted points).
    pub uni_skipped: usize,
}

/// Evaluates `pred` against `gt` (and `mesh` for P2M) with the papers' convention: all inputs
/// are normalised with the reference's unit-sphere transform (GT cloud for CD/Uni/Hausdorff,
/// mesh vertices for P2M) before measuring.
pub fn evaluate(
    pred: &[Point3],
    gt: &[Point3],
    mesh: Option<&TriMesh>,
    uni: &UniformityConfig,
) -> Result<EvalReport> {
    unimplemented!(
        "metrics::evaluate is being written ({} vs {}, mesh {}, {uni:?})",
        pred.len(),
        gt.len(),
        mesh.is_some()
    )
}
