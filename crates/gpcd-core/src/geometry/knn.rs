//! k-nearest-neighbour and radius queries on a kiddo k-d tree, batched over rayon, and an
//! exact uniform-grid path for `k ≤ 64`: the k-NN of a point set among itself ([`knn_self`],
//! the per-step graph of UniNet, the classical filters, gpcd-fit's fine scales) and of other
//! query points among it ([`knn_among`], gpcd-fit's coarse scale).
//!
//! Distances are **squared** Euclidean, results ascending. Conventions follow the backbones:
//! "excluding self" asks for k + 1 neighbours and drops the first, so a duplicate point may
//! stand in for the query point itself (the reference implementations behave the same way).

use crate::geometry::Point3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZeroUsize;

mod grid;

/// A static spatial index over a set of points (indices are positions in the input slice).
pub struct KnnIndex {
    tree: ImmutableKdTree<f32, 3>,
    len: usize,
}

/// Fixed-width neighbour lists: row `i` holds `k` entries at `[i * k .. (i + 1) * k]`.
///
/// When fewer than `k` points exist, rows are padded by repeating the last found neighbour,
/// so consumers can always read `k` entries.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Neighbours {
    /// Neighbours per row.
    pub k: usize,
    /// Neighbour indices into the indexed point set, row-major.
    pub idx: Vec<u32>,
    /// Squared distances, same layout as `idx`.
    pub dist2: Vec<f32>,
}

impl Neighbours {
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.idx.len().checked_div(self.k).unwrap_or(0)
    }

    /// Neighbour indices of row `i`.
    #[inline]
    pub fn row(&self, i: usize) -> &[u32] {
        &self.idx[i * self.k..(i + 1) * self.k]
    }

    /// Squared distances of row `i`.
    #[inline]
    pub fn row_dist2(&self, i: usize) -> &[f32] {
        &self.dist2[i * self.k..(i + 1) * self.k]
    }
}

impl KnnIndex {
    /// Builds the index. An empty slice gives an index that answers every query with nothing.
    pub fn new(points: &[Point3]) -> Self {
        let tree = if points.len() >= 65_536 {
            ImmutableKdTree::new_from_slice_parallel(points)
        } else {
            ImmutableKdTree::new_from_slice(points)
        }
        // Construction fails only for more than u32::MAX points, which no cloud here reaches.
        .unwrap_or_else(|e| {
            panic!(
                "k-d tree construction failed for {} points: {e:?}",
                points.len()
            )
        });
        KnnIndex {
            tree,
            len: points.len(),
        }
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when no points are indexed.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The `k` nearest indexed points to `q` as `(index, squared distance)`, ascending.
    pub fn knn(&self, q: &Point3, k: usize) -> Vec<(u32, f32)> {
        let Some(k) = NonZeroUsize::new(k.min(self.len)) else {
            return Vec::new();
        };
        self.tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item, r.distance))
            .collect()
    }

    /// The nearest indexed point to `q`, or `None` for an empty index.
    pub fn nearest(&self, q: &Point3) -> Option<(u32, f32)> {
        if self.len == 0 {
            return None;
        }
        let r = self
            .tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        Some((r.item, r.distance))
    }

    /// All indexed points with squared distance ≤ `r2` from `q`, ascending.
    pub fn within(&self, q: &Point3, r2: f32) -> Vec<(u32, f32)> {
        if self.len == 0 {
            return Vec::new();
        }
        let mut v: Vec<(u32, f32)> = self
            .tree
            .query(q)
            .within::<SquaredEuclidean<f32>>(r2)
            .execute()
            .into_iter()
            .map(|r| (r.item, r.distance))
            .collect();
        v.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        v
    }

    /// k-NN of every query point, in parallel. `skip_first` drops the first hit of each row
    /// (the "self excluded" convention when the queries are the indexed points).
    pub fn knn_batch(&self, queries: &[Point3], k: usize, skip_first: bool) -> Neighbours {
        let ask = k + usize::from(skip_first);
        let mut idx = vec![0u32; queries.len() * k];
        let mut dist2 = vec![0f32; queries.len() * k];
        if k == 0 || self.len == 0 {
            return Neighbours { k, idx, dist2 };
        }
        idx.par_chunks_mut(k)
            .zip(dist2.par_chunks_mut(k))
            .zip(queries.par_iter())
            .for_each(|((ri, rd), q)| {
                let hits = self.knn(q, ask);
                let hits = if skip_first && !hits.is_empty() {
                    &hits[1..]
                } else {
                    &hits[..]
                };
                fill_row(hits, ri, rd);
            });
        Neighbours { k, idx, dist2 }
    }
}

/// Writes one k-NN row from `hits` (nearest first), padding a short row with its last hit
/// (an empty one with index 0 at infinite distance).
fn fill_row(hits: &[(u32, f32)], ri: &mut [u32], rd: &mut [f32]) {
    for (j, (slot_i, slot_d)) in ri.iter_mut().zip(rd.iter_mut()).enumerate() {
        let (h, d) = hits
            .get(j)
            .or(hits.last())
            .copied()
            .unwrap_or((0, f32::INFINITY));
        *slot_i = h;
        *slot_d = d;
    }
}

/// k-NN of every point of `points` among `points` itself: row `i` holds its `k` nearest
/// points, ascending by squared distance, self first when `include_self` (then `k − 1`
/// others), else `k` others. Rows are padded as in [`Neighbours`].
///
/// For `k ≤ 64` this runs on a uniform grid (exact; ≈ 2.4× faster than the k-d tree at k = 8
/// on 10K surface points, one thread, with AVX-512; the top-k list is AVX-512 for up to 16
/// neighbours, AVX2 for up to 8, portable to 16, a selection over each query's candidate
/// block above — trace log `knn grid top_k=…`); larger
/// `k`, non-finite coordinates and strongly clustered inputs
/// use the k-d tree ([`knn_self_tree`]). Both give the same neighbours and the same `f32`
/// squared distances; among equal distances the order may differ, except that `include_self`
/// always puts the point itself first and the exclusive form never returns it (a duplicate
/// of the point is a neighbour like any other).
pub fn knn_self(points: &[Point3], k: usize, include_self: bool) -> Neighbours {
    knn_self_rows(points, points.len(), k, include_self)
}

/// [`knn_self`] for the first `rows` points only: row `i < rows` holds the neighbours of
/// point `i` among **all** of `points` (same conventions, same neighbours and distances as
/// row `i` of [`knn_self`]); the points from `rows` on are candidates, never queried. For a
/// patch whose owned points come first and whose halo is only context (flag-only methods),
/// this skips the halo's queries. `rows` is clamped to `points.len()`.
pub fn knn_self_rows(points: &[Point3], rows: usize, k: usize, include_self: bool) -> Neighbours {
    knn_self_range(points, 0..rows, k, include_self)
}

/// [`knn_self`] for the points of `range` only: row `r` holds the neighbours of point
/// `range.start + r` among **all** of `points` (same conventions, neighbours and distances as
/// that point's row of [`knn_self`]); the others are candidates, never queried. The range is
/// clamped to `points.len()`.
pub fn knn_self_range(
    points: &[Point3],
    range: std::ops::Range<usize>,
    k: usize,
    include_self: bool,
) -> Neighbours {
    let end = range.end.min(points.len());
    let range = range.start.min(end)..end;
    if k == 0 || k > grid::MAX_K || range.is_empty() {
        return knn_tree_range(points, range, k, include_self);
    }
    let _span = tracing::trace_span!(
        "knn_self_grid",
        n = points.len(),
        rows = range.len(),
        first = range.start,
        k
    )
    .entered();
    // About half the asked neighbours per occupied cell (measured best at k = 8–16).
    let target = (0.5 * k as f32).max(2.0);
    match grid::Grid::new(points, target) {
        Some(g) => g.knn_range(range, k, include_self),
        None => knn_tree_range(points, range, k, include_self),
    }
}

/// The `k` nearest of `points` to each of `queries` (row `i` for query `i`, ascending,
/// nothing excluded; short rows padded as in [`Neighbours`]): what
/// `KnnIndex::new(points).knn_batch(queries, k, false)` answers, with the same neighbours and
/// `f32` squared distances (the order among equal distances may differ), on the uniform grid
/// for `k ≤ 64` (queries in cell order) and on the k-d tree otherwise or where the grid
/// refuses the points (see [`knn_self`]).
pub fn knn_among(points: &[Point3], queries: &[Point3], k: usize) -> Neighbours {
    if k == 0 || k > grid::MAX_K || points.is_empty() {
        return KnnIndex::new(points).knn_batch(queries, k, false);
    }
    let _span = tracing::trace_span!(
        "knn_among_grid",
        n = points.len(),
        queries = queries.len(),
        k
    )
    .entered();
    let target = (0.5 * k as f32).max(2.0);
    match grid::Grid::new(points, target) {
        Some(g) => g.knn_of(queries, k),
        None => KnnIndex::new(points).knn_batch(queries, k, false),
    }
}

/// [`knn_self`] on the k-d tree (any `k`, same conventions).
pub fn knn_self_tree(points: &[Point3], k: usize, include_self: bool) -> Neighbours {
    knn_tree_range(points, 0..points.len(), k, include_self)
}

/// [`knn_self_range`] on the k-d tree (`range` within `points`).
fn knn_tree_range(
    points: &[Point3],
    range: std::ops::Range<usize>,
    k: usize,
    include_self: bool,
) -> Neighbours {
    let rows = range.len();
    let mut idx = vec![0u32; rows * k];
    let mut dist2 = vec![0f32; rows * k];
    if k == 0 || rows == 0 {
        return Neighbours { k, idx, dist2 };
    }
    let index = KnnIndex::new(points);
    let ask = k + usize::from(!include_self);
    idx.par_chunks_mut(k)
        .zip(dist2.par_chunks_mut(k))
        .enumerate()
        .for_each(|(r, (ri, rd))| {
            let i = range.start + r;
            let mut hits = index.knn(&points[i], ask);
            // The point itself is among the hits unless more than `ask` points coincide
            // with it; then any one of those stands for it.
            match hits.iter().position(|h| h.0 == i as u32) {
                Some(at) => {
                    hits.remove(at);
                }
                None => {
                    hits.pop();
                }
            }
            if include_self {
                hits.insert(0, (i as u32, 0.0));
            }
            fill_row(&hits, ri, rd);
        });
    Neighbours { k, idx, dist2 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::dist2;
    use crate::util::Rng;

    fn random_points(n: usize, seed: u64) -> Vec<Point3> {
        let mut r = Rng::new(seed);
        (0..n)
            .map(|_| [r.uniform() as f32, r.uniform() as f32, r.uniform() as f32])
            .collect()
    }

    #[test]
    fn knn_matches_brute_force() {
        let pts = random_points(2000, 3);
        let nb = knn_self(&pts, 8, false);
        for i in (0..pts.len()).step_by(97) {
            let mut d: Vec<(usize, f32)> = (0..pts.len())
                .filter(|&j| j != i)
                .map(|j| (j, dist2(pts[i], pts[j])))
                .collect();
            d.sort_by(|a, b| a.1.total_cmp(&b.1));
            for j in 0..8 {
                assert!((nb.row_dist2(i)[j] - d[j].1).abs() < 1e-7);
            }
        }
        // Including self: first neighbour is the point itself at distance 0.
        let nb = knn_self(&pts, 4, true);
        assert_eq!(nb.row(5)[0], 5);
        assert_eq!(nb.row_dist2(5)[0], 0.0);
    }

    #[test]
    fn radius_query_and_short_rows() {
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]];
        let idx = KnnIndex::new(&pts);
        let w = idx.within(&[0.0, 0.0, 0.0], 1.5);
        assert_eq!(w.iter().map(|x| x.0).collect::<Vec<_>>(), vec![0, 1]);
        let nb = idx.knn_batch(&pts, 5, true);
        assert_eq!(nb.row(0), &[1, 2, 2, 2, 2]);
        assert_eq!(idx.nearest(&[0.9, 0.1, 0.0]).unwrap().0, 1);
    }

    /// Checks `nb` (from `knn_self(pts, k, include_self)`) against a brute-force search:
    /// same squared distances row by row, indices consistent with them, self handled.
    fn check_rows(pts: &[Point3], nb: &Neighbours, k: usize, include_self: bool, what: &str) {
        check_first_rows(pts, pts.len(), nb, k, include_self, what);
    }

    /// [`check_rows`] for `knn_self_rows(pts, rows, k, include_self)`: `rows` rows, each
    /// against all of `pts`.
    fn check_first_rows(
        pts: &[Point3],
        rows: usize,
        nb: &Neighbours,
        k: usize,
        include_self: bool,
        what: &str,
    ) {
        assert_eq!((nb.k, nb.rows()), (k, rows), "{what}: shape");
        for i in 0..rows {
            let mut d: Vec<f32> = (0..pts.len())
                .filter(|&j| j != i)
                .map(|j| dist2(pts[i], pts[j]))
                .collect();
            d.sort_by(f32::total_cmp);
            let (row, rd) = (nb.row(i), nb.row_dist2(i));
            let others = if include_self {
                assert_eq!(
                    (row[0], rd[0]),
                    (i as u32, 0.0),
                    "{what}: row {i} self first"
                );
                1
            } else {
                0
            };
            let want = k - others;
            for t in 0..want {
                let (j, got) = (row[others + t] as usize, rd[others + t]);
                if d.is_empty() {
                    let pad = if include_self { 0.0 } else { f32::INFINITY };
                    assert_eq!(got, pad, "{what}: row {i} pad");
                    continue;
                }
                // Short rows repeat the last neighbour.
                let expect = d[t.min(d.len() - 1)];
                assert_eq!(got, expect, "{what}: row {i} slot {t}");
                assert_ne!(j, i, "{what}: row {i} returns itself");
                assert_eq!(dist2(pts[i], pts[j]), got, "{what}: row {i} index/distance");
            }
            if d.len() >= want && want > 0 {
                let mut ids: Vec<u32> = row[others..].to_vec();
                ids.sort_unstable();
                ids.dedup();
                assert_eq!(ids.len(), want, "{what}: row {i} repeats a neighbour");
            }
        }
    }

    fn grid_cases() -> Vec<(&'static str, Vec<Point3>)> {
        let mut r = Rng::new(17);
        let mut cases = vec![
            ("uniform cube", random_points(1500, 4)),
            (
                "noisy torus",
                crate::geometry::primitives::noisy_torus(2000, 3),
            ),
        ];
        // Tight clusters of very different density plus sparse background.
        let mut clustered = Vec::new();
        for (c, s, m) in [(0.0, 1e-3, 400), (5.0, 0.05, 300), (-3.0, 0.4, 200)] {
            for _ in 0..m {
                clustered.push([
                    (c + s * r.normal()) as f32,
                    (c * 0.5 + s * r.normal()) as f32,
                    (s * r.normal()) as f32,
                ]);
            }
        }
        clustered.extend(
            random_points(50, 8)
                .iter()
                .map(|p| p.map(|v| 20.0 * v - 10.0)),
        );
        cases.push(("clustered", clustered));
        // Many exact duplicates (ties) among random points.
        let mut dup = random_points(300, 5);
        for i in 0..200 {
            let p = dup[i % 7];
            dup.push(p);
        }
        cases.push(("duplicates", dup));
        // Degenerate: a plane, a line on a lattice (exact distance ties), one far outlier.
        cases.push((
            "plane z = 0",
            random_points(1200, 6)
                .iter()
                .map(|p| [p[0], p[1], 0.0])
                .collect(),
        ));
        cases.push((
            "lattice line",
            (0..400).map(|i| [i as f32 * 0.25, 2.0, -1.0]).collect(),
        ));
        let mut outlier = crate::geometry::primitives::noisy_torus(1500, 9);
        outlier.push([1e4, -1e4, 3e3]);
        cases.push(("far outlier", outlier));
        for n in [1, 2, 3, 5, 9] {
            cases.push(("tiny", random_points(n, 10 + n as u64)));
        }
        cases.push(("all equal", vec![[0.25f32, -1.0, 3.0]; 40]));
        cases
    }

    #[test]
    fn knn_self_matches_brute_force_on_hard_inputs() {
        for (what, pts) in grid_cases() {
            for k in [1, 2, 8, 9, 16, 17, 24, 64, 65] {
                for include_self in [false, true] {
                    let nb = knn_self(&pts, k, include_self);
                    check_rows(&pts, &nb, k, include_self, what);
                }
            }
        }
    }

    #[test]
    fn first_rows_match_brute_force_against_all_points() {
        for (what, pts) in grid_cases() {
            let n = pts.len();
            for rows in [0, 1, n / 3, n.saturating_sub(1), n, n + 5] {
                for k in [1, 8, 9, 24, 64] {
                    for include_self in [false, true] {
                        let nb = knn_self_rows(&pts, rows, k, include_self);
                        check_first_rows(&pts, rows.min(n), &nb, k, include_self, what);
                    }
                }
            }
        }
        // Same rows as the full query, bit for bit (no ties on a noisy torus).
        let pts = crate::geometry::primitives::noisy_torus(3000, 12);
        let (all, first) = (
            knn_self(&pts, 8, false),
            knn_self_rows(&pts, 1234, 8, false),
        );
        assert_eq!(&all.idx[..1234 * 8], &first.idx[..]);
        assert_eq!(&all.dist2[..1234 * 8], &first.dist2[..]);
    }

    #[test]
    fn a_range_of_rows_equals_those_rows_of_the_full_query() {
        // Grid (k ≤ 64) and k-d tree (k > 64) paths; ranges at the start, inside, at the
        // end, empty and running past the end (clamped).
        let pts = crate::geometry::primitives::noisy_torus(3000, 12);
        for (k, include_self) in [(8, false), (64, true), (70, true)] {
            let all = knn_self(&pts, k, include_self);
            for (lo, hi) in [
                (0, 700),
                (1000, 2345),
                (2900, 3000),
                (1500, 1500),
                (2990, 4000),
            ] {
                let part = knn_self_range(&pts, lo..hi, k, include_self);
                let hi = hi.min(pts.len());
                assert_eq!(part.rows(), hi - lo, "k {k} {lo}..{hi}: rows");
                assert_eq!(&all.idx[lo * k..hi * k], &part.idx[..], "k {k} {lo}..{hi}");
                assert_eq!(
                    &all.dist2[lo * k..hi * k],
                    &part.dist2[..],
                    "k {k} {lo}..{hi}"
                );
            }
        }
    }

    #[test]
    fn grid_top_k_paths_agree_with_brute_force() {
        // The wide top-k this CPU has (AVX-512 for up to 16, else AVX2 for up to 8
        // neighbours) and the portable one (where the grid accepts the input).
        for (what, pts) in grid_cases() {
            let Some(g) = grid::Grid::new(&pts, 4.0) else {
                continue;
            };
            for k in [1, 5, 8, 9, 16, 17, 40, 64] {
                for include_self in [false, true] {
                    for wide in [false, true] {
                        let nb = g.knn_range_with(0..pts.len(), k, include_self, wide);
                        check_rows(&pts, &nb, k, include_self, what);
                    }
                }
            }
        }
        // The grid accepts the ordinary inputs and refuses the degenerate ones.
        assert!(grid::Grid::new(&crate::geometry::primitives::noisy_torus(2000, 3), 4.0).is_some());
        assert!(grid::Grid::new(&vec![[1.0f32; 3]; 20_000], 4.0).is_none());
        assert!(grid::Grid::new(&[[0.0, f32::NAN, 0.0], [1.0; 3]], 4.0).is_none());
    }

    #[test]
    fn knn_among_matches_brute_force_and_the_tree() {
        let mut r = Rng::new(23);
        for (what, pts) in grid_cases() {
            // Queries: every third point itself, points near them, and a few far outside.
            let mut queries: Vec<Point3> = pts
                .iter()
                .step_by(3)
                .map(|p| p.map(|v| v + 0.01 * r.normal() as f32))
                .collect();
            queries.extend(pts.iter().step_by(5).copied());
            queries.push([50.0, -40.0, 30.0]);
            queries.push([-1e3, 0.0, 0.0]);
            for k in [1, 8, 17, 64, 65] {
                let nb = knn_among(&pts, &queries, k);
                assert_eq!(nb.rows(), queries.len(), "{what}");
                for (i, q) in queries.iter().enumerate() {
                    let mut d: Vec<f32> = pts.iter().map(|p| dist2(*p, *q)).collect();
                    d.sort_by(f32::total_cmp);
                    let want = k.min(pts.len());
                    let got = nb.row_dist2(i);
                    assert_eq!(&got[..want], &d[..want], "{what}: k {k} query {i}");
                    for (&j, &g) in nb.row(i).iter().zip(got).take(want) {
                        assert_eq!(dist2(pts[j as usize], *q), g, "{what}: index/distance");
                    }
                    // Short rows repeat the last neighbour, as the tree's batch does.
                    assert!(got[want..].iter().all(|&g| g == got[want - 1]), "{what}");
                }
                let tree = KnnIndex::new(&pts).knn_batch(&queries, k, false);
                assert_eq!(nb.dist2, tree.dist2, "{what}: k {k}");
            }
        }
        // Nothing indexed (the tree's answer), or nothing asked.
        let nb = knn_among(&[], &[[0.0; 3]], 4);
        assert_eq!(nb, KnnIndex::new(&[]).knn_batch(&[[0.0; 3]], 4, false));
        assert_eq!(knn_among(&random_points(10, 1), &[], 4).rows(), 0);
    }

    #[test]
    fn grid_and_tree_agree_up_to_ties() {
        let pts = crate::geometry::primitives::noisy_torus(5000, 11);
        let (a, b) = (knn_self(&pts, 9, true), knn_self_tree(&pts, 9, true));
        assert_eq!(a.dist2, b.dist2);
        assert_eq!(a.idx, b.idx, "no ties expected on a noisy torus");
        let (a, b) = (knn_self(&pts, 8, false), knn_self_tree(&pts, 8, false));
        assert_eq!((a.idx, a.dist2), (b.idx, b.dist2));
    }

    #[test]
    fn many_duplicates_build_and_query() {
        let mut pts = vec![[0.5f32, 0.5, 0.5]; 500];
        pts.extend(random_points(100, 9));
        let nb = knn_self(&pts, 16, false);
        assert_eq!(nb.row_dist2(0)[15], 0.0);
    }
}
