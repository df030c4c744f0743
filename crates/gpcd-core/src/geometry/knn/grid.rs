//! Exact k-NN on a uniform grid, of a point set among itself or of other queries among it
//! (the `k ≤ 64` path of [`super::knn_self`] and [`super::knn_among`]).
//!
//! The points are bucketed into cubic cells by a counting sort (O(n + cells)); each query
//! scans the 3 × 3 × 3 block of cells around its own, then whole shells of cells further
//! out, until its k-th squared distance is at most the squared distance to the unscanned
//! region (a query outside the grid's box keeps scanning shells until that holds). Up to 16
//! neighbours the running list of the best is an insertion list; above, each query selects
//! from its whole candidate block at once and inserts only the rare shell candidates.
//! The result is therefore exact: the same neighbours, with the same `f32` squared
//! distances, as a brute-force search (the order among equal distances may differ).
//!
//! The cell size is chosen from the data so that an occupied cell holds about `target`
//! points (a bounding-box volume guess, then corrected assuming surface-like sampling, the
//! common case here). Inputs the grid would serve badly — non-finite coordinates, or points
//! so clustered that the cells are overfull (a far outlier stretching the box, a cloud of
//! duplicates) — are refused (`None`) and the caller uses the k-d tree.

use crate::geometry::Point3;
use crate::util::order::{f32_from_key, f32_key};
use rayon::prelude::*;

/// Most neighbours a grid query keeps (larger `k` goes to the k-d tree). Up to 16 the top-k
/// is a running insertion list (AVX-512: one register; AVX2: one for up to 8, two for up to
/// 16; portable otherwise); above, a selection over the
/// candidate block ([`Select`]): 64-NN of a 35K-point street patch in 0.3× the k-d tree's
/// time on 2 AVX2 cores (BENCHMARKS.md, "k-NN for gpcd-fit on the grid").
pub(super) const MAX_K: usize = 64;

/// Above this many neighbours a query selects from its candidate block ([`Select`]) instead
/// of inserting candidates one by one ([`Best`]).
const INSERT_MAX_K: usize = 16;

/// The bucketed points.
pub(super) struct Grid {
    origin: [f32; 3],
    /// Reciprocal of the cell edge (1 / model units).
    inv: f32,
    /// Cell edge (model units).
    cell: f32,
    dims: [usize; 3],
    /// Per cell (x fastest), the first position (in cell order) of its points; `cells + 1` values.
    start: Vec<u32>,
    /// The points' coordinates in cell order, by axis (a candidate block copies whole runs).
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Input index of every position.
    ids: Vec<u32>,
    /// Slack (model units) subtracted from the distance to the unscanned region, covering
    /// rounding in the cell assignment.
    margin: f32,
}

impl Grid {
    /// Buckets `points` with about `target` points per occupied cell, or `None` when the
    /// input does not suit a uniform grid (see the module docs).
    pub(super) fn new(points: &[Point3], target: f32) -> Option<Grid> {
        let n = points.len();
        if n == 0 || n >= u32::MAX as usize {
            return None;
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in points {
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                return None;
            }
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let ext = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        let big = ext[0].max(ext[1]).max(ext[2]);
        let mag = (0..3).fold(0f32, |m, a| m.max(lo[a].abs()).max(hi[a].abs()));
        if mag > 1e18 {
            return None; // squared distances could overflow
        }
        let max_cells = 8 * n + 64;
        let mut cell = if big > 0.0 {
            // Volume guess, flat axes counted as 1e-3 of the largest extent.
            let vol: f64 = ext.iter().map(|&e| e.max(big * 1e-3) as f64).product();
            (vol * target as f64 / n as f64).cbrt() as f32
        } else {
            1.0
        };
        let mut counts: Vec<u32> = Vec::new();
        let mut dims = [1usize; 3];
        let mut keys = vec![0u32; n];
        // Two corrections of the guess: an occupied cell of a surface holds ∝ cell².
        for round in 0..3 {
            dims = Self::dims_for(&ext, &mut cell, max_cells);
            let inv = 1.0 / cell;
            let cells = dims[0] * dims[1] * dims[2];
            counts.clear();
            // One spare slot: `counts` becomes `start` (cells + 1 values) in place below.
            counts.reserve_exact(cells + 1);
            counts.resize(cells, 0);
            for (key, p) in keys.iter_mut().zip(points) {
                *key = Self::key(p, &lo, inv, &dims) as u32;
                counts[*key as usize] += 1;
            }
            if round == 2 || big == 0.0 {
                break;
            }
            let occupied = counts.iter().filter(|&&c| c > 0).count().max(1);
            let occ = n as f32 / occupied as f32;
            let f = (target / occ).sqrt().clamp(0.25, 4.0);
            if (0.8..1.25).contains(&f) {
                break;
            }
            cell *= f;
        }
        // Overfull cells make every query in them scan them: refuse.
        let load: u64 = counts.iter().map(|&c| c as u64 * c as u64).sum();
        if load > 16 * target as u64 * n as u64 + 4096 {
            return None;
        }
        // Counts → exclusive prefix sums (each cell's write cursor) → after the scatter each
        // cell's end; a leading 0 then makes them the cell starts. One cell array in all
        // (cells can be up to 8n: the memory that matters for big tiles).
        let mut start = counts;
        let mut acc = 0u32;
        for c in start.iter_mut() {
            let count = *c;
            *c = acc;
            acc += count;
        }
        let (mut xs, mut ys, mut zs) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        let mut ids = vec![0u32; n];
        for (i, (p, &key)) in points.iter().zip(&keys).enumerate() {
            let s = start[key as usize] as usize;
            start[key as usize] += 1;
            (xs[s], ys[s], zs[s]) = (p[0], p[1], p[2]);
            ids[s] = i as u32;
        }
        drop(keys);
        start.insert(0, 0);
        Some(Grid {
            origin: lo,
            inv: 1.0 / cell,
            cell,
            dims,
            start,
            xs,
            ys,
            zs,
            ids,
            margin: 4e-6 * (mag + big) + f32::MIN_POSITIVE,
        })
    }

    /// Cells per axis for edge `cell`, growing `cell` until there are at most `max_cells`.
    fn dims_for(ext: &[f32; 3], cell: &mut f32, max_cells: usize) -> [usize; 3] {
        loop {
            let d = ext.map(|e| (e / *cell) as usize + 1);
            let total = d[0] as f64 * d[1] as f64 * d[2] as f64;
            if total <= max_cells as f64 {
                return d;
            }
            *cell *= ((total / max_cells as f64).cbrt() as f32).max(1.01);
        }
    }

    #[inline(always)]
    fn coord(p: &Point3, lo: &[f32; 3], inv: f32, dims: &[usize; 3]) -> [usize; 3] {
        // `as usize` saturates (negative rounding → 0); the min keeps the top face inside.
        [0, 1, 2].map(|a| (((p[a] - lo[a]) * inv) as usize).min(dims[a] - 1))
    }

    #[inline(always)]
    fn key(p: &Point3, lo: &[f32; 3], inv: f32, dims: &[usize; 3]) -> usize {
        let c = Self::coord(p, lo, inv, dims);
        c[0] + dims[0] * (c[1] + dims[1] * c[2])
    }

    /// Scans the points of cells `x0..=x1` of row `(y, z)` into `best`.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn scan_run<T: TopK>(
        &self,
        x0: usize,
        x1: usize,
        y: usize,
        z: usize,
        p: Point3,
        q: usize,
        best: &mut T,
    ) {
        let row = self.dims[0] * (y + self.dims[1] * z);
        let a = self.start[row + x0] as usize;
        let b = self.start[row + x1 + 1] as usize;
        // An upper bound of the k-th distance while scanning this run (it only shrinks).
        let worst = best.worst();
        for t in a..b {
            if t == q {
                continue;
            }
            let (dx, dy, dz) = (self.xs[t] - p[0], self.ys[t] - p[1], self.zs[t] - p[2]);
            let d2 = dx * dx + dy * dy + dz * dz;
            if !T::BRANCH_FREE || d2 < worst {
                best.offer(d2, self.ids[t]);
            }
        }
    }

    /// The point at position `t` (cell order).
    #[inline(always)]
    fn point(&self, t: usize) -> Point3 {
        [self.xs[t], self.ys[t], self.zs[t]]
    }

    /// Fills `block` with the points of the 3 × 3 × 3 block of cells around cell `c`
    /// (the own cell first), copying runs of consecutive cells.
    fn gather(&self, c: [usize; 3], block: &mut Block) {
        block.clear();
        let own = c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2]);
        let push = |block: &mut Block, a: usize, b: usize| {
            block.xs.extend_from_slice(&self.xs[a..b]);
            block.ys.extend_from_slice(&self.ys[a..b]);
            block.zs.extend_from_slice(&self.zs[a..b]);
            block.id.extend_from_slice(&self.ids[a..b]);
        };
        block.own_first = self.start[own] as usize;
        push(
            block,
            self.start[own] as usize,
            self.start[own + 1] as usize,
        );
        let lo = c.map(|v| v.saturating_sub(1));
        let hi = [0, 1, 2].map(|a| (c[a] + 1).min(self.dims[a] - 1));
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                let row = self.dims[0] * (y + self.dims[1] * z);
                if y == c[1] && z == c[2] {
                    // The own row without the own cell.
                    push(
                        block,
                        self.start[row + lo[0]] as usize,
                        self.start[own] as usize,
                    );
                    push(
                        block,
                        self.start[own + 1] as usize,
                        self.start[row + hi[0] + 1] as usize,
                    );
                } else {
                    push(
                        block,
                        self.start[row + lo[0]] as usize,
                        self.start[row + hi[0] + 1] as usize,
                    );
                }
            }
        }
        block.d2.resize(block.xs.len(), 0.0);
        block.own_len = self.start[own + 1] as usize - block.own_first;
        block.cell = own;
    }

    /// The `best.len()` nearest other points of the point at position `q` (cell order); `block`
    /// caches the candidates of the last cell asked about.
    #[inline(always)]
    fn query<T: TopK>(&self, q: usize, block: &mut Block, best: &mut T) {
        self.query_point(self.point(q), q, block, best)
    }

    /// The `best.len()` nearest points to `p` other than the one at position `me` (cell order)
    /// (`usize::MAX`: none, a query from outside the indexed set); `block` as in
    /// [`Grid::query`].
    #[inline(always)]
    fn query_point<T: TopK>(&self, p: Point3, me: usize, block: &mut Block, best: &mut T) {
        let q = me;
        best.clear();
        let c = Self::coord(&p, &self.origin, self.inv, &self.dims);
        let own = c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2]);
        if block.cell != own {
            self.gather(c, block);
        }
        let n = block.xs.len();
        // Sliced to `n`, the loop below is vectorised (8 candidates per AVX2 step).
        let d2 = &mut block.d2[..n];
        let (xs, ys, zs) = (&block.xs[..n], &block.ys[..n], &block.zs[..n]);
        for t in 0..n {
            let (dx, dy, dz) = (xs[t] - p[0], ys[t] - p[1], zs[t] - p[2]);
            d2[t] = dx * dx + dy * dy + dz * dz;
        }
        // The own cell comes first: drop the point itself.
        if let Some(me) = q
            .checked_sub(block.own_first)
            .filter(|&t| t < block.own_len)
        {
            d2[me] = f32::INFINITY;
        }
        best.offer_slice(&block.d2[..n], &block.id[..n]);
        let mut r = 1usize;
        loop {
            // Distance from p to the nearest face of the scanned block that has unscanned
            // cells beyond it.
            let mut bound = f32::INFINITY;
            for a in 0..3 {
                if c[a] > r {
                    let face = self.origin[a] + (c[a] - r) as f32 * self.cell;
                    bound = bound.min(p[a] - face);
                }
                if c[a] + r + 1 < self.dims[a] {
                    let face = self.origin[a] + (c[a] + r + 1) as f32 * self.cell;
                    bound = bound.min(face - p[a]);
                }
            }
            if bound == f32::INFINITY {
                return; // every cell scanned
            }
            let b = bound - self.margin;
            if b > 0.0 && best.worst() <= b * b {
                return;
            }
            r += 1;
            // The shell of cells at Chebyshev distance r.
            let lo = c.map(|v| v.saturating_sub(r));
            let hi = [0, 1, 2].map(|a| (c[a] + r).min(self.dims[a] - 1));
            for z in lo[2]..=hi[2] {
                for y in lo[1]..=hi[1] {
                    let face = z + r == c[2] || z == c[2] + r || y + r == c[1] || y == c[1] + r;
                    if face {
                        self.scan_run(lo[0], hi[0], y, z, p, q, best);
                    } else {
                        if c[0] >= r {
                            self.scan_run(c[0] - r, c[0] - r, y, z, p, q, best);
                        }
                        if c[0] + r < self.dims[0] {
                            self.scan_run(c[0] + r, c[0] + r, y, z, p, q, best);
                        }
                    }
                }
            }
        }
    }

    /// Row `q` (cell order) of the result: self first when `include_self`, then the `m`
    /// nearest others, short rows padded with the last neighbour (or self, or nothing).
    #[inline(always)]
    fn row<T: TopK>(
        &self,
        q: usize,
        block: &mut Block,
        best: &mut T,
        include_self: bool,
        ri: &mut [u32],
        rd: &mut [f32],
    ) {
        let mut j = 0;
        if include_self {
            ri[0] = self.ids[q];
            rd[0] = 0.0;
            j = 1;
        }
        let m = ri.len() - j;
        if m > 0 {
            self.query(q, block, best);
        }
        let (bd, bi) = best.results();
        let found = bd[..m].iter().take_while(|d| d.is_finite()).count();
        for t in 0..m {
            let (i, d) = if found > 0 {
                let u = t.min(found - 1);
                (bi[u], bd[u])
            } else if include_self {
                (self.ids[q], 0.0)
            } else {
                (0, f32::INFINITY)
            };
            ri[j + t] = i;
            rd[j + t] = d;
        }
    }

    /// [`Grid::row`] with the AVX-512 top-k (at most 16 neighbours besides self).
    ///
    /// # Safety
    /// AVX-512F must be available and `m ≤ 16`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn row_avx512(
        &self,
        q: usize,
        m: usize,
        block: &mut Block,
        include_self: bool,
        ri: &mut [u32],
        rd: &mut [f32],
    ) {
        let mut best = wide::Best16::new(m);
        self.row(q, block, &mut best, include_self, ri, rd);
    }

    /// [`Grid::row`] with the AVX2 top-k (at most 8 neighbours besides self).
    ///
    /// # Safety
    /// AVX2 must be available and `m ≤ 8`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn row_avx2(
        &self,
        q: usize,
        m: usize,
        block: &mut Block,
        include_self: bool,
        ri: &mut [u32],
        rd: &mut [f32],
    ) {
        let mut best = wide::Best8::new(m);
        self.row(q, block, &mut best, include_self, ri, rd);
    }

    /// [`Grid::row`] with the two-register AVX2 top-k (9 to 16 neighbours besides self).
    ///
    /// # Safety
    /// AVX2 must be available and `9 ≤ m ≤ 16`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn row_avx2x2(
        &self,
        q: usize,
        m: usize,
        block: &mut Block,
        include_self: bool,
        ri: &mut [u32],
        rd: &mut [f32],
    ) {
        let mut best = wide::Best8x2::new(m);
        self.row(q, block, &mut best, include_self, ri, rd);
    }

    /// k-NN rows (input order) of the input points of `range` (within `0..n`) among all
    /// the points; see [`super::knn_self_range`] for the conventions.
    pub(super) fn knn_range(
        &self,
        range: std::ops::Range<usize>,
        k: usize,
        include_self: bool,
    ) -> super::Neighbours {
        self.knn_range_with(range, k, include_self, true)
    }

    /// [`Grid::knn_range`]; `allow_wide = false` forces the portable top-k (tests).
    pub(super) fn knn_range_with(
        &self,
        range: std::ops::Range<usize>,
        k: usize,
        include_self: bool,
        allow_wide: bool,
    ) -> super::Neighbours {
        let n = self.xs.len();
        let end = range.end.min(n);
        let (first, rows) = (range.start.min(end), end - range.start.min(end));
        let m = k - usize::from(include_self);
        #[cfg(target_arch = "x86_64")]
        let wide = allow_wide && m <= 16 && crate::util::cpu::has_avx512();
        #[cfg(not(target_arch = "x86_64"))]
        let wide = false && allow_wide;
        #[cfg(target_arch = "x86_64")]
        let narrow = allow_wide && !wide && m <= 16 && crate::util::cpu::has_avx2_fma();
        #[cfg(not(target_arch = "x86_64"))]
        let narrow = false;
        tracing::trace!(
            top_k = if m > INSERT_MAX_K {
                "select"
            } else if wide {
                "avx512"
            } else if narrow && m > 8 {
                "avx2x2"
            } else if narrow {
                "avx2"
            } else {
                "portable"
            },
            sort = crate::util::order::sort_path(),
            "knn grid"
        );
        // Rows are computed in cell order (neighbouring queries share their candidate block)
        // and written straight to their input-order slots (`ids` is a permutation of 0..n).
        // Points outside the range are skipped (candidates only).
        let slots = |q: usize| {
            (self.ids[q] as usize)
                .checked_sub(first)
                .filter(|&r| r < rows)
        };
        if m > INSERT_MAX_K {
            return write_rows(
                n,
                rows,
                k,
                slots,
                || Select::new(m),
                |q, block, best, ri, rd| self.row(q, block, best, include_self, ri, rd),
            );
        }
        write_rows(
            n,
            rows,
            k,
            slots,
            || Best::new(m),
            |q, block, best, ri, rd| {
                #[cfg(target_arch = "x86_64")]
                if wide {
                    // SAFETY: AVX-512F is present (checked above) and m ≤ 16.
                    unsafe { self.row_avx512(q, m, block, include_self, ri, rd) };
                    return;
                }
                #[cfg(target_arch = "x86_64")]
                if narrow && m > 8 {
                    // SAFETY: AVX2 is present (checked above) and 8 < m ≤ 16.
                    unsafe { self.row_avx2x2(q, m, block, include_self, ri, rd) };
                    return;
                }
                #[cfg(target_arch = "x86_64")]
                if narrow {
                    // SAFETY: AVX2 is present (checked above) and m ≤ 8.
                    unsafe { self.row_avx2(q, m, block, include_self, ri, rd) };
                    return;
                }
                let _ = (wide, narrow);
                self.row(q, block, best, include_self, ri, rd);
            },
        )
    }

    /// k-NN rows (query order) of `queries` among the bucketed points (none of them is
    /// excluded; a query equal to a bucketed point finds it at distance 0). Short rows are
    /// padded with their last neighbour (index 0 at `+∞` when there is none; non-finite
    /// queries get that too). Queries are answered in cell order so that neighbouring ones
    /// share their candidate block; queries outside the bucketed box are exact too (they scan
    /// further shells).
    pub(super) fn knn_of(&self, queries: &[Point3], k: usize) -> super::Neighbours {
        let mut order: Vec<(u32, u32)> = queries
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let key = if p.iter().all(|v| v.is_finite()) {
                    Self::key(p, &self.origin, self.inv, &self.dims) as u32
                } else {
                    u32::MAX
                };
                (key, i as u32)
            })
            .collect();
        order.sort_unstable();
        let slots = |t: usize| Some(order[t].1 as usize);
        let n = queries.len();
        if k > INSERT_MAX_K {
            write_rows(
                n,
                n,
                k,
                slots,
                || Select::new(k),
                |t, block, best, ri, rd| {
                    self.row_of(queries[order[t].1 as usize], block, best, ri, rd)
                },
            )
        } else {
            write_rows(
                n,
                n,
                k,
                slots,
                || Best::new(k.max(1)),
                |t, block, best, ri, rd| {
                    self.row_of(queries[order[t].1 as usize], block, best, ri, rd)
                },
            )
        }
    }

    /// One row of [`Grid::knn_of`]: the `ri.len()` nearest bucketed points to `p`.
    fn row_of<T: TopK>(
        &self,
        p: Point3,
        block: &mut Block,
        best: &mut T,
        ri: &mut [u32],
        rd: &mut [f32],
    ) {
        if !p.iter().all(|v| v.is_finite()) {
            ri.fill(0);
            rd.fill(f32::INFINITY);
            return;
        }
        self.query_point(p, usize::MAX, block, best);
        let (bd, bi) = best.results();
        let m = ri.len();
        let found = bd[..m].iter().take_while(|d| d.is_finite()).count();
        for t in 0..m {
            let (i, d) = if found > 0 {
                let u = t.min(found - 1);
                (bi[u], bd[u])
            } else {
                (0, f32::INFINITY)
            };
            ri[t] = i;
            rd[t] = d;
        }
    }
}

/// Runs `fill(t, block, best, row_idx, row_dist2)` for the tasks `t in 0..tasks` in parallel
/// (per worker one `new_best()` and one candidate [`Block`]), task `t` writing output row
/// `slot(t)` (none: skipped) of `rows` rows of `k`; `slot` must give every row to at most one
/// task. Returns the rows.
fn write_rows<T: Send>(
    tasks: usize,
    rows: usize,
    k: usize,
    slot: impl Fn(usize) -> Option<usize> + Sync,
    new_best: impl Fn() -> T + Sync,
    fill: impl Fn(usize, &mut Block, &mut T, &mut [u32], &mut [f32]) + Sync,
) -> super::Neighbours {
    let mut idx = vec![0u32; rows * k];
    let mut dist2 = vec![0f32; rows * k];
    if k == 0 {
        return super::Neighbours { k, idx, dist2 };
    }
    let out_i = RowsPtr(idx.as_mut_ptr());
    let out_d = RowsPtr(dist2.as_mut_ptr());
    (0..tasks).into_par_iter().with_min_len(256).for_each_init(
        || (new_best(), Block::new()),
        |(best, block), t| {
            let Some(row) = slot(t).filter(|&row| row < rows) else {
                return;
            };
            // SAFETY: `row < rows` and no other task writes row `row` (the caller's
            // contract), so the k-slices [row·k, row·k + k) of the two buffers (rows × k
            // each) are in bounds and written by this task alone; both outlive the loop.
            let (ri, rd) = unsafe {
                (
                    std::slice::from_raw_parts_mut(out_i.at(row * k), k),
                    std::slice::from_raw_parts_mut(out_d.at(row * k), k),
                )
            };
            fill(t, block, best, ri, rd);
        },
    );
    super::Neighbours { k, idx, dist2 }
}

/// A raw output pointer shared by the parallel row writers of [`write_rows`].
#[derive(Clone, Copy)]
struct RowsPtr<T>(*mut T);

// SAFETY: the writers touch disjoint rows (see the use site).
unsafe impl<T: Send> Send for RowsPtr<T> {}
unsafe impl<T: Send> Sync for RowsPtr<T> {}

impl<T> RowsPtr<T> {
    /// `self + offset`.
    ///
    /// # Safety
    /// `offset` must lie within the allocation the pointer came from.
    unsafe fn at(self, offset: usize) -> *mut T {
        // SAFETY: guaranteed by the caller.
        unsafe { self.0.add(offset) }
    }
}

/// The candidates of one cell's 3 × 3 × 3 block, coordinates split by axis.
#[derive(Default)]
struct Block {
    /// Flat index of the cell they were gathered for (`usize::MAX`: none).
    cell: usize,
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Position (cell order) of the own cell's first point, and its number of points.
    own_first: usize,
    own_len: usize,
    /// Input indices.
    id: Vec<u32>,
    /// Squared distances to the current query (scratch, `xs.len()` used).
    d2: Vec<f32>,
}

impl Block {
    fn new() -> Block {
        Block {
            cell: usize::MAX,
            ..Block::default()
        }
    }

    fn clear(&mut self) {
        self.xs.clear();
        self.ys.clear();
        self.zs.clear();
        self.id.clear();
        self.cell = usize::MAX;
    }
}

/// A running list of the `m` nearest candidates.
trait TopK {
    /// Whether `offer` is cheap without a pre-check (then callers should not branch).
    const BRANCH_FREE: bool;
    /// Forgets every candidate.
    fn clear(&mut self);
    /// The current m-th squared distance (`+∞` while fewer than `m` are known).
    fn worst(&self) -> f32;
    /// Considers a candidate; an equal distance does not displace an earlier one.
    fn offer(&mut self, d2: f32, id: u32);
    /// Offers every candidate of `d2` (ids in `id`, same length).
    #[inline(always)]
    fn offer_slice(&mut self, d2: &[f32], id: &[u32]) {
        for (&d, &i) in d2.iter().zip(id) {
            self.offer(d, i);
        }
    }
    /// Offers the candidates `t + b` for each set bit `b` of `hits` (a SIMD pre-filter's mask
    /// of the chunk starting at `t`: only those under the chunk-start k-th distance).
    #[inline(always)]
    fn offer_hits(&mut self, t: usize, mut hits: u32, d2: &[f32], id: &[u32]) {
        while hits != 0 {
            let u = t + hits.trailing_zeros() as usize;
            self.offer(d2[u], id[u]);
            hits &= hits - 1;
        }
    }
    /// The `m` slots ascending (`+∞` where empty): squared distances and ids.
    fn results(&mut self) -> (&[f32], &[u32]);
}

/// The `m` best candidates so far, ascending; empty slots hold `+∞` (portable, any `m`).
struct Best {
    d2: Vec<f32>,
    id: Vec<u32>,
}

impl Best {
    fn new(m: usize) -> Best {
        Best {
            d2: vec![f32::INFINITY; m.max(1)],
            id: vec![0; m.max(1)],
        }
    }
}

impl TopK for Best {
    const BRANCH_FREE: bool = false;
    fn clear(&mut self) {
        self.d2.fill(f32::INFINITY);
    }

    #[inline(always)]
    fn worst(&self) -> f32 {
        self.d2[self.d2.len() - 1]
    }

    #[inline(always)]
    fn offer(&mut self, d2: f32, id: u32) {
        if d2 >= self.worst() {
            return;
        }
        let mut j = self.d2.len() - 1;
        while j > 0 && self.d2[j - 1] > d2 {
            self.d2[j] = self.d2[j - 1];
            self.id[j] = self.id[j - 1];
            j -= 1;
        }
        self.d2[j] = d2;
        self.id[j] = id;
    }

    fn results(&mut self) -> (&[f32], &[u32]) {
        (&self.d2, &self.id)
    }
}

/// `(d2, id)` as one integer ordered by `d2` (`f32::total_cmp`), then `id`.
#[inline(always)]
fn sort_key(d2: f32, id: u32) -> u64 {
    (f32_key(d2) as u64) << 32 | id as u64
}

/// The inverse of [`sort_key`].
#[inline(always)]
fn from_sort_key(key: u64) -> (f32, u32) {
    (f32_from_key((key >> 32) as u32), key as u32)
}

/// The `m` best candidates for larger `m` (above [`INSERT_MAX_K`]): a whole candidate block
/// is offered at once and selected (the candidates under a threshold, sorted by distance
/// then id, the first `m` kept) instead of inserted one by one; later single offers (the
/// shells beyond the block, rare) insert as [`Best`] does. The threshold is the previous
/// query's m-th distance × 1.5 (neighbouring queries, which share a block, have similar
/// ones), widened until `m` candidates pass.
struct Select {
    best: Best,
    /// Candidates under the threshold (scratch), as [`sort_key`]s.
    pool: Vec<u64>,
    /// The last query's m-th squared distance (`+∞`: none yet).
    hint: f32,
}

impl Select {
    fn new(m: usize) -> Select {
        Select {
            best: Best::new(m),
            pool: Vec::new(),
            hint: f32::INFINITY,
        }
    }
}

impl TopK for Select {
    const BRANCH_FREE: bool = false;
    fn clear(&mut self) {
        self.best.clear();
    }

    #[inline(always)]
    fn worst(&self) -> f32 {
        self.best.worst()
    }

    #[inline(always)]
    fn offer(&mut self, d2: f32, id: u32) {
        self.best.offer(d2, id);
    }

    fn offer_slice(&mut self, d2: &[f32], id: &[u32]) {
        let m = self.best.d2.len();
        let kept = self.best.d2.iter().take_while(|d| d.is_finite()).count();
        let mut tau = (self.hint * 1.5).min(self.worst());
        loop {
            self.pool.clear();
            self.pool.extend(
                self.best.d2[..kept]
                    .iter()
                    .copied()
                    .zip(self.best.id[..kept].iter().copied())
                    .filter(|&(d, _)| d < tau)
                    .map(|(d, i)| sort_key(d, i)),
            );
            // Branch-free filter (about a third of a block passes, at random): every
            // candidate's key is written to the next free slot, which is taken only under
            // the threshold.
            self.pool.reserve(d2.len());
            let spare = &mut self.pool.spare_capacity_mut()[..d2.len()];
            let mut taken = 0;
            for (&d, &i) in d2.iter().zip(id) {
                spare[taken].write(sort_key(d, i));
                taken += usize::from(d < tau);
            }
            let len = self.pool.len() + taken;
            // SAFETY: the `taken` slots after the old length were each written above (a
            // slot is taken only after its write) and lie within the reserved capacity.
            unsafe { self.pool.set_len(len) };
            if self.pool.len() >= m || tau == f32::INFINITY || tau >= self.worst() {
                break;
            }
            tau = if tau > 0.0 && tau < f32::MAX / 16.0 {
                tau * 4.0
            } else {
                f32::INFINITY
            };
            tau = tau.min(self.worst());
        }
        // By distance, then id: one integer comparison per pair.
        if self.pool.len() > m {
            self.pool.select_nth_unstable(m - 1);
            self.pool.truncate(m);
        }
        crate::util::order::sort_u64(&mut self.pool);
        self.best.d2.fill(f32::INFINITY);
        for (j, &key) in self.pool.iter().enumerate() {
            (self.best.d2[j], self.best.id[j]) = from_sort_key(key);
        }
        if self.pool.len() == m {
            self.hint = from_sort_key(self.pool[m - 1]).0;
        }
    }

    fn results(&mut self) -> (&[f32], &[u32]) {
        self.best.results()
    }
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use super::TopK;
    use std::arch::x86_64::*;

    pub(super) struct Best16 {
        d: __m512,
        id: __m512i,
        last: __m512i,
        out_d: [f32; 16],
        out_id: [u32; 16],
    }

    impl Best16 {
        /// Keeps `m ≤ 16` candidates. Callers run with AVX-512F enabled.
        #[inline(always)]
        pub(super) fn new(m: usize) -> Best16 {
            debug_assert!((1..=16).contains(&m));
            // SAFETY: only called from `Grid::row_avx512` (AVX-512F enabled).
            unsafe {
                Best16 {
                    d: _mm512_set1_ps(f32::INFINITY),
                    id: _mm512_setzero_si512(),
                    last: _mm512_set1_epi32(m as i32 - 1),
                    out_d: [f32::INFINITY; 16],
                    out_id: [0; 16],
                }
            }
        }
    }

    /// The AVX2 top-k for `m ≤ 8`: the same branch-free median merge as [`Best16`] on one
    /// 8-lane register pair.
    pub(super) struct Best8 {
        d: __m256,
        id: __m256i,
        last: __m256i,
        out_d: [f32; 8],
        out_id: [u32; 8],
    }

    impl Best8 {
        /// Keeps `m ≤ 8` candidates. Callers run with AVX2 enabled.
        #[inline(always)]
        pub(super) fn new(m: usize) -> Best8 {
            debug_assert!((1..=8).contains(&m));
            // SAFETY: only called from `Grid::row_avx2` (AVX2 enabled).
            unsafe {
                Best8 {
                    d: _mm256_set1_ps(f32::INFINITY),
                    id: _mm256_setzero_si256(),
                    last: _mm256_set1_epi32(m as i32 - 1),
                    out_d: [f32::INFINITY; 8],
                    out_id: [0; 8],
                }
            }
        }
    }

    /// [`TopK::offer_slice`] for the AVX2 lists: 8 candidates at a time compared with the
    /// current worst, only those below it offered.
    #[inline(always)]
    fn offer_slice_avx2<T: TopK>(best: &mut T, d2: &[f32], id: &[u32]) {
        let n = d2.len().min(id.len());
        let mut t = 0;
        while t + 8 <= n {
            // SAFETY: AVX2 enabled in every caller; reads d2[t..t + 8], in bounds.
            let hits = unsafe {
                let v = _mm256_loadu_ps(d2.as_ptr().add(t));
                _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(v, _mm256_set1_ps(best.worst())))
                    as u32
            };
            best.offer_hits(t, hits, d2, id);
            t += 8;
        }
        for u in t..n {
            if d2[u] < best.worst() {
                best.offer(d2[u], id[u]);
            }
        }
    }

    impl Best8 {
        /// The last active slot: its squared distance and id.
        #[inline(always)]
        fn last_slot(&self) -> (f32, u32) {
            // SAFETY: AVX2 enabled in every caller (see `new`).
            unsafe {
                (
                    _mm256_cvtss_f32(_mm256_permutevar8x32_ps(self.d, self.last)),
                    _mm256_cvtsi256_si32(_mm256_permutevar8x32_epi32(self.id, self.last)) as u32,
                )
            }
        }
    }

    /// The best 9 to 16 candidates on AVX2: two [`Best8`] lists, the first full (slots 0–7),
    /// the second holding slots 8 and on; a candidate entering the first pushes that list's
    /// last slot into the second.
    pub(super) struct Best8x2 {
        lo: Best8,
        hi: Best8,
        out_d: [f32; 16],
        out_id: [u32; 16],
    }

    impl Best8x2 {
        #[inline(always)]
        pub(super) fn new(m: usize) -> Best8x2 {
            debug_assert!((9..=16).contains(&m));
            Best8x2 {
                lo: Best8::new(8),
                hi: Best8::new(m - 8),
                out_d: [f32::INFINITY; 16],
                out_id: [0; 16],
            }
        }
    }

    impl TopK for Best8x2 {
        const BRANCH_FREE: bool = true;
        #[inline(always)]
        fn clear(&mut self) {
            self.lo.clear();
            self.hi.clear();
        }

        #[inline(always)]
        fn worst(&self) -> f32 {
            self.hi.worst()
        }

        #[inline(always)]
        fn offer(&mut self, d2: f32, id: u32) {
            let (lo_d, lo_id) = self.lo.last_slot();
            let (carry_d, carry_id) = if d2 < lo_d {
                self.lo.offer(d2, id);
                (lo_d, lo_id)
            } else {
                (d2, id)
            };
            if carry_d < self.hi.worst() {
                self.hi.offer(carry_d, carry_id);
            }
        }

        #[inline(always)]
        fn offer_slice(&mut self, d2: &[f32], id: &[u32]) {
            offer_slice_avx2(self, d2, id);
        }

        #[inline(always)]
        fn results(&mut self) -> (&[f32], &[u32]) {
            let (ld, li) = self.lo.results();
            self.out_d[..8].copy_from_slice(ld);
            self.out_id[..8].copy_from_slice(li);
            let (hd, hi) = self.hi.results();
            self.out_d[8..].copy_from_slice(hd);
            self.out_id[8..].copy_from_slice(hi);
            (&self.out_d, &self.out_id)
        }
    }

    impl TopK for Best8 {
        const BRANCH_FREE: bool = true;
        #[inline(always)]
        fn clear(&mut self) {
            // SAFETY: AVX2 enabled in every caller (see `new`).
            unsafe { self.d = _mm256_set1_ps(f32::INFINITY) };
        }

        #[inline(always)]
        fn worst(&self) -> f32 {
            // SAFETY: as above.
            unsafe { _mm256_cvtss_f32(_mm256_permutevar8x32_ps(self.d, self.last)) }
        }

        #[inline(always)]
        fn offer(&mut self, d2: f32, id: u32) {
            // SAFETY: as above.
            unsafe {
                let x = _mm256_set1_ps(d2);
                let xi = _mm256_set1_epi32(id as i32);
                // Lane j of `prev` holds slot j − 1 (−∞ / 0 for slot 0).
                let up = _mm256_setr_epi32(0, 0, 1, 2, 3, 4, 5, 6);
                let prev = _mm256_blend_ps::<1>(
                    _mm256_permutevar8x32_ps(self.d, up),
                    _mm256_set1_ps(f32::NEG_INFINITY),
                );
                let prev_id = _mm256_blend_epi32::<1>(
                    _mm256_permutevar8x32_epi32(self.id, up),
                    _mm256_setzero_si256(),
                );
                let take_prev = _mm256_cmp_ps::<_CMP_LT_OQ>(x, prev);
                let take_x = _mm256_cmp_ps::<_CMP_LT_OQ>(x, self.d);
                let d = _mm256_blendv_ps(self.d, x, take_x);
                let i = _mm256_castps_si256(_mm256_blendv_ps(
                    _mm256_castsi256_ps(self.id),
                    _mm256_castsi256_ps(xi),
                    take_x,
                ));
                self.d = _mm256_blendv_ps(d, prev, take_prev);
                self.id = _mm256_castps_si256(_mm256_blendv_ps(
                    _mm256_castsi256_ps(i),
                    _mm256_castsi256_ps(prev_id),
                    take_prev,
                ));
            }
        }

        #[inline(always)]
        fn offer_slice(&mut self, d2: &[f32], id: &[u32]) {
            offer_slice_avx2(self, d2, id);
        }

        #[inline(always)]
        fn results(&mut self) -> (&[f32], &[u32]) {
            // SAFETY: as above; the arrays hold 8 values each.
            unsafe {
                _mm256_storeu_ps(self.out_d.as_mut_ptr(), self.d);
                _mm256_storeu_si256(self.out_id.as_mut_ptr().cast(), self.id);
            }
            (&self.out_d, &self.out_id)
        }
    }

    impl TopK for Best16 {
        const BRANCH_FREE: bool = true;
        #[inline(always)]
        fn clear(&mut self) {
            // SAFETY: AVX-512F enabled in every caller (see `new`).
            unsafe { self.d = _mm512_set1_ps(f32::INFINITY) };
        }

        #[inline(always)]
        fn worst(&self) -> f32 {
            // SAFETY: as above.
            unsafe { _mm512_cvtss_f32(_mm512_permutexvar_ps(self.last, self.d)) }
        }

        #[inline(always)]
        fn offer(&mut self, d2: f32, id: u32) {
            // SAFETY: as above.
            unsafe {
                let x = _mm512_set1_ps(d2);
                let xi = _mm512_set1_epi32(id as i32);
                // Lane j of `prev` holds slot j − 1 (−∞ / 0 for slot 0).
                let prev = _mm512_castsi512_ps(_mm512_alignr_epi32(
                    _mm512_castps_si512(self.d),
                    _mm512_castps_si512(_mm512_set1_ps(f32::NEG_INFINITY)),
                    15,
                ));
                let prev_id = _mm512_alignr_epi32(self.id, _mm512_setzero_si512(), 15);
                let take_prev = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, prev);
                let take_x = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, self.d);
                let d = _mm512_mask_blend_ps(take_x, self.d, x);
                let i = _mm512_mask_blend_epi32(take_x, self.id, xi);
                self.d = _mm512_mask_blend_ps(take_prev, d, prev);
                self.id = _mm512_mask_blend_epi32(take_prev, i, prev_id);
            }
        }

        #[inline(always)]
        fn offer_slice(&mut self, d2: &[f32], id: &[u32]) {
            let n = d2.len().min(id.len());
            let mut t = 0;
            while t < n {
                let left = n - t;
                let lanes: u16 = if left >= 16 {
                    0xffff
                } else {
                    (1u16 << left) - 1
                };
                // SAFETY: AVX-512F enabled in every caller; the masked load reads only the
                // `left.min(16)` values from `t` on.
                let hits = unsafe {
                    let v = _mm512_mask_loadu_ps(
                        _mm512_set1_ps(f32::INFINITY),
                        lanes,
                        d2.as_ptr().add(t),
                    );
                    u32::from(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(
                        v,
                        _mm512_set1_ps(self.worst()),
                    ))
                };
                self.offer_hits(t, hits, d2, id);
                t += 16;
            }
        }

        #[inline(always)]
        fn results(&mut self) -> (&[f32], &[u32]) {
            // SAFETY: as above; the arrays hold 16 values each.
            unsafe {
                _mm512_storeu_ps(self.out_d.as_mut_ptr(), self.d);
                _mm512_storeu_si512(self.out_id.as_mut_ptr().cast(), self.id);
            }
            (&self.out_d, &self.out_id)
        }
    }
}
