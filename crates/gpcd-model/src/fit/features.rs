//! Per-point inputs of the surface-fit field: invariant features of the point's
//! neighbourhood at four scales, and the candidate moves the network mixes.
//!
//! For each scale — the `k` nearest current points for each `k` of [`SCALES`] (the point
//! itself included), and the [`K_MAX`] nearest points of a fixed 1-in-[`COARSE_STRIDE`]
//! subsample (the coarse scale: about 8 × the area of the largest) — we fit a PCA frame and a quadric height function `h(u, v)` over the frame's
//! tangent plane (the osculating jet of degree 2, as in `jet` smoothing) and derive:
//!
//! - four **candidate moves** (vectors, the cloud's own units): onto the jet along the
//!   normal, onto the PCA plane along the normal, towards the neighbourhood centroid
//!   within the tangent plane, and along the normal onto the nearer of the two residual
//!   modes (a 1-D 2-means split of the jet residuals: the point's own sheet where two
//!   sheets of a thin part fall into one neighbourhood);
//! - [`PER_SCALE`] **features**, all dimensionless (lengths divided by the scale's RMS
//!   neighbour distance `r_k`), so the field is invariant to rotation, translation and the
//!   cloud's unit: signed jet and plane offsets, the tangential pull, the normal's
//!   eigenvalue share, the tangent anisotropy, the jet's residual (the local noise estimate),
//!   the signed mean curvature, `r_k / r_64`, the normal's agreement with the largest scale,
//!   the residuals' kurtosis (two close sheets read near 1, one noisy sheet near 3) and the
//!   mean residual of the 8 nearest points (which side of the fit the point's own sheet is),
//!   and the two-mode split's separation, variance share, balance and the point's offset to
//!   its nearer mode.
//!
//! Signed quantities are taken along a normal oriented from the point towards the largest
//! scale's jet, so they do not depend on the PCA's arbitrary sign. Two global features
//! say how far the point has already moved from its noisy input (along and across that
//! normal); two more candidates move it back there and to the centroid of its 8 nearest
//! points.
//!
//! Layout: `features` is `n × N_FEATURES` row-major; `candidates` is `n × N_CANDIDATES × 3`.

use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::{Neighbours, knn_among, knn_self_range};
use gpcd_denoise::classical::local::{Moments, solve_spd};
use rayon::prelude::*;
use std::ops::Range;

/// Neighbourhood sizes (points, the point itself included), smallest first.
pub const SCALES: [usize; 3] = [16, 32, 64];
/// Neighbours the k-NN query must return per point (the largest scale).
pub const K_MAX: usize = 64;
/// The coarse scale: the [`K_MAX`] nearest points of a fixed subsample holding one point
/// in `COARSE_STRIDE`, so its neighbourhood covers about `COARSE_STRIDE × K_MAX` points'
/// area. Where the noise is thick against the spacing (dense clouds at high noise) even
/// 64 points span little more than the noise itself and their PCA normal is a guess.
pub const COARSE_STRIDE: u64 = 8;
/// Scales fitted per point: [`SCALES`], then the coarse one.
pub const N_SCALES: usize = SCALES.len() + 1;
/// Index of the scale whose jet orients every normal (the 64-NN one).
const REF_SCALE: usize = SCALES.len() - 1;
/// Features per scale.
pub const PER_SCALE: usize = 15;
/// Features per point.
pub const N_FEATURES: usize = N_SCALES * PER_SCALE + 2;
/// Candidate moves per point.
pub const N_CANDIDATES: usize = N_SCALES * CAND_PER_SCALE + 2;
/// Candidate moves per scale.
pub const CAND_PER_SCALE: usize = 4;
/// Nearest points (the point itself included) of the local-mean candidate and of the
/// near-side feature.
pub const NEAR: usize = 8;
/// Features are clipped to `±FEATURE_CLIP` (a lone outlier's offsets can be huge).
pub const FEATURE_CLIP: f32 = 8.0;

/// Monomials of degree ≤ 2 in (u, v).
#[inline]
fn basis(u: f64, v: f64) -> [f64; 6] {
    [1.0, u, v, u * u, u * v, v * v]
}

/// One scale's fit around a point.
#[derive(Clone, Copy, Debug, Default)]
struct ScaleFit {
    /// RMS distance of the neighbours to the point (cloud units); 0 when degenerate.
    r: f64,
    /// Unit normal (PCA least-spread direction, unoriented).
    n: [f64; 3],
    /// Signed height of the jet above the point along `n` (cloud units).
    jet: f64,
    /// Signed height of the PCA plane above the point along `n`.
    plane: f64,
    /// Centroid pull within the tangent plane (cloud units).
    tangent: [f64; 3],
    /// Eigenvalue share of the normal direction, λ_n / Σλ.
    normal_share: f64,
    /// Anisotropy of the tangent spread, λ_u / λ_v ∈ [0, 1].
    anisotropy: f64,
    /// RMS residual of the jet over the neighbours, cloud units.
    residual: f64,
    /// Mean curvature proxy along `n`: (h_uu + h_vv) · r / 2 (dimensionless).
    curvature: f64,
    /// Kurtosis of the jet residuals, E[e⁴] / E[e²]² (3 for Gaussian noise about one
    /// sheet, near 1 for two parallel sheets).
    kurtosis: f64,
    /// Mean jet residual of the [`NEAR`] nearest points along `n` (cloud units): which side
    /// of the fit the point's immediate neighbourhood lies on.
    near_side: f64,
    /// The best split of the jet residuals into two groups (1-D 2-means): the groups'
    /// mean residuals (lower, upper; cloud units), the between-group share of the
    /// residuals' variance (2/π ≈ 0.64 for one Gaussian sheet, near 1 for two separated
    /// sheets) and the smaller group's share of the points.
    modes: [f64; 2],
    mode_share: f64,
    mode_balance: f64,
}

/// Scratch of [`fit_scale`], one per worker: a neighbourhood's frame coordinates and jet
/// residuals (written before they are read; not zeroed per fit).
struct Scratch {
    local: [[f64; 3]; K_MAX],
    res: [f64; K_MAX],
}

impl Scratch {
    fn new() -> Box<Scratch> {
        Box::new(Scratch {
            local: [[0.0; 3]; K_MAX],
            res: [0.0; K_MAX],
        })
    }
}

fn fit_scale(
    p: Point3,
    pts: &[Point3],
    row: &[u32],
    d2: &[f32],
    scratch: &mut Scratch,
) -> ScaleFit {
    let k = row.len();
    let r = (d2.iter().map(|&d| d as f64).sum::<f64>() / k as f64).sqrt();
    if !(r.is_finite() && r > 0.0) {
        return ScaleFit::default();
    }
    let mut mom = Moments::new(p);
    for &j in row {
        mom.add(pts[j as usize], 1.0);
    }
    let Some(frame) = mom.normal_frame() else {
        return ScaleFit::default();
    };
    let lp = frame.to_local(p);
    let inv = 1.0 / r;
    let mut ata = [[0.0f64; 6]; 6];
    let mut atb = [0.0f64; 6];
    let Scratch { local, res } = scratch;
    for (slot, &j) in local.iter_mut().zip(row) {
        let l = frame.to_local(pts[j as usize]);
        *slot = l;
        let phi = basis(l[0] * inv, l[1] * inv);
        for a in 0..6 {
            atb[a] += phi[a] * l[2];
            for b in a..6 {
                ata[a][b] += phi[a] * phi[b];
            }
        }
    }
    for a in 0..6 {
        for b in 0..a {
            ata[a][b] = ata[b][a];
        }
    }
    let phi_p = basis(lp[0] * inv, lp[1] * inv);
    // The jet, falling back to the plane through the centroid (degree 1, then 0).
    let mut coef = [0.0f64; 6];
    for m in [6usize, 3] {
        if k >= m
            && let Some(c) = solve_spd(&ata, &atb, m)
        {
            let h: f64 = (0..m).map(|t| c[t] * phi_p[t]).sum();
            if h.is_finite() && h.abs() <= 2.0 * r {
                coef = c;
                if m == 3 {
                    coef[3..].iter_mut().for_each(|v| *v = 0.0);
                }
                break;
            }
        }
    }
    let h_jet: f64 = (0..6).map(|t| coef[t] * phi_p[t]).sum();
    let (mut ss, mut s4, mut near) = (0.0, 0.0, 0.0);
    for (j, l) in local[..k].iter().enumerate() {
        let phi = basis(l[0] * inv, l[1] * inv);
        let e = l[2] - (0..6).map(|t| coef[t] * phi[t]).sum::<f64>();
        res[j] = e;
        ss += e * e;
        s4 += e * e * e * e;
        if j < NEAR {
            near += e;
        }
    }
    let m2 = ss / k as f64;
    let (modes, mode_share, mode_balance) = two_modes(&mut res[..k]);
    let tangent = {
        let mut t = [0.0; 3];
        for a in 0..3 {
            t[a] = -(lp[0] * frame.u[a] + lp[1] * frame.v[a]);
        }
        t
    };
    let lsum = (frame.lambda[0] + frame.lambda[1] + frame.lambda[2]).max(f64::MIN_POSITIVE);
    ScaleFit {
        r,
        n: frame.n,
        jet: h_jet - lp[2],
        plane: -lp[2],
        tangent,
        normal_share: frame.lambda[0].max(0.0) / lsum,
        anisotropy: if frame.lambda[2] > 0.0 {
            (frame.lambda[1] / frame.lambda[2]).clamp(0.0, 1.0)
        } else {
            0.0
        },
        residual: m2.sqrt(),
        kurtosis: if m2 > 0.0 {
            s4 / k as f64 / (m2 * m2)
        } else {
            0.0
        },
        near_side: near / NEAR.min(k) as f64,
        // h = c3 (u/r)² + c4 (u/r)(v/r) + c5 (v/r)²: h_uu + h_vv = 2 (c3 + c5) / r².
        curvature: (coef[3] + coef[5]) * inv,
        modes,
        mode_share,
        mode_balance,
    }
}

/// The best 1-D 2-means split of `v` (sorted in place): the two groups' means (ascending),
/// the between-group share of the total sum of squares, and the smaller group's share of
/// the values. All zero for fewer than 2 values; both means the mean for no spread.
fn two_modes(v: &mut [f64]) -> ([f64; 2], f64, f64) {
    let k = v.len();
    if k < 2 {
        return ([0.0; 2], 0.0, 0.0);
    }
    gpcd_core::util::order::sort_f64(v);
    let total: f64 = v.iter().sum();
    let mean = total / k as f64;
    let tss: f64 = v.iter().map(|x| (x - mean) * (x - mean)).sum();
    if tss.is_nan() || tss <= 0.0 {
        return ([mean; 2], 0.0, 0.0);
    }
    let (mut best, mut best_i, mut left) = (-1.0f64, 1usize, 0.0f64);
    for i in 1..k {
        left += v[i - 1];
        let (n1, n2) = (i as f64, (k - i) as f64);
        let d = left / n1 - (total - left) / n2;
        let between = n1 * n2 / k as f64 * d * d;
        if between > best {
            best = between;
            best_i = i;
        }
    }
    let s1: f64 = v[..best_i].iter().sum();
    let m1 = s1 / best_i as f64;
    let m2 = (total - s1) / (k - best_i) as f64;
    (
        [m1, m2],
        (best / tss).clamp(0.0, 1.0),
        best_i.min(k - best_i) as f64 / k as f64,
    )
}

#[inline]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// What a point's coarse block needs from its other scales: the reference scale's normal,
/// oriented from the point towards its jet, and its RMS neighbour distance. [`inputs`] keeps
/// one per row so that [`redraw_coarse_inputs`] can rewrite the coarse block alone.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Reference {
    /// Oriented unit normal of the [`K_MAX`]-NN scale.
    n: [f64; 3],
    /// That scale's RMS neighbour distance (cloud units; 0 when degenerate).
    r: f64,
}

/// `v` as a feature: clipped to `±FEATURE_CLIP`, 0 when not finite.
#[inline]
fn clip(v: f64) -> f32 {
    if v.is_finite() {
        (v as f32).clamp(-FEATURE_CLIP, FEATURE_CLIP)
    } else {
        0.0
    }
}

/// One scale's [`PER_SCALE`] features (`o`) and [`CAND_PER_SCALE`] candidates (`c`, 3 each)
/// from its fit, signed along the reference normal.
fn scale_inputs(f: &ScaleFit, reference: &Reference, o: &mut [f32], c: &mut [f32]) {
    if f.r <= 0.0 {
        o.iter_mut().for_each(|v| *v = 0.0);
        c.iter_mut().for_each(|v| *v = 0.0);
        return;
    }
    let inv = 1.0 / f.r;
    // The point's own residual is −jet: the height of its nearer residual mode above it.
    let e_p = -f.jet;
    let to_mode = if (e_p - f.modes[0]).abs() <= (e_p - f.modes[1]).abs() {
        f.modes[0] - e_p
    } else {
        f.modes[1] - e_p
    };
    let agree = dot(f.n, reference.n);
    let s_or = if agree < 0.0 { -1.0 } else { 1.0 };
    o[0] = clip(f.jet * s_or * inv);
    o[1] = clip(f.plane * s_or * inv);
    o[2] = clip((dot(f.tangent, f.tangent)).sqrt() * inv);
    o[3] = clip(f.normal_share * 3.0);
    o[4] = clip(f.anisotropy);
    o[5] = clip(f.residual * inv * 4.0);
    o[6] = clip(f.curvature * s_or);
    o[7] = clip(if reference.r > 0.0 {
        f.r / reference.r
    } else {
        0.0
    });
    o[8] = clip(agree.abs());
    o[9] = clip(f.kurtosis);
    o[10] = clip(f.near_side * s_or * inv);
    o[11] = clip((f.modes[1] - f.modes[0]) * inv);
    o[12] = clip(f.mode_share);
    o[13] = clip(f.mode_balance * 2.0);
    o[14] = clip(to_mode * s_or * inv);
    for a in 0..3 {
        c[a] = (f.jet * f.n[a]) as f32;
        c[3 + a] = (f.plane * f.n[a]) as f32;
        c[6 + a] = f.tangent[a] as f32;
        c[9 + a] = (to_mode * f.n[a]) as f32;
    }
}

/// The coarse scale's fit around the point of row `r` of `nb`.
fn coarse_fit(p: Point3, nb: &Neighbourhoods, r: usize, scratch: &mut Scratch) -> ScaleFit {
    fit_scale(
        p,
        &nb.coarse_points,
        nb.coarse.row(r),
        nb.coarse.row_dist2(r),
        scratch,
    )
}

/// Scale `s`'s block of a row's features and candidates.
fn scale_block<'a>(
    s: usize,
    feat: &'a mut [f32],
    cand: &'a mut [f32],
) -> (&'a mut [f32], &'a mut [f32]) {
    (
        &mut feat[s * PER_SCALE..(s + 1) * PER_SCALE],
        &mut cand[s * 3 * CAND_PER_SCALE..(s + 1) * 3 * CAND_PER_SCALE],
    )
}

/// Features and candidates of point `i` (its rows of the outputs), whose k-NN rows are row
/// `r` of `nb`; returns the point's [`Reference`].
fn point_inputs(
    (i, r): (usize, usize),
    points: &[Point3],
    noisy: &[Point3],
    nb: &Neighbourhoods,
    feat: &mut [f32],
    cand: &mut [f32],
    scratch: &mut Scratch,
) -> Reference {
    let p = points[i];
    let row = nb.fine.row(r);
    let d2 = nb.fine.row_dist2(r);
    let fits: [ScaleFit; N_SCALES] = std::array::from_fn(|s| match SCALES.get(s) {
        Some(&k) => fit_scale(p, points, &row[..k], &d2[..k], scratch),
        None => coarse_fit(p, nb, r, scratch),
    });
    let big = fits[REF_SCALE];
    // Orient the reference normal from the point towards the largest scale's jet.
    let sign = if big.jet < 0.0 { -1.0 } else { 1.0 };
    let reference = Reference {
        n: [big.n[0] * sign, big.n[1] * sign, big.n[2] * sign],
        r: big.r,
    };
    let n_ref = reference.n;
    for (s, f) in fits.iter().enumerate() {
        let (o, c) = scale_block(s, feat, cand);
        scale_inputs(f, &reference, o, c);
    }
    // How far the point already is from its noisy input, in the smallest scale's r.
    let r0 = fits[0].r;
    let back = [
        (noisy[i][0] - p[0]) as f64,
        (noisy[i][1] - p[1]) as f64,
        (noisy[i][2] - p[2]) as f64,
    ];
    let g = N_SCALES * PER_SCALE;
    if r0 > 0.0 {
        let along = dot(back, n_ref);
        let across = (dot(back, back) - along * along).max(0.0).sqrt();
        feat[g] = clip(along / r0);
        feat[g + 1] = clip(across / r0);
    } else {
        feat[g] = 0.0;
        feat[g + 1] = 0.0;
    }
    let c = N_SCALES * 3 * CAND_PER_SCALE;
    let mut near = [0.0f64; 3];
    let m = NEAR.min(row.len());
    for &j in &row[..m] {
        for a in 0..3 {
            near[a] += (points[j as usize][a] - p[a]) as f64 / m as f64;
        }
    }
    for a in 0..3 {
        cand[c + a] = back[a] as f32;
        cand[c + 3 + a] = near[a] as f32;
    }
    reference
}

/// The k-NN tables the features read: for each point of a range (`first..first + rows`),
/// its [`K_MAX`] nearest points (self first) and its [`K_MAX`] nearest points of the coarse
/// subsample, among all the points.
pub struct Neighbourhoods {
    /// The first point the rows belong to (row `r` is point `first + r`).
    pub first: usize,
    /// `rows × K_MAX`, indices into the points, self first.
    pub fine: Neighbours,
    /// The coarse subsample (every point whose index hashes into one bucket of
    /// [`COARSE_STRIDE`], at least [`COARSE_MIN`] of them; all points when that leaves fewer
    /// than [`K_MAX`]).
    pub coarse_points: Vec<Point3>,
    /// `rows × K_MAX`, indices into `coarse_points`.
    pub coarse: Neighbours,
}

/// Fewest points the coarse subsample keeps (all of a smaller cloud): one in
/// [`COARSE_STRIDE`] of the training clouds' 10,000 to 50,000. In a small cloud one in eight
/// would make the coarse neighbourhood a large part of the whole object (a third of a
/// 1,500-point sphere), unlike anything in training, where it covers about 5 % of a
/// 10,000-point object at most; keeping this many, it covers the same share as there.
pub const COARSE_MIN: usize = 1250;

/// The hash threshold of the coarse subsample of an `n`-point cloud (see [`in_coarse`]):
/// one point in [`COARSE_STRIDE`], at least [`COARSE_MIN`].
fn coarse_threshold(n: usize) -> u64 {
    if n >= COARSE_MIN * COARSE_STRIDE as usize {
        (1u64 << 32) / COARSE_STRIDE
    } else {
        ((1u64 << 32) as f64 * (COARSE_MIN as f64 / n.max(1) as f64).min(1.0)) as u64
    }
}

/// Whether point `i` belongs to the coarse subsample of threshold `threshold`: a fixed hash
/// of the index (SplitMix64's finaliser), so the choice does not follow the input's storage
/// order. A multiplicative (Fibonacci) hash is not enough: on a golden-spiral sphere, whose
/// point `i` sits at `i` × the golden angle, it picks a wedge of the sphere, and the field
/// then pushed the points off it (radial spread ×4 at 6,000 points).
/// `draw` picks another fixed subsample of the same share (draw 0 is the one the field was
/// trained on).
#[inline]
fn in_coarse(i: usize, threshold: u64, draw: u64) -> bool {
    let mut z = (i as u64)
        .wrapping_add(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(draw.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) >> 32 < threshold
}

/// Both k-NN tables of every point of `points` (see [`Neighbourhoods`]).
pub fn neighbourhoods(points: &[Point3]) -> Neighbourhoods {
    neighbourhoods_of(points, 0..points.len())
}

/// Both k-NN tables of the points of `range` among all of `points`: the same rows as those
/// of [`neighbourhoods`] (the coarse subsample is drawn from all the points either way).
pub fn neighbourhoods_of(points: &[Point3], range: std::ops::Range<usize>) -> Neighbourhoods {
    let end = range.end.min(points.len());
    let range = range.start.min(end)..end;
    let fine = knn_self_range(points, range.clone(), K_MAX, true);
    let (coarse_points, coarse) = coarse_of(points, range.clone(), 0);
    Neighbourhoods {
        first: range.start,
        fine,
        coarse_points,
        coarse,
    }
}

impl Neighbourhoods {
    /// Replaces the coarse table by that of subsample `draw` of the same `points` (the fine
    /// table stays): draw 0 is [`neighbourhoods_of`]'s.
    pub fn redraw_coarse(&mut self, points: &[Point3], draw: u64) {
        let range = self.first..self.first + self.fine.rows();
        (self.coarse_points, self.coarse) = coarse_of(points, range, draw);
    }
}

/// The coarse subsample `draw` of `points` and the [`K_MAX`] nearest of its points to each
/// point of `range`.
fn coarse_of(
    points: &[Point3],
    range: std::ops::Range<usize>,
    draw: u64,
) -> (Vec<Point3>, Neighbours) {
    let threshold = coarse_threshold(points.len());
    let mut coarse_points: Vec<Point3> = points
        .iter()
        .enumerate()
        .filter(|&(i, _)| in_coarse(i, threshold, draw))
        .map(|(_, p)| *p)
        .collect();
    if coarse_points.len() < K_MAX {
        coarse_points = points.to_vec();
    }
    let coarse = knn_among(&coarse_points, &points[range], K_MAX);
    (coarse_points, coarse)
}

/// The RMS neighbour distance of the smallest scale per point (the length unit of the
/// field's bound and of its training loss), from a k-NN table with at least
/// `SCALES[0]` neighbours per row.
pub fn unit_lengths(nb: &Neighbours) -> Vec<f32> {
    let k = SCALES[0].min(nb.k);
    (0..nb.rows())
        .map(|i| {
            let d = &nb.row_dist2(i)[..k];
            (d.iter().map(|&v| v as f64).sum::<f64>() / k.max(1) as f64).sqrt() as f32
        })
        .collect()
}

/// Features (`rows × N_FEATURES`) and candidate moves (`rows × N_CANDIDATES × 3`) of the
/// points whose rows `nb` holds (all of `points` for [`neighbourhoods`], a range for
/// [`neighbourhoods_of`]), given the noisy input every point started from (same length as
/// `points`), and each row's [`Reference`] (for [`redraw_coarse_inputs`]). Buffers are
/// resized as needed.
pub fn inputs(
    points: &[Point3],
    noisy: &[Point3],
    nb: &Neighbourhoods,
    features: &mut Vec<f32>,
    candidates: &mut Vec<f32>,
    references: &mut Vec<Reference>,
) {
    let rows = check_rows(points, nb);
    assert_eq!(noisy.len(), points.len(), "one noisy position per point");
    features.resize(rows * N_FEATURES, 0.0);
    candidates.resize(rows * N_CANDIDATES * 3, 0.0);
    references.resize(rows, Reference::default());
    features
        .par_chunks_mut(N_FEATURES)
        .zip(candidates.par_chunks_mut(N_CANDIDATES * 3))
        .zip(references.par_iter_mut())
        .enumerate()
        .with_min_len(256)
        .for_each_init(Scratch::new, |scratch, (r, ((f, c), reference))| {
            *reference = point_inputs((nb.first + r, r), points, noisy, nb, f, c, scratch)
        });
}

/// Rewrites only the coarse block of the features and candidates that [`inputs`] wrote for
/// the same points and fine table, after [`Neighbourhoods::redraw_coarse`]: the other
/// scales and the global inputs do not depend on the coarse subsample, and `references` are
/// those [`inputs`] returned. The result is exactly what [`inputs`] gives with the new table.
pub fn redraw_coarse_inputs(
    points: &[Point3],
    nb: &Neighbourhoods,
    references: &[Reference],
    features: &mut [f32],
    candidates: &mut [f32],
) {
    let rows = check_rows(points, nb);
    assert!(
        references.len() == rows
            && features.len() == rows * N_FEATURES
            && candidates.len() == rows * N_CANDIDATES * 3,
        "the inputs of the same rows"
    );
    features
        .par_chunks_mut(N_FEATURES)
        .zip(candidates.par_chunks_mut(N_CANDIDATES * 3))
        .zip(references.par_iter())
        .enumerate()
        .with_min_len(256)
        .for_each_init(Scratch::new, |scratch, (r, ((f, c), reference))| {
            let fit = coarse_fit(points[nb.first + r], nb, r, scratch);
            let (o, c) = scale_block(N_SCALES - 1, f, c);
            scale_inputs(&fit, reference, o, c);
        });
}

/// Checks that `nb` holds [`K_MAX`]-NN rows of points of `points`; returns the row count.
fn check_rows(points: &[Point3], nb: &Neighbourhoods) -> usize {
    assert!(
        nb.fine.k == K_MAX && nb.coarse.k == K_MAX,
        "fit features need {K_MAX}-NN rows"
    );
    let rows = nb.fine.rows();
    assert!(
        nb.coarse.rows() == rows && nb.first + rows <= points.len(),
        "one k-NN row per point of the range"
    );
    rows
}

/// Neighbours (the point itself not counted) whose features a model trained with `pooled`
/// averages: its one pooling scale ([`pool`] with `[POOL_K]`).
pub const POOL_K: usize = 16;
/// Features per point of a model with pooled features over one scale: the point's own
/// [`N_FEATURES`], then the mean of its [`POOL_K`] nearest neighbours' ([`pool`]).
pub const N_FEATURES_POOLED: usize = pooled_width(1);
/// Most pooling scales a model may read.
pub const MAX_POOL_SCALES: usize = 3;

/// Features per point of a model pooling over `scales` neighbourhoods in one hop: its own
/// [`N_FEATURES`], then one mean of as many per scale.
pub const fn pooled_width(scales: usize) -> usize {
    N_FEATURES * (1 + scales)
}

/// Checks pooling scales: at most [`MAX_POOL_SCALES`], strictly increasing, each between 1
/// and `K_MAX − 1` (a point's fine neighbourhood holds [`K_MAX`] points, itself first).
pub fn check_pool_scales(scales: &[usize]) -> std::result::Result<(), String> {
    if scales.len() > MAX_POOL_SCALES {
        return Err(format!(
            "{} pooling scales (at most {MAX_POOL_SCALES})",
            scales.len()
        ));
    }
    if scales.iter().any(|&k| !(1..K_MAX).contains(&k)) || scales.windows(2).any(|w| w[0] >= w[1]) {
        return Err(format!(
            "pooling scales {scales:?}: each 1..{} neighbours, strictly increasing",
            K_MAX - 1
        ));
    }
    Ok(())
}

/// Most further pooling hops (after the first) a model may read.
pub const MAX_POOL_HOPS: usize = 2;

/// What a model's steps read beside a point's own features ([`pool`]).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Pooling {
    /// Neighbour counts of the first hop's scales, increasing ([`check_pool_scales`]);
    /// empty: the point's own features only.
    pub scales: Vec<usize>,
    /// Neighbour counts of the further hops, in order (empty: none; at most
    /// [`MAX_POOL_HOPS`]): the second hop is the mean, over that many nearest neighbours, of
    /// their widest-scale means, so a point sees how the fits agree about twice as far; a
    /// third averages the second's means again, about three times as far.
    pub hops: Vec<usize>,
}

impl Pooling {
    /// One hop over `scales`.
    pub fn scales(scales: &[usize]) -> Pooling {
        Pooling {
            scales: scales.to_vec(),
            hops: Vec::new(),
        }
    }

    /// `scales`, then the further hops `hops` in order, a 0 ending them (as a file's
    /// `pool_hop2` / `pool_hop3` or a training config's keys say them: 0 = none).
    pub fn with_hops(scales: &[usize], hops: &[usize]) -> Pooling {
        Pooling {
            scales: scales.to_vec(),
            hops: hops.iter().copied().take_while(|&k| k > 0).collect(),
        }
    }

    /// Whether a point reads more than its own features.
    pub fn is_pooled(&self) -> bool {
        !self.scales.is_empty()
    }

    /// Features per point: its own [`N_FEATURES`], one block per scale, one per further
    /// hop.
    pub fn width(&self) -> usize {
        pooled_width(self.scales.len() + self.hops.len())
    }

    /// Checks the scales ([`check_pool_scales`]) and that further hops, if any, have
    /// first-hop means to average, are at most [`MAX_POOL_HOPS`] and each over 1..`K_MAX − 1`
    /// neighbours.
    pub fn check(&self) -> std::result::Result<(), String> {
        check_pool_scales(&self.scales)?;
        let bad = |k: usize| !(1..K_MAX).contains(&k);
        if !self.hops.is_empty()
            && (self.scales.is_empty()
                || self.hops.len() > MAX_POOL_HOPS
                || self.hops.iter().any(|&k| bad(k)))
        {
            return Err(format!(
                "further pooling hops over {:?} neighbours: need pooling scales, at most {MAX_POOL_HOPS} hops, each 1..{} neighbours",
                self.hops,
                K_MAX - 1
            ));
        }
        Ok(())
    }
}

impl std::fmt::Display for Pooling {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "pooling scales {:?}", self.scales)?;
        for (i, k) in self.hops.iter().enumerate() {
            let nth = ["second", "third"].get(i).copied().unwrap_or("further");
            write!(f, ", {nth} hop over {k}")?;
        }
        Ok(())
    }
}

/// Whether feature `j` of a row (`j < N_FEATURES`) is signed along the row's reference
/// normal (offsets, curvature, near side, the move to the nearer mode; the global offset
/// along the normal), so that a neighbour's value must be read along the point's normal.
#[inline]
fn signed_feature(j: usize) -> bool {
    if j >= N_SCALES * PER_SCALE {
        return j == N_SCALES * PER_SCALE;
    }
    matches!(j % PER_SCALE, 0 | 1 | 6 | 10 | 14)
}

/// Graph hops over the fits: each row's [`N_FEATURES`] features (`features`, as [`inputs`]
/// wrote them, with its `references`) followed, for each of the pooling's scales (increasing
/// neighbour counts), by the mean of those of its that many nearest neighbours, a signed
/// feature of a neighbour whose reference normal points the other way negated; with further
/// hops, then the mean of its `hops[0]` nearest neighbours' widest-scale means (read the same
/// way), then of its `hops[1]` nearest neighbours' second-hop means: `rows ×
/// pooling.width()` into `pooled` (resized). A point between two sheets of a thin part sees
/// whether its neighbours also find two modes and on which side of their fits they lie,
/// which its own fits cannot tell from one thick noisy sheet; a wider scale sees how the fits
/// agree over a larger patch. Neighbours outside the rows' range (a tile's halo
/// when the owned points' rows are computed alone) are left out; a scale with none repeats
/// the point's own features.
pub fn pool(
    nb: &Neighbourhoods,
    references: &[Reference],
    features: &[f32],
    pooling: &Pooling,
    pooled: &mut Vec<f32>,
) {
    pooled.resize(nb.fine.rows() * pooling.width(), 0.0);
    pool_hops(nb, references, features, pooling, 0..N_FEATURES, pooled);
}

/// The columns of a row's features that [`redraw_coarse_inputs`] rewrites: the coarse
/// scale's block.
pub const COARSE_COLUMNS: Range<usize> = (N_SCALES - 1) * PER_SCALE..N_SCALES * PER_SCALE;

/// [`pool`] again after [`redraw_coarse_inputs`]: only the [`COARSE_COLUMNS`] of every block
/// of `pooled` (as [`pool`] wrote it for the same rows and pooling) are recomputed, the same
/// sums in the same order, so the table equals a full [`pool`] of the redrawn features.
pub fn repool_coarse(
    nb: &Neighbourhoods,
    references: &[Reference],
    features: &[f32],
    pooling: &Pooling,
    pooled: &mut [f32],
) {
    assert_eq!(
        pooled.len(),
        nb.fine.rows() * pooling.width(),
        "a pooled table of these rows and pooling"
    );
    pool_hops(nb, references, features, pooling, COARSE_COLUMNS, pooled);
}

/// [`pool`]'s work on the feature columns `cols` of every block of `pooled` (sized): the
/// first hop from `features`, then each further hop from a copy of the previous hop's widest
/// blocks.
fn pool_hops(
    nb: &Neighbourhoods,
    references: &[Reference],
    features: &[f32],
    pooling: &Pooling,
    cols: Range<usize>,
    pooled: &mut [f32],
) {
    assert!(pooling.check().is_ok(), "pooling {pooling:?}");
    let wide = pool_path() == "avx2";
    let width = pooling.width();
    let first = Layout { width, offset: 0 };
    pool_columns_on(
        wide,
        nb,
        references,
        features,
        &pooling.scales,
        cols.clone(),
        first,
        pooled,
    );
    // Each further hop averages the previous hop's widest block: its rows' own block lands
    // on that block (the same values), its mean on the block after it.
    for (i, &k) in pooling.hops.iter().enumerate() {
        let widest = (pooling.scales.len() + i) * N_FEATURES;
        let previous: Vec<f32> = pooled
            .chunks(width)
            .flat_map(|row| &row[widest..widest + N_FEATURES])
            .copied()
            .collect();
        let next = Layout {
            width,
            offset: widest,
        };
        pool_columns_on(
            wide,
            nb,
            references,
            &previous,
            &[k],
            cols.clone(),
            next,
            pooled,
        );
    }
}

/// Where one hop's rows (own block, then one per scale) lie in the table: every `width`
/// floats a row, its blocks from `offset`.
#[derive(Clone, Copy)]
struct Layout {
    width: usize,
    offset: usize,
}

/// One hop over `scales` on the columns `cols`, with the path chosen: `wide` runs
/// [`PoolRows::row_avx2`] (only where the CPU has AVX2).
#[allow(clippy::too_many_arguments)]
fn pool_columns_on(
    wide: bool,
    nb: &Neighbourhoods,
    references: &[Reference],
    features: &[f32],
    scales: &[usize],
    cols: Range<usize>,
    layout: Layout,
    pooled: &mut [f32],
) {
    let rows = nb.fine.rows();
    assert!(
        references.len() == rows && features.len() == rows * N_FEATURES,
        "the inputs of the table's rows"
    );
    assert!(
        check_pool_scales(scales).is_ok()
            && layout.offset + pooled_width(scales.len()) <= layout.width,
        "pooling scales {scales:?} in rows of {}",
        layout.width
    );
    // −1 for a signed feature, read along a flipped neighbour's normal; 1 for the others.
    let signs: [f32; N_FEATURES] =
        std::array::from_fn(|j| if signed_feature(j) { -1.0 } else { 1.0 });
    let table = PoolRows {
        nb,
        references,
        features,
        scales,
        cols: cols.clone(),
        signs: &signs[cols],
        widest: scales.last().copied().unwrap_or(0),
    };
    pooled
        .par_chunks_mut(layout.width)
        .enumerate()
        .with_min_len(256)
        .for_each(|(r, row)| {
            let out = &mut row[layout.offset..];
            if wide {
                // SAFETY: AVX2 was detected at run time (`pool_path`).
                #[cfg(target_arch = "x86_64")]
                unsafe {
                    table.row_avx2(r, out)
                }
            } else {
                table.row(r, out)
            }
        });
}

/// Which path [`pool`] takes on this CPU: `"avx2"` (the same code compiled for AVX2, the
/// same values) or `"baseline"`.
pub fn pool_path() -> &'static str {
    if gpcd_core::util::cpu::has_avx2() {
        "avx2"
    } else {
        "baseline"
    }
}

/// What [`pool_columns_on`] reads for every row.
struct PoolRows<'a> {
    nb: &'a Neighbourhoods,
    references: &'a [Reference],
    features: &'a [f32],
    scales: &'a [usize],
    cols: Range<usize>,
    signs: &'a [f32],
    widest: usize,
}

impl PoolRows<'_> {
    /// Row `r`'s columns `cols` of every block, into `out` (the row's pooled features).
    #[inline(always)]
    fn row(&self, r: usize, out: &mut [f32]) {
        let (features, cols, scales) = (self.features, &self.cols, self.scales);
        let rows = self.nb.fine.rows();
        let own = &features[r * N_FEATURES..(r + 1) * N_FEATURES][cols.clone()];
        out[cols.clone()].copy_from_slice(own);
        let n_own = self.references[r].n;
        // One running sum over the neighbours, nearest first, read off at each scale.
        let mut sum = [0f32; N_FEATURES];
        let sum = &mut sum[..cols.len()];
        let (mut count, mut next) = (0usize, 0usize);
        let block = |s: usize| (1 + s) * N_FEATURES + cols.start..(1 + s) * N_FEATURES + cols.end;
        let neighbours = self.nb.fine.row(r).iter().skip(1).take(self.widest);
        for (rank, &j) in neighbours.enumerate() {
            let first = self.nb.first;
            if let Some(q) = (j as usize).checked_sub(first).filter(|&q| q < rows) {
                let flip = dot(self.references[q].n, n_own) < 0.0;
                let theirs = &features[q * N_FEATURES..(q + 1) * N_FEATURES][cols.clone()];
                // Two plain loops (each vectorises), not a select per feature.
                if flip {
                    for ((m, &v), &s) in sum.iter_mut().zip(theirs).zip(self.signs) {
                        *m += v * s;
                    }
                } else {
                    for (m, &v) in sum.iter_mut().zip(theirs) {
                        *m += v;
                    }
                }
                count += 1;
            }
            while next < scales.len() && rank + 1 == scales[next] {
                write_mean(sum, count, own, &mut out[block(next)]);
                next += 1;
            }
        }
        // Scales past the row's length (a short row) take every neighbour it has.
        for s in next..scales.len() {
            write_mean(sum, count, own, &mut out[block(s)]);
        }
    }

    /// [`PoolRows::row`] compiled for AVX2 (no FMA: every sum and product as in the baseline).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn row_avx2(&self, r: usize, out: &mut [f32]) {
        self.row(r, out)
    }
}

/// `sum / count` into `out` (as long), or `own` where no neighbour counted.
#[inline(always)]
fn write_mean(sum: &[f32], count: usize, own: &[f32], out: &mut [f32]) {
    if count == 0 {
        out.copy_from_slice(own);
    } else {
        let inv = 1.0 / count as f32;
        out.iter_mut().zip(sum).for_each(|(o, &v)| *o = v * inv);
    }
}

/// The move `Σ_c α_c · candidate_c` of one point, limited to `bound` (cloud units).
#[inline]
pub fn mix(alpha: &[f32], candidates: &[f32], bound: f32) -> [f32; 3] {
    let mut d = [0f32; 3];
    for (c, &a) in alpha.iter().enumerate() {
        for (x, v) in d.iter_mut().zip(&candidates[c * 3..c * 3 + 3]) {
            *x += a * v;
        }
    }
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if len > bound && len > 0.0 {
        let s = bound / len;
        d.iter_mut().for_each(|x| *x *= s);
    }
    if d.iter().all(|x| x.is_finite()) {
        d
    } else {
        [0.0; 3]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn noisy_plane(n: usize, sigma: f64, seed: u64) -> Vec<Point3> {
        let mut r = Rng::new(seed);
        (0..n)
            .map(|_| {
                [
                    r.range(-1.0, 1.0) as f32,
                    r.range(-1.0, 1.0) as f32,
                    (sigma * r.normal()) as f32,
                ]
            })
            .collect()
    }

    fn rotate(p: Point3) -> Point3 {
        // 30° about x then 50° about z, plus a shift.
        let (s1, c1) = (0.5f32, 0.75f32.sqrt());
        let (s2, c2) = (50f32.to_radians().sin(), 50f32.to_radians().cos());
        let q = [p[0], c1 * p[1] - s1 * p[2], s1 * p[1] + c1 * p[2]];
        [
            c2 * q[0] - s2 * q[1] + 3.0,
            s2 * q[0] + c2 * q[1] - 1.0,
            q[2] + 2.0,
        ]
    }

    fn all_inputs(pts: &[Point3]) -> (Vec<f32>, Vec<f32>) {
        let nb = neighbourhoods(pts);
        let (mut f, mut c) = (Vec::new(), Vec::new());
        inputs(pts, pts, &nb, &mut f, &mut c, &mut Vec::new());
        (f, c)
    }

    #[test]
    fn the_coarse_subsample_keeps_one_in_eight_but_at_least_its_minimum() {
        assert_eq!(coarse_threshold(10_000), (1u64 << 32) / COARSE_STRIDE);
        assert_eq!(coarse_threshold(80_000), (1u64 << 32) / COARSE_STRIDE);
        assert_eq!(coarse_threshold(1_000), 1u64 << 32);
        for n in [1_500usize, 4_000, 9_000] {
            let t = coarse_threshold(n);
            let kept = (0..n).filter(|&i| in_coarse(i, t, 0)).count() as f64;
            assert!(
                (kept / COARSE_MIN as f64 - 1.0).abs() < 0.1,
                "{n} points: {kept} kept"
            );
        }
    }

    #[test]
    fn another_draw_is_another_subsample_of_the_same_share_and_draw_zero_is_the_trained_one() {
        let n = 20_000;
        let t = coarse_threshold(n);
        let pick = |draw| -> Vec<usize> { (0..n).filter(|&i| in_coarse(i, t, draw)).collect() };
        let (d0, d1) = (pick(0), pick(1));
        for d in [&d0, &d1] {
            let share = d.len() as f64 / n as f64;
            assert!(
                (share * COARSE_STRIDE as f64 - 1.0).abs() < 0.1,
                "share {share}"
            );
        }
        let common = d0.iter().filter(|i| d1.binary_search(i).is_ok()).count() as f64;
        // Independent draws of one in eight share about one in eight of their points.
        assert!(
            common / (d0.len() as f64) < 0.25,
            "{common} of {} shared",
            d0.len()
        );
        // Redrawing 0 restores the table `neighbourhoods_of` builds; draw 1 changes it.
        let pts: Vec<Point3> = (0..2_000)
            .map(|i| {
                let a = i as f32 * 0.37;
                [a.cos(), a.sin(), (i as f32 / 2_000.0)]
            })
            .collect();
        let mut nb = neighbourhoods_of(&pts, 100..400);
        let trained = (nb.coarse_points.clone(), nb.coarse.row_dist2(7).to_vec());
        nb.redraw_coarse(&pts, 1);
        assert_ne!(nb.coarse_points, trained.0);
        assert_eq!(nb.coarse.rows(), 300);
        nb.redraw_coarse(&pts, 0);
        assert_eq!(nb.coarse_points, trained.0);
        assert_eq!(nb.coarse.row_dist2(7), &trained.1[..]);
    }

    #[test]
    fn redrawing_the_coarse_block_alone_gives_exactly_the_inputs_of_the_new_draw() {
        let mut pts = noisy_plane(3_000, 0.05, 4);
        // Curved, so that every scale's fit and the reference normal matter.
        for p in pts.iter_mut() {
            p[2] += 0.2 * (p[0] * 3.0).sin();
        }
        let noisy = noisy_plane(3_000, 0.05, 5);
        let range = 500..2_100;
        let full = |draw: u64| {
            let mut nb = neighbourhoods_of(&pts, range.clone());
            if draw > 0 {
                nb.redraw_coarse(&pts, draw);
            }
            let (mut f, mut c, mut r) = (Vec::new(), Vec::new(), Vec::new());
            inputs(&pts, &noisy, &nb, &mut f, &mut c, &mut r);
            (f, c)
        };
        let mut nb = neighbourhoods_of(&pts, range.clone());
        let (mut f, mut c, mut refs) = (Vec::new(), Vec::new(), Vec::new());
        inputs(&pts, &noisy, &nb, &mut f, &mut c, &mut refs);
        let draw0 = (f.clone(), c.clone());
        for draw in [3u64, 1] {
            nb.redraw_coarse(&pts, draw);
            redraw_coarse_inputs(&pts, &nb, &refs, &mut f, &mut c);
            let (want_f, want_c) = full(draw);
            assert!(
                f.iter()
                    .zip(&want_f)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "features of draw {draw}"
            );
            assert!(
                c.iter()
                    .zip(&want_c)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "candidates of draw {draw}"
            );
        }
        // Only the coarse block changed, and it did change.
        let coarse = (N_SCALES - 1) * PER_SCALE..N_SCALES * PER_SCALE;
        let (mut same_outside, mut changed_inside) = (true, 0usize);
        for (row, (a, b)) in f
            .chunks(N_FEATURES)
            .zip(draw0.0.chunks(N_FEATURES))
            .enumerate()
        {
            for j in 0..N_FEATURES {
                if coarse.contains(&j) {
                    changed_inside += usize::from(a[j] != b[j]);
                } else if a[j].to_bits() != b[j].to_bits() {
                    same_outside = false;
                    eprintln!("row {row} feature {j}: {} vs {}", a[j], b[j]);
                }
            }
        }
        assert!(same_outside);
        assert!(
            changed_inside > range.len(),
            "{changed_inside} coarse features changed"
        );
    }

    #[test]
    fn the_coarse_subsample_of_a_golden_spiral_covers_the_whole_sphere() {
        // Point i at i × the golden angle: a multiplicative hash of i picks a wedge.
        let n = 6000;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let pts: Vec<Point3> = (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - y * y).sqrt();
                let th = i as f64 * golden;
                [(r * th.cos()) as f32, y as f32, (r * th.sin()) as f32]
            })
            .collect();
        let nb = neighbourhoods(&pts);
        let m = nb.coarse_points.len() as f64;
        let c = [0, 1, 2].map(|a| nb.coarse_points.iter().map(|p| p[a] as f64).sum::<f64>() / m);
        let off = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
        assert!(
            off < 0.05,
            "coarse subsample's centroid {off} from the centre"
        );
        // Every point's coarse neighbourhood lies around it, not on one side of the sphere.
        for i in (0..n).step_by(61) {
            let far = nb.coarse.row_dist2(i)[K_MAX - 1].sqrt();
            assert!(far < 0.6, "point {i}: 64th coarse neighbour at {far}");
        }
    }

    #[test]
    fn the_coarse_scale_finds_the_normal_where_noise_is_thick_against_the_spacing() {
        // 40,000 points on a 2 × 2 plane (spacing 0.01) with σ 0.02: the 64 nearest points
        // span a ball barely wider than the noise, the coarse scale's eight times the area.
        let pts = noisy_plane(40_000, 0.02, 7);
        let nb = neighbourhoods(&pts);
        let share = nb.coarse_points.len() as f64 / pts.len() as f64;
        assert!((0.11..0.14).contains(&share), "coarse share {share}");
        let tilt = |n: [f64; 3]| n[2].abs().clamp(0.0, 1.0).acos().to_degrees();
        let (mut fine, mut coarse) = (0.0, 0.0);
        let probe: Vec<usize> = (0..pts.len()).step_by(97).collect();
        let mut scratch = Scratch::new();
        for &i in &probe {
            let f = fit_scale(
                pts[i],
                &pts,
                nb.fine.row(i),
                nb.fine.row_dist2(i),
                &mut scratch,
            );
            let c = fit_scale(
                pts[i],
                &nb.coarse_points,
                nb.coarse.row(i),
                nb.coarse.row_dist2(i),
                &mut scratch,
            );
            fine += tilt(f.n) / probe.len() as f64;
            coarse += tilt(c.n) / probe.len() as f64;
        }
        assert!(
            coarse < 0.5 * fine,
            "mean normal error: 64-NN {fine:.1}°, coarse {coarse:.1}°"
        );
    }

    #[test]
    fn jet_candidate_on_a_noisy_plane_points_back_to_the_plane() {
        let pts = noisy_plane(4000, 0.01, 3);
        let (f, c) = all_inputs(&pts);
        assert!(f.iter().all(|v| v.is_finite() && v.abs() <= FEATURE_CLIP));
        // Moving by the largest scale's jet candidate must shrink |z| a lot.
        let (mut before, mut after) = (0f64, 0f64);
        for (i, p) in pts.iter().enumerate() {
            let cand = &c[i * N_CANDIDATES * 3 + 2 * 3 * CAND_PER_SCALE..];
            before += (p[2] as f64).powi(2);
            after += ((p[2] + cand[2]) as f64).powi(2);
        }
        assert!(after < 0.2 * before, "rms {before} -> {after}");
        // The noise estimate (residual feature) is near σ / r in every scale.
        let mean_res: f32 =
            (0..pts.len()).map(|i| f[i * N_FEATURES + 5]).sum::<f32>() / pts.len() as f32;
        assert!(mean_res > 0.05, "{mean_res}");
    }

    #[test]
    fn features_are_invariant_and_candidates_equivariant_under_rigid_motion_and_scale() {
        let pts = noisy_plane(1500, 0.02, 5);
        let moved: Vec<Point3> = pts
            .iter()
            .map(|&p| {
                let q = rotate(p);
                [q[0] * 7.0, q[1] * 7.0, q[2] * 7.0]
            })
            .collect();
        let (f0, c0) = all_inputs(&pts);
        let (f1, c1) = all_inputs(&moved);
        let mut worst = 0f32;
        for (a, b) in f0.iter().zip(&f1) {
            worst = worst.max((a - b).abs());
        }
        // Neighbour ties can differ after rounding; nearly all features agree closely.
        let close = f0
            .iter()
            .zip(&f1)
            .filter(|(a, b)| (*a - *b).abs() < 1e-2)
            .count();
        assert!(
            close as f64 > 0.99 * f0.len() as f64,
            "{close} of {} (worst {worst})",
            f0.len()
        );
        // Candidates rotate with the cloud and scale by 7.
        let mut ok = 0;
        for i in 0..pts.len() {
            let a = &c0[i * N_CANDIDATES * 3..i * N_CANDIDATES * 3 + 3];
            let b = &c1[i * N_CANDIDATES * 3..i * N_CANDIDATES * 3 + 3];
            let ra = rotate([a[0], a[1], a[2]]);
            let ra = [
                (ra[0] - 3.0) * 7.0,
                (ra[1] + 1.0) * 7.0,
                (ra[2] - 2.0) * 7.0,
            ];
            let err = (0..3).map(|k| (ra[k] - b[k]).abs()).fold(0f32, f32::max);
            if err < 1e-3 * 7.0 {
                ok += 1;
            }
        }
        assert!(ok as f64 > 0.99 * pts.len() as f64, "{ok}");
    }

    #[test]
    fn two_modes_separates_two_sheets_and_not_one_gaussian() {
        let mut r = Rng::new(9);
        let mut two: Vec<f64> = (0..64)
            .map(|i| if i % 3 == 0 { 1.0 } else { -1.0 } + 0.05 * r.normal())
            .collect();
        let (m, share, balance) = two_modes(&mut two);
        assert!(
            (m[0] + 1.0).abs() < 0.05 && (m[1] - 1.0).abs() < 0.05,
            "{m:?}"
        );
        assert!(share > 0.95, "{share}");
        assert!((balance - 22.0 / 64.0).abs() < 0.02, "{balance}");
        let mut one: Vec<f64> = (0..4000).map(|_| r.normal()).collect();
        let (_, share, _) = two_modes(&mut one);
        assert!((share - 2.0 / std::f64::consts::PI).abs() < 0.03, "{share}");
        assert_eq!(two_modes(&mut [0.5; 8]), ([0.5; 2], 0.0, 0.0));
        assert_eq!(two_modes(&mut []), ([0.0; 2], 0.0, 0.0));
    }

    /// A noisy plane (σ 0.03) lifted by `wave`, its neighbourhoods and inputs: features,
    /// candidates and references.
    fn wavy_inputs(
        n: usize,
        seed: u64,
        wave: fn(Point3) -> f32,
    ) -> (
        Vec<Point3>,
        Neighbourhoods,
        Vec<f32>,
        Vec<f32>,
        Vec<Reference>,
    ) {
        let mut pts = noisy_plane(n, 0.03, seed);
        for p in pts.iter_mut() {
            p[2] += wave(*p);
        }
        let nb = neighbourhoods(&pts);
        let (mut f, mut c, mut refs) = (Vec::new(), Vec::new(), Vec::new());
        inputs(&pts, &pts, &nb, &mut f, &mut c, &mut refs);
        (pts, nb, f, c, refs)
    }

    #[test]
    fn pooling_averages_the_neighbours_read_along_the_points_own_normal() {
        let (pts, nb, f, mut c, refs) = wavy_inputs(3_000, 11, |p| 0.3 * (p[0] * 2.0).sin());
        // Two scales: the 16 and the 48 nearest neighbours.
        let scales = [POOL_K, 48];
        let width = pooled_width(scales.len());
        let mut pooled = Vec::new();
        pool(&nb, &refs, &f, &Pooling::scales(&scales), &mut pooled);
        let rows = pts.len();
        assert_eq!(pooled.len(), rows * width);
        let row = |v: &[f32], r: usize| v[r * width..(r + 1) * width].to_vec();
        // The first block is the point's own features; the next, for an unsigned feature
        // (the 64-NN scale's residual), the plain mean of its 16 nearest neighbours', the
        // last that of its 48 nearest.
        let res = REF_SCALE * PER_SCALE + 5;
        assert!(!signed_feature(res) && signed_feature(REF_SCALE * PER_SCALE));
        for r in [0usize, 777, 2_999] {
            let p = row(&pooled, r);
            assert_eq!(&p[..N_FEATURES], &f[r * N_FEATURES..(r + 1) * N_FEATURES]);
            for (block, &k) in scales.iter().enumerate() {
                let want: f32 = nb.fine.row(r)[1..=k]
                    .iter()
                    .map(|&j| f[j as usize * N_FEATURES + res])
                    .sum::<f32>()
                    / k as f32;
                let got = p[(1 + block) * N_FEATURES + res];
                assert!((got - want).abs() < 1e-5, "scale {k}: {got} vs {want}");
            }
        }
        // One scale alone gives the two scales' first two blocks.
        let mut one_scale = Vec::new();
        pool(&nb, &refs, &f, &Pooling::scales(&[POOL_K]), &mut one_scale);
        assert_eq!(one_scale.len(), rows * N_FEATURES_POOLED);
        for r in [3usize, 1_500] {
            assert_eq!(
                &one_scale[r * N_FEATURES_POOLED..(r + 1) * N_FEATURES_POOLED],
                &pooled[r * width..r * width + N_FEATURES_POOLED]
            );
        }
        // Re-orienting every third row (its normal and its signed features negated: the same
        // geometry) leaves every other row's pooled features as they were and negates the
        // re-oriented rows' signed ones: a neighbour is read along the point's own normal,
        // whichever way the neighbour's points.
        let (mut f2, mut refs2) = (f.clone(), refs.clone());
        for r in (0..rows).step_by(3) {
            refs2[r].n = refs2[r].n.map(|v| -v);
            for j in 0..N_FEATURES {
                if signed_feature(j) {
                    f2[r * N_FEATURES + j] = -f2[r * N_FEATURES + j];
                }
            }
        }
        let mut pooled2 = Vec::new();
        pool(&nb, &refs2, &f2, &Pooling::scales(&scales), &mut pooled2);
        let mut flips = 0;
        for r in 0..rows {
            let (a, b) = (row(&pooled, r), row(&pooled2, r));
            for j in N_FEATURES..width {
                let sign = if r % 3 == 0 && signed_feature(j % N_FEATURES) {
                    -1.0
                } else {
                    1.0
                };
                let (x, y) = (a[j], b[j]);
                assert!(
                    (sign * x - y).abs() < 1e-5,
                    "row {r} feature {j}: {x} vs {y}"
                );
                flips += usize::from(sign < 0.0 && x.abs() > 1e-3);
            }
        }
        assert!(flips > rows / 3, "{flips} signed means checked");
        // Neighbours outside the rows' range are left out: a one-row range repeats its own
        // in every scale.
        let one = neighbourhoods_of(&pts, 5..6);
        let (mut f1, mut r1) = (Vec::new(), Vec::new());
        inputs(&pts, &pts, &one, &mut f1, &mut c, &mut r1);
        pool(&one, &r1, &f1, &Pooling::scales(&scales), &mut pooled);
        assert_eq!(&pooled[..N_FEATURES], &pooled[N_FEATURES..2 * N_FEATURES]);
        assert_eq!(&pooled[..N_FEATURES], &pooled[2 * N_FEATURES..]);
    }

    /// After a redraw of the coarse subsample, re-pooling its columns gives exactly the
    /// table a full pool of the redrawn features gives, with one, two and three hops.
    #[test]
    fn repooling_the_coarse_columns_equals_a_full_pool() {
        let (pts, mut nb, mut f, mut c, refs) =
            wavy_inputs(3_000, 12, |p| 0.3 * (p[1] * 2.0).cos());
        let one_hop = Pooling::scales(&[POOL_K, 63]);
        let two_hops = Pooling::with_hops(&[POOL_K, 63], &[63]);
        let three_hops = Pooling::with_hops(&[POOL_K, 63], &[63, 40]);
        let (mut table, mut table2, mut table3) = (Vec::new(), Vec::new(), Vec::new());
        pool(&nb, &refs, &f, &one_hop, &mut table);
        pool(&nb, &refs, &f, &two_hops, &mut table2);
        pool(&nb, &refs, &f, &three_hops, &mut table3);
        let before = f.clone();
        nb.redraw_coarse(&pts, 1);
        redraw_coarse_inputs(&pts, &nb, &refs, &mut f, &mut c);
        // The redraw rewrote the coarse columns and only those.
        let changed: Vec<usize> = (0..N_FEATURES)
            .filter(|&j| {
                (0..pts.len()).any(|r| f[r * N_FEATURES + j] != before[r * N_FEATURES + j])
            })
            .collect();
        assert!(
            !changed.is_empty() && changed.iter().all(|j| COARSE_COLUMNS.contains(j)),
            "{changed:?}"
        );
        for (pooling, table) in [
            (&one_hop, &mut table),
            (&two_hops, &mut table2),
            (&three_hops, &mut table3),
        ] {
            let stale = table.clone();
            repool_coarse(&nb, &refs, &f, pooling, table);
            let mut full = Vec::new();
            pool(&nb, &refs, &f, pooling, &mut full);
            assert_eq!(*table, full, "{pooling:?}");
            assert_ne!(stale, full, "{pooling:?}");
        }
    }

    /// Further hops: each table is the one with a hop fewer, then per row the mean of its
    /// `k` nearest neighbours' means of the previous hop (its last block), a flipped
    /// neighbour's signed ones negated; the second hop over 40, the third over 24.
    #[test]
    fn each_further_hop_averages_the_neighbours_previous_means() {
        let (pts, nb, f, _, mut refs) = wavy_inputs(3_000, 14, |p| 0.3 * (p[0] * 2.5).sin());
        // Flip every fifth reference so that the signs matter.
        for r in (0..pts.len()).step_by(5) {
            refs[r].n = refs[r].n.map(|v| -v);
        }
        let hops = [40usize, 24];
        for level in 1..=hops.len() {
            let fewer = Pooling::with_hops(&[POOL_K, 63], &hops[..level - 1]);
            let more = Pooling::with_hops(&[POOL_K, 63], &hops[..level]);
            assert_eq!(more.width(), pooled_width(2 + level));
            let (mut before, mut after) = (Vec::new(), Vec::new());
            pool(&nb, &refs, &f, &fewer, &mut before);
            pool(&nb, &refs, &f, &more, &mut after);
            let (w1, w2, k) = (fewer.width(), more.width(), hops[level - 1]);
            let last = w1 - N_FEATURES;
            let mut checked = 0;
            for r in [0usize, 5, 1_234, 2_999] {
                assert_eq!(&after[r * w2..r * w2 + w1], &before[r * w1..(r + 1) * w1]);
                for j in [REF_SCALE * PER_SCALE, REF_SCALE * PER_SCALE + 5] {
                    let want = nb.fine.row(r)[1..=k]
                        .iter()
                        .map(|&q| {
                            let q = q as usize;
                            let flip = dot(refs[q].n, refs[r].n) < 0.0 && signed_feature(j);
                            let v = before[q * w1 + last + j];
                            if flip { -v } else { v }
                        })
                        .sum::<f32>()
                        / k as f32;
                    let got = after[r * w2 + w1 + j];
                    assert!(
                        (got - want).abs() < 1e-5,
                        "hop {} row {r} feature {j}: {got} vs {want}",
                        level + 1
                    );
                    checked += usize::from(want.abs() > 1e-4);
                }
            }
            assert!(checked > 2, "hop {}: {checked} non-zero means", level + 1);
        }
        for bad in [
            Pooling::with_hops(&[], &[16]),
            Pooling::with_hops(&[16], &[64]),
            Pooling::with_hops(&[16], &[16, 16, 16]),
        ] {
            assert!(
                bad.check().unwrap_err().contains("further pooling hops"),
                "{bad:?}"
            );
        }
        // A 0 ends the hops, as a file's absent or zero `pool_hop3` does.
        assert_eq!(Pooling::with_hops(&[16], &[40, 0]).hops, vec![40]);
        assert_eq!(
            Pooling::with_hops(&[16], &[0, 40]).hops,
            Vec::<usize>::new()
        );
    }

    /// The AVX2 path (where this CPU has it) gives the baseline path's table bit for bit.
    #[test]
    fn the_avx2_pooling_path_gives_the_baseline_table() {
        if pool_path() != "avx2" {
            eprintln!(
                "skipped: this CPU has no AVX2 (pooling path {})",
                pool_path()
            );
            return;
        }
        let (pts, nb, f, _, refs) = wavy_inputs(2_000, 13, |p| 0.4 * (p[0] * 3.0).sin());
        let scales = [POOL_K, 63];
        let layout = Layout {
            width: pooled_width(2),
            offset: 0,
        };
        let run = |wide: bool, cols: Range<usize>| {
            let mut t = vec![0f32; pts.len() * pooled_width(2)];
            pool_columns_on(wide, &nb, &refs, &f, &scales, cols, layout, &mut t);
            t
        };
        let full = run(false, 0..N_FEATURES);
        assert!(full.iter().any(|&v| v != 0.0));
        assert_eq!(full, run(true, 0..N_FEATURES));
        assert_eq!(run(false, COARSE_COLUMNS), run(true, COARSE_COLUMNS));
    }

    #[test]
    fn pooling_scales_are_checked() {
        assert!(check_pool_scales(&[]).is_ok());
        assert!(check_pool_scales(&[16, 63]).is_ok());
        for bad in [&[0][..], &[64], &[16, 16], &[32, 16], &[4, 8, 16, 32]] {
            let e = check_pool_scales(bad).unwrap_err();
            assert!(e.contains("pooling scales"), "{bad:?}: {e}");
        }
    }

    #[test]
    fn mix_bounds_the_move_and_drops_non_finite_ones() {
        let cand = [1.0, 0.0, 0.0, 0.0, 2.0, 0.0];
        assert_eq!(mix(&[0.5, 0.0], &cand, 10.0), [0.5, 0.0, 0.0]);
        let d = mix(&[3.0, 3.0], &cand, 1.0);
        assert!(((d[0] * d[0] + d[1] * d[1]).sqrt() - 1.0).abs() < 1e-6);
        assert_eq!(mix(&[f32::NAN, 0.0], &cand, 1.0), [0.0; 3]);
    }

    #[test]
    fn duplicate_points_give_zero_features_not_nan() {
        let pts = vec![[0.5f32, 0.5, 0.5]; 100];
        let (f, c) = all_inputs(&pts);
        assert!(f.iter().chain(&c).all(|v| *v == 0.0));
    }
}
