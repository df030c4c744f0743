//! The range-image feature pass in cell order: 8 neighbouring cells of one row at a time,
//! one AVX2 lane per cell.
//!
//! Ranges and sensor offsets are copied once per pass into a padded, cell-ordered image
//! ([`Padded`]: NaN range for an empty cell, the seam's columns repeated on both sides of a
//! full sweep), so the neighbours at one window offset of 8 adjacent cells are 8
//! contiguous values: no gathers and no per-neighbour branches. Each lane adds the same
//! terms in the same order as the one-point-at-a-time pass (`features::grid_features`, the
//! portable path), a masked-out neighbour adding exact zeros (no fused multiply-adds, no
//! reassociation), and both finish with the same fits, so the two give bit-identical
//! features.

use super::features::{
    Beams, FitInputs, ImageView, N_FEATURES, NeighbourhoodConfig, NoiseProfile, PlaneSums, RowSums,
    finish_grid_features, transverse_axes,
};
use gpcd_core::geometry::range_image::EMPTY;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Which instantiation of the cell-order kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeaturePath {
    /// 8 lanes in AVX2 registers (also what AVX-512 CPUs run: the pass is bound by its
    /// per-point fits, not by the lane count).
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
    fn new(beams: &Beams, q: &[[f32; 3]], img: &ImageView<'_>, lanes: usize) -> Padded {
        let pad = img.hcr.max(img.hc).max(0) as usize;
        let stride = img.cols + 2 * pad + lanes;
        let len = img.n_rows * stride;
        let mut r = vec![f32::NAN; len];
        let mut qs = [vec![0f32; len], vec![0f32; len], vec![0f32; len]];
        let [qx, qy, qz] = &mut qs;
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
                        c as usize
                    } else if img.wrap && c >= -(pad as isize) && c < (img.cols + pad) as isize {
                        c.rem_euclid(img.cols as isize) as usize
                    } else {
                        continue;
                    };
                    let j = cells[c];
                    if j != EMPTY {
                        let j = j as usize;
                        r[p] = beams.ranges[j];
                        [qx[p], qy[p], qz[p]] = q[j];
                    }
                }
            });
        Padded {
            stride,
            pad,
            r,
            q: qs,
        }
    }
}

/// The feature rows (`N_FEATURES` each) of the points that own their cell, written into
/// `out` (`n × N_FEATURES`, point order); other rows are left as they are. `q`: every
/// point's sensor offset (`features::sensor_offsets`); `window`: the full window's size.
/// Returns `false`, writing nothing, where `path` does not run on this CPU or is
/// [`FeaturePath::Portable`] (the caller's point-by-point pass is that path).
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
    assert_eq!(out.len(), beams.ranges.len() * N_FEATURES);
    if path == FeaturePath::Portable
        || !path.available()
        || img.n_rows == 0
        || img.cols == 0
        || img.cells.len() < img.n_rows * img.cols
    {
        return false;
    }
    let pd = Padded::new(beams, q, img, N);
    let ctx = Ctx {
        pd: &pd,
        img,
        beams,
        noise,
        cfg,
        window,
        out: OutRows(out.as_mut_ptr()),
    };
    let blocks_per_row = img.cols.div_ceil(N);
    (0..img.n_rows * blocks_per_row)
        .into_par_iter()
        .with_min_len(32)
        .for_each(|b| {
            let (row, c0) = (b / blocks_per_row, (b % blocks_per_row) * N);
            match path {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `path.available()` checked the CPU features above.
                FeaturePath::Avx2 => unsafe { block_avx2(&ctx, row, c0) },
                _ => unreachable!("the portable path runs point by point"),
            }
        });
    true
}

/// The output rows, written from several threads: each point that owns a cell is written
/// by the one block holding that cell, and no other point is written.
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
fn block_avx2(ctx: &Ctx<'_>, row: usize, c0: usize) {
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
        finish_grid_features(&inputs, ri[k], sigma[k], ctx.window, &mut f);
        // SAFETY: point `i` owns cell (row, c0 + k), which only this block visits, so no
        // other thread writes row `i`; `i < n` since cells hold point indices.
        unsafe {
            std::ptr::copy_nonoverlapping(f.as_ptr(), ctx.out.0.add(i * N_FEATURES), N_FEATURES);
        }
    }
}
