//! Intel AMX (Advanced Matrix Extensions) bf16 kernel for [`super::kernels::Dense`].
//!
//! `TDPBF16PS` multiplies a 16×32 bf16 tile by a 32×16 bf16 tile (stored as 16 rows of
//! k-pairs, "VNNI" layout) into a 16×16 f32 accumulator: 8192 multiply-adds per instruction.
//! We keep a 32×32 block of outputs in four accumulator tiles (tmm0–3), stream two A tiles
//! (tmm4–5, 32 rows × 32 k) and two B tiles (tmm6–7, 32 k × 32 columns) per k-step, then
//! apply the bias/accumulate/ReLU epilogue with AVX-512 while storing.
//!
//! Numerics: weights and activations are rounded to bf16 (round-to-nearest-even, 8 bits of
//! mantissa), products are accumulated in f32. This is *not* bit-compatible with the f32
//! path; it is offered as [`super::kernels::Precision::Bf16`] and measured for quality.
//!
//! Availability ([`available`]): the CPU reports AMX-TILE and AMX-BF16, the `GPCD_KERNEL`
//! environment variable does not force another back end, and Linux grants the process the
//! tile-data state (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`). Layers narrower
//! than 32 outputs or inputs stay on the f32 kernels (padding would waste most of a tile).

use crate::epilogue::Epilogue;
use std::sync::OnceLock;

/// A layer's weights packed as bf16 B tiles: for each 16-column block `jb` and each 32-row
/// k-block `kb`, a 1 KiB tile whose row `p` holds `(W[j, 32kb + 2p], W[j, 32kb + 2p + 1])` for
/// the 16 columns `j` of the block.
#[derive(Clone, Debug)]
pub struct AmxWeights {
    n_in: usize,
    kpad: usize,
    npad: usize,
    n_out: usize,
    tiles: Vec<u16>,
}

/// Round-to-nearest-even f32 → bf16 bits (NaN stays NaN).
pub fn bf16_bits(v: f32) -> u16 {
    let b = v.to_bits();
    if v.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((b >> 16) & 1);
    (b.wrapping_add(round) >> 16) as u16
}

/// bf16 bits → f32.
pub fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

impl AmxWeights {
    /// Packs a dense layer's row-major `n_out × n_in` weights (assumes `n_in, n_out ≥ 32`;
    /// see [`available_for`]).
    pub fn new(weight: &[f32], n_in: usize, n_out: usize) -> AmxWeights {
        let kpad = n_in.div_ceil(32) * 32;
        let npad = n_out.div_ceil(32) * 32;
        let kb_n = kpad / 32;
        let jb_n = npad / 16;
        let mut tiles = vec![0u16; jb_n * kb_n * 512];
        for jb in 0..jb_n {
            for kb in 0..kb_n {
                let t = &mut tiles[(jb * kb_n + kb) * 512..][..512];
                for p in 0..16 {
                    for jj in 0..16 {
                        let j = jb * 16 + jj;
                        for h in 0..2 {
                            let k = kb * 32 + 2 * p + h;
                            let v = if j < n_out && k < n_in {
                                weight[j * n_in + k]
                            } else {
                                0.0
                            };
                            t[p * 32 + jj * 2 + h] = bf16_bits(v);
                        }
                    }
                }
            }
        }
        AmxWeights {
            n_in,
            kpad,
            npad,
            n_out,
            tiles,
        }
    }

    fn tile(&self, jb: usize, kb: usize) -> *const u16 {
        let kb_n = self.kpad / 32;
        self.tiles[(jb * kb_n + kb) * 512..].as_ptr()
    }
}

/// Whether a layer of this size goes to AMX (when AMX is available at all).
pub fn available_for(n_in: usize, n_out: usize) -> bool {
    n_in >= 32 && n_out >= 32 && n_in <= 1024
}

/// True when AMX-BF16 can be used by this process (checked once).
pub fn available() -> bool {
    static A: OnceLock<bool> = OnceLock::new();
    *A.get_or_init(|| {
        let forced = std::env::var("GPCD_KERNEL").unwrap_or_default();
        if forced == "portable" || forced == "avx512" {
            return false;
        }
        detect()
    })
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    if !gpcd_core::util::cpu::has_amx_bf16() {
        return false;
    }
    // Ask Linux for the tile-data state: arch_prctl(ARCH_REQ_XCOMP_PERM = 0x1023,
    // XFEATURE_XTILEDATA = 18). Returns 0 on success; permission is process-wide.
    let ret: i64;
    // SAFETY: a plain syscall with integer arguments; it touches no memory we own.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") 158i64 => ret,
            in("rdi") 0x1023i64,
            in("rsi") 18i64,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack)
        );
    }
    if ret != 0 {
        tracing::debug!(ret, "AMX tile permission refused");
        return false;
    }
    true
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// `y = epi(x · Wᵀ)` on AMX tiles; `bias` is padded to at least `npad` entries.
///
/// # Safety
/// [`available`] must have returned true, `w` must come from [`AmxWeights::new`] of the same
/// layer and the slices must hold `rows` rows at the given strides.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
pub unsafe fn forward(
    w: &AmxWeights,
    bias: &[f32],
    x: *const f32,
    ldx: usize,
    rows: usize,
    y: *mut f32,
    ldy: usize,
    epi: Epilogue,
) {
    unsafe { imp::forward(w, bias, x, ldx, rows, y, ldy, epi) }
}

/// Unreachable off Linux/x86-64 ([`available`] is false there).
///
/// # Safety
/// Never called.
#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
pub unsafe fn forward(
    _w: &AmxWeights,
    _bias: &[f32],
    _x: *const f32,
    _ldx: usize,
    _rows: usize,
    _y: *mut f32,
    _ldy: usize,
    _epi: Epilogue,
) {
    unreachable!("AMX is only available on x86-64 Linux")
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod imp {
    use super::{AmxWeights, Epilogue};
    use std::arch::asm;
    use std::arch::x86_64::*;

    /// Tile configuration: palette 1, tiles 0–7 all 16 rows × 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    impl TileConfig {
        fn new() -> Self {
            let mut c = [0u8; 64];
            c[0] = 1;
            for t in 0..8 {
                c[16 + 2 * t] = 64;
                c[48 + t] = 16;
            }
            TileConfig(c)
        }
    }

    #[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
    pub(super) unsafe fn forward(
        w: &AmxWeights,
        bias: &[f32],
        x: *const f32,
        ldx: usize,
        rows: usize,
        y: *mut f32,
        ldy: usize,
        epi: Epilogue,
    ) {
        let kpad = w.kpad;
        let npad = w.npad;
        let kb_n = kpad / 32;
        let mut a_blk = vec![0u16; 32 * kpad];
        let mut c_blk = vec![0f32; 32 * npad];
        let cfg = TileConfig::new();
        let a_stride = kpad * 2;
        let c_stride = npad * 4;
        unsafe { asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack)) };
        let n_in_real = w.n_in;
        let mut r0 = 0;
        while r0 < rows {
            let mr = 32.min(rows - r0);
            // Convert the 32-row block to bf16 (zero rows/columns beyond the data).
            for r in 0..32 {
                let dst = &mut a_blk[r * kpad..(r + 1) * kpad];
                if r >= mr {
                    dst.fill(0);
                    continue;
                }
                let src = x.wrapping_add((r0 + r) * ldx);
                let mut kk = 0;
                while kk < kpad {
                    let l0 = n_in_real.saturating_sub(kk).min(16);
                    let l1 = n_in_real.saturating_sub(kk + 16).min(16);
                    let m0 = if l0 == 16 {
                        0xffff
                    } else {
                        ((1u32 << l0) - 1) as u16
                    };
                    let m1 = if l1 == 16 {
                        0xffff
                    } else {
                        ((1u32 << l1) - 1) as u16
                    };
                    unsafe {
                        // Masked-out lanes are never read (no fault past the row end).
                        let lo = _mm512_maskz_loadu_ps(m0, src.wrapping_add(kk));
                        let hi = _mm512_maskz_loadu_ps(m1, src.wrapping_add(kk + 16));
                        let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                        _mm512_storeu_si512(dst.as_mut_ptr().add(kk) as *mut __m512i, packed);
                    }
                    kk += 32;
                }
            }
            let mut jb = 0;
            while jb < npad / 16 {
                unsafe {
                    asm!(
                        "tilezero tmm0",
                        "tilezero tmm1",
                        "tilezero tmm2",
                        "tilezero tmm3",
                        options(nostack)
                    );
                    for kb in 0..kb_n {
                        let a0 = a_blk.as_ptr().add(kb * 32);
                        let a1 = a_blk.as_ptr().add(16 * kpad + kb * 32);
                        let b0 = w.tile(jb, kb);
                        let b1 = w.tile(jb + 1, kb);
                        asm!(
                            "tileloadd tmm4, [{a0} + {sa}*1]",
                            "tileloadd tmm5, [{a1} + {sa}*1]",
                            "tileloadd tmm6, [{b0} + {sb}*1]",
                            "tileloadd tmm7, [{b1} + {sb}*1]",
                            "tdpbf16ps tmm0, tmm4, tmm6",
                            "tdpbf16ps tmm1, tmm4, tmm7",
                            "tdpbf16ps tmm2, tmm5, tmm6",
                            "tdpbf16ps tmm3, tmm5, tmm7",
                            a0 = in(reg) a0,
                            a1 = in(reg) a1,
                            b0 = in(reg) b0,
                            b1 = in(reg) b1,
                            sa = in(reg) a_stride,
                            sb = in(reg) 64usize,
                            options(nostack)
                        );
                    }
                    let c0 = c_blk.as_mut_ptr().add(jb * 16);
                    let c1 = c_blk.as_mut_ptr().add(jb * 16 + 16);
                    let c2 = c_blk.as_mut_ptr().add(16 * npad + jb * 16);
                    let c3 = c_blk.as_mut_ptr().add(16 * npad + jb * 16 + 16);
                    asm!(
                        "tilestored [{c0} + {sc}*1], tmm0",
                        "tilestored [{c1} + {sc}*1], tmm1",
                        "tilestored [{c2} + {sc}*1], tmm2",
                        "tilestored [{c3} + {sc}*1], tmm3",
                        c0 = in(reg) c0,
                        c1 = in(reg) c1,
                        c2 = in(reg) c2,
                        c3 = in(reg) c3,
                        sc = in(reg) c_stride,
                        options(nostack)
                    );
                }
                jb += 2;
            }
            // Epilogue: bias / accumulate / ReLU while storing the valid part.
            let zero = _mm512_setzero_ps();
            for r in 0..mr {
                let crow = &c_blk[r * npad..];
                let yrow = unsafe { y.add((r0 + r) * ldy) };
                let mut j = 0;
                while j < w.n_out {
                    let lanes = (w.n_out - j).min(16);
                    let m = if lanes == 16 {
                        0xffff
                    } else {
                        ((1u32 << lanes) - 1) as u16
                    };
                    unsafe {
                        let mut s = _mm512_loadu_ps(crow.as_ptr().add(j));
                        if epi.bias {
                            s = _mm512_add_ps(s, _mm512_loadu_ps(bias.as_ptr().add(j)));
                        }
                        if epi.accumulate {
                            s = _mm512_add_ps(s, _mm512_maskz_loadu_ps(m, yrow.add(j)));
                        }
                        if epi.relu {
                            s = _mm512_max_ps(s, zero);
                        }
                        _mm512_mask_storeu_ps(yrow.add(j), m, s);
                    }
                    j += 16;
                }
            }
            r0 += mr;
        }
        unsafe { asm!("tilerelease", options(nostack)) };
    }
}
