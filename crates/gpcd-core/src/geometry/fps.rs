//! Farthest point sampling (deterministic: starts at index 0, ties go to the lowest index).

use crate::geometry::{KnnIndex, Point3, dist2};
use crate::util::heap::IndexedMaxHeap;
use rayon::prelude::*;

/// Up to this many picks (or points) the direct O(N·m) scan is cheaper than the tree.
const DIRECT_MAX_PICKS: usize = 256;
const DIRECT_MAX_POINTS: usize = 4096;

/// Indices of `m` points chosen by farthest point sampling, starting at index 0.
///
/// Each next point maximises the squared distance to the already chosen set; ties pick the
/// lowest index. `m` is clamped to `points.len()`. Small jobs use a direct O(N·m) scan
/// (parallel over N); larger ones the same selection through a k-d tree and a max-heap
/// (only points within the current FPS radius of a new pick can change, ≈ O(N log m)).
/// Both give identical indices.
pub fn farthest_point_sampling(points: &[Point3], m: usize) -> Vec<usize> {
    let m = m.min(points.len());
    let finite = || points.iter().all(|p| p.iter().all(|c| c.is_finite()));
    if m <= DIRECT_MAX_PICKS || points.len() <= DIRECT_MAX_POINTS || !finite() {
        fps_direct(points, m)
    } else {
        fps_tree(points, m)
    }
}

/// FPS by radius queries: after a pick c with FPS radius r (its distance to the chosen set,
/// the largest of all), only points closer than r to c can lower their distance.
fn fps_tree(points: &[Point3], m: usize) -> Vec<usize> {
    let mut chosen = Vec::with_capacity(m);
    if m == 0 {
        return chosen;
    }
    chosen.push(0);
    let c0 = points[0];
    let mut mind: Vec<f32> = points.par_iter().map(|&p| dist2(p, c0)).collect();
    mind[0] = f32::NEG_INFINITY;
    // Id 0 keeps key −∞ and is never popped: some other point always has a key ≥ 0.
    let mut heap = IndexedMaxHeap::new(mind.iter().map(|&d| d as f64).collect());
    let index = KnnIndex::new(points);
    while chosen.len() < m {
        let Some(i) = heap.pop() else { break };
        chosen.push(i);
        let r2 = mind[i];
        mind[i] = f32::NEG_INFINITY;
        if chosen.len() == m {
            break;
        }
        let c = points[i];
        // Slack covers rounding differences between the tree's distances and `dist2`.
        for (j, _) in index.within(&c, r2 * (1.0 + 1e-5)) {
            let j = j as usize;
            let d = dist2(points[j], c);
            if d < mind[j] && heap.contains(j) {
                mind[j] = d;
                heap.lower(j, d as f64);
            }
        }
    }
    chosen
}

/// The direct scan: every pick updates all N distances.
fn fps_direct(points: &[Point3], m: usize) -> Vec<usize> {
    let n = points.len();
    let m = m.min(n);
    let mut chosen = Vec::with_capacity(m);
    if m == 0 {
        return chosen;
    }
    let mut mind = vec![f32::INFINITY; n];
    let mut current = 0usize;
    chosen.push(current);
    // A chosen point can never be chosen again, even among duplicates.
    mind[current] = f32::NEG_INFINITY;
    const CHUNK: usize = 4096;
    while chosen.len() < m {
        let c = points[current];
        // Per chunk: update the min distances and return that chunk's (max, first index).
        let best = mind
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(ci, chunk)| {
                let base = ci * CHUNK;
                let mut bd = f32::NEG_INFINITY;
                let mut bi = usize::MAX;
                for (j, md) in chunk.iter_mut().enumerate() {
                    let d = dist2(points[base + j], c);
                    if d < *md {
                        *md = d;
                    }
                    if *md > bd {
                        bd = *md;
                        bi = base + j;
                    }
                }
                (bd, bi)
            })
            .reduce(
                || (f32::NEG_INFINITY, usize::MAX),
                |a, b| {
                    if b.0 > a.0 || (b.0 == a.0 && b.1 < a.1) {
                        b
                    } else {
                        a
                    }
                },
            );
        current = best.1;
        chosen.push(current);
        mind[current] = f32::NEG_INFINITY;
    }
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    #[test]
    fn fps_is_deterministic_starts_at_zero_and_spreads() {
        let mut r = Rng::new(5);
        let pts: Vec<Point3> = (0..10_000)
            .map(|_| [r.uniform() as f32, r.uniform() as f32, r.uniform() as f32])
            .collect();
        let a = farthest_point_sampling(&pts, 50);
        let b = farthest_point_sampling(&pts, 50);
        assert_eq!(a, b);
        assert_eq!(a[0], 0);
        let mut s = a.clone();
        s.sort();
        s.dedup();
        assert_eq!(s.len(), 50);
        // Brute-force check of the second pick: the farthest point from point 0.
        let far = (0..pts.len())
            .max_by(|&i, &j| {
                dist2(pts[i], pts[0])
                    .total_cmp(&dist2(pts[j], pts[0]))
                    .then(j.cmp(&i))
            })
            .unwrap();
        assert_eq!(a[1], far);
    }

    #[test]
    fn tree_and_direct_scans_pick_identical_indices() {
        let mut r = Rng::new(8);
        // Random cube, a regular grid (massive distance ties) and heavy duplication.
        let cube: Vec<Point3> = (0..6000)
            .map(|_| [r.uniform() as f32, r.uniform() as f32, r.uniform() as f32])
            .collect();
        let mut grid = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                for k in 0..15 {
                    grid.push([i as f32 * 0.1, j as f32 * 0.1, k as f32 * 0.1]);
                }
            }
        }
        let mut dup: Vec<Point3> = (0..300)
            .map(|_| [r.uniform() as f32, r.uniform() as f32, 0.0])
            .collect();
        let copy = dup.clone();
        for _ in 0..19 {
            dup.extend_from_slice(&copy);
        }
        for (name, pts) in [("cube", &cube), ("grid", &grid), ("dup", &dup)] {
            for m in [1, 2, 300, 1000, 4000] {
                let a = fps_direct(pts, m);
                let b = fps_tree(pts, m);
                assert_eq!(a, b, "{name} m={m}");
            }
        }
        // All 300 distinct positions come first, then duplicates in index order.
        let all = fps_tree(&dup, dup.len());
        let mut first: Vec<usize> = all[..300].iter().map(|&i| i % 300).collect();
        first.sort();
        first.dedup();
        assert_eq!(first.len(), 300);
        assert_eq!(all, fps_direct(&dup, dup.len()));
    }

    #[test]
    fn fps_clamps_and_handles_duplicates() {
        let pts = vec![[0.0, 0.0, 0.0]; 5];
        assert_eq!(farthest_point_sampling(&pts, 3), vec![0, 1, 2]);
        assert_eq!(farthest_point_sampling(&pts, 10).len(), 5);
        assert!(farthest_point_sampling(&[], 3).is_empty());
    }
}
