//! Jet smoothing after Cazals & Pouget, "Estimating differential quantities using polynomial
//! fitting of osculating jets" (SGP 2003), as used for point-set smoothing (CGAL's
//! `jet_smooth_point_set`).
//!
//! Per point `p`: take its `k` nearest neighbours (and itself), build a local frame by PCA
//! (origin at the neighbourhood centroid, height axis along the least-spread direction), fit
//! the height `h(u, v)` by least squares with a bivariate polynomial of degree 1 or 2 (the
//! "jet"), and move `p` onto the jet: `(u_p, v_p, h(u_p, v_p))`. Tangential coordinates are
//! kept, so the filter removes noise along the normal only. If the fit is degenerate (too few
//! or collinear neighbours) the degree drops, down to projecting onto the PCA plane.

use crate::MethodSpec;
use crate::classical::local::{
    Moments, model_length, par_fill, solve_spd, spec_at_least, spec_length,
};
use crate::{Denoiser, Patch, PatchReport, StepControl, TileSpec};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::knn_self;

/// Jet smoothing parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Jet {
    /// Neighbours per point (self excluded) in the fit. Default 24.
    pub k: usize,
    /// Polynomial degree of the fitted height function: 1 (plane) or 2 (quadric). Default 2.
    pub degree: u8,
    /// Neighbours farther than this from the point (cloud units) are left out of the fit;
    /// `None` keeps all `k`.
    pub max_radius: Option<f64>,
    /// Passes (each refits on the smoothed points of the previous one). Default 1.
    pub iterations: u32,
}

impl Default for Jet {
    fn default() -> Self {
        Jet {
            k: 24,
            degree: 2,
            max_radius: None,
            iterations: 1,
        }
    }
}

/// Monomials of degree ≤ 2 in (u, v): 1, u, v, u², uv, v².
const MAX_TERMS: usize = 6;

#[inline]
fn basis(u: f64, v: f64) -> [f64; MAX_TERMS] {
    [1.0, u, v, u * u, u * v, v * v]
}

impl Jet {
    /// Projects `p` onto the jet fitted to the points `pts[row[..]]` (whose squared
    /// distances to `p` are `d2`; those above `r2max` are left out). `p` need not be one of
    /// them. Returns `p` unchanged when no frame can be fitted.
    pub fn project_onto_fit(
        &self,
        p: Point3,
        pts: &[Point3],
        row: &[u32],
        d2: &[f32],
        r2max: f64,
    ) -> Point3 {
        let keep = |dd: f32| (dd as f64) <= r2max;
        let mut mom = Moments::new(p);
        let mut count = 0usize;
        for (&j, &dd) in row.iter().zip(d2) {
            if keep(dd) {
                mom.add(pts[j as usize], 1.0);
                count += 1;
            }
        }
        let Some(frame) = mom.frame() else {
            return p;
        };
        // Scale tangential coordinates to ~unit size for a well-conditioned system.
        let mut rho = 0.0f64;
        for (&j, &dd) in row.iter().zip(d2) {
            if keep(dd) {
                let l = frame.to_local(pts[j as usize]);
                rho = rho.max((l[0] * l[0] + l[1] * l[1]).sqrt());
            }
        }
        let lp = frame.to_local(p);
        if rho.is_nan() || rho <= 0.0 {
            return frame.to_world([lp[0], lp[1], 0.0]);
        }
        let inv = 1.0 / rho;
        let mut ata = [[0.0f64; MAX_TERMS]; MAX_TERMS];
        let mut atb = [0.0f64; MAX_TERMS];
        for (&j, &dd) in row.iter().zip(d2) {
            if !keep(dd) {
                continue;
            }
            let l = frame.to_local(pts[j as usize]);
            let phi = basis(l[0] * inv, l[1] * inv);
            for r in 0..MAX_TERMS {
                atb[r] += phi[r] * l[2];
                for c in 0..MAX_TERMS {
                    ata[r][c] += phi[r] * phi[c];
                }
            }
        }
        let phi_p = basis(lp[0] * inv, lp[1] * inv);
        let terms_for = |deg: u8| if deg >= 2 { 6 } else { 3 };
        // Outside the neighbourhood's tangential extent a polynomial extrapolates wildly:
        // only the plane is trusted there (never the case when `p` is one of the points).
        let inside = (lp[0] * lp[0] + lp[1] * lp[1]).sqrt() <= rho;
        let mut deg = if inside { self.degree.min(2) } else { 0 };
        loop {
            let m = terms_for(deg);
            if deg == 0 || count < m {
                if deg == 0 {
                    return frame.to_world([lp[0], lp[1], 0.0]);
                }
                deg -= 1;
                continue;
            }
            if let Some(c) = solve_spd(&ata, &atb, m) {
                let h: f64 = (0..m).map(|t| c[t] * phi_p[t]).sum();
                // A height beyond the neighbourhood's size is a failed fit, not a surface.
                if h.is_finite() && h.abs() <= rho {
                    return frame.to_world([lp[0], lp[1], h]);
                }
            }
            deg -= 1;
        }
    }
}

impl Jet {
    /// Parameters from `key=value` pairs: `k`, `degree` (1 or 2), `max_radius` (cloud
    /// units), `iterations`.
    pub fn from_spec(spec: &MethodSpec) -> Result<Self> {
        spec.check_keys(&["k", "degree", "max_radius", "iterations"])?;
        let d = Jet::default();
        let degree: u8 = spec_at_least(spec, "degree", d.degree, 1)?;
        if degree > 2 {
            return Err(Error::invalid(
                "jet.degree",
                format!("must be 1 or 2, got {degree}"),
            ));
        }
        Ok(Jet {
            k: spec_at_least(spec, "k", d.k, 5)?,
            degree,
            max_radius: spec_length(spec, "max_radius")?,
            iterations: spec.param("iterations", d.iterations)?,
        })
    }
}

impl Denoiser for Jet {
    fn name(&self) -> &str {
        "jet"
    }

    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            min_points: self.k + 1,
            ..TileSpec::default()
        }
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let n = patch.points.len();
        let k = self.k.min(n.saturating_sub(1));
        let planned = control.planned(self.iterations);
        let _span = tracing::debug_span!("jet", points = n, k, degree = self.degree).entered();
        let mut done = 0;
        if k == 0 {
            return Ok(PatchReport {
                steps_done: 0,
                steps_planned: self.iterations,
            });
        }
        let r = model_length(self.max_radius, patch.units_per_model_unit, f64::INFINITY);
        let r2max = r * r;
        let mut next: Vec<Point3> = Vec::with_capacity(n);
        while done < planned && control.may_start(done) {
            let pts: &[Point3] = patch.points;
            let nb = knn_self(pts, k + 1, true);
            par_fill(&mut next, n, [0.0; 3], |i| {
                self.project_onto_fit(pts[i], pts, nb.row(i), nb.row_dist2(i), r2max)
            });
            patch.points.copy_from_slice(&next);
            done += 1;
        }
        Ok(PatchReport {
            steps_done: done,
            steps_planned: self.iterations,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    #[test]
    fn cholesky_solves_a_known_system() {
        let mut a = [[0.0; MAX_TERMS]; MAX_TERMS];
        let mut r = Rng::new(5);
        // A = MᵀM + I is SPD.
        let m: Vec<[f64; MAX_TERMS]> = (0..10)
            .map(|_| [0; MAX_TERMS].map(|_| r.normal()))
            .collect();
        for row in &m {
            for i in 0..MAX_TERMS {
                for j in 0..MAX_TERMS {
                    a[i][j] += row[i] * row[j];
                }
            }
        }
        for i in 0..MAX_TERMS {
            a[i][i] += 1.0;
        }
        let x_true = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        let mut b = [0.0; MAX_TERMS];
        for i in 0..MAX_TERMS {
            b[i] = (0..MAX_TERMS).map(|j| a[i][j] * x_true[j]).sum();
        }
        let x = solve_spd(&a, &b, MAX_TERMS).unwrap();
        for i in 0..MAX_TERMS {
            assert!((x[i] - x_true[i]).abs() < 1e-9);
        }
        // A singular matrix is refused.
        let z = [[0.0; MAX_TERMS]; MAX_TERMS];
        assert!(solve_spd(&z, &b, 3).is_none());
    }

    fn run_jet(jet: Jet, pts: &[Point3]) -> Vec<Point3> {
        let mut moved = pts.to_vec();
        let mut flags = vec![false; pts.len()];
        let mut patch = Patch::new(&mut moved, pts.len(), &mut flags);
        jet.denoise_patch(&mut patch, &StepControl::UNLIMITED)
            .unwrap();
        moved
    }

    fn rms_move(a: &[Point3], b: &[Point3]) -> f64 {
        let s: f64 = a
            .iter()
            .zip(b)
            .map(|(p, q)| gpcd_core::geometry::dist2(*p, *q) as f64)
            .sum();
        (s / a.len() as f64).sqrt()
    }

    #[test]
    fn jets_reproduce_planes_exactly_and_quadrics_far_better_than_planes() {
        let mut r = Rng::new(6);
        let uv: Vec<(f64, f64)> = (0..400)
            .map(|_| (r.range(-1.0, 1.0), r.range(-1.0, 1.0)))
            .collect();
        // A tilted plane (noise-free) is a fixed point of both degrees.
        let plane: Vec<Point3> = uv
            .iter()
            .map(|&(x, y)| [x as f32, y as f32, (0.4 * x - 0.7 * y + 2.0) as f32])
            .collect();
        for degree in [1, 2] {
            let out = run_jet(
                Jet {
                    degree,
                    ..Jet::default()
                },
                &plane,
            );
            assert!(rms_move(&plane, &out) < 1e-5, "degree {degree}");
        }
        // Points on a quadric: the degree-2 jet barely moves them (the height function
        // in the tilted PCA frame is only approximately quadratic), the plane fit flattens.
        let f = |x: f64, y: f64| 0.3 * x * x - 0.2 * x * y + 0.1 * y * y;
        let quad: Vec<Point3> = uv
            .iter()
            .map(|&(x, y)| [x as f32, y as f32, f(x, y) as f32])
            .collect();
        let e2 = rms_move(&quad, &run_jet(Jet::default(), &quad));
        let e1 = rms_move(
            &quad,
            &run_jet(
                Jet {
                    degree: 1,
                    ..Jet::default()
                },
                &quad,
            ),
        );
        assert!(e2 < 0.05 * e1, "degree 2 {e2} vs degree 1 {e1}");
        assert!(e2 < 1e-4, "{e2}");
    }

    #[test]
    fn projection_from_outside_the_neighbourhood_falls_back_to_the_plane() {
        let mut r = Rng::new(7);
        let pts: Vec<Point3> = (0..30)
            .map(|_| {
                let (x, y) = (r.range(-0.1, 0.1), r.range(-0.1, 0.1));
                [x as f32, y as f32, (3.0 * x * x + 2.0 * y * y) as f32]
            })
            .collect();
        let row: Vec<u32> = (0..30).collect();
        let far = [5.0f32, 5.0, 0.0];
        let d2: Vec<f32> = pts
            .iter()
            .map(|p| gpcd_core::geometry::dist2(*p, far))
            .collect();
        let q = Jet::default().project_onto_fit(far, &pts, &row, &d2, f64::INFINITY);
        // The quadric would put it at z ≈ 125; the plane keeps it near z ≈ 0.
        assert!(q.iter().all(|c| c.is_finite()) && q[2].abs() < 1.0, "{q:?}");
        // Inside the extent the quadric is used: a point above the surface lands on it.
        let inside = [0.05f32, 0.0, 0.5];
        let d2: Vec<f32> = pts
            .iter()
            .map(|p| gpcd_core::geometry::dist2(*p, inside))
            .collect();
        let q = Jet::default().project_onto_fit(inside, &pts, &row, &d2, f64::INFINITY);
        assert!(
            (q[2] - 3.0 * q[0] * q[0] - 2.0 * q[1] * q[1]).abs() < 1e-3,
            "{q:?}"
        );
    }
}
