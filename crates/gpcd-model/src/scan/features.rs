//! The per-point inputs of the scan network: range fits over range-image (or k-NN)
//! neighbourhoods, in units of the frame's range noise.
//!
//! Every point moves only along its beam, so a frame is described by fixed beam directions
//! (unit vectors from the sensor origin, taken once from the input) and one range per point
//! that the steps update. Neighbourhoods are built once per frame ([`Neighbourhoods`]) and
//! shared by the noise estimate and every step. A neighbour whose range differs from the
//! point's by more than the depth-edge threshold is not used (no averaging across a
//! foreground/background jump) and is counted as rejected.
//!
//! Feature order (all clipped to ±[`CLIP`]; σ is the frame's range noise at the point's range):
//!
//! | # | feature |
//! |---|---|
//! | 0 | (range at which the beam meets the plane of all neighbours ([`beam_coords`]) − r) / σ |
//! | 1 | (same, same-row neighbours only, `r ≈ a + c·Δcol`) / σ |
//! | 2 | (same, other-row neighbours only) / σ — sees a per-laser range bias |
//! | 3 | RMS residual of the fit of 0, / σ |
//! | 4 | ln(1 + tan(incidence)) from the plane of 0 |
//! | 5 | used neighbours / window size |
//! | 6 | rejected (depth-edge) neighbours / window size |
//! | 7 | the point's row: median of feature 2 over the row (a laser's bias, frame-wide) |
//! | 8 | ln(range) / 4 |
//! | 9 | 1 on a range image, 0 on k-NN neighbourhoods |
//! | 10 | (mean range of the used neighbours − r) / σ (k-NN: median) |
//! | 11 | (range predicted by a quadratic along the row − r) / σ |
//! | 12 | 1 when feature 1 had ≥ 2 neighbours |
//! | 13 | 1 when feature 2 had ≥ 3 neighbours |
//! | 14 | (linear fit along the row over ±1 columns − r) / σ |
//! | 15 | (linear fit along the row over ±`half_cols_row` columns − r) / σ |
//! | 16 | (quadratic fit along the row over ±`half_cols_row` − r) / σ |
//! | 17 | RMS residual of 16, / σ |
//! | 18, 19 | (range of the left / right neighbour in the row − r) / σ |
//!
//! Same-row neighbours reach ±`half_cols_row` columns; the plane fits (0, 2, 3, 4) use
//! ±`half_cols` in every row.
//!
//! On k-NN neighbourhoods (unorganised depth clouds) features 0, 1, 11, 14, 15 and 16 are the
//! range at which the beam meets the PCA plane of the neighbours, 3 and 17 its RMS, 4 the
//! beam's incidence |cos| on that plane, 2, 7, 9, 13, 18 and 19 are 0.

use gpcd_core::geometry::knn::knn_self;
use gpcd_core::geometry::range_image::EMPTY;
use gpcd_core::geometry::{GridPos, Point3, RangeImage};
use gpcd_denoise::classical::local::sym3_eigen;
use rayon::prelude::*;

/// Rounds of per-row bias calibration (inference default and training).
pub const BIAS_ROUNDS: usize = 3;
/// Fits per range-image row and bias round (a row's median needs a few hundred, not every
/// point), and at most this many times 40 per round in all.
pub const BIAS_FITS_PER_ROW: usize = 300;
/// Residuals the noise profile is estimated from (frames are thinned to about this many).
pub const NOISE_SAMPLES: usize = 8_000;
/// Largest per-row bias correction, metres (inference default and training).
pub const BIAS_BOUND_M: f32 = 0.3;

/// Number of features per point.
pub const N_FEATURES: usize = 20;
/// Features are clipped to ±CLIP.
pub const CLIP: f32 = 8.0;

/// How neighbourhoods are formed and which neighbours count.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NeighbourhoodConfig {
    /// Range-image window: ±rows.
    pub half_rows: u32,
    /// Range-image window: ±columns in the other rows (and for the plane fits).
    pub half_cols: u32,
    /// Range-image window: ±columns in the point's own row (the row fits).
    pub half_cols_row: u32,
    /// Neighbours per point on k-NN neighbourhoods.
    pub k: usize,
    /// A neighbour is across a depth edge when its range differs by more than
    /// `max(edge_sigmas · σ, edge_fraction · range)`.
    pub edge_sigmas: f32,
    /// See `edge_sigmas` (fraction of the point's range).
    pub edge_fraction: f32,
    /// Range-image windows continue across the seam of a full 360° sweep (`false`: they
    /// stop at the first and last columns, as when the shipped model was trained).
    pub wrap: bool,
    /// Per-row bias calibration: other-row neighbours within this fraction of a point's
    /// range enter its plane fits ([`super::row_bias::calibrate_row_bias`]).
    pub bias_cross_fraction: f32,
}

impl Default for NeighbourhoodConfig {
    fn default() -> Self {
        NeighbourhoodConfig {
            half_rows: 1,
            half_cols: 3,
            half_cols_row: 8,
            k: 16,
            edge_sigmas: 6.0,
            edge_fraction: 0.02,
            wrap: true,
            bias_cross_fraction: CROSS_EDGE_FRACTION,
        }
    }
}

/// Most neighbours one point can have (a full range-image window at the largest settings).
pub const MAX_NEIGHBOURS: usize = 2 * 16 + 1 + 2 * 3 * (2 * 8 + 1);

/// A per-point neighbour buffer (on the stack): (neighbour, Δrow, Δcol).
pub type NeighbourBuf = [(u32, i8, i8); MAX_NEIGHBOURS];

/// An empty [`NeighbourBuf`].
pub const fn neighbour_buf() -> NeighbourBuf {
    [(0, 0, 0); MAX_NEIGHBOURS]
}

/// Fixed per-frame neighbourhoods: a range image walked on the fly (each point's window is
/// read from the occupied cells, no lists stored), or k-NN lists (CSR) for clouds without a
/// grid. Built once per frame and shared by the noise estimate, the bias calibration and
/// every step.
#[derive(Clone, Debug)]
pub struct Neighbourhoods {
    /// Cells in a full window (the denominator of features 5 and 6).
    pub window: usize,
    /// Range-image neighbourhoods (true) or k-NN (false).
    pub grid: bool,
    /// Row of each point (range image; `u32::MAX` otherwise), for the per-row bias.
    pub rows: Vec<u32>,
    inner: Inner,
}

#[derive(Clone, Debug)]
enum Inner {
    Image {
        pos: Vec<GridPos>,
        /// Point index per cell (`EMPTY` when none), `n_rows × cols` row-major.
        cells: Vec<u32>,
        n_rows: i32,
        cols: i32,
        /// Column `cols − 1` neighbours column 0 (a full 360° sweep).
        wrap: bool,
        hr: i32,
        hc: i32,
        hcr: i32,
    },
    Knn {
        offsets: Vec<u32>,
        entries: Vec<u32>,
    },
}

impl Neighbourhoods {
    /// Range-image neighbourhoods from each point's cell (`pos`, one per point): the own row
    /// ±`half_cols_row` columns, the other rows within ±`half_rows` at ±`half_cols`. With
    /// `wrap` (a full 360° sweep, [`sweeps_full_circle`]) the windows continue across the
    /// seam between the last column and the first; column offsets stay signed distances.
    pub fn from_grid(pos: &[GridPos], wrap: bool, cfg: &NeighbourhoodConfig) -> Neighbourhoods {
        let wrap = wrap && cfg.wrap;
        let rows = pos.iter().filter(|p| p.is_some()).map(|p| p.row + 1).max();
        let cols = pos.iter().filter(|p| p.is_some()).map(|p| p.col + 1).max();
        let (rows, cols) = (rows.unwrap_or(0), cols.unwrap_or(0));
        let img = RangeImage::build(pos, rows, cols, false);
        // A window never reaches round to meet itself.
        let widest = if wrap {
            (cols.saturating_sub(1) / 2).max(1)
        } else {
            u32::MAX
        };
        let hr = cfg.half_rows.min(3);
        let hc = cfg.half_cols.min(8).min(widest);
        let hcr = cfg.half_cols_row.clamp(hc, 16).min(widest);
        Neighbourhoods {
            window: (2 * hcr + 2 * hr * (2 * hc + 1)) as usize,
            grid: true,
            rows: pos
                .iter()
                .map(|p| if p.is_some() { p.row } else { u32::MAX })
                .collect(),
            inner: Inner::Image {
                pos: pos.to_vec(),
                cells: img.cells().to_vec(),
                n_rows: img.rows() as i32,
                cols: img.cols() as i32,
                wrap,
                hr: hr as i32,
                hc: hc as i32,
                hcr: hcr as i32,
            },
        }
    }

    /// k-NN neighbourhoods (3-D, on the input positions) for clouds without a grid.
    pub fn from_knn(points: &[Point3], cfg: &NeighbourhoodConfig) -> Neighbourhoods {
        let k = cfg.k.clamp(3, 64).min(points.len().saturating_sub(1));
        let nb = knn_self(points, k, false);
        let mut offsets = Vec::with_capacity(points.len() + 1);
        let mut entries = Vec::with_capacity(points.len() * k);
        offsets.push(0u32);
        for i in 0..points.len() {
            if k > 0 {
                let start = entries.len();
                for &j in nb.row(i) {
                    // Rows are padded by repeating the last neighbour: keep each once.
                    if !entries[start..].contains(&j) {
                        entries.push(j);
                    }
                }
            }
            offsets.push(entries.len() as u32);
        }
        Neighbourhoods {
            window: k.max(1),
            grid: false,
            rows: vec![u32::MAX; points.len()],
            inner: Inner::Knn { offsets, entries },
        }
    }

    /// On a range image, the neighbours of point `i` in its own row within ±`half` columns;
    /// on k-NN neighbourhoods, all of them ([`Neighbourhoods::gather`]).
    #[inline]
    pub fn gather_row<'b>(
        &self,
        i: usize,
        half: i32,
        buf: &'b mut NeighbourBuf,
    ) -> &'b [(u32, i8, i8)] {
        let Inner::Image {
            pos,
            cells,
            cols,
            wrap,
            hcr,
            ..
        } = &self.inner
        else {
            return self.gather(i, buf);
        };
        let p = pos[i];
        if !p.is_some() {
            return &buf[..0];
        }
        let half = if *wrap { half.min(*hcr) } else { half };
        let base = p.row as usize * *cols as usize;
        let mut n = 0;
        for_columns(p.col as i32, half, *cols, *wrap, |c, dc| {
            let j = cells[base + c];
            if j != EMPTY && j as usize != i && n < MAX_NEIGHBOURS {
                buf[n] = (j, 0, dc as i8);
                n += 1;
            }
        });
        &buf[..n]
    }

    /// Writes the neighbours of point `i` into `buf` and returns them.
    #[inline]
    pub fn gather<'b>(&self, i: usize, buf: &'b mut NeighbourBuf) -> &'b [(u32, i8, i8)] {
        let mut n = 0usize;
        let mut push = |j, dr, dc| {
            if n < MAX_NEIGHBOURS {
                buf[n] = (j, dr, dc);
                n += 1;
            }
        };
        match &self.inner {
            Inner::Image { .. } => self.visit_image(i, true, &mut push),
            Inner::Knn { offsets, entries } => {
                for &j in &entries[offsets[i] as usize..offsets[i + 1] as usize] {
                    push(j, 0, 0);
                }
            }
        }
        &buf[..n]
    }

    /// On a range image, calls `f(j, Δrow, Δcol)` for each neighbour `j` of point `i` (rows
    /// `-half_rows..=half_rows` in order, the own row only with `own_row`, columns left to
    /// right); nothing on k-NN
    /// neighbourhoods. Inlined into the per-point loops (one call site of `f`, so the
    /// compiler folds `f` in too): no neighbour list is written.
    #[inline(always)]
    pub fn visit_image(&self, i: usize, own_row: bool, mut f: impl FnMut(u32, i8, i8)) {
        let Inner::Image {
            pos,
            cells,
            n_rows,
            cols,
            wrap,
            hr,
            hc,
            hcr,
        } = &self.inner
        else {
            return;
        };
        let p = pos[i];
        if !p.is_some() {
            return;
        }
        let (row, col) = (p.row as i32, p.col as i32);
        for dr in (-*hr).max(-row)..=(*hr).min(*n_rows - 1 - row) {
            if dr == 0 && !own_row {
                continue;
            }
            let r = row + dr;
            let half = if dr == 0 { *hcr } else { *hc };
            let base = r as usize * *cols as usize;
            // Clipped at the image's edges, or continued round them with `wrap` (`half` <
            // `cols` / 2 there, so one step round suffices and no column comes twice). One
            // call site of `f`, so it is inlined.
            let (lo, hi) = if *wrap {
                (-half, half)
            } else {
                ((-half).max(-col), half.min(*cols - 1 - col))
            };
            for dc in lo..=hi {
                let mut c = col + dc;
                if c < 0 {
                    c += *cols;
                } else if c >= *cols {
                    c -= *cols;
                }
                let j = cells[base + c as usize];
                if j != EMPTY && j as usize != i {
                    f(j, dr as i8, dc as i8);
                }
            }
        }
    }
}

impl Neighbourhoods {
    /// These neighbourhoods with the points where `drop[i]` is true taken out: they own no
    /// cell, are no one's neighbour and have no row (their own features are then those of a
    /// point without neighbours). k-NN neighbourhoods come back unchanged. Takes `self`
    /// (no copy of the image: a depth camera's is several MB).
    pub fn without(self, drop: &[bool]) -> Neighbourhoods {
        let mut out = self;
        if let Inner::Image {
            pos, cells, cols, ..
        } = &mut out.inner
        {
            for (i, _) in drop.iter().enumerate().filter(|(_, d)| **d) {
                let Some(p) = pos.get_mut(i) else {
                    break;
                };
                if p.is_some() {
                    let c = p.row as usize * *cols as usize + p.col as usize;
                    if cells.get(c) == Some(&(i as u32)) {
                        cells[c] = EMPTY;
                    }
                    *p = GridPos::NONE;
                    out.rows[i] = u32::MAX;
                }
            }
        }
        out
    }
}

/// A range image's cells and window sizes, for the cell-order feature pass
/// ([`super::pass`]).
pub(super) struct ImageView<'a> {
    /// Point index per cell (`EMPTY` when none), `n_rows × cols` row-major.
    pub cells: &'a [u32],
    /// Each point's cell.
    pub pos: &'a [GridPos],
    pub n_rows: usize,
    pub cols: usize,
    /// Column `cols − 1` neighbours column 0.
    pub wrap: bool,
    /// ±rows, ±columns in the other rows, ±columns in the own row.
    pub hr: i32,
    pub hc: i32,
    pub hcr: i32,
}

impl ImageView<'_> {
    /// Whether point `i` is the one its cell holds.
    #[inline]
    pub fn owns_cell(&self, i: usize) -> bool {
        let p = self.pos[i];
        p.is_some()
            && (p.row as usize) < self.n_rows
            && (p.col as usize) < self.cols
            && self.cells.get(p.row as usize * self.cols + p.col as usize) == Some(&(i as u32))
    }
}

impl Neighbourhoods {
    /// The range image behind these neighbourhoods (`None` on k-NN).
    pub(super) fn image(&self) -> Option<ImageView<'_>> {
        match &self.inner {
            Inner::Image {
                pos,
                cells,
                n_rows,
                cols,
                wrap,
                hr,
                hc,
                hcr,
            } => Some(ImageView {
                cells,
                pos,
                n_rows: *n_rows as usize,
                cols: *cols as usize,
                wrap: *wrap,
                hr: *hr,
                hc: *hc,
                hcr: *hcr,
            }),
            Inner::Knn { .. } => None,
        }
    }
}

/// Calls `f(column, Δcol)` for the columns within ±`half` of `col` in a row of `cols`,
/// left to right: clipped at the image's edges, or continued round them with `wrap`
/// (`half` < `cols` / 2 there, so no column comes twice).
#[inline(always)]
fn for_columns(col: i32, half: i32, cols: i32, wrap: bool, mut f: impl FnMut(usize, i32)) {
    if wrap {
        for dc in -half..=half {
            f((col + dc).rem_euclid(cols) as usize, dc);
        }
    } else {
        for c in (col - half).max(0)..=(col + half).min(cols - 1) {
            f(c as usize, c - col);
        }
    }
}

/// Whether a grid's columns go once round the sensor (a spinning LiDAR's full sweep), so
/// that the last column neighbours the first: the points' azimuths about `origin` span more
/// than 1.7π and the first and last columns' mean azimuths lie within three column widths
/// of each other across ±π. A camera's image (a sector), a tile of a sweep, or a grid whose
/// columns are not azimuth-ordered gives `false`.
pub fn sweeps_full_circle(points: &[Point3], pos: &[GridPos], origin: Point3) -> bool {
    let Some(last) = pos.iter().filter(|p| p.is_some()).map(|p| p.col).max() else {
        return false;
    };
    if last < 8 {
        return false;
    }
    let azimuth = |p: &Point3| ((p[1] - origin[1]) as f64).atan2((p[0] - origin[0]) as f64);
    // The span from every 8th point (an atan2 per point costs ~3 ms on an HDL-64E frame), in
    // parallel (min and max do not depend on the order).
    let (lo, hi) = points
        .par_iter()
        .zip(pos)
        .enumerate()
        .with_min_len(4096)
        .filter(|(i, (_, g))| i % 8 == 0 && g.is_some())
        .map(|(_, (p, _))| azimuth(p))
        .fold(
            || (f64::INFINITY, f64::NEG_INFINITY),
            |(lo, hi), a| (lo.min(a), hi.max(a)),
        )
        .reduce(
            || (f64::INFINITY, f64::NEG_INFINITY),
            |a, b| (a.0.min(b.0), a.1.max(b.1)),
        );
    // Unit-vector sums of the first and last columns' azimuths.
    let (mut first, mut end) = ([0.0f64; 2], [0.0f64; 2]);
    for (p, g) in points.iter().zip(pos) {
        if !g.is_some() {
            continue;
        }
        let acc = if g.col == 0 {
            &mut first
        } else if g.col == last {
            &mut end
        } else {
            continue;
        };
        let a = azimuth(p);
        acc[0] += a.cos();
        acc[1] += a.sin();
    }
    if hi - lo < 1.7 * std::f64::consts::PI || first == [0.0; 2] || end == [0.0; 2] {
        return false;
    }
    let gap = (first[1].atan2(first[0]) - end[1].atan2(end[0])).abs();
    let gap = gap.min(std::f64::consts::TAU - gap);
    gap < 3.0 * std::f64::consts::TAU / (last + 1) as f64
}

/// A frame seen from its sensor: unit beam directions (fixed) and ranges (updated by steps).
#[derive(Clone, Debug)]
pub struct Beams {
    /// Sensor position in the points' frame.
    pub origin: Point3,
    /// Unit direction of each point's beam.
    pub dirs: Vec<[f32; 3]>,
    /// Range of each point along its beam (same unit as the points).
    pub ranges: Vec<f32>,
}

impl Beams {
    /// Beams of `points` (all finite, none at the origin) seen from `origin`.
    pub fn new(points: &[Point3], origin: Point3) -> Beams {
        let (dirs, ranges): (Vec<[f32; 3]>, Vec<f32>) = points
            .par_iter()
            .with_min_len(4096)
            .map(|p| {
                let d = [
                    (p[0] - origin[0]) as f64,
                    (p[1] - origin[1]) as f64,
                    (p[2] - origin[2]) as f64,
                ];
                let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let inv = if r > 0.0 { 1.0 / r } else { 0.0 };
                let dir = [
                    (d[0] * inv) as f32,
                    (d[1] * inv) as f32,
                    (d[2] * inv) as f32,
                ];
                (dir, r as f32)
            })
            .unzip();
        Beams {
            origin,
            dirs,
            ranges,
        }
    }

    /// The point at range `r` on beam `i`.
    #[inline]
    pub fn point(&self, i: usize, r: f32) -> Point3 {
        let (o, d) = (self.origin, self.dirs[i]);
        [o[0] + r * d[0], o[1] + r * d[1], o[2] + r * d[2]]
    }
}

/// Range noise as a function of range: piecewise linear through per-bin robust estimates.
#[derive(Clone, Debug, PartialEq)]
pub struct NoiseProfile {
    /// (range, σ) knots, range ascending.
    pub knots: Vec<(f32, f32)>,
}

impl NoiseProfile {
    /// One σ at every range.
    pub fn constant(sigma: f32) -> NoiseProfile {
        NoiseProfile {
            knots: vec![(0.0, sigma)],
        }
    }

    /// σ at range `r`.
    pub fn at(&self, r: f32) -> f32 {
        let k = &self.knots;
        if k.len() == 1 || r <= k[0].0 {
            return k[0].1;
        }
        for w in k.windows(2) {
            if r <= w[1].0 {
                let f = (r - w[0].0) / (w[1].0 - w[0].0).max(f32::MIN_POSITIVE);
                return w[0].1 + f * (w[1].1 - w[0].1);
            }
        }
        k[k.len() - 1].1
    }

    /// Estimates σ(range) from the frame: the residual of each point against a fit of its
    /// neighbours (same row on a range image), scaled robustly (1.4826 · median |e|) in up
    /// to 8 range bins (equal count, each at least 25 % wide in range). Falls back to a tiny σ (1e-5 of the median range)
    /// when too few points have fits.
    pub fn estimate(beams: &Beams, nb: &Neighbourhoods, cfg: &NeighbourhoodConfig) -> Self {
        let n = beams.ranges.len();
        // Tens of thousands of residuals are plenty: large frames are thinned.
        let stride = (n / NOISE_SAMPLES).max(1);
        let picked: Vec<usize> = (0..n).filter(|&i| sampled(i, stride)).collect();
        let mut samples: Vec<(f32, f32)> = picked
            .into_par_iter()
            .with_min_len(512)
            .map_init(neighbour_buf, |buf, i| {
                let r = beams.ranges[i];
                let nbrs = nb.gather_row(i, 3, buf);
                let (pred, used) = if nb.grid {
                    let mut row = RowSums::default();
                    for &(j, dr, dc) in nbrs {
                        if dr == 0 && dc.abs() <= 3 {
                            row.add(dc as f32, beams.ranges[j as usize] - r);
                        }
                    }
                    (row.linear().map(|a| r + a as f32), row.used())
                } else {
                    let p = plane_fit_knn(beams, nbrs, i, r, f32::INFINITY);
                    (p.map(|p| p.0), nbrs.len())
                };
                let need = if nb.grid { 4 } else { 6 };
                match pred {
                    Some(a) if used >= need && (a - r).abs() < cfg.edge_fraction * r => {
                        // Var(e) = σ²(1 + 1/used) for an intercept from `used` samples.
                        Some((r, (a - r).abs() / (1.0 + 1.0 / used as f32).sqrt()))
                    }
                    _ => None,
                }
            })
            .flatten()
            .collect();
        // The median range sets only the floor: the 1-in-`stride` sample's median will do.
        let median_range = {
            let mut r: Vec<f32> = (0..n)
                .filter(|&i| sampled(i, stride))
                .map(|i| beams.ranges[i])
                .collect();
            if r.is_empty() {
                return NoiseProfile::constant(1e-6);
            }
            let m = r.len() / 2;
            *r.select_nth_unstable_by(m, f32::total_cmp).1
        };
        let floor = (1e-5 * median_range).max(f32::MIN_POSITIVE);
        if samples.len() < 32 {
            return NoiseProfile::constant(floor);
        }
        samples.sort_by(|a, b| a.0.total_cmp(&b.0));
        // Up to 8 bins of equal count, each spanning at least 25 % in range: the residual of
        // a point correlates with its own measured range, so narrow bins (a surface at one
        // range) would sort noise into the outer bins.
        let per = (samples.len() / 8).max(256);
        let mut knots = Vec::new();
        let mut a = 0usize;
        while a < samples.len() {
            let mut b = (a + per).min(samples.len());
            while b < samples.len() && samples[b].0 < 1.25 * samples[a].0 {
                b += 1;
            }
            if samples.len() - b < per / 2 {
                b = samples.len();
            }
            let chunk = &samples[a..b];
            let mut e: Vec<f32> = chunk.iter().map(|s| s.1).collect();
            let m = e.len() / 2;
            let med = *e.select_nth_unstable_by(m, f32::total_cmp).1;
            let r_mid = chunk[chunk.len() / 2].0;
            knots.push((r_mid, (1.4826 * med).max(floor)));
            a = b;
        }
        NoiseProfile { knots }
    }
}

/// Running sums of a least-squares fit `y ≈ a + c·x (+ d·x²)` along a row (x = Δcol), in
/// f32 (residuals are centimetres, x a few columns); solved in f64.
#[derive(Clone, Copy, Default)]
pub(super) struct RowSums {
    /// Σ xᵏ for k = 0..4.
    pub s: [f32; 5],
    /// Σ xᵏ·y for k = 0..2.
    pub t: [f32; 3],
    /// Σ y².
    pub yy: f32,
}

impl RowSums {
    #[inline(always)]
    pub(super) fn add(&mut self, x: f32, y: f32) {
        let x2 = x * x;
        self.s[0] += 1.0;
        self.s[1] += x;
        self.s[2] += x2;
        self.s[3] += x2 * x;
        self.s[4] += x2 * x2;
        self.t[0] += y;
        self.t[1] += x * y;
        self.t[2] += x2 * y;
        self.yy += y * y;
    }

    fn used(&self) -> usize {
        self.s[0] as usize
    }

    fn merged(&self, o: &RowSums) -> RowSums {
        let mut m = *self;
        for k in 0..5 {
            m.s[k] += o.s[k];
        }
        for k in 0..3 {
            m.t[k] += o.t[k];
        }
        m.yy += o.yy;
        m
    }

    /// Intercept of the linear fit (the mean for a single sample).
    fn linear(&self) -> Option<f64> {
        let s = self.s.map(f64::from);
        let t = self.t.map(f64::from);
        match self.used() {
            0 => None,
            1 => Some(t[0]),
            _ => {
                let det = s[0] * s[2] - s[1] * s[1];
                if det.abs() > 1e-9 {
                    Some((t[0] * s[2] - s[1] * t[1]) / det)
                } else {
                    Some(t[0] / s[0])
                }
            }
        }
    }

    /// Intercept of the quadratic fit (≥ 4 samples): [`RowSums::quadratic`]'s, without
    /// its RMS.
    #[inline]
    fn quadratic_intercept(&self) -> Option<f64> {
        if self.used() < 4 {
            return None;
        }
        solve_hankel3(self.s.map(f64::from), self.t.map(f64::from)).map(|c| c[0])
    }

    /// Intercept and RMS residual of the quadratic fit (≥ 4 samples).
    fn quadratic(&self) -> Option<(f64, f64)> {
        if self.used() < 4 {
            return None;
        }
        let s = self.s.map(f64::from);
        let t = self.t.map(f64::from);
        let c = solve_hankel3(s, t)?;
        let rss = (self.yy as f64 - c[0] * t[0] - c[1] * t[1] - c[2] * t[2]).max(0.0);
        Some((c[0], (rss / s[0]).sqrt()))
    }
}

/// Solves `[[s0, s1, s2], [s1, s2, s3], [s2, s3, s4]] · c = t` (the normal equations of a
/// quadratic fit) by its adjugate, one division; `None` when (nearly) singular, on the
/// same test as Cramer's rule had (|det| ≤ 1e-9 · max(|s0|, 1)³).
#[inline]
fn solve_hankel3(s: [f64; 5], t: [f64; 3]) -> Option<[f64; 3]> {
    // Cofactors of the symmetric matrix.
    let c00 = s[2] * s[4] - s[3] * s[3];
    let c01 = s[2] * s[3] - s[1] * s[4];
    let c02 = s[1] * s[3] - s[2] * s[2];
    let c11 = s[0] * s[4] - s[2] * s[2];
    let c12 = s[1] * s[2] - s[0] * s[3];
    let c22 = s[0] * s[2] - s[1] * s[1];
    let det = s[0] * c00 + s[1] * c01 + s[2] * c02;
    let scale = s[0].abs().max(1.0).powi(3);
    if det.is_nan() || det.abs() <= 1e-9 * scale {
        return None;
    }
    let inv = 1.0 / det;
    Some([
        (c00 * t[0] + c01 * t[1] + c02 * t[2]) * inv,
        (c01 * t[0] + c11 * t[1] + c12 * t[2]) * inv,
        (c02 * t[0] + c12 * t[1] + c22 * t[2]) * inv,
    ])
}

/// Running sums of a beam-frame plane fit `s ≈ a + b·x + c·y` (see [`beam_coords`]), in
/// f32; solved in f64 on the centred sums.
#[derive(Clone, Copy, Default)]
pub(super) struct PlaneSums {
    /// n, Σx, Σy, Σx², Σxy, Σy².
    pub m: [f32; 6],
    /// Σs, Σxs, Σys.
    pub t: [f32; 3],
    pub ss: f32,
}

impl PlaneSums {
    #[inline(always)]
    pub(super) fn add(&mut self, x: f32, y: f32, s: f32) {
        self.m[0] += 1.0;
        self.m[1] += x;
        self.m[2] += y;
        self.m[3] += x * x;
        self.m[4] += x * y;
        self.m[5] += y * y;
        self.t[0] += s;
        self.t[1] += x * s;
        self.t[2] += y * s;
        self.ss += s * s;
    }

    fn merged(&self, o: &PlaneSums) -> PlaneSums {
        let mut p = *self;
        for k in 0..6 {
            p.m[k] += o.m[k];
        }
        for k in 0..3 {
            p.t[k] += o.t[k];
        }
        p.ss += o.ss;
        p
    }

    /// `[a, b, c]` and the mean squared residual, with ≥ 3 samples. `None` when the
    /// transverse spread is (nearly) degenerate: det of the centred 2 × 2 covariance ≤ 1e-9
    /// (the uncentred 3 × 3 system's determinant is n³ × this one).
    #[inline]
    fn fit(&self) -> Option<([f64; 3], f64)> {
        if self.m[0] < 3.0 {
            return None;
        }
        let inv_n = 1.0 / self.m[0] as f64;
        let (mx, my, ms) = (
            self.m[1] as f64 * inv_n,
            self.m[2] as f64 * inv_n,
            self.t[0] as f64 * inv_n,
        );
        let cxx = self.m[3] as f64 * inv_n - mx * mx;
        let cxy = self.m[4] as f64 * inv_n - mx * my;
        let cyy = self.m[5] as f64 * inv_n - my * my;
        let cxs = self.t[1] as f64 * inv_n - mx * ms;
        let cys = self.t[2] as f64 * inv_n - my * ms;
        let css = self.ss as f64 * inv_n - ms * ms;
        let det = cxx * cyy - cxy * cxy;
        if det.is_nan() || det.abs() <= 1e-9 {
            return None;
        }
        let inv_det = 1.0 / det;
        let b = (cxs * cyy - cys * cxy) * inv_det;
        let c = (cys * cxx - cxs * cxy) * inv_det;
        let a = ms - b * mx - c * my;
        Some(([a, b, c], (css - b * cxs - c * cys).max(0.0)))
    }

    /// The fitted `[a, b, c]` with ≥ 3 samples.
    #[cfg(test)]
    pub(super) fn coefficients(&self) -> Option<[f64; 3]> {
        self.fit().map(|f| f.0)
    }

    /// The intercept `a` with ≥ 3 samples ([`PlaneSums::solve`]'s, without the rest).
    #[inline]
    pub(super) fn intercept(&self) -> Option<f64> {
        self.fit().map(|f| f.0[0])
    }

    /// (intercept, RMS residual, |gradient|) with ≥ 3 samples.
    #[inline]
    pub(super) fn solve(&self) -> Option<(f64, f64, f64)> {
        let ([a, b, c], mse) = self.fit()?;
        Some((a, mse.sqrt(), (b * b + c * c).sqrt()))
    }
}

/// The beam-frame coordinates (transverse x, y and depth s along `u`; see [`beam_coords`])
/// of an offset `w` from the point on beam `u` (`axes`: [`transverse_axes`] of `u`).
#[inline(always)]
pub(super) fn beam_offset(u: [f32; 3], axes: ([f32; 3], [f32; 3]), w: [f32; 3]) -> [f32; 3] {
    let (e1, e2) = axes;
    [
        w[0] * e1[0] + w[1] * e1[1] + w[2] * e1[2],
        w[0] * e2[0] + w[1] * e2[1] + w[2] * e2[2],
        w[0] * u[0] + w[1] * u[1] + w[2] * u[2],
    ]
}

/// A neighbour at range `rj` on beam direction `d`, in the frame of a beam `u` at range `r`:
/// (transverse x, transverse y, depth along `u` minus `r`). A plane fit `s ≈ a + b·x + c·y`
/// over these gives in `a` the range offset at which beam `u` meets the plane (exact for
/// planar surfaces whatever the beam spacing); |∇s| is the tangent of the incidence angle.
#[inline(always)]
pub(super) fn beam_coords(
    u: [f32; 3],
    axes: ([f32; 3], [f32; 3]),
    d: [f32; 3],
    rj: f32,
    r: f32,
) -> (f32, f32, f32) {
    let (e1, e2) = axes;
    let q = [d[0] * rj, d[1] * rj, d[2] * rj];
    (
        q[0] * e1[0] + q[1] * e1[1] + q[2] * e1[2],
        q[0] * e2[0] + q[1] * e2[1] + q[2] * e2[2],
        q[0] * u[0] + q[1] * u[1] + q[2] * u[2] - r,
    )
}

/// Two unit vectors spanning the plane normal to `u`.
pub(super) fn transverse_axes(u: [f32; 3]) -> ([f32; 3], [f32; 3]) {
    let up = if u[2].abs() < 0.9 {
        [0.0, 0.0, 1.0]
    } else {
        [1.0, 0.0, 0.0]
    };
    let c = [
        u[1] * up[2] - u[2] * up[1],
        u[2] * up[0] - u[0] * up[2],
        u[0] * up[1] - u[1] * up[0],
    ];
    let n = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
        .sqrt()
        .max(f32::MIN_POSITIVE);
    let e1 = [c[0] / n, c[1] / n, c[2] / n];
    let e2 = [
        u[1] * e1[2] - u[2] * e1[1],
        u[2] * e1[0] - u[0] * e1[2],
        u[0] * e1[1] - u[1] * e1[0],
    ];
    (e1, e2)
}

/// Whether point `i` is in a 1-in-`stride` sample. Hashed, not `i % stride`: sensors emit
/// points laser by laser, so a plain stride would keep only some lasers.
#[inline]
pub(super) fn sampled(i: usize, stride: usize) -> bool {
    stride <= 1 || ((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) % stride as u64 == 0
}

/// Range-jump allowance between rows for the bias fit (default of
/// [`NeighbourhoodConfig::bias_cross_fraction`]): adjacent rings on the ground at low
/// elevation differ in range by several percent without any depth edge.
pub const CROSS_EDGE_FRACTION: f32 = 0.05;

/// Solves a 3×3 system by Cramer's rule; `None` when (nearly) singular (the reference the
/// fits are tested against).
#[cfg(test)]
fn solve3(m: [[f64; 3]; 3], t: [f64; 3]) -> Option<[f64; 3]> {
    let det3 = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det3(m);
    let scale = m[0][0].abs().max(1.0).powi(3);
    if d.is_nan() || d.abs() <= 1e-9 * scale {
        return None;
    }
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let mut mc = m;
        for r in 0..3 {
            mc[r][c] = t[r];
        }
        *o = det3(mc) / d;
    }
    Some(out)
}

/// The range at which beam `i` meets the PCA plane of its neighbours within `edge` of `r`:
/// (range, RMS distance to the plane, |cos incidence|).
fn plane_fit_knn(
    beams: &Beams,
    nbrs: &[(u32, i8, i8)],
    i: usize,
    r: f32,
    edge: f32,
) -> Option<(f32, f32, f32)> {
    let mut buf = [[0f64; 3]; MAX_NEIGHBOURS];
    let mut used = 0;
    for &(j, _, _) in nbrs {
        let rj = beams.ranges[j as usize];
        if (rj - r).abs() <= edge && used < MAX_NEIGHBOURS {
            let p = beams.point(j as usize, rj);
            buf[used] = [p[0] as f64, p[1] as f64, p[2] as f64];
            used += 1;
        }
    }
    if used < 3 {
        return None;
    }
    let pts = &buf[..used];
    let n = pts.len() as f64;
    let mut c = [0f64; 3];
    for p in pts {
        for a in 0..3 {
            c[a] += p[a] / n;
        }
    }
    let mut cov = [[0f64; 3]; 3];
    for p in pts {
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        for a in 0..3 {
            for b in 0..3 {
                cov[a][b] += d[a] * d[b] / n;
            }
        }
    }
    let (vals, vecs) = sym3_eigen(cov);
    let nrm = vecs[0];
    let o = beams.origin;
    let u = beams.dirs[i];
    let cos = nrm[0] * u[0] as f64 + nrm[1] * u[1] as f64 + nrm[2] * u[2] as f64;
    if cos.abs() < 0.1 {
        return None;
    }
    let num = nrm[0] * (c[0] - o[0] as f64)
        + nrm[1] * (c[1] - o[1] as f64)
        + nrm[2] * (c[2] - o[2] as f64);
    Some((
        (num / cos) as f32,
        vals[0].max(0.0).sqrt() as f32,
        cos.abs() as f32,
    ))
}

#[inline]
pub(super) fn clip(x: f32) -> f32 {
    if x.is_finite() {
        x.clamp(-CLIP, CLIP)
    } else {
        0.0
    }
}

/// Largest neighbour list the per-point loops keep on the stack.
const MAX_NEAR: usize = 96;

/// Every beam's point relative to the sensor (`d·r`, metres), at the current ranges.
#[cfg(test)]
pub(super) fn sensor_offsets(beams: &Beams) -> Vec<[f32; 3]> {
    let mut q = Vec::new();
    sensor_offsets_into(beams, &mut q);
    q
}

/// Every beam's point relative to the sensor (`d·r`, metres), at the current ranges, into
/// `q` (its old contents replaced, its allocation reused).
pub(super) fn sensor_offsets_into(beams: &Beams, q: &mut Vec<[f32; 3]>) {
    beams
        .dirs
        .par_iter()
        .zip(beams.ranges.par_iter())
        .with_min_len(4096)
        .map(|(d, &r)| [d[0] * r, d[1] * r, d[2] * r])
        .collect_into_vec(q);
}

/// What the feature pass gathers from one point's range-image window before its fits.
#[derive(Clone, Copy, Default)]
pub(super) struct WindowSums {
    /// Row fits over |Δcol| ≤ 1, 2–3 and 4–`half_cols_row` (bands, summed into ±1, ±3, ±8).
    pub band: [RowSums; 3],
    /// Plane fit samples: own-row neighbours within ±`half_cols`.
    pub own: PlaneSums,
    /// Plane fit samples: the other rows.
    pub cross: PlaneSums,
    /// Σ (range − r) of the used neighbours.
    pub near_sum: f32,
    /// Neighbours used / rejected at a depth edge.
    pub used: f32,
    pub rejected: f32,
    /// Range − r of the left / right neighbour in the row (NaN when absent or rejected).
    pub left: f32,
    pub right: f32,
}

/// The sums one point's fits start from: the row fits' samples over ±1, ±3 and
/// ±`half_cols_row` columns, the plane fits' over the whole window and over the other rows.
#[derive(Clone, Copy, Default)]
pub(super) struct FitInputs {
    pub rows: [RowSums; 3],
    pub all: PlaneSums,
    pub cross: PlaneSums,
    pub near_sum: f32,
    pub used: f32,
    pub rejected: f32,
    pub left: f32,
    pub right: f32,
}

impl WindowSums {
    /// Bands summed into rows, and the own row's plane samples added to the other rows'
    /// (the cell-order pass does the same additions, lane by lane).
    pub(super) fn fit_inputs(&self) -> FitInputs {
        let row3 = self.band[0].merged(&self.band[1]);
        FitInputs {
            rows: [self.band[0], row3, row3.merged(&self.band[2])],
            all: self.own.merged(&self.cross),
            cross: self.cross,
            near_sum: self.near_sum,
            used: self.used,
            rejected: self.rejected,
            left: self.left,
            right: self.right,
        }
    }
}

/// The features of point `i` on a range image (`q`: [`sensor_offsets`]), one neighbour at
/// a time: for points outside the cell-order pass ([`super::pass`]), which
/// gives the same sums in the same order.
pub(super) fn grid_features(
    beams: &Beams,
    q: &[[f32; 3]],
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    i: usize,
    f: &mut [f32],
) {
    let r = beams.ranges[i];
    let sigma = noise.at(r).max(f32::MIN_POSITIVE);
    let edge = (cfg.edge_sigmas * sigma).max(cfg.edge_fraction * r);
    let qi = q[i];
    let u = beams.dirs[i];
    let axes = transverse_axes(u);
    let mut acc = WindowSums {
        left: f32::NAN,
        right: f32::NAN,
        ..WindowSums::default()
    };
    let hc = cfg.half_cols.min(127) as u8;
    nb.visit_image(i, true, |j, dr, dc| {
        let j = j as usize;
        let y = beams.ranges[j] - r;
        if y.abs() > edge {
            acc.rejected += 1.0;
            return;
        }
        acc.near_sum += y;
        acc.used += 1.0;
        let qj = q[j];
        let [x, yt, sd] = beam_offset(u, axes, [qj[0] - qi[0], qj[1] - qi[1], qj[2] - qi[2]]);
        if dr == 0 {
            let adc = dc.unsigned_abs();
            let band = match adc {
                0..=1 => 0,
                2..=3 => 1,
                _ => 2,
            };
            acc.band[band].add(dc as f32, y);
            match dc {
                -1 => acc.left = y,
                1 => acc.right = y,
                _ => {}
            }
            if adc <= hc {
                acc.own.add(x, yt, sd);
            }
        } else {
            acc.cross.add(x, yt, sd);
        }
    });
    finish_grid_features(&acc.fit_inputs(), r, sigma, nb.window, f);
}

/// A point's fits, each fitted value `v` as `(v / σ)` rounded to f32 (before clipping),
/// `None` where the fit does not exist: what [`finish_with_fits`] turns into features 0–4,
/// 11–17. [`Fitted::of`] fits one point; the cell-order pass fits 4 lanes at once with the
/// same operations in the same order ([`super::pass`]), so the same bits.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(super) struct Fitted {
    /// The plane of the whole window: intercept and RMS residual (/ σ), |gradient|.
    pub all: Option<(f32, f32, f64)>,
    /// Linear row fit over ±3 columns (with ≥ 2 samples).
    pub row3_linear: Option<f32>,
    /// Quadratic row fit over ±3 columns: intercept.
    pub row3_quadratic: Option<f32>,
    /// The plane of the other rows: intercept.
    pub cross: Option<f32>,
    /// Linear row fit over ±1 columns.
    pub row1_linear: Option<f32>,
    /// Linear row fit over ±`half_cols_row` (with ≥ 2 samples).
    pub row8_linear: Option<f32>,
    /// Quadratic row fit over ±`half_cols_row`: intercept and RMS residual.
    pub row8_quadratic: Option<(f32, f32)>,
}

impl Fitted {
    /// The fits of one point's sums, `sigma` its range noise.
    #[inline]
    pub(super) fn of(acc: &FitInputs, sigma: f32) -> Fitted {
        let inv = 1.0 / sigma as f64;
        let scaled = |v: f64| (v * inv) as f32;
        let [row1, row3, row8] = acc.rows;
        Fitted {
            all: acc
                .all
                .solve()
                .map(|(a, rms, grad)| (scaled(a), scaled(rms), grad)),
            row3_linear: (row3.used() >= 2)
                .then(|| row3.linear())
                .flatten()
                .map(scaled),
            row3_quadratic: row3.quadratic_intercept().map(scaled),
            cross: acc.cross.intercept().map(scaled),
            row1_linear: row1.linear().map(scaled),
            row8_linear: (row8.used() >= 2)
                .then(|| row8.linear())
                .flatten()
                .map(scaled),
            row8_quadratic: row8.quadratic().map(|(a, rms)| (scaled(a), scaled(rms))),
        }
    }
}

/// The range-image features (all but 7) of a point at range `r` from its window's sums.
pub(super) fn finish_grid_features(
    acc: &FitInputs,
    r: f32,
    sigma: f32,
    window: usize,
    f: &mut [f32],
) {
    finish_with_fits(&Fitted::of(acc, sigma), acc, r, sigma, window, f);
}

/// The range-image features (all but 7) of a point at range `r` from its fits and the
/// counts of its window's sums (`acc`: its `used`, `rejected`, `near_sum`, `left` and
/// `right`; the fits' sums are not read).
#[inline]
pub(super) fn finish_with_fits(
    fit: &Fitted,
    acc: &FitInputs,
    r: f32,
    sigma: f32,
    window: usize,
    f: &mut [f32],
) {
    let window = window.max(1) as f32;
    f[5] = acc.used / window;
    f[6] = acc.rejected / window;
    f[8] = r.max(1e-6).ln() / 4.0;
    f[9] = 1.0;
    if acc.used > 0.0 {
        f[10] = clip(acc.near_sum / acc.used / sigma);
    }
    if let Some((a, rms, grad)) = fit.all {
        f[0] = clip(a);
        f[3] = clip(rms);
        // ln(1 + tan incidence), in f64 (glibc's f32 log1p costs several times its log).
        f[4] = clip((1.0 + grad).ln() as f32);
    }
    if let Some(a) = fit.row3_linear {
        f[1] = clip(a);
        f[12] = 1.0;
    }
    if let Some(a) = fit.row3_quadratic {
        f[11] = clip(a);
    }
    if let Some(a) = fit.cross {
        f[2] = clip(a);
        f[13] = 1.0;
    }
    if let Some(a) = fit.row1_linear {
        f[14] = clip(a);
    }
    if let Some(a) = fit.row8_linear {
        f[15] = clip(a);
    }
    if let Some((a, rms)) = fit.row8_quadratic {
        f[16] = clip(a);
        f[17] = clip(rms);
    }
    let side = |y: f32| if y.is_nan() { 0.0 } else { clip(y / sigma) };
    f[18] = side(acc.left);
    f[19] = side(acc.right);
}

pub(super) fn knn_features(
    beams: &Beams,
    nb: &Neighbourhoods,
    noise: &NoiseProfile,
    cfg: &NeighbourhoodConfig,
    i: usize,
    f: &mut [f32],
    buf: &mut NeighbourBuf,
) {
    let r = beams.ranges[i];
    let sigma = noise.at(r).max(f32::MIN_POSITIVE);
    let edge = (cfg.edge_sigmas * sigma).max(cfg.edge_fraction * r);
    let nbrs = nb.gather(i, buf);
    let mut near = [0f32; MAX_NEAR];
    let mut used = 0usize;
    for &(j, _, _) in nbrs {
        let y = beams.ranges[j as usize] - r;
        if y.abs() <= edge {
            if used < MAX_NEAR {
                near[used] = y;
            }
            used += 1;
        }
    }
    let window = nb.window.max(1) as f32;
    f[5] = used as f32 / window;
    f[6] = (nbrs.len() - used) as f32 / window;
    f[8] = r.max(1e-6).ln() / 4.0;
    if used > 0 {
        let k = used.min(MAX_NEAR);
        let near = &mut near[..k];
        let med = *near.select_nth_unstable_by(k / 2, f32::total_cmp).1;
        f[10] = clip(med / sigma);
    }
    if let Some((t, rms, cos)) = plane_fit_knn(beams, nbrs, i, r, edge) {
        let v = clip((t - r) / sigma);
        for k in [0, 1, 11, 14, 15, 16] {
            f[k] = v;
        }
        f[3] = clip(rms / sigma);
        f[17] = f[3];
        f[4] = cos;
        f[12] = 1.0;
    }
}

/// Feature 7: the median of feature 2 over each row (where feature 2 exists).
pub(super) fn row_bias(f: &mut [f32], rows: &[u32]) {
    let n_rows = rows
        .par_iter()
        .with_min_len(ROW_BIAS_CHUNK)
        .filter(|&&r| r != u32::MAX)
        .map(|&r| r as usize + 1)
        .max()
        .unwrap_or(0);
    // Feature 2 of each row's points with a cross fit, gathered per chunk of points and
    // joined row by row; a median (the value at one sorted position by `total_cmp`, which
    // orders every bit pattern) does not depend on the order.
    let by_row = f
        .par_chunks(N_FEATURES)
        .zip(rows.par_iter())
        .with_min_len(ROW_BIAS_CHUNK)
        .fold(
            || vec![Vec::new(); n_rows],
            |mut acc: Vec<Vec<f32>>, (fi, &row)| {
                if row != u32::MAX && fi[13] > 0.0 {
                    acc[row as usize].push(fi[2]);
                }
                acc
            },
        )
        .reduce(
            || vec![Vec::new(); n_rows],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    if x.is_empty() {
                        *x = y;
                    } else {
                        x.extend_from_slice(&y);
                    }
                }
                a
            },
        );
    let med: Vec<f32> = by_row
        .into_par_iter()
        .map(|mut v| {
            if v.is_empty() {
                return 0.0;
            }
            let m = v.len() / 2;
            *v.select_nth_unstable_by(m, f32::total_cmp).1
        })
        .collect();
    f.par_chunks_mut(N_FEATURES)
        .zip(rows.par_iter())
        .with_min_len(ROW_BIAS_CHUNK)
        .for_each(|(fi, &row)| fi[7] = med.get(row as usize).copied().unwrap_or(0.0));
}

/// Points per task of [`row_bias`]'s parallel passes.
const ROW_BIAS_CHUNK: usize = 8192;

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// Feature 7 as first written: one thread, each row's values in point order.
    fn row_bias_reference(f: &mut [f32], rows: &[u32]) {
        let n_rows = rows
            .iter()
            .filter(|&&r| r != u32::MAX)
            .map(|&r| r as usize + 1)
            .max()
            .unwrap_or(0);
        let mut vals = vec![Vec::new(); n_rows];
        for (i, &row) in rows.iter().enumerate() {
            if row != u32::MAX && f[i * N_FEATURES + 13] > 0.0 {
                vals[row as usize].push(f[i * N_FEATURES + 2]);
            }
        }
        let med: Vec<f32> = vals
            .iter_mut()
            .map(|v| {
                if v.is_empty() {
                    return 0.0;
                }
                let m = v.len() / 2;
                *v.select_nth_unstable_by(m, f32::total_cmp).1
            })
            .collect();
        for (i, &row) in rows.iter().enumerate() {
            f[i * N_FEATURES + 7] = med.get(row as usize).copied().unwrap_or(0.0);
        }
    }

    #[test]
    fn parallel_row_medians_equal_the_serial_ones() {
        let mut rng = gpcd_core::util::Rng::new(3);
        let mut next = || rng.uniform();
        for (n, n_rows) in [(50_000usize, 64u32), (70_000, 3), (40, 5), (0, 1)] {
            let mut f: Vec<f32> = (0..n * N_FEATURES)
                .map(|_| ((next() - 0.5) * 8.0) as f32)
                .collect();
            let rows: Vec<u32> = (0..n)
                .map(|_| {
                    let u = next();
                    if u < 0.05 {
                        u32::MAX
                    } else {
                        // Row 1 of 3+ rows empty: its points get median 0.
                        let r = (next() * n_rows as f64) as u32;
                        if n_rows > 2 && r == 1 { 0 } else { r }
                    }
                })
                .collect();
            // Ties, signed zeros and a NaN now and then; many points without a cross fit.
            for (i, row) in f.chunks_mut(N_FEATURES).enumerate() {
                row[13] = if i % 3 == 0 { 0.0 } else { 1.0 };
                match i % 101 {
                    0 => row[2] = -0.0,
                    1 => row[2] = 0.0,
                    2 => row[2] = f32::NAN,
                    3..=9 => row[2] = 1.5,
                    _ => {}
                }
            }
            let mut want = f.clone();
            row_bias_reference(&mut want, &rows);
            row_bias(&mut f, &rows);
            assert!(
                f.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{n} points, {n_rows} rows"
            );
            if n > 1000 {
                let distinct: std::collections::BTreeSet<u32> =
                    f.chunks(N_FEATURES).map(|r| r[7].to_bits()).collect();
                // Several different medians (the empty row 0.0, the others near the ties).
                assert!(distinct.len() >= 3, "{distinct:?}");
            }
        }
    }

    impl PlaneSums {
        /// The plane solve as first written: Cramer's rule on the uncentred 3 × 3 system.
        fn solve_uncentred(&self) -> Option<(f64, f64, f64)> {
            if self.m[0] < 3.0 {
                return None;
            }
            let m = self.m.map(f64::from);
            let t = self.t.map(f64::from);
            let c = solve3(
                [[m[0], m[1], m[2]], [m[1], m[3], m[4]], [m[2], m[4], m[5]]],
                t,
            )?;
            let rss = (self.ss as f64 - c[0] * t[0] - c[1] * t[1] - c[2] * t[2]).max(0.0);
            Some((
                c[0],
                (rss / m[0]).sqrt(),
                (c[1] * c[1] + c[2] * c[2]).sqrt(),
            ))
        }
    }

    /// The feature pass as first written (beam coordinates and their products per
    /// neighbour, every row fit summed separately): the reference the moment-based
    /// [`grid_features`] is checked against.
    pub(in crate::scan) fn grid_features_reference(
        beams: &Beams,
        nb: &Neighbourhoods,
        noise: &NoiseProfile,
        cfg: &NeighbourhoodConfig,
        i: usize,
        f: &mut [f32],
    ) {
        let r = beams.ranges[i];
        let sigma = noise.at(r).max(f32::MIN_POSITIVE);
        let inv = 1.0 / sigma as f64;
        let edge = (cfg.edge_sigmas * sigma).max(cfg.edge_fraction * r);
        let u = beams.dirs[i];
        let axes = transverse_axes(u);
        let (mut row1, mut row3, mut row8) =
            (RowSums::default(), RowSums::default(), RowSums::default());
        let (mut all, mut cross) = (PlaneSums::default(), PlaneSums::default());
        let mut near_sum = 0f32;
        let (mut used, mut rejected) = (0usize, 0usize);
        let (mut left, mut right) = (None, None);
        let hc = cfg.half_cols as i32;
        nb.visit_image(i, true, |j, dr, dc| {
            let rj = beams.ranges[j as usize];
            let y = rj - r;
            if y.abs() > edge {
                rejected += 1;
                return;
            }
            near_sum += y;
            used += 1;
            let (x, yd) = (dc as f32, y);
            if dr == 0 {
                let adc = dc.unsigned_abs();
                if adc <= 1 {
                    row1.add(x, yd);
                }
                if adc <= 3 {
                    row3.add(x, yd);
                }
                row8.add(x, yd);
                match dc {
                    -1 => left = Some(y),
                    1 => right = Some(y),
                    _ => {}
                }
                if dc as i32 > hc || (dc as i32) < -hc {
                    return;
                }
            }
            let (xt, yt, sd) = beam_coords(u, axes, beams.dirs[j as usize], rj, r);
            all.add(xt, yt, sd);
            if dr != 0 {
                cross.add(xt, yt, sd);
            }
        });
        let window = nb.window.max(1) as f32;
        let scaled = |v: f64| clip((v * inv) as f32);
        f[5] = used as f32 / window;
        f[6] = rejected as f32 / window;
        f[8] = r.max(1e-6).ln() / 4.0;
        f[9] = 1.0;
        if used > 0 {
            f[10] = clip(near_sum / used as f32 / sigma);
        }
        if let Some((a, rms, grad)) = all.solve_uncentred() {
            f[0] = scaled(a);
            f[3] = scaled(rms);
            // ln(1 + tan incidence), in f64 (glibc's f32 log1p costs several times its log).
            f[4] = clip((1.0 + grad).ln() as f32);
        }
        if row3.used() >= 2
            && let Some(a) = row3.linear()
        {
            f[1] = scaled(a);
            f[12] = 1.0;
        }
        if let Some((a, _)) = row3.quadratic() {
            f[11] = scaled(a);
        }
        if let Some((a, _, _)) = cross.solve_uncentred() {
            f[2] = scaled(a);
            f[13] = 1.0;
        }
        if let Some(a) = row1.linear() {
            f[14] = scaled(a);
        }
        if row8.used() >= 2
            && let Some(a) = row8.linear()
        {
            f[15] = scaled(a);
        }
        if let Some((a, rms)) = row8.quadratic() {
            f[16] = scaled(a);
            f[17] = scaled(rms);
        }
        f[18] = left.map_or(0.0, |y| clip(y / sigma));
        f[19] = right.map_or(0.0, |y| clip(y / sigma));
    }

    /// A sweep of `rows` rings × `cols` columns over `span` radians of azimuth (from −π),
    /// about a third of the cells empty, on a 10 m cylinder.
    pub(in crate::scan) fn sweep(rows: u32, cols: u32, span: f64) -> (Vec<Point3>, Vec<GridPos>) {
        let (mut pts, mut pos) = (Vec::new(), Vec::new());
        for r in 0..rows {
            for c in 0..cols {
                if (r * 7 + c * 13) % 3 == 0 {
                    continue;
                }
                let a = -std::f64::consts::PI + (c as f64 + 0.5) * span / cols as f64;
                pts.push([
                    (10.0 * a.cos()) as f32,
                    (10.0 * a.sin()) as f32,
                    r as f32 * 0.3 - 1.0,
                ]);
                pos.push(GridPos { row: r, col: c });
            }
        }
        (pts, pos)
    }

    #[test]
    fn range_image_neighbours_equal_brute_force_with_and_without_the_seam() {
        let cfg = NeighbourhoodConfig::default();
        let (hr, hc, hcr) = (
            cfg.half_rows as i32,
            cfg.half_cols as i32,
            cfg.half_cols_row as i32,
        );
        for wrap in [false, true] {
            let (pts, pos) = sweep(6, 64, std::f64::consts::TAU);
            assert!(sweeps_full_circle(&pts, &pos, [0.0; 3]));
            let nb = Neighbourhoods::from_grid(&pos, wrap, &cfg);
            let cols = 64;
            let mut buf = neighbour_buf();
            let mut row_buf = neighbour_buf();
            for i in 0..pos.len() {
                let (ri, ci) = (pos[i].row as i32, pos[i].col as i32);
                let mut want: Vec<(u32, i8, i8)> = (0..pos.len())
                    .filter(|&j| j != i)
                    .filter_map(|j| {
                        let dr = pos[j].row as i32 - ri;
                        let mut dc = pos[j].col as i32 - ci;
                        if wrap && dc > cols / 2 {
                            dc -= cols;
                        } else if wrap && dc < -cols / 2 {
                            dc += cols;
                        }
                        let half = if dr == 0 { hcr } else { hc };
                        (dr.abs() <= hr && dc.abs() <= half)
                            .then_some((j as u32, dr as i8, dc as i8))
                    })
                    .collect();
                let mut got = nb.gather(i, &mut buf).to_vec();
                want.sort_unstable();
                got.sort_unstable();
                assert_eq!(got, want, "point {i} at {:?}, wrap {wrap}", pos[i]);
                let mut row: Vec<_> = nb.gather_row(i, 3, &mut row_buf).to_vec();
                let mut want_row: Vec<_> = want
                    .iter()
                    .copied()
                    .filter(|&(_, dr, dc)| dr == 0 && dc.abs() <= 3)
                    .collect();
                row.sort_unstable();
                want_row.sort_unstable();
                assert_eq!(row, want_row, "row of point {i}, wrap {wrap}");
            }
        }
    }

    #[test]
    fn only_full_sweeps_wrap() {
        let (pts, pos) = sweep(4, 360, std::f64::consts::TAU);
        assert!(sweeps_full_circle(&pts, &pos, [0.0; 3]));
        // A depth camera's 60° image, and half a sweep (a tile).
        for span in [std::f64::consts::FRAC_PI_3, std::f64::consts::PI] {
            let (pts, pos) = sweep(4, 360, span);
            assert!(!sweeps_full_circle(&pts, &pos, [0.0; 3]), "span {span}");
        }
        // Columns in an order unrelated to azimuth.
        let (pts, mut pos) = sweep(4, 360, std::f64::consts::TAU);
        for p in &mut pos {
            p.col = (p.col * 7) % 360;
        }
        assert!(!sweeps_full_circle(&pts, &pos, [0.0; 3]));
    }

    #[test]
    fn the_quadratic_fit_solve_equals_cramers_rule() {
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut solved = 0;
        for _ in 0..2000 {
            let mut rs = RowSums::default();
            let n = 4 + (next().abs() * 20.0) as usize;
            for _ in 0..n {
                let x = (next() * 16.0).round() as f32;
                rs.add(x, (next() * 0.1) as f32);
            }
            let s = rs.s.map(f64::from);
            let t = rs.t.map(f64::from);
            let want = solve3(
                [[s[0], s[1], s[2]], [s[1], s[2], s[3]], [s[2], s[3], s[4]]],
                t,
            );
            let got = solve_hankel3(s, t);
            assert_eq!(want.is_some(), got.is_some(), "{s:?}");
            if let (Some(w), Some(g)) = (want, got) {
                for k in 0..3 {
                    assert!(
                        (w[k] - g[k]).abs() <= 1e-9 * (1.0 + w[k].abs()),
                        "{w:?} vs {g:?}"
                    );
                }
                solved += 1;
            }
        }
        assert!(solved > 1500, "{solved}");
        // Singular: every sample at one column.
        let mut rs = RowSums::default();
        for _ in 0..5 {
            rs.add(2.0, 0.1);
        }
        assert!(solve_hankel3(rs.s.map(f64::from), rs.t.map(f64::from)).is_none());
    }

    #[test]
    fn solve3_solves_and_refuses_singular() {
        let x = solve3(
            [[2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 4.0]],
            [2.0, 6.0, 12.0],
        )
        .unwrap();
        assert!(
            (x[0] - 1.0).abs() < 1e-12 && (x[1] - 2.0).abs() < 1e-12 && (x[2] - 3.0).abs() < 1e-12
        );
        assert!(
            solve3(
                [[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                [1.0, 1.0, 1.0]
            )
            .is_none()
        );
    }

    #[test]
    fn noise_profile_interpolates() {
        let p = NoiseProfile {
            knots: vec![(1.0, 0.01), (3.0, 0.03)],
        };
        assert_eq!(p.at(0.5), 0.01);
        assert!((p.at(2.0) - 0.02).abs() < 1e-7);
        assert_eq!(p.at(10.0), 0.03);
    }
}
