//! Small fused element-wise row operations of the backbones (AVX-512 with a scalar
//! fallback). Row lengths are multiples of 16 in the fast path; any length works.

#[cfg(target_arch = "x86_64")]
use gpcd_core::util::cpu::has_avx512;

/// `net ← (net if accumulate else 0) + add + Σ_a w[a·n + c]·x[a]`, then
/// `u ← relu(scale ⊙ net + shift)`; all slices of length `n = net.len()` (`w`: `3n`).
#[inline]
pub fn residual_bn_relu(
    net: &mut [f32],
    u: &mut [f32],
    add: &[f32],
    w: &[f32],
    x: [f32; 3],
    scale: &[f32],
    shift: &[f32],
    accumulate: bool,
) {
    let n = net.len();
    assert!(
        u.len() == n && add.len() == n && w.len() == 3 * n && scale.len() == n && shift.len() == n
    );
    #[cfg(target_arch = "x86_64")]
    {
        if n.is_multiple_of(16) && has_avx512() {
            // SAFETY: AVX-512F present; all lengths checked above.
            unsafe { residual_avx512(net, u, add, w, x, scale, shift, accumulate) };
            return;
        }
    }
    for c in 0..n {
        let base = if accumulate { net[c] } else { 0.0 };
        let v = base + add[c] + w[c] * x[0] + w[n + c] * x[1] + w[2 * n + c] * x[2];
        net[c] = v;
        u[c] = (scale[c] * v + shift[c]).max(0.0);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn residual_avx512(
    net: &mut [f32],
    u: &mut [f32],
    add: &[f32],
    w: &[f32],
    x: [f32; 3],
    scale: &[f32],
    shift: &[f32],
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    let n = net.len();
    let (x0, x1, x2) = (
        _mm512_set1_ps(x[0]),
        _mm512_set1_ps(x[1]),
        _mm512_set1_ps(x[2]),
    );
    let zero = _mm512_setzero_ps();
    let mut c = 0;
    // SAFETY (all loads/stores): c + 16 ≤ n and every slice has length n (w: 3n).
    while c < n {
        unsafe {
            let mut v = _mm512_loadu_ps(add.as_ptr().add(c));
            if accumulate {
                v = _mm512_add_ps(v, _mm512_loadu_ps(net.as_ptr().add(c)));
            }
            v = _mm512_fmadd_ps(_mm512_loadu_ps(w.as_ptr().add(c)), x0, v);
            v = _mm512_fmadd_ps(_mm512_loadu_ps(w.as_ptr().add(n + c)), x1, v);
            v = _mm512_fmadd_ps(_mm512_loadu_ps(w.as_ptr().add(2 * n + c)), x2, v);
            _mm512_storeu_ps(net.as_mut_ptr().add(c), v);
            let y = _mm512_fmadd_ps(
                _mm512_loadu_ps(scale.as_ptr().add(c)),
                v,
                _mm512_loadu_ps(shift.as_ptr().add(c)),
            );
            _mm512_storeu_ps(u.as_mut_ptr().add(c), _mm512_max_ps(y, zero));
        }
        c += 16;
    }
}

/// `dst ← relu(g + Σ_a w[a·n + c]·d[a])` (length `n = dst.len()`, `w`: `3n`).
#[inline]
pub fn lift_relu(dst: &mut [f32], g: &[f32], w: &[f32], d: [f32; 3]) {
    let n = dst.len();
    assert!(g.len() == n && w.len() == 3 * n);
    #[cfg(target_arch = "x86_64")]
    {
        if n.is_multiple_of(16) && has_avx512() {
            // SAFETY: AVX-512F present; lengths checked above.
            unsafe { lift_relu_avx512(dst, g, w, d) };
            return;
        }
    }
    for c in 0..n {
        dst[c] = (g[c] + w[c] * d[0] + w[n + c] * d[1] + w[2 * n + c] * d[2]).max(0.0);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn lift_relu_avx512(dst: &mut [f32], g: &[f32], w: &[f32], d: [f32; 3]) {
    use std::arch::x86_64::*;
    let n = dst.len();
    let (d0, d1, d2) = (
        _mm512_set1_ps(d[0]),
        _mm512_set1_ps(d[1]),
        _mm512_set1_ps(d[2]),
    );
    let zero = _mm512_setzero_ps();
    let mut c = 0;
    while c < n {
        // SAFETY: c + 16 ≤ n for every slice (w: 3n).
        unsafe {
            let mut v = _mm512_loadu_ps(g.as_ptr().add(c));
            v = _mm512_fmadd_ps(_mm512_loadu_ps(w.as_ptr().add(c)), d0, v);
            v = _mm512_fmadd_ps(_mm512_loadu_ps(w.as_ptr().add(n + c)), d1, v);
            v = _mm512_fmadd_ps(_mm512_loadu_ps(w.as_ptr().add(2 * n + c)), d2, v);
            _mm512_storeu_ps(dst.as_mut_ptr().add(c), _mm512_max_ps(v, zero));
        }
        c += 16;
    }
}

/// `dst ← dst + a · src`.
#[inline]
pub fn axpy(dst: &mut [f32], a: f32, src: &[f32]) {
    assert_eq!(dst.len(), src.len());
    for (d, s) in dst.iter_mut().zip(src) {
        *d += a * s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simd_and_scalar_agree() {
        let n = 48;
        let f = |i: usize| ((i * 37 % 11) as f32 - 5.0) * 0.1;
        let add: Vec<f32> = (0..n).map(f).collect();
        let w: Vec<f32> = (0..3 * n).map(|i| f(i + 3)).collect();
        let sc: Vec<f32> = (0..n).map(|i| f(i + 7)).collect();
        let sh: Vec<f32> = (0..n).map(|i| f(i + 9)).collect();
        let x = [0.3, -0.7, 1.1];
        for acc in [false, true] {
            let mut net = vec![0.5f32; n];
            let mut u = vec![0f32; n];
            residual_bn_relu(&mut net, &mut u, &add, &w, x, &sc, &sh, acc);
            for c in 0..n {
                let base = if acc { 0.5 } else { 0.0 };
                let v = base + add[c] + w[c] * x[0] + w[n + c] * x[1] + w[2 * n + c] * x[2];
                assert!((net[c] - v).abs() < 1e-6);
                assert!((u[c] - (sc[c] * v + sh[c]).max(0.0)).abs() < 1e-6);
            }
            // Odd length takes the scalar path.
            let mut net2 = vec![0.5f32; 5];
            let mut u2 = vec![0f32; 5];
            residual_bn_relu(
                &mut net2,
                &mut u2,
                &add[..5],
                &[&w[..5], &w[n..n + 5], &w[2 * n..2 * n + 5]].concat(),
                x,
                &sc[..5],
                &sh[..5],
                acc,
            );
            assert!((net2[2] - net[2]).abs() < 1e-6);
        }
        let mut d = vec![0f32; n];
        lift_relu(&mut d, &add, &w, x);
        for c in 0..n {
            let v = (add[c] + w[c] * x[0] + w[n + c] * x[1] + w[2 * n + c] * x[2]).max(0.0);
            assert!((d[c] - v).abs() < 1e-6);
        }
    }
}
