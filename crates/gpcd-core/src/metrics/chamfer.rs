//! Chamfer distance and the nearest-neighbour distances it (and Hausdorff) is built from.

use crate::error::Result;
use crate::geometry::{KnnIndex, Point3};
use crate::metrics::{check_cloud, mean_f64};
use rayon::prelude::*;

/// Squared distance from every query point to its nearest point in `index`, in parallel.
///
/// Same frame as the indexed points; one entry per query (∞ for an empty index). This is also
/// the per-point error used for pictures.
pub fn nearest_dist2(queries: &[Point3], index: &KnnIndex) -> Vec<f32> {
    queries
        .par_iter()
        .map(|q| index.nearest(q).map_or(f32::INFINITY, |(_, d)| d))
        .collect()
}

/// Nearest-neighbour squared distances in both directions between two clouds.
#[derive(Clone, Debug, PartialEq)]
pub struct BidirectionalNn {
    /// For each predicted point, the squared distance to the nearest GT point.
    pub pred_to_gt: Vec<f32>,
    /// For each GT point, the squared distance to the nearest predicted point.
    pub gt_to_pred: Vec<f32>,
}

impl BidirectionalNn {
    /// Both directions from prebuilt indices over `pred` and `gt`.
    pub fn from_indices(
        pred: &[Point3],
        pred_index: &KnnIndex,
        gt: &[Point3],
        gt_index: &KnnIndex,
    ) -> Self {
        let (pred_to_gt, gt_to_pred) = rayon::join(
            || nearest_dist2(pred, gt_index),
            || nearest_dist2(gt, pred_index),
        );
        BidirectionalNn {
            pred_to_gt,
            gt_to_pred,
        }
    }

    /// Both directions, building the two k-d trees (in parallel).
    pub fn new(pred: &[Point3], gt: &[Point3]) -> Self {
        let (pi, gi) = rayon::join(|| KnnIndex::new(pred), || KnnIndex::new(gt));
        Self::from_indices(pred, &pi, gt, &gi)
    }

    /// Chamfer distance: the sum of both mean squared NN distances (f64 accumulation).
    pub fn chamfer(&self) -> f64 {
        mean_f64(self.pred_to_gt.iter().map(|&d| d as f64))
            + mean_f64(self.gt_to_pred.iter().map(|&d| d as f64))
    }

    /// Symmetric Hausdorff distance (not squared).
    pub fn hausdorff(&self) -> f64 {
        let m = self
            .pred_to_gt
            .iter()
            .chain(&self.gt_to_pred)
            .fold(0.0f32, |a, &b| a.max(b));
        (m as f64).sqrt()
    }
}

/// Chamfer distance: mean over pred of the squared distance to the nearest GT point, plus the
/// same from GT to pred. Squared distances, no 0.5 factor.
///
/// Both clouds in the same frame (no normalisation here; see [`crate::metrics::evaluate`]).
/// Fails for an empty cloud or a non-finite coordinate.
pub fn chamfer(pred: &[Point3], gt: &[Point3]) -> Result<f64> {
    let _span = tracing::debug_span!("chamfer", n_pred = pred.len(), n_gt = gt.len()).entered();
    check_cloud(pred, "prediction")?;
    check_cloud(gt, "ground truth")?;
    Ok(BidirectionalNn::new(pred, gt).chamfer())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use crate::geometry::dist2;
    use crate::util::Rng;

    fn grid(n: usize, h: f32) -> Vec<Point3> {
        let mut v = Vec::new();
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    v.push([i as f32 * h, j as f32 * h, k as f32 * h]);
                }
            }
        }
        v
    }

    #[test]
    fn cd_of_a_cloud_with_itself_is_zero() {
        let g = grid(12, 0.1);
        assert_eq!(chamfer(&g, &g).unwrap(), 0.0);
    }

    #[test]
    fn cd_of_a_shifted_grid_is_twice_the_shift_squared() {
        // Shift < half the spacing along one axis: every point's nearest neighbour in the
        // other cloud is its own twin, so both directions give δ².
        let h = 0.1f32;
        let g = grid(15, h);
        for delta in [0.01f32, 0.03, 0.049] {
            let s: Vec<Point3> = g.iter().map(|p| [p[0] + delta, p[1], p[2]]).collect();
            let cd = chamfer(&s, &g).unwrap();
            let expect = 2.0 * (delta as f64).powi(2);
            assert!(
                (cd - expect).abs() < 1e-4 * expect,
                "δ = {delta}: {cd} vs {expect}"
            );
        }
    }

    #[test]
    fn cd_and_hausdorff_equal_brute_force() {
        let mut r = Rng::new(3);
        let a: Vec<Point3> = (0..700)
            .map(|_| [r.uniform() as f32, r.uniform() as f32, r.uniform() as f32])
            .collect();
        let b: Vec<Point3> = (0..400)
            .map(|_| {
                [
                    r.uniform() as f32,
                    r.uniform() as f32,
                    2.0 * r.uniform() as f32,
                ]
            })
            .collect();
        let nn = |x: &Point3, ys: &[Point3]| {
            ys.iter()
                .map(|y| dist2(*x, *y) as f64)
                .fold(f64::INFINITY, f64::min)
        };
        let ab: Vec<f64> = a.iter().map(|x| nn(x, &b)).collect();
        let ba: Vec<f64> = b.iter().map(|x| nn(x, &a)).collect();
        let cd = ab.iter().sum::<f64>() / 700.0 + ba.iter().sum::<f64>() / 400.0;
        let hd = ab.iter().chain(&ba).copied().fold(0.0, f64::max).sqrt();
        let bi = BidirectionalNn::new(&a, &b);
        assert!((bi.chamfer() - cd).abs() < 1e-9);
        assert!((bi.hausdorff() - hd).abs() < 1e-7);
        assert!((chamfer(&a, &b).unwrap() - cd).abs() < 1e-9);
        // Not symmetric in the sizes, but symmetric in the sum.
        assert!((chamfer(&b, &a).unwrap() - cd).abs() < 1e-9);
    }

    #[test]
    fn empty_and_nan_inputs_are_errors() {
        let g = grid(3, 1.0);
        assert!(matches!(chamfer(&[], &g), Err(Error::Empty { .. })));
        assert!(matches!(chamfer(&g, &[]), Err(Error::Empty { .. })));
        let mut bad = g.clone();
        bad[4][1] = f32::NAN;
        let e = chamfer(&bad, &g).unwrap_err();
        assert!(matches!(e, Error::NonFinite { index: 4, .. }), "{e}");
        assert!(e.to_string().contains("prediction"));
        bad[4][1] = f32::INFINITY;
        assert!(
            chamfer(&g, &bad)
                .unwrap_err()
                .to_string()
                .contains("ground truth")
        );
    }
}
