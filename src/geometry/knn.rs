//! k-nearest-neighbour and radius queries on a kiddo k-d tree, batched over rayon.
//!
//! Distances are **squared** Euclidean, results ascending. Conventions follow the backbones:
//! "excluding self" asks for k + 1 neighbours and drops the first, so a duplicate point may
//! stand in for the query point itself (the reference implementations behave the same way).

use crate::geometry::Point3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZeroUsize;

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
                for j in 0..k {
                    // Pad short rows with the last neighbour (or the query's own first hit).
                    let (i, d) = hits
                        .get(j)
                        .or(hits.last())
                        .copied()
                        .unwrap_or((0, f32::INFINITY));
                    ri[j] = i;
                    rd[j] = d;
                }
            });
        Neighbours { k, idx, dist2 }
    }
}

/// k-NN of every point of `points` among `points` itself.
pub fn knn_self(points: &[Point3], k: usize, include_self: bool) -> Neighbours {
    KnnIndex::new(points).knn_batch(points, k, !include_self)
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

    #[test]
    fn many_duplicates_build_and_query() {
        let mut pts = vec![[0.5f32, 0.5, 0.5]; 500];
        pts.extend(random_points(100, 9));
        let nb = knn_self(&pts, 16, false);
        assert_eq!(nb.row_dist2(0)[15], 0.0);
    }
}
