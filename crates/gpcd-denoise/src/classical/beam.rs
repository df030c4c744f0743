//! Beam-aware smoothing: each point moves only along its own beam, onto a robust local
//! surface fitted to its neighbours.
//!
//! LiDAR range noise acts along the beam (origin → point), so the right correction of a
//! return is a change of its range, not a move along a normal or towards a centroid. With
//! each point's beam origin known ([`Patch::origins`]: a survey's trajectory interpolated at
//! the point's GPS time, or the sensor of a sweep), per point `p` with origin `o`:
//!
//! 0. the patch's range-noise σ `σ_r`: the median over (a sample of) its points of the
//!    residual spread of a plain plane fit to their neighbours divided by the cosine between
//!    the beam and that plane's normal (range noise `σ_r` shows as `σ_r·|cos|` along the
//!    normal); the noise expected along the normal at `p` is then `s = σ_r·|cos_p|`;
//! 1. its `k` nearest neighbours (itself left out), weighted by Tukey's biweight of their
//!    offset from `p`'s own depth along the plain fit's normal (cut-off `seed_sigmas × s`):
//!    at a depth edge (a pole in front of a façade, a kerb) the fit follows `p`'s surface,
//!    not the majority and not an average of both. Less than 3 neighbours' worth of weight
//!    at `p`'s depth: `p` is on no surface (a return between two surfaces);
//! 2. `rounds` of reweighted PCA (Tukey cut-off `tukey × s` on the residuals of the current
//!    plane); if `p` ends farther than `edge_sigmas × s` from the plane it is not on it;
//!    off-surface points are left where they are and, with `flag_mixed`, flagged (mixed-pixel
//!    candidates: `gpcd clean --classify-noise` marks them class 7);
//! 3. otherwise its range becomes that of the beam's intersection with the plane,
//!    `t = n·(c − o) / n·d` (`d` the unit beam direction, `c` the weighted centroid), so the
//!    point moves along `d` only. Neighbours that span no plane (middle variance below
//!    `plane_ratio` × the smallest: one scan line of a ring scanner, whose "plane" holds the
//!    beam) or a beam within `asin(min_cos)` of grazing the plane: the range of the beam's
//!    closest approach to the line through the neighbours (their largest spread) instead;
//!    a beam within `asin(min_cos)` of that line is left alone.
//!
//! Points without a finite origin are never moved. `iterations` repeats the whole pass on
//! the moved points. Lengths are in the patch frame; the method has no length parameter.
//!
//! **Per-laser range offsets.** A multi-beam scanner's lasers each read ranges off by their
//! own few centimetres (its calibration; Blensor's per-laser bias). No fit to a point's
//! nearest neighbours sees that: on a ring scanner they are mostly the same laser's returns.
//! When the caller says which laser measured each point ([`Patch::lasers`]: the laser per
//! point source, `gpcd clean --laser-field`), before the passes above, `offset_rounds` times:
//! every owned point's range excess over the plane of its `offset_k` nearest points *of other
//! groups* (the beam's intersection with that plane; planes only, beams within 72° of the
//! normal), per group the median excess when at least `offset_min` points give one, and every
//! point of the group moved by minus that along its beam. What stays is the offset the groups
//! share (a common range error of the scanner, which nothing inside the survey can tell from
//! the geometry).

use crate::MethodSpec;
use crate::classical::local::{LocalFrame, Moments, median_spacing, par_fill, spec_at_least};
use crate::{Denoiser, LASER_UNKNOWN, Patch, PatchReport, StepControl, TileSpec};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::{Neighbours, knn_self_rows};
use std::collections::HashMap;

/// Most neighbours per point (fixed-size scratch per point).
pub const MAX_K: usize = 64;

/// Beam-aware smoothing parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BeamSmooth {
    /// Neighbours per point in the surface fit (itself excluded). Default 24.
    pub k: usize,
    /// Reweighting rounds of the robust plane fit (1 = plain PCA). Default 3.
    pub rounds: u32,
    /// Tukey biweight cut-off of the reweighted fit, in σ of the expected normal noise
    /// (range σ × the beam's cosine). Default 3.
    pub tukey: f64,
    /// Cut-off of the seed weights around the point's own depth (same units): surfaces
    /// farther apart than this are told apart. Default 6.
    pub seed_sigmas: f64,
    /// A point farther than this many robust σ from the fitted surface is not on it: left
    /// unmoved (and flagged with `flag_mixed`). Default 5.
    pub edge_sigmas: f64,
    /// Smallest |cos| between beam and surface normal for a move onto the plane (and
    /// smallest |sin| between beam and line for a move onto the line). Default 0.1.
    pub min_cos: f64,
    /// The neighbours span a plane when their middle variance exceeds this many times the
    /// range noise variance σ_r²; else they are a line (one scan line). Default 4.
    pub plane_ratio: f64,
    /// Passes over the patch (each refits on the previous pass's points). Default 2: on the
    /// validation street scans (seeds 2001, 2002) a second pass lowered the RMS on 5 of the 7
    /// cases compared (HDL-32 0.786 → 0.750 and 0.827 → 0.794 × the input) and raised it
    /// on VLP-16 at σ 1 cm (0.806 → 0.825, 0.848 → 0.862).
    pub iterations: u32,
    /// Flag points that are on none of their neighbours' surfaces (mixed-pixel candidates).
    /// Default true (flags matter only to callers that mark them).
    pub flag_mixed: bool,
    /// Rounds of per-laser range offset estimation, when the patch has laser groups
    /// ([`Patch::lasers`]); 0 turns it off. Default 2.
    pub offset_rounds: u32,
    /// Nearest points searched for other groups' returns per point (at most [`MAX_K`]).
    /// Default 48.
    pub offset_k: usize,
    /// Fewest range excesses a group needs for an offset. Default 30.
    pub offset_min: usize,
    /// Most owned points per patch (the engine's tiles). Default 65,536, so that each laser
    /// has enough points in a patch for its offset: on a 64-laser scanner's 5 accumulated
    /// sweeps the engine's usual 4,096-point patch gives each (laser, sweep) about 13 points,
    /// this about 200.
    pub tile: usize,
}

impl Default for BeamSmooth {
    fn default() -> Self {
        BeamSmooth {
            k: 24,
            rounds: 3,
            tukey: 3.0,
            seed_sigmas: 6.0,
            edge_sigmas: 5.0,
            min_cos: 0.1,
            plane_ratio: 4.0,
            iterations: 2,
            flag_mixed: true,
            offset_rounds: 2,
            offset_k: 48,
            offset_min: 30,
            tile: 65_536,
        }
    }
}

/// What the fit made of one point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BeamMove {
    /// The new position (on its own beam).
    Moved(Point3),
    /// Left where it was: no origin, no fit, or a grazing beam.
    Kept,
    /// Farther than `edge_sigmas` robust σ from its neighbours' surface: left where it was.
    OffSurface,
}

#[inline]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Median of `v` (reordered), 0 when empty.
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// A plain plane fit of one point's neighbours (itself left out): the frame, the robust
/// scale of the residuals (1.4826 × median |h|), the neighbours used.
struct PlainFit {
    frame: LocalFrame,
    mad: f64,
    idx: [u32; MAX_K],
    m: usize,
}

fn plain_fit(p: Point3, pts: &[Point3], row: &[u32], me: u32) -> Option<PlainFit> {
    let mut idx = [0u32; MAX_K];
    let mut m = 0;
    for &j in row.iter().filter(|&&j| j != me).take(MAX_K) {
        idx[m] = j;
        m += 1;
    }
    if m < 3 {
        return None;
    }
    let mut mom = Moments::new(p);
    for &j in &idx[..m] {
        mom.add(pts[j as usize], 1.0);
    }
    let frame = mom.frame()?;
    let mut abs = [0.0f64; MAX_K];
    for (t, &j) in idx[..m].iter().enumerate() {
        abs[t] = frame.to_local(pts[j as usize])[2].abs();
    }
    let mad = 1.4826 * median(&mut abs[..m]);
    Some(PlainFit { frame, mad, idx, m })
}

/// Unit beam direction origin → `p` and the range, `None` without a finite origin or at zero
/// range.
fn beam_of(p: Point3, o: Point3) -> Option<([f64; 3], f64)> {
    if !o.iter().all(|v| v.is_finite()) {
        return None;
    }
    let ray = [0, 1, 2].map(|a| p[a] as f64 - o[a] as f64);
    let r = dot(ray, ray).sqrt();
    (r > 0.0 && r.is_finite()).then(|| (ray.map(|v| v / r), r))
}

/// The range-noise σ from points `i` with neighbours `row` (indices into `pts`): the median
/// over those with an origin and a beam within 72° of their plain plane fit's normal of the
/// fit's residual spread / |cos| (range noise `σ_r` shows as `σ_r·|cos|` along the normal);
/// `None` when no point qualifies.
pub fn range_noise_of<'r>(
    samples: impl Iterator<Item = (usize, &'r [u32])>,
    pts: &[Point3],
    origins: &[Point3],
) -> Option<f64> {
    let mut v: Vec<f64> = samples
        .filter_map(|(i, row)| {
            let (d, _) = beam_of(pts[i], origins[i])?;
            let f = plain_fit(pts[i], pts, row, i as u32)?;
            let cos = dot(f.frame.n, d).abs();
            (cos >= 0.3).then(|| f.mad / cos)
        })
        .collect();
    (!v.is_empty()).then(|| median(&mut v))
}

/// [`range_noise_of`] over up to `sample` points of `pts` (evenly strided) with their `k`
/// nearest neighbours: the noise along the beams, for bounding moves along them (same units
/// as `pts`).
pub fn range_noise(pts: &[Point3], origins: &[Point3], sample: usize, k: usize) -> Option<f64> {
    let rows = sampled_rows(pts, origins, sample, k)?;
    range_noise_of(rows.iter().map(|(i, r)| (*i, &r[..])), pts, origins)
}

/// Up to `sample` points of `pts` with a finite origin (evenly strided) and their `k`
/// nearest neighbours (the point itself among them); `None` when the lengths differ or
/// there are no more than `k` points.
fn sampled_rows(
    pts: &[Point3],
    origins: &[Point3],
    sample: usize,
    k: usize,
) -> Option<Vec<(usize, Vec<u32>)>> {
    if origins.len() != pts.len() || pts.len() <= k {
        return None;
    }
    let index = gpcd_core::geometry::KnnIndex::new(pts);
    let step = (pts.len() / sample.max(1)).max(1);
    Some(
        (0..pts.len())
            .step_by(step)
            .filter(|&i| origins[i].iter().all(|v| v.is_finite()))
            .map(|i| {
                (
                    i,
                    index
                        .knn(&pts[i], k + 1)
                        .into_iter()
                        .map(|(j, _)| j)
                        .collect(),
                )
            })
            .collect(),
    )
}

/// The noise along the beams *including* the lasers' range offsets, with each point's
/// calibration group known ([`Patch::lasers`]): 1.4826 × the median absolute range excess
/// of up to `sample` points over the plane of their nearest points of other groups (among
/// their `k` nearest), which spreads by the range noise and the offsets between lasers
/// together — what a move that also removes the offsets is bounded by. `None` when no point
/// qualifies.
pub fn range_noise_across_lasers(
    pts: &[Point3],
    origins: &[Point3],
    lasers: &[u32],
    sample: usize,
    k: usize,
) -> Option<f64> {
    if lasers.len() != pts.len() {
        return None;
    }
    let rows = sampled_rows(pts, origins, sample, k)?;
    let sigma_r = range_noise_of(rows.iter().map(|(i, r)| (*i, &r[..])), pts, origins)?;
    let plane_var = BeamSmooth::default().plane_ratio * sigma_r * sigma_r;
    let mut abs: Vec<f64> = rows
        .iter()
        .filter(|(i, _)| lasers[*i] != LASER_UNKNOWN)
        .filter_map(|(i, row)| range_excess(*i, pts, origins, lasers, row, plane_var))
        .collect();
    let centre = median(&mut abs.clone());
    abs.iter_mut().for_each(|e| *e = (*e - centre).abs());
    (!abs.is_empty()).then(|| 1.4826 * median(&mut abs))
}

/// The range excess of owned point `i` (metres for surveys) over the plane of its nearest
/// points of other calibration groups among `row` (module docs): its range minus the range
/// at which its beam meets that plane. `None` where it is not measurable: no origin, fewer
/// than 6 other-group neighbours, neighbours that span no plane (variance across below
/// `plane_var`), a beam beyond 72° of the normal.
fn range_excess(
    i: usize,
    pts: &[Point3],
    origins: &[Point3],
    lasers: &[u32],
    row: &[u32],
    plane_var: f64,
) -> Option<f64> {
    let g = lasers[i];
    let (d, r) = beam_of(pts[i], origins[i])?;
    let mut mom = Moments::new(pts[i]);
    let mut m = 0usize;
    for &j in row {
        let lj = lasers[j as usize];
        if lj == g || lj == LASER_UNKNOWN {
            continue;
        }
        mom.add(pts[j as usize], 1.0);
        m += 1;
    }
    if m < 6 {
        return None;
    }
    let f = mom.frame()?;
    // One other ring's scan line spans no plane: its "normal" is arbitrary about the line.
    if f.lambda[1] <= plane_var {
        return None;
    }
    let cos = dot(f.n, d);
    if cos.abs() < 0.3 {
        return None;
    }
    let o = origins[i];
    let w = [0, 1, 2].map(|a| f.origin[a] - o[a] as f64);
    let e = r - dot(f.n, w) / cos;
    e.is_finite().then_some(e)
}

#[inline]
fn tukey(u: f64) -> f64 {
    if u.abs() < 1.0 {
        (1.0 - u * u).powi(2)
    } else {
        0.0
    }
}

impl BeamSmooth {
    /// Estimates and removes per-group range offsets in place (module docs), `offset_rounds`
    /// times; returns the number of groups corrected in the last round.
    pub fn remove_laser_offsets(
        &self,
        points: &mut [Point3],
        rows: usize,
        origins: &[Point3],
        lasers: &[u32],
    ) -> usize {
        let n = points.len();
        let k = self.offset_k.min(MAX_K).min(n.saturating_sub(1));
        let mut corrected = 0;
        if k < 6 || rows == 0 || lasers.len() != n || origins.len() != n {
            return 0;
        }
        let _span = tracing::debug_span!("beam_laser_offsets", points = n, rows).entered();
        let mut excess: Vec<Option<f64>> = Vec::with_capacity(rows);
        for _ in 0..self.offset_rounds {
            let pts: &[Point3] = points;
            let nb = knn_self_rows(pts, rows, k + 1, true);
            // The plane test's scale: the plain fits' range noise (offsets included, so it
            // only over-states it: a conservative plane test).
            let Some(sigma_r) = self.range_sigma(pts, origins, &nb) else {
                break;
            };
            let plane_var = self.plane_ratio * sigma_r * sigma_r;
            par_fill(&mut excess, rows, None, |i| {
                if lasers[i] == LASER_UNKNOWN {
                    return None;
                }
                range_excess(i, pts, origins, lasers, nb.row(i), plane_var)
            });
            let mut by_group: HashMap<u32, Vec<f64>> = HashMap::new();
            for (i, e) in excess.iter().enumerate() {
                if let Some(e) = e {
                    by_group.entry(lasers[i]).or_default().push(*e);
                }
            }
            let offsets: HashMap<u32, f64> = by_group
                .into_iter()
                .filter(|(_, v)| v.len() >= self.offset_min.max(1))
                .map(|(g, mut v)| (g, median(&mut v)))
                .collect();
            corrected = offsets.len();
            tracing::debug!(groups = corrected, sigma_r, "laser offsets");
            if offsets.is_empty() {
                break;
            }
            for (i, p) in points.iter_mut().enumerate() {
                let Some(&off) = offsets.get(&lasers[i]) else {
                    continue;
                };
                if let Some((d, _)) = beam_of(*p, origins[i]) {
                    for a in 0..3 {
                        p[a] = (p[a] as f64 - off * d[a]) as f32;
                    }
                }
            }
        }
        corrected
    }

    /// The range-noise σ of a patch (patch units): [`range_noise_of`] over a sample of its
    /// owned points, with their neighbours from `nb`.
    pub fn range_sigma(&self, pts: &[Point3], origins: &[Point3], nb: &Neighbours) -> Option<f64> {
        let rows = nb.rows();
        let step = (rows / 4000).max(1);
        range_noise_of(
            (0..rows).step_by(step).map(|i| (i, nb.row(i))),
            pts,
            origins,
        )
    }

    /// Where point `p` (origin `o`) goes given its neighbours `pts[row[..]]` (entries equal
    /// to `me` are left out of the fit), the patch's range-noise σ `sigma_r` and the smallest
    /// scale `floor` (patch units).
    ///
    /// The neighbours are a plane when their middle spread exceeds `plane_ratio` × σ_r²,
    /// else a line (one scan line of a ring scanner). The fit is seeded at `p`'s own depth
    /// (neighbours within `seed_sigmas` σ of it across the plane, or across the line within
    /// the beam's plane), so at a depth edge it follows `p`'s surface, not the majority; a
    /// point with fewer than 3 neighbours' worth of support at its depth is on no surface
    /// ([`BeamMove::OffSurface`]). A move of more than `edge_sigmas` σ_r is not made.
    #[allow(clippy::too_many_arguments)]
    pub fn fit_one(
        &self,
        p: Point3,
        o: Point3,
        pts: &[Point3],
        row: &[u32],
        me: u32,
        sigma_r: f64,
        floor: f64,
    ) -> BeamMove {
        let Some((d, r)) = beam_of(p, o) else {
            return BeamMove::Kept;
        };
        let Some(f0) = plain_fit(p, pts, row, me) else {
            return BeamMove::Kept;
        };
        let idx = &f0.idx[..f0.m];
        let plane = f0.frame.lambda[1] > self.plane_ratio * sigma_r * sigma_r;
        // The depth direction: the plane's normal, or across the line within the beam's
        // plane; `None` when the beam runs along the line.
        let depth_dir = |f: &LocalFrame| -> Option<[f64; 3]> {
            if plane {
                return Some(f.n);
            }
            let du = dot(d, f.v);
            let g = [0, 1, 2].map(|a| d[a] - du * f.v[a]);
            let len = dot(g, g).sqrt();
            (len >= self.min_cos).then(|| g.map(|v| v / len))
        };
        let Some(mut g) = depth_dir(&f0.frame) else {
            return BeamMove::Kept;
        };
        // The noise expected along g at p: the range noise times the beam's cosine with g.
        let scale = (sigma_r * dot(g, d).abs().max(self.min_cos)).max(floor);
        let c = self.tukey * scale;
        let c_seed = self.seed_sigmas * scale;
        let off =
            |q: Point3, at: [f64; 3], g: [f64; 3]| dot(g, [0, 1, 2].map(|a| q[a] as f64 - at[a]));
        let p64 = p.map(f64::from);
        let mut w = [0.0f64; MAX_K];
        let mut support = 0.0;
        for (t, &j) in idx.iter().enumerate() {
            w[t] = tukey(off(pts[j as usize], p64, g) / c_seed);
            support += w[t];
        }
        if support < 3.0 {
            return BeamMove::OffSurface;
        }
        let mut frame = f0.frame;
        for _ in 0..self.rounds.max(1) {
            let mut mom = Moments::new(p);
            for (t, &j) in idx.iter().enumerate() {
                mom.add(pts[j as usize], w[t]);
            }
            let Some(f) = mom.frame() else {
                return BeamMove::Kept;
            };
            let Some(gf) = depth_dir(&f) else {
                return BeamMove::Kept;
            };
            frame = f;
            g = gf;
            for (t, &j) in idx.iter().enumerate() {
                w[t] = tukey(off(pts[j as usize], frame.origin, g) / c);
            }
        }
        if off(p, frame.origin, g).abs() > self.edge_sigmas * scale {
            return BeamMove::OffSurface;
        }
        let o64 = o.map(f64::from);
        let wv = [0, 1, 2].map(|a| frame.origin[a] - o64[a]);
        let t = if plane {
            let cos = dot(frame.n, d);
            if cos.abs() < self.min_cos {
                return BeamMove::Kept;
            }
            dot(frame.n, wv) / cos
        } else {
            // Closest approach of the beam to the line through the centroid along v.
            let du = dot(d, frame.v);
            (dot(d, wv) - du * dot(frame.v, wv)) / (1.0 - du * du)
        };
        if !(t.is_finite() && t > 0.0) || (t - r).abs() > self.edge_sigmas * sigma_r {
            return BeamMove::Kept;
        }
        BeamMove::Moved([0, 1, 2].map(|a| (o64[a] + t * d[a]) as f32))
    }

    /// Parameters from `key=value` pairs: `k`, `rounds`, `tukey`, `seed_sigmas`, `edge_sigmas`,
    /// `min_cos`,
    /// `iterations`, `flag_mixed` (true/false).
    pub fn from_spec(spec: &MethodSpec) -> Result<Self> {
        spec.check_keys(&[
            "k",
            "rounds",
            "tukey",
            "seed_sigmas",
            "edge_sigmas",
            "min_cos",
            "plane_ratio",
            "iterations",
            "flag_mixed",
            "offset_rounds",
            "offset_k",
            "offset_min",
            "tile",
        ])?;
        let d = BeamSmooth::default();
        let k: usize = spec_at_least(spec, "k", d.k, 3)?;
        if k > MAX_K {
            return Err(Error::invalid(
                "beam.k",
                format!("at most {MAX_K}, got {k}"),
            ));
        }
        let positive = |key: &str, v: f64| -> Result<f64> {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(Error::invalid(
                    format!("beam.{key}"),
                    format!("must be a positive number, got {v}"),
                ))
            }
        };
        let min_cos: f64 = spec.param("min_cos", d.min_cos)?;
        if !(0.0..1.0).contains(&min_cos) {
            return Err(Error::invalid(
                "beam.min_cos",
                format!("must be in [0, 1), got {min_cos}"),
            ));
        }
        Ok(BeamSmooth {
            k,
            rounds: spec_at_least(spec, "rounds", d.rounds, 1)?,
            tukey: positive("tukey", spec.param("tukey", d.tukey)?)?,
            seed_sigmas: positive("seed_sigmas", spec.param("seed_sigmas", d.seed_sigmas)?)?,
            edge_sigmas: positive("edge_sigmas", spec.param("edge_sigmas", d.edge_sigmas)?)?,
            min_cos,
            plane_ratio: positive("plane_ratio", spec.param("plane_ratio", d.plane_ratio)?)?,
            iterations: spec.param("iterations", d.iterations)?,
            flag_mixed: spec.param("flag_mixed", d.flag_mixed)?,
            offset_rounds: spec.param("offset_rounds", d.offset_rounds)?,
            offset_k: {
                let k: usize = spec_at_least(spec, "offset_k", d.offset_k, 6)?;
                if k > MAX_K {
                    return Err(Error::invalid(
                        "beam.offset_k",
                        format!("at most {MAX_K}, got {k}"),
                    ));
                }
                k
            },
            offset_min: spec_at_least(spec, "offset_min", d.offset_min, 1)?,
            tile: spec_at_least(spec, "tile", d.tile, 64)?,
        })
    }
}

impl Denoiser for BeamSmooth {
    fn name(&self) -> &str {
        "beam"
    }

    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            min_points: self.k + 1,
            max_owned: self.tile,
            ..TileSpec::default()
        }
    }

    fn uses_origins(&self) -> bool {
        true
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let n = patch.points.len();
        let rows = patch.n_owned.min(n);
        let k = self.k.min(n.saturating_sub(1));
        let Some(origins) = patch.origins.filter(|o| o.len() == n) else {
            return Err(Error::invalid(
                "beam",
                "moves points along their beams and needs each point's beam origin \
                 (gpcd clean --trajectory)",
            ));
        };
        let planned = control.planned(self.iterations);
        let _span = tracing::debug_span!("beam", points = n, rows, k).entered();
        let mut done = 0;
        if k < 3 || rows == 0 {
            return Ok(PatchReport {
                steps_done: 0,
                steps_planned: self.iterations,
            });
        }
        if let Some(lasers) = patch.lasers.filter(|l| l.len() == n)
            && self.offset_rounds > 0
        {
            self.remove_laser_offsets(patch.points, rows, origins, lasers);
        }
        let mut next: Vec<BeamMove> = Vec::with_capacity(rows);
        while done < planned && control.may_start(done) {
            let pts: &[Point3] = patch.points;
            let nb = knn_self_rows(pts, rows, k + 1, true);
            let floor = 1e-3 * median_spacing(&nb).max(f64::MIN_POSITIVE);
            let Some(sigma_r) = self.range_sigma(pts, origins, &nb) else {
                break;
            };
            par_fill(&mut next, rows, BeamMove::Kept, |i| {
                self.fit_one(pts[i], origins[i], pts, nb.row(i), i as u32, sigma_r, floor)
            });
            for (i, m) in next.iter().enumerate() {
                match *m {
                    BeamMove::Moved(q) => patch.points[i] = q,
                    BeamMove::OffSurface if self.flag_mixed => patch.flags[i] = true,
                    _ => {}
                }
            }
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

    /// A plane z = 0.2 x + 5 seen from origins moving along x at height 1.5, range-only
    /// Gaussian noise `sigma`: (noisy, clean, origins).
    fn plane_scan(sigma: f64, seed: u64) -> (Vec<Point3>, Vec<Point3>, Vec<Point3>) {
        let mut r = Rng::new(seed);
        let (mut noisy, mut clean, mut origins) = (vec![], vec![], vec![]);
        for i in 0..3000 {
            let o = [(i / 300) as f64 * 0.5, 0.0, 9.0];
            let (x, y) = (r.range(-4.0, 8.0), r.range(-4.0, 4.0));
            let q = [x, y, 0.1 * x + 5.0];
            let ray = [0, 1, 2].map(|a| q[a] - o[a]);
            let len = dot(ray, ray).sqrt();
            let e = sigma * r.normal();
            noisy.push([0, 1, 2].map(|a| (q[a] + e * ray[a] / len) as f32));
            clean.push(q.map(|v| v as f32));
            origins.push(o.map(|v| v as f32));
        }
        (noisy, clean, origins)
    }

    fn run(m: &BeamSmooth, pts: &mut [Point3], origins: &[Point3]) -> Vec<bool> {
        let mut flags = vec![false; pts.len()];
        let n = pts.len();
        let mut patch = Patch {
            origins: Some(origins),
            ..Patch::new(pts, n, &mut flags)
        };
        m.denoise_patch(&mut patch, &StepControl::UNLIMITED)
            .unwrap();
        flags
    }

    #[test]
    fn points_move_only_along_their_beams_and_the_error_drops() {
        let (noisy, clean, origins) = plane_scan(0.03, 4);
        let mut out = noisy.clone();
        run(&BeamSmooth::default(), &mut out, &origins);
        let mut e_in = 0.0;
        let mut e_out = 0.0;
        for i in 0..out.len() {
            let a = [0, 1, 2].map(|k| noisy[i][k] as f64 - origins[i][k] as f64);
            let b = [0, 1, 2].map(|k| out[i][k] as f64 - origins[i][k] as f64);
            // Parallel beams: the cross product vanishes (relative to the lengths).
            let c = [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ];
            let sin = dot(c, c).sqrt() / (dot(a, a).sqrt() * dot(b, b).sqrt());
            assert!(sin < 1e-5, "point {i} left its beam: sin {sin}");
            assert!(dot(a, b) > 0.0);
            e_in += gpcd_core::geometry::dist2(noisy[i], clean[i]) as f64;
            e_out += gpcd_core::geometry::dist2(out[i], clean[i]) as f64;
        }
        let ratio = (e_out / e_in).sqrt();
        assert!(ratio < 0.45, "RMS ratio {ratio}");
    }

    #[test]
    fn points_without_an_origin_stay_and_a_missing_origin_list_is_an_error() {
        let (noisy, _, mut origins) = plane_scan(0.03, 5);
        for o in origins.iter_mut().step_by(2) {
            *o = [f32::NAN; 3];
        }
        let mut out = noisy.clone();
        run(&BeamSmooth::default(), &mut out, &origins);
        for i in (0..out.len()).step_by(2) {
            assert_eq!(out[i], noisy[i]);
        }
        assert!((1..out.len()).step_by(2).any(|i| out[i] != noisy[i]));
        let mut pts = noisy.clone();
        let mut flags = vec![false; pts.len()];
        let mut patch = Patch {
            n_owned: pts.len(),
            points: &mut pts,
            units_per_model_unit: 1.0,
            flags: &mut flags,
            grid: None,
            origins: None,
            lasers: None,
        };
        let e = BeamSmooth::default()
            .denoise_patch(&mut patch, &StepControl::UNLIMITED)
            .unwrap_err();
        assert!(e.to_string().contains("origin"), "{e}");
    }

    #[test]
    fn a_step_keeps_its_step_and_a_return_between_two_surfaces_is_flagged() {
        // Two parallel walls 1 m apart (x = 10 for y < 0, x = 11 for y ≥ 0), seen from the
        // origin, range noise 1 cm; one return half-way between them at the step.
        let mut r = Rng::new(9);
        let mut pts = Vec::new();
        for _ in 0..4000 {
            let y = r.range(-2.0, 2.0);
            let z = r.range(-1.0, 1.0);
            let x = if y < 0.0 { 10.0 } else { 11.0 };
            let len = (x * x + y * y + z * z).sqrt();
            let e = 0.01 * r.normal();
            pts.push([
                (x + e * x / len) as f32,
                (y + e * y / len) as f32,
                (z + e * z / len) as f32,
            ]);
        }
        pts.push([10.5, 0.0, 0.0]);
        let origins = vec![[0.0f32; 3]; pts.len()];
        let mut out = pts.clone();
        let flags = run(&BeamSmooth::default(), &mut out, &origins);
        for (i, p) in out.iter().enumerate().take(4000) {
            let wall = if pts[i][1] < 0.0 { 10.0 } else { 11.0 };
            assert!(
                (p[0] as f64 - wall).abs() < 0.05,
                "point {i} at y {} left its wall: x {}",
                p[1],
                p[0]
            );
        }
        assert_eq!(out[4000], pts[4000], "the mixed return is not moved");
        assert!(flags[4000], "the mixed return is flagged");
        let flagged = flags[..4000].iter().filter(|&&f| f).count();
        assert!(flagged < 40, "{flagged} wall points flagged");
    }
}

#[cfg(test)]
mod laser_tests {
    use super::*;
    use gpcd_core::util::Rng;

    /// A ground plane z = 0 and a wall x = 8 scanned by `n_l` lasers fanned in elevation
    /// (−15° to +15°) from 3 origins along y (sweeps), laser `l` of sweep `s` reading its
    /// ranges `offsets[s * n_l + l]` too long, with Gaussian range noise `sigma`:
    /// (noisy, clean, origins, groups).
    fn offset_scan(
        offsets: &[f64],
        n_l: usize,
        sigma: f64,
        seed: u64,
    ) -> (Vec<Point3>, Vec<Point3>, Vec<Point3>, Vec<u32>) {
        let mut r = Rng::new(seed);
        let (mut noisy, mut clean, mut origins, mut lasers) = (vec![], vec![], vec![], vec![]);
        for s in 0..3 {
            let o = [0.0, s as f64 * 1.5, 2.0];
            for l in 0..n_l {
                // Elevations from −15° to +15° (2° apart for 16 lasers): mostly the wall.
                let el = (-15.0 + 30.0 * l as f64 / (n_l - 1) as f64).to_radians();
                for a in 0..600 {
                    let az = (-50.0 + 100.0 * a as f64 / 600.0).to_radians();
                    let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                    // First hit of the ground (z = 0) or the wall (x = 12).
                    let t_ground = if d[2] < 0.0 {
                        -o[2] / d[2]
                    } else {
                        f64::INFINITY
                    };
                    let t_wall = (8.0 - o[0]) / d[0];
                    let t = t_ground.min(t_wall);
                    if !(t.is_finite() && t < 60.0) {
                        continue;
                    }
                    let q = [0, 1, 2].map(|k| o[k] + t * d[k]);
                    let m = t + offsets[s * n_l + l] + sigma * r.normal();
                    noisy.push([0, 1, 2].map(|k| (o[k] + m * d[k]) as f32));
                    clean.push(q.map(|v| v as f32));
                    origins.push(o.map(|v| v as f32));
                    lasers.push(((s as u32) << 16) | l as u32);
                }
            }
        }
        (noisy, clean, origins, lasers)
    }

    fn rms_range_error(pts: &[Point3], clean: &[Point3], origins: &[Point3]) -> f64 {
        let s: f64 = pts
            .iter()
            .zip(clean)
            .zip(origins)
            .map(|((p, c), o)| {
                let (_, rp) = beam_of(*p, *o).unwrap();
                let (_, rc) = beam_of(*c, *o).unwrap();
                (rp - rc) * (rp - rc)
            })
            .sum();
        (s / pts.len() as f64).sqrt()
    }

    #[test]
    fn laser_offsets_are_mostly_removed_and_moves_stay_on_the_beams() {
        // Per-sweep offsets, as a sensor whose calibration drifts between sweeps (Blensor
        // redraws them every frame): σ 5 cm against 5 mm of noise.
        let n_l = 16;
        let mut r = Rng::new(11);
        let offsets: Vec<f64> = (0..3 * n_l).map(|_| 0.05 * r.normal()).collect();
        let (mut pts, clean, origins, lasers) = offset_scan(&offsets, n_l, 0.005, 3);
        let noisy = pts.clone();
        let before = rms_range_error(&pts, &clean, &origins);
        let m = BeamSmooth::default();
        let n = pts.len();
        let groups = m.remove_laser_offsets(&mut pts, n, &origins, &lasers);
        assert!(groups >= 40, "{groups} of 16 lasers × 3 sweeps corrected");
        let after = rms_range_error(&pts, &clean, &origins);
        assert!(before > 0.04, "{before}");
        assert!(after < 0.5 * before, "range RMS {before} -> {after}");
        // Every move is along the point's own beam.
        for ((p, q), o) in pts.iter().zip(&noisy).zip(&origins) {
            let (d0, _) = beam_of(*q, *o).unwrap();
            let (d1, _) = beam_of(*p, *o).unwrap();
            assert!(dot(d0, d1) > 1.0 - 1e-9, "moved off its beam");
        }
    }

    #[test]
    fn without_offset_rounds_or_groups_nothing_moves() {
        let offsets = vec![0.05; 3 * 16];
        let (pts, _, origins, lasers) = offset_scan(&offsets, 16, 0.005, 4);
        let n = pts.len();
        let off = BeamSmooth {
            offset_rounds: 0,
            ..BeamSmooth::default()
        };
        let mut a = pts.clone();
        assert_eq!(off.remove_laser_offsets(&mut a, n, &origins, &lasers), 0);
        assert_eq!(a, pts);
        // All points of one group: no other group to compare with.
        let mut b = pts.clone();
        let one = vec![7u32; n];
        assert_eq!(
            BeamSmooth::default().remove_laser_offsets(&mut b, n, &origins, &one),
            0
        );
        assert_eq!(b, pts);
    }
}
