//! Quality metrics per shared/spec/metrics.md: Chamfer distance, point-to-mesh distance
//! (exact point–triangle distance through a BVH), GPCD++'s uniformity metric and Hausdorff.
//!
//! The `chamfer`/`p2m`/`hausdorff`/`uniformity` functions take points **already in the frame
//! to measure in**; [`evaluate`] applies the convention of the papers first (normalise
//! prediction, GT and mesh with the reference's unit-sphere transform). All values are raw
//! (papers print CD and P2M ×10⁴, Uni ×10³).

pub mod chamfer;
pub mod hausdorff;
pub mod p2m;
pub mod uniformity;

pub use chamfer::{BidirectionalNn, chamfer, nearest_dist2};
pub use hausdorff::hausdorff;
pub use p2m::{P2mParts, p2m, p2m_parts};
pub use uniformity::{UniformityConfig, UniformityReport, uniformity};

use crate::error::Result;
use crate::geometry::cloud::check_points;
use crate::geometry::{KnnIndex, Normalization, Point3, TriMesh};
use std::time::Instant;

/// Fails for an empty cloud or a non-finite coordinate, naming the cloud.
pub(crate) fn check_cloud(points: &[Point3], what: &str) -> Result<()> {
    check_points(points, what)
}

/// Mean of the values in f64 (sequential, so bit-reproducible); 0 for none.
pub(crate) fn mean_f64(values: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0f64, 0usize);
    for v in values {
        s += v;
        n += 1;
    }
    if n == 0 { 0.0 } else { s / n as f64 }
}

/// Every metric of a prediction, raw (unscaled) values.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EvalReport {
    /// Chamfer distance in the GT's unit-sphere frame (squared units).
    pub cd: f64,
    /// Point-to-mesh distance in the mesh's unit-sphere frame (squared units), if a mesh was given.
    pub p2m: Option<f64>,
    /// Uniformity Σ_p U(p) in the GT's unit-sphere frame (NaN, printed as JSON null, when a
    /// ball fraction kept no ball).
    pub uni: f64,
    /// Symmetric Hausdorff distance in the GT's unit-sphere frame (not squared).
    pub hausdorff: f64,
    pub n_pred: usize,
    pub n_gt: usize,
    /// Uniformity balls skipped (too few predicted points).
    pub uni_skipped: usize,
}

/// Evaluates `pred` against `gt` (and `mesh` for P2M) with the papers' convention: all inputs
/// are normalised with the reference's unit-sphere transform (GT cloud for CD/Uni/Hausdorff,
/// mesh vertices for P2M) before measuring.
///
/// Inputs are in any common frame and unit. Fails with one clear line for an empty cloud,
/// NaN/inf coordinates, a mesh without faces or with invalid indices, or a bad `uni` config.
pub fn evaluate(
    pred: &[Point3],
    gt: &[Point3],
    mesh: Option<&TriMesh>,
    uni: &UniformityConfig,
) -> Result<EvalReport> {
    let _span = tracing::info_span!("evaluate", n_pred = pred.len(), n_gt = gt.len()).entered();
    check_cloud(pred, "prediction")?;
    check_cloud(gt, "ground truth")?;
    uni.validate()?;
    if let Some(m) = mesh {
        m.check("mesh")?;
    }
    let t_gt = Normalization::unit_sphere(gt)?;
    let (pn, gn) = (t_gt.applied(pred), t_gt.applied(gt));

    let t0 = Instant::now();
    let (pi, gi) = rayon::join(|| KnnIndex::new(&pn), || KnnIndex::new(&gn));
    let nn = BidirectionalNn::from_indices(&pn, &pi, &gn, &gi);
    let (cd, hd) = (nn.chamfer(), nn.hausdorff());
    tracing::debug!(
        seconds = t0.elapsed().as_secs_f64(),
        cd,
        hd,
        "chamfer + hausdorff"
    );

    let t0 = Instant::now();
    let u = uniformity::uniformity_indexed(&pn, &pi, &gn, &gi, uni);
    tracing::debug!(
        seconds = t0.elapsed().as_secs_f64(),
        uni = u.uni,
        skipped = u.skipped,
        "uniformity"
    );

    let p2m = match mesh {
        Some(m) => {
            let t0 = Instant::now();
            let t_mesh = m.unit_sphere()?;
            let v = p2m_parts(&t_mesh.applied(pred), &m.transformed(&t_mesh))?.total();
            tracing::debug!(seconds = t0.elapsed().as_secs_f64(), p2m = v, "p2m");
            Some(v)
        }
        None => None,
    };
    Ok(EvalReport {
        cd,
        p2m,
        uni: u.uni,
        hausdorff: hd,
        n_pred: pred.len(),
        n_gt: gt.len(),
        uni_skipped: u.skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use crate::geometry::primitives::{icosphere, torus};
    use crate::geometry::sampling::poisson_disk;
    use crate::noise::{NoiseKind, add_noise};

    #[test]
    fn evaluate_uses_the_reference_frames() {
        // A torus sampled, noised, then everything scaled by 7 and shifted: the metrics must
        // equal those of the already-normalised inputs.
        let mesh = torus(1.0, 0.35, 60, 30);
        let t = mesh.unit_sphere().unwrap();
        let mesh_n = mesh.transformed(&t);
        let gt = poisson_disk(&mesh_n, 4000, 1).unwrap();
        let mut pred = gt.clone();
        add_noise(&mut pred, NoiseKind::Gaussian, 0.01, 2);
        let cfg = UniformityConfig::default();
        let base = evaluate(&pred, &gt, Some(&mesh_n), &cfg).unwrap();
        let warp = |p: &Point3| [7.0 * p[0] + 3.0, 7.0 * p[1] - 2.0, 7.0 * p[2] + 10.0];
        let (pw, gw): (Vec<Point3>, Vec<Point3>) = (
            pred.iter().map(warp).collect(),
            gt.iter().map(warp).collect(),
        );
        let mw = TriMesh::new(
            mesh_n.vertices.iter().map(warp).collect(),
            mesh_n.faces.clone(),
        )
        .unwrap();
        let w = evaluate(&pw, &gw, Some(&mw), &cfg).unwrap();
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
        assert!(rel(w.cd, base.cd) < 1e-3, "{} {}", w.cd, base.cd);
        assert!(rel(w.p2m.unwrap(), base.p2m.unwrap()) < 1e-3);
        assert!(rel(w.hausdorff, base.hausdorff) < 1e-3);
        assert!(rel(w.uni, base.uni) < 1e-2, "{} {}", w.uni, base.uni);
        // The values agree with the frame-level functions on normalised inputs.
        let tg = Normalization::unit_sphere(&gt).unwrap();
        let (pn, gn) = (tg.applied(&pred), tg.applied(&gt));
        assert!(rel(base.cd, chamfer(&pn, &gn).unwrap()) < 1e-12);
        assert!(rel(base.hausdorff, hausdorff(&pn, &gn).unwrap()) < 1e-12);
        assert!(rel(base.uni, uniformity(&pn, &gn, &cfg).unwrap().uni) < 1e-12);
        assert!(rel(base.p2m.unwrap(), p2m(&pred, &mesh_n).unwrap()) < 1e-3);
        // 1 % Gaussian noise: E‖n‖² = 3·0.01², so the points→mesh half is ≈ 1e-4 or a little
        // less (noise along the surface does not count), and CD is of the same order.
        assert!(
            base.p2m.unwrap() > 2e-5 && base.p2m.unwrap() < 3e-4,
            "{base:?}"
        );
        assert!(base.cd > 5e-5 && base.cd < 1e-3, "{base:?}");
        assert_eq!((base.n_pred, base.n_gt), (4000, 4000));
    }

    #[test]
    fn evaluate_rejects_bad_inputs_with_named_errors() {
        let gt = poisson_disk(&icosphere(1.0, 2), 500, 1).unwrap();
        let cfg = UniformityConfig::default();
        let e = evaluate(&[], &gt, None, &cfg).unwrap_err();
        assert!(matches!(e, Error::Empty { .. }) && e.to_string().contains("prediction"));
        let e = evaluate(&gt, &[], None, &cfg).unwrap_err();
        assert!(e.to_string().contains("ground truth"));
        let mut bad = gt.clone();
        bad[7][2] = f32::NAN;
        let e = evaluate(&bad, &gt, None, &cfg).unwrap_err();
        assert!(matches!(e, Error::NonFinite { index: 7, .. }), "{e}");
        assert!(evaluate(&gt, &bad, None, &cfg).is_err());
        let empty_mesh = TriMesh::default();
        let e = evaluate(&gt, &gt, Some(&empty_mesh), &cfg).unwrap_err();
        assert!(e.to_string().contains("mesh"), "{e}");
        let cfg_bad = UniformityConfig {
            ps: vec![],
            ..Default::default()
        };
        assert!(evaluate(&gt, &gt, None, &cfg_bad).is_err());
        // 500 points are too sparse for the uniformity balls: every ball is skipped, so Uni
        // is undefined (NaN) rather than a perfect 0.
        let r = evaluate(&gt, &gt, None, &cfg).unwrap();
        assert_eq!((r.cd, r.hausdorff, r.p2m), (0.0, 0.0, None));
        assert!(r.uni.is_nan() && r.uni_skipped == 25 * 4, "{r:?}");
        // A perfect prediction at the papers' density (10K points).
        let gt = poisson_disk(&icosphere(1.0, 3), 10_000, 1).unwrap();
        let r = evaluate(&gt, &gt, None, &cfg).unwrap();
        assert_eq!(
            (r.cd, r.hausdorff, r.uni, r.uni_skipped),
            (0.0, 0.0, 0.0, 0)
        );
    }
}
