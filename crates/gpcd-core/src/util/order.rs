//! Sorting floats by integer keys: the same order as `total_cmp`, with integer comparisons
//! (about twice as fast for the short slices of the per-point fits and k-NN selections).

/// The key of `x` whose unsigned order is `f32::total_cmp`'s (negative values, `-0.0`,
/// `+0.0`, positive values, `+∞`, NaN last for a positive NaN).
#[inline(always)]
pub fn f32_key(x: f32) -> u32 {
    let b = x.to_bits();
    if b >> 31 == 1 { !b } else { b | 1 << 31 }
}

/// The inverse of [`f32_key`].
#[inline(always)]
pub fn f32_from_key(k: u32) -> f32 {
    f32::from_bits(if k >> 31 == 1 { k & !(1 << 31) } else { !k })
}

/// The key of `x` whose unsigned order is `f64::total_cmp`'s.
#[inline(always)]
pub fn f64_key(x: f64) -> u64 {
    let b = x.to_bits();
    if b >> 63 == 1 { !b } else { b | 1 << 63 }
}

/// The inverse of [`f64_key`].
#[inline(always)]
pub fn f64_from_key(k: u64) -> f64 {
    f64::from_bits(if k >> 63 == 1 { k & !(1 << 63) } else { !k })
}

/// Slices up to this long are sorted through a key array on the stack.
const STACK_SORT: usize = 128;

/// Sorts `v` in `f64::total_cmp` order (the result of `v.sort_unstable_by(f64::total_cmp)`,
/// bit for bit: equal keys are equal bit patterns).
pub fn sort_f64(v: &mut [f64]) {
    if v.len() > STACK_SORT {
        v.sort_unstable_by(f64::total_cmp);
        return;
    }
    let mut keys = [0u64; STACK_SORT];
    let keys = &mut keys[..v.len()];
    for (k, &x) in keys.iter_mut().zip(v.iter()) {
        *k = f64_key(x);
    }
    sort_u64(keys);
    for (x, &k) in v.iter_mut().zip(keys.iter()) {
        *x = f64_from_key(k);
    }
}

/// Sorts `v` ascending: the result of `v.sort_unstable()`, bit for bit. Slices of 12 to
/// 64 keys (the per-point fits' residuals and the k-NN selections, sorted millions of times)
/// go through an AVX2 sorting network of 16, 32 or 64 keys where the CPU has AVX2
/// ([`sort_path`]); all others, and every slice on other CPUs, through the standard sort.
#[inline]
pub fn sort_u64(v: &mut [u64]) {
    #[cfg(target_arch = "x86_64")]
    if (12..=64).contains(&v.len()) && crate::util::cpu::has_avx2() {
        // SAFETY: AVX2 was detected at run time.
        unsafe {
            match v.len() {
                ..=16 => avx2::sort::<4>(v),
                17..=32 => avx2::sort::<8>(v),
                _ => avx2::sort::<16>(v),
            }
        }
        return;
    }
    v.sort_unstable();
}

/// Which path [`sort_u64`] takes for 12–64 keys on this CPU: `"avx2 bitonic"` or
/// `"standard"`.
pub fn sort_path() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    if crate::util::cpu::has_avx2() {
        return "avx2 bitonic";
    }
    "standard"
}

/// Bitonic sorting networks over 16, 32 or 64 keys held in 4, 8 or 16 AVX2 registers (key
/// `4 r + l` in lane `l` of register `r`). Unsigned keys are compared as signed after
/// flipping their top bit. The per-register steps are written out by a macro, so the
/// network compiles to straight-line code (`sort_speed` example: about 1.7–3× the standard
/// sort at 16–64 keys on an AMD EPYC with AVX2).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    type Regs = [__m256i; 16];

    /// `body` once for each register index `$i` = 0, …, R − 1 as a constant (a loop over the
    /// register pairs was not unrolled and kept the keys on the stack).
    macro_rules! each_register {
        ($i:ident < $r:ident => $body:block) => {
            each_register!(@ $i $r $body 0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15)
        };
        (@ $i:ident $r:ident $body:block $($n:literal)*) => {
            $( {
                const $i: usize = $n;
                if $i < $r $body
            } )*
        };
    }

    /// Lane-wise (min, max) of `a` and `b`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn min_max(a: __m256i, b: __m256i) -> (__m256i, __m256i) {
        let a_greater = _mm256_cmpgt_epi64(a, b);
        (
            _mm256_blendv_epi8(a, b, a_greater),
            _mm256_blendv_epi8(b, a, a_greater),
        )
    }

    /// The lanes of `r` reversed.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn reverse(r: __m256i) -> __m256i {
        _mm256_permute4x64_epi64::<0b00_01_10_11>(r)
    }

    /// Compare-exchange of lane `l` with lane `l ^ D` (D = 1, 2) in every register: the lower
    /// lane keeps the minimum.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn lanes<const D: usize, const R: usize>(r: &mut Regs) {
        each_register!(I < R => {
            let x = r[I];
            let partner = if D == 1 {
                _mm256_shuffle_epi32::<0b01_00_11_10>(x)
            } else {
                _mm256_permute4x64_epi64::<0b01_00_11_10>(x)
            };
            let (lo, hi) = min_max(x, partner);
            r[I] = if D == 1 {
                _mm256_blend_epi32::<0b1100_1100>(lo, hi)
            } else {
                _mm256_blend_epi32::<0b1111_0000>(lo, hi)
            };
        });
    }

    /// The first step of merging blocks of 4 (keys `l` and `3 − l` of every register).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn flip_in_register<const R: usize>(r: &mut Regs) {
        each_register!(I < R => {
            let (lo, hi) = min_max(r[I], reverse(r[I]));
            r[I] = _mm256_blend_epi32::<0b1111_0000>(lo, hi);
        });
    }

    /// Compare-exchange of register `i` with register `i ^ M` (keys `4 M` apart).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn registers<const M: usize, const R: usize>(r: &mut Regs) {
        each_register!(I < R => {
            let j = I ^ M;
            if j > I {
                (r[I], r[j]) = min_max(r[I], r[j]);
            }
        });
    }

    /// The first step of merging blocks of `4 (M + 1)` keys (M = 1, 3, 7, 15): key `e`
    /// against key `e ^ (4 M + 3)`, lane `l` of register `i` against lane `3 − l` of
    /// register `i ^ M`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn flip_registers<const M: usize, const R: usize>(r: &mut Regs) {
        each_register!(I < R => {
            let j = I ^ M;
            if j > I {
                let (lo, hi) = min_max(r[I], reverse(r[j]));
                r[I] = lo;
                r[j] = reverse(hi);
            }
        });
    }

    /// Sorts `v` (at most `4 R` keys, R = 4, 8 or 16 registers), padded with `u64::MAX`.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn sort<const R: usize>(v: &mut [u64]) {
        let n = v.len();
        debug_assert!(n <= 4 * R && R <= 16);
        let mut buf = [u64::MAX; 64];
        buf[..n].copy_from_slice(v);
        let bias = _mm256_set1_epi64x(i64::MIN);
        let mut r: Regs = [_mm256_setzero_si256(); 16];
        each_register!(I < R => {
            // SAFETY: buf holds 64 keys; register I reads keys 4 I .. 4 I + 4.
            let keys = unsafe { _mm256_loadu_si256(buf.as_ptr().add(4 * I).cast()) };
            r[I] = _mm256_xor_si256(keys, bias);
        });
        // Blocks of 2, 4, 8, …, 4 R: each merge starts with a flip, then halves.
        lanes::<1, R>(&mut r);
        flip_in_register::<R>(&mut r);
        lanes::<1, R>(&mut r);
        flip_registers::<1, R>(&mut r);
        lanes::<2, R>(&mut r);
        lanes::<1, R>(&mut r);
        flip_registers::<3, R>(&mut r);
        registers::<1, R>(&mut r);
        lanes::<2, R>(&mut r);
        lanes::<1, R>(&mut r);
        if R >= 8 {
            flip_registers::<7, R>(&mut r);
            registers::<2, R>(&mut r);
            registers::<1, R>(&mut r);
            lanes::<2, R>(&mut r);
            lanes::<1, R>(&mut r);
        }
        if R >= 16 {
            flip_registers::<15, R>(&mut r);
            registers::<4, R>(&mut r);
            registers::<2, R>(&mut r);
            registers::<1, R>(&mut r);
            lanes::<2, R>(&mut r);
            lanes::<1, R>(&mut r);
        }
        each_register!(I < R => {
            let keys = _mm256_xor_si256(r[I], bias);
            // SAFETY: as for the loads.
            unsafe { _mm256_storeu_si256(buf.as_mut_ptr().add(4 * I).cast(), keys) };
        });
        v.copy_from_slice(&buf[..n]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    fn specials32() -> Vec<f32> {
        vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            1e-45,
            -1e-45,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            -f32::NAN,
        ]
    }

    #[test]
    fn keys_order_like_total_cmp_and_round_trip() {
        let mut r = Rng::new(5);
        let mut v32 = specials32();
        v32.extend((0..2000).map(|_| (r.normal() * 10f64.powi(r.below(20) as i32 - 10)) as f32));
        for &a in &v32 {
            assert_eq!(f32_from_key(f32_key(a)).to_bits(), a.to_bits());
            for &b in v32.iter().step_by(37) {
                assert_eq!(f32_key(a).cmp(&f32_key(b)), a.total_cmp(&b), "{a} {b}");
            }
        }
        let v64: Vec<f64> = v32
            .iter()
            .map(|&x| x as f64)
            .chain([f64::MAX, -f64::MAX])
            .collect();
        for &a in &v64 {
            assert_eq!(f64_from_key(f64_key(a)).to_bits(), a.to_bits());
            for &b in v64.iter().step_by(37) {
                assert_eq!(f64_key(a).cmp(&f64_key(b)), a.total_cmp(&b), "{a} {b}");
            }
        }
    }

    #[test]
    fn sort_f64_equals_the_total_cmp_sort_bit_for_bit() {
        let mut r = Rng::new(9);
        for len in [0usize, 1, 2, 5, 16, 64, 127, 128, 129, 500] {
            let mut v: Vec<f64> = (0..len)
                .map(|i| match i % 11 {
                    0 => -0.0,
                    1 => 0.0,
                    2 => f64::NAN,
                    3 => (r.below(4) as f64) - 2.0,
                    _ => r.normal(),
                })
                .collect();
            let mut want = v.clone();
            want.sort_unstable_by(f64::total_cmp);
            sort_f64(&mut v);
            let bits = |s: &[f64]| s.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&v), bits(&want), "len {len}");
        }
    }

    #[test]
    fn sort_u64_equals_sort_unstable_at_every_short_length() {
        // On an AVX2 CPU lengths 12..=64 take the networks; the others (and every length
        // elsewhere) the standard sort, compared here all the same.
        eprintln!("sort_u64 path for 12-64 keys: {}", sort_path());
        let mut r = Rng::new(17);
        for len in 0..=70 {
            for trial in 0..60 {
                let mut v: Vec<u64> = (0..len)
                    .map(|_| match trial % 5 {
                        // Ties, the extremes, and the padding key itself.
                        0 => [0, 1, u64::MAX, 1 << 63, (1 << 63) - 1][r.below(5)],
                        1 => r.below(8) as u64,
                        2 => r.next_u64(),
                        _ => f64_key(r.normal()),
                    })
                    .collect();
                let mut want = v.clone();
                want.sort_unstable();
                sort_u64(&mut v);
                assert_eq!(v, want, "len {len}, trial {trial}");
            }
        }
    }
}
