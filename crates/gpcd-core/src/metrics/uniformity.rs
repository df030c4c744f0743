//! GPCD++'s modified PU-GAN uniformity metric (shared/spec/metrics.md, "Uniformity").
//!
//! Seeds: ⌊seed_fraction · N_gt⌋ GT points by farthest point sampling from index 0. For each
//! ball fraction p the ball of radius √p around every seed (strict membership ‖x − seed‖ < √p,
//! no cap) gives n̂ GT and n predicted points; imbalance = (n − n̂)²/n̂, d̂ = mean NN distance
//! among the ball's GT points, clutter = mean over the ball's predicted points of
//! (d − d̂)²/d̂ with d the NN distance among the ball's predicted points. U(p) is the mean of
//! imbalance × clutter over kept balls and Uni = Σ_p U(p).

use crate::error::{Error, Result};
use crate::geometry::knn::knn_self;
use crate::geometry::{KnnIndex, Point3, farthest_point_sampling};
use crate::metrics::check_cloud;
use rayon::prelude::*;

/// Balls larger than this use a k-d tree for their nearest neighbours instead of all pairs.
const BRUTE_FORCE_MAX: usize = 2048;

/// Switches of the uniformity metric (defaults are the spec's).
#[derive(Clone, Debug, PartialEq)]
pub struct UniformityConfig {
    /// Fraction of GT points used as FPS ball seeds (0.05). At least one seed is used.
    pub seed_fraction: f64,
    /// Ball area fractions p; radius r = √p (0.004, 0.006, 0.008, 0.010), in the
    /// normalised (unit-sphere) frame.
    pub ps: Vec<f64>,
    /// Balls with fewer predicted points than this are skipped (5; at least 2, so that
    /// nearest-neighbour distances exist).
    pub min_pred_points: usize,
}

impl Default for UniformityConfig {
    fn default() -> Self {
        UniformityConfig {
            seed_fraction: 0.05,
            ps: vec![0.004, 0.006, 0.008, 0.010],
            min_pred_points: 5,
        }
    }
}

impl UniformityConfig {
    /// Fails with a one-line error for a value outside its valid range.
    pub fn validate(&self) -> Result<()> {
        if !(self.seed_fraction > 0.0 && self.seed_fraction <= 1.0) {
            return Err(Error::invalid(
                "uniformity seed fraction",
                format!("{} (must be in (0, 1])", self.seed_fraction),
            ));
        }
        if self.ps.is_empty() {
            return Err(Error::invalid("uniformity ball fractions", "none given"));
        }
        if let Some(p) = self.ps.iter().find(|p| !(p.is_finite() && **p > 0.0)) {
            return Err(Error::invalid(
                "uniformity ball fraction",
                format!("{p} (must be finite and > 0)"),
            ));
        }
        if self.min_pred_points < 2 {
            return Err(Error::invalid(
                "uniformity min_pred_points",
                format!("{} (must be ≥ 2)", self.min_pred_points),
            ));
        }
        Ok(())
    }

    /// Number of FPS seeds for a GT cloud of `n_gt` points: ⌊seed_fraction · n_gt⌋, at least 1.
    pub fn seeds_for(&self, n_gt: usize) -> usize {
        ((self.seed_fraction * n_gt as f64).floor() as usize).clamp(1, n_gt.max(1))
    }
}

/// Result of the uniformity metric.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct UniformityReport {
    /// Σ_p U(p) — the reported "Uni" (raw; papers print ×10³). NaN when some p kept no ball.
    pub uni: f64,
    /// U(p) per ball fraction, in `UniformityConfig::ps` order (NaN when no ball was kept).
    pub per_p: Vec<f64>,
    /// Balls evaluated in total (seeds × ps).
    pub balls: usize,
    /// Balls skipped for having too few predicted points (holes hide there).
    pub skipped: usize,
    /// Balls skipped because their GT points define no spacing (fewer than 2 GT points, or
    /// all coincident). Only very sparse GT clouds have these.
    pub degenerate: usize,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Ball {
    Kept(f64),
    Skipped,
    Degenerate,
}

/// Per-thread buffers (reused across seeds: no allocation per ball).
#[derive(Default)]
struct Scratch {
    gt: Vec<Point3>,
    pred: Vec<Point3>,
    nn: NestedNn,
    /// Per ball fraction: d̂ (GT spacing) and the sum of (d − d̂)²/d̂ over predicted points.
    d_hat: Vec<f64>,
    clutter: Vec<f64>,
}

#[inline(always)]
fn fmin(a: f32, b: f32) -> f32 {
    if b < a { b } else { a }
}

/// Nearest-neighbour distances within nested prefixes of one point list.
///
/// The points of a ball come sorted by distance from the seed, so every smaller ball is a
/// prefix of the largest. One pass over the pairs (i < j) of the largest prefix gives the
/// self-excluded NN distance of every point within every prefix: `after[i]` holds the best
/// partner j > i seen so far, `before[i]` the best partner j < i; at the prefix end e the NN of
/// i < e is min(after[i], before[i]). Coordinates are kept SoA so the inner loop vectorises.
#[derive(Default)]
struct NestedNn {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    after: Vec<f32>,
    before: Vec<f32>,
    nn: Vec<f32>,
}

impl NestedNn {
    /// Calls `visit(k, nn)` for every prefix size `ends[k]` (ascending), with `nn[i]` the
    /// squared NN distance of point i among the first `ends[k]` points (∞ for a lone point).
    fn run(&mut self, pts: &[Point3], ends: &[usize], visit: &mut dyn FnMut(usize, &[f32])) {
        let Some(&n) = ends.last() else { return };
        debug_assert!(ends.windows(2).all(|w| w[0] <= w[1]) && n <= pts.len());
        if n > BRUTE_FORCE_MAX {
            // Exact duplicates pile up in one k-d tree leaf, which every query then scans
            // (a ball of 2,500 copies cost 6 M distances per prefix): give each copy its
            // NN of 0 directly and search among the distinct positions only.
            if let Some(d) = Duplicates::find(&pts[..n]) {
                return d.run(pts, ends, visit);
            }
            for (k, &e) in ends.iter().enumerate() {
                let nb = knn_self(&pts[..e], 1, false);
                visit(k, &nb.dist2);
            }
            return;
        }
        for v in [&mut self.x, &mut self.y, &mut self.z] {
            v.clear();
        }
        for p in &pts[..n] {
            self.x.push(p[0]);
            self.y.push(p[1]);
            self.z.push(p[2]);
        }
        self.after.clear();
        self.after.resize(n, f32::INFINITY);
        self.before.clear();
        self.before.resize(n, f32::INFINITY);
        let mut k = 0;
        for j in 0..=n {
            while k < ends.len() && ends[k] == j {
                self.nn.clear();
                self.nn.extend(
                    self.after[..j]
                        .iter()
                        .zip(&self.before[..j])
                        .map(|(&a, &b)| fmin(a, b)),
                );
                visit(k, &self.nn);
                k += 1;
            }
            if j == n {
                break;
            }
            let (xj, yj, zj) = (self.x[j], self.y[j], self.z[j]);
            let (xs, ys, zs) = (&self.x[..j], &self.y[..j], &self.z[..j]);
            let after = &mut self.after[..j];
            // 8 independent lanes for the min-reduction, so the loop vectorises.
            let mut lanes = [f32::INFINITY; 8];
            let full = j / 8 * 8;
            for c in (0..full).step_by(8) {
                for l in 0..8 {
                    let i = c + l;
                    let (dx, dy, dz) = (xs[i] - xj, ys[i] - yj, zs[i] - zj);
                    let d = dx * dx + dy * dy + dz * dz;
                    after[i] = fmin(after[i], d);
                    lanes[l] = fmin(lanes[l], d);
                }
            }
            let mut m = lanes.iter().copied().fold(f32::INFINITY, fmin);
            for i in full..j {
                let (dx, dy, dz) = (xs[i] - xj, ys[i] - yj, zs[i] - zj);
                let d = dx * dx + dy * dy + dz * dz;
                after[i] = fmin(after[i], d);
                m = fmin(m, d);
            }
            self.before[j] = m;
        }
    }
}

/// The exact duplicates among a list of points (same coordinates, bit for bit).
struct Duplicates {
    /// Indices of the first copy of every distinct position, ascending.
    distinct: Vec<usize>,
    /// Per point, the smallest index of another copy of it (`usize::MAX` when unique).
    partner: Vec<usize>,
}

impl Duplicates {
    /// `None` when every point is distinct.
    fn find(pts: &[Point3]) -> Option<Duplicates> {
        let key = |i: usize| pts[i].map(f32::to_bits);
        let mut order: Vec<usize> = (0..pts.len()).collect();
        order.sort_unstable_by_key(|&i| (key(i), i));
        let mut partner = vec![usize::MAX; pts.len()];
        let mut any = false;
        for group in order.chunk_by(|&a, &b| key(a) == key(b)) {
            if let [first, second, ..] = *group {
                any = true;
                partner[first] = second;
                for &i in &group[1..] {
                    partner[i] = first;
                }
            }
        }
        any.then(|| Duplicates {
            distinct: (0..pts.len()).filter(|&i| partner[i] > i).collect(),
            partner,
        })
    }

    /// [`NestedNn::run`] over `pts` through the distinct positions: a point with another copy
    /// inside the prefix has NN 0; the others take their NN among the prefix's distinct points.
    fn run(&self, pts: &[Point3], ends: &[usize], visit: &mut dyn FnMut(usize, &[f32])) {
        let distinct_pts: Vec<Point3> = self.distinct.iter().map(|&i| pts[i]).collect();
        let distinct_ends: Vec<usize> = ends
            .iter()
            .map(|&e| self.distinct.partition_point(|&i| i < e))
            .collect();
        let mut rank = vec![usize::MAX; self.partner.len()];
        for (r, &i) in self.distinct.iter().enumerate() {
            rank[i] = r;
        }
        let mut full = Vec::new();
        NestedNn::default().run(&distinct_pts, &distinct_ends, &mut |k, nn| {
            let e = ends[k];
            full.clear();
            full.extend((0..e).map(|i| {
                if self.partner[i] < e {
                    0.0
                } else {
                    nn[rank[i]]
                }
            }));
            visit(k, &full);
        });
    }
}

/// The cells of one seed's row: ball k has `ng[k]` GT and `npr[k]` predicted points.
/// `order` lists the ball indices by ascending p (hence ascending sizes).
fn seed_row(
    s: &mut Scratch,
    ng: &[usize],
    npr: &[usize],
    order: &[usize],
    min_pred: usize,
    row: &mut [Ball],
) {
    // Which balls need the NN pass: enough predicted points and at least 2 GT points.
    for k in 0..row.len() {
        row[k] = if npr[k] < min_pred {
            Ball::Skipped
        } else if ng[k] < 2 {
            Ball::Degenerate
        } else {
            Ball::Kept(0.0)
        };
    }
    let live: Vec<usize> = order
        .iter()
        .copied()
        .filter(|&k| matches!(row[k], Ball::Kept(_)))
        .collect();
    if live.is_empty() {
        return;
    }
    s.d_hat.clear();
    s.d_hat.resize(row.len(), 0.0);
    s.clutter.clear();
    s.clutter.resize(row.len(), 0.0);
    let ends: Vec<usize> = live.iter().map(|&k| ng[k]).collect();
    let d_hat = &mut s.d_hat;
    s.nn.run(&s.gt, &ends, &mut |li, nn| {
        d_hat[live[li]] = nn.iter().map(|&d| (d as f64).sqrt()).sum::<f64>() / nn.len() as f64;
    });
    let ends: Vec<usize> = live.iter().map(|&k| npr[k]).collect();
    let (d_hat, clutter) = (&s.d_hat, &mut s.clutter);
    s.nn.run(&s.pred, &ends, &mut |li, nn| {
        let dh = d_hat[live[li]];
        clutter[live[li]] = nn
            .iter()
            .map(|&d| ((d as f64).sqrt() - dh).powi(2) / dh)
            .sum::<f64>()
            / nn.len() as f64;
    });
    for &k in &live {
        let dh = s.d_hat[k];
        row[k] = if dh.is_nan() || dh <= 0.0 {
            Ball::Degenerate
        } else {
            let n_hat = ng[k] as f64;
            let imbalance = (npr[k] as f64 - n_hat).powi(2) / n_hat;
            Ball::Kept(imbalance * s.clutter[k])
        };
    }
}

/// GPCD++'s modified PU-GAN uniformity of `pred` against `gt` (same frame).
///
/// Both clouds must already be in the frame the radii refer to (the GT's unit sphere; see
/// [`crate::metrics::evaluate`]). Fails for an empty cloud, a non-finite coordinate or an
/// invalid configuration.
pub fn uniformity(
    pred: &[Point3],
    gt: &[Point3],
    cfg: &UniformityConfig,
) -> Result<UniformityReport> {
    check_cloud(pred, "prediction")?;
    check_cloud(gt, "ground truth")?;
    cfg.validate()?;
    let (pi, gi) = rayon::join(|| KnnIndex::new(pred), || KnnIndex::new(gt));
    Ok(uniformity_indexed(pred, &pi, gt, &gi, cfg))
}

/// [`uniformity`] with prebuilt indices over `pred` and `gt` (inputs already validated).
pub(crate) fn uniformity_indexed(
    pred: &[Point3],
    pred_index: &KnnIndex,
    gt: &[Point3],
    gt_index: &KnnIndex,
    cfg: &UniformityConfig,
) -> UniformityReport {
    let m = cfg.seeds_for(gt.len());
    let _span = tracing::debug_span!(
        "uniformity",
        n_pred = pred.len(),
        n_gt = gt.len(),
        seeds = m
    )
    .entered();
    let seeds = farthest_point_sampling(gt, m);
    let np = cfg.ps.len();
    let p32: Vec<f32> = cfg.ps.iter().map(|&p| p as f32).collect();
    let r2_max = p32.iter().copied().fold(0.0f32, f32::max);
    let mut order: Vec<usize> = (0..np).collect();
    order.sort_by(|&a, &b| p32[a].total_cmp(&p32[b]));
    let mut cells = vec![Ball::Skipped; seeds.len() * np];
    cells
        .par_chunks_mut(np)
        .zip(seeds.par_iter())
        .for_each_init(Scratch::default, |s, (row, &si)| {
            let c = gt[si];
            // Sorted by distance, so each smaller ball is a prefix of the largest one.
            let g_hits = gt_index.within(&c, r2_max);
            let p_hits = pred_index.within(&c, r2_max);
            s.gt.clear();
            s.gt.extend(g_hits.iter().map(|h| gt[h.0 as usize]));
            s.pred.clear();
            s.pred.extend(p_hits.iter().map(|h| pred[h.0 as usize]));
            let ng: Vec<usize> = p32
                .iter()
                .map(|&p| g_hits.partition_point(|h| h.1 < p))
                .collect();
            let npr: Vec<usize> = p32
                .iter()
                .map(|&p| p_hits.partition_point(|h| h.1 < p))
                .collect();
            seed_row(s, &ng, &npr, &order, cfg.min_pred_points, row);
        });
    let mut sums = vec![0.0f64; np];
    let mut kept = vec![0usize; np];
    let (mut skipped, mut degenerate) = (0, 0);
    for row in cells.chunks(np) {
        for (k, cell) in row.iter().enumerate() {
            match cell {
                Ball::Kept(v) => {
                    sums[k] += v;
                    kept[k] += 1;
                }
                Ball::Skipped => skipped += 1,
                Ball::Degenerate => degenerate += 1,
            }
        }
    }
    let per_p: Vec<f64> = sums
        .iter()
        .zip(&kept)
        .map(|(&s, &k)| if k > 0 { s / k as f64 } else { f64::NAN })
        .collect();
    UniformityReport {
        uni: per_p.iter().sum(),
        per_p,
        balls: cells.len(),
        skipped,
        degenerate,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::dist2;
    use crate::geometry::primitives::icosphere;
    use crate::geometry::sampling::{poisson_disk, sample_area_weighted};
    use crate::util::Rng;

    #[test]
    fn hand_computed_single_ball() {
        // GT: the seed at the origin and two neighbours 0.05 away (d̂ = 0.05), plus a far point
        // so that ⌊0.25 · 4⌋ = 1 seed. Prediction: 4 points in the ball of radius 0.1.
        let gt = vec![
            [0.0, 0.0, 0.0],
            [0.05, 0.0, 0.0],
            [-0.05, 0.0, 0.0],
            [1.0, 0.0, 0.0],
        ];
        let pred = vec![
            [0.0, 0.0, 0.0],
            [0.02, 0.0, 0.0],
            [0.06, 0.0, 0.0],
            [0.09, 0.0, 0.0],
            [1.0, 0.0, 0.0],
        ];
        let cfg = UniformityConfig {
            seed_fraction: 0.25,
            ps: vec![0.01],
            min_pred_points: 2,
        };
        let r = uniformity(&pred, &gt, &cfg).unwrap();
        // imbalance (4 − 3)²/3; NN distances 0.02, 0.02, 0.03, 0.03 → clutter
        // mean((d − 0.05)²)/0.05 = 0.00065/0.05 = 0.013.
        let expect = (1.0 / 3.0) * 0.013;
        assert!((r.uni - expect).abs() < 1e-7, "{} vs {expect}", r.uni);
        assert_eq!((r.balls, r.skipped, r.degenerate), (1, 0, 0));
        // With the default minimum of 5 predicted points the ball is skipped.
        let cfg5 = UniformityConfig {
            min_pred_points: 5,
            ..cfg.clone()
        };
        let r5 = uniformity(&pred, &gt, &cfg5).unwrap();
        assert_eq!(r5.skipped, 1);
        assert!(r5.uni.is_nan());
        // Membership is strict: a point exactly on the sphere of radius √p is outside.
        let mut on_edge = pred.clone();
        on_edge[3] = [0.1, 0.0, 0.0];
        let r = uniformity(&on_edge, &gt, &cfg).unwrap();
        // Now 3 points, imbalance 0: the ball contributes 0.
        assert_eq!(r.uni, 0.0);
    }

    /// Straightforward reference: no trees, no prefix tricks.
    fn reference(pred: &[Point3], gt: &[Point3], cfg: &UniformityConfig) -> (f64, usize) {
        let seeds = farthest_point_sampling(gt, cfg.seeds_for(gt.len()));
        let mean_nn = |pts: &[Point3]| -> Vec<f64> {
            (0..pts.len())
                .map(|i| {
                    (0..pts.len())
                        .filter(|&j| j != i)
                        .map(|j| (dist2(pts[i], pts[j]) as f64).sqrt())
                        .fold(f64::INFINITY, f64::min)
                })
                .collect()
        };
        let mut uni = 0.0;
        let mut skipped = 0;
        for &p in &cfg.ps {
            let (mut sum, mut kept) = (0.0, 0);
            for &s in &seeds {
                let inside = |pts: &[Point3]| -> Vec<Point3> {
                    pts.iter()
                        .copied()
                        .filter(|q| dist2(*q, gt[s]) < p as f32)
                        .collect()
                };
                let (g, q) = (inside(gt), inside(pred));
                if q.len() < cfg.min_pred_points {
                    skipped += 1;
                    continue;
                }
                let dh = mean_nn(&g).iter().sum::<f64>() / g.len() as f64;
                let imb = (q.len() as f64 - g.len() as f64).powi(2) / g.len() as f64;
                let cl = mean_nn(&q)
                    .iter()
                    .map(|d| (d - dh).powi(2) / dh)
                    .sum::<f64>()
                    / q.len() as f64;
                sum += imb * cl;
                kept += 1;
            }
            uni += sum / kept as f64;
        }
        (uni, skipped)
    }

    #[test]
    fn equals_reference_implementation() {
        let mesh = icosphere(1.0, 3);
        let gt = poisson_disk(&mesh, 2000, 1).unwrap();
        let (mut pred, _) = sample_area_weighted(&mesh, 1500, 2).unwrap();
        crate::noise::add_noise(&mut pred, crate::noise::NoiseKind::Gaussian, 0.02, 3);
        // A dense clump so that some balls take the k-d tree path.
        let mut r = Rng::new(4);
        pred.extend((0..2 * BRUTE_FORCE_MAX).map(|_| {
            let d = r.in_ball(0.03);
            [
                gt[0][0] + d[0] as f32,
                gt[0][1] + d[1] as f32,
                gt[0][2] + d[2] as f32,
            ]
        }));
        let cfg = UniformityConfig::default();
        let got = uniformity(&pred, &gt, &cfg).unwrap();
        let (uni, skipped) = reference(&pred, &gt, &cfg);
        assert!(
            (got.uni - uni).abs() < 1e-9 * uni.max(1.0),
            "{} vs {uni}",
            got.uni
        );
        assert_eq!(got.skipped, skipped);
        assert_eq!(got.balls, 100 * 4);
        assert_eq!(got.degenerate, 0);
    }

    #[test]
    fn exact_duplicates_match_the_reference_and_stay_fast() {
        // GT and prediction piled on a few positions near GT point 0 (more copies in one ball
        // than the brute-force limit), plus copies spread over the sphere: the duplicate path.
        let mesh = icosphere(1.0, 2);
        let gt = poisson_disk(&mesh, 400, 1).unwrap();
        let piles = [gt[0], gt[1], [gt[0][0] + 0.01, gt[0][1], gt[0][2]]];
        let mut pred: Vec<Point3> = (0..3 * BRUTE_FORCE_MAX / 2).map(|i| piles[i % 3]).collect();
        pred.extend(gt.iter().flat_map(|&p| [p, p]));
        let mut gt_dup = gt.clone();
        gt_dup.extend((0..BRUTE_FORCE_MAX + 10).map(|i| piles[i % 2]));
        let cfg = UniformityConfig::default();
        for (pred, gt) in [(&pred, &gt), (&pred, &gt_dup), (&gt_dup, &gt_dup)] {
            let got = uniformity(pred, gt, &cfg).unwrap();
            let (uni, skipped) = reference(pred, gt, &cfg);
            assert!(
                (got.uni - uni).abs() < 1e-9 * uni.abs().max(1.0)
                    || (got.uni.is_nan() && uni.is_nan()),
                "{} vs {uni}",
                got.uni
            );
            assert_eq!(got.skipped, skipped);
        }
        // Two positions, 5,000 copies (the case: 25 s before). Not a timing
        // assertion; a return at all is the check, under the test harness's time.
        let two: Vec<Point3> = (0..5000).map(|i| piles[i % 2]).collect();
        let r = uniformity(&two, &two, &cfg).unwrap();
        assert_eq!(r.balls, cfg.seeds_for(5000) * 4);
    }

    #[test]
    fn poisson_disk_is_far_more_uniform_than_a_clustered_sample() {
        let mesh = icosphere(1.0, 4);
        let gt = poisson_disk(&mesh, 10_000, 1).unwrap();
        let cfg = UniformityConfig::default();
        let pd = poisson_disk(&mesh, 10_000, 2).unwrap();
        // Clustered: 10 000 points in tight clumps around 1 000 random surface points.
        let (centres, _) = sample_area_weighted(&mesh, 1000, 3).unwrap();
        let mut r = Rng::new(4);
        let clustered: Vec<Point3> = (0..10_000)
            .map(|i| {
                let c = centres[i % 1000];
                let d = r.in_ball(0.02);
                let q = [c[0] + d[0] as f32, c[1] + d[1] as f32, c[2] + d[2] as f32];
                let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
                [q[0] / n, q[1] / n, q[2] / n]
            })
            .collect();
        let (random, _) = sample_area_weighted(&mesh, 10_000, 5).unwrap();
        let u_pd = uniformity(&pd, &gt, &cfg).unwrap();
        let u_rand = uniformity(&random, &gt, &cfg).unwrap();
        let u_cl = uniformity(&clustered, &gt, &cfg).unwrap();
        assert!(u_pd.uni.is_finite() && u_cl.uni.is_finite());
        assert!(u_pd.uni * 10.0 < u_cl.uni, "{} vs {}", u_pd.uni, u_cl.uni);
        assert!(
            u_pd.uni * 2.0 < u_rand.uni,
            "{} vs {}",
            u_pd.uni,
            u_rand.uni
        );
        assert!(u_rand.uni < u_cl.uni);
        assert_eq!(u_pd.skipped, 0);
    }

    #[test]
    fn bad_configs_are_errors() {
        let pts = vec![[0.0f32; 3], [1.0, 0.0, 0.0]];
        let bad = [
            UniformityConfig {
                seed_fraction: 0.0,
                ..Default::default()
            },
            UniformityConfig {
                seed_fraction: f64::NAN,
                ..Default::default()
            },
            UniformityConfig {
                ps: vec![],
                ..Default::default()
            },
            UniformityConfig {
                ps: vec![0.01, -1.0],
                ..Default::default()
            },
            UniformityConfig {
                min_pred_points: 1,
                ..Default::default()
            },
        ];
        for cfg in bad {
            assert!(matches!(
                uniformity(&pts, &pts, &cfg),
                Err(Error::InvalidArgument { .. })
            ));
        }
        assert!(uniformity(&[], &pts, &UniformityConfig::default()).is_err());
    }
}
