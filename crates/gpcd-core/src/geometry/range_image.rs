//! Range images: the (row, column) grid of a sensor frame, for O(1) neighbourhoods.
//!
//! A spinning LiDAR's returns sit on a grid of laser rings × azimuth steps; a depth camera's
//! on its pixel grid. Neighbours on that grid are found by index arithmetic instead of a 3-D
//! search, and a foreground/background jump between two cells is visible as a range jump
//! between grid neighbours. [`GridLayout`] assigns each point its cell (from an organised
//! frame's row-major index, from a per-point ring, or estimated from the beam elevations of a
//! sensor-frame cloud); [`RangeImage`] answers window queries over the occupied cells.
//!
//! Points are in the sensor frame (or any frame with the sensor at `origin`), metres or any
//! unit; only directions from `origin` are used to place points, never ranges, so radial
//! (range) noise never moves a point to another cell.

use super::Point3;
use rayon::prelude::*;

/// A point's cell: `row` (ring or image row), `col` (azimuth step or image column).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct GridPos {
    pub row: u32,
    pub col: u32,
}

impl GridPos {
    /// No cell (a non-finite point, or one the layout could not place).
    pub const NONE: GridPos = GridPos {
        row: u32::MAX,
        col: u32::MAX,
    };

    /// Whether the point has a cell.
    #[inline]
    pub fn is_some(self) -> bool {
        self.row != u32::MAX
    }
}

/// Every point's cell and the grid's size.
#[derive(Clone, Debug, PartialEq)]
pub struct GridLayout {
    /// One cell per input point ([`GridPos::NONE`] for points without one).
    pub pos: Vec<GridPos>,
    /// Rows of the grid.
    pub rows: u32,
    /// Columns of the grid.
    pub cols: u32,
    /// Whether column `cols − 1` neighbours column 0 (a full 360° sweep).
    pub wrap_cols: bool,
}

/// Largest grid accepted (cells), so a lying ring field cannot allocate without bound.
const MAX_CELLS: u64 = 1 << 28;

/// Rings closer in elevation than this are one ring (radians; 0.05°).
const RING_GAP_RAD: f64 = 0.05f64 * std::f64::consts::PI / 180.0;

#[inline]
fn finite(p: Point3) -> bool {
    p.iter().all(|c| c.is_finite())
}

#[inline]
fn azimuth(p: Point3, o: Point3) -> f64 {
    ((p[1] - o[1]) as f64).atan2((p[0] - o[0]) as f64)
}

#[inline]
fn elevation(p: Point3, o: Point3) -> f64 {
    let (dx, dy, dz) = (
        (p[0] - o[0]) as f64,
        (p[1] - o[1]) as f64,
        (p[2] - o[2]) as f64,
    );
    dz.atan2(dx.hypot(dy))
}

impl GridLayout {
    /// An organised frame (row-major, `width` points per row, like PointCloud2 with
    /// `height > 1`): point `i` is cell `(i / width, i % width)`; non-finite points get none.
    pub fn organised(points: &[Point3], width: u32) -> GridLayout {
        let w = width.max(1) as usize;
        let pos = points
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                if finite(p) {
                    GridPos {
                        row: (i / w) as u32,
                        col: (i % w) as u32,
                    }
                } else {
                    GridPos::NONE
                }
            })
            .collect();
        GridLayout {
            pos,
            rows: points.len().div_ceil(w) as u32,
            cols: w as u32,
            wrap_cols: false,
        }
    }

    /// Rows from a per-point ring (laser index or image row, any numbering), columns from the
    /// azimuth about `origin` in steps estimated from the data. `None` when `rings` does not
    /// match `points` or the grid would be implausibly large.
    pub fn from_rings(points: &[Point3], rings: &[u32], origin: Point3) -> Option<GridLayout> {
        if rings.len() != points.len() {
            return None;
        }
        let n_rows = points
            .iter()
            .zip(rings)
            .filter(|(p, r)| finite(**p) && **r != u32::MAX)
            .map(|(_, &r)| r as u64 + 1)
            .max()?;
        Self::with_rows(points, rings, n_rows, origin)
    }

    /// Estimates rings from the beam elevations about `origin` (a spinning LiDAR in its own
    /// frame: every laser keeps one elevation). `None` when the elevations do not cluster
    /// into at most 256 rings of several points each (not a ring scanner, or not in the
    /// sensor frame): callers then fall back to 3-D neighbours.
    pub fn estimate(points: &[Point3], origin: Point3) -> Option<GridLayout> {
        let mut elev: Vec<(f64, u32)> = points
            .iter()
            .enumerate()
            .filter(|(_, p)| finite(**p))
            .map(|(i, &p)| (elevation(p, origin), i as u32))
            .collect();
        if elev.len() < 16 {
            return None;
        }
        elev.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut rings = vec![0u32; points.len()];
        let mut ring = 0u32;
        let mut ring_start = elev[0].0;
        for w in 0..elev.len() {
            if w > 0 && elev[w].0 - elev[w - 1].0 > RING_GAP_RAD {
                ring += 1;
                ring_start = elev[w].0;
                if ring >= 256 {
                    return None;
                }
            }
            // One laser keeps one elevation: a "ring" spread over more than a few gaps is a
            // continuum (a camera, a tilted or moving sensor), not a laser.
            if elev[w].0 - ring_start > 4.0 * RING_GAP_RAD {
                return None;
            }
            rings[elev[w].1 as usize] = ring;
        }
        let n_rows = ring as u64 + 1;
        if n_rows < 2 || (elev.len() as u64) < 8 * n_rows {
            return None;
        }
        Self::with_rows(points, &rings, n_rows, origin)
    }

    fn with_rows(
        points: &[Point3],
        rings: &[u32],
        n_rows: u64,
        origin: Point3,
    ) -> Option<GridLayout> {
        // The azimuth step: a low quantile of the gaps between sorted azimuths within a ring
        // (most neighbours are one step apart; dropouts only make larger gaps), from up to 8
        // rings spread over the frame and up to 4096 points each (every laser shares the step).
        if n_rows > 4096 {
            return None;
        }
        // One atan2 per point (~5 ms for an HDL-64E frame on one core): in parallel.
        let az: Vec<f64> = points
            .par_iter()
            .zip(rings)
            .with_min_len(4096)
            .map(|(p, &r)| {
                if finite(*p) && r != u32::MAX {
                    azimuth(*p, origin)
                } else {
                    f64::NAN
                }
            })
            .collect();
        let mut count = vec![0u32; n_rows as usize];
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for (&a, &r) in az.iter().zip(rings) {
            if a.is_finite() {
                lo = lo.min(a);
                hi = hi.max(a);
                count[r as usize] += 1;
            }
        }
        let busy: Vec<usize> = (0..n_rows as usize).filter(|&r| count[r] >= 16).collect();
        let pick = busy.len().div_ceil(8).max(1);
        let mut sample: Vec<Option<usize>> = vec![None; n_rows as usize];
        let mut per_ring: Vec<Vec<f64>> = Vec::new();
        for &r in busy.iter().step_by(pick) {
            sample[r] = Some(per_ring.len());
            per_ring.push(Vec::with_capacity((count[r] as usize).min(4096)));
        }
        for (&a, &r) in az.iter().zip(rings) {
            if a.is_finite()
                && let Some(k) = sample[r as usize]
                && per_ring[k].len() < 4096
            {
                per_ring[k].push(a);
            }
        }
        let mut gaps = Vec::new();
        for az in &mut per_ring {
            az.sort_by(f64::total_cmp);
            gaps.extend(az.windows(2).map(|w| w[1] - w[0]).filter(|&g| g > 1e-7));
        }
        if gaps.is_empty() {
            return None;
        }
        let q = gaps.len() / 4;
        gaps.select_nth_unstable_by(q, f64::total_cmp);
        let step = gaps[q];
        let span = hi - lo;
        let wrap = span > 1.7 * std::f64::consts::PI;
        let (start, cols) = if wrap {
            let cols = (std::f64::consts::TAU / step).round().max(1.0);
            (-std::f64::consts::PI, cols)
        } else {
            (lo, (span / step).floor() + 1.0)
        };
        if !cols.is_finite() || n_rows * cols as u64 > MAX_CELLS {
            return None;
        }
        let cols = cols as u32;
        // Cell centres sit on the sample azimuths: shift by half a step so that a sample at
        // k·step lands in the middle of cell k rather than on a border.
        let width = if wrap {
            std::f64::consts::TAU / cols as f64
        } else {
            step
        };
        let pos = az
            .iter()
            .zip(rings)
            .map(|(&a, &r)| {
                if !a.is_finite() {
                    return GridPos::NONE;
                }
                let c = ((a - start) / width + 0.5).floor() as i64;
                let c = if wrap {
                    c.rem_euclid(cols as i64)
                } else {
                    c.clamp(0, cols as i64 - 1)
                };
                GridPos {
                    row: r,
                    col: c as u32,
                }
            })
            .collect();
        Some(GridLayout {
            pos,
            rows: n_rows as u32,
            cols,
            wrap_cols: wrap,
        })
    }

    /// The grid a frame declares: row-major cells when it is organised (`height > 1`), else
    /// rings from a per-point ring field when it has one; `None` when it declares neither
    /// (methods may then estimate rings from the beam elevations or use 3-D neighbours).
    pub fn for_frame(
        points: &[Point3],
        height: u32,
        width: u32,
        rings: Option<&[u32]>,
        origin: Point3,
    ) -> Option<GridLayout> {
        if height > 1 && width as u64 * height as u64 == points.len() as u64 {
            return Some(Self::organised(points, width));
        }
        Self::from_rings(points, rings?, origin)
    }

    /// The cells of a subset of the points (`idx` into the points this layout was built on).
    pub fn select(&self, idx: &[u32]) -> Vec<GridPos> {
        idx.iter()
            .map(|&i| self.pos.get(i as usize).copied().unwrap_or(GridPos::NONE))
            .collect()
    }
}

/// Occupied cells of a grid: which point (index into the positions it was built from) sits
/// in each cell. When two points claim one cell the first keeps it; the other still has its
/// position and can query its window, but is nobody's neighbour.
#[derive(Clone, Debug)]
pub struct RangeImage {
    rows: u32,
    cols: u32,
    wrap_cols: bool,
    cells: Vec<u32>,
}

/// An empty cell.
pub const EMPTY: u32 = u32::MAX;

impl RangeImage {
    /// Indexes `pos` (one per point) on a `rows × cols` grid. Positions outside the grid are
    /// ignored.
    pub fn build(pos: &[GridPos], rows: u32, cols: u32, wrap_cols: bool) -> RangeImage {
        let n_cells = (rows as u64 * cols as u64).min(MAX_CELLS) as usize;
        let mut cells = vec![EMPTY; n_cells];
        for (i, p) in pos.iter().enumerate() {
            if p.row < rows && p.col < cols {
                let c = p.row as usize * cols as usize + p.col as usize;
                if c < n_cells && cells[c] == EMPTY {
                    cells[c] = i as u32;
                }
            }
        }
        RangeImage {
            rows,
            cols,
            wrap_cols,
            cells,
        }
    }

    /// Grid rows.
    pub fn rows(&self) -> u32 {
        self.rows
    }

    /// Grid columns.
    pub fn cols(&self) -> u32 {
        self.cols
    }

    /// The point index of every cell, row-major ([`EMPTY`] where none).
    pub fn cells(&self) -> &[u32] {
        &self.cells
    }

    /// The point in cell `(row, col)`, if any (columns wrap on a 360° grid).
    #[inline]
    pub fn at(&self, row: i64, col: i64) -> Option<u32> {
        if row < 0 || row >= self.rows as i64 {
            return None;
        }
        let col = if self.wrap_cols {
            col.rem_euclid(self.cols as i64)
        } else if col < 0 || col >= self.cols as i64 {
            return None;
        } else {
            col
        };
        let v = *self
            .cells
            .get(row as usize * self.cols as usize + col as usize)?;
        (v != EMPTY).then_some(v)
    }

    /// Appends to `out` every point in the window of `±half_rows × ±half_cols` cells around
    /// `at`, row by row, except `exclude`, as `(point, row offset, column offset)`.
    pub fn window(
        &self,
        at: GridPos,
        half_rows: u32,
        half_cols: u32,
        exclude: u32,
        out: &mut Vec<(u32, i32, i32)>,
    ) {
        if !at.is_some() {
            return;
        }
        let (hr, hc) = (half_rows as i64, half_cols as i64);
        for dr in -hr..=hr {
            for dc in -hc..=hc {
                if let Some(j) = self.at(at.row as i64 + dr, at.col as i64 + dc)
                    && j != exclude
                {
                    out.push((j, dr as i32, dc as i32));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 16-ring, 360° frame with some dropouts, in the sensor frame.
    fn ring_frame() -> (Vec<Point3>, Vec<u32>) {
        let mut pts = Vec::new();
        let mut rings = Vec::new();
        for r in 0..16u32 {
            let elev = (-15.0 + 2.0 * r as f64).to_radians();
            for c in 0..900u32 {
                if (r * 7 + c * 13) % 11 == 0 {
                    continue; // dropout
                }
                let az = -std::f64::consts::PI + c as f64 * std::f64::consts::TAU / 900.0;
                let range = 5.0 + ((c as f64) * 0.05).sin() * 2.0 + r as f64 * 0.1;
                pts.push([
                    (range * elev.cos() * az.cos()) as f32,
                    (range * elev.cos() * az.sin()) as f32,
                    (range * elev.sin()) as f32,
                ]);
                rings.push(r);
            }
        }
        (pts, rings)
    }

    #[test]
    fn estimated_rings_match_the_true_ones() {
        let (pts, rings) = ring_frame();
        let g = GridLayout::estimate(&pts, [0.0; 3]).expect("a ring scanner");
        assert_eq!(g.rows, 16);
        assert!(g.wrap_cols);
        assert_eq!(g.cols, 900);
        for (p, &r) in g.pos.iter().zip(&rings) {
            assert_eq!(p.row, r);
        }
        let from = GridLayout::from_rings(&pts, &rings, [0.0; 3]).unwrap();
        assert_eq!(from, g);
    }

    #[test]
    fn every_cell_holds_one_point_and_window_equals_brute_force() {
        let (pts, rings) = ring_frame();
        let g = GridLayout::from_rings(&pts, &rings, [0.0; 3]).unwrap();
        // One point per cell: no two points share a cell on this frame.
        let mut seen = std::collections::HashSet::new();
        for p in &g.pos {
            assert!(seen.insert(*p), "two points in cell {p:?}");
        }
        let img = RangeImage::build(&g.pos, g.rows, g.cols, g.wrap_cols);
        let mut out = Vec::new();
        for i in (0..pts.len()).step_by(37) {
            out.clear();
            img.window(g.pos[i], 1, 3, i as u32, &mut out);
            let mut got: Vec<u32> = out.iter().map(|t| t.0).collect();
            got.sort_unstable();
            let a = g.pos[i];
            let mut want: Vec<u32> = (0..pts.len() as u32)
                .filter(|&j| j as usize != i)
                .filter(|&j| {
                    let b = g.pos[j as usize];
                    let dc = (b.col as i64 - a.col as i64).rem_euclid(g.cols as i64);
                    let dc = dc.min(g.cols as i64 - dc);
                    (b.row as i64 - a.row as i64).abs() <= 1 && dc <= 3
                })
                .collect();
            want.sort_unstable();
            assert_eq!(got, want, "point {i}");
        }
    }

    #[test]
    fn organised_frames_keep_nan_cells_empty() {
        let mut pts = vec![[1.0f32, 0.0, 0.0]; 12];
        pts[5] = [f32::NAN; 3];
        let g = GridLayout::organised(&pts, 4);
        assert_eq!((g.rows, g.cols), (3, 4));
        assert_eq!(g.pos[6], GridPos { row: 1, col: 2 });
        assert!(!g.pos[5].is_some());
        let img = RangeImage::build(&g.pos, g.rows, g.cols, false);
        let mut out = Vec::new();
        img.window(g.pos[1], 1, 1, 1, &mut out);
        let got: Vec<u32> = out.iter().map(|t| t.0).collect();
        assert_eq!(got, vec![0, 2, 4, 6]); // 5 is NaN: never a neighbour
    }

    #[test]
    fn a_cloud_that_is_not_a_ring_scan_is_refused() {
        let mut s = 1u64;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
        };
        let pts: Vec<Point3> = (0..5000).map(|_| [next(), next(), next()]).collect();
        assert!(GridLayout::estimate(&pts, [0.0; 3]).is_none());
        // A lying ring field (one ring number near u32::MAX) is refused, not allocated.
        let rings: Vec<u32> = (0..5000)
            .map(|i| if i == 0 { u32::MAX - 1 } else { 0 })
            .collect();
        assert!(GridLayout::from_rings(&pts, &rings, [0.0; 3]).is_none());
    }
}
