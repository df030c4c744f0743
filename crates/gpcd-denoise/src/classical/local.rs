//! Shared pieces of the classical methods: weighted PCA frames (3×3 symmetric eigen
//! decomposition), spacing estimates, unit conversion of length parameters and the parallel
//! per-point update that writes into a reused buffer.

use crate::MethodSpec;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::Neighbours;
use rayon::prelude::*;

/// Patches with fewer points than this run their per-point loops on one thread (the engine
/// already runs tiles in parallel; splitting small patches further only adds overhead).
pub(crate) const PAR_MIN_LEN: usize = 512;

/// Eigen decomposition of a symmetric 3×3 matrix by cyclic Jacobi rotations (f64).
///
/// Returns the eigenvalues in ascending order and the matching unit eigenvectors
/// (`vectors[i]` belongs to `values[i]`), forming a right-handed orthonormal basis.
pub fn sym3_eigen(m: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let mut a = m;
    // Columns of v are the eigenvectors.
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let scale = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| a[i][j].abs())
        .fold(0.0f64, f64::max);
    if scale > 0.0 {
        for _sweep in 0..32 {
            let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
            if off <= 1e-15 * scale {
                break;
            }
            for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
                if a[p][q].abs() <= 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                // A ← Jᵀ A J with J the rotation in the (p, q) plane.
                for k in 0..3 {
                    let akp = a[k][p];
                    let akq = a[k][q];
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..3 {
                    let apk = a[p][k];
                    let aqk = a[q][k];
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for k in 0..3 {
                    let vkp = v[k][p];
                    let vkq = v[k][q];
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| a[i][i].total_cmp(&a[j][j]));
    let values = [
        a[order[0]][order[0]],
        a[order[1]][order[1]],
        a[order[2]][order[2]],
    ];
    let col = |c: usize| [v[0][c], v[1][c], v[2][c]];
    let e0 = col(order[0]);
    let e1 = col(order[1]);
    // Right-handed: the largest-eigenvalue axis is e0 × e1 (up to the sign Jacobi gave it).
    let e2 = cross64(e0, e1);
    (values, [e0, e1, e2])
}

/// Eigenvalues of a symmetric 3×3 matrix and its least eigenvalue's unit eigenvector,
/// in closed form where that is well conditioned (about three times as fast as
/// [`sym3_eigen`]; the per-point fits need only the normal and the spreads).
///
/// Returns the eigenvalues ascending and a right-handed orthonormal basis whose first
/// vector is the least eigenvalue's eigenvector; the other two span its orthogonal plane
/// in **no particular orientation** (they are not the other eigenvectors). The values come
/// from the trigonometric solution of the characteristic cubic, the vector from the
/// largest cross product of two rows of `m − λ₀ I`. Where the two least eigenvalues lie
/// within [`LEAST_GAP`] of the spread (a line-like neighbourhood, whose normal is
/// ill-conditioned), or the matrix is isotropic or not finite, it returns [`sym3_eigen`]'s
/// decomposition instead.
pub fn sym3_least(m: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    sym3_least_closed(m).unwrap_or_else(|| sym3_eigen(m))
}

/// The relative gap `(λ₁ − λ₀) / (λ₂ − λ₀)` under which [`sym3_least`] falls back to
/// Jacobi: the closed-form eigenvector's error grows as (rounding × spread) / gap, about
/// 1e-13 here.
pub const LEAST_GAP: f64 = 1e-3;

fn sym3_least_closed(m: [[f64; 3]; 3]) -> Option<([f64; 3], [[f64; 3]; 3])> {
    let off = m[0][1] * m[0][1] + m[0][2] * m[0][2] + m[1][2] * m[1][2];
    let q = (m[0][0] + m[1][1] + m[2][2]) / 3.0;
    let d = [m[0][0] - q, m[1][1] - q, m[2][2] - q];
    let p2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 2.0 * off;
    if !(p2.is_finite() && p2 > 0.0) {
        return None;
    }
    let p = (p2 / 6.0).sqrt();
    // B = (m − q I) / p; its eigenvalues are 2 cos(φ + 2πj/3) with cos(3φ) = det(B) / 2.
    let inv = 1.0 / p;
    let b = [
        [d[0] * inv, m[0][1] * inv, m[0][2] * inv],
        [m[0][1] * inv, d[1] * inv, m[1][2] * inv],
        [m[0][2] * inv, m[1][2] * inv, d[2] * inv],
    ];
    let det = b[0][0] * (b[1][1] * b[2][2] - b[1][2] * b[2][1])
        - b[0][1] * (b[1][0] * b[2][2] - b[1][2] * b[2][0])
        + b[0][2] * (b[1][0] * b[2][1] - b[1][1] * b[2][0]);
    let phi = (0.5 * det).clamp(-1.0, 1.0).acos() / 3.0;
    let largest = q + 2.0 * p * phi.cos();
    let least = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let middle = 3.0 * q - largest - least;
    let spread = largest - least;
    // Also false for NaN.
    let separated = middle - least > LEAST_GAP * spread;
    if !separated {
        return None;
    }
    let rows = [
        [m[0][0] - least, m[0][1], m[0][2]],
        [m[1][0], m[1][1] - least, m[1][2]],
        [m[2][0], m[2][1], m[2][2] - least],
    ];
    let crosses = [
        cross64(rows[0], rows[1]),
        cross64(rows[0], rows[2]),
        cross64(rows[1], rows[2]),
    ];
    let (mut best, mut best_len2) = (crosses[0], dot64(crosses[0], crosses[0]));
    for c in &crosses[1..] {
        let len2 = dot64(*c, *c);
        if len2 > best_len2 {
            (best, best_len2) = (*c, len2);
        }
    }
    if !(best_len2.is_finite() && best_len2 > 0.0) {
        return None;
    }
    let n = best.map(|x| x / best_len2.sqrt());
    // A unit tangent: n crossed with the axis it is least aligned with.
    let axis = if n[0].abs() <= n[1].abs() && n[0].abs() <= n[2].abs() {
        [1.0, 0.0, 0.0]
    } else if n[1].abs() <= n[2].abs() {
        [0.0, 1.0, 0.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    let t = cross64(n, axis);
    let u = t.map(|x| x / dot64(t, t).sqrt());
    let v = cross64(n, u);
    Some(([least, middle, largest], [n, u, v]))
}

#[inline]
pub(crate) fn cross64(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
pub(crate) fn dot64(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn diff64(a: Point3, b: Point3) -> [f64; 3] {
    [
        a[0] as f64 - b[0] as f64,
        a[1] as f64 - b[1] as f64,
        a[2] as f64 - b[2] as f64,
    ]
}

/// Weighted first and second moments of a neighbourhood, accumulated in f64 relative to a
/// reference point (the query) so that far-from-origin coordinates do not cancel.
#[derive(Clone, Copy, Debug)]
pub struct Moments {
    reference: Point3,
    w: f64,
    s: [f64; 3],
    ss: [[f64; 3]; 3],
}

/// Solves the `m × m` leading block (`m ≤ 6`) of `a x = b` for symmetric positive-definite
/// `a` by Cholesky (the jets' normal equations); `None` when it is (numerically) not positive definite.
pub fn solve_spd(a: &[[f64; 6]; 6], b: &[f64; 6], m: usize) -> Option<[f64; 6]> {
    // The jets' sizes as constants, so that each gets its own unrolled copy (the same
    // operations in the same order: the same bits).
    match m {
        6 => cholesky_solve(a, b, 6),
        3 => cholesky_solve(a, b, 3),
        _ => cholesky_solve(a, b, m),
    }
}

#[inline(always)]
fn cholesky_solve(a: &[[f64; 6]; 6], b: &[f64; 6], m: usize) -> Option<[f64; 6]> {
    let mut l = [[0.0f64; 6]; 6];
    let tr: f64 = (0..m).map(|i| a[i][i]).sum();
    let eps = 1e-12 * tr.max(f64::MIN_POSITIVE);
    for i in 0..m {
        for j in 0..=i {
            let mut s = a[i][j];
            for t in 0..j {
                s -= l[i][t] * l[j][t];
            }
            if i == j {
                if s <= eps {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0f64; 6];
    for i in 0..m {
        let mut s = b[i];
        for t in 0..i {
            s -= l[i][t] * y[t];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0f64; 6];
    for i in (0..m).rev() {
        let mut s = y[i];
        for t in i + 1..m {
            s -= l[t][i] * x[t];
        }
        x[i] = s / l[i][i];
    }
    Some(x)
}

/// An orthonormal local frame from PCA: `n` is the direction of least spread (the normal
/// estimate, unoriented), `u`, `v` span the tangent plane; `lambda` are the weighted
/// variances along `n`, `u`, `v` (ascending).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LocalFrame {
    /// Weighted centroid of the neighbourhood, same frame as the input points.
    pub origin: [f64; 3],
    pub u: [f64; 3],
    pub v: [f64; 3],
    pub n: [f64; 3],
    /// Variances along `n`, `u`, `v`.
    pub lambda: [f64; 3],
}

impl Moments {
    /// Empty moments around `reference`.
    pub fn new(reference: Point3) -> Self {
        Moments {
            reference,
            w: 0.0,
            s: [0.0; 3],
            ss: [[0.0; 3]; 3],
        }
    }

    /// Adds `p` with weight `w ≥ 0`.
    #[inline]
    pub fn add(&mut self, p: Point3, w: f64) {
        let d = diff64(p, self.reference);
        self.w += w;
        for a in 0..3 {
            self.s[a] += w * d[a];
            for b in a..3 {
                self.ss[a][b] += w * d[a] * d[b];
            }
        }
    }

    /// The PCA frame, or `None` when no weight was added.
    pub fn frame(&self) -> Option<LocalFrame> {
        self.frame_with(sym3_eigen)
    }

    /// The PCA normal and spreads, or `None` when no weight was added: like
    /// [`Moments::frame`], but `u` and `v` are an orthonormal tangent basis in no particular
    /// orientation (not the spread's axes) and `lambda` the variances along the normal and
    /// the two tangent axes of spread ([`sym3_least`]; about three times as fast). For fits
    /// that do not depend on how the tangent basis turns (a full quadric, a plane).
    pub fn normal_frame(&self) -> Option<LocalFrame> {
        self.frame_with(sym3_least)
    }

    fn frame_with(
        &self,
        eigen: impl Fn([[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]),
    ) -> Option<LocalFrame> {
        if self.w <= 0.0 || !self.w.is_finite() {
            return None;
        }
        let m = [self.s[0] / self.w, self.s[1] / self.w, self.s[2] / self.w];
        let mut c = [[0.0; 3]; 3];
        for a in 0..3 {
            for b in a..3 {
                c[a][b] = self.ss[a][b] / self.w - m[a] * m[b];
                c[b][a] = c[a][b];
            }
        }
        let (lambda, e) = eigen(c);
        Some(LocalFrame {
            origin: [
                self.reference[0] as f64 + m[0],
                self.reference[1] as f64 + m[1],
                self.reference[2] as f64 + m[2],
            ],
            n: e[0],
            u: e[1],
            v: e[2],
            lambda,
        })
    }
}

impl LocalFrame {
    /// Coordinates `(u, v, h)` of `p` in this frame (h along the normal).
    #[inline]
    pub fn to_local(&self, p: Point3) -> [f64; 3] {
        let d = [
            p[0] as f64 - self.origin[0],
            p[1] as f64 - self.origin[1],
            p[2] as f64 - self.origin[2],
        ];
        [dot64(d, self.u), dot64(d, self.v), dot64(d, self.n)]
    }

    /// The point with local coordinates `(u, v, h)`.
    #[inline]
    pub fn to_world(&self, l: [f64; 3]) -> Point3 {
        let mut p = [0.0f32; 3];
        for a in 0..3 {
            p[a] = (self.origin[a] + l[0] * self.u[a] + l[1] * self.v[a] + l[2] * self.n[a]) as f32;
        }
        p
    }
}

/// Median of the distances (not squared) to the first neighbour of each row: the point
/// spacing of a patch, in the patch's frame. 0 for an empty neighbour table.
pub fn median_spacing(nb: &Neighbours) -> f64 {
    median_column(nb, 0)
}

/// Median over rows of the distance (not squared) to neighbour `col` (0-based).
pub fn median_column(nb: &Neighbours, col: usize) -> f64 {
    if nb.k == 0 || nb.rows() == 0 {
        return 0.0;
    }
    let col = col.min(nb.k - 1);
    let mut d: Vec<f32> = (0..nb.rows())
        .map(|i| nb.row_dist2(i)[col])
        .filter(|d| d.is_finite())
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f32::total_cmp);
    (*m as f64).sqrt()
}

/// A length parameter given in the cloud's own units, converted to the patch frame, or
/// `auto` (already in the patch frame) when not given.
#[inline]
pub fn model_length(given: Option<f64>, units_per_model_unit: f64, auto: f64) -> f64 {
    match given {
        Some(v) if units_per_model_unit > 0.0 => v / units_per_model_unit,
        Some(v) => v,
        None => auto,
    }
}

/// `out[i] = f(i)` for `i in 0..n`, in parallel for large `n`, reusing `out`'s allocation.
pub(crate) fn par_fill<T, F>(out: &mut Vec<T>, n: usize, fill: T, f: F)
where
    T: Copy + Send + Sync,
    F: Fn(usize) -> T + Sync + Send,
{
    out.clear();
    out.resize(n, fill);
    out.par_iter_mut()
        .enumerate()
        .with_min_len(PAR_MIN_LEN)
        .for_each(|(i, o)| *o = f(i));
}

/// Optional length parameter `key` of `spec` (cloud units): absent → `None`, otherwise it must
/// be finite and > 0.
pub(crate) fn spec_length(spec: &MethodSpec, key: &str) -> Result<Option<f64>> {
    let v: Option<f64> = spec.param_opt(key)?;
    match v {
        Some(x) if !(x.is_finite() && x > 0.0) => Err(Error::invalid(
            format!("{}.{key}", spec.name),
            format!("must be a positive length in the cloud's units, got {x}"),
        )),
        other => Ok(other),
    }
}

/// Integer parameter `key` with `default`, required to be ≥ `min`.
pub(crate) fn spec_at_least<T>(spec: &MethodSpec, key: &str, default: T, min: T) -> Result<T>
where
    T: std::str::FromStr + PartialOrd + Copy + std::fmt::Display,
{
    let v = spec.param(key, default)?;
    if v < min {
        return Err(Error::invalid(
            format!("{}.{key}", spec.name),
            format!("must be at least {min}, got {v}"),
        ));
    }
    Ok(v)
}

/// Real parameter `key` with `default`, required to lie in `[lo, hi]`.
pub(crate) fn spec_in_range(
    spec: &MethodSpec,
    key: &str,
    default: f64,
    lo: f64,
    hi: f64,
) -> Result<f64> {
    let v: f64 = spec.param(key, default)?;
    if !(v >= lo && v <= hi) {
        return Err(Error::invalid(
            format!("{}.{key}", spec.name),
            format!("must lie in [{lo}, {hi}], got {v}"),
        ));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn matmul_check(m: [[f64; 3]; 3]) {
        let (vals, vecs) = sym3_eigen(m);
        assert!(vals[0] <= vals[1] && vals[1] <= vals[2]);
        for i in 0..3 {
            // M e = λ e
            let e = vecs[i];
            for r in 0..3 {
                let me = m[r][0] * e[0] + m[r][1] * e[1] + m[r][2] * e[2];
                assert!((me - vals[i] * e[r]).abs() < 1e-9, "{m:?} {vals:?}");
            }
            assert!((dot64(e, e) - 1.0).abs() < 1e-12);
            for j in 0..i {
                assert!(dot64(e, vecs[j]).abs() < 1e-12);
            }
        }
        let det = dot64(cross64(vecs[0], vecs[1]), vecs[2]);
        assert!((det - 1.0).abs() < 1e-12);
    }

    #[test]
    fn jacobi_eigen_matches_definition() {
        matmul_check([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]]);
        matmul_check([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]);
        matmul_check([[0.0; 3]; 3]);
        let mut r = Rng::new(1);
        for _ in 0..200 {
            let mut m = [[0.0; 3]; 3];
            for a in 0..3 {
                for b in a..3 {
                    m[a][b] = r.normal();
                    m[b][a] = m[a][b];
                }
            }
            matmul_check(m);
        }
    }

    /// Checks `sym3_least(m)` against `sym3_eigen(m)`: the same eigenvalues and least
    /// eigenvector (to rounding), an orthonormal right-handed basis.
    fn least_matches_jacobi(m: [[f64; 3]; 3]) {
        let (lj, ej) = sym3_eigen(m);
        let (lc, ec) = sym3_least(m);
        let scale = lj[0].abs().max(lj[2].abs()).max(f64::MIN_POSITIVE);
        for i in 0..3 {
            assert!(
                (lj[i] - lc[i]).abs() <= 1e-12 * scale,
                "{m:?}: {lj:?} vs {lc:?}"
            );
        }
        let gap = (lj[1] - lj[0]) / (lj[2] - lj[0]).max(f64::MIN_POSITIVE);
        if gap > 2.0 * LEAST_GAP {
            assert!(
                dot64(ej[0], ec[0]).abs() > 1.0 - 1e-12,
                "{m:?}: {ej:?} vs {ec:?}"
            );
        }
        for i in 0..3 {
            assert!((dot64(ec[i], ec[i]) - 1.0).abs() < 1e-12, "{ec:?}");
            for j in 0..i {
                assert!(dot64(ec[i], ec[j]).abs() < 1e-12, "{ec:?}");
            }
        }
        assert!((dot64(cross64(ec[0], ec[1]), ec[2]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn closed_form_least_eigenvector_matches_jacobi() {
        let mut r = Rng::new(3);
        for trial in 0..2000 {
            // Random rotations of spreads from isotropic to flat and line-like.
            let spread: [f64; 3] = match trial % 4 {
                0 => [r.uniform(), r.uniform(), r.uniform()],
                1 => [1e-3 * r.uniform(), 1.0, r.uniform()],
                2 => [1e-6, 0.5, 1.0],
                _ => [0.01, 0.01 * (1.0 + 1e-4 * r.normal()), 1.0],
            };
            let q = {
                let a = [r.normal(), r.normal(), r.normal()];
                let n = a.map(|x| x / dot64(a, a).sqrt());
                let t = if n[0].abs() < 0.9 {
                    [1.0, 0.0, 0.0]
                } else {
                    [0.0, 1.0, 0.0]
                };
                let c = cross64(n, t);
                let u = c.map(|x| x / dot64(c, c).sqrt());
                [n, u, cross64(n, u)]
            };
            let mut m = [[0.0; 3]; 3];
            for a in 0..3 {
                for b in 0..3 {
                    m[a][b] = (0..3).map(|k| q[k][a] * spread[k] * q[k][b]).sum();
                }
            }
            least_matches_jacobi(m);
        }
        // Exact cases: diagonal, repeated, isotropic, zero; not finite falls back to
        // Jacobi (whatever it makes of it, the same).
        least_matches_jacobi([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]]);
        least_matches_jacobi([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]);
        for m in [
            [[0.0; 3]; 3],
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        ] {
            assert_eq!(sym3_least(m), sym3_eigen(m));
        }
        let mut bad = [[1.0, 0.2, 0.0], [0.2, 2.0, 0.0], [0.0, 0.0, 3.0]];
        bad[2][2] = f64::NAN;
        let (a, b) = (sym3_least(bad), sym3_eigen(bad));
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
    }

    #[test]
    fn pca_of_a_tilted_plane_finds_its_normal() {
        let mut r = Rng::new(2);
        let n = [1.0f64, 2.0, 2.0].map(|x| x / 3.0);
        let u = [2.0f64, -1.0, 0.0].map(|x| x / 5f64.sqrt());
        let v = cross64(n, u);
        let mut m = Moments::new([100.0, 100.0, 100.0]);
        for _ in 0..500 {
            let (a, b) = (r.normal(), r.normal());
            let p = [0, 1, 2].map(|k| (100.0 + a * u[k] + 0.5 * b * v[k]) as f32);
            m.add(p, 1.0);
        }
        let f = m.frame().unwrap();
        assert!(dot64(f.n, n).abs() > 1.0 - 1e-6, "{:?}", f.n);
        assert!(f.lambda[0] < 1e-8);
        // u is the direction of largest spread.
        assert!(dot64(f.v, u).abs() > 0.99);
        let l = f.to_local([101.0, 100.0, 100.0]);
        let back = f.to_world(l);
        assert!((back[0] - 101.0).abs() < 1e-4 && (back[1] - 100.0).abs() < 1e-4);
        assert!(Moments::new([0.0; 3]).frame().is_none());
    }
}
