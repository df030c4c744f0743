//! Farthest point sampling (deterministic: starts at index 0, ties go to the lowest index).

use crate::geometry::{Point3, dist2};
use rayon::prelude::*;

/// Indices of `m` points chosen by farthest point sampling, starting at index 0.
///
/// Each next point maximises the squared distance to the already chosen set; ties pick the
/// lowest index. `m` is clamped to `points.len()`. Cost O(N·m), parallel over N.
pub fn farthest_point_sampling(points: &[Point3], m: usize) -> Vec<usize> {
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
    fn fps_clamps_and_handles_duplicates() {
        let pts = vec![[0.0, 0.0, 0.0]; 5];
        assert_eq!(farthest_point_sampling(&pts, 3), vec![0, 1, 2]);
        assert_eq!(farthest_point_sampling(&pts, 10).len(), 5);
        assert!(farthest_point_sampling(&[], 3).is_empty());
    }
}
