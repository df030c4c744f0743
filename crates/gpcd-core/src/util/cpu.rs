//! CPU features, detected once at run time: the one place kernels ask which SIMD path may run.

/// True when the CPU has AVX-512F (checked at run time).
pub fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// True when the CPU has AVX2 (checked at run time).
pub fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// True when the CPU has AVX2 and FMA (checked at run time); the fallback SIMD level of
/// x86-64 CPUs without AVX-512 (e.g. AMD Zen 2/3).
pub fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// True when the CPU has AVX-512F, AVX-512BW and AVX512_BF16 (`vdpbf16ps`; AMD Zen 4+, Intel
/// Cooper Lake / Sapphire Rapids+).
pub fn has_avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
            && std::arch::is_x86_feature_detected!("avx512bw")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// True when the CPU reports AMX-TILE and AMX-BF16 (CPUID leaf 7, EDX bits 24 and 22) on top
/// of [`has_avx512_bf16`]. The OS must still grant the tile state before use (Linux:
/// `arch_prctl(ARCH_REQ_XCOMP_PERM)`, done by the AMX kernel).
pub fn has_amx_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if !has_avx512_bf16() {
            return false;
        }
        // SAFETY: CPUID is available on every x86-64 CPU (the intrinsic is safe since Rust 1.87).
        #[allow(unused_unsafe)]
        let leaf7 = unsafe { std::arch::x86_64::__cpuid_count(7, 0) };
        leaf7.edx & (1 << 22) != 0 && leaf7.edx & (1 << 24) != 0
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The SIMD level the f32 kernels run at on this CPU, for outputs that say which path ran:
/// `avx512`, `avx2+fma` or `portable`.
pub fn simd_level() -> &'static str {
    if has_avx512() {
        "avx512"
    } else if has_avx2_fma() {
        "avx2+fma"
    } else {
        "portable"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feature_levels_nest() {
        // AMX implies AVX512_BF16 implies AVX-512F; the reported level follows the checks.
        assert!(!has_amx_bf16() || has_avx512_bf16());
        assert!(!has_avx512_bf16() || has_avx512());
        let level = simd_level();
        assert_eq!(level == "avx512", has_avx512());
        assert!(level != "portable" || !has_avx2_fma());
    }
}
