//! Mixed pixels: returns whose beam footprint straddled a depth edge, so that the sensor
//! reported a range between the near and the far surface ("flying pixels", a point floating
//! in the gap). No move bounded by a few σ can put such a point on a surface (the gap is
//! metres), and pulling it onto one would move it by metres, so `gpcd-scan` flags them
//! instead and leaves them where they are.
//!
//! The test is classical (no learned part): a point that owns a range-image cell is mixed
//! when, along its row (the cells left and right of it) or along its column (the rows above
//! and below), the surface on one side meets its beam more than `t` in front of it and the
//! surface on the other side more than `t` behind it, with `t = sigmas · σ(r)` (σ: the
//! frame's range noise at the point's range). Each side's surface is a line fitted to that
//! side's nearest [`SIDE_CELLS`] (along rows) or [`SIDE_ROWS`] (along columns) returns in the
//! beam frame of the point (depth along its beam against the transverse distance), then
//! extrapolated to its beam, so slanted surfaces (a wall seen at grazing incidence, the
//! ground between rings) predict the point's range, and only a point in the gap between two
//! surfaces is off both in opposite directions. A side needs two returns that continue one
//! surface (each within the bias fit's range fraction of the previous one); sides without
//! them (image edges, sky, dropouts) decide nothing.
//!
//! Ranges are the ones the steps start from (after the per-laser bias calibration), so a
//! laser's offset does not make its row look like a surface in a gap. Cost: two range
//! comparisons per point and direction; only points whose nearest neighbours lie on
//! opposite sides of them by more than `t / 2` get the fits.

use super::features::{Beams, ImageView, NeighbourhoodConfig, Neighbourhoods, NoiseProfile};
use gpcd_core::geometry::range_image::EMPTY;
use rayon::prelude::*;

/// Default threshold of the test, in σ of the range noise (`mixed_sigmas`; 0 turns the
/// detector off), on depth cameras' images: on validation frames (ToF, objects scene, seeds
/// 2001–2003) 6 σ gave precision 0.94 / 0.98 and recall of the floating mixed returns 1.00
/// / 1.00 at σ 1 / 3 cm, 10 σ 1.00 / 1.00 and 0.99 / 0.95.
pub const MIXED_SIGMAS: f32 = 6.0;
/// The same on LiDAR sweeps, where the detector runs only with `mixed_sweeps=true`
/// (off by default: short of precision and recall 0.9 there, and ~20 ms of CPU per HDL-64E
/// frame): 6 / 10 / 15 σ gave precision 0.79 / 0.84 / 0.89 (VLP-16, σ
/// 1 cm) and 0.85 / 0.86 / 0.88 (HDL-64E) at recall of the floating ones 0.50 / 0.47 / 0.43
/// and 0.41 / 0.41 / 0.40 (validation seeds 2001–2003, `scan_rows`).
pub const SWEEP_MIXED_SIGMAS: f32 = 10.0;
/// Sweeps' column-test floor, a fraction of the range ([`MixedConfig::column_floor`]): on
/// validation frames (hdl64-extras, seed 2001, σ 1 cm) 0.01 / 0.02 / 0.04 gave precision
/// 0.65 / 0.74 / 0.83 at recall 0.28 / 0.28 / 0.27.
pub const SWEEP_COLUMN_FLOOR: f32 = 0.04;
/// A mixed return lies off each of the two surfaces by at least this fraction of the gap
/// between them (the simulator's five-sample footprint puts one fifth or more of it on the
/// other surface).
pub const GAP_FRACTION: f32 = 0.1;
/// Cells looked at per side along a row (columns 1..=4 away; a side's surface is its first
/// run of two or more returns there).
pub const SIDE_CELLS: usize = 4;
/// Cells looked at per side along a column (rows 1..=2 away).
pub const SIDE_ROWS: usize = 2;

/// How the detector runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MixedConfig {
    /// Threshold in σ of the range noise; 0 = off.
    pub sigmas: f32,
    /// Also test along columns (rows above and below), for edges that run along a row.
    pub columns: bool,
    /// Along columns the threshold is at least this fraction of the range (sweeps: rows are
    /// lasers, whose range offsets the calibration leaves by a few cm).
    pub column_floor: f32,
}

impl Default for MixedConfig {
    /// The image class's default (rows and columns); sweeps test rows only.
    fn default() -> Self {
        MixedConfig {
            sigmas: MIXED_SIGMAS,
            columns: true,
            column_floor: 0.0,
        }
    }
}

/// One side's returns in the beam frame of the point: (transverse distance, depth along the
/// point's beam minus its range), nearest first.
struct Side {
    n: usize,
    /// Largest range step between two consecutive returns of the side (metres).
    step: f32,
    t: [f32; SIDE_CELLS],
    s: [f32; SIDE_CELLS],
}

impl Side {
    /// Where the side's line meets the point's beam, as an offset from its range (metres):
    /// the intercept of the least-squares line `s = a + b·t`; `None` with fewer than two
    /// returns or a degenerate spread.
    fn intercept(&self) -> Option<f32> {
        if self.n < 2 {
            return None;
        }
        let k = self.n as f64;
        let (mut st, mut ss, mut stt, mut sts) = (0f64, 0f64, 0f64, 0f64);
        for m in 0..self.n {
            let (t, s) = (self.t[m] as f64, self.s[m] as f64);
            st += t;
            ss += s;
            stt += t * t;
            sts += t * s;
        }
        let det = k * stt - st * st;
        if det.is_nan() || det.abs() <= 1e-12 {
            return None;
        }
        Some(((ss * stt - st * sts) / det) as f32)
    }
}

/// The mixed pixels of a range-image frame (`flags[i]` true for a mixed point `i`), at the
/// beams' current ranges (metres). All false on k-NN neighbourhoods (no rows or columns) or
/// with `mixed.sigmas` ≤ 0. `cfg`: the frame class's neighbourhood settings (its
/// `bias_cross_fraction` bounds the range step between two returns of one side's surface).
pub fn detect(
    beams: &Beams,
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    mixed: &MixedConfig,
) -> Vec<bool> {
    let n = beams.ranges.len();
    let Some(img) = nb.image() else {
        return vec![false; n];
    };
    if mixed.sigmas.is_nan() || mixed.sigmas <= 0.0 || img.n_rows == 0 || img.cols == 0 {
        return vec![false; n];
    }
    (0..n)
        .into_par_iter()
        .with_min_len(4096)
        .map(|i| img.owns_cell(i) && is_mixed(beams, &img, noise, cfg, mixed, i))
        .collect()
}

/// Whether point `i` (owning its cell) is in a gap along its row or its column.
fn is_mixed(
    beams: &Beams,
    img: &ImageView<'_>,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    mixed: &MixedConfig,
    i: usize,
) -> bool {
    let r = beams.ranges[i];
    if r.is_nan() || r <= 0.0 {
        return false;
    }
    let sigma = noise.at(r);
    let t = mixed.sigmas * sigma;
    let p = img.pos[i];
    let (row, col) = (p.row as isize, p.col as isize);
    let along_row = |step: isize| -> Option<u32> {
        let mut c = col + step;
        if c < 0 || c >= img.cols as isize {
            if !img.wrap {
                return None;
            }
            c = c.rem_euclid(img.cols as isize);
        }
        let j = img.cells[row as usize * img.cols + c as usize];
        (j != EMPTY).then_some(j)
    };
    let along_col = |step: isize| -> Option<u32> {
        let rr = row + step;
        if rr < 0 || rr >= img.n_rows as isize {
            return None;
        }
        let j = img.cells[rr as usize * img.cols + col as usize];
        (j != EMPTY).then_some(j)
    };
    let at = Gap { r, sigma, t };
    let at_col = Gap {
        t: t.max(mixed.column_floor * r),
        ..at
    };
    in_gap(beams, i, at, cfg, SIDE_CELLS, &along_row)
        || (mixed.columns && in_gap(beams, i, at_col, cfg, SIDE_ROWS, &along_col))
}

/// The point under test: its range, the range noise there and the threshold (metres).
#[derive(Clone, Copy)]
struct Gap {
    r: f32,
    sigma: f32,
    t: f32,
}

/// The test along one direction: `cell(±k)` is the point `k` cells away on either side
/// (`None` when empty or outside the image).
fn in_gap(
    beams: &Beams,
    i: usize,
    at: Gap,
    cfg: &NeighbourhoodConfig,
    cells: usize,
    cell: &impl Fn(isize) -> Option<u32>,
) -> bool {
    let Gap { r, sigma, t } = at;
    // Gate: some return on one side lies more than t / 2 in front of the point and one on
    // the other side more than t / 2 behind it (most points stop here).
    let half = 0.5 * t;
    // (some return more than t / 2 in front, some more than t / 2 behind) on one side.
    #[inline(always)]
    fn spread(
        beams: &Beams,
        r: f32,
        half: f32,
        cells: usize,
        dir: isize,
        cell: &impl Fn(isize) -> Option<u32>,
    ) -> (bool, bool) {
        let (mut front, mut behind) = (false, false);
        for k in 1..=cells as isize {
            if let Some(j) = cell(dir * k) {
                let d = beams.ranges[j as usize] - r;
                front |= d < -half;
                behind |= d > half;
            }
        }
        (front, behind)
    }
    let (lo_front, lo_behind) = spread(beams, r, half, cells, -1, cell);
    if !(lo_front || lo_behind) {
        return false;
    }
    let (hi_front, hi_behind) = spread(beams, r, half, cells, 1, cell);
    if !((lo_behind && hi_front) || (lo_front && hi_behind)) {
        return false;
    }
    // Each side's surface meets the beam beyond t, and beyond the side's own range step
    // between its returns (the ground between rings, where every row steps, is no gap).
    let side = |dir: isize| {
        let s = side_of(beams, i, r, cfg, cells, dir, cell);
        s.intercept().filter(|a| a.abs() > t.max(s.step))
    };
    let (Some(lo), Some(hi)) = (side(-1), side(1)) else {
        return false;
    };
    // On opposite sides of the point, with a depth edge between them (the feature pass's
    // threshold: no gap smaller than the jumps its fits already accept).
    let edge = (cfg.edge_sigmas * sigma).max(cfg.edge_fraction * r);
    // And off each surface by at least GAP_FRACTION of the gap: a return that close to one
    // surface (a curved silhouette, a blend almost all of one surface) is left to the steps.
    let gap = (hi - lo).abs();
    lo * hi < 0.0 && gap > edge && lo.abs().min(hi.abs()) > GAP_FRACTION * gap
}

/// The returns of one side (`dir` = ±1) that continue one surface: the first run of at
/// least two consecutive returns (each within the bias fit's range fraction of the one
/// before) among the nearest `cells`, so that up to `cells − 2` nearer returns that fit
/// nothing (another mixed return beside this one) are passed over. `n = 0` without a run.
fn side_of(
    beams: &Beams,
    i: usize,
    r: f32,
    cfg: &NeighbourhoodConfig,
    cells: usize,
    dir: isize,
    cell: &impl Fn(isize) -> Option<u32>,
) -> Side {
    let u = beams.dirs[i];
    let mut side = Side {
        n: 0,
        step: 0.0,
        t: [0.0; SIDE_CELLS],
        s: [0.0; SIDE_CELLS],
    };
    let mut ranges = [0f32; SIDE_CELLS];
    let mut idx = [0u32; SIDE_CELLS];
    let mut m = 0;
    for k in 1..=cells.min(SIDE_CELLS) as isize {
        if let Some(j) = cell(dir * k) {
            ranges[m] = beams.ranges[j as usize];
            idx[m] = j;
            m += 1;
        }
    }
    let joins = |a: usize| (ranges[a + 1] - ranges[a]).abs() <= cfg.bias_cross_fraction * ranges[a];
    let Some(first) = (0..m.saturating_sub(1)).find(|&a| joins(a)) else {
        return side;
    };
    let mut last = first + 1;
    while last + 1 < m && joins(last) {
        last += 1;
    }
    for a in first..=last {
        let (j, rj) = (idx[a] as usize, ranges[a]);
        if a > first {
            side.step = side.step.max((rj - ranges[a - 1]).abs());
        }
        let d = beams.dirs[j];
        // The neighbour relative to the point on its beam at range r: w = d·rj − u·r.
        let w = [
            d[0] * rj - u[0] * r,
            d[1] * rj - u[1] * r,
            d[2] * rj - u[2] * r,
        ];
        let s = w[0] * u[0] + w[1] * u[1] + w[2] * u[2];
        let tr = [w[0] - s * u[0], w[1] - s * u[1], w[2] - s * u[2]];
        side.t[side.n] = (tr[0] * tr[0] + tr[1] * tr[1] + tr[2] * tr[2]).sqrt();
        side.s[side.n] = s;
        side.n += 1;
    }
    side
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::geometry::{GridPos, Point3};
    use gpcd_core::util::Rng;

    /// A 16-ring, 900-column sweep (2° rings from −15°, full circle) of a far wall at
    /// 12 m with a near box at 6 m in front of it (columns 300..340, rows 0..10), range noise
    /// σ = 1 cm. With `mixed`, the cells on the box's left and right edges (columns 299 and
    /// 340, rows 0..10) and on its top edge (row 10, columns 301..339) hold returns averaged
    /// over both surfaces (one fifth of the footprint on the other one, as the simulator's
    /// five-sample footprint gives). Returns points, cells and the injected indices.
    fn step_scene(mixed: bool, seed: u64) -> (Vec<Point3>, Vec<GridPos>, Vec<usize>) {
        let mut rng = Rng::new(seed);
        let (mut pts, mut pos, mut injected) = (Vec::new(), Vec::new(), Vec::new());
        let near = |r: u32, c: u32| r < 10 && (300..340).contains(&c);
        for row in 0..16u32 {
            let el = (-15.0 + 2.0 * row as f64).to_radians();
            for col in 0..900u32 {
                let az = -std::f64::consts::PI + (col as f64 + 0.5) * std::f64::consts::TAU / 900.0;
                let side_edge = row < 10 && (col == 299 || col == 340);
                let top_edge = row == 10 && (301..339).contains(&col);
                let mut t = if near(row, col) { 6.0 } else { 12.0 };
                if mixed && (side_edge || top_edge) {
                    // Centre on the far wall, one footprint sample on the box.
                    t = 0.8 * 12.0 + 0.2 * 6.0;
                    injected.push(pts.len());
                }
                let m = t + 0.01 * rng.normal();
                let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                pts.push([(m * d[0]) as f32, (m * d[1]) as f32, (m * d[2]) as f32]);
                pos.push(GridPos { row, col });
            }
        }
        (pts, pos, injected)
    }

    fn flags_of(pts: &[Point3], pos: &[GridPos], m: &MixedConfig) -> Vec<bool> {
        let cfg = NeighbourhoodConfig::default();
        let nb = Neighbourhoods::from_grid(pos, true, &cfg);
        let beams = Beams::new(pts, [0.0; 3]);
        detect(&beams, &nb, &NoiseProfile::constant(0.01), &cfg, m)
    }

    #[test]
    fn returns_in_the_gap_of_a_step_are_flagged_and_its_surfaces_are_not() {
        let (pts, pos, injected) = step_scene(true, 3);
        let flags = flags_of(&pts, &pos, &MixedConfig::default());
        let missed: Vec<usize> = injected.iter().copied().filter(|&i| !flags[i]).collect();
        assert!(missed.is_empty(), "mixed returns not flagged: {missed:?}");
        let wrong: Vec<GridPos> = (0..pts.len())
            .filter(|&i| flags[i] && !injected.contains(&i))
            .map(|i| pos[i])
            .collect();
        assert!(wrong.is_empty(), "surface points flagged: {wrong:?}");
        // Without the column test the top edge (a row of mixed returns) is not found, the
        // side edges still are.
        let rows_only = MixedConfig {
            columns: false,
            ..MixedConfig::default()
        };
        let flags = flags_of(&pts, &pos, &rows_only);
        let top = injected.iter().filter(|&&i| pos[i].row == 10).count();
        let found = injected.iter().filter(|&&i| flags[i]).count();
        assert_eq!(found, injected.len() - top);
        // Off: nothing.
        let off = MixedConfig {
            sigmas: 0.0,
            ..MixedConfig::default()
        };
        assert!(!flags_of(&pts, &pos, &off).contains(&true));
    }

    #[test]
    fn a_frame_without_mixed_returns_gets_no_flags() {
        for seed in 1..4 {
            let (pts, pos, injected) = step_scene(false, seed);
            assert!(injected.is_empty());
            let flags = flags_of(&pts, &pos, &MixedConfig::default());
            let n = flags.iter().filter(|&&f| f).count();
            assert_eq!(
                n, 0,
                "seed {seed}: {n} flags on a frame without mixed returns"
            );
        }
    }

    #[test]
    fn slanted_ground_is_not_a_gap() {
        // The ground seen by 64 rings 0.4° apart (ranges 4–20 m, adjacent rings several
        // per cent apart) and a wall at grazing incidence along the rows: continuous
        // surfaces whose ranges step between neighbours.
        let mut rng = Rng::new(9);
        let (mut pts, mut pos) = (Vec::new(), Vec::new());
        for row in 0..40u32 {
            let el = (-24.0 + 0.4 * row as f64).to_radians();
            for col in 0..600u32 {
                let az = (col as f64 * 0.1 - 30.0).to_radians();
                let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                // Ground z = −1.8, or the wall y = 3 where the beam meets it first.
                let t_ground = 1.8 / -d[2];
                let t_wall = if d[1] > 1e-6 {
                    3.0 / d[1]
                } else {
                    f64::INFINITY
                };
                let t = t_ground.min(t_wall) + 0.01 * rng.normal();
                pts.push([(t * d[0]) as f32, (t * d[1]) as f32, (t * d[2]) as f32]);
                pos.push(GridPos { row, col });
            }
        }
        let cfg = NeighbourhoodConfig::default();
        let nb = Neighbourhoods::from_grid(&pos, false, &cfg);
        let beams = Beams::new(&pts, [0.0; 3]);
        let flags = detect(
            &beams,
            &nb,
            &NoiseProfile::constant(0.01),
            &cfg,
            &MixedConfig::default(),
        );
        let n = flags.iter().filter(|&&f| f).count();
        // The ground–wall corner is a crease, not a gap: at most a handful of its cells.
        assert!(n * 1000 < pts.len(), "{n} of {} flagged", pts.len());
    }
}
