//! UniNet on scans: a tangential uniformity pass for unorganised depth clouds.
//!
//! The object UniNet ([`crate::uninet`]) works in units of a patch's mean k-NN spacing `h`
//! (its inputs are divided by `h`, its output multiplied by it), so it is scale-free but
//! needs one spacing per patch. A depth cloud in metres has no single spacing (a camera's
//! point density falls with range²), so here every point gets its own **local spacing**
//! `h_i` (the mean distance to its K nearest neighbours, averaged over itself and those
//! neighbours) and its edges are normalised by `h_i`: each k-NN neighbourhood is put at the
//! scale UniNet was trained on, without tiles.
//!
//! Each pass moves point `i` by `step · h_i · UniNet_i`, minus the component along the local
//! surface normal (PCA of its [`NORMAL_K`] nearest neighbours), so points slide along the
//! surface and the range denoising before it is not undone. The total move of a point over
//! all passes is at most `bound · h_i` (metres: a fraction of the local point spacing).
//!
//! Points leave their beams: this is for clouds whose beam structure carries no meaning
//! (unorganised depth clouds, accumulated maps), never for LiDAR sweeps.

use crate::uninet::{UniGeometry, UniNet};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::geometry::knn::knn_self;
use gpcd_denoise::StepControl;
use gpcd_denoise::classical::local::sym3_eigen;
use rayon::prelude::*;
use std::sync::Arc;

/// The UniNet file a pass uses unless `uninet_weights` names another.
pub const WEIGHTS: &str = "embedded:uninet-psr.safetensors";

/// Neighbours of the PCA plane fit that gives each point's normal.
pub const NORMAL_K: usize = 16;

/// Default step per pass (the move is `step · h_i · UniNet_i`).
pub const STEP: f32 = 1.0;

/// Default number of passes.
pub const PASSES: usize = 1;

/// Default bound of a point's total move, in units of its local spacing `h_i`.
pub const BOUND: f32 = 0.5;

/// A UniNet run along the surface of a cloud in metres.
#[derive(Clone, Debug)]
pub struct TangentialUniNet {
    /// The object UniNet (any `gpcd-uninet-v1` file; the shipped one is trained on
    /// unit-sphere object patches).
    pub net: Arc<UniNet>,
    /// Step per pass, in units of the local spacing times UniNet's output.
    pub step: f32,
    /// Passes (each recomputes neighbours, spacings and normals).
    pub passes: usize,
    /// Largest total move of a point, in units of its local spacing `h_i` (first pass's).
    pub bound: f32,
}

/// What a [`TangentialUniNet::apply`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UniformReport {
    /// Passes run (fewer than planned after a deadline).
    pub passes: u32,
    /// Largest move of a point, cloud units (metres).
    pub max_move: f32,
    /// Median local spacing `h_i` of the first pass, cloud units.
    pub median_spacing: f32,
}

impl TangentialUniNet {
    /// Checks the settings: `step` finite and ≥ 0, `bound` finite and ≥ 0, `passes` ≤ 8.
    pub fn new(net: Arc<UniNet>, step: f32, passes: usize, bound: f32) -> Result<Self> {
        crate::methods::check_non_negative("uninet_step", step, "")?;
        crate::methods::check_non_negative("uninet_bound", bound, "")?;
        if passes > 8 {
            return Err(Error::invalid(
                "uninet_passes",
                format!("{passes}: at most 8"),
            ));
        }
        Ok(TangentialUniNet {
            net,
            step,
            passes,
            bound,
        })
    }

    /// The pass a method's `uninet_weights` (default `weights`, e.g. [`WEIGHTS`]),
    /// `uninet_step`, `uninet_passes` and `uninet_bound` parameters describe. Unset
    /// settings come from the weights file's metadata `step`, `passes` and `bound` (what a
    /// UniNet trained for these passes was trained with, `gpcd train fit-uninet`), else
    /// [`STEP`], `passes` and [`BOUND`].
    pub fn from_spec(
        spec: &gpcd_denoise::MethodSpec,
        weights: &str,
        passes: usize,
    ) -> Result<Self> {
        let p = std::path::PathBuf::from(spec.param("uninet_weights", weights.to_string())?);
        let file = crate::params::TensorFile::read(&p)?;
        fn trained<T: std::str::FromStr>(file: &crate::params::TensorFile, key: &str, or: T) -> T {
            file.metadata
                .get(key)
                .and_then(|v| v.parse().ok())
                .unwrap_or(or)
        }
        TangentialUniNet::new(
            Arc::new(UniNet::from_file(&file, &p)?),
            spec.param("uninet_step", trained(&file, "step", STEP))?,
            spec.param("uninet_passes", trained(&file, "passes", passes))?,
            spec.param("uninet_bound", trained(&file, "bound", BOUND))?,
        )
    }

    /// Moves the points with `movable[i]` (all when `None`) along the surface, in place;
    /// the others stay bit-identical and are not neighbours. Points must be finite. A pass
    /// starts only while `control`'s deadline allows; clouds of at most [`NORMAL_K`]
    /// movable points are left as they are.
    pub fn apply(
        &self,
        points: &mut [Point3],
        movable: Option<&[bool]>,
        control: &StepControl,
    ) -> Result<UniformReport> {
        let keep: Vec<usize> = match movable {
            Some(m) if m.len() == points.len() => (0..points.len()).filter(|&i| m[i]).collect(),
            Some(m) => {
                return Err(Error::invalid(
                    "uninet mask",
                    format!("{} flags for {} points", m.len(), points.len()),
                ));
            }
            None => (0..points.len()).collect(),
        };
        let mut report = UniformReport::default();
        let k = self.net.cfg.k;
        if keep.len() <= NORMAL_K.max(k) || self.passes == 0 {
            return Ok(report);
        }
        let start: Vec<Point3> = keep.iter().map(|&i| points[i]).collect();
        gpcd_core::geometry::cloud::check_points(&start, "UniNet input")?;
        let mut cur = start.clone();
        let mut limit: Vec<f32> = Vec::new();
        // Only the deadline counts here: the step cap belongs to the gradient steps.
        let deadline = StepControl {
            deadline: control.deadline,
            max_steps: None,
        };
        while (report.passes as usize) < self.passes && deadline.may_start(0) {
            let _s = tracing::debug_span!("scan_uninet_pass", pass = report.passes).entered();
            let (moves, h) = self.pass_moves(&cur);
            if limit.is_empty() {
                limit = h.iter().map(|&h| self.bound * h).collect();
                report.median_spacing = median(&h);
            }
            cur.par_iter_mut()
                .zip(&moves)
                .zip(start.par_iter().zip(&limit))
                .for_each(|((c, m), (s, &lim))| {
                    *c = bounded_position(*s, *c, *m, lim).0;
                });
            report.passes += 1;
        }
        for (j, &i) in keep.iter().enumerate() {
            let c = cur[j];
            if c != start[j] {
                let d = [c[0] - start[j][0], c[1] - start[j][1], c[2] - start[j][2]];
                report.max_move = report.max_move.max(norm(d));
                points[i] = c;
            }
        }
        tracing::debug!(?report, "scan uninet");
        Ok(report)
    }

    /// One pass's tangential move of every point (cloud units) and the local spacings
    /// `h_i`. Points whose spacing is not positive get no move.
    fn pass_moves(&self, pts: &[Point3]) -> (Vec<Point3>, Vec<f32>) {
        let pass = PassGeometry::of(pts, self.net.cfg.k);
        let d = self.net.forward_geometry(&pass.geo);
        let moves = (0..pts.len())
            .into_par_iter()
            .map(|i| pass.tangential_move(i, d[i], self.step))
            .collect();
        (moves, pass.h)
    }
}

/// What one [`TangentialUniNet`] pass sees of a cloud: UniNet's geometry with every
/// neighbourhood in its own point's spacing units, the local spacings `h_i` (cloud units)
/// and the unit normals the moves are projected off. The trainer builds the same.
pub struct PassGeometry {
    /// UniNet input (k-NN edges and offsets divided by `h_i`; `geo.h` = 1).
    pub geo: UniGeometry,
    /// Local spacing per point ([`local_spacing`]), cloud units.
    pub h: Vec<f32>,
    /// Unit normal per point: PCA of it and its [`NORMAL_K`] nearest neighbours.
    pub normals: Vec<Point3>,
}

impl PassGeometry {
    /// The pass geometry of `pts` for a UniNet of `k` neighbours (needs more than
    /// `max(k, NORMAL_K)` finite points).
    pub fn of(pts: &[Point3], k: usize) -> PassGeometry {
        let n = pts.len();
        let kk = NORMAL_K.max(k);
        let nb = knn_self(pts, kk, false);
        let row = |i: usize| &nb.idx[i * kk..(i + 1) * kk];
        let h = spacing_of(&nb, k);
        let idx: Vec<u32> = (0..n).flat_map(|i| row(i)[..k].to_vec()).collect();
        let normals = (0..n)
            .into_par_iter()
            .map(|i| normal(pts, i, row(i)))
            .collect();
        PassGeometry {
            geo: UniGeometry::with_scales(pts, idx, k, &h),
            h,
            normals,
        }
    }

    /// Point `i`'s move (cloud units) for UniNet output `d` (units of `h_i`):
    /// `step · h_i · d` minus its component along the normal. Zero where `h_i` or `d` is not
    /// finite or the spacing is not positive.
    pub fn tangential_move(&self, i: usize, d: Point3, step: f32) -> Point3 {
        let h = self.h[i];
        if !(h > 0.0 && h.is_finite() && d.iter().all(|v| v.is_finite())) {
            return [0.0; 3];
        }
        let s = step * h;
        let m = [d[0] * s, d[1] * s, d[2] * s];
        let nrm = self.normals[i];
        let dot = m[0] * nrm[0] + m[1] * nrm[1] + m[2] * nrm[2];
        [
            m[0] - dot * nrm[0],
            m[1] - dot * nrm[1],
            m[2] - dot * nrm[2],
        ]
    }
}

/// Where a point at `cur` goes when moved by `m`, with its total move from `start` cut to
/// length `limit` (cloud units), and the factor the total move was scaled by (1 = not cut).
pub fn bounded_position(start: Point3, cur: Point3, m: Point3, limit: f32) -> (Point3, f32) {
    let mut t = [0f32; 3];
    for a in 0..3 {
        t[a] = cur[a] + m[a] - start[a];
    }
    let len = norm(t);
    let f = if len > limit && len > 0.0 {
        limit / len
    } else {
        1.0
    };
    (
        [
            start[0] + t[0] * f,
            start[1] + t[1] * f,
            start[2] + t[2] * f,
        ],
        f,
    )
}

/// Every point's local spacing `h_i` (cloud units): the mean distance to its `k` nearest
/// neighbours, averaged over the point and those neighbours. The scale [`TangentialUniNet`]
/// normalises each neighbourhood by and bounds moves with. Needs more than
/// `max(k, NORMAL_K)` finite points (else rows are padded and spacings are infinite).
pub fn local_spacing(points: &[Point3], k: usize) -> Vec<f32> {
    spacing_of(&knn_self(points, NORMAL_K.max(k), false), k)
}

/// [`local_spacing`] from k-NN rows of at least `k` neighbours each.
fn spacing_of(nb: &gpcd_core::geometry::knn::Neighbours, k: usize) -> Vec<f32> {
    let (n, kk) = (nb.rows(), nb.k);
    let row = |i: usize| &nb.idx[i * kk..i * kk + k];
    let own: Vec<f32> = (0..n)
        .into_par_iter()
        .map(|i| {
            let d = &nb.dist2[i * kk..i * kk + k];
            d.iter().map(|&d| d.sqrt()).sum::<f32>() / k as f32
        })
        .collect();
    (0..n)
        .into_par_iter()
        .map(|i| {
            let s: f32 = row(i).iter().map(|&j| own[j as usize]).sum();
            (s + own[i]) / (k + 1) as f32
        })
        .collect()
}

/// Unit normal at `pts[i]`: the smallest-variance axis of it and its neighbours `nb`.
fn normal(pts: &[Point3], i: usize, nb: &[u32]) -> Point3 {
    let m = (nb.len() + 1) as f64;
    let mut c = [0f64; 3];
    let at = |j: usize| pts[j].map(|v| v as f64);
    for j in nb.iter().map(|&j| j as usize).chain([i]) {
        let p = at(j);
        for a in 0..3 {
            c[a] += p[a] / m;
        }
    }
    let mut cov = [[0f64; 3]; 3];
    for j in nb.iter().map(|&j| j as usize).chain([i]) {
        let p = at(j);
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        for a in 0..3 {
            for b in 0..3 {
                cov[a][b] += d[a] * d[b];
            }
        }
    }
    let (_, v) = sym3_eigen(cov);
    v[0].map(|x| x as f32)
}

fn norm(v: Point3) -> f32 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn median(v: &[f32]) -> f32 {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    let mid = s.len() / 2;
    *s.select_nth_unstable_by(mid, f32::total_cmp).1
}
