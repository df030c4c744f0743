//! Exact brute-force k-nearest neighbours in any dimension (feature space or xyz).
//!
//! The Score backbone builds its EdgeConv graphs in a 24-d *feature* space (a k-d tree is the
//! wrong tool there) and, at every denoising step, needs the 4 nearest *current* points of
//! each original point of a ~1000-point patch. Both are small dense problems where a SIMD scan
//! over all candidates is fastest and reproduces the reference semantics exactly: squared
//! Euclidean distance summed over dimensions in order, results ascending, ties broken by the
//! lower candidate index. (Spatial kNN over whole clouds stays with `geometry::knn`.)

#[cfg(target_arch = "x86_64")]
use crate::lanes::{Avx2, Avx512, Lanes};
use gpcd_core::util::cpu::{has_avx2_fma, has_avx512};
use rayon::prelude::*;

/// Candidates transposed for the scan: `dim` rows of `n_pad` values (padding = +∞ distance).
pub struct Soa {
    dim: usize,
    n: usize,
    n_pad: usize,
    data: Vec<f32>,
}

impl Soa {
    /// Transposes `points` (rows of `dim` values) for scanning.
    pub fn new(points: &[f32], dim: usize) -> Soa {
        let n = points.len() / dim;
        let n_pad = n.div_ceil(16) * 16;
        let mut data = vec![f32::INFINITY; dim * n_pad];
        for i in 0..n {
            for c in 0..dim {
                data[c * n_pad + i] = points[i * dim + c];
            }
        }
        Soa {
            dim,
            n,
            n_pad,
            data,
        }
    }

    /// Number of candidates.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when there are no candidates.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The `out.len()` nearest candidates of `q` (ascending, ties: lower index), written to
    /// `out`; short results repeat the last neighbour. `scratch` must have `out.len()` slots.
    pub fn knn_into(&self, q: &[f32], out: &mut [u32], scratch: &mut [f32]) {
        let k = out.len();
        if k == 0 || self.n == 0 {
            out.fill(0);
            return;
        }
        let mut top = TopK {
            d: scratch,
            i: out,
            len: 0,
        };
        self.scan(q, &mut top);
        let found = top.len;
        for j in found..k {
            out[j] = out[found - 1];
        }
    }

    fn scan(&self, q: &[f32], top: &mut TopK<'_>) {
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx512() {
                // SAFETY: AVX-512F detected at run time.
                unsafe { scan_avx512(self, q, top) };
                return;
            }
            if has_avx2_fma() {
                // SAFETY: AVX2 and FMA detected at run time.
                unsafe { scan_avx2(self, q, top) };
                return;
            }
        }
        scan_scalar(self, q, top);
    }
}

/// A sorted top-k list (ascending distance, then index).
struct TopK<'a> {
    d: &'a mut [f32],
    i: &'a mut [u32],
    len: usize,
}

impl TopK<'_> {
    #[inline]
    fn worst(&self) -> f32 {
        if self.len < self.d.len() {
            f32::INFINITY
        } else {
            self.d[self.len - 1]
        }
    }

    /// Inserts a candidate scanned in increasing index order (so equal distances keep the
    /// earlier index first). Only called when `dist < worst()`, or while not yet full.
    #[inline]
    fn push(&mut self, dist: f32, idx: u32) {
        let k = self.d.len();
        let mut pos = self.len.min(k - 1);
        if self.len < k {
            self.len += 1;
        }
        // Shift larger entries right (strictly larger: ties stay in front of the newcomer).
        while pos > 0 && self.d[pos - 1] > dist {
            self.d[pos] = self.d[pos - 1];
            self.i[pos] = self.i[pos - 1];
            pos -= 1;
        }
        self.d[pos] = dist;
        self.i[pos] = idx;
    }
}

/// For every query row (`dim` values each), the `k` nearest candidate rows by squared
/// Euclidean distance, ascending (ties: lower index first).
///
/// Returns `queries.len() / dim` rows of `k` indices into `cands`. When `skip_first` is set,
/// `k + 1` neighbours are found and the first dropped (the "self excluded" convention when
/// queries and candidates are the same set). Rows with fewer than `k` candidates available
/// repeat their last neighbour. Runs in parallel over queries.
pub fn knn_brute(
    queries: &[f32],
    cands: &[f32],
    dim: usize,
    k: usize,
    skip_first: bool,
) -> Vec<u32> {
    assert!(dim > 0 && queries.len().is_multiple_of(dim) && cands.len().is_multiple_of(dim));
    let nq = queries.len() / dim;
    let mut out = vec![0u32; nq * k];
    let soa = Soa::new(cands, dim);
    if k == 0 || soa.n == 0 {
        return out;
    }
    let ask = k + usize::from(skip_first);
    const CHUNK: usize = 32;
    out.par_chunks_mut(CHUNK * k)
        .enumerate()
        .for_each(|(ci, rows)| {
            let mut d = vec![0f32; ask];
            let mut ix = vec![0u32; ask];
            for (r, row) in rows.chunks_mut(k).enumerate() {
                let qi = ci * CHUNK + r;
                let q = &queries[qi * dim..(qi + 1) * dim];
                let mut top = TopK {
                    d: &mut d,
                    i: &mut ix,
                    len: 0,
                };
                soa.scan(q, &mut top);
                let found = top.len;
                let start = usize::from(skip_first).min(found.saturating_sub(1));
                for (j, slot) in row.iter_mut().enumerate() {
                    *slot = ix[(start + j).min(found - 1)];
                }
            }
        });
    out
}

fn scan_scalar(soa: &Soa, q: &[f32], top: &mut TopK<'_>) {
    for j in 0..soa.n {
        let mut s = 0.0f32;
        for c in 0..soa.dim {
            let diff = soa.data[c * soa.n_pad + j] - q[c];
            s = diff.mul_add(diff, s);
        }
        if s < top.worst() {
            top.push(s, j as u32);
        }
    }
}

/// The SIMD scan for any [`Lanes`] width: distances of 4 × `W` candidates at a time (four
/// independent FMA chains, each summing the dimensions in order, so the result is
/// bit-identical to [`scan_scalar`]); candidates below the running k-th distance are
/// inserted in index order. Callers enable the width's target features.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn scan_lanes<L: Lanes>(soa: &Soa, q: &[f32], top: &mut TopK<'_>) {
    const B: usize = 4;
    let mut thr = top.worst();
    let base = soa.data.as_ptr();
    let n_pad = soa.n_pad;
    let mut lanes = [0f32; 16];
    let mut b = 0;
    while b < n_pad {
        let blocks = ((n_pad - b) / L::W).min(B);
        // SAFETY (all intrinsics below): the caller enabled L's target features.
        let mut acc = [unsafe { L::zero() }; B];
        for c in 0..soa.dim {
            let qc = unsafe { L::splat(q[c]) };
            for (t, a) in acc.iter_mut().enumerate().take(blocks) {
                // SAFETY: b + W·blocks ≤ n_pad (a multiple of 16 ≥ W) and c < dim, so the
                // W values read lie inside row c of the SoA buffer.
                let x = unsafe { L::load(base.add(c * n_pad + b + L::W * t)) };
                let d = unsafe { L::sub(x, qc) };
                *a = unsafe { L::fmadd(d, d, *a) };
            }
        }
        for (t, a) in acc.iter().enumerate().take(blocks) {
            let mut mask = unsafe { L::below(*a, L::splat(thr)) };
            if mask != 0 {
                unsafe { L::store(*a, &mut lanes) };
                while mask != 0 {
                    let l = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    let j = b + L::W * t + l;
                    if j < soa.n && lanes[l] < thr {
                        top.push(lanes[l], j as u32);
                        thr = top.worst();
                    }
                }
            }
        }
        b += L::W * blocks;
    }
}

/// [`scan_lanes`] with 8 lanes. Without it, `f32::mul_add` on a CPU lacking AVX-512 compiles
/// to a libm call per term.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scan_avx2(soa: &Soa, q: &[f32], top: &mut TopK<'_>) {
    // SAFETY: AVX2 and FMA are enabled here.
    unsafe { scan_lanes::<Avx2>(soa, q, top) }
}

/// [`scan_lanes`] with 16 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn scan_avx512(soa: &Soa, q: &[f32], top: &mut TopK<'_>) {
    // SAFETY: AVX-512F is enabled here.
    unsafe { scan_lanes::<Avx512>(soa, q, top) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn brute(q: &[f32], c: &[f32], dim: usize, k: usize, skip: bool) -> Vec<u32> {
        let nq = q.len() / dim;
        let nc = c.len() / dim;
        let mut out = Vec::new();
        for i in 0..nq {
            let mut d: Vec<(f32, u32)> = (0..nc)
                .map(|j| {
                    let mut s = 0.0f32;
                    for a in 0..dim {
                        let diff = c[j * dim + a] - q[i * dim + a];
                        s = diff.mul_add(diff, s);
                    }
                    (s, j as u32)
                })
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let s = usize::from(skip);
            out.extend(d[s..s + k].iter().map(|x| x.1));
        }
        out
    }

    #[test]
    fn matches_sorting_reference_in_3d_and_24d() {
        let mut r = Rng::new(2);
        for &(dim, nq, nc, k, skip) in &[
            (3, 100, 257, 4, false),
            (24, 130, 130, 16, true),
            (24, 40, 17, 16, false),
        ] {
            let c: Vec<f32> = (0..nc * dim).map(|_| r.range(-1.0, 1.0) as f32).collect();
            let q: Vec<f32> = if skip {
                c.clone()
            } else {
                (0..nq * dim).map(|_| r.range(-1.0, 1.0) as f32).collect()
            };
            let got = knn_brute(&q, &c, dim, k, skip);
            assert_eq!(got, brute(&q, &c, dim, k, skip), "dim {dim} k {k}");
        }
    }

    #[test]
    fn every_simd_scan_this_cpu_has_matches_the_scalar_one_bit_for_bit() {
        let mut r = Rng::new(9);
        for &(dim, n, k) in &[(3, 1000, 4), (24, 333, 17), (3, 7, 4), (24, 40, 40)] {
            let c: Vec<f32> = (0..n * dim).map(|_| r.range(-1.0, 1.0) as f32).collect();
            let soa = Soa::new(&c, dim);
            let run = |scan: &dyn Fn(&Soa, &[f32], &mut TopK<'_>)| {
                let mut all = Vec::new();
                for qi in 0..n.min(50) {
                    let (mut d, mut i) = (vec![0f32; k], vec![0u32; k]);
                    let mut top = TopK {
                        d: &mut d,
                        i: &mut i,
                        len: 0,
                    };
                    scan(&soa, &c[qi * dim..(qi + 1) * dim], &mut top);
                    let len = top.len;
                    all.push((d[..len].iter().map(|v| v.to_bits()).collect::<Vec<_>>(), i));
                }
                all
            };
            let reference = run(&|s, q, t| scan_scalar(s, q, t));
            #[cfg(target_arch = "x86_64")]
            {
                if has_avx2_fma() {
                    // SAFETY: detected above.
                    let got = run(&|s, q, t| unsafe { scan_avx2(s, q, t) });
                    assert_eq!(got, reference, "avx2, dim {dim}");
                }
                if has_avx512() {
                    // SAFETY: detected above.
                    let got = run(&|s, q, t| unsafe { scan_avx512(s, q, t) });
                    assert_eq!(got, reference, "avx512, dim {dim}");
                }
            }
        }
    }

    #[test]
    fn many_ties_match_the_reference() {
        // Coordinates on a coarse lattice: most distances tie; order must be (dist, index).
        let mut r = Rng::new(4);
        for &(dim, n, k) in &[(3, 700, 17), (24, 300, 17), (3, 500, 4)] {
            let c: Vec<f32> = (0..n * dim).map(|_| (r.below(3) as f32) * 0.5).collect();
            let got = knn_brute(&c, &c, dim, k, true);
            assert_eq!(got, brute(&c, &c, dim, k, true), "dim {dim} k {k}");
        }
    }

    #[test]
    fn ties_go_to_the_lower_index_and_short_rows_repeat() {
        // Four equidistant candidates around the query.
        let c = [
            1.0f32, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0,
        ];
        let q = [0.0f32, 0.0, 0.0];
        assert_eq!(knn_brute(&q, &c, 3, 2, false), vec![0, 1]);
        assert_eq!(knn_brute(&q, &c, 3, 6, false), vec![0, 1, 2, 3, 3, 3]);
        assert_eq!(knn_brute(&q, &[], 3, 2, false), vec![0, 0]);
    }
}
