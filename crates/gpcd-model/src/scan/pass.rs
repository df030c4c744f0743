//! The feature pass: every point's features ([`features`]) at the current ranges, once per
//! step. On range images the cells run in order, 8 neighbouring cells of one row at a time,
//! one AVX2 lane per cell; k-NN clouds, CPUs without AVX2 and points that do not own a cell
//! go point by point (`features::grid_features`, `features::knn_features`).
//!
//! Ranges and sensor offsets are copied once per pass into a padded, cell-ordered image
//! ([`Padded`]: NaN range for an empty cell, the seam's columns repeated on both sides of a
//! full sweep), so the neighbours at one window offset of 8 adjacent cells are 8
//! contiguous values: no gathers and no per-neighbour branches. Each lane adds the same
//! terms in the same order as the one-point-at-a-time pass (`features::grid_features`, the
//! portable path), a masked-out neighbour adding exact zeros (no fused multiply-adds, no
//! reassociation); the block's fits then run 4 lanes at a time in f64 registers with the
//! same operations in the same order as the one-point fits (`features::Fitted::of`), so the
//! two give bit-identical features.

#[cfg(test)]
use super::features::sensor_offsets;
use super::features::{
    Beams, FitInputs, Fitted, ImageView, N_FEATURES, NeighbourhoodConfig, Neighbourhoods,
    NoiseProfile, PlaneSums, RowSums, finish_with_fits, grid_features, knn_features, neighbour_buf,
    row_bias, sensor_offsets_into, transverse_axes,
};
use gpcd_core::geometry::range_image::EMPTY;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Which instantiation of the cell-order kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeaturePath {
    /// 8 lanes in AVX2 registers, the fits 4 lanes of f64 at a time (also what AVX-512
    /// CPUs run).
    Avx2,
    /// 8 lanes as arrays, lane by lane (any CPU).
    Portable,
}

impl FeaturePath {
    /// The widest path this CPU runs.
    pub fn detect() -> FeaturePath {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return FeaturePath::Avx2;
            }
        }
        FeaturePath::Portable
    }

    /// Whether this CPU runs `self`.
    pub fn available(self) -> bool {
        match self {
            FeaturePath::Portable => true,
            #[cfg(target_arch = "x86_64")]
            FeaturePath::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            FeaturePath::Avx2 => false,
        }
    }

    /// Name for logs and bench output.
    pub fn name(self) -> &'static str {
        match self {
            FeaturePath::Avx2 => "avx2",
            FeaturePath::Portable => "portable",
        }
    }
}

/// Computes the feature matrix (`n × N_FEATURES`, row-major) of every beam at the current
/// ranges.
pub fn features(
    beams: &Beams,
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
) -> Vec<f32> {
    features_on(FeaturePath::detect(), beams, nb, noise, cfg)
}

/// [`features`] on a chosen range-image path (falls back to the portable one where `path`
/// does not run on this CPU); identical output on every path.
pub fn features_on(
    path: FeaturePath,
    beams: &Beams,
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
) -> Vec<f32> {
    let mut scratch = FeatureScratch::default();
    features_into(path, beams, nb, noise, cfg, &mut scratch);
    scratch.out
}

/// Buffers of the feature pass, kept from frame to frame by a caller that runs many
/// frames ([`features_into`]): an HDL-64E frame's feature matrix alone is 10.5 MB, and
/// fresh pages cost a page fault each on first touch (~5 ms of CPU per such frame on the
/// 2-vCPU VM, `perf`). Contents between calls mean nothing.
#[derive(Default)]
pub struct FeatureScratch {
    /// The feature matrix of the last call (`n × N_FEATURES`, row-major).
    pub out: Vec<f32>,
    /// Every point's sensor offset ([`sensor_offsets`]).
    q: Vec<[f32; 3]>,
    /// The padded image's ranges and sensor offsets ([`Padded`]).
    padded: [Vec<f32>; 4],
}

impl std::fmt::Debug for FeatureScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureScratch")
            .field("points", &(self.out.len() / N_FEATURES))
            .finish_non_exhaustive()
    }
}

/// [`features_on`] into `scratch.out` (`n × N_FEATURES`), reusing the scratch's buffers:
/// the same bits as [`features_on`] whatever the buffers held. Rows are not zeroed first:
/// the cell-order pass writes each owner's whole row, and every other row is zeroed just
/// before its point-by-point features.
pub fn features_into(
    path: FeaturePath,
    beams: &Beams,
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    scratch: &mut FeatureScratch,
) {
    let n = beams.ranges.len();
    let out = &mut scratch.out;
    // Only a grown tail is written here (no pass over the whole matrix).
    out.truncate(n * N_FEATURES);
    out.resize(n * N_FEATURES, 0.0);
    match nb.image() {
        Some(img) => {
            sensor_offsets_into(beams, &mut scratch.q);
            let q = &scratch.q;
            // The points that do not own their cell (none, or a second point in it) one by
            // one first, so that their feature 2 joins their rows' medians in the cell-order
            // pass.
            let others: Vec<u32> = (0..n as u32)
                .into_par_iter()
                .with_min_len(4096)
                .filter(|&i| !img.owns_cell(i as usize))
                .collect();
            let mut other_f: Vec<[f32; N_FEATURES]> = others
                .par_iter()
                .with_min_len(64)
                .map(|&i| {
                    let mut f = [0f32; N_FEATURES];
                    grid_features(beams, q, nb, noise, cfg, i as usize, &mut f);
                    f
                })
                .collect();
            let mut extra = vec![Vec::new(); img.n_rows];
            for (&i, f) in others.iter().zip(&other_f) {
                let row = nb.rows[i as usize];
                if let Some(v) = extra.get_mut(row as usize)
                    && f[13] > 0.0
                {
                    v.push(f[2]);
                }
            }
            let done = image_features_with(
                path,
                beams,
                q,
                &img,
                noise,
                cfg,
                nb.window,
                out,
                &mut scratch.padded,
                Some(&extra),
            );
            tracing::debug!(
                path = if done.is_some() {
                    path.name()
                } else {
                    "portable"
                },
                "scan features"
            );
            match done {
                Some(med) => {
                    for (&i, f) in others.iter().zip(&mut other_f) {
                        let row = nb.rows[i as usize] as usize;
                        f[7] = med.get(row).copied().unwrap_or(0.0);
                        out[i as usize * N_FEATURES..][..N_FEATURES].copy_from_slice(f);
                    }
                }
                None => {
                    // The portable path: every point one by one, then feature 7.
                    out.par_chunks_mut(N_FEATURES)
                        .enumerate()
                        .with_min_len(512)
                        .for_each(|(i, f)| {
                            f.fill(0.0);
                            grid_features(beams, q, nb, noise, cfg, i, f)
                        });
                    row_bias(out, &nb.rows);
                }
            }
        }
        None => {
            out.par_chunks_mut(N_FEATURES)
                .enumerate()
                .with_min_len(512)
                .for_each_init(neighbour_buf, |buf, (i, f)| {
                    f.fill(0.0);
                    knn_features(beams, nb, noise, cfg, i, f, buf);
                });
            if nb.grid {
                row_bias(out, &nb.rows);
            }
        }
    }
}

/// The frame's ranges and sensor offsets in cell order, each row padded by `pad` columns
/// on both sides (the other end's columns on a full sweep, empty otherwise) and by the lane
/// count at its end, so every window load of a block stays inside its row.
struct Padded {
    /// Values per padded row.
    stride: usize,
    /// Columns of padding before column 0.
    pad: usize,
    /// Range per cell (metres), NaN where empty.
    r: Vec<f32>,
    /// Sensor offset (x, y, z) per cell, 0 where empty.
    q: [Vec<f32>; 3],
}

impl Padded {
    /// The padded image in the buffers `bufs` (range, then x, y, z offsets; every value
    /// written, whatever they held; [`Padded::into_buffers`] gives them back).
    fn new(
        beams: &Beams,
        q: &[[f32; 3]],
        img: &ImageView<'_>,
        lanes: usize,
        bufs: [Vec<f32>; 4],
    ) -> Padded {
        let pad = img.hcr.max(img.hc).max(0) as usize;
        let stride = img.cols + 2 * pad + lanes;
        let len = img.n_rows * stride;
        let [mut r, mut qx, mut qy, mut qz] = bufs;
        for v in [&mut r, &mut qx, &mut qy, &mut qz] {
            // Only a grown tail is written here; the rows below write every value.
            v.truncate(len);
            v.resize(len, 0.0);
        }
        r.par_chunks_mut(stride)
            .zip(qx.par_chunks_mut(stride))
            .zip(qy.par_chunks_mut(stride))
            .zip(qz.par_chunks_mut(stride))
            .enumerate()
            .for_each(|(row, (((r, qx), qy), qz))| {
                let cells = &img.cells[row * img.cols..(row + 1) * img.cols];
                for p in 0..stride {
                    let c = p as isize - pad as isize;
                    let c = if (0..img.cols as isize).contains(&c) {
                        Some(c as usize)
                    } else if img.wrap && c >= -(pad as isize) && c < (img.cols + pad) as isize {
                        Some(c.rem_euclid(img.cols as isize) as usize)
                    } else {
                        None
                    };
                    // NaN range and zero offsets where no point is (padding, empty cells).
                    match c.map(|c| cells[c]).filter(|&j| j != EMPTY) {
                        Some(j) => {
                            let j = j as usize;
                            r[p] = beams.ranges[j];
                            [qx[p], qy[p], qz[p]] = q[j];
                        }
                        None => {
                            r[p] = f32::NAN;
                            [qx[p], qy[p], qz[p]] = [0.0; 3];
                        }
                    }
                }
            });
        Padded {
            stride,
            pad,
            r,
            q: [qx, qy, qz],
        }
    }

    /// The buffers back, for the next frame.
    fn into_buffers(self) -> [Vec<f32>; 4] {
        let [qx, qy, qz] = self.q;
        [self.r, qx, qy, qz]
    }
}

/// The feature rows (`N_FEATURES` each) of the points that own their cell, written into
/// `out` (`n × N_FEATURES`, point order); other rows are left as they are. `q`: every
/// point's sensor offset (`features::sensor_offsets`); `window`: the full window's size.
/// Returns `false`, writing nothing, where `path` does not run on this CPU or is
/// [`FeaturePath::Portable`] (the caller's point-by-point pass is that path).
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
pub(super) fn image_features(
    path: FeaturePath,
    beams: &Beams,
    q: &[[f32; 3]],
    img: &ImageView<'_>,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    window: usize,
    out: &mut [f32],
) -> bool {
    let mut bufs = Default::default();
    image_features_with(
        path, beams, q, img, noise, cfg, window, out, &mut bufs, None,
    )
    .is_some()
}

/// `image_features` (the test entry) with the padded image in `bufs` (reused from call to
/// call; every value rewritten), one image row per task. With `extra` (per image row, the
/// feature 2 of the row's points outside the pass that have a cross fit), also feature 7
/// of the pass's points: the median of feature 2 over each row's points with a cross fit
/// (as `features::row_bias`), taken while the row is in cache; returns the medians per
/// row (empty without `extra`), `None` where the pass did not run.
#[allow(clippy::too_many_arguments)]
fn image_features_with(
    path: FeaturePath,
    beams: &Beams,
    q: &[[f32; 3]],
    img: &ImageView<'_>,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    window: usize,
    out: &mut [f32],
    bufs: &mut [Vec<f32>; 4],
    extra: Option<&[Vec<f32>]>,
) -> Option<Vec<f32>> {
    assert_eq!(out.len(), beams.ranges.len() * N_FEATURES);
    if path == FeaturePath::Portable
        || !path.available()
        || img.n_rows == 0
        || img.cols == 0
        || img.cells.len() < img.n_rows * img.cols
    {
        return None;
    }
    let pd = Padded::new(beams, q, img, N, std::mem::take(bufs));
    let ctx = Ctx {
        pd: &pd,
        img,
        beams,
        noise,
        cfg,
        window,
        out: OutRows(out.as_mut_ptr()),
    };
    let med: Vec<f32> = (0..img.n_rows)
        .into_par_iter()
        .map_init(Vec::new, |vals: &mut Vec<f32>, row| {
            vals.clear();
            for c0 in (0..img.cols).step_by(N) {
                match path {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: `path.available()` checked the CPU features above.
                    FeaturePath::Avx2 => unsafe { block_avx2(&ctx, row, c0, vals) },
                    _ => unreachable!("the portable path runs point by point"),
                }
            }
            let extra = extra?;
            vals.extend_from_slice(extra.get(row).map_or(&[][..], |v| &v[..]));
            // The value at sorted position len / 2 by `total_cmp` (which orders every bit
            // pattern), whatever the order the values came in.
            let m = if vals.is_empty() {
                0.0
            } else {
                let m = vals.len() / 2;
                *vals.select_nth_unstable_by(m, f32::total_cmp).1
            };
            for &j in &img.cells[row * img.cols..(row + 1) * img.cols] {
                if j != EMPTY {
                    // SAFETY: `j` owns this cell of this row, which only this task
                    // visits (see `OutRows`); `j < n`.
                    unsafe { *ctx.out.0.add(j as usize * N_FEATURES + 7) = m };
                }
            }
            Some(m)
        })
        .collect::<Vec<Option<f32>>>()
        .into_iter()
        .flatten()
        .collect();
    *bufs = pd.into_buffers();
    Some(med)
}

/// The output rows, written from several threads: each point that owns a cell is written
/// by the one task holding that cell's image row (its block, then its feature 7), and no
/// other point is written.
#[derive(Clone, Copy)]
struct OutRows(*mut f32);
// SAFETY: writes through the pointer go to disjoint rows (see `OutRows`), and the slice it
// came from outlives the parallel loop that uses it.
unsafe impl Send for OutRows {}
unsafe impl Sync for OutRows {}

struct Ctx<'a> {
    pd: &'a Padded,
    img: &'a ImageView<'a>,
    beams: &'a Beams,
    noise: &'a NoiseProfile,
    cfg: &'a NeighbourhoodConfig,
    window: usize,
    out: OutRows,
}

/// Lanes per block.
const N: usize = 8;

/// Per-lane sums of a block.
#[cfg(target_arch = "x86_64")]
struct Sums {
    used: __m256,
    rejected: __m256,
    near: __m256,
    left: __m256,
    right: __m256,
    /// Beam-frame plane sums of the own row (within ±half_cols) and of the other rows: n,
    /// Σx, Σy, Σx², Σxy, Σy², Σs, Σxs, Σys, Σs² ([`PlaneSums`]' order).
    own: [__m256; 10],
    cross: [__m256; 10],
    /// Row bands: Σxᵏ (5), Σxᵏy (3), Σy².
    band: [[__m256; 9]; 3],
}

/// 8 values from the start of `v` (panics if shorter).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
fn ld(v: &[f32]) -> __m256 {
    let v = &v[..N];
    // SAFETY: `v` holds 8 values.
    unsafe { _mm256_loadu_ps(v.as_ptr()) }
}

/// The lanes as an array.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
fn to_array(v: __m256) -> [f32; N] {
    let mut out = [0f32; N];
    // SAFETY: `out` holds 8 values.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
    out
}

/// The block of cells `c0..c0 + 8` of `row`, in AVX2 registers. Every operation is exact
/// (IEEE add, sub, mul; bitwise masks; no FMA), in the order of `features::grid_features`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn block_avx2(ctx: &Ctx<'_>, row: usize, c0: usize, cross2: &mut Vec<f32>) {
    let (img, pd, beams) = (ctx.img, ctx.pd, ctx.beams);
    let mut point = [u32::MAX; N];
    let mut ri = [f32::NAN; N];
    let mut sigma = [1f32; N];
    let mut edge = [f32::NAN; N];
    // Per lane: the beam's transverse axes e1, e2 and its direction u (3 × 3 rows).
    let mut frame = [[0f32; N]; 9];
    let mut any = false;
    for k in 0..N {
        let c = c0 + k;
        if c >= img.cols {
            break;
        }
        let j = img.cells[row * img.cols + c];
        if j == EMPTY {
            continue;
        }
        let r = beams.ranges[j as usize];
        let s = ctx.noise.at(r).max(f32::MIN_POSITIVE);
        point[k] = j;
        ri[k] = r;
        sigma[k] = s;
        let u = beams.dirs[j as usize];
        let (e1, e2) = transverse_axes(u);
        for (a, v) in [e1, e2, u].into_iter().enumerate() {
            for b in 0..3 {
                frame[3 * a + b][k] = v[b];
            }
        }
        edge[k] = (ctx.cfg.edge_sigmas * s).max(ctx.cfg.edge_fraction * r);
        any = true;
    }
    if !any {
        return;
    }
    let sums = {
        let own_at = row * pd.stride + pd.pad + c0;
        let ri_v = ld(&ri);
        let qi = [
            ld(&pd.q[0][own_at..]),
            ld(&pd.q[1][own_at..]),
            ld(&pd.q[2][own_at..]),
        ];
        let mut fr = [_mm256_setzero_ps(); 9];
        for (v, e) in fr.iter_mut().zip(&frame) {
            *v = ld(e);
        }
        let edge_v = ld(&edge);
        let zero = _mm256_setzero_ps();
        let one = _mm256_set1_ps(1.0);
        let sign = _mm256_set1_ps(-0.0);
        let nan = _mm256_set1_ps(f32::NAN);
        let mut acc = Sums {
            used: zero,
            rejected: zero,
            near: zero,
            left: nan,
            right: nan,
            own: [zero; 10],
            cross: [zero; 10],
            band: [[zero; 9]; 3],
        };
        let (r0, n_rows) = (row as i32, img.n_rows as i32);
        for dr in (-img.hr).max(-r0)..=img.hr.min(n_rows - 1 - r0) {
            let half = if dr == 0 { img.hcr } else { img.hc };
            let base = (r0 + dr) as usize * pd.stride + pd.pad + c0;
            for dc in -half..=half {
                if dr == 0 && dc == 0 {
                    continue;
                }
                let o = (base as isize + dc as isize) as usize;
                let rn = ld(&pd.r[o..]);
                let y = _mm256_sub_ps(rn, ri_v);
                // Inside the depth-edge threshold; an empty cell's range is NaN: neither
                // inside nor rejected.
                let mask = _mm256_cmp_ps::<_CMP_LE_OQ>(_mm256_andnot_ps(sign, y), edge_v);
                let occupied = _mm256_cmp_ps::<_CMP_ORD_Q>(rn, rn);
                let rejected = _mm256_and_ps(_mm256_andnot_ps(mask, occupied), one);
                acc.rejected = _mm256_add_ps(acc.rejected, rejected);
                let used = _mm256_and_ps(mask, one);
                let y = _mm256_and_ps(mask, y);
                acc.used = _mm256_add_ps(acc.used, used);
                acc.near = _mm256_add_ps(acc.near, y);
                let own = dr == 0 && dc.abs() <= img.hc;
                if dr != 0 || own {
                    let w0 = _mm256_and_ps(mask, _mm256_sub_ps(ld(&pd.q[0][o..]), qi[0]));
                    let w1 = _mm256_and_ps(mask, _mm256_sub_ps(ld(&pd.q[1][o..]), qi[1]));
                    let w2 = _mm256_and_ps(mask, _mm256_sub_ps(ld(&pd.q[2][o..]), qi[2]));
                    // Beam-frame coordinates, as `features::beam_offset` (written out: a
                    // closure would not inherit this function's target features).
                    let x = _mm256_add_ps(
                        _mm256_add_ps(_mm256_mul_ps(w0, fr[0]), _mm256_mul_ps(w1, fr[1])),
                        _mm256_mul_ps(w2, fr[2]),
                    );
                    let yt = _mm256_add_ps(
                        _mm256_add_ps(_mm256_mul_ps(w0, fr[3]), _mm256_mul_ps(w1, fr[4])),
                        _mm256_mul_ps(w2, fr[5]),
                    );
                    let sd = _mm256_add_ps(
                        _mm256_add_ps(_mm256_mul_ps(w0, fr[6]), _mm256_mul_ps(w1, fr[7])),
                        _mm256_mul_ps(w2, fr[8]),
                    );
                    let m = if dr != 0 {
                        &mut acc.cross
                    } else {
                        &mut acc.own
                    };
                    let terms = [
                        used,
                        x,
                        yt,
                        _mm256_mul_ps(x, x),
                        _mm256_mul_ps(x, yt),
                        _mm256_mul_ps(yt, yt),
                        sd,
                        _mm256_mul_ps(x, sd),
                        _mm256_mul_ps(yt, sd),
                        _mm256_mul_ps(sd, sd),
                    ];
                    for (m, t) in m.iter_mut().zip(terms) {
                        *m = _mm256_add_ps(*m, t);
                    }
                }
                if dr == 0 {
                    let b = match dc.unsigned_abs() {
                        0..=1 => 0,
                        2..=3 => 1,
                        _ => 2,
                    };
                    let x = dc as f32;
                    let x2 = x * x;
                    let terms = [
                        used,
                        _mm256_and_ps(mask, _mm256_set1_ps(x)),
                        _mm256_and_ps(mask, _mm256_set1_ps(x2)),
                        _mm256_and_ps(mask, _mm256_set1_ps(x2 * x)),
                        _mm256_and_ps(mask, _mm256_set1_ps(x2 * x2)),
                        y,
                        _mm256_mul_ps(_mm256_set1_ps(x), y),
                        _mm256_mul_ps(_mm256_set1_ps(x2), y),
                        _mm256_mul_ps(y, y),
                    ];
                    for (m, t) in acc.band[b].iter_mut().zip(terms) {
                        *m = _mm256_add_ps(*m, t);
                    }
                    if dc == -1 {
                        acc.left = _mm256_blendv_ps(acc.left, y, mask);
                    } else if dc == 1 {
                        acc.right = _mm256_blendv_ps(acc.right, y, mask);
                    }
                }
            }
        }
        acc
    };
    // Bands into rows (±1, ±3, ±8) and own-row plane samples onto the other rows', as
    // `WindowSums::fit_inputs` adds them.
    let mut rows = sums.band;
    let mut all = sums.own;
    for e in 0..9 {
        rows[1][e] = _mm256_add_ps(rows[0][e], rows[1][e]);
        rows[2][e] = _mm256_add_ps(rows[1][e], rows[2][e]);
    }
    for e in 0..10 {
        all[e] = _mm256_add_ps(all[e], sums.cross[e]);
    }
    let (mut all_a, mut cross) = ([[0f32; N]; 10], [[0f32; N]; 10]);
    for e in 0..10 {
        all_a[e] = to_array(all[e]);
        cross[e] = to_array(sums.cross[e]);
    }
    let mut band = [[[0f32; N]; 9]; 3];
    for b in 0..3 {
        for e in 0..9 {
            band[b][e] = to_array(rows[b][e]);
        }
    }
    let (used, rejected, near) = (
        to_array(sums.used),
        to_array(sums.rejected),
        to_array(sums.near),
    );
    let (left, right) = (to_array(sums.left), to_array(sums.right));
    // The fits of all 8 lanes, 4 at a time in f64 registers.
    let mut fits = [Fitted::default(); N];
    let sigma_v = ld(&sigma);
    fits[..4].copy_from_slice(&fits4::<0>(&rows, &all, &sums.cross, sigma_v));
    fits[4..].copy_from_slice(&fits4::<1>(&rows, &all, &sums.cross, sigma_v));
    for k in 0..N {
        if point[k] == u32::MAX {
            continue;
        }
        let plane = |m: &[[f32; N]; 10]| PlaneSums {
            m: [m[0][k], m[1][k], m[2][k], m[3][k], m[4][k], m[5][k]],
            t: [m[6][k], m[7][k], m[8][k]],
            ss: m[9][k],
        };
        let row = |b: &[[f32; N]; 9]| RowSums {
            s: [b[0][k], b[1][k], b[2][k], b[3][k], b[4][k]],
            t: [b[5][k], b[6][k], b[7][k]],
            yy: b[8][k],
        };
        let inputs = FitInputs {
            rows: [row(&band[0]), row(&band[1]), row(&band[2])],
            all: plane(&all_a),
            cross: plane(&cross),
            near_sum: near[k],
            used: used[k],
            rejected: rejected[k],
            left: left[k],
            right: right[k],
        };
        let i = point[k] as usize;
        let mut f = [0f32; N_FEATURES];
        finish_with_fits(&fits[k], &inputs, ri[k], sigma[k], ctx.window, &mut f);
        if f[13] > 0.0 {
            cross2.push(f[2]);
        }
        // SAFETY: point `i` owns cell (row, c0 + k), which only this block visits, so no
        // other thread writes row `i`; `i < n` since cells hold point indices.
        unsafe {
            std::ptr::copy_nonoverlapping(f.as_ptr(), ctx.out.0.add(i * N_FEATURES), N_FEATURES);
        }
    }
}

/// Lanes `4·H..4·H + 4` of `v` in f64.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
fn half<const H: i32>(v: __m256) -> __m256d {
    _mm256_cvtps_pd(_mm256_extractf128_ps::<H>(v))
}

/// The 4 lanes of `v`.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
fn lanes(v: __m256d) -> [f64; 4] {
    let mut out = [0f64; 4];
    // SAFETY: `out` holds 4 values.
    unsafe { _mm256_storeu_pd(out.as_mut_ptr(), v) };
    out
}

/// `v.max(0.0)` lane by lane, as the one-point fits take it (scalar `f64::max`, so the
/// same result for NaN and signed zeros).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
fn max0(v: __m256d) -> __m256d {
    let l = lanes(v).map(|x| x.max(0.0));
    // SAFETY: `l` holds 4 values.
    unsafe { _mm256_loadu_pd(l.as_ptr()) }
}

/// The fits of lanes `4·H..4·H + 4` of a block ([`Fitted::of`]: the same f64 operations
/// in the same order on each lane, no FMA, so the same bits), from the lanes' row sums
/// (±1, ±3, ±`half_cols_row`; [`RowSums`]' order), plane sums of the whole window and of
/// the other rows ([`PlaneSums`]' order) and range noise.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fits4<const H: i32>(
    rows: &[[__m256; 9]; 3],
    all: &[__m256; 10],
    cross: &[__m256; 10],
    sigma: __m256,
) -> [Fitted; 4] {
    let one = _mm256_set1_pd(1.0);
    let sign = _mm256_set1_pd(-0.0);
    let (add, sub, mul, div) = (
        |a, b| _mm256_add_pd(a, b),
        |a, b| _mm256_sub_pd(a, b),
        |a, b| _mm256_mul_pd(a, b),
        |a, b| _mm256_div_pd(a, b),
    );
    let abs = |a| _mm256_andnot_pd(sign, a);
    let gt = |a, b: f64| _mm256_cmp_pd::<_CMP_GT_OQ>(a, _mm256_set1_pd(b));
    let ge = |a, b: f64| _mm256_cmp_pd::<_CMP_GE_OQ>(a, _mm256_set1_pd(b));
    let inv = div(one, half::<H>(sigma));
    // (v / σ) as f32, lane by lane.
    let scaled = |v| {
        let mut out = [0f32; 4];
        // SAFETY: `out` holds 4 values.
        unsafe { _mm_storeu_ps(out.as_mut_ptr(), _mm256_cvtpd_ps(mul(v, inv))) };
        out
    };
    let mask = |m: __m256d| lanes(m).map(|v| v.to_bits() != 0);
    // Plane fits (`PlaneSums::fit`): intercept, slopes, mean squared residual, and
    // whether the fit exists.
    let plane = |m: &[__m256; 10]| {
        let m = m.map(|v| half::<H>(v));
        let inv_n = div(one, m[0]);
        let (mx, my, ms) = (mul(m[1], inv_n), mul(m[2], inv_n), mul(m[6], inv_n));
        let cxx = sub(mul(m[3], inv_n), mul(mx, mx));
        let cxy = sub(mul(m[4], inv_n), mul(mx, my));
        let cyy = sub(mul(m[5], inv_n), mul(my, my));
        let cxs = sub(mul(m[7], inv_n), mul(mx, ms));
        let cys = sub(mul(m[8], inv_n), mul(my, ms));
        let css = sub(mul(m[9], inv_n), mul(ms, ms));
        let det = sub(mul(cxx, cyy), mul(cxy, cxy));
        let ok = _mm256_and_pd(ge(m[0], 3.0), gt(abs(det), 1e-9));
        let inv_det = div(one, det);
        let b = mul(sub(mul(cxs, cyy), mul(cys, cxy)), inv_det);
        let c = mul(sub(mul(cys, cxx), mul(cxs, cxy)), inv_det);
        let a = sub(sub(ms, mul(b, mx)), mul(c, my));
        let mse = sub(sub(css, mul(b, cxs)), mul(c, cys));
        (mask(ok), a, b, c, mse)
    };
    // Linear row fits (`RowSums::linear`): the intercept of lanes with ≥ 1 sample.
    let linear = |r: &[__m256d; 9]| {
        let [s0, s1, s2, t0, t1] = [r[0], r[1], r[2], r[5], r[6]];
        let det = sub(mul(s0, s2), mul(s1, s1));
        let fit = div(sub(mul(t0, s2), mul(s1, t1)), det);
        let v = _mm256_blendv_pd(div(t0, s0), fit, gt(abs(det), 1e-9));
        _mm256_blendv_pd(v, t0, _mm256_cmp_pd::<_CMP_EQ_OQ>(s0, one))
    };
    // Quadratic row fits (`RowSums::quadratic`, `solve_hankel3`): the coefficients and
    // whether they exist.
    let quadratic = |r: &[__m256d; 9]| {
        let [s0, s1, s2, s3, s4, t0, t1, t2] = [r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7]];
        let c00 = sub(mul(s2, s4), mul(s3, s3));
        let c01 = sub(mul(s2, s3), mul(s1, s4));
        let c02 = sub(mul(s1, s3), mul(s2, s2));
        let c11 = sub(mul(s0, s4), mul(s2, s2));
        let c12 = sub(mul(s1, s2), mul(s0, s3));
        let c22 = sub(mul(s0, s2), mul(s1, s1));
        let det = add(add(mul(s0, c00), mul(s1, c01)), mul(s2, c02));
        let big = _mm256_max_pd(abs(s0), one);
        let scale = mul(mul(big, big), big);
        let ok = _mm256_and_pd(
            ge(s0, 4.0),
            _mm256_cmp_pd::<_CMP_GT_OQ>(abs(det), mul(_mm256_set1_pd(1e-9), scale)),
        );
        let inv = div(one, det);
        let coef = |a, b, c| mul(add(add(mul(a, t0), mul(b, t1)), mul(c, t2)), inv);
        let c = [
            coef(c00, c01, c02),
            coef(c01, c11, c12),
            coef(c02, c12, c22),
        ];
        (mask(ok), c)
    };
    let row = |b: &[__m256; 9]| b.map(|v| half::<H>(v));
    let (row1, row3, row8) = (row(&rows[0]), row(&rows[1]), row(&rows[2]));
    let (all_ok, a, b, c, mse) = plane(all);
    let rms = _mm256_sqrt_pd(max0(mse));
    let grad = lanes(_mm256_sqrt_pd(add(mul(b, b), mul(c, c))));
    let (all_a, all_rms) = (scaled(a), scaled(rms));
    let (cross_ok, cross_a, _, _, _) = plane(cross);
    let cross_a = scaled(cross_a);
    let used = |r: &[__m256d; 9], k: f64| mask(ge(r[0], k));
    let (r1_ok, r3_ok, r8_ok) = (used(&row1, 1.0), used(&row3, 2.0), used(&row8, 2.0));
    let (r1, r3, r8) = (
        scaled(linear(&row1)),
        scaled(linear(&row3)),
        scaled(linear(&row8)),
    );
    let (q3_ok, q3) = quadratic(&row3);
    let q3 = scaled(q3[0]);
    let (q8_ok, q8) = quadratic(&row8);
    let t = [row8[5], row8[6], row8[7]];
    let rss = max0(sub(
        sub(sub(row8[8], mul(q8[0], t[0])), mul(q8[1], t[1])),
        mul(q8[2], t[2]),
    ));
    let q8_rms = scaled(_mm256_sqrt_pd(div(rss, row8[0])));
    let q8 = scaled(q8[0]);
    let mut out = [Fitted::default(); 4];
    for (k, o) in out.iter_mut().enumerate() {
        *o = Fitted {
            all: all_ok[k].then_some((all_a[k], all_rms[k], grad[k])),
            row3_linear: r3_ok[k].then_some(r3[k]),
            row3_quadratic: q3_ok[k].then_some(q3[k]),
            cross: cross_ok[k].then_some(cross_a[k]),
            row1_linear: r1_ok[k].then_some(r1[k]),
            row8_linear: r8_ok[k].then_some(r8[k]),
            row8_quadratic: q8_ok[k].then_some((q8[k], q8_rms[k])),
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::features::tests::{grid_features_reference, sweep};
    use super::super::features::{WindowSums, beam_offset, finish_grid_features};
    use super::*;
    use gpcd_core::geometry::GridPos;

    #[test]
    fn moment_features_equal_the_reference_pass() {
        // A 16-ring sweep with range noise, a foreground object (a depth edge) and empty
        // cells; wrapped and clipped windows.
        let (mut pts, pos) = sweep(16, 360, std::f64::consts::TAU);
        for (k, (p, g)) in pts.iter_mut().zip(&pos).enumerate() {
            let h =
                ((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as f32 / (1u64 << 24) as f32;
            let scale = if (100..140).contains(&g.col) {
                0.6
            } else {
                1.0
            };
            let grow = 1.0 + (h - 0.5) * 0.004 + 0.01 * (g.col as f32 * 0.05).sin();
            for c in p.iter_mut() {
                *c *= scale * grow;
            }
        }
        for wrap in [false, true] {
            let cfg = NeighbourhoodConfig {
                wrap,
                ..NeighbourhoodConfig::default()
            };
            let nb = Neighbourhoods::from_grid(&pos, wrap, &cfg);
            let beams = Beams::new(&pts, [0.0; 3]);
            let noise = NoiseProfile::estimate(&beams, &nb, &cfg);
            let all = features(&beams, &nb, &noise, &cfg);
            let (mut worst, mut fits, mut flipped) = (0f32, 0usize, 0usize);
            for i in 0..pts.len() {
                let mut got: [f32; N_FEATURES] = all[i * N_FEATURES..(i + 1) * N_FEATURES]
                    .try_into()
                    .unwrap();
                got[7] = 0.0; // the row median, computed after the per-point pass
                let mut want = [0f32; N_FEATURES];
                grid_features_reference(&beams, &nb, &noise, &cfg, i, &mut want);
                for k in [5, 6, 8, 9, 12] {
                    assert_eq!(got[k], want[k], "point {i} feature {k}");
                }
                // A fit over one other row only (the first and last rings) is nearly
                // degenerate; at the singularity threshold the centred and uncentred
                // solves may disagree on whether it exists.
                if got[13] != want[13] {
                    flipped += 1;
                    continue;
                }
                for k in 0..N_FEATURES {
                    worst = worst.max((got[k] - want[k]).abs());
                }
                fits += (want[13] > 0.0) as usize;
            }
            // Features are in units of σ: rounding differs, values do not.
            assert!(worst < 2e-3, "largest difference {worst} σ (wrap {wrap})");
            assert!(fits > pts.len() / 2, "only {fits} cross fits");
            assert!(
                flipped * 200 < pts.len(),
                "{flipped} cross fits flipped (wrap {wrap})"
            );
        }
    }

    #[test]
    fn every_cell_order_path_equals_the_point_by_point_pass() {
        let (mut pts, mut pos) = sweep(16, 360, std::f64::consts::TAU);
        for (k, p) in pts.iter_mut().enumerate() {
            let h =
                ((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as f32 / (1u64 << 24) as f32;
            let grow = 1.0 + (h - 0.5) * 0.004 + if k % 97 < 9 { -0.4 } else { 0.0 };
            for c in p.iter_mut() {
                *c *= grow;
            }
        }
        // A second point in an occupied cell, and a point without a cell.
        pts.push(pts[40]);
        pos.push(pos[40]);
        pts.push([3.0, 4.0, 0.5]);
        pos.push(GridPos::NONE);
        // The sweep default, wrapped and clipped, and a camera-like wider window.
        let camera = NeighbourhoodConfig {
            half_rows: 2,
            half_cols: 4,
            half_cols_row: 6,
            wrap: false,
            ..NeighbourhoodConfig::default()
        };
        for (wrap, cfg) in [
            (
                false,
                NeighbourhoodConfig {
                    wrap: false,
                    ..NeighbourhoodConfig::default()
                },
            ),
            (true, NeighbourhoodConfig::default()),
            (false, camera),
        ] {
            let nb = Neighbourhoods::from_grid(&pos, wrap, &cfg);
            let beams = Beams::new(&pts, [0.0; 3]);
            let noise = NoiseProfile::estimate(&beams, &nb, &cfg);
            let q = sensor_offsets(&beams);
            let img = nb.image().unwrap();
            let mut want = vec![0f32; pts.len() * N_FEATURES];
            for (i, f) in want.chunks_mut(N_FEATURES).enumerate() {
                grid_features(&beams, &q, &nb, &noise, &cfg, i, f);
            }
            let owners = (0..pts.len()).filter(|&i| img.owns_cell(i)).count();
            assert_eq!(owners, pts.len() - 2);
            use FeaturePath;
            let mut portable = vec![0f32; pts.len() * N_FEATURES];
            assert!(!image_features(
                FeaturePath::Portable,
                &beams,
                &q,
                &img,
                &noise,
                &cfg,
                nb.window,
                &mut portable
            ));
            assert!(portable.iter().all(|&v| v == 0.0));
            if FeaturePath::Avx2.available() {
                let mut got = vec![0f32; pts.len() * N_FEATURES];
                assert!(image_features(
                    FeaturePath::Avx2,
                    &beams,
                    &q,
                    &img,
                    &noise,
                    &cfg,
                    nb.window,
                    &mut got,
                ));
                for i in 0..pts.len() {
                    let (g, w) = (
                        &got[i * N_FEATURES..(i + 1) * N_FEATURES],
                        &want[i * N_FEATURES..(i + 1) * N_FEATURES],
                    );
                    if img.owns_cell(i) {
                        let same = g.iter().zip(w).all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "avx2 path, point {i}, wrap {wrap}: {g:?} vs {w:?}");
                    } else {
                        assert!(g.iter().all(|&v| v == 0.0), "non-owner {i} written");
                    }
                }
            } else {
                eprintln!("skipping the avx2 path: not on this CPU");
            }
            // Every path's full pass (with feature 7) gives the same bits.
            let full = features_on(FeaturePath::Portable, &beams, &nb, &noise, &cfg);
            let detected = features(&beams, &nb, &noise, &cfg);
            assert!(
                full.iter()
                    .zip(&detected)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
            // The full pass (cell order + the two other points) equals point by point.
            let all = features(&beams, &nb, &noise, &cfg);
            for (i, (g, w)) in all
                .chunks(N_FEATURES)
                .zip(want.chunks(N_FEATURES))
                .enumerate()
            {
                for k in (0..N_FEATURES).filter(|&k| k != 7) {
                    assert_eq!(g[k].to_bits(), w[k].to_bits(), "point {i} feature {k}");
                }
            }
        }
    }

    #[test]
    fn reused_scratch_gives_the_bits_of_a_fresh_pass() {
        // A larger frame first (so the scratch holds stale rows, offsets and padding), then
        // a smaller one with a second point in a cell and a point without one; k-NN too.
        let (big, big_pos) = sweep(16, 400, std::f64::consts::TAU);
        let (mut pts, mut pos) = sweep(12, 300, std::f64::consts::TAU);
        for (k, p) in pts.iter_mut().enumerate() {
            let h =
                ((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as f32 / (1u64 << 24) as f32;
            let grow = 1.0 + (h - 0.5) * 0.004 + if k % 89 < 7 { -0.4 } else { 0.0 };
            p.iter_mut().for_each(|c| *c *= grow);
        }
        pts.push(pts[33]);
        pos.push(pos[33]);
        pts.push([3.0, 4.0, 0.5]);
        pos.push(GridPos::NONE);
        // Every element of one point's row must come back (the last 20 values).
        let same = |a: &[f32], b: &[f32]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
        };
        let mut compared = 0;
        for path in [FeaturePath::Avx2, FeaturePath::Portable] {
            if !path.available() {
                eprintln!("skipping {}: not on this CPU", path.name());
                continue;
            }
            for wrap in [true, false] {
                let cfg = NeighbourhoodConfig {
                    wrap,
                    ..NeighbourhoodConfig::default()
                };
                let mut scratch = FeatureScratch::default();
                let nb_big = Neighbourhoods::from_grid(&big_pos, wrap, &cfg);
                let beams_big = Beams::new(&big, [0.0; 3]);
                let noise_big = NoiseProfile::estimate(&beams_big, &nb_big, &cfg);
                features_into(path, &beams_big, &nb_big, &noise_big, &cfg, &mut scratch);
                assert!(same(
                    &scratch.out,
                    &features_on(path, &beams_big, &nb_big, &noise_big, &cfg)
                ));
                // Garbage where stale values were.
                scratch.out.iter_mut().for_each(|v| *v = f32::NAN);
                for b in &mut scratch.padded {
                    b.iter_mut().for_each(|v| *v = 7.5);
                }
                let nb = Neighbourhoods::from_grid(&pos, wrap, &cfg);
                let beams = Beams::new(&pts, [0.0; 3]);
                let noise = NoiseProfile::estimate(&beams, &nb, &cfg);
                features_into(path, &beams, &nb, &noise, &cfg, &mut scratch);
                let fresh = features_on(path, &beams, &nb, &noise, &cfg);
                assert!(fresh.iter().any(|&v| v != 0.0));
                assert!(same(&scratch.out, &fresh), "{} wrap {wrap}", path.name());
                compared += 1;
            }
        }
        // k-NN neighbourhoods after a range image.
        let cfg = NeighbourhoodConfig::default();
        let mut scratch = FeatureScratch::default();
        let nb = Neighbourhoods::from_grid(&big_pos, true, &cfg);
        let beams = Beams::new(&big, [0.0; 3]);
        let noise = NoiseProfile::estimate(&beams, &nb, &cfg);
        features_into(
            FeaturePath::detect(),
            &beams,
            &nb,
            &noise,
            &cfg,
            &mut scratch,
        );
        let knn_pts = &pts[..2000];
        let nb = Neighbourhoods::from_knn(knn_pts, &cfg);
        let beams = Beams::new(knn_pts, [0.0; 3]);
        let noise = NoiseProfile::estimate(&beams, &nb, &cfg);
        features_into(
            FeaturePath::detect(),
            &beams,
            &nb,
            &noise,
            &cfg,
            &mut scratch,
        );
        let fresh = features_on(FeaturePath::detect(), &beams, &nb, &noise, &cfg);
        assert!(same(&scratch.out, &fresh), "k-NN");
        assert!(compared >= 2, "{compared} paths compared");
    }

    #[test]
    fn the_four_lane_fits_equal_the_one_point_fits() {
        if !FeaturePath::Avx2.available() {
            eprintln!("skipping the avx2 fits: not on this CPU");
            return;
        }
        let mut state = 5u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut compared, mut fitted) = (0, 0);
        for trial in 0..400 {
            let mut inputs = [FitInputs::default(); N];
            let mut sigma = [0f32; N];
            for (lane, acc) in inputs.iter_mut().enumerate() {
                sigma[lane] = (0.005 + 0.05 * next()) as f32;
                // 0–9 samples per fit (none, one, too few, enough); a fit's samples all at
                // one column or on one line now and then (degenerate).
                let count = |u: f64| (u * 10.0) as usize;
                let degenerate = (trial + lane) % 5 == 0;
                for b in 0..3 {
                    for _ in 0..count(next()) {
                        let x = if degenerate {
                            2.0
                        } else {
                            (next() * 16.0 - 8.0).round()
                        };
                        acc.rows[b].add(x as f32, ((next() - 0.5) * 0.1) as f32);
                    }
                }
                for plane in [&mut acc.all, &mut acc.cross] {
                    for _ in 0..count(next()) {
                        let x = (next() - 0.5) * 0.4;
                        let y = if degenerate {
                            2.0 * x
                        } else {
                            (next() - 0.5) * 0.4
                        };
                        let s = 0.3 * x - 0.2 * y + (next() - 0.5) * 0.05;
                        plane.add(x as f32, y as f32, s as f32);
                    }
                }
            }
            let v = |f: &dyn Fn(usize) -> f32| {
                let a: [f32; N] = std::array::from_fn(f);
                // SAFETY: AVX2 is available (checked above).
                unsafe { ld(&a) }
            };
            let rows: [[__m256; 9]; 3] = std::array::from_fn(|b| {
                std::array::from_fn(|e| {
                    v(&|k| {
                        let r = &inputs[k].rows[b];
                        [
                            r.s[0], r.s[1], r.s[2], r.s[3], r.s[4], r.t[0], r.t[1], r.t[2], r.yy,
                        ][e]
                    })
                })
            });
            let plane = |p: &dyn Fn(usize) -> PlaneSums| -> [__m256; 10] {
                std::array::from_fn(|e| {
                    v(&|k| {
                        let q = p(k);
                        [
                            q.m[0], q.m[1], q.m[2], q.m[3], q.m[4], q.m[5], q.t[0], q.t[1], q.t[2],
                            q.ss,
                        ][e]
                    })
                })
            };
            let all = plane(&|k| inputs[k].all);
            let cross = plane(&|k| inputs[k].cross);
            let sv = v(&|k| sigma[k]);
            // SAFETY: AVX2 is available (checked above).
            let got = unsafe {
                let (lo, hi) = (
                    fits4::<0>(&rows, &all, &cross, sv),
                    fits4::<1>(&rows, &all, &cross, sv),
                );
                [lo, hi].concat()
            };
            for k in 0..N {
                let want = Fitted::of(&inputs[k], sigma[k]);
                // Debug output tells every value apart (signed zeros too).
                assert_eq!(
                    format!("{:?}", got[k]),
                    format!("{want:?}"),
                    "trial {trial} lane {k}"
                );
                compared += 1;
                fitted += want.all.is_some() as usize + want.row8_quadratic.is_some() as usize;
            }
        }
        assert!(fitted > compared / 2, "{fitted} fits in {compared} lanes");
    }

    /// Timing aid, not a check: `cargo test --release -p gpcd-model --lib
    /// feature_pass_timing -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn feature_pass_timing() {
        let (mut pts, pos) = sweep(64, 2048, std::f64::consts::TAU);
        for (k, p) in pts.iter_mut().enumerate() {
            let h =
                ((k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as f32 / (1u64 << 24) as f32;
            for c in p.iter_mut() {
                *c *= 1.0 + (h - 0.5) * 0.004;
            }
        }
        let cfg = NeighbourhoodConfig::default();
        let nb = Neighbourhoods::from_grid(&pos, true, &cfg);
        let beams = Beams::new(&pts, [0.0; 3]);
        let noise = NoiseProfile::estimate(&beams, &nb, &cfg);
        let q = sensor_offsets(&beams);
        let img = nb.image().unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let mut out = vec![0f32; pts.len() * N_FEATURES];
        // CPU time of this thread (ns on CPU, from the scheduler), so other load on the
        // machine does not count.
        let on_cpu = || -> f64 {
            let s = std::fs::read_to_string("/proc/thread-self/schedstat").unwrap_or_default();
            s.split_whitespace()
                .next()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0.0)
        };
        let time = |f: &mut dyn FnMut(&mut [f32])| {
            let mut best = f64::INFINITY;
            for _ in 0..7 {
                let mut o = vec![0f32; pts.len() * N_FEATURES];
                let t = on_cpu();
                f(&mut o);
                best = best.min(on_cpu() - t);
            }
            best * 1e-6
        };
        pool.install(|| {
            let reference = time(&mut |o| {
                for (i, f) in o.chunks_mut(N_FEATURES).enumerate() {
                    grid_features_reference(&beams, &nb, &noise, &cfg, i, f);
                }
            });
            let point = time(&mut |o| {
                for (i, f) in o.chunks_mut(N_FEATURES).enumerate() {
                    grid_features(&beams, &q, &nb, &noise, &cfg, i, f);
                }
            });
            let mut paths = String::new();
            if FeaturePath::Avx2.available() {
                let t = time(&mut |o| {
                    image_features(
                        FeaturePath::Avx2,
                        &beams,
                        &q,
                        &img,
                        &noise,
                        &cfg,
                        nb.window,
                        o,
                    );
                });
                paths += &format!(" avx2 cell order {t:.1} ms");
            }
            // The fits alone: one point's window sums, finished n times.
            let mut acc = WindowSums::default();
            let (r0, u0) = (beams.ranges[5000], beams.dirs[5000]);
            nb.visit_image(5000, true, |j, dr, dc| {
                let y = beams.ranges[j as usize] - r0;
                let w = [
                    q[j as usize][0] - q[5000][0],
                    q[j as usize][1] - q[5000][1],
                    q[j as usize][2] - q[5000][2],
                ];
                let [x, yt, sd] = beam_offset(u0, transverse_axes(u0), w);
                if dr == 0 {
                    acc.band[(dc.unsigned_abs() as usize / 2).min(2)].add(dc as f32, y);
                    acc.own.add(x, yt, sd);
                } else {
                    acc.cross.add(x, yt, sd);
                }
                acc.used += 1.0;
            });
            let fin = time(&mut |o| {
                for f in o.chunks_mut(N_FEATURES) {
                    finish_grid_features(std::hint::black_box(&acc.fit_inputs()), r0, 0.01, nb.window, f);
                }
            });
            paths += &format!(" finish only {fin:.1} ms");
            out[0] = 1.0;
            eprintln!(
                "{} points, 1 thread, CPU time, best of 7: reference {reference:.1} ms, point by point {point:.1} ms,{paths}",
                pts.len()
            );
        });
    }
}
