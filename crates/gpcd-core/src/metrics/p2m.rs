//! Point-to-mesh distance with the exact point–triangle distance, both directions.
//!
//! Points → mesh: closest-point queries on a [`Bvh`]. Mesh → points: for every triangle, the
//! exact distance to its nearest point, found soundly through a k-d tree over the points: with
//! g the centroid and R the largest corner distance from g, every point within distance U of
//! the triangle lies within U + R of g. U starts as the exact distance of the points nearest to
//! g and to the corners; candidates are visited by distance from g and the scan stops once
//! ‖q − g‖ − R can no longer beat the best distance. The result equals brute force.
//!
//! Cost of the mesh → points half: per face, the points within U + R of its centroid. On
//! real predictions that is a few dozen (50K points × 20K faces ≈ 0.1 s); it degrades towards
//! faces × points only when many points sit almost equidistant from many faces, e.g. a
//! prediction collapsed into a tiny blob far from the surface (measured: 2 000 such points ×
//! 20 480 faces take ≈ 10 s).

use crate::error::Result;
use crate::geometry::triangle::point_triangle_dist2;
use crate::geometry::{Bvh, KnnIndex, Point3, TriMesh};
use crate::metrics::{check_cloud, mean_f64};
use rayon::prelude::*;

/// Relative slack on the candidate radius, covering f32 rounding in the k-d tree distances.
const RADIUS_SLACK: f64 = 1e-5;

/// The two halves of P2M (both means of squared distances).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct P2mParts {
    /// Mean over points of the squared distance to the nearest triangle.
    pub point_to_mesh: f64,
    /// Mean over triangles of the squared distance to the nearest point.
    pub mesh_to_point: f64,
}

impl P2mParts {
    /// P2M = both halves summed.
    pub fn total(&self) -> f64 {
        self.point_to_mesh + self.mesh_to_point
    }
}

/// Exact squared distance from every point to the mesh in `bvh`, in parallel (∞ for an empty
/// tree). Same frame as the mesh.
pub fn point_to_mesh_dist2(points: &[Point3], bvh: &Bvh) -> Vec<f64> {
    points
        .par_iter()
        .map(|&p| bvh.closest(p).map_or(f64::INFINITY, |h| h.dist2))
        .collect()
}

/// Exact squared distance from every face of `mesh` to its nearest point of `points`
/// (`index` must be built over `points`), in parallel. ∞ for every face when there are no
/// points. Same frame for both.
pub fn mesh_to_point_dist2(mesh: &TriMesh, points: &[Point3], index: &KnnIndex) -> Vec<f64> {
    (0..mesh.faces.len())
        .into_par_iter()
        .map(|f| triangle_nearest_point_dist2(mesh.triangle(f), points, index))
        .collect()
}

fn triangle_nearest_point_dist2(t: [Point3; 3], points: &[Point3], index: &KnnIndex) -> f64 {
    let [a, b, c] = t;
    let g64: [f64; 3] = std::array::from_fn(|k| (a[k] as f64 + b[k] as f64 + c[k] as f64) / 3.0);
    let g = g64.map(|v| v as f32);
    let r = t
        .iter()
        .map(|v| {
            let d: f64 = (0..3).map(|k| (v[k] as f64 - g64[k]).powi(2)).sum();
            d.sqrt()
        })
        .fold(0.0f64, f64::max);
    // Upper bound from the points nearest to the centroid and to each corner.
    let mut best = f64::INFINITY;
    for q in [g, a, b, c] {
        if let Some((i, _)) = index.nearest(&q) {
            best = best.min(point_triangle_dist2(points[i as usize], a, b, c));
        }
    }
    if !best.is_finite() || best == 0.0 {
        return best;
    }
    let radius = (best.sqrt() + r) * (1.0 + RADIUS_SLACK) + f32::EPSILON as f64 * r;
    // Ascending by distance from g: stop once ‖q − g‖ − R ≥ √best.
    for (i, d2) in index.within(&g, (radius * radius) as f32) {
        let lower = (d2 as f64).sqrt() * (1.0 - RADIUS_SLACK) - r;
        if lower > 0.0 && lower * lower >= best {
            break;
        }
        best = best.min(point_triangle_dist2(points[i as usize], a, b, c));
    }
    best
}

/// Both halves of P2M for `pred` against `mesh`, in their common frame (no normalisation).
pub fn p2m_parts(pred: &[Point3], mesh: &TriMesh) -> Result<P2mParts> {
    let _span = tracing::debug_span!("p2m", n = pred.len(), faces = mesh.faces.len()).entered();
    check_cloud(pred, "prediction")?;
    mesh.check("mesh")?;
    let (bvh, index) = rayon::join(|| Bvh::new(mesh), || KnnIndex::new(pred));
    let (p2, m2) = rayon::join(
        || point_to_mesh_dist2(pred, &bvh),
        || mesh_to_point_dist2(mesh, pred, &index),
    );
    Ok(P2mParts {
        point_to_mesh: mean_f64(p2.into_iter()),
        mesh_to_point: mean_f64(m2.into_iter()),
    })
}

/// Point-to-mesh: mean over points of the squared distance to the nearest triangle, plus the
/// mean over triangles of the squared distance to the nearest point.
///
/// Exact point–triangle distances (interior, edge and vertex regions; degenerate triangles
/// act as segments or points), every face counted. Points and mesh in the same frame; see
/// [`crate::metrics::evaluate`] for the papers' normalisation. Fails for an empty cloud, a
/// mesh without faces, invalid face indices or non-finite coordinates.
pub fn p2m(pred: &[Point3], mesh: &TriMesh) -> Result<f64> {
    p2m_parts(pred, mesh).map(|p| p.total())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use crate::geometry::primitives::{icosphere, plane};
    use crate::util::Rng;

    fn brute(pred: &[Point3], mesh: &TriMesh) -> (f64, f64) {
        let tris: Vec<[Point3; 3]> = (0..mesh.faces.len()).map(|f| mesh.triangle(f)).collect();
        let d = |p: Point3, t: &[Point3; 3]| point_triangle_dist2(p, t[0], t[1], t[2]);
        let pm: f64 = pred
            .par_iter()
            .map(|&p| tris.iter().map(|t| d(p, t)).fold(f64::INFINITY, f64::min))
            .sum::<f64>()
            / pred.len() as f64;
        let mp: f64 = tris
            .par_iter()
            .map(|t| pred.iter().map(|&p| d(p, t)).fold(f64::INFINITY, f64::min))
            .sum::<f64>()
            / tris.len() as f64;
        (pm, mp)
    }

    const A: Point3 = [0.0, 0.0, 0.0];
    const B: Point3 = [1.0, 0.0, 0.0];
    const C: Point3 = [0.0, 1.0, 0.0];

    fn one_triangle() -> TriMesh {
        TriMesh::new(vec![A, B, C], vec![[0, 1, 2]]).unwrap()
    }

    #[test]
    fn single_triangle_face_edge_and_vertex_regions() {
        let mesh = one_triangle();
        // (point, squared distance to the triangle), worked out by hand.
        let cases: [(Point3, f64); 6] = [
            ([0.25, 0.25, 0.5], 0.25), // face region: height²
            ([0.5, -1.0, 1.0], 2.0),   // edge AB: y² + z²
            ([1.0, 1.0, 0.0], 0.5),    // edge BC: to (0.5, 0.5, 0)
            ([-3.0, 0.5, 0.0], 9.0),   // edge CA
            ([2.0, -1.0, 1.0], 3.0),   // vertex B
            ([-1.0, 3.0, 0.0], 5.0),   // vertex C
        ];
        for (p, d) in cases {
            let parts = p2m_parts(&[p], &mesh).unwrap();
            assert!((parts.point_to_mesh - d).abs() < 1e-12, "{p:?}");
            // One point: the triangle's nearest point is that point.
            assert!((parts.mesh_to_point - d).abs() < 1e-12, "{p:?}");
        }
        // All six together: mean of the six, plus the minimum (0.25).
        let pts: Vec<Point3> = cases.iter().map(|c| c.0).collect();
        let mean = cases.iter().map(|c| c.1).sum::<f64>() / 6.0;
        assert!((p2m(&pts, &mesh).unwrap() - (mean + 0.25)).abs() < 1e-12);
    }

    #[test]
    fn points_above_a_plane() {
        // A 2×2 plane of 8 triangles and a 5×5 grid of points at height h over its interior:
        // points → mesh is h² for every point.
        let mesh = plane(2.0, 2);
        let h = 0.1f32;
        let mut pts: Vec<Point3> = Vec::new();
        for i in 0..5 {
            for j in 0..5 {
                pts.push([-0.8 + 0.4 * i as f32, -0.8 + 0.4 * j as f32, h]);
            }
        }
        let parts = p2m_parts(&pts, &mesh).unwrap();
        assert!((parts.point_to_mesh - (h as f64).powi(2)).abs() < 1e-9);
        // Every triangle has a grid point vertically above its interior, so mesh → points
        // is h² for each face too.
        assert!((parts.mesh_to_point - (h as f64).powi(2)).abs() < 1e-9);
        // Lift one point far up: points → mesh grows by (3² − h²)/25, faces unchanged.
        pts[12][2] = 3.0;
        let parts2 = p2m_parts(&pts, &mesh).unwrap();
        let expect = (h as f64).powi(2) + (9.0 - (h as f64).powi(2)) / 25.0;
        assert!((parts2.point_to_mesh - expect).abs() < 1e-6);
        let (bp, bm) = brute(&pts, &mesh);
        assert!((parts2.point_to_mesh - bp).abs() < 1e-12);
        assert!((parts2.mesh_to_point - bm).abs() < 1e-12);
    }

    fn random_soup(nf: usize, scale: f64, seed: u64) -> TriMesh {
        let mut r = Rng::new(seed);
        let mut v = Vec::new();
        let mut f = Vec::new();
        for i in 0..nf {
            let c = [r.range(-1.0, 1.0), r.range(-1.0, 1.0), r.range(-1.0, 1.0)];
            for _ in 0..3 {
                v.push(std::array::from_fn(|k| {
                    (c[k] + r.range(-scale, scale)) as f32
                }));
            }
            f.push([3 * i as u32, 3 * i as u32 + 1, 3 * i as u32 + 2]);
        }
        TriMesh::new(v, f).unwrap()
    }

    #[test]
    fn equals_brute_force_on_random_meshes() {
        let mut r = Rng::new(8);
        // Small and large triangles, dense and sparse points, near and far.
        for (nf, scale, np, spread, seed) in [
            (500, 0.05, 2000, 1.0, 1),
            (300, 0.8, 500, 1.0, 2),
            (2000, 0.02, 300, 3.0, 3),
            (50, 1.5, 3000, 0.3, 4),
        ] {
            let mesh = random_soup(nf, scale, seed);
            let pts: Vec<Point3> = (0..np)
                .map(|_| std::array::from_fn(|_| r.range(-spread, spread) as f32))
                .collect();
            let parts = p2m_parts(&pts, &mesh).unwrap();
            let (bp, bm) = brute(&pts, &mesh);
            assert!(
                (parts.point_to_mesh - bp).abs() <= 1e-12 * bp.max(1.0),
                "{nf}"
            );
            assert!(
                (parts.mesh_to_point - bm).abs() <= 1e-12 * bm.max(1.0),
                "{nf}"
            );
        }
        // A noisy surface sample against its own mesh, and degenerate faces mixed in.
        let mut mesh = icosphere(1.0, 3);
        mesh.faces.push([0, 0, 1]);
        mesh.faces.push([2, 2, 2]);
        let (mut pts, _) = crate::geometry::sampling::sample_area_weighted(&mesh, 3000, 5).unwrap();
        crate::noise::add_noise(&mut pts, crate::noise::NoiseKind::Gaussian, 0.02, 6);
        let parts = p2m_parts(&pts, &mesh).unwrap();
        let (bp, bm) = brute(&pts, &mesh);
        assert!((parts.point_to_mesh - bp).abs() <= 1e-12);
        assert!((parts.mesh_to_point - bm).abs() <= 1e-12);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let mesh = one_triangle();
        assert!(matches!(p2m(&[], &mesh), Err(Error::Empty { .. })));
        assert!(matches!(
            p2m(&[[0.0; 3]], &TriMesh::default()),
            Err(Error::Empty { .. })
        ));
        assert!(matches!(
            p2m(&[[f32::NAN, 0.0, 0.0]], &mesh),
            Err(Error::NonFinite { .. })
        ));
        let bad = TriMesh {
            vertices: vec![A, B],
            faces: vec![[0, 1, 2]],
        };
        assert!(matches!(p2m(&[[0.0; 3]], &bad), Err(Error::Mismatch(_))));
        let nan = TriMesh {
            vertices: vec![A, B, [0.0, f32::INFINITY, 0.0]],
            faces: vec![[0, 1, 2]],
        };
        assert!(matches!(
            p2m(&[[0.0; 3]], &nan),
            Err(Error::NonFinite { .. })
        ));
    }
}
