//! The tiling and scheduling engine: runs any [`Denoiser`] over a whole cloud.
//!
//! Point-preserving by construction: the finite points are split by recursive median cuts
//! (largest box extent first) into tiles of at most `max_owned` points; **each point is owned
//! by exactly one tile**. A tile's patch is its owned points followed by a halo — every
//! other point inside the tile's box grown by `halo × largest extent` — so methods see
//! context across tile borders. Only owned points are written back, to their original
//! index, so the output has the input's points in the input's order, and attributes (kept
//! by the caller alongside) stay attached. Non-finite points are passed through untouched.
//!
//! Tiles run in parallel on the current rayon pool. A [`StepControl`] deadline is shared by
//! all tiles: iterative methods stop starting new steps when it passes and the best result so
//! far is returned (anytime behaviour); the report counts how many tiles were cut.
//!
//! Flag-only methods with a [`ScoredFlagger`] form ([`Denoiser::scored`]) run in two passes
//! over the same patches: per-point scores of the owned points, then each patch's flags from
//! its members' scores, a halo point's score reused from its own patch where both patches
//! hold its whole neighbourhood (`run_scored`): the flags of running every patch on its own,
//! with each point searched about once instead of once per patch that holds it.

use crate::{Denoiser, Patch, PatchReport, ScoredFlagger, StepControl};
use gpcd_core::error::Result;
use gpcd_core::geometry::{GridPos, Normalization, Point3};
use rayon::prelude::*;
use std::time::{Duration, Instant};

/// Which frame a patch is mapped into before the denoiser sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FrameMode {
    /// The whole cloud normalised to the unit sphere once (bounding-box centre, max norm);
    /// tiles are subsets of that frame. Right for object scans (the backbones' training frame).
    CloudUnitSphere,
    /// Each patch (owned + halo) normalised to its own unit sphere.
    TileUnitSphere,
    /// Each patch centred on its tile box and divided by a fixed scale (cloud units per model
    /// unit), e.g. chosen so the sensor's noise lands at the noise level a model was trained on.
    Metric { units_per_model_unit: f64 },
    /// Points handed over as they came (no centring, no scaling), so a sensor-frame cloud
    /// keeps its sensor at the origin: for methods that move points along their beams.
    Sensor,
}

/// How the engine runs a denoiser.
#[derive(Clone, Copy, Debug)]
pub struct EngineConfig {
    /// Patch frame.
    pub frame: FrameMode,
    /// Overrides the method's preferred owned points per tile.
    pub max_owned: Option<usize>,
    /// Overrides the method's halo fraction.
    pub halo: Option<f32>,
    /// Deadline and step cap shared by all tiles.
    pub control: StepControl,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            frame: FrameMode::CloudUnitSphere,
            max_owned: None,
            halo: None,
            control: StepControl::UNLIMITED,
        }
    }
}

/// Summary of one engine run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunReport {
    /// Tiles processed.
    pub tiles: usize,
    /// Points owned by tiles (the finite input points).
    pub points: usize,
    /// Halo points handed to methods in total (context overhead).
    pub halo_points: usize,
    /// Non-finite input points passed through unchanged.
    pub skipped_nonfinite: usize,
    /// Tiles that stopped before their full schedule (deadline or step cap).
    pub cut_tiles: usize,
    /// Fewest steps any tile completed.
    pub steps_min: u32,
    /// Most steps any tile completed.
    pub steps_max: u32,
    /// Wall time of the run.
    pub elapsed: Duration,
}

/// The engine's result: positions in input order, flags, and the report.
#[derive(Clone, Debug, Default)]
pub struct EngineOutput {
    /// New position of every input point (same length and order as the input).
    pub points: Vec<Point3>,
    /// Outlier flags set by the method (same length as `points`).
    pub flags: Vec<bool>,
    /// What happened.
    pub report: RunReport,
}

/// What a point its method flagged (outlier, mixed pixel) becomes in a frame-by-frame output
/// (`gpcd denoise`, the daemon; the LAS cleaner classifies instead).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FlaggedPoints {
    /// Published as the method left it (a mixed pixel: its input position).
    Keep,
    /// x, y, z set to NaN: the PCL / ROS convention for an invalid point of an organised
    /// cloud; count, order and every non-xyz byte stay.
    #[default]
    Nan,
}

impl FlaggedPoints {
    /// Every policy.
    pub const ALL: [FlaggedPoints; 2] = [FlaggedPoints::Nan, FlaggedPoints::Keep];

    /// `keep` or `nan`.
    pub fn name(self) -> &'static str {
        match self {
            FlaggedPoints::Keep => "keep",
            FlaggedPoints::Nan => "nan",
        }
    }

    /// One line for help texts.
    pub fn describe(self) -> &'static str {
        match self {
            FlaggedPoints::Keep => "flagged points as the method left them",
            FlaggedPoints::Nan => {
                "flagged points' x, y, z set to NaN (count, order, other fields kept)"
            }
        }
    }
}

impl std::str::FromStr for FlaggedPoints {
    type Err = gpcd_core::error::Error;
    fn from_str(s: &str) -> Result<Self> {
        FlaggedPoints::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| {
                gpcd_core::error::Error::invalid(
                    "flagged",
                    format!("{s:?}: expected \"nan\" or \"keep\""),
                )
            })
    }
}

impl FlaggedPoints {
    /// Applies the policy to the positions of the points flagged in `flags` (one per point;
    /// a shorter list leaves the rest alone); returns how many are flagged.
    pub fn apply(self, points: &mut [Point3], flags: &[bool]) -> usize {
        let mut flagged = 0;
        for (p, _) in points.iter_mut().zip(flags).filter(|(_, f)| **f) {
            flagged += 1;
            if self == FlaggedPoints::Nan {
                *p = [f32::NAN; 3];
            }
        }
        flagged
    }
}

/// A spatial split node over a range of `order`.
struct SplitNode {
    lo: Point3,
    hi: Point3,
    start: usize,
    end: usize,
    /// Children node indices, or `None` for a leaf (a tile).
    children: Option<(usize, usize)>,
}

fn bounds(points: &[Point3], idx: &[u32]) -> (Point3, Point3) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for &i in idx {
        let p = points[i as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// A subtree of the split, built recursively (both halves in parallel) before it is
/// numbered into [`SplitNode`]s.
struct SubTree {
    lo: Point3,
    hi: Point3,
    start: usize,
    end: usize,
    children: Option<Box<(SubTree, SubTree)>>,
}

/// Below this many points a subtree is split on the calling thread only (rayon's join costs
/// more than the work).
const PARALLEL_SPLIT_MIN: usize = 1 << 16;

/// Points near a cut, as a fraction of the box's largest extent: the band [`cut_axis`] counts.
const CUT_BAND: f32 = 0.01;

/// Axes considered by [`cut_axis`]: their median of a sample of this many points.
const CUT_SAMPLE: usize = 4096;

/// The axis of a node's median cut: its largest extent, unless (`layer_aware`) the cut there would run
/// through a dense layer — more than 1.5× as many points within [`CUT_BAND`] × the largest
/// extent of the cut plane as another axis's cut (medians and counts over an even sample of
/// at most [`CUT_SAMPLE`] points). A street survey's tile of road and façades is tallest in
/// z, and half its points are road: the z median lies inside the road's noise, and both
/// halves then need the whole road as halo.
fn cut_axis(
    points: &[Point3],
    order: &[u32],
    (lo, hi): (Point3, Point3),
    layer_aware: bool,
) -> usize {
    let ext = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    let largest = (0..3)
        .max_by(|&a, &b| ext[a].total_cmp(&ext[b]))
        .unwrap_or(0);
    if !layer_aware {
        return largest;
    }
    let step = order.len().div_ceil(CUT_SAMPLE).max(1);
    let sample: Vec<Point3> = order
        .iter()
        .step_by(step)
        .map(|&i| points[i as usize])
        .collect();
    let band = CUT_BAND * ext[largest];
    if sample.len() < 16 || band.is_nan() || band <= 0.0 {
        return largest;
    }
    let near_cut = |axis: usize| -> usize {
        let mut v: Vec<f32> = sample.iter().map(|p| p[axis]).collect();
        let mid = v.len() / 2;
        let m = *v.select_nth_unstable_by(mid, f32::total_cmp).1;
        v.iter().filter(|&&x| (x - m).abs() <= band).count()
    };
    let counts = [near_cut(0), near_cut(1), near_cut(2)];
    let fewest = (0..3).min_by_key(|&a| (counts[a], a)).unwrap_or(largest);
    if 2 * counts[largest] > 3 * counts[fewest] {
        fewest
    } else {
        largest
    }
}

/// How the split tree cuts: at most `max_owned` points per leaf; `layer_aware`: see
/// [`cut_axis`] (methods with a reach cap, [`TileSpec::halo_neighbours`]).
#[derive(Clone, Copy, Debug)]
struct Cuts {
    max_owned: usize,
    layer_aware: bool,
}

/// Splits `order` (the points of the subtree starting at `start`, box `[lo, hi]`) by
/// recursive median cuts, largest extent first (unless that cut runs through a dense layer:
/// [`cut_axis`]), until at most `max_owned` remain.
fn split_subtree(
    points: &[Point3],
    order: &mut [u32],
    start: usize,
    (lo, hi): (Point3, Point3),
    cuts: Cuts,
) -> SubTree {
    let len = order.len();
    let mut node = SubTree {
        lo,
        hi,
        start,
        end: start + len,
        children: None,
    };
    if len <= cuts.max_owned {
        return node;
    }
    let axis = cut_axis(points, order, (lo, hi), cuts.layer_aware);
    let mid = len / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        points[a as usize][axis].total_cmp(&points[b as usize][axis])
    });
    let (left, right) = order.split_at_mut(mid);
    let children = if len >= PARALLEL_SPLIT_MIN {
        rayon::join(
            || {
                let b = bounds(points, left);
                split_subtree(points, left, start, b, cuts)
            },
            || {
                let b = bounds(points, right);
                split_subtree(points, right, start + mid, b, cuts)
            },
        )
    } else {
        let (bl, br) = (bounds(points, left), bounds(points, right));
        (
            split_subtree(points, left, start, bl, cuts),
            split_subtree(points, right, start + mid, br, cuts),
        )
    };
    node.children = Some(Box::new(children));
    node
}

/// The split tree of the finite points `order`: median cuts (largest box extent first) until
/// every leaf holds at most `max_owned` points. `order` is permuted so that each node's
/// points are `order[start..end]`. Node 0 is the root; the numbering (children appended in
/// pairs, right subtree expanded first) is that of a depth-first stack, which the halo
/// collection's traversal order, hence each patch's member order, follows.
fn build_splits(points: &[Point3], order: &mut [u32], cuts: Cuts) -> Vec<SplitNode> {
    let root_box = bounds(points, order);
    let root = split_subtree(points, order, 0, root_box, cuts);
    let node_of = |t: &SubTree| SplitNode {
        lo: t.lo,
        hi: t.hi,
        start: t.start,
        end: t.end,
        children: None,
    };
    let mut nodes = vec![node_of(&root)];
    let mut stack = vec![(0usize, &root)];
    while let Some((ni, t)) = stack.pop() {
        let Some(c) = t.children.as_deref() else {
            continue;
        };
        let l = nodes.len();
        nodes.push(node_of(&c.0));
        nodes.push(node_of(&c.1));
        nodes[ni].children = Some((l, l + 1));
        stack.push((l, &c.0));
        stack.push((l + 1, &c.1));
    }
    nodes
}

/// Halo points of a leaf further from the own tile's box than the leaf's reach are left out
/// ([`TileSpec::halo_neighbours`]): a sparse tile's wide halo must not take in all of a dense
/// surface beside it (a façade tile over the road of a street survey).
struct ReachLimit<'a> {
    /// Per node: its reach (cloud units; ∞ = no limit).
    per_node: &'a [f32],
    /// The own tile's box (before growing).
    lo: Point3,
    hi: Point3,
}

/// Chebyshev distance from `p` to the box `[lo, hi]` (0 inside).
fn outside(p: &Point3, lo: Point3, hi: Point3) -> f32 {
    (0..3)
        .map(|a| (lo[a] - p[a]).max(p[a] - hi[a]))
        .fold(0.0f32, f32::max)
}

/// Collects the points of leaves other than `own` that fall inside the box `[lo, hi]` (and
/// within their leaf's reach of the own box, with `limit`): their input indices into `out`
/// and their positions into `out_pts` (`sorted` holds the position of `order[j]` at `j`, so
/// the scan reads memory in order).
#[allow(clippy::too_many_arguments)]
fn collect_halo(
    nodes: &[SplitNode],
    order: &[u32],
    sorted: &[Point3],
    own: usize,
    (lo, hi): (Point3, Point3),
    limit: Option<&ReachLimit<'_>>,
    out: &mut Vec<u32>,
    out_pts: &mut Vec<Point3>,
) {
    let inside = |p: &Point3| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]);
    // The grown box's margin: a leaf reaching at least that far needs no distance test.
    let margin = limit.map_or(0.0, |l| {
        (0..3)
            .map(|a| (l.lo[a] - lo[a]).min(hi[a] - l.hi[a]))
            .fold(f32::INFINITY, f32::min)
    });
    let mut stack = vec![0usize];
    while let Some(ni) = stack.pop() {
        let n = &nodes[ni];
        if ni == own || (0..3).any(|a| n.hi[a] < lo[a] || n.lo[a] > hi[a]) {
            continue;
        }
        match n.children {
            Some((l, r)) => {
                stack.push(l);
                stack.push(r);
            }
            None => {
                let (ids, pts) = (&order[n.start..n.end], &sorted[n.start..n.end]);
                let within = limit.filter(|l| l.per_node[ni] < margin);
                if let Some(l) = within {
                    let r = l.per_node[ni];
                    for (&i, p) in ids.iter().zip(pts) {
                        if inside(p) && outside(p, l.lo, l.hi) <= r {
                            out.push(i);
                            out_pts.push(*p);
                        }
                    }
                    continue;
                }
                if (0..3).all(|a| n.lo[a] >= lo[a] && n.hi[a] <= hi[a]) {
                    // The whole leaf lies inside.
                    out.extend_from_slice(ids);
                    out_pts.extend_from_slice(pts);
                    continue;
                }
                for (&i, p) in ids.iter().zip(pts) {
                    if inside(p) {
                        out.push(i);
                        out_pts.push(*p);
                    }
                }
            }
        }
    }
}

/// The tiling of one run: split tree, owned order, and how patches are framed.
struct Layout<'a> {
    nodes: &'a [SplitNode],
    order: &'a [u32],
    points: &'a [Point3],
    /// `points[order[j]]` at `j`: each leaf's positions contiguous.
    sorted: &'a [Point3],
    halo: f32,
    /// Per node, the reach of [`TileSpec::halo_neighbours`] neighbours among a leaf's points
    /// ([`reach`]; ∞ for inner nodes and where not estimated); empty = no cap.
    leaf_reach: Vec<f32>,
    frame_mode: FrameMode,
    cloud_norm: Option<Normalization>,
}

/// A leaf's patch before framing: owned indices, all members (owned first, then halo), their
/// input positions, and the frame.
struct PatchInput {
    owned: Vec<u32>,
    members: Vec<u32>,
    raw: Vec<Point3>,
    norm: Normalization,
    /// The grown box: every finite point inside it is a member.
    lo: Point3,
    hi: Point3,
}

impl Layout<'_> {
    /// The patch of leaf `li`: its owned points plus every other point inside its box grown
    /// by `halo × largest extent` — with a reach cap ([`TileSpec::halo_neighbours`]) at most
    /// the leaf's reach, and of each other leaf only the points within that leaf's reach of
    /// the box — and the patch frame.
    fn patch(&self, li: usize) -> Result<PatchInput> {
        let leaf = &self.nodes[li];
        let owned: Vec<u32> = self.order[leaf.start..leaf.end].to_vec();
        let ext = (0..3)
            .map(|a| leaf.hi[a] - leaf.lo[a])
            .fold(0.0f32, f32::max);
        let mut m = self.halo * ext;
        let limit = (!self.leaf_reach.is_empty()).then(|| ReachLimit {
            per_node: &self.leaf_reach,
            lo: leaf.lo,
            hi: leaf.hi,
        });
        if limit.is_some() {
            m = m.min(self.leaf_reach[li]);
        }
        let lo = [leaf.lo[0] - m, leaf.lo[1] - m, leaf.lo[2] - m];
        let hi = [leaf.hi[0] + m, leaf.hi[1] + m, leaf.hi[2] + m];
        let mut members = owned.clone();
        let mut raw: Vec<Point3> = self.sorted[leaf.start..leaf.end].to_vec();
        if m > 0.0 {
            collect_halo(
                self.nodes,
                self.order,
                self.sorted,
                li,
                (lo, hi),
                limit.as_ref(),
                &mut members,
                &mut raw,
            );
        }
        let norm = match self.frame_mode {
            FrameMode::CloudUnitSphere => self.cloud_norm.unwrap_or(Normalization::IDENTITY),
            FrameMode::TileUnitSphere => Normalization::unit_sphere(&raw)?,
            FrameMode::Metric {
                units_per_model_unit,
            } => Normalization {
                center: [
                    (leaf.lo[0] as f64 + leaf.hi[0] as f64) / 2.0,
                    (leaf.lo[1] as f64 + leaf.hi[1] as f64) / 2.0,
                    (leaf.lo[2] as f64 + leaf.hi[2] as f64) / 2.0,
                ],
                scale: units_per_model_unit,
            },
            FrameMode::Sensor => Normalization::IDENTITY,
        };
        Ok(PatchInput {
            owned,
            members,
            raw,
            norm,
            lo,
            hi,
        })
    }
}

/// Owned points sampled by [`reach`].
const REACH_SAMPLES: usize = 64;

/// The distance within which a typical point of `pts` has `k` other points of `pts`: the
/// 90th percentile, over [`REACH_SAMPLES`] points spread through `pts`, of the distance to
/// their `k`-th nearest (cloud units). `None` when `pts` has no more than `k` points or the
/// distance is not finite and positive. Brute force: `REACH_SAMPLES × pts.len()` distances.
fn reach(pts: &[Point3], k: usize) -> Option<f32> {
    let n = pts.len();
    if n <= k {
        return None;
    }
    let samples = REACH_SAMPLES.min(n);
    let mut kth: Vec<f32> = (0..samples)
        .into_par_iter()
        .map(|j| {
            let q = pts[j * n / samples];
            let mut d2: Vec<f32> = pts
                .iter()
                .map(|p| {
                    let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                    dx * dx + dy * dy + dz * dz
                })
                .collect();
            // Index 0 is the point itself (distance 0): the k-th other point is at index k.
            *d2.select_nth_unstable_by(k, f32::total_cmp).1
        })
        .collect();
    kth.sort_unstable_by(f32::total_cmp);
    let r = kth[(samples - 1) * 9 / 10].sqrt();
    (r.is_finite() && r > 0.0).then_some(r)
}

/// Points per task of the engine's parallel per-point loops: small frames (a VLP-16's
/// ~27K points) stay on one thread, where splitting cost more CPU than it saved.
const PER_POINT_CHUNK: usize = 32_768;

/// One value per member of a patch (`f` of its index in the cloud), in parallel chunks.
fn gather<T: Send>(members: &[u32], f: impl Fn(u32) -> T + Sync + Send) -> Vec<T> {
    members
        .par_iter()
        .with_min_len(PER_POINT_CHUNK)
        .map(|&i| f(i))
        .collect()
}

/// Distance from `p` to the nearest face of the box `[lo, hi]` (0 outside it).
fn depth_in(p: Point3, lo: Point3, hi: Point3) -> f32 {
    (0..3)
        .map(|a| (p[a] - lo[a]).min(hi[a] - p[a]))
        .fold(f32::INFINITY, f32::min)
        .max(0.0)
}

/// `reach` grown for f32 rounding: the patch frames' rounding (≤ a few ulps of the box's
/// extent), the comparisons' (of `p`'s magnitude) and the reach's own (relative).
fn with_slack(reach: f32, p: Point3, lo: Point3, hi: Point3) -> f32 {
    let ext = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max);
    let mag = p.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    reach * (1.0 + 1e-4) + 1e-5 * ext + 2e-6 * mag
}

/// Whether the ball of radius `reach` around `p` lies inside the box `[lo, hi]`, with room
/// for rounding ([`with_slack`]).
fn ball_inside(p: Point3, reach: f32, lo: Point3, hi: Point3) -> bool {
    reach.is_finite() && depth_in(p, lo, hi) >= with_slack(reach, p, lo, hi)
}

/// A patch's frame and box, and its owned points' reach (cloud units, ∞ where not held),
/// for [`rescore`].
struct Shell<'a> {
    norm: &'a Normalization,
    lo: Point3,
    hi: Point3,
    own_reach: &'a [f32],
}

/// Scores the halo points `halo[again[..]]` of one patch (all members: `members`) in that
/// patch, writing `halo_scores[again[..]]`. Points near the box's faces (the usual case: the
/// patch cuts their neighbourhood off) are scored among the members in a shell along the
/// faces, accepted where their whole reach lies within the shell (else treated as the
/// rest); the rest, few (isolated points whose reach crosses the border), by exhaustive
/// search over all members. Same scores as scoring them among all members.
fn rescore<'m>(
    scored: &dyn ScoredFlagger,
    points: &[Point3],
    members: impl Iterator<Item = &'m u32> + Clone,
    halo: &[u32],
    again: &[usize],
    shell: Shell<'_>,
    halo_scores: &mut [f64],
) {
    let Shell {
        norm,
        lo,
        hi,
        own_reach,
    } = shell;
    let depth = |i: u32| depth_in(points[i as usize], lo, hi);
    let mut typical: Vec<f32> = own_reach
        .iter()
        .copied()
        .filter(|r| r.is_finite())
        .collect();
    let typical = if typical.is_empty() {
        f32::INFINITY
    } else {
        let mid = typical.len() / 2;
        *typical.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    let (near, mut rest): (Vec<usize>, Vec<usize>) = again
        .iter()
        .partition(|&&h| typical.is_finite() && depth(halo[h]) <= 2.0 * typical);
    // Members by position (owned, then halo), without the ones listed first.
    let others = |first: &[usize]| {
        let mut skip = vec![false; halo.len()];
        first.iter().for_each(|&h| skip[h] = true);
        let n_owned = members.clone().count() - halo.len();
        members
            .clone()
            .enumerate()
            .filter(move |&(m, _)| m < n_owned || !skip[m - n_owned])
            .map(|(_, &i)| i)
    };
    if !near.is_empty() {
        let width = 6.0 * typical;
        let order: Vec<u32> = near
            .iter()
            .map(|&h| halo[h])
            .chain(others(&near).filter(|&i| depth(i) <= width))
            .collect();
        let raw: Vec<Point3> = order.iter().map(|&i| points[i as usize]).collect();
        let (s, r) = scored.scores(&norm.applied(&raw), near.len());
        for ((&h, v), r) in near.iter().zip(s).zip(r) {
            let p = points[halo[h] as usize];
            let reach = with_slack((r as f64 * norm.scale) as f32, p, lo, hi);
            if r.is_finite() && depth(halo[h]) + reach <= width {
                halo_scores[h] = v;
            } else {
                rest.push(h);
            }
        }
    }
    if rest.is_empty() {
        return;
    }
    let order: Vec<u32> = rest.iter().map(|&h| halo[h]).chain(others(&rest)).collect();
    let raw: Vec<Point3> = order.iter().map(|&i| points[i as usize]).collect();
    let pts = norm.applied(&raw);
    // Exhaustive search costs rows × points: a grid pays off beyond a few rows.
    let s = if rest.len() <= 64 {
        scored.scores_exhaustive(&pts, rest.len())
    } else {
        scored.scores(&pts, rest.len()).0
    };
    for (&h, v) in rest.iter().zip(s) {
        halo_scores[h] = v;
    }
}

/// Runs a [`ScoredFlagger`]: every leaf's owned points are scored in their own patch (frame
/// and halo as for any method); then each leaf's flags come from the scores of all its patch
/// members, where a halo point's score is the one from its own patch when that patch and this
/// one both hold its whole reach, and is computed again in this patch otherwise (points near
/// the outer border, points of skipped patches). Positions are not touched (`out.points`
/// stays the input).
fn run_scored(
    scored: &dyn ScoredFlagger,
    layout: &Layout<'_>,
    leaves: &[usize],
    min_points: usize,
    cfg: &EngineConfig,
    out: &mut EngineOutput,
) -> Result<()> {
    struct Scored {
        owned: Vec<u32>,
        /// Halo members (input indices), for the second pass.
        halo: Vec<u32>,
        norm: Normalization,
        lo: Point3,
        hi: Point3,
        /// Scores of the owned points, and their reach in cloud units where the own patch
        /// held it (∞ elsewhere); `None`: below `min_points` or cut (no flags).
        scores: Option<(Vec<f64>, Vec<f32>)>,
        cut: bool,
    }
    let points = layout.points;
    let first: Vec<Scored> = leaves
        .par_iter()
        .map(|&li| -> Result<Scored> {
            let PatchInput {
                owned,
                mut members,
                raw,
                norm,
                lo,
                hi,
            } = layout.patch(li)?;
            let n_owned = owned.len();
            let runs = raw.len() >= min_points;
            let cut = runs && !cfg.control.may_start(0);
            let scores = (runs && !cut).then(|| {
                let (s, mut reach) = scored.scores(&norm.applied(&raw), n_owned);
                for (r, &i) in reach.iter_mut().zip(&owned) {
                    let cloud = (*r as f64 * norm.scale) as f32;
                    let held = ball_inside(points[i as usize], cloud, lo, hi);
                    *r = if held { cloud } else { f32::INFINITY };
                }
                (s, reach)
            });
            let halo = members.split_off(n_owned);
            Ok(Scored {
                owned,
                halo,
                norm,
                lo,
                hi,
                scores,
                cut,
            })
        })
        .collect::<Result<_>>()?;
    // Every point's score and reach by input index (NaN / ∞: none).
    let mut score = vec![f64::NAN; points.len()];
    let mut reach = vec![f32::INFINITY; points.len()];
    for t in &first {
        if let Some((s, r)) = &t.scores {
            for (k, &i) in t.owned.iter().enumerate() {
                score[i as usize] = s[k];
                reach[i as usize] = r[k];
            }
        }
    }
    let flags: Vec<(Vec<bool>, usize)> = first
        .par_iter()
        .map(|t| {
            let mut f = vec![false; t.owned.len()];
            let Some((own, _)) = &t.scores else {
                return (f, 0);
            };
            // Halo points whose score this patch must compute itself.
            let again: Vec<usize> = (0..t.halo.len())
                .filter(|&h| {
                    let i = t.halo[h] as usize;
                    !ball_inside(points[i], reach[i], t.lo, t.hi)
                })
                .collect();
            let mut member_scores: Vec<f64> = own.clone();
            member_scores.extend(t.halo.iter().map(|&i| score[i as usize]));
            if !again.is_empty() {
                let halo_scores = &mut member_scores[t.owned.len()..];
                rescore(
                    scored,
                    points,
                    t.owned.iter().chain(&t.halo),
                    &t.halo,
                    &again,
                    {
                        let (_, r) = t.scores.as_ref().expect("scored patch");
                        Shell {
                            norm: &t.norm,
                            lo: t.lo,
                            hi: t.hi,
                            own_reach: r,
                        }
                    },
                    halo_scores,
                );
            }
            scored.flags_from(&member_scores, &mut f);
            (f, again.len())
        })
        .collect();
    let rep = &mut out.report;
    rep.tiles = first.len();
    let mut rescored = 0usize;
    for (t, (f, again)) in first.iter().zip(&flags) {
        for (&i, &v) in t.owned.iter().zip(f) {
            out.flags[i as usize] = v;
        }
        rep.halo_points += t.halo.len();
        rep.cut_tiles += usize::from(t.cut);
        rescored += again;
    }
    tracing::debug!(
        halo = rep.halo_points,
        rescored,
        "scored flagger: halo points scored again in a patch other than their own"
    );
    // No movement step runs in a flag-only method.
    rep.steps_min = 0;
    rep.steps_max = 0;
    Ok(())
}

/// Drives denoisers over clouds.
#[derive(Clone, Copy, Debug, Default)]
pub struct Engine;

/// What a caller knows about each point of a cloud besides its position (each `None`, or one
/// entry per point, in the cloud's frame and units).
#[derive(Clone, Copy, Debug, Default)]
pub struct PerPoint<'a> {
    /// Range-image cells ([`Patch::grid`]).
    pub grid: Option<&'a [GridPos]>,
    /// Beam origins ([`Patch::origins`]; NaN = unknown).
    pub origins: Option<&'a [Point3]>,
    /// Calibration groups ([`Patch::lasers`]), taken only with the origins.
    pub lasers: Option<&'a [u32]>,
}

struct TileResult {
    owned: Vec<u32>,
    positions: Vec<Point3>,
    flags: Vec<bool>,
    halo: usize,
    report: PatchReport,
}

impl Engine {
    /// Runs `denoiser` over `points` (any frame and unit) with `cfg`.
    pub fn run(
        denoiser: &dyn Denoiser,
        points: &[Point3],
        cfg: &EngineConfig,
    ) -> Result<EngineOutput> {
        Self::run_grid(denoiser, points, None, cfg)
    }

    /// [`Engine::run`] with each point's range-image cell (`grid`, one per point), which
    /// patches carry to methods that use scan structure. A `grid` of the wrong length is
    /// ignored.
    pub fn run_grid(
        denoiser: &dyn Denoiser,
        points: &[Point3],
        grid: Option<&[GridPos]>,
        cfg: &EngineConfig,
    ) -> Result<EngineOutput> {
        Self::run_with(
            denoiser,
            points,
            PerPoint {
                grid,
                ..PerPoint::default()
            },
            cfg,
        )
    }

    /// [`Engine::run`] with what the caller knows about each point ([`PerPoint`]: range-image
    /// cells, beam origins), which patches carry to the methods that use it. An entry of the
    /// wrong length is ignored.
    pub fn run_with(
        denoiser: &dyn Denoiser,
        points: &[Point3],
        per_point: PerPoint<'_>,
        cfg: &EngineConfig,
    ) -> Result<EngineOutput> {
        let grid = per_point.grid.filter(|g| g.len() == points.len());
        let origins = per_point
            .origins
            .filter(|o| o.len() == points.len() && denoiser.uses_origins());
        let lasers = per_point
            .lasers
            .filter(|l| l.len() == points.len() && origins.is_some());
        let frame_mode = denoiser.frame_mode().unwrap_or(cfg.frame);
        let started = Instant::now();
        let span = tracing::info_span!("engine", method = denoiser.name(), points = points.len());
        let _enter = span.enter();
        let spec = denoiser.tile_spec();
        let max_owned = cfg.max_owned.unwrap_or(spec.max_owned).max(1);
        let halo = cfg.halo.unwrap_or(spec.halo).max(0.0);

        // The per-point loops of a frame run in parallel (a one-tile method's frame spends
        // them on one core otherwise); each gives the values of the sequential loop.
        let mut order: Vec<u32> = (0..points.len() as u32)
            .into_par_iter()
            .with_min_len(PER_POINT_CHUNK)
            .filter(|&i| points[i as usize].iter().all(|c| c.is_finite()))
            .collect();
        let skipped = points.len() - order.len();
        // `points` is set below: the input's copy, or a frame-wide tile's result moved in.
        let mut out = EngineOutput {
            points: Vec::new(),
            flags: vec![false; points.len()],
            report: RunReport {
                skipped_nonfinite: skipped,
                points: order.len(),
                ..RunReport::default()
            },
        };
        if order.is_empty() {
            out.points = points.to_vec();
            out.report.elapsed = started.elapsed();
            return Ok(out);
        }
        let cloud_norm = match frame_mode {
            FrameMode::CloudUnitSphere => {
                let finite: Vec<Point3> = order.iter().map(|&i| points[i as usize]).collect();
                Some(Normalization::unit_sphere(&finite)?)
            }
            _ => None,
        };

        let nodes = {
            let _s = tracing::debug_span!("tiling").entered();
            build_splits(
                points,
                &mut order,
                Cuts {
                    max_owned,
                    layer_aware: spec.halo_neighbours > 0,
                },
            )
        };
        let leaves: Vec<usize> = (0..nodes.len())
            .filter(|&i| nodes[i].children.is_none())
            .collect();
        tracing::debug!(tiles = leaves.len(), max_owned, halo, "tiled");

        let sorted: Vec<Point3> = order.par_iter().map(|&i| points[i as usize]).collect();
        // Scored flaggers reuse scores across patches on the premise that every point inside
        // a patch's grown box is a member: no reach cap for them.
        let leaf_reach: Vec<f32> = if spec.halo_neighbours > 0 && denoiser.scored().is_none() {
            let _s = tracing::debug_span!("halo_reach").entered();
            (0..nodes.len())
                .into_par_iter()
                .map(|i| {
                    let n = &nodes[i];
                    match n.children {
                        Some(_) => f32::INFINITY,
                        None => reach(&sorted[n.start..n.end], spec.halo_neighbours)
                            .unwrap_or(f32::INFINITY),
                    }
                })
                .collect()
        } else {
            Vec::new()
        };
        let layout = Layout {
            nodes: &nodes,
            order: &order,
            points,
            sorted: &sorted,
            halo,
            leaf_reach,
            frame_mode,
            cloud_norm,
        };
        if let Some(scored) = denoiser.scored() {
            out.points = points.to_vec();
            run_scored(scored, &layout, &leaves, spec.min_points, cfg, &mut out)?;
            out.report.elapsed = started.elapsed();
            return Ok(out);
        }
        let mut results: Vec<TileResult> = leaves
            .par_iter()
            .map(|&li| -> Result<TileResult> {
                let PatchInput {
                    owned,
                    members,
                    raw,
                    norm,
                    ..
                } = layout.patch(li)?;
                let patch_grid: Option<Vec<GridPos>> =
                    grid.map(|g| gather(&members, |i| g[i as usize]));
                // Origins go through the patch's frame like the points (NaN stays NaN).
                let patch_origins: Option<Vec<Point3>> =
                    origins.map(|o| gather(&members, |i| norm.forward(o[i as usize])));
                let patch_lasers: Option<Vec<u32>> =
                    lasers.map(|l| gather(&members, |i| l[i as usize]));
                let mut patch_pts: Vec<Point3> = raw
                    .par_iter()
                    .with_min_len(PER_POINT_CHUNK)
                    .map(|&p| norm.forward(p))
                    .collect();
                let mut flags = vec![false; patch_pts.len()];
                let n_owned = owned.len();
                let handed: Vec<Point3> = patch_pts[..n_owned].to_vec();
                let report = if patch_pts.len() >= spec.min_points {
                    let mut patch = Patch {
                        points: &mut patch_pts,
                        n_owned,
                        units_per_model_unit: norm.scale,
                        flags: &mut flags,
                        grid: patch_grid.as_deref(),
                        origins: patch_origins.as_deref(),
                        lasers: patch_lasers.as_deref(),
                    };
                    denoiser.denoise_patch(&mut patch, &cfg.control)?
                } else {
                    PatchReport::default()
                };
                patch_pts.truncate(n_owned);
                flags.truncate(n_owned);
                // A point the method left where it was handed over gets its input back bit
                // for bit (no f32 round trip through the patch frame), so sinks can tell
                // unmoved points from moved ones exactly.
                let ran = report.steps_done > 0;
                patch_pts
                    .par_iter_mut()
                    .zip(handed.par_iter().zip(&raw))
                    .with_min_len(PER_POINT_CHUNK)
                    .for_each(|(p, (h, r))| {
                        let moved = ran && (0..3).any(|a| p[a].to_bits() != h[a].to_bits());
                        *p = if moved { norm.inverse(*p) } else { *r };
                    });
                Ok(TileResult {
                    halo: members.len() - n_owned,
                    owned,
                    positions: patch_pts,
                    flags,
                    report,
                })
            })
            .collect::<Result<_>>()?;

        // One tile owning every point in input order (a frame-wide method on a finite
        // frame): its positions and flags are the output as they are.
        let frame_wide = results.len() == 1
            && results[0].owned.len() == points.len()
            && results[0]
                .owned
                .par_iter()
                .enumerate()
                .with_min_len(PER_POINT_CHUNK)
                .all(|(k, &i)| i as usize == k);
        if !frame_wide {
            out.points = points.to_vec();
        }
        let rep = &mut out.report;
        rep.tiles = results.len();
        rep.steps_min = u32::MAX;
        for t in &mut results {
            if frame_wide {
                out.points = std::mem::take(&mut t.positions);
                out.flags = std::mem::take(&mut t.flags);
            } else {
                for (k, &i) in t.owned.iter().enumerate() {
                    out.points[i as usize] = t.positions[k];
                    out.flags[i as usize] = t.flags[k];
                }
            }
            rep.halo_points += t.halo;
            rep.cut_tiles += usize::from(t.report.was_cut());
            rep.steps_min = rep.steps_min.min(t.report.steps_done);
            rep.steps_max = rep.steps_max.max(t.report.steps_done);
        }
        rep.elapsed = started.elapsed();
        tracing::debug!(
            elapsed_ms = rep.elapsed.as_secs_f64() * 1e3,
            tiles = rep.tiles,
            cut = rep.cut_tiles,
            "engine done"
        );
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TileSpec;
    use gpcd_core::util::Rng;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn flagged_points_become_nan_or_stay_and_nothing_else_changes() {
        let points: Vec<Point3> = (0..6).map(|i| [i as f32, 1.0, -2.0]).collect();
        let flags = [false, true, false, false, true, false];
        for policy in FlaggedPoints::ALL {
            assert_eq!(policy.name().parse::<FlaggedPoints>().unwrap(), policy);
            let mut p = points.clone();
            assert_eq!(policy.apply(&mut p, &flags), 2);
            assert_eq!(p.len(), points.len());
            for (i, (a, b)) in p.iter().zip(&points).enumerate() {
                if flags[i] && policy == FlaggedPoints::Nan {
                    assert!(a.iter().all(|c| c.is_nan()), "point {i}: {a:?}");
                } else {
                    assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "point {i}");
                }
            }
        }
        // A shorter flag list leaves the rest alone; unknown names are refused.
        let mut p = points.clone();
        assert_eq!(FlaggedPoints::Nan.apply(&mut p, &[true]), 1);
        assert!(p[0][0].is_nan() && p[1..] == points[1..]);
        assert!("drop".parse::<FlaggedPoints>().is_err());
        assert_eq!(FlaggedPoints::default(), FlaggedPoints::Nan);
    }

    /// The split tree as first written: one stack, each node split on the calling thread.
    fn sequential_splits(points: &[Point3], order: &mut [u32], cuts: Cuts) -> Vec<SplitNode> {
        let (lo, hi) = bounds(points, order);
        let mut nodes = vec![SplitNode {
            lo,
            hi,
            start: 0,
            end: order.len(),
            children: None,
        }];
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let (start, end, lo, hi) = {
                let n = &nodes[ni];
                (n.start, n.end, n.lo, n.hi)
            };
            if end - start <= cuts.max_owned {
                continue;
            }
            let axis = cut_axis(points, &order[start..end], (lo, hi), cuts.layer_aware);
            let mid = (end - start) / 2;
            order[start..end].select_nth_unstable_by(mid, |&a, &b| {
                points[a as usize][axis].total_cmp(&points[b as usize][axis])
            });
            let mut child = |s: usize, e: usize| {
                let (lo, hi) = bounds(points, &order[s..e]);
                nodes.push(SplitNode {
                    lo,
                    hi,
                    start: s,
                    end: e,
                    children: None,
                });
                nodes.len() - 1
            };
            let l = child(start, start + mid);
            let r = child(start + mid, end);
            nodes[ni].children = Some((l, r));
            stack.push(l);
            stack.push(r);
        }
        nodes
    }

    #[test]
    fn parallel_split_tree_and_halo_scan_equal_the_sequential_ones() {
        let mut r = Rng::new(31);
        // A long street-like strip (big enough for the parallel split) with coarse
        // coordinates, so many points share a coordinate (median ties).
        let pts: Vec<Point3> = (0..150_000)
            .map(|_| {
                [
                    (r.range(0.0, 400.0) * 8.0).round() as f32 / 8.0,
                    r.range(0.0, 12.0) as f32,
                    (r.range(0.0, 3.0) * 4.0).round() as f32 / 4.0,
                ]
            })
            .collect();
        for (max_owned, layer_aware) in [
            (1000, false),
            (4096, false),
            (70_000, false),
            (200_000, false),
            (1000, true),
            (70_000, true),
        ] {
            let finite: Vec<u32> = (0..pts.len() as u32).collect();
            let (mut a, mut b) = (finite.clone(), finite);
            let cuts = Cuts {
                max_owned,
                layer_aware,
            };
            let fast = build_splits(&pts, &mut a, cuts);
            let slow = sequential_splits(&pts, &mut b, cuts);
            assert_eq!(a, b, "max_owned {max_owned}: order");
            assert_eq!(fast.len(), slow.len(), "max_owned {max_owned}: nodes");
            for (x, y) in fast.iter().zip(&slow) {
                assert_eq!(
                    (x.lo, x.hi, x.start, x.end, x.children),
                    (y.lo, y.hi, y.start, y.end, y.children),
                    "max_owned {max_owned}"
                );
            }
            // Halo members: those of a scan over the input positions, in the same order.
            let sorted: Vec<Point3> = a.iter().map(|&i| pts[i as usize]).collect();
            let leaves: Vec<usize> = (0..fast.len())
                .filter(|&i| fast[i].children.is_none())
                .collect();
            for &li in leaves.iter().step_by(7) {
                let leaf = &fast[li];
                let m = 0.1 * (0..3).map(|x| leaf.hi[x] - leaf.lo[x]).fold(0.0, f32::max);
                let lo = leaf.lo.map(|v| v - m);
                let hi = leaf.hi.map(|v| v + m);
                let (mut ids, mut got) = (Vec::new(), Vec::new());
                collect_halo(&fast, &a, &sorted, li, (lo, hi), None, &mut ids, &mut got);
                let mut want = Vec::new();
                let mut stack = vec![0usize];
                while let Some(ni) = stack.pop() {
                    match fast[ni].children {
                        Some((l, r)) => stack.extend([l, r]),
                        None if ni != li => {
                            want.extend(a[fast[ni].start..fast[ni].end].iter().copied().filter(
                                |&i| {
                                    let p = pts[i as usize];
                                    (0..3).all(|x| p[x] >= lo[x] && p[x] <= hi[x])
                                },
                            ))
                        }
                        None => {}
                    }
                }
                assert_eq!(ids, want, "max_owned {max_owned}, leaf {li}");
                let want_pts: Vec<Point3> = want.iter().map(|&i| pts[i as usize]).collect();
                assert_eq!(got, want_pts, "max_owned {max_owned}, leaf {li}");
            }
        }
    }

    /// The mean of `points[idx[..]]` (summed in f64, in `idx` order).
    fn mean_of(points: &[Point3], idx: &[u32]) -> Point3 {
        let mut m = [0.0f64; 3];
        for &j in idx {
            for a in 0..3 {
                m[a] += points[j as usize][a] as f64 / idx.len() as f64;
            }
        }
        m.map(|v| v as f32)
    }

    /// Replaces every owned point by the mean of its 16 nearest patch members (itself
    /// included) and counts the patch members handed over.
    struct MeanOf16 {
        halo_neighbours: usize,
        members: AtomicUsize,
    }
    impl Denoiser for MeanOf16 {
        fn name(&self) -> &str {
            "mean-of-16"
        }
        fn tile_spec(&self) -> TileSpec {
            TileSpec {
                max_owned: 4000,
                halo: 0.3,
                halo_neighbours: self.halo_neighbours,
                min_points: 16,
            }
        }
        fn denoise_patch(&self, p: &mut Patch<'_>, _c: &StepControl) -> Result<PatchReport> {
            self.members.fetch_add(p.points.len(), Ordering::Relaxed);
            let nb = gpcd_core::geometry::knn::knn_self_rows(p.points, p.n_owned, 16, true);
            let means: Vec<Point3> = (0..p.n_owned)
                .map(|i| mean_of(p.points, &nb.idx[i * 16..(i + 1) * 16]))
                .collect();
            p.points[..p.n_owned].copy_from_slice(&means);
            Ok(PatchReport {
                steps_done: 1,
                steps_planned: 1,
            })
        }
    }

    /// A street: a dense noisy road (z ≈ 0, most points), a sparser façade along y = 10 and a
    /// few returns in the air above, in metres.
    fn street(seed: u64) -> Vec<Point3> {
        let mut r = Rng::new(seed);
        let mut pts = Vec::new();
        for _ in 0..24_000 {
            pts.push([
                r.range(0.0, 20.0) as f32,
                r.range(0.0, 10.0) as f32,
                (0.01 * r.normal()) as f32,
            ]);
        }
        for _ in 0..6_000 {
            pts.push([
                r.range(0.0, 20.0) as f32,
                (10.0 + 0.01 * r.normal()) as f32,
                r.range(0.0, 8.0) as f32,
            ]);
        }
        for _ in 0..30 {
            pts.push([
                r.range(0.0, 20.0) as f32,
                r.range(0.0, 10.0) as f32,
                r.range(8.0, 14.0) as f32,
            ]);
        }
        pts
    }

    #[test]
    fn tiles_do_not_slice_a_dense_layer_and_the_reach_cap_keeps_every_neighbourhood() {
        let pts = street(41);
        // The tiling: no tile boundary runs inside the road's noise (the z median of the
        // tallest axis lies there; without the layer test every road tile is sliced).
        let mut order: Vec<u32> = (0..pts.len() as u32).collect();
        let nodes = build_splits(
            &pts,
            &mut order,
            Cuts {
                max_owned: 4000,
                layer_aware: true,
            },
        );
        let sliced = nodes
            .iter()
            .filter(|n| n.children.is_none())
            .filter(|n| (n.lo[2] > -0.03 && n.lo[2] < 0.03) || (n.hi[2] > -0.03 && n.hi[2] < 0.03))
            .count();
        assert_eq!(sliced, 0, "tiles with a z boundary inside the road layer");
        // Every surface point's 16 nearest of the whole cloud are in its patch, with and
        // without the cap, and the cap hands over fewer points (the returns in the air have
        // their neighbours metres away, beyond any halo).
        let cfg = EngineConfig {
            frame: FrameMode::Sensor,
            ..EngineConfig::default()
        };
        let nb = gpcd_core::geometry::knn::knn_self(&pts, 16, true);
        let want: Vec<Point3> = (0..pts.len())
            .map(|i| mean_of(&pts, &nb.idx[i * 16..(i + 1) * 16]))
            .collect();
        let mut members = Vec::new();
        for halo_neighbours in [0, 64] {
            let d = MeanOf16 {
                halo_neighbours,
                members: AtomicUsize::new(0),
            };
            let out = Engine::run(&d, &pts, &cfg).unwrap();
            let off = (0..30_000)
                .filter(|&i| (0..3).any(|a| (out.points[i][a] - want[i][a]).abs() > 1e-5))
                .count();
            assert_eq!(
                off, 0,
                "halo_neighbours {halo_neighbours}: points off the reference"
            );
            members.push(d.members.load(Ordering::Relaxed));
        }
        assert!(
            members[1] * 2 < members[0],
            "members handed over: {members:?} (the cap should cut the halo)"
        );
        assert!(members[1] < pts.len() * 3 / 2, "members {members:?}");
    }

    /// Shifts owned points by +1 in x (model frame) and counts owned points seen.
    struct Shift {
        seen: AtomicUsize,
    }
    impl Denoiser for Shift {
        fn name(&self) -> &str {
            "shift"
        }
        fn tile_spec(&self) -> TileSpec {
            TileSpec {
                max_owned: 100,
                halo: 0.2,
                halo_neighbours: 0,
                min_points: 1,
            }
        }
        fn denoise_patch(&self, p: &mut Patch<'_>, _c: &StepControl) -> Result<PatchReport> {
            self.seen.fetch_add(p.n_owned, Ordering::Relaxed);
            for q in p.points.iter_mut() {
                q[0] += 1.0;
            }
            Ok(PatchReport {
                steps_done: 1,
                steps_planned: 1,
            })
        }
    }

    #[test]
    fn every_point_owned_once_order_kept_nonfinite_passed_through() {
        let mut r = Rng::new(3);
        let mut pts: Vec<Point3> = (0..2345)
            .map(|_| {
                [
                    r.range(0.0, 10.0) as f32,
                    r.range(0.0, 5.0) as f32,
                    r.range(0.0, 1.0) as f32,
                ]
            })
            .collect();
        pts[17] = [f32::NAN, 0.0, 0.0];
        let d = Shift {
            seen: AtomicUsize::new(0),
        };
        let cfg = EngineConfig {
            frame: FrameMode::Metric {
                units_per_model_unit: 2.0,
            },
            ..EngineConfig::default()
        };
        let out = Engine::run(&d, &pts, &cfg).unwrap();
        assert_eq!(d.seen.load(Ordering::Relaxed), 2344);
        assert_eq!(out.report.skipped_nonfinite, 1);
        assert!(out.report.tiles >= 24);
        assert!(out.report.halo_points > 0);
        for (i, (a, b)) in pts.iter().zip(&out.points).enumerate() {
            if i == 17 {
                assert!(b[0].is_nan());
                continue;
            }
            // +1 model unit = +2 cloud units in x, nothing else changes.
            assert!((b[0] - a[0] - 2.0).abs() < 1e-4, "point {i}");
            assert!(
                (a[1] - b[1]).abs() < 1e-5 && (a[2] - b[2]).abs() < 1e-5,
                "point {i}"
            );
        }
    }

    /// Moves the owned points with a positive model-frame x by +0.01 in z, leaves the rest.
    struct MoveSome;
    impl Denoiser for MoveSome {
        fn name(&self) -> &str {
            "move-some"
        }
        fn tile_spec(&self) -> TileSpec {
            TileSpec {
                max_owned: 300,
                halo: 0.1,
                halo_neighbours: 0,
                min_points: 1,
            }
        }
        fn denoise_patch(&self, p: &mut Patch<'_>, _c: &StepControl) -> Result<PatchReport> {
            for q in p.points[..p.n_owned].iter_mut().filter(|q| q[0] > 0.0) {
                q[2] += 0.01;
            }
            Ok(PatchReport {
                steps_done: 1,
                steps_planned: 1,
            })
        }
    }

    #[test]
    fn points_a_method_does_not_move_come_back_bit_for_bit_in_every_frame() {
        let mut r = Rng::new(5);
        let pts: Vec<Point3> = (0..2000)
            .map(|_| {
                [
                    r.range(-37.3, 41.9) as f32,
                    r.range(3.1, 17.7) as f32,
                    r.range(-0.3, 0.7) as f32,
                ]
            })
            .collect();
        for frame in [
            FrameMode::CloudUnitSphere,
            FrameMode::TileUnitSphere,
            FrameMode::Metric {
                units_per_model_unit: 0.37,
            },
        ] {
            let cfg = EngineConfig {
                frame,
                ..EngineConfig::default()
            };
            let out = Engine::run(&MoveSome, &pts, &cfg).unwrap();
            let (mut kept, mut moved) = (0, 0);
            for (a, b) in pts.iter().zip(&out.points) {
                if a.map(f32::to_bits) == b.map(f32::to_bits) {
                    kept += 1;
                } else {
                    moved += 1;
                    assert!(
                        (a[0] - b[0]).abs() < 1e-4 && (b[2] - a[2]) > 1e-3,
                        "{frame:?}"
                    );
                }
            }
            // Roughly half on either side of each tile's centre; none in between.
            assert!(
                kept > 600 && moved > 600,
                "{frame:?}: kept {kept}, moved {moved}"
            );
            assert_eq!(kept + moved, pts.len());
        }
    }

    /// One tile per frame: moves owned point `k` of the patch by `k`-dependent z and flags
    /// every 7th (in the patch's order, which is the input order of the finite points).
    struct FrameWide;
    impl Denoiser for FrameWide {
        fn name(&self) -> &str {
            "frame-wide"
        }
        fn tile_spec(&self) -> TileSpec {
            TileSpec {
                max_owned: usize::MAX / 2,
                halo: 0.0,
                halo_neighbours: 0,
                min_points: 1,
            }
        }
        fn denoise_patch(&self, p: &mut Patch<'_>, _c: &StepControl) -> Result<PatchReport> {
            for (k, q) in p.points[..p.n_owned].iter_mut().enumerate() {
                if k % 3 != 0 {
                    q[2] += 0.001 * (k % 11) as f32 + 0.5;
                }
                p.flags[k] = k % 7 == 0;
            }
            Ok(PatchReport {
                steps_done: 1,
                steps_planned: 1,
            })
        }
    }

    #[test]
    fn a_frame_wide_tile_gets_each_point_back_in_place_with_and_without_nonfinite_points() {
        let mut r = Rng::new(9);
        let pts: Vec<Point3> = (0..3 * PER_POINT_CHUNK + 123)
            .map(|_| {
                [
                    r.range(-30.0, 30.0) as f32,
                    r.range(-30.0, 30.0) as f32,
                    r.range(-2.0, 3.0) as f32,
                ]
            })
            .collect();
        for holes in [false, true] {
            let mut input = pts.clone();
            if holes {
                for k in (5..input.len()).step_by(977) {
                    input[k] = [f32::NAN, 1.0, 1.0];
                }
            }
            for frame in [
                FrameMode::Sensor,
                FrameMode::Metric {
                    units_per_model_unit: 1.0,
                },
            ] {
                let cfg = EngineConfig {
                    frame,
                    ..EngineConfig::default()
                };
                let out = Engine::run(&FrameWide, &input, &cfg).unwrap();
                assert_eq!(out.report.tiles, 1);
                let mut k = 0;
                for (i, (a, b)) in input.iter().zip(&out.points).enumerate() {
                    if !a[0].is_finite() {
                        assert!(b[0].is_nan() && !out.flags[i], "point {i}");
                        continue;
                    }
                    let want_z = if k % 3 != 0 {
                        a[2] + (0.001 * (k % 11) as f32 + 0.5)
                    } else {
                        a[2]
                    };
                    // The metric frame's round trip may round moved points' x and y.
                    let exact = frame == FrameMode::Sensor || k % 3 == 0;
                    for c in 0..2 {
                        let ok = if exact {
                            b[c].to_bits() == a[c].to_bits()
                        } else {
                            (b[c] - a[c]).abs() < 1e-5
                        };
                        assert!(ok, "point {i} axis {c}, holes {holes}: {b:?} vs {a:?}");
                    }
                    assert!(
                        (b[2] - want_z).abs() < 1e-5,
                        "point {i}: {} vs {want_z}",
                        b[2]
                    );
                    if k % 3 == 0 {
                        assert_eq!(b[2].to_bits(), a[2].to_bits(), "point {i} unmoved");
                    }
                    assert_eq!(out.flags[i], k % 7 == 0, "point {i}, holes {holes}");
                    k += 1;
                }
                assert!(k > 3 * PER_POINT_CHUNK);
            }
        }
    }

    #[test]
    fn deadline_in_the_past_cuts_iterative_methods() {
        use crate::laplacian::Laplacian;
        let mut r = Rng::new(4);
        let pts: Vec<Point3> = (0..3000)
            .map(|_| {
                [
                    r.uniform() as f32,
                    r.uniform() as f32,
                    0.01 * r.normal() as f32,
                ]
            })
            .collect();
        let cfg = EngineConfig {
            control: StepControl {
                deadline: Some(Instant::now()),
                max_steps: None,
            },
            ..EngineConfig::default()
        };
        let out = Engine::run(&Laplacian::default(), &pts, &cfg).unwrap();
        assert_eq!(out.report.cut_tiles, out.report.tiles);
        assert!(
            out.points == pts,
            "a cut-before-start run must return the input unchanged"
        );
        // Without a deadline the same method moves points and reduces the noise (z spread).
        let out = Engine::run(&Laplacian::default(), &pts, &EngineConfig::default()).unwrap();
        assert_eq!(out.report.cut_tiles, 0);
        let spread = |p: &[Point3]| p.iter().map(|q| (q[2] * q[2]) as f64).sum::<f64>();
        assert!(spread(&out.points) < 0.5 * spread(&pts));
    }

    #[test]
    fn scored_flaggers_match_a_whole_cloud_reference_and_leave_points_alone() {
        use crate::classical::StatisticalOutliers;
        use crate::classical::outlier::tests::{brute_mean_d, reference_flags};
        // A noisy plane with every 53rd point lifted off it.
        let mut r = Rng::new(8);
        let pts: Vec<Point3> = (0..1800)
            .map(|i| {
                let lift = if i % 53 == 7 { 0.2 } else { 0.0 };
                [
                    r.uniform() as f32,
                    r.uniform() as f32,
                    (0.003 * r.normal() + lift) as f32,
                ]
            })
            .collect();
        let (k, alpha) = (8, 3.0);
        // Halos wide enough that every patch holds the whole cloud: each point's score is
        // its mean distance to its k nearest points of the cloud, and every patch's
        // statistics are over all points, whatever the number of leaves.
        let mean_d: Vec<f64> = (0..pts.len()).map(|i| brute_mean_d(&pts, i, k)).collect();
        let want = reference_flags(&mean_d, alpha);
        assert!(want.iter().filter(|&&f| f).count() >= 20);
        let method = StatisticalOutliers { k, alpha };
        assert!(method.scored().is_some());
        let cfg = EngineConfig {
            frame: FrameMode::Sensor,
            max_owned: Some(250),
            halo: Some(2.0),
            ..EngineConfig::default()
        };
        let out = Engine::run(&method, &pts, &cfg).unwrap();
        assert!(out.report.tiles >= 8);
        assert_eq!(
            out.report.halo_points,
            out.report.tiles * pts.len() - pts.len()
        );
        assert_eq!(out.flags, want);
        assert!(out.points == pts, "flag-only: points come back bit for bit");
        // A deadline in the past cuts every patch and flags nothing.
        let cut = EngineConfig {
            control: StepControl {
                deadline: Some(Instant::now()),
                max_steps: None,
            },
            ..cfg
        };
        let out = Engine::run(&method, &pts, &cut).unwrap();
        assert_eq!(out.report.cut_tiles, out.report.tiles);
        assert!(out.flags.iter().all(|&f| !f));
    }

    /// `inner` with its scored form hidden: the engine runs `denoise_patch` on every patch,
    /// scoring every member of every patch (the straightforward reference).
    struct PerPatch<'a>(&'a dyn Denoiser);
    impl Denoiser for PerPatch<'_> {
        fn name(&self) -> &str {
            "per-patch"
        }
        fn tile_spec(&self) -> TileSpec {
            self.0.tile_spec()
        }
        fn denoise_patch(&self, p: &mut Patch<'_>, c: &StepControl) -> Result<PatchReport> {
            self.0.denoise_patch(p, c)
        }
    }

    #[test]
    fn scored_flaggers_give_the_per_patch_flags() {
        use crate::classical::StatisticalOutliers;
        // A noisy ground plane and a wall with isolated points above them, many patches.
        let mut r = Rng::new(21);
        let mut pts: Vec<Point3> = Vec::new();
        for i in 0..6000 {
            let (u, v) = (r.range(0.0, 20.0) as f32, r.range(0.0, 6.0) as f32);
            let e = 0.01 * r.normal() as f32;
            pts.push(if i % 3 == 0 {
                [u, 6.0 + e, v]
            } else {
                [u, v, e]
            });
        }
        for _ in 0..60 {
            let z = r.range(0.5, 5.0) as f32;
            pts.push([r.range(0.0, 20.0) as f32, r.range(0.0, 6.0) as f32, z]);
        }
        for (k, alpha, max_owned, halo) in
            [(8, 4.0, 700, 0.1), (8, 2.0, 400, 0.05), (5, 3.0, 1000, 0.2)]
        {
            let method = StatisticalOutliers { k, alpha };
            for frame in [
                FrameMode::Metric {
                    units_per_model_unit: 1.0,
                },
                FrameMode::CloudUnitSphere,
            ] {
                let cfg = EngineConfig {
                    frame,
                    max_owned: Some(max_owned),
                    halo: Some(halo),
                    ..EngineConfig::default()
                };
                let fast = Engine::run(&method, &pts, &cfg).unwrap();
                let slow = Engine::run(&PerPatch(&method), &pts, &cfg).unwrap();
                let what =
                    format!("k {k}, alpha {alpha}, {max_owned} owned, halo {halo}, {frame:?}");
                assert!(fast.report.tiles >= 6, "{what}");
                assert_eq!(fast.report.tiles, slow.report.tiles, "{what}");
                assert_eq!(fast.report.halo_points, slow.report.halo_points, "{what}");
                assert!(slow.flags.iter().filter(|&&f| f).count() >= 20, "{what}");
                assert_eq!(fast.flags, slow.flags, "{what}");
                assert!(fast.points == pts, "{what}: flag-only");
            }
        }
    }
}
