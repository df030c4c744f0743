//! The Chamfer loss and its gradient, for training terms beyond the EMD.

use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{KnnIndex, Point3};

/// Chamfer distance `mean_i min_j ‖x_i − y_j‖² + mean_j min_i ‖x_i − y_j‖²` (the metric of
/// [`gpcd_core::metrics::chamfer`]) and its gradient with respect to `x` with the nearest
/// neighbours held fixed: `2(x_i − y_nn(i))/N + Σ_{j: nn(j) = i} 2(x_i − y_j)/M`, shape
/// `N × 3` like `x`. Both sets in the same frame; neither may be empty.
pub fn chamfer_loss(x: &[Point3], y: &[Point3]) -> Result<(f64, Vec<Point3>)> {
    if x.is_empty() || y.is_empty() {
        return Err(Error::Empty {
            what: "Chamfer loss point set".into(),
        });
    }
    let (xi, yi) = rayon::join(|| KnnIndex::new(x), || KnnIndex::new(y));
    let nearest = |index: &KnnIndex, q: &Point3| {
        index
            .nearest(q)
            .map(|(k, d)| (k as usize, d))
            .ok_or_else(|| Error::Other("empty index".into()))
    };
    let mut grad = vec![[0.0f32; 3]; x.len()];
    let mut loss = 0.0f64;
    // A nearest-neighbour pair (x_i, y_j) of one direction, weighted by w = 1/|direction's
    // set|, adds w·‖x_i − y_j‖² to the loss and 2w(x_i − y_j) to the gradient at x_i.
    let mut add = |i: usize, j: usize, d: f32, w: f32| {
        loss += d as f64 * w as f64;
        for a in 0..3 {
            grad[i][a] += 2.0 * w * (x[i][a] - y[j][a]);
        }
    };
    for (i, p) in x.iter().enumerate() {
        let (j, d) = nearest(&yi, p)?;
        add(i, j, d, 1.0 / x.len() as f32);
    }
    for (j, q) in y.iter().enumerate() {
        let (i, d) = nearest(&xi, q)?;
        add(i, j, d, 1.0 / y.len() as f32);
    }
    Ok((loss, grad))
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn cloud(n: usize, r: &mut Rng) -> Vec<Point3> {
        (0..n)
            .map(|_| {
                [
                    r.range(-1.0, 1.0) as f32,
                    r.range(-1.0, 1.0) as f32,
                    r.range(-1.0, 1.0) as f32,
                ]
            })
            .collect()
    }

    #[test]
    fn value_matches_the_metric_and_gradient_matches_finite_differences() {
        let mut r = Rng::new(5);
        let x = cloud(60, &mut r);
        let y = cloud(45, &mut r);
        let (l, g) = chamfer_loss(&x, &y).unwrap();
        let metric = gpcd_core::metrics::chamfer(&x, &y).unwrap();
        assert!(
            (l - metric).abs() < 1e-6 * metric.max(1.0),
            "{l} vs {metric}"
        );
        // Small steps keep every nearest neighbour unchanged, where the loss is smooth.
        let h = 1e-3f32;
        for &(i, a) in &[(0usize, 0usize), (7, 1), (33, 2), (59, 0)] {
            let mut xp = x.clone();
            xp[i][a] += h;
            let mut xm = x.clone();
            xm[i][a] -= h;
            let fd = (gpcd_core::metrics::chamfer(&xp, &y).unwrap()
                - gpcd_core::metrics::chamfer(&xm, &y).unwrap())
                / (2.0 * h as f64);
            assert!(
                (fd - g[i][a] as f64).abs() < 1e-3 * fd.abs().max(1e-2),
                "point {i} axis {a}: fd {fd} vs {}",
                g[i][a]
            );
        }
        assert!(chamfer_loss(&[], &y).is_err());
    }
}
