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
    keys.sort_unstable();
    for (x, &k) in v.iter_mut().zip(keys.iter()) {
        *x = f64_from_key(k);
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
}
