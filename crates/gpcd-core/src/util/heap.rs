//! An indexed binary max-heap with decrease-key, for greedy selections that repeatedly take
//! the current maximum while lowering the keys of other items (weighted sample elimination,
//! farthest point sampling).

/// A max-heap over item ids `0..n` keyed by f64. Ties pop the lowest id first, so every
/// selection built on it is deterministic.
#[derive(Clone, Debug)]
pub struct IndexedMaxHeap {
    key: Vec<f64>,
    heap: Vec<u32>,
    /// Position of each id in `heap`; `u32::MAX` once popped.
    pos: Vec<u32>,
}

impl IndexedMaxHeap {
    /// A heap holding every id `0..keys.len()` (fewer than 2³² items).
    pub fn new(keys: Vec<f64>) -> Self {
        let n = keys.len();
        debug_assert!(n < u32::MAX as usize);
        let mut h = IndexedMaxHeap {
            key: keys,
            heap: (0..n as u32).collect(),
            pos: (0..n as u32).collect(),
        };
        for i in (0..n / 2).rev() {
            h.sift_down(i);
        }
        h
    }

    /// Items still in the heap.
    pub fn len(&self) -> usize {
        self.heap.len()
    }

    /// True when every item has been popped.
    pub fn is_empty(&self) -> bool {
        self.heap.is_empty()
    }

    /// The current key of `id` (its last key once popped).
    #[inline]
    pub fn key(&self, id: usize) -> f64 {
        self.key[id]
    }

    /// True while `id` has not been popped.
    #[inline]
    pub fn contains(&self, id: usize) -> bool {
        self.pos[id] != u32::MAX
    }

    /// True when heap slot `a` should be above slot `b`.
    #[inline]
    fn above(&self, a: usize, b: usize) -> bool {
        let (ia, ib) = (self.heap[a] as usize, self.heap[b] as usize);
        let (ka, kb) = (self.key[ia], self.key[ib]);
        ka > kb || (ka == kb && ia < ib)
    }

    #[inline]
    fn swap(&mut self, a: usize, b: usize) {
        self.heap.swap(a, b);
        self.pos[self.heap[a] as usize] = a as u32;
        self.pos[self.heap[b] as usize] = b as u32;
    }

    fn sift_down(&mut self, mut i: usize) {
        let n = self.heap.len();
        loop {
            let l = 2 * i + 1;
            if l >= n {
                return;
            }
            let mut c = l;
            if l + 1 < n && self.above(l + 1, l) {
                c = l + 1;
            }
            if self.above(c, i) {
                self.swap(c, i);
                i = c;
            } else {
                return;
            }
        }
    }

    /// Removes and returns the id with the largest key (lowest id among equal keys).
    pub fn pop(&mut self) -> Option<usize> {
        let top = *self.heap.first()? as usize;
        let last = self.heap.len() - 1;
        self.swap(0, last);
        self.heap.pop();
        self.pos[top] = u32::MAX;
        if !self.heap.is_empty() {
            self.sift_down(0);
        }
        Some(top)
    }

    /// Lowers the key of a live id to `key` (which must not exceed its current key) and
    /// restores the heap order. Popped ids are ignored.
    pub fn lower(&mut self, id: usize, key: f64) {
        let p = self.pos[id];
        if p == u32::MAX {
            return;
        }
        debug_assert!(
            key.is_nan() || key <= self.key[id],
            "lower() may not raise a key"
        );
        self.key[id] = key;
        self.sift_down(p as usize);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    #[test]
    fn pops_the_current_maximum_after_updates() {
        let mut r = Rng::new(4);
        let keys: Vec<f64> = (0..500).map(|_| (r.uniform() * 20.0).floor()).collect();
        let mut h = IndexedMaxHeap::new(keys.clone());
        let mut cur = keys.clone();
        for i in (0..500).step_by(7) {
            h.lower(i, cur[i] - 5.0);
            cur[i] -= 5.0;
        }
        let mut alive = vec![true; 500];
        let mut popped = 0;
        while let Some(i) = h.pop() {
            // Largest key, ties to the lowest id (keys are small integers: many ties).
            let best = (0..500)
                .filter(|&j| alive[j])
                .max_by(|&a, &b| cur[a].total_cmp(&cur[b]).then(b.cmp(&a)))
                .unwrap();
            assert_eq!(i, best);
            assert!(!h.contains(i));
            alive[i] = false;
            popped += 1;
            // Lower a few live keys between pops.
            if popped % 3 == 0 {
                for j in (popped..500).step_by(41) {
                    if alive[j] {
                        h.lower(j, cur[j] - 1.0);
                        cur[j] -= 1.0;
                    }
                }
            }
        }
        assert_eq!(popped, 500);
        assert!(h.is_empty());
    }
}
