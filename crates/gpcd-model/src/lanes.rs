//! One SIMD register width as a type, so a kernel is written once and instantiated for
//! AVX2 (8 f32 lanes) and AVX-512 (16 lanes).
//!
//! Every method is `#[inline(always)]` and carries no target feature itself: a generic
//! kernel marked `#[inline(always)]`, called from a `#[target_feature]` function, becomes one
//! loop of the width's instructions there (checked in the disassembly of
//! [`crate::dense_knn`]'s scans). Calling the methods anywhere else is unsound on a
//! CPU without the width's features, hence `unsafe`.
#![cfg(target_arch = "x86_64")]

use std::arch::x86_64::*;

/// A SIMD register of `W` f32 lanes and the operations the kernels use.
///
/// # Safety
/// Callers must run on a CPU with the implementing width's target features (see each type)
/// and call from code compiled with them enabled. That is the safety contract of every
/// method below as well.
#[allow(clippy::missing_safety_doc)]
pub unsafe trait Lanes {
    /// f32 lanes per register.
    const W: usize;
    /// The register.
    type V: Copy;
    /// All lanes 0.
    unsafe fn zero() -> Self::V;
    /// All lanes `x`.
    unsafe fn splat(x: f32) -> Self::V;
    /// `W` values from `p` (unaligned).
    unsafe fn load(p: *const f32) -> Self::V;
    /// The lanes into the first `W` slots of `out`.
    unsafe fn store(a: Self::V, out: &mut [f32; 16]);
    /// `a + b` per lane.
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    /// `a − b` per lane.
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    /// `a·b + c` per lane with one rounding (as `f32::mul_add`).
    unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// Bit `l` set where lane `l` of `a` is below lane `l` of `b` (ordered: NaN gives 0).
    unsafe fn below(a: Self::V, b: Self::V) -> u32;
    /// The lanes to `p..p + W` (unaligned).
    unsafe fn store_to(a: Self::V, p: *mut f32);
    /// Per-lane maximum (`b` where either is NaN, as `maxps`).
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
}

/// AVX2 + FMA: 8 lanes (`__m256`).
pub struct Avx2;

// SAFETY: every method is one AVX2/FMA intrinsic; the trait's contract passes the
// requirement on to callers.
unsafe impl Lanes for Avx2 {
    const W: usize = 8;
    type V = __m256;
    #[inline(always)]
    unsafe fn zero() -> __m256 {
        unsafe { _mm256_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m256 {
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(a: __m256, out: &mut [f32; 16]) {
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), a) }
    }
    #[inline(always)]
    unsafe fn add(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn sub(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    unsafe fn below(a: __m256, b: __m256) -> u32 {
        unsafe { _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(a, b)) as u32 }
    }
    #[inline(always)]
    unsafe fn store_to(a: __m256, p: *mut f32) {
        unsafe { _mm256_storeu_ps(p, a) }
    }
    #[inline(always)]
    unsafe fn max(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_max_ps(a, b) }
    }
}

/// AVX-512F: 16 lanes (`__m512`).
pub struct Avx512;

// SAFETY: every method is one AVX-512F intrinsic; the trait's contract passes the
// requirement on to callers.
unsafe impl Lanes for Avx512 {
    const W: usize = 16;
    type V = __m512;
    #[inline(always)]
    unsafe fn zero() -> __m512 {
        unsafe { _mm512_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m512 {
        unsafe { _mm512_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(a: __m512, out: &mut [f32; 16]) {
        unsafe { _mm512_storeu_ps(out.as_mut_ptr(), a) }
    }
    #[inline(always)]
    unsafe fn add(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn sub(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    unsafe fn below(a: __m512, b: __m512) -> u32 {
        unsafe { u32::from(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, b)) }
    }
    #[inline(always)]
    unsafe fn store_to(a: __m512, p: *mut f32) {
        unsafe { _mm512_storeu_ps(p, a) }
    }
    #[inline(always)]
    unsafe fn max(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_max_ps(a, b) }
    }
}
