//! Symmetric Hausdorff distance.

use crate::error::Result;
use crate::geometry::Point3;
use crate::metrics::chamfer::BidirectionalNn;
use crate::metrics::check_cloud;

/// Symmetric Hausdorff distance (not squared): max of both directed maxima of NN distances.
///
/// Both clouds in the same frame; fails for an empty cloud or a non-finite coordinate.
pub fn hausdorff(pred: &[Point3], gt: &[Point3]) -> Result<f64> {
    let _span = tracing::debug_span!("hausdorff", n_pred = pred.len(), n_gt = gt.len()).entered();
    check_cloud(pred, "prediction")?;
    check_cloud(gt, "ground truth")?;
    Ok(BidirectionalNn::new(pred, gt).hausdorff())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hausdorff_of_an_outlier_and_of_identical_clouds() {
        let gt: Vec<Point3> = (0..100).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        assert_eq!(hausdorff(&gt, &gt).unwrap(), 0.0);
        // One outlier 3 units above the first point dominates one direction.
        let mut pred = gt.clone();
        pred.push([0.0, 3.0, 0.0]);
        assert!((hausdorff(&pred, &gt).unwrap() - 3.0).abs() < 1e-6);
        // A prediction covering only half the line: the other direction dominates.
        let half = &gt[..50];
        let expect = (99.0 - 49.0) * 0.01;
        assert!((hausdorff(half, &gt).unwrap() - expect).abs() < 1e-6);
        assert!(hausdorff(&[], &gt).is_err());
    }
}
