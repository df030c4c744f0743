//! Out-of-core spatial tiling: a 2D grid histogram over X/Y, tiles cut from it by recursive
//! weighted-median splits so that each tile's owned points plus its halo ring fit the memory
//! budget, and one streaming pass that writes each point into its owner tile's spill file
//! (marked owned) and into the spill files of every tile whose halo covers it.
//!
//! Coordinates here are *file coordinates relative to the header offset* (`raw × scale`,
//! metres for survey data), so nothing depends on the size of the offset.
//!
//! A tile that is still too big when it is a single grid cell (an extremely dense spot) is
//! re-partitioned from its own spill file with a finer grid over its own extent.

use crate::spill::{Rec, RecReader, RecWriter, Scratch};
use gpcd_core::error::Result;

/// One spatial tile ready to process.
#[derive(Clone, Debug)]
pub struct TileFile {
    /// Its spill file (owned records marked, halo records unmarked).
    pub path: std::path::PathBuf,
    /// Owned points.
    pub owned: u64,
    /// Owned + halo points.
    pub total: u64,
}

/// How to cut tiles.
#[derive(Clone, Copy, Debug)]
pub struct TilingParams {
    /// Most points (owned + halo) a tile may hold.
    pub max_points: u64,
    /// Halo ring width in file units (metres); `None` = derive from density, see
    /// [`auto_halo`].
    pub halo: Option<f64>,
    /// Owned points per engine patch and the engine's halo fraction (for the automatic halo).
    pub engine_patch: (usize, f32),
    /// Most grid cells.
    pub max_cells: usize,
    /// Records per read block.
    pub block: usize,
    /// Total bytes of write buffers across open tile files.
    pub write_buffers: usize,
    /// Most tile files open at once (more tiles are distributed in several passes).
    pub max_open: usize,
}

/// Scale factors of the file (file units per raw integer) for X and Y.
#[derive(Clone, Copy, Debug)]
pub struct XyScale(pub [f64; 2]);

/// Result of a partition.
#[derive(Clone, Debug)]
pub struct Partition {
    /// Tiles in processing order (spatially coherent).
    pub tiles: Vec<TileFile>,
    /// Halo width used (file units).
    pub halo: f64,
    /// Tiles that stayed over `max_points` because their points could not be split further.
    pub oversize: usize,
}

#[derive(Clone, Copy, Debug)]
struct Grid {
    lo: [f64; 2],
    cell: f64,
    dims: [usize; 2],
}

impl Grid {
    fn new(lo: [f64; 2], hi: [f64; 2], max_cells: usize) -> Grid {
        let ext = [(hi[0] - lo[0]).max(0.0), (hi[1] - lo[1]).max(0.0)];
        let max_cells = max_cells.max(1) as f64;
        let area = ext[0] * ext[1];
        let mut cell = if area > 0.0 {
            (area / max_cells).sqrt()
        } else {
            ext[0].max(ext[1]) / max_cells
        };
        if cell <= 0.0 || !cell.is_finite() {
            cell = 1.0;
        }
        // A long thin extent (a 3 km strip 1 cm wide) has a square-cell size far below
        // length / max_cells: start there, so the loop below has little to do.
        cell = cell.max(ext[0].max(ext[1]) / max_cells);
        let dims = |e: f64, cell: f64| (((e / cell).floor() as usize) + 1).max(1);
        let mut g = Grid {
            lo,
            cell,
            dims: [dims(ext[0], cell), dims(ext[1], cell)],
        };
        // floor + 1 can overshoot the cap slightly; grow the cell until it fits.
        while (g.dims[0] * g.dims[1]) as f64 > max_cells * 1.1 && g.dims[0] * g.dims[1] > 1 {
            g.cell *= 1.05;
            g.dims = [dims(ext[0], g.cell), dims(ext[1], g.cell)];
        }
        g
    }

    #[inline]
    fn cell_of(&self, p: [f64; 2]) -> usize {
        let c = |a: usize| {
            let v = ((p[a] - self.lo[a]) / self.cell).floor();
            if v <= 0.0 {
                0
            } else {
                (v as usize).min(self.dims[a] - 1)
            }
        };
        c(1) * self.dims[0] + c(0)
    }

    fn n(&self) -> usize {
        self.dims[0] * self.dims[1]
    }

    /// Merges `f × f` cells into one.
    fn coarsened(&self, f: usize, counts: &[u64]) -> (Grid, Vec<u64>) {
        let g = Grid {
            lo: self.lo,
            cell: self.cell * f as f64,
            dims: [self.dims[0].div_ceil(f), self.dims[1].div_ceil(f)],
        };
        let mut c = vec![0u64; g.n()];
        for j in 0..self.dims[1] {
            for i in 0..self.dims[0] {
                c[(j / f) * g.dims[0] + i / f] += counts[j * self.dims[0] + i];
            }
        }
        (g, c)
    }
}

/// 2D prefix sums for O(1) rectangle counts.
struct Prefix {
    w: usize,
    s: Vec<u64>,
}

impl Prefix {
    fn new(dims: [usize; 2], counts: &[u64]) -> Prefix {
        let w = dims[0] + 1;
        let mut s = vec![0u64; w * (dims[1] + 1)];
        for j in 0..dims[1] {
            let mut row = 0u64;
            for i in 0..dims[0] {
                row += counts[j * dims[0] + i];
                s[(j + 1) * w + i + 1] = s[j * w + i + 1] + row;
            }
        }
        Prefix { w, s }
    }

    /// Count in cells `[i0, i1) × [j0, j1)`.
    fn rect(&self, r: Rect) -> u64 {
        let w = self.w;
        self.s[r.j1 * w + r.i1] + self.s[r.j0 * w + r.i0]
            - self.s[r.j0 * w + r.i1]
            - self.s[r.j1 * w + r.i0]
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Rect {
    i0: usize,
    i1: usize,
    j0: usize,
    j1: usize,
}

impl Rect {
    fn grown(&self, h: usize, dims: [usize; 2]) -> Rect {
        Rect {
            i0: self.i0.saturating_sub(h),
            i1: (self.i1 + h).min(dims[0]),
            j0: self.j0.saturating_sub(h),
            j1: (self.j1 + h).min(dims[1]),
        }
    }
}

/// The automatic halo: twice the engine's own halo around a typical engine patch, i.e.
/// `2 · halo_fraction · √(patch_points / ρ)` with ρ the point-weighted median planimetric
/// density (points per square file unit) of the grid cells.
pub fn auto_halo(cell_area: f64, counts: &[u64], engine_patch: (usize, f32)) -> f64 {
    let mut nonzero: Vec<u64> = counts.iter().copied().filter(|&c| c > 0).collect();
    if nonzero.is_empty() || cell_area <= 0.0 {
        return 0.0;
    }
    nonzero.sort_unstable();
    let total: u64 = nonzero.iter().sum();
    let mut acc = 0u64;
    let mut median = nonzero[nonzero.len() - 1];
    for &c in &nonzero {
        acc += c;
        if acc * 2 >= total {
            median = c;
            break;
        }
    }
    let density = median as f64 / cell_area;
    let side = (engine_patch.0.max(1) as f64 / density).sqrt();
    2.0 * engine_patch.1.max(0.0) as f64 * side
}

/// Splits `r` (more than one cell) in two: over both axes, every cut that leaves 30–70 % of
/// the owned points on each side is scored by the points the two children will hold with
/// their halos, and the cheapest wins (ties: closest to the median). A plain median cut
/// tends to land on the densest line — a façade seen from above — and would then copy that
/// whole line into the neighbour's halo.
fn best_split(
    r: Rect,
    owned: &Prefix,
    all: &Prefix,
    hc: usize,
    dims: [usize; 2],
) -> Option<(Rect, Rect)> {
    let total_owned = owned.rect(r);
    let mut best: Option<(u64, u64, Rect, Rect)> = None;
    for axis in 0..2 {
        let (lo, hi) = if axis == 0 {
            (r.i0, r.i1)
        } else {
            (r.j0, r.j1)
        };
        if hi - lo < 2 {
            continue;
        }
        let cut = |k: usize| {
            if axis == 0 {
                (Rect { i1: k, ..r }, Rect { i0: k, ..r })
            } else {
                (Rect { j1: k, ..r }, Rect { j0: k, ..r })
            }
        };
        let mut median: Option<(u64, u64, Rect, Rect)> = None;
        for k in lo + 1..hi {
            let (a, b) = cut(k);
            let left = owned.rect(a);
            let dev = (2 * left).abs_diff(total_owned);
            let cost = all.rect(a.grown(hc, dims)) + all.rect(b.grown(hc, dims));
            if median.is_none_or(|m| dev < m.1) {
                median = Some((cost, dev, a, b));
            }
            // Within 30–70 %: |2·left − total| ≤ 0.4 · total.
            if 5 * dev <= 2 * total_owned && best.is_none_or(|m| (cost, dev) < (m.0, m.1)) {
                best = Some((cost, dev, a, b));
            }
        }
        if best.is_none() {
            best = median;
        }
    }
    best.map(|(_, _, a, b)| (a, b))
}

/// Cuts tiles over the records of `source` (owned ones define ownership; all are context)
/// whose owned points span `[lo, hi]` in X/Y, and writes one spill file per tile.
pub fn partition(
    source: &std::path::Path,
    lo: [f64; 2],
    hi: [f64; 2],
    scale: XyScale,
    params: &TilingParams,
    scratch: &Scratch,
    depth: u32,
) -> Result<Partition> {
    let _span = tracing::info_span!("partition", depth).entered();
    let xy = |r: &Rec| [r.xyz[0] as f64 * scale.0[0], r.xyz[1] as f64 * scale.0[1]];
    // Below the top level the source also holds the parent's halo records: cover them with
    // the grid (instead of clamping them into border cells, which would inflate those cells).
    let (lo, hi) = match (depth, params.halo) {
        (d, Some(h)) if d > 0 => ([lo[0] - h, lo[1] - h], [hi[0] + h, hi[1] + h]),
        _ => (lo, hi),
    };
    let mut grid = Grid::new(lo, hi, params.max_cells);
    // Histogram: owned counts decide ownership splits, all counts decide tile totals.
    let mut owned = vec![0u64; grid.n()];
    let mut all = vec![0u64; grid.n()];
    let mut block = Vec::new();
    let mut rd = RecReader::open(source, params.block)?;
    while rd.next_block(&mut block)? {
        for r in &block {
            let c = grid.cell_of(xy(r));
            all[c] += 1;
            owned[c] += u64::from(r.owned);
        }
    }
    let halo = match params.halo {
        Some(h) => h.max(0.0),
        None => auto_halo(grid.cell * grid.cell, &owned, params.engine_patch),
    };
    // Keep the halo within a few cells so halo lists stay short.
    if halo > 8.0 * grid.cell {
        let f = (halo / (8.0 * grid.cell)).ceil() as usize;
        let (g, o) = grid.coarsened(f, &owned);
        let (_, a) = grid.coarsened(f, &all);
        grid = g;
        owned = o;
        all = a;
    }
    let hc = if halo > 0.0 {
        (halo / grid.cell).ceil() as usize
    } else {
        0
    };
    let p_owned = Prefix::new(grid.dims, &owned);
    let p_all = Prefix::new(grid.dims, &all);
    drop(owned);
    drop(all);

    // Recursive weighted-median splits until owned + halo fits.
    let mut leaves: Vec<Rect> = Vec::new();
    let mut stack = vec![Rect {
        i0: 0,
        i1: grid.dims[0],
        j0: 0,
        j1: grid.dims[1],
    }];
    while let Some(r) = stack.pop() {
        if p_owned.rect(r) == 0 {
            continue;
        }
        let total = p_all.rect(r.grown(hc, grid.dims));
        // Also stop when few points are owned: the excess is halo (a very dense spot next
        // door), which splitting cannot remove — it would only copy that spot into more halos.
        if total <= params.max_points
            || (r.i1 - r.i0 == 1 && r.j1 - r.j0 == 1)
            || p_owned.rect(r) <= params.max_points / 8
        {
            leaves.push(r);
            continue;
        }
        let Some((a, b)) = best_split(r, &p_owned, &p_all, hc, grid.dims) else {
            leaves.push(r);
            continue;
        };
        // Push the second half first so tiles come out in a coherent sweep.
        stack.push(b);
        stack.push(a);
    }
    tracing::debug!(
        tiles = leaves.len(),
        dims = ?grid.dims,
        cell = grid.cell,
        halo,
        "tiles cut"
    );

    // Cell → owner tile, and cell → tiles whose halo covers it (CSR).
    let n = grid.n();
    let mut owner = vec![u32::MAX; n];
    for (t, r) in leaves.iter().enumerate() {
        for j in r.j0..r.j1 {
            for i in r.i0..r.i1 {
                owner[j * grid.dims[0] + i] = t as u32;
            }
        }
    }
    let mut start = vec![0u32; n + 1];
    let ring = |r: &Rect, f: &mut dyn FnMut(usize)| {
        let g = r.grown(hc, grid.dims);
        for j in g.j0..g.j1 {
            for i in g.i0..g.i1 {
                if !(i >= r.i0 && i < r.i1 && j >= r.j0 && j < r.j1) {
                    f(j * grid.dims[0] + i);
                }
            }
        }
    };
    for r in &leaves {
        ring(r, &mut |c| start[c + 1] += 1);
    }
    for c in 0..n {
        start[c + 1] += start[c];
    }
    let mut fill = start.clone();
    let mut halo_of = vec![0u32; start[n] as usize];
    for (t, r) in leaves.iter().enumerate() {
        ring(r, &mut |c| {
            halo_of[fill[c] as usize] = t as u32;
            fill[c] += 1;
        });
    }
    drop(fill);

    // Distribution, `max_open` tiles per pass over the source.
    let mut files: Vec<Option<TileFile>> = vec![None; leaves.len()];
    let mut bounds = vec![([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]); leaves.len()];
    let max_open = params.max_open.max(1);
    for g0 in (0..leaves.len()).step_by(max_open) {
        let g1 = (g0 + max_open).min(leaves.len());
        let buf = (params.write_buffers / (g1 - g0)).clamp(4096, 1 << 20);
        let mut writers = (g0..g1)
            .map(|_| RecWriter::create(&scratch.file("tile"), buf))
            .collect::<Result<Vec<_>>>()?;
        let mut rd = RecReader::open(source, params.block)?;
        let in_group = |t: u32| (t as usize) >= g0 && (t as usize) < g1;
        while rd.next_block(&mut block)? {
            for r in &block {
                let p = xy(r);
                let c = grid.cell_of(p);
                let o = owner[c];
                if o != u32::MAX && in_group(o) {
                    writers[o as usize - g0].push(r)?;
                    if r.owned {
                        let b = &mut bounds[o as usize];
                        for a in 0..2 {
                            b.0[a] = b.0[a].min(p[a]);
                            b.1[a] = b.1[a].max(p[a]);
                        }
                    }
                }
                for &t in &halo_of[start[c] as usize..start[c + 1] as usize] {
                    if in_group(t) {
                        writers[t as usize - g0].push(&Rec { owned: false, ..*r })?;
                    }
                }
            }
        }
        for (k, w) in writers.into_iter().enumerate() {
            let (owned, total) = (w.owned, w.count);
            let path = w.finish()?;
            files[g0 + k] = Some(TileFile { path, owned, total });
        }
    }
    drop(owner);
    drop(halo_of);

    // Tiles that are still too big: re-partition from their own files (finer grid).
    let mut out = Partition {
        tiles: Vec::new(),
        halo,
        oversize: 0,
    };
    for (t, f) in files.into_iter().enumerate() {
        let Some(f) = f else { continue };
        if f.owned == 0 {
            let _ = std::fs::remove_file(&f.path);
            continue;
        }
        let (blo, bhi) = bounds[t];
        let splittable = (0..2).any(|a| bhi[a] - blo[a] > 2.0 * scale.0[a]);
        if f.total > params.max_points && f.owned > params.max_points / 2 && depth < 6 && splittable
        {
            let sub = partition(
                &f.path,
                blo,
                bhi,
                scale,
                &TilingParams {
                    halo: Some(halo),
                    ..*params
                },
                scratch,
                depth + 1,
            )?;
            let _ = std::fs::remove_file(&f.path);
            out.tiles.extend(sub.tiles);
            out.oversize += sub.oversize;
        } else {
            if f.total > params.max_points {
                tracing::warn!(
                    points = f.total,
                    limit = params.max_points,
                    "a tile cannot be split further (points stacked in one spot); it exceeds the memory plan"
                );
                out.oversize += 1;
            }
            out.tiles.push(f);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn write_source(s: &Scratch, recs: &[Rec]) -> std::path::PathBuf {
        let mut w = RecWriter::create(&s.file("src"), 4096).unwrap();
        for r in recs {
            w.push(r).unwrap();
        }
        w.finish().unwrap()
    }

    /// Any extent gives a grid within the cell cap, in few growth steps: square, a long thin
    /// strip either way round, a point, a line (this looped forever on thin strips once).
    #[test]
    fn grids_fit_the_cell_cap_for_any_extent() {
        for (lo, hi) in [
            ([0.0, 0.0], [1000.0, 1000.0]),
            ([0.0, 0.0], [3400.0, 0.01]),
            ([0.0, 0.0], [0.01, 3400.0]),
            ([5.0, 5.0], [5.0, 5.0]),
            ([0.0, 0.0], [0.0, 1.0e6]),
            ([-1.0e7, 2.0], [1.0e7, 2.0 + 1e-9]),
        ] {
            for max_cells in [1, 7, 4096, 1 << 20] {
                let g = Grid::new(lo, hi, max_cells);
                let n = g.dims[0] * g.dims[1];
                assert!(
                    n as f64 <= max_cells as f64 * 1.1 || n == 1,
                    "{lo:?}..{hi:?} cap {max_cells}: {:?} cells",
                    g.dims
                );
                assert!(g.cell > 0.0 && g.cell.is_finite());
                // Every corner maps into the grid.
                for p in [lo, hi] {
                    assert!(g.cell_of(p) < n);
                }
            }
        }
    }

    /// Every point owned by exactly one tile, tiles within the limit, and every point within
    /// the halo width of a tile's owned area present in that tile.
    #[test]
    fn each_point_owned_once_and_halo_complete() {
        let s = Scratch::new(&std::env::temp_dir()).unwrap();
        let mut rng = Rng::new(5);
        // A dense street strip plus sparse surroundings and one very dense spot.
        let mut recs = Vec::new();
        for i in 0..60_000u64 {
            let (x, y) = if i % 10 == 0 {
                (rng.range(0.0, 1000.0), rng.range(-200.0, 200.0))
            } else if i % 20 == 1 {
                (500.0 + 0.01 * rng.uniform(), 7.0 + 0.01 * rng.uniform())
            } else {
                (rng.range(0.0, 1000.0), rng.range(-10.0, 10.0))
            };
            recs.push(Rec {
                idx: i,
                owned: true,
                ignored: false,
                xyz: [(x * 100.0) as i32, (y * 100.0) as i32, 0],
            });
        }
        let params = TilingParams {
            max_points: 5000,
            halo: Some(3.0),
            engine_patch: (4096, 0.15),
            max_cells: 4096,
            block: 1000,
            write_buffers: 1 << 20,
            max_open: 7,
        };
        let cut = |recs: &[Rec]| {
            let src = write_source(&s, recs);
            let bounds = ([0.0, -200.0], [1000.0, 200.0]);
            partition(
                &src,
                bounds.0,
                bounds.1,
                XyScale([0.01, 0.01]),
                &params,
                &s,
                0,
            )
            .unwrap()
        };
        let part = cut(&recs);
        assert!(part.tiles.len() >= 12, "{} tiles", part.tiles.len());
        assert_eq!(part.oversize, 0);
        let mut owner_count = vec![0u32; recs.len()];
        for t in &part.tiles {
            assert!(t.total <= params.max_points, "tile of {}", t.total);
            let tr = RecReader::open(&t.path, 999).unwrap().read_all().unwrap();
            let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
            for r in tr.iter().filter(|r| r.owned) {
                owner_count[r.idx as usize] += 1;
                for a in 0..2 {
                    lo[a] = lo[a].min(r.xyz[a] as f64 * 0.01);
                    hi[a] = hi[a].max(r.xyz[a] as f64 * 0.01);
                }
            }
            // Halo completeness: brute force over all points near the owned box.
            let have: std::collections::HashSet<u64> = tr.iter().map(|r| r.idx).collect();
            for r in &recs {
                let p = [r.xyz[0] as f64 * 0.01, r.xyz[1] as f64 * 0.01];
                let near = (0..2).all(|a| p[a] >= lo[a] - 3.0 && p[a] <= hi[a] + 3.0);
                if near {
                    assert!(have.contains(&r.idx), "point {} missing from a halo", r.idx);
                }
            }
        }
        assert!(owner_count.iter().all(|&c| c == 1));

        // 6000 points stacked on one spot cannot be split below 5000: one oversize tile, and
        // still every point owned exactly once.
        let mut stacked = recs.clone();
        for (k, r) in stacked.iter_mut().enumerate().take(6000) {
            r.xyz = [70_000, 300, k as i32];
        }
        let part = cut(&stacked);
        assert!(part.oversize >= 1);
        let mut owned = 0u64;
        let mut halo = 0u64;
        for t in &part.tiles {
            owned += t.owned;
            halo += t.total - t.owned;
            // Over the limit only by the stack itself (owned, or as a neighbour's halo).
            assert!(t.total <= params.max_points + 6000, "tile of {}", t.total);
        }
        assert_eq!(owned, stacked.len() as u64);
        // The stack is not copied into ever more halos by endless splitting.
        assert!(halo < 20 * 6000, "{halo} halo points");
    }

    #[test]
    fn auto_halo_follows_density() {
        // 100 points per unit area: a 4096-point patch is 6.4 units wide; halo = 2·0.15·6.4.
        let h = auto_halo(1.0, &[100, 100, 0, 100], (4096, 0.15));
        assert!((h - 1.92).abs() < 1e-6, "{h}");
        assert_eq!(auto_halo(1.0, &[0, 0], (4096, 0.15)), 0.0);
    }
}
