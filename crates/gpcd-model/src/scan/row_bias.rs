//! Per-laser range bias: one constant range offset per range-image row (a Velodyne-class
//! sensor's per-laser calibration error), estimated frame-wide and solved for all rows at
//! once.
//!
//! A sample of points (about [`JOINT_FITS_PER_ROW`] per row) each gets one equation: the range
//! at which its beam meets the plane of its other-row neighbours (±[`FIT_HALF_ROWS`] rows),
//! minus its own range,
//!
//! `e_i ≈ Σ_ρ w_iρ · b_ρ − b_row(i) + c`,
//!
//! where `b_ρ` is row ρ's offset, `w_iρ` how much the fitted plane's range on beam `i` moves
//! when every neighbour of row ρ moves by one metre along its own beam (the fit's hat weight
//! times the neighbour's beam component off the fitted plane: linear, so known exactly from
//! the fit; on the ground at grazing incidence it is far from the plain interpolation
//! weight), and `c` a residual common to every equation (a plane through the rows above and
//! below cuts inside convex surfaces). Shifting each row by its own median residual (a
//! Jacobi sweep, as this calibration did before) corrects only what differs from row to row;
//! offsets that vary smoothly across rows barely show in any one residual. Here all rows'
//! offsets and `c` are solved together, by robust (Huber, then Tukey's biweight)
//! iteratively reweighted least squares with a weak zero-mean prior per row
//! ([`PRIOR_BIAS_M`]); the prior fixes what one frame cannot observe (a common
//! offset of all rows on walls, smooth patterns across rows) at zero, and rows without data
//! stay at zero.
//!
//! Other-row neighbours enter a fit when they agree with their own row's median range (the
//! surface most of that row's window sees) rather than with the point's range: on the ground
//! at low elevation adjacent rings differ in range by 13–67 % (VLP-16's 2° rings) with no
//! depth edge between them. The plane is refitted over its inliers; the equation is kept when
//! the point lies within `bias_cross_fraction` of its range of that plane, and, with three
//! rows or more in the fit, when the fit's RMS residual is at most [`MAX_RMS_OVER_MEDIAN`]
//! times the round's median (surfaces that are not planar over the rows, such as cars and
//! trees, give systematic residuals).

use super::features::{
    Beams, ImageView, MAX_NEIGHBOURS, NeighbourhoodConfig, Neighbourhoods, NoiseProfile,
    beam_coords, sampled, transverse_axes,
};
use gpcd_core::geometry::range_image::EMPTY;
use rayon::prelude::*;

/// Rows a fit reaches above and below the point.
pub const FIT_HALF_ROWS: usize = 2;

/// Prior scale of a row's offset, metres: the zero-mean prior of the joint solve (a ridge
/// of `1 / PRIOR_BIAS_M²` per row in the normal equations, whose equations are weighted by
/// 1 / (their σ × the robust scale)²). Chosen on validation frames (seeds 2001, 2003):
/// 1 cm and 5 cm each cost one sensor 10–40 % (VLP-16 at σ 3 cm wants less, HDL-64E more);
/// a scale taken from the frame's residuals did as well on those frames but cannot see
/// offsets that vary smoothly across rows.
pub const PRIOR_BIAS_M: f64 = 0.02;

/// Equations whose plane fit (over ≥ 3 rows) has an RMS residual above this many times the
/// round's median are dropped.
pub const MAX_RMS_OVER_MEDIAN: f32 = 2.0;

/// Largest row reach an equation stores (`FIT_HALF_ROWS` ≤ this).
const MAX_HALF_ROWS: usize = 3;

/// Fits a row needs before its own equations are used (fewer: it is solved for only through
/// its neighbours' equations, or left at 0).
const MIN_FITS: usize = 32;

/// IRLS iterations of the joint solve: Huber first, then Tukey's biweight.
/// (4 + 4 gave the same validation errors to within 0.3 %.)
const HUBER_ITERS: usize = 2;
const TUKEY_ITERS: usize = 2;

/// Fits per range-image row and round (at most 40 × this in all): half the old estimate's
/// [`super::features::BIAS_FITS_PER_ROW`], since each fit here reaches twice the rows and costs about
/// three times as much; 300 gave 4 % / 1 % lower VLP-16 / HDL-64E and 2 % higher HDL-32E
/// range errors on validation frames (σ 3 cm) at ~30 ms more CPU per HDL-64E frame.
pub const JOINT_FITS_PER_ROW: usize = 150;

/// One point's equation: `e ≈ Σ_d w[d] · b[row + d − MAX_HALF_ROWS] + c` (`w[MAX_HALF_ROWS]`
/// = −1, the point's own row), with range noise `sigma` (metres).
#[derive(Clone, Copy, Debug)]
struct Equation {
    row: u32,
    e: f32,
    sigma: f32,
    /// RMS residual of the plane fit (NaN with fewer than 3 rows in it).
    rms: f32,
    w: [f32; 2 * MAX_HALF_ROWS + 1],
}

/// One other-row neighbour of a fit: beam-frame (x, y, depth) as [`beam_coords`], its Δrow
/// and its range.
type CrossPoint = (f32, f32, f32, i8, f32);

/// Per-laser range bias calibration: `rounds` times, one equation per sampled point (about
/// [`JOINT_FITS_PER_ROW`] per row, 40 × that at most), the joint robust solve of all rows'
/// offsets (see the module docs), and every row's ranges shifted by minus its offset (each
/// round solves for what the previous rounds left). The total shift of a row stays within
/// ±`max_shift` metres; rows with fewer than 32 fits (such as the first and last, which have
/// no row on one side) get no equations of their own but are solved for through their
/// neighbours' equations. Returns the shift per row (metres; 0 for rows without data; empty
/// on k-NN neighbourhoods).
pub fn calibrate_row_bias(
    beams: &mut Beams,
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    rounds: usize,
    max_shift: f32,
) -> Vec<f32> {
    calibrate_with(beams, nb, noise, cfg, rounds, max_shift, cross_equation)
}

/// The sampled points' equations (the signature of [`cross_equation`]).
type EquationFn = fn(
    &Beams,
    &Neighbourhoods,
    &NoiseProfile,
    &NeighbourhoodConfig,
    usize,
    &mut Vec<CrossPoint>,
) -> Option<Equation>;

/// [`calibrate_row_bias`] with the equations from `equation`.
fn calibrate_with(
    beams: &mut Beams,
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    rounds: usize,
    max_shift: f32,
    equation: EquationFn,
) -> Vec<f32> {
    let (n_rows, picked) = row_sample(nb, beams.ranges.len(), JOINT_FITS_PER_ROW);
    let mut shift = vec![0f32; n_rows];
    if !nb.grid || n_rows < 2 {
        return shift;
    }
    for _ in 0..rounds {
        // An indexed collect, then the equations in the sample's order.
        let found: Vec<Option<Equation>> = picked
            .par_iter()
            .with_min_len(256)
            .map_init(Vec::new, |pts, &i| {
                equation(beams, nb, noise, cfg, i as usize, pts)
            })
            .collect();
        let mut eqs: Vec<Equation> = found.into_iter().flatten().collect();
        // Fits over surfaces that are not planar across the rows.
        let mut rms: Vec<f32> = eqs
            .iter()
            .map(|e| e.rms)
            .filter(|v| v.is_finite())
            .collect();
        if !rms.is_empty() {
            let m = rms.len() / 2;
            let limit = MAX_RMS_OVER_MEDIAN * *rms.select_nth_unstable_by(m, f32::total_cmp).1;
            eqs.retain(|e| e.rms.is_nan() || e.rms <= limit);
        }
        let Some(bias) = solve_offsets(&eqs, n_rows, PRIOR_BIAS_M) else {
            break;
        };
        let mut delta = vec![0f32; n_rows];
        for (row, b) in bias.iter().enumerate() {
            let new = (shift[row] - *b as f32).clamp(-max_shift, max_shift);
            delta[row] = new - shift[row];
            shift[row] = new;
        }
        beams
            .ranges
            .par_iter_mut()
            .zip(&nb.rows)
            .with_min_len(super::PER_POINT_CHUNK)
            .for_each(|(r, &row)| {
                if let Some(&d) = delta.get(row as usize) {
                    *r += d;
                }
            });
    }
    shift
}

/// The number of rows (1 + the largest row) and the points fitted each round: those with a
/// row, 1 in a stride that leaves about `per_row` per row (40 × `per_row` at most).
fn row_sample(nb: &Neighbourhoods, n_points: usize, per_row: usize) -> (usize, Vec<u32>) {
    let n_rows = nb
        .rows
        .iter()
        .filter(|&&r| r != u32::MAX)
        .map(|&r| r as usize + 1)
        .max()
        .unwrap_or(0);
    let stride = (n_points / (per_row * n_rows).clamp(1, 40 * per_row)).max(1);
    let picked = (0..n_points)
        .filter(|&i| sampled(i, stride) && nb.rows.get(i).is_some_and(|&r| r != u32::MAX))
        .map(|i| i as u32)
        .collect();
    (n_rows, picked)
}

/// One sampled point's fit: its range `r` (metres), row, range noise `sigma` and gates
/// (`tight`: the plane's inliers; `loose`: the equation), beam frame and cell.
struct FitPoint<'a> {
    r: f32,
    row: u32,
    sigma: f32,
    tight: f32,
    loose: f32,
    u: [f32; 3],
    axes: ([f32; 3], [f32; 3]),
    view: ImageView<'a>,
    /// The Δrows the fit reaches (0 among them, not a neighbour row).
    rows: std::ops::RangeInclusive<i32>,
    /// ±columns in the other rows, the point's row and column, the image's columns.
    hc: i32,
    row0: i32,
    col0: i32,
    cols: i32,
}

impl<'a> FitPoint<'a> {
    /// Point `i`'s fit; `None` on k-NN neighbourhoods or without a row.
    fn new(
        beams: &Beams,
        nb: &'a Neighbourhoods,
        noise: &NoiseProfile,
        cfg: &NeighbourhoodConfig,
        i: usize,
    ) -> Option<FitPoint<'a>> {
        let r = beams.ranges[i];
        let row = *nb.rows.get(i)?;
        let sigma = noise.at(r).max(f32::MIN_POSITIVE);
        let tight = (cfg.edge_sigmas * sigma).max(cfg.edge_fraction * r);
        let view = nb.image()?;
        let p = view.pos[i];
        let hr = FIT_HALF_ROWS.min(MAX_HALF_ROWS) as i32;
        let (row0, col0) = (p.row as i32, p.col as i32);
        Some(FitPoint {
            r,
            row,
            sigma,
            tight,
            loose: tight.max(cfg.bias_cross_fraction * r),
            u: beams.dirs[i],
            axes: transverse_axes(beams.dirs[i]),
            rows: (-hr).max(-row0)..=hr.min(view.n_rows as i32 - 1 - row0),
            hc: view.hc.max(1),
            cols: view.cols as i32,
            view,
            row0,
            col0,
        })
    }

    /// Neighbour `j` (`dr` rows away) in this point's beam frame, when its range is within
    /// half to twice the point's (the ground's rings, not the sky behind a pole).
    #[inline(always)]
    fn cross_point(&self, beams: &Beams, j: u32, dr: i32) -> Option<CrossPoint> {
        let rj = beams.ranges[j as usize];
        if !(0.5 * self.r..=2.0 * self.r).contains(&rj) {
            return None;
        }
        let (x, y, s) = beam_coords(self.u, self.axes, beams.dirs[j as usize], rj, self.r);
        Some((x, y, s, dr as i8, rj))
    }
}

/// How far (metres) an other-row neighbour's range may lie from its row's median range `rm`.
#[inline]
fn row_gate(noise: &NoiseProfile, cfg: &NeighbourhoodConfig, rm: f32) -> f32 {
    let sm = noise.at(rm);
    (cfg.edge_sigmas * sm)
        .max(cfg.edge_fraction * rm)
        .max(cfg.bias_cross_fraction * rm)
}

/// The equation of sampled point `i` (see the module docs), or `None` when its other-row
/// neighbours give no plane with rows both above and below, or the point lies off it by more
/// than `bias_cross_fraction` of its range. `pts`: scratch, reused between calls.
fn cross_equation(
    beams: &Beams,
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    i: usize,
    pts: &mut Vec<CrossPoint>,
) -> Option<Equation> {
    pts.clear();
    let fp = FitPoint::new(beams, nb, noise, cfg, i)?;
    let (hc, col0, cols) = (fp.hc, fp.col0, fp.cols);
    // Each other row's neighbours, left to right, and then at once the row's consistency
    // gate: the points of one row are one run of `pts` (rows in ascending Δrow).
    let (lo, hi) = if fp.view.wrap {
        (-hc, hc)
    } else {
        ((-hc).max(-col0), hc.min(cols - 1 - col0))
    };
    // `gathered`: every neighbour taken, before the gates (at most MAX_NEIGHBOURS).
    let (mut kept, mut gathered) = (0, 0);
    for dr in fp.rows.clone() {
        if dr == 0 {
            continue;
        }
        let width = fp.view.cols;
        let cells = &fp.view.cells[(fp.row0 + dr) as usize * width..][..width];
        let start = pts.len();
        for dc in lo..=hi {
            let mut c = col0 + dc;
            if !(0..cols).contains(&c) {
                c = c.rem_euclid(cols);
            }
            let j = cells[c as usize];
            if j == EMPTY || gathered == MAX_NEIGHBOURS {
                continue;
            }
            if let Some(p) = fp.cross_point(beams, j, dr) {
                pts.push(p);
                gathered += 1;
            }
        }
        kept = keep_consistent_run(pts, kept, start, |rm| row_gate(noise, cfg, rm));
    }
    pts.truncate(kept);
    equation_of(pts, &fp)
}

/// Of the run `pts[start..]` (one other row's neighbours), keeps those within `gate(median
/// range)` of the run's median range (the surface most of the row's window sees), moved
/// down to `pts[kept..]` in order; returns the new count of kept points.
fn keep_consistent_run(
    pts: &mut [CrossPoint],
    kept: usize,
    start: usize,
    gate: impl Fn(f32) -> f32,
) -> usize {
    let n = pts.len() - start;
    if n == 0 {
        return kept;
    }
    // The median (the value at sorted position n / 2 by `total_cmp`, as
    // `select_nth_unstable_by` finds it): a full run of 7 (the default ±3 columns) by a
    // sorting network, others by insertion sort (a run holds at most 2 · 8 + 1 values).
    let m = if n == 7 {
        let mut k = [0i32; 7];
        for (k, p) in k.iter_mut().zip(&pts[start..]) {
            *k = total_key(p.4);
        }
        sort7(&mut k);
        from_total_key(k[3])
    } else {
        let mut buf = [0f32; MAX_NEIGHBOURS];
        for (k, p) in pts[start..].iter().enumerate() {
            let v = p.4;
            let mut at = k;
            while at > 0 && buf[at - 1].total_cmp(&v).is_gt() {
                buf[at] = buf[at - 1];
                at -= 1;
            }
            buf[at] = v;
        }
        buf[n / 2]
    };
    let g = gate(m);
    let mut w = kept;
    for k in start..pts.len() {
        if (pts[k].4 - m).abs() <= g {
            pts[w] = pts[k];
            w += 1;
        }
    }
    w
}

/// `v` as an integer that orders as `f32::total_cmp` orders the floats.
#[inline(always)]
fn total_key(v: f32) -> i32 {
    let k = v.to_bits() as i32;
    k ^ ((((k >> 31) as u32) >> 1) as i32)
}

/// The float of a [`total_key`] (the map is its own inverse).
#[inline(always)]
fn from_total_key(k: i32) -> f32 {
    f32::from_bits((k ^ ((((k >> 31) as u32) >> 1) as i32)) as u32)
}

/// Sorts 7 keys by a network of 16 comparators, branch-free (every input sorted: the
/// 0-1 principle, checked in the tests).
#[inline(always)]
fn sort7(k: &mut [i32; 7]) {
    const PAIRS: [(usize, usize); 16] = [
        (0, 6),
        (2, 3),
        (4, 5),
        (0, 2),
        (1, 4),
        (3, 6),
        (0, 1),
        (2, 5),
        (3, 4),
        (1, 2),
        (4, 6),
        (2, 3),
        (4, 5),
        (1, 2),
        (3, 4),
        (5, 6),
    ];
    for (a, b) in PAIRS {
        let (x, y) = (k[a], k[b]);
        k[a] = x.min(y);
        k[b] = x.max(y);
    }
}

/// The equation of point `fp` from its other-row neighbours `pts` (row-consistent, in Δrow
/// order): the two plane fits (the second over the points within `tight` of the first),
/// the rows on both sides, the fit's RMS and the `loose` gate on the intercept (see
/// [`cross_equation`]). Leaves the inliers in `pts`.
fn equation_of(pts: &mut Vec<CrossPoint>, fp: &FitPoint<'_>) -> Option<Equation> {
    let (r, row, sigma, tight, loose) = (fp.r, fp.row, fp.sigma, fp.tight, fp.loose);
    // A least-squares plane, then again over the points within `tight` of it.
    let first = PlaneFit::of(pts.iter().map(|p| (p.0, p.1, p.2)))?;
    pts.retain(|p| first.residual(p.0, p.1, p.2).abs() <= tight as f64);
    let (below, above) = (pts.iter().any(|p| p.3 < 0), pts.iter().any(|p| p.3 > 0));
    if !(below && above) || pts.len() < 4 {
        return None;
    }
    let fit = PlaneFit::of(pts.iter().map(|p| (p.0, p.1, p.2)))?;
    let mut rows_seen = [false; 2 * MAX_HALF_ROWS + 1];
    for p in pts.iter() {
        rows_seen[(p.3 as i32 + MAX_HALF_ROWS as i32) as usize] = true;
    }
    let mut rms = f64::NAN;
    if rows_seen.iter().filter(|&&v| v).count() >= 3 {
        let rss: f64 = pts
            .iter()
            .map(|p| fit.residual(p.0, p.1, p.2).powi(2))
            .sum();
        rms = (rss / pts.len() as f64).sqrt();
    }
    let e = fit.a as f32;
    if !e.is_finite() || e.abs() > loose {
        return None;
    }
    let mut w = [0f32; 2 * MAX_HALF_ROWS + 1];
    w[MAX_HALF_ROWS] = -1.0;
    for &(x, y, s, dr, rj) in pts.iter() {
        // The neighbour's beam direction in the point's beam frame, off the fitted plane.
        let inv = 1.0 / rj.max(f32::MIN_POSITIVE) as f64;
        let along = (s as f64 + r as f64) * inv - fit.b * x as f64 * inv - fit.c * y as f64 * inv;
        w[(dr as i32 + MAX_HALF_ROWS as i32) as usize] += (fit.hat(x, y) * along) as f32;
    }
    Some(Equation {
        row,
        e,
        sigma,
        rms: rms as f32,
        w,
    })
}

/// A least-squares plane `s = a + b·x + c·y` in f64 with what its hat weights need.
struct PlaneFit {
    a: f64,
    b: f64,
    c: f64,
    n: f64,
    mean: [f64; 2],
    /// Inverse of the centred 2 × 2 covariance of (x, y).
    inv_cov: [f64; 3],
}

impl PlaneFit {
    /// The fit over ≥ 3 samples with a non-degenerate transverse spread.
    fn of(samples: impl Iterator<Item = (f32, f32, f32)> + Clone) -> Option<PlaneFit> {
        let (mut n, mut sx, mut sy, mut ss) = (0f64, 0f64, 0f64, 0f64);
        for (x, y, s) in samples.clone() {
            n += 1.0;
            sx += x as f64;
            sy += y as f64;
            ss += s as f64;
        }
        if n < 3.0 {
            return None;
        }
        let (mx, my, ms) = (sx / n, sy / n, ss / n);
        let (mut cxx, mut cxy, mut cyy, mut cxs, mut cys) = (0f64, 0f64, 0f64, 0f64, 0f64);
        for (x, y, s) in samples {
            let (dx, dy, ds) = (x as f64 - mx, y as f64 - my, s as f64 - ms);
            cxx += dx * dx;
            cxy += dx * dy;
            cyy += dy * dy;
            cxs += dx * ds;
            cys += dy * ds;
        }
        let det = cxx * cyy - cxy * cxy;
        if det.is_nan() || det.abs() <= 1e-9 * n * n {
            return None;
        }
        let inv_cov = [cyy / det, -cxy / det, cxx / det];
        let b = inv_cov[0] * cxs + inv_cov[1] * cys;
        let c = inv_cov[1] * cxs + inv_cov[2] * cys;
        Some(PlaneFit {
            a: ms - b * mx - c * my,
            b,
            c,
            n,
            mean: [mx, my],
            inv_cov,
        })
    }

    fn residual(&self, x: f32, y: f32, s: f32) -> f64 {
        s as f64 - self.a - self.b * x as f64 - self.c * y as f64
    }

    /// ∂a/∂s of the sample at (x, y): the intercept is `Σ hat(x_j, y_j) · s_j`.
    fn hat(&self, x: f32, y: f32) -> f64 {
        let (dx, dy) = (x as f64 - self.mean[0], y as f64 - self.mean[1]);
        let [m0, m1] = self.mean;
        let [i00, i01, i11] = self.inv_cov;
        // (mean)ᵀ · C⁻¹ · (sample − mean), C the summed (not averaged) covariance.
        let lever = m0 * (i00 * dx + i01 * dy) + m1 * (i01 * dx + i11 * dy);
        1.0 / self.n - lever
    }
}

/// The rows' offsets (metres) from the equations: robust IRLS (Huber, then Tukey's
/// biweight, on residuals in units of each equation's σ times a robust scale) with a
/// zero-mean prior of scale `prior_m` metres per row, and the common residual `c` solved
/// alongside (no prior). Rows with fewer than [`MIN_FITS`] equations of their own
/// keep only the prior (0) unless their neighbours' equations see them. `None` with fewer
/// than 3 rows of equations.
fn solve_offsets(eqs: &[Equation], n_rows: usize, prior_m: f64) -> Option<Vec<f64>> {
    let mut count = vec![0usize; n_rows];
    for q in eqs {
        count[q.row as usize] += 1;
    }
    let used: Vec<&Equation> = eqs
        .iter()
        .filter(|q| count[q.row as usize] >= MIN_FITS)
        .collect();
    if count.iter().filter(|&&c| c >= MIN_FITS).count() < 3 {
        return None;
    }
    let h = MAX_HALF_ROWS;
    let prior = 1.0 / (prior_m * prior_m);
    let mut c0 = 0f64;
    let mut b = vec![0f64; n_rows];
    let mut z = vec![0f64; used.len()];
    let mut scale = 1.0;
    for it in 0..HUBER_ITERS + TUKEY_ITERS {
        for (zk, q) in z.iter_mut().zip(&used) {
            *zk = (residual(q, &b, h) - c0) / q.sigma as f64;
        }
        if it == 0 || it == HUBER_ITERS {
            // A robust scale of the standardised residuals (1.4826 · median |z|).
            let mut a: Vec<f64> = z.iter().map(|v| v.abs()).collect();
            let m = a.len() / 2;
            let med = *a.select_nth_unstable_by(m, f64::total_cmp).1;
            scale = (1.4826 * med).max(1e-3);
        }
        let mut m = Banded::new(n_rows, 2 * h);
        let mut rhs = vec![0f64; n_rows];
        // The common residual's column (`u`), its diagonal and right-hand side.
        let (mut u, mut m_cc, mut rhs_c) = (vec![0f64; n_rows], 0f64, 0f64);
        for k in 0..n_rows {
            m.add(k, k, prior);
        }
        for (zk, q) in z.iter().zip(&used) {
            let t = zk / scale;
            let rw = if it < HUBER_ITERS {
                let k = 1.5;
                if t.abs() <= k { 1.0 } else { k / t.abs() }
            } else {
                let c = 4.685;
                let v = 1.0 - (t / c).powi(2);
                if v > 0.0 { v * v } else { 0.0 }
            };
            if rw == 0.0 {
                continue;
            }
            let sd = q.sigma as f64 * scale;
            let wt = rw / (sd * sd);
            let row = q.row as usize;
            m_cc += wt;
            rhs_c += wt * q.e as f64;
            for (d1, &w1) in q.w.iter().enumerate() {
                let Some(k1) = (row + d1).checked_sub(h).filter(|&k| k < n_rows) else {
                    continue;
                };
                if w1 == 0.0 {
                    continue;
                }
                rhs[k1] += wt * w1 as f64 * q.e as f64;
                u[k1] += wt * w1 as f64;
                for (d2, &w2) in q.w.iter().enumerate().skip(d1) {
                    let Some(k2) = (row + d2).checked_sub(h).filter(|&k| k < n_rows) else {
                        continue;
                    };
                    if w2 != 0.0 {
                        m.add(k1, k2, wt * w1 as f64 * w2 as f64);
                    }
                }
            }
        }
        let f = m.factor()?;
        let x1 = f.solve_factored(rhs);
        {
            // The common residual c by the bordered system's Schur complement.
            let x2 = f.solve_factored(u.clone());
            let den = m_cc - u.iter().zip(&x2).map(|(a, b)| a * b).sum::<f64>();
            c0 = if den > 1e-12 * m_cc.max(1e-300) {
                (rhs_c - u.iter().zip(&x1).map(|(a, b)| a * b).sum::<f64>()) / den
            } else {
                0.0
            };
            b = x1.iter().zip(&x2).map(|(a, b)| a - c0 * b).collect();
        }
    }
    Some(b)
}

/// `e − Σ w·b` of one equation at offsets `b`.
fn residual(q: &Equation, b: &[f64], h: usize) -> f64 {
    let row = q.row as usize;
    let mut pred = 0.0;
    for (d, &w) in q.w.iter().enumerate() {
        if let Some(&bk) = (row + d).checked_sub(h).and_then(|k| b.get(k)) {
            pred += w as f64 * bk;
        }
    }
    q.e as f64 - pred
}

/// A symmetric positive definite banded matrix (`band` entries right of the diagonal),
/// solved by Cholesky factorisation in place.
struct Banded {
    n: usize,
    band: usize,
    /// `a[k · (band + 1) + d]` = entry (k, k + d).
    a: Vec<f64>,
}

impl Banded {
    fn new(n: usize, band: usize) -> Banded {
        Banded {
            n,
            band,
            a: vec![0.0; n * (band + 1)],
        }
    }

    /// Adds `v` to entries (i, j) and (j, i), `i ≤ j ≤ i + band`.
    fn add(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if i <= j { (i, j) } else { (j, i) };
        debug_assert!(j - i <= self.band);
        self.a[i * (self.band + 1) + (j - i)] += v;
    }

    fn at(&self, i: usize, d: usize) -> f64 {
        self.a[i * (self.band + 1) + d]
    }

    /// Solves `A x = rhs`; `None` when A is not positive definite (numerically).
    #[cfg(test)]
    fn solve(self, rhs: Vec<f64>) -> Option<Vec<f64>> {
        Some(self.factor()?.solve_factored(rhs))
    }

    /// The Cholesky factor `U` (A = Uᵀ U, U upper-banded) in place of A; `None` when A is
    /// not positive definite (numerically).
    fn factor(mut self) -> Option<Banded> {
        let (n, p) = (self.n, self.band);
        // A = Uᵀ U with U upper-banded, stored in place of A.
        for k in 0..n {
            let mut diag = self.at(k, 0);
            for i in k.saturating_sub(p)..k {
                let u = self.at(i, k - i);
                diag -= u * u;
            }
            if diag.is_nan() || diag <= 0.0 {
                return None;
            }
            let dk = diag.sqrt();
            self.a[k * (p + 1)] = dk;
            for d in 1..=p.min(n - 1 - k) {
                let j = k + d;
                let mut v = self.at(k, d);
                for i in j.saturating_sub(p)..k {
                    v -= self.at(i, k - i) * self.at(i, j - i);
                }
                self.a[k * (p + 1) + d] = v / dk;
            }
        }
        Some(self)
    }

    /// With `self` a [`Banded::factor`]: solves `A x = rhs`.
    fn solve_factored(&self, mut rhs: Vec<f64>) -> Vec<f64> {
        let (n, p) = (self.n, self.band);
        // Uᵀ y = rhs, then U x = y.
        for k in 0..n {
            let mut v = rhs[k];
            for i in k.saturating_sub(p)..k {
                v -= self.at(i, k - i) * rhs[i];
            }
            rhs[k] = v / self.at(k, 0);
        }
        for k in (0..n).rev() {
            let mut v = rhs[k];
            for d in 1..=p.min(n - 1 - k) {
                v -= self.at(k, d) * rhs[k + d];
            }
            rhs[k] = v / self.at(k, 0);
        }
        rhs
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scan::features::{BIAS_FITS_PER_ROW, PlaneSums};

    /// The calibration as it was before the joint solve (the reference the tests compare
    /// against): per round, each row shifted by its median residual, minus the mean and
    /// linear trend across rows; other-row neighbours within `bias_cross_fraction` of the
    /// point's range.
    /// (As shipped until this change: about 300 fits per row, 12K at most, per round;
    /// rows with fewer than 32 fits, like the first and last, are left alone; the total
    /// shift of a row is bounded by `max_shift`.)
    fn calibrate_rounds_legacy(
        beams: &mut Beams,
        nb: &Neighbourhoods,
        noise: &NoiseProfile,
        cfg: &NeighbourhoodConfig,
        rounds: usize,
        max_shift: f32,
    ) -> Vec<f32> {
        // About 300 fits per row per round, 12K in all at most; the same sample every round.
        let (n_rows, picked) = row_sample(nb, beams.ranges.len(), BIAS_FITS_PER_ROW);
        let mut shift = vec![0f32; n_rows];
        if !nb.grid || n_rows < 2 {
            return shift;
        }
        const MIN_SAMPLES: usize = 32;
        for _ in 0..rounds {
            let e: Vec<Option<f32>> = picked
                .par_iter()
                .with_min_len(256)
                .map_init(Vec::new, |pts, &i| {
                    let i = i as usize;
                    let r = beams.ranges[i];
                    let sigma = noise.at(r);
                    let tight = (cfg.edge_sigmas * sigma).max(cfg.edge_fraction * r);
                    let loose = tight.max(cfg.bias_cross_fraction * r);
                    robust_cross_fit(beams, nb, i, r, tight, loose, pts).map(|a| a - r)
                })
                .collect();
            let mut by_row: Vec<Vec<f32>> = vec![Vec::new(); n_rows];
            for (&i, v) in picked.iter().zip(&e) {
                if let Some(v) = v {
                    by_row[nb.rows[i as usize] as usize].push(*v);
                }
            }
            let mut med: Vec<Option<f32>> = vec![None; n_rows];
            for (row, v) in by_row.iter_mut().enumerate() {
                if v.len() >= MIN_SAMPLES {
                    let m = v.len() / 2;
                    med[row] = Some(*v.select_nth_unstable_by(m, f32::total_cmp).1);
                }
            }
            // A residual common to all rows, or varying smoothly with the row, is the surface's
            // curvature (a plane fit through the rows above and below cuts inside a convex
            // surface), not a bias: remove the rows' mean and linear trend and keep only what
            // differs from laser to laser.
            let pts: Vec<(f64, f64)> = med
                .iter()
                .enumerate()
                .filter_map(|(r, m)| m.map(|m| (r as f64, m as f64)))
                .collect();
            if pts.len() < 3 {
                break;
            }
            let k = pts.len() as f64;
            let (mx, my) = (
                pts.iter().map(|p| p.0).sum::<f64>() / k,
                pts.iter().map(|p| p.1).sum::<f64>() / k,
            );
            let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
            let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
            let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
            let mut delta = vec![0f32; n_rows];
            for (row, m) in med.iter().enumerate() {
                if let Some(m) = m {
                    let d = (*m as f64 - my - slope * (row as f64 - mx)) as f32;
                    let new = (shift[row] + d).clamp(-max_shift, max_shift);
                    delta[row] = new - shift[row];
                    shift[row] = new;
                }
            }
            for (i, r) in beams.ranges.iter_mut().enumerate() {
                if let Some(&d) = nb.rows.get(i).and_then(|&row| delta.get(row as usize)) {
                    *r += d;
                }
            }
        }
        shift
    }

    /// The range at which beam `i` meets the plane of its other-row neighbours, fitted twice:
    /// over every other-row neighbour within `loose` of `r`, then over those within `tight` of
    /// that plane. `None` unless the inliers include rows both above and below (a one-sided fit
    /// extrapolates; the first and last rows, which only have one side, anchor the otherwise
    /// free offset) and number at least 4. `pts`: scratch, reused between calls.
    fn robust_cross_fit(
        beams: &Beams,
        nb: &Neighbourhoods,
        i: usize,
        r: f32,
        tight: f32,
        loose: f32,
        pts: &mut Vec<(f32, f32, f32, i8)>,
    ) -> Option<f32> {
        let u = beams.dirs[i];
        let axes = transverse_axes(u);
        pts.clear();
        let mut first = PlaneSums::default();
        nb.visit_image(i, false, |j, dr, _| {
            let rj = beams.ranges[j as usize];
            if dr == 0 || (rj - r).abs() > loose || pts.len() == MAX_NEIGHBOURS {
                return;
            }
            let (xt, yt, sd) = beam_coords(u, axes, beams.dirs[j as usize], rj, r);
            first.add(xt, yt, sd);
            pts.push((xt, yt, sd, dr));
        });
        let c = first.coefficients()?;
        let mut second = PlaneSums::default();
        let (mut below, mut above) = (false, false);
        for &(x, y, sd, dr) in pts.iter() {
            let res = sd as f64 - c[0] - c[1] * x as f64 - c[2] * y as f64;
            if res.abs() <= tight as f64 {
                second.add(x, y, sd);
                below |= dr < 0;
                above |= dr > 0;
            }
        }
        if !(below && above) || second.m[0] < 4.0 {
            return None;
        }
        second.solve().map(|(a, _, _)| r + a as f32)
    }

    use gpcd_core::geometry::{GridPos, Point3};
    use gpcd_core::util::Rng;

    /// [`cross_equation`] as first written (the reference the restructured gather is
    /// checked against): every other row's neighbours gathered first, then each row's
    /// median by `select_nth_unstable_by` and its gate per point.
    fn cross_equation_reference(
        beams: &Beams,
        nb: &Neighbourhoods,
        noise: &NoiseProfile,
        cfg: &NeighbourhoodConfig,
        i: usize,
        pts: &mut Vec<CrossPoint>,
    ) -> Option<Equation> {
        pts.clear();
        let fp = FitPoint::new(beams, nb, noise, cfg, i)?;
        for dr in fp.rows.clone().filter(|&dr| dr != 0) {
            let base = (fp.row0 + dr) as usize * fp.view.cols;
            for dc in -fp.hc..=fp.hc {
                let mut c = fp.col0 + dc;
                if fp.view.wrap {
                    c = c.rem_euclid(fp.cols);
                } else if c < 0 || c >= fp.cols {
                    continue;
                }
                let j = fp.view.cells[base + c as usize];
                if j == EMPTY || pts.len() == MAX_NEIGHBOURS {
                    continue;
                }
                pts.extend(fp.cross_point(beams, j, dr));
            }
        }
        let mut med = [f32::NAN; 2 * MAX_HALF_ROWS + 1];
        let mut buf = [0f32; MAX_NEIGHBOURS];
        for (k, m) in med.iter_mut().enumerate() {
            let dr = k as i32 - MAX_HALF_ROWS as i32;
            let mut n = 0;
            for p in pts.iter().filter(|p| p.3 as i32 == dr) {
                buf[n] = p.4;
                n += 1;
            }
            if n > 0 {
                *m = *buf[..n].select_nth_unstable_by(n / 2, f32::total_cmp).1;
            }
        }
        pts.retain(|p| {
            let m = med[(p.3 as i32 + MAX_HALF_ROWS as i32) as usize];
            (p.4 - m).abs() <= row_gate(noise, cfg, m)
        });
        equation_of(pts, &fp)
    }

    /// A VLP-16-like sweep (16 rings from −15° to +15° in 2° steps, 0.2° azimuth steps) of a
    /// planar scene: the ground 1.8 m below the sensor and, unless `ground_only`, the walls of
    /// an 80 m × 60 m box around it; returns beyond 100 m are dropped. Each ring's ranges carry
    /// its offset `bias[row]` (metres) and Gaussian noise `sigma`.
    fn planar_sweep(
        bias: &[f64],
        sigma: f64,
        ground_only: bool,
        seed: u64,
    ) -> (Vec<Point3>, Vec<GridPos>) {
        let mut rng = Rng::new(seed);
        let (mut pts, mut pos) = (Vec::new(), Vec::new());
        let cols = 1800u32;
        for (row, &b) in bias.iter().enumerate() {
            let el = (-15.0 + 2.0 * row as f64).to_radians();
            for col in 0..cols {
                let az = -std::f64::consts::PI
                    + (col as f64 + 0.5) * std::f64::consts::TAU / cols as f64;
                let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                // Nearest hit of the ground z = −1.8 and the walls x = ±40, y = ±30.
                let mut t = f64::INFINITY;
                if d[2] < 0.0 {
                    t = t.min(-1.8 / d[2]);
                }
                if !ground_only {
                    for (k, w) in [(0, 40.0), (1, 30.0)] {
                        if d[k].abs() > 1e-9 {
                            t = t.min(w / d[k].abs());
                        }
                    }
                }
                if t > 100.0 {
                    continue;
                }
                let r = t + b + sigma * rng.normal();
                pts.push([(r * d[0]) as f32, (r * d[1]) as f32, (r * d[2]) as f32]);
                pos.push(GridPos {
                    row: row as u32,
                    col,
                });
            }
        }
        (pts, pos)
    }

    /// The shifts each estimate finds on a sweep with offsets `bias`, and the RMS over
    /// `rows` of (shift + offset) (0: the offset undone).
    fn recovery(
        bias: &[f64],
        ground_only: bool,
        rows: std::ops::Range<usize>,
        estimate: fn(
            &mut Beams,
            &Neighbourhoods,
            &NoiseProfile,
            &NeighbourhoodConfig,
            usize,
            f32,
        ) -> Vec<f32>,
    ) -> (Vec<f32>, f64) {
        let sigma = 0.01;
        let (pts, pos) = planar_sweep(bias, sigma, ground_only, 5);
        let cfg = NeighbourhoodConfig::default();
        let nb = Neighbourhoods::from_grid(&pos, true, &cfg);
        let mut beams = Beams::new(&pts, [0.0; 3]);
        let noise = NoiseProfile::constant(sigma as f32);
        let shift = estimate(&mut beams, &nb, &noise, &cfg, 3, 0.3);
        let n = rows.len() as f64;
        let rms = (rows
            .map(|k| (shift[k] as f64 + bias[k]).powi(2))
            .sum::<f64>()
            / n)
            .sqrt();
        (shift, rms)
    }

    /// `raw` less its least-squares fit by a quadratic in the row index: what one frame can
    /// observe (a common offset, a trend and a quadratic across rows are indistinguishable
    /// from the scene's surfaces being placed, tilted or curved across rows).
    fn detrended(raw: &[f64]) -> Vec<f64> {
        // Gram–Schmidt on 1, k, k² over the rows, then the residual of `raw`.
        let n = raw.len();
        let mut basis: Vec<Vec<f64>> = Vec::new();
        for p in 0..3 {
            let mut v: Vec<f64> = (0..n).map(|k| (k as f64).powi(p)).collect();
            for q in &basis {
                let d: f64 = v.iter().zip(q).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(q).for_each(|(a, b)| *a -= d * b);
            }
            let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
            basis.push(v.into_iter().map(|a| a / norm).collect());
        }
        let mut out = raw.to_vec();
        for q in &basis {
            let d: f64 = out.iter().zip(q).map(|(a, b)| a * b).sum();
            out.iter_mut().zip(q).for_each(|(a, b)| *a -= d * b);
        }
        out
    }

    #[test]
    fn a_smooth_pattern_of_offsets_is_recovered_where_rounds_fell_short() {
        // One and a half periods of a cosine across the 16 rings, ±4 cm: low frequency
        // across rows (3 rounds of the old estimate correct less than half of it).
        let raw: Vec<f64> = (0..16)
            .map(|k| 0.04 * (3.0 * std::f64::consts::PI * k as f64 / 15.0).cos())
            .collect();
        let bias = detrended(&raw);
        let size = (bias.iter().map(|b| b * b).sum::<f64>() / 16.0).sqrt();
        let (shift, joint) = recovery(&bias, false, 0..16, calibrate_row_bias);
        let (_, rounds) = recovery(&bias, false, 0..16, calibrate_rounds_legacy);
        // Measured: 16.9 mm left of 28.3 (joint), 26.1 (rounds).
        assert!(
            joint < 0.7 * size && joint < 0.75 * rounds,
            "joint: RMS left {joint:.4} m of {size:.4} m (rounds {rounds:.4}); shifts {shift:?}"
        );
        assert!(
            rounds > 0.85 * size,
            "rounds: RMS left {rounds:.4} of {size:.4}"
        );
    }

    #[test]
    fn random_offsets_are_recovered_on_ground_and_walls() {
        let mut rng = Rng::new(11);
        let raw: Vec<f64> = (0..16).map(|_| 0.03 * rng.normal()).collect();
        let bias = detrended(&raw);
        let size = (bias.iter().map(|b| b * b).sum::<f64>() / 16.0).sqrt();
        let (shift, joint) = recovery(&bias, false, 0..16, calibrate_row_bias);
        let (_, rounds) = recovery(&bias, false, 0..16, calibrate_rounds_legacy);
        // Measured: 15.0 mm left of 24.3 (joint), 17.8 (rounds).
        assert!(
            joint < 0.7 * size,
            "joint {joint:.4} of {size:.4}; {shift:?}"
        );
        assert!(
            joint < 0.9 * rounds,
            "joint {joint:.4} vs rounds {rounds:.4}"
        );
    }

    #[test]
    fn ground_rings_two_degrees_apart_give_fits() {
        // Only the 7 rings from −15° to −3° reach the ground within 100 m; the rings above
        // see nothing and must stay at 0.
        let mut bias = vec![0.0; 16];
        for (k, b) in [0.03, -0.02, 0.04, -0.03, 0.01, -0.04, 0.02]
            .iter()
            .enumerate()
        {
            bias[k] = *b;
        }
        let ground: Vec<f64> = detrended(&bias[..7]);
        bias[..7].copy_from_slice(&ground);
        let size = (ground.iter().map(|b| b * b).sum::<f64>() / 7.0).sqrt();
        let (shift, joint) = recovery(&bias, true, 0..7, calibrate_row_bias);
        let (old, rounds) = recovery(&bias, true, 0..7, calibrate_rounds_legacy);
        // Measured: 6.8 mm left of 26.6 (joint); the rounds found no fits (26.6).
        assert!(
            joint < 0.35 * size,
            "joint {joint:.4} of {size:.4}; {shift:?}"
        );
        assert!(
            rounds > 0.9 * size,
            "rounds {rounds:.4} of {size:.4}; {old:?}"
        );
        assert!(shift[7..].iter().all(|&s| s == 0.0), "{shift:?}");
    }

    #[test]
    fn the_shift_stays_within_the_bound_and_k_nn_gets_none() {
        let mut bias = vec![0.0; 16];
        bias[5] = 0.15;
        bias[9] = -0.12;
        let (pts, pos) = planar_sweep(&bias, 0.01, false, 3);
        let cfg = NeighbourhoodConfig::default();
        let nb = Neighbourhoods::from_grid(&pos, true, &cfg);
        let mut beams = Beams::new(&pts, [0.0; 3]);
        let before = beams.ranges.clone();
        let noise = NoiseProfile::constant(0.01);
        let bound = 0.05;
        let shift = calibrate_row_bias(&mut beams, &nb, &noise, &cfg, 3, bound);
        assert!(shift.iter().all(|s| s.abs() <= bound), "{shift:?}");
        // Row 5 is pulled in as far as the bound allows.
        assert!(shift[5] < -0.045, "{shift:?}");
        for (i, p) in pos.iter().enumerate() {
            let moved = beams.ranges[i] - before[i];
            assert!((moved - shift[p.row as usize]).abs() < 1e-4, "point {i}");
        }
        let knn = Neighbourhoods::from_knn(&pts[..500], &cfg);
        let mut b = Beams::new(&pts[..500], [0.0; 3]);
        let s = calibrate_row_bias(&mut b, &knn, &noise, &cfg, 3, bound);
        assert!(s.is_empty());
    }

    /// An equation's bits (NaN RMS compared by its bits too).
    fn bits(q: &Option<Equation>) -> Option<(u32, u32, u32, u32, Vec<u32>)> {
        q.map(|q| {
            let w = q.w.iter().map(|v| v.to_bits()).collect();
            (q.row, q.e.to_bits(), q.sigma.to_bits(), q.rms.to_bits(), w)
        })
    }

    #[test]
    fn the_run_by_run_gather_gives_the_reference_equations_and_shifts() {
        let mut rng = Rng::new(17);
        let bias: Vec<f64> = (0..16).map(|_| 0.03 * rng.normal()).collect();
        let (mut pts, mut pos) = planar_sweep(&bias, 0.01, false, 9);
        // Foreground boxes within the runs' half-to-twice range window (so each row's gate
        // picks a side), a few far outliers, and empty cells.
        for (p, g) in pts.iter_mut().zip(&pos) {
            let h = rng.uniform();
            let scale = if (300..340).contains(&g.col) && g.row >= 6 {
                0.7
            } else if (900..905).contains(&g.col) && g.row % 3 != 0 {
                0.85
            } else if h < 0.01 {
                1.0 + 3.0 * rng.uniform() as f32
            } else {
                1.0
            };
            p.iter_mut().for_each(|c| *c *= scale);
        }
        let keep: Vec<bool> = (0..pts.len()).map(|_| rng.uniform() > 0.1).collect();
        let mut k = 0;
        pts.retain(|_| {
            k += 1;
            keep[k - 1]
        });
        let mut k = 0;
        pos.retain(|_| {
            k += 1;
            keep[k - 1]
        });
        let wide = NeighbourhoodConfig {
            half_cols: 8,
            ..NeighbourhoodConfig::default()
        };
        let narrow = NeighbourhoodConfig {
            half_cols: 0,
            wrap: false,
            ..NeighbourhoodConfig::default()
        };
        let mut compared = 0;
        for (wrap, cfg) in [
            (true, NeighbourhoodConfig::default()),
            (false, NeighbourhoodConfig::default()),
            (true, wide),
            (false, narrow),
        ] {
            let nb = Neighbourhoods::from_grid(&pos, wrap, &cfg);
            let beams = Beams::new(&pts, [0.0; 3]);
            let noise = NoiseProfile::estimate(&beams, &nb, &cfg);
            assert!(noise.knots.len() > 1, "{:?}", noise.knots);
            let (mut a, mut b) = (Vec::new(), Vec::new());
            let mut found = 0;
            for i in 0..pts.len() {
                let got = cross_equation(&beams, &nb, &noise, &cfg, i, &mut a);
                let want = cross_equation_reference(&beams, &nb, &noise, &cfg, i, &mut b);
                assert_eq!(bits(&got), bits(&want), "point {i} (wrap {wrap}, {cfg:?})");
                found += got.is_some() as usize;
            }
            assert!(found > pts.len() / 2, "only {found} equations");
            compared += found;
            let (mut b1, mut b2) = (beams.clone(), beams.clone());
            let s1 = calibrate_row_bias(&mut b1, &nb, &noise, &cfg, 2, 0.3);
            let s2 = calibrate_with(&mut b2, &nb, &noise, &cfg, 2, 0.3, cross_equation_reference);
            assert!(s1.iter().any(|&v| v != 0.0), "{s1:?}");
            let same =
                |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same(&s1, &s2), "{s1:?} vs {s2:?}");
            assert!(same(&b1.ranges, &b2.ranges));
        }
        assert!(compared > 0);
    }

    #[test]
    fn the_seven_value_network_sorts_and_keys_order_as_total_cmp() {
        // 0-1 principle: a comparator network that sorts every 0/1 input sorts every input.
        for bits in 0u32..128 {
            let mut k: [i32; 7] = std::array::from_fn(|i| ((bits >> i) & 1) as i32);
            sort7(&mut k);
            assert!(k.windows(2).all(|w| w[0] <= w[1]), "{bits:07b}: {k:?}");
        }
        let vals = [-2.5f32, -0.0, 0.0, 1e-30, 3.0, 7.5, f32::MAX, -f32::MAX];
        for &a in &vals {
            assert_eq!(from_total_key(total_key(a)).to_bits(), a.to_bits());
            for &b in &vals {
                assert_eq!(total_key(a).cmp(&total_key(b)), a.total_cmp(&b), "{a} {b}");
            }
        }
    }

    #[test]
    fn the_banded_solve_equals_a_dense_solve() {
        let n = 9;
        let mut rng = Rng::new(2);
        let mut dense = vec![vec![0.0; n]; n];
        let mut m = Banded::new(n, 2);
        for i in 0..n {
            for j in i..(i + 3).min(n) {
                let v = if i == j {
                    4.0 + rng.uniform()
                } else {
                    rng.uniform() - 0.5
                };
                dense[i][j] = v;
                dense[j][i] = v;
                m.add(i, j, v);
            }
        }
        let x_true: Vec<f64> = (0..n).map(|k| k as f64 - 3.0).collect();
        let rhs: Vec<f64> = (0..n)
            .map(|i| (0..n).map(|j| dense[i][j] * x_true[j]).sum())
            .collect();
        let x = m.solve(rhs).unwrap();
        for k in 0..n {
            assert!((x[k] - x_true[k]).abs() < 1e-9, "{x:?}");
        }
        let mut bad = Banded::new(2, 1);
        bad.add(0, 0, 1.0);
        bad.add(0, 1, 2.0);
        bad.add(1, 1, 1.0);
        assert!(bad.solve(vec![1.0, 1.0]).is_none());
    }
}
