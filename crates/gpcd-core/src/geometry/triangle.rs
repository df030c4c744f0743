//! Exact point–triangle distance and ray–triangle intersection.
//!
//! The closest point is found by Voronoi-region classification of the query against the
//! closed triangle (vertex, edge or face region; Ericson, *Real-Time Collision Detection*
//! §5.1.5), computed in f64. Degenerate triangles (collinear or coincident corners) fall out
//! of the same case analysis as segments or points, so no area threshold is needed.

use crate::geometry::Point3;

#[inline]
fn to64(p: Point3) -> [f64; 3] {
    [p[0] as f64, p[1] as f64, p[2] as f64]
}
#[inline]
fn s(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn d(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
fn axpy(a: [f64; 3], t: f64, v: [f64; 3]) -> [f64; 3] {
    [a[0] + t * v[0], a[1] + t * v[1], a[2] + t * v[2]]
}

/// The closest point of the closed triangle `(a, b, c)` to `p`, and its squared distance.
pub fn closest_point_on_triangle(p: Point3, a: Point3, b: Point3, c: Point3) -> (Point3, f64) {
    let (p, a, b, c) = (to64(p), to64(a), to64(b), to64(c));
    let q = closest64(p, a, b, c);
    let e = s(p, q);
    ([q[0] as f32, q[1] as f32, q[2] as f32], d(e, e))
}

/// Squared distance from `p` to the closed triangle `(a, b, c)`.
#[inline]
pub fn point_triangle_dist2(p: Point3, a: Point3, b: Point3, c: Point3) -> f64 {
    closest_point_on_triangle(p, a, b, c).1
}

fn closest_on_segment(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    let ab = s(b, a);
    let l2 = d(ab, ab);
    if l2 <= 0.0 {
        return a;
    }
    let t = (d(s(p, a), ab) / l2).clamp(0.0, 1.0);
    axpy(a, t, ab)
}

/// Closest point of the best of the three edges (for degenerate triangles).
fn closest_on_edges(p: [f64; 3], a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> [f64; 3] {
    let cands = [
        closest_on_segment(p, a, b),
        closest_on_segment(p, b, c),
        closest_on_segment(p, a, c),
    ];
    let dd = |x: &[f64; 3]| d(s(p, *x), s(p, *x));
    cands
        .into_iter()
        .min_by(|x, y| dd(x).total_cmp(&dd(y)))
        .unwrap_or(a)
}

fn closest64(p: [f64; 3], a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> [f64; 3] {
    let ab = s(b, a);
    let ac = s(c, a);
    let ap = s(p, a);
    let d1 = d(ab, ap);
    let d2 = d(ac, ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a; // vertex region A
    }
    let bp = s(p, b);
    let d3 = d(ab, bp);
    let d4 = d(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b; // vertex region B
    }
    // Each edge-region denominator is that edge's squared length; zero means two corners
    // coincide, and the triangle is handled as its edges.
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        if d1 - d3 <= 0.0 {
            return closest_on_edges(p, a, b, c);
        }
        let v = d1 / (d1 - d3);
        return axpy(a, v, ab); // edge AB
    }
    let cp = s(p, c);
    let d5 = d(ab, cp);
    let d6 = d(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c; // vertex region C
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        if d2 - d6 <= 0.0 {
            return closest_on_edges(p, a, b, c);
        }
        let w = d2 / (d2 - d6);
        return axpy(a, w, ac); // edge AC
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        if (d4 - d3) + (d5 - d6) <= 0.0 {
            return closest_on_edges(p, a, b, c);
        }
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return axpy(b, w, s(c, b)); // edge BC
    }
    let denom = va + vb + vc;
    if denom.abs() <= f64::MIN_POSITIVE || !denom.is_finite() {
        // Degenerate triangle that slipped through the region tests: take the best edge.
        return closest_on_edges(p, a, b, c);
    }
    let v = vb / denom;
    let w = vc / denom;
    [
        a[0] + ab[0] * v + ac[0] * w,
        a[1] + ab[1] * v + ac[1] * w,
        a[2] + ab[2] * v + ac[2] * w,
    ]
}

/// Tolerance on the barycentric inside test of [`ray_triangle`]: triangles are grown by this
/// fraction of their size so that a ray through a shared edge or vertex is not lost between
/// two neighbours to f32 rounding (a hit on an edge may then be reported by both; callers
/// keep the nearest).
pub const RAY_EDGE_EPS: f32 = 1e-6;

/// Möller–Trumbore ray–triangle intersection. Returns `(t, u, v)` with the hit at
/// `origin + t·dir` and barycentrics `(1 − u − v, u, v)`, for `t` in `(t_min, t_max)`.
/// Both faces count (no back-face culling). Edges are inclusive up to [`RAY_EDGE_EPS`].
#[inline]
pub fn ray_triangle(
    origin: Point3,
    dir: Point3,
    a: Point3,
    b: Point3,
    c: Point3,
    t_min: f32,
    t_max: f32,
) -> Option<(f32, f32, f32)> {
    use crate::geometry::{cross, dot, sub};
    let e1 = sub(b, a);
    let e2 = sub(c, a);
    let pv = cross(dir, e2);
    let det = dot(e1, pv);
    if det.abs() < 1e-12 {
        return None;
    }
    let inv = 1.0 / det;
    let tv = sub(origin, a);
    let u = dot(tv, pv) * inv;
    if !(-RAY_EDGE_EPS..=1.0 + RAY_EDGE_EPS).contains(&u) {
        return None;
    }
    let qv = cross(tv, e1);
    let v = dot(dir, qv) * inv;
    if v < -RAY_EDGE_EPS || u + v > 1.0 + RAY_EDGE_EPS {
        return None;
    }
    let t = dot(e2, qv) * inv;
    (t > t_min && t < t_max).then_some((t, u, v))
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: Point3 = [0.0, 0.0, 0.0];
    const B: Point3 = [1.0, 0.0, 0.0];
    const C: Point3 = [0.0, 1.0, 0.0];

    fn close(x: f64, y: f64) -> bool {
        (x - y).abs() < 1e-9
    }

    #[test]
    fn face_region_is_height_squared() {
        assert!(close(
            point_triangle_dist2([0.25, 0.25, 0.5], A, B, C),
            0.25
        ));
        assert!(close(point_triangle_dist2([0.1, 0.1, -2.0], A, B, C), 4.0));
        // A point in the plane, inside: distance 0.
        assert!(close(point_triangle_dist2([0.2, 0.3, 0.0], A, B, C), 0.0));
    }

    #[test]
    fn edge_regions() {
        // Below edge AB (y < 0), above the plane: dist² = y² + z².
        assert!(close(point_triangle_dist2([0.5, -1.0, 1.0], A, B, C), 2.0));
        // Beyond hypotenuse BC: nearest point (0.5, 0.5, 0) from (1, 1, 0): 0.5.
        assert!(close(point_triangle_dist2([1.0, 1.0, 0.0], A, B, C), 0.5));
        // Left of AC.
        assert!(close(point_triangle_dist2([-3.0, 0.5, 0.0], A, B, C), 9.0));
    }

    #[test]
    fn vertex_regions() {
        assert!(close(point_triangle_dist2([-1.0, -1.0, 0.0], A, B, C), 2.0));
        assert!(close(point_triangle_dist2([2.0, -1.0, 1.0], A, B, C), 3.0));
        assert!(close(point_triangle_dist2([-1.0, 3.0, 0.0], A, B, C), 5.0));
    }

    #[test]
    fn degenerate_triangles_are_segments_or_points() {
        // Collinear corners: a segment from (0,0,0) to (2,0,0).
        let d = point_triangle_dist2([1.0, 1.0, 0.0], A, [2.0, 0.0, 0.0], B);
        assert!(close(d, 1.0));
        // All three equal: a point.
        assert!(close(point_triangle_dist2([0.0, 0.0, 3.0], A, A, A), 9.0));
        // Two corners equal, in every position: the segment A–B (used to give NaN).
        for p in [
            [0.5f32, 1.0, 0.0],
            [2.0, 1.0, 0.0],
            [-1.0, 0.0, 2.0],
            [0.3, 0.0, 0.0],
        ] {
            let seg = closest_on_segment(to64(p), to64(A), to64(B));
            let e = s(to64(p), seg);
            let want = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
            for (a, b, c) in [
                (A, A, B),
                (A, B, A),
                (B, A, A),
                (A, B, B),
                (B, B, A),
                (B, A, B),
            ] {
                let got = point_triangle_dist2(p, a, b, c);
                assert!(
                    close(got, want),
                    "{p:?} on {a:?} {b:?} {c:?}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn ray_hits_and_misses() {
        let hit = ray_triangle([0.2, 0.2, 1.0], [0.0, 0.0, -1.0], A, B, C, 0.0, 10.0).unwrap();
        assert!((hit.0 - 1.0).abs() < 1e-6);
        assert!(ray_triangle([0.8, 0.8, 1.0], [0.0, 0.0, -1.0], A, B, C, 0.0, 10.0).is_none());
        assert!(ray_triangle([0.2, 0.2, 1.0], [0.0, 0.0, 1.0], A, B, C, 0.0, 10.0).is_none());
    }
}
