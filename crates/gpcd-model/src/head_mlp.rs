//! [`HeadMlp`]: a per-point head `F → H → H → 1` (ReLU after both hidden layers), fused.
//!
//! A block of rows goes through all three layers at once, rows across SIMD lanes (AVX-512:
//! 16, AVX2 + FMA: 8), the first hidden layer in a small buffer and the second folded into
//! the output sum, so nothing of size `n × H` is written. Every path computes each sum in
//! the same order with fused multiply-adds (the scalar fallback with `f32::mul_add`), so all
//! paths give bit-identical outputs.

use gpcd_core::error::{Error, Result};
#[cfg(target_arch = "x86_64")]
use gpcd_core::util::cpu::{has_avx2_fma, has_avx512};

/// The instruction path a forward pass ran on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadPath {
    /// AVX-512F, 16 rows per block.
    Avx512,
    /// AVX2 + FMA, 8 rows per block.
    Avx2,
    /// Portable scalar code.
    Scalar,
}

impl HeadPath {
    /// The fastest path this CPU supports (detected at run time).
    pub fn detect() -> HeadPath {
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx512() {
                return HeadPath::Avx512;
            }
            if has_avx2_fma() {
                return HeadPath::Avx2;
            }
        }
        HeadPath::Scalar
    }

    /// Whether this CPU can run the path.
    pub fn available(self) -> bool {
        match self {
            HeadPath::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            HeadPath::Avx512 => has_avx512(),
            #[cfg(target_arch = "x86_64")]
            HeadPath::Avx2 => has_avx2_fma(),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Short name for logs and bench outputs.
    pub fn name(self) -> &'static str {
        match self {
            HeadPath::Avx512 => "avx512",
            HeadPath::Avx2 => "avx2",
            HeadPath::Scalar => "scalar",
        }
    }

    fn lanes(self) -> usize {
        match self {
            HeadPath::Avx512 => 16,
            HeadPath::Avx2 => 8,
            HeadPath::Scalar => 1,
        }
    }
}

/// Weights of a per-point head, packed for the kernel: hidden outputs in groups of
/// [`GROUP`] (zero-padded), each group's weights input-major so the inner loops read them in
/// order.
#[derive(Clone, Debug)]
pub struct HeadMlp {
    n_in: usize,
    hidden: usize,
    /// Hidden width rounded up to a multiple of [`GROUP`].
    padded: usize,
    /// `[group][input][GROUP]`.
    w1: Vec<f32>,
    b1: Vec<f32>,
    /// `[group][hidden input][GROUP]`.
    w2: Vec<f32>,
    b2: Vec<f32>,
    w3: Vec<f32>,
    b3: f32,
}

/// Hidden outputs accumulated at once (independent FMA chains). Padding outputs have zero
/// weights and bias, so they add exactly `0·0` to the output sum.
const GROUP: usize = 8;

/// `w` `(out, n_in)` row-major → `[out / GROUP][n_in][GROUP]`, `out` padded to `padded`.
fn pack(w: &[f32], out: usize, n_in: usize, padded: usize) -> Vec<f32> {
    let mut p = vec![0f32; padded * n_in];
    for g in 0..padded / GROUP {
        for k in 0..n_in {
            for j in 0..GROUP {
                let o = g * GROUP + j;
                if o < out {
                    p[(g * n_in + k) * GROUP + j] = w[o * n_in + k];
                }
            }
        }
    }
    p
}

fn padded_to(v: &[f32], n: usize) -> Vec<f32> {
    let mut p = v.to_vec();
    p.resize(n, 0.0);
    p
}

impl HeadMlp {
    /// A head from its layers: `w1 (H, F)`, `b1 (H)`, `w2 (H, H)`, `b2 (H)`, `w3 (1, H)`,
    /// `b3 (1)`.
    pub fn new(
        n_in: usize,
        hidden: usize,
        (w1, b1): (&[f32], &[f32]),
        (w2, b2): (&[f32], &[f32]),
        (w3, b3): (&[f32], &[f32]),
    ) -> Result<HeadMlp> {
        let ok = n_in > 0
            && hidden > 0
            && w1.len() == hidden * n_in
            && b1.len() == hidden
            && w2.len() == hidden * hidden
            && b2.len() == hidden
            && w3.len() == hidden
            && b3.len() == 1;
        if !ok {
            return Err(Error::invalid(
                "head weights",
                format!("shapes do not match a {n_in} → {hidden} → {hidden} → 1 head"),
            ));
        }
        let padded = hidden.div_ceil(GROUP) * GROUP;
        Ok(HeadMlp {
            n_in,
            hidden,
            padded,
            w1: pack(w1, hidden, n_in, padded),
            b1: padded_to(b1, padded),
            w2: pack(w2, hidden, hidden, padded),
            b2: padded_to(b2, padded),
            w3: padded_to(w3, padded),
            b3: b3[0],
        })
    }

    /// Input features per row.
    pub fn n_in(&self) -> usize {
        self.n_in
    }

    /// One output per row of `x` (`rows × n_in`, row-major) into `out` (`rows`), on the
    /// detected path; returns the path.
    pub fn forward(&self, x: &[f32], out: &mut [f32]) -> HeadPath {
        let path = HeadPath::detect();
        self.forward_on(path, x, out);
        path
    }

    /// [`HeadMlp::forward`] on a chosen path (the scalar one where `path` is not available).
    pub fn forward_on(&self, path: HeadPath, x: &[f32], out: &mut [f32]) {
        assert_eq!(x.len(), out.len() * self.n_in, "head input shape");
        let path = if path.available() {
            path
        } else {
            HeadPath::Scalar
        };
        let w = path.lanes();
        let mut xt = vec![0f32; self.n_in * w];
        let mut h1 = vec![0f32; self.padded * w];
        for (xb, yb) in x.chunks(w * self.n_in).zip(out.chunks_mut(w)) {
            let rows = yb.len();
            for (l, row) in xb.chunks_exact(self.n_in).enumerate() {
                for (k, v) in row.iter().enumerate() {
                    xt[k * w + l] = *v;
                }
            }
            for l in rows..w {
                for k in 0..self.n_in {
                    xt[k * w + l] = 0.0;
                }
            }
            let mut y = [0f32; 16];
            match path {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `available()` checked the CPU features above.
                HeadPath::Avx512 => unsafe { self.block_avx512(&xt, &mut h1, &mut y) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above.
                HeadPath::Avx2 => unsafe { self.block_avx2(&xt, &mut h1, &mut y) },
                _ => self.block_scalar(&xt, &mut h1, &mut y),
            }
            yb.copy_from_slice(&y[..rows]);
        }
    }

    /// One row (`xt`: `n_in`), the same sums in the same order as [`HeadMlp::block`].
    fn block_scalar(&self, xt: &[f32], h1: &mut [f32], y: &mut [f32; 16]) {
        let (f, h) = (self.n_in, self.hidden);
        for (g, (w, b)) in self
            .w1
            .chunks_exact(f * GROUP)
            .zip(self.b1.chunks_exact(GROUP))
            .enumerate()
        {
            let mut a: [f32; GROUP] = b.try_into().expect("group");
            for (k, wk) in w.chunks_exact(GROUP).enumerate() {
                for j in 0..GROUP {
                    a[j] = wk[j].mul_add(xt[k], a[j]);
                }
            }
            for j in 0..GROUP {
                h1[g * GROUP + j] = a[j].max(0.0);
            }
        }
        let mut acc = self.b3;
        for ((w, b), w3) in self
            .w2
            .chunks_exact(h * GROUP)
            .zip(self.b2.chunks_exact(GROUP))
            .zip(self.w3.chunks_exact(GROUP))
        {
            let mut a: [f32; GROUP] = b.try_into().expect("group");
            for (m, wm) in w.chunks_exact(GROUP).enumerate() {
                for j in 0..GROUP {
                    a[j] = wm[j].mul_add(h1[m], a[j]);
                }
            }
            for j in 0..GROUP {
                acc = w3[j].mul_add(a[j].max(0.0), acc);
            }
        }
        y[0] = acc;
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn block_avx512(&self, xt: &[f32], h1: &mut [f32], y: &mut [f32; 16]) {
        // SAFETY: AVX-512F enabled on this function; the caller checked the CPU.
        unsafe { self.block::<crate::lanes::Avx512>(xt, h1, y) }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block_avx2(&self, xt: &[f32], h1: &mut [f32], y: &mut [f32; 16]) {
        // SAFETY: AVX2 + FMA enabled on this function; the caller checked the CPU.
        unsafe { self.block::<crate::lanes::Avx2>(xt, h1, y) }
    }

    /// One block of `L::W` rows: `xt` is `n_in × W` (feature-major), `h1` `padded × W`.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn block<L: crate::lanes::Lanes>(&self, xt: &[f32], h1: &mut [f32], y: &mut [f32; 16]) {
        let (f, h, w) = (self.n_in, self.hidden, L::W);
        let groups = self.padded / GROUP;
        assert!(xt.len() >= f * w && h1.len() >= self.padded * w);
        assert!(self.w1.len() == groups * f * GROUP && self.w2.len() == groups * h * GROUP);
        // SAFETY: every pointer stays inside `xt` (f·W), `h1` (padded·W) or the packed
        // weights (sizes asserted above); the lane operations need the target features the
        // callers enable.
        unsafe {
            let zero = L::zero();
            let (xp, hp) = (xt.as_ptr(), h1.as_mut_ptr());
            let mut wp = self.w1.as_ptr();
            for g in 0..groups {
                let b = self.b1.as_ptr().add(g * GROUP);
                let mut a = [zero; GROUP];
                for (j, aj) in a.iter_mut().enumerate() {
                    *aj = L::splat(*b.add(j));
                }
                for k in 0..f {
                    let xv = L::load(xp.add(k * w));
                    for (j, aj) in a.iter_mut().enumerate() {
                        *aj = L::fmadd(L::splat(*wp.add(j)), xv, *aj);
                    }
                    wp = wp.add(GROUP);
                }
                for (j, aj) in a.iter().enumerate() {
                    L::store_to(L::max(*aj, zero), hp.add((g * GROUP + j) * w));
                }
            }
            let hp = h1.as_ptr();
            let mut acc = L::splat(self.b3);
            let mut wp = self.w2.as_ptr();
            for g in 0..groups {
                let b = self.b2.as_ptr().add(g * GROUP);
                let mut a = [zero; GROUP];
                for (j, aj) in a.iter_mut().enumerate() {
                    *aj = L::splat(*b.add(j));
                }
                for m in 0..h {
                    let hv = L::load(hp.add(m * w));
                    for (j, aj) in a.iter_mut().enumerate() {
                        *aj = L::fmadd(L::splat(*wp.add(j)), hv, *aj);
                    }
                    wp = wp.add(GROUP);
                }
                let w3 = self.w3.as_ptr().add(g * GROUP);
                for (j, aj) in a.iter().enumerate() {
                    acc = L::fmadd(L::splat(*w3.add(j)), L::max(*aj, zero), acc);
                }
            }
            L::store(acc, y);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head(n_in: usize, hidden: usize, seed: u64) -> HeadMlp {
        let mut s = seed;
        let mut r = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    s = s
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.8
                })
                .collect()
        };
        let (w1, b1, w2, b2, w3, b3) = (
            r(hidden * n_in),
            r(hidden),
            r(hidden * hidden),
            r(hidden),
            r(hidden),
            r(1),
        );
        HeadMlp::new(n_in, hidden, (&w1, &b1), (&w2, &b2), (&w3, &b3)).unwrap()
    }

    /// Weight `(o, k)` of a packed layer.
    fn at(p: &[f32], n_in: usize, o: usize, k: usize) -> f32 {
        p[((o / GROUP) * n_in + k) * GROUP + o % GROUP]
    }

    /// Plain f64 reference of the same head.
    fn reference(m: &HeadMlp, x: &[f32]) -> f64 {
        let (f, h) = (m.n_in, m.hidden);
        let h1: Vec<f64> = (0..h)
            .map(|o| {
                let s: f64 = (0..f)
                    .map(|k| at(&m.w1, f, o, k) as f64 * x[k] as f64)
                    .sum();
                (s + m.b1[o] as f64).max(0.0)
            })
            .collect();
        let mut y = m.b3 as f64;
        for o in 0..h {
            let s: f64 = (0..h).map(|j| at(&m.w2, h, o, j) as f64 * h1[j]).sum();
            y += m.w3[o] as f64 * (s + m.b2[o] as f64).max(0.0);
        }
        y
    }

    #[test]
    fn every_path_matches_the_reference_and_each_other() {
        // Odd sizes: a hidden width not a multiple of the group, rows not a multiple of lanes.
        for (n_in, hidden, rows) in [(20, 32, 37), (3, 7, 5), (20, 6, 16), (1, 1, 1)] {
            let m = head(n_in, hidden, (n_in * 31 + hidden) as u64);
            let x: Vec<f32> = (0..rows * n_in)
                .map(|i| ((i * 7919 % 113) as f32 / 50.0) - 1.1)
                .collect();
            let mut scalar = vec![0f32; rows];
            m.forward_on(HeadPath::Scalar, &x, &mut scalar);
            for (r, y) in scalar.iter().enumerate() {
                let want = reference(&m, &x[r * n_in..(r + 1) * n_in]);
                assert!(
                    (*y as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()),
                    "row {r}: {y} vs {want}"
                );
            }
            for path in [HeadPath::Avx512, HeadPath::Avx2] {
                if !path.available() {
                    eprintln!("SKIP {}: not on this CPU", path.name());
                    continue;
                }
                let mut y = vec![0f32; rows];
                m.forward_on(path, &x, &mut y);
                assert_eq!(y, scalar, "{} differs from scalar", path.name());
            }
        }
    }

    #[test]
    fn refuses_mismatched_shapes() {
        let w = vec![0f32; 6];
        assert!(HeadMlp::new(3, 2, (&w, &w[..2]), (&w[..4], &w[..2]), (&w[..2], &w[..1])).is_ok());
        assert!(
            HeadMlp::new(
                3,
                2,
                (&w[..5], &w[..2]),
                (&w[..4], &w[..2]),
                (&w[..2], &w[..1])
            )
            .is_err()
        );
    }
}
