//! Dense-layer kernels: `y = act(x · Wᵀ + b)` over a batch of rows, with fused epilogues.
//!
//! Every MLP in the backbones is a [`Dense`] layer applied to a row-major activation block
//! (`rows × n_in`, arbitrary row stride). The weights are packed once at load time into
//! column panels for the micro-kernel, so no per-call packing of `W` is needed.
//!
//! Back ends, chosen once at run time ([`Backend::detect`], override with the environment
//! variable `GPCD_KERNEL=portable|avx512|amx`):
//! - **avx512**: our own AVX-512F micro-kernel (14 rows × 32 columns of f32 accumulators in
//!   28 zmm registers, `A` packed per 14-row block, `B` pre-packed in 32-column panels,
//!   bias/accumulate/ReLU fused into the store). Exact f32 FMA arithmetic.
//! - **amx** (see [`super::amx`]): Intel AMX tiles with bf16 inputs and f32 accumulation,
//!   used only when requested through [`Precision::Bf16`] on a CPU that has AMX-BF16.
//! - **portable**: the `gemm` crate (runtime-dispatched SIMD) plus a scalar epilogue; used on
//!   CPUs without AVX-512.
//!
//! All back ends compute the same function; tests compare them against a naive f64 reference.

pub use crate::epilogue::Epilogue;
use gpcd_core::util::cpu::has_avx512;
use std::sync::OnceLock;

/// Which kernel implementation runs the dense layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// `gemm` crate + scalar epilogue (any CPU).
    Portable,
    /// Hand-written AVX-512F f32 micro-kernel.
    Avx512,
}

impl Backend {
    /// The best f32 back end this CPU supports, unless `GPCD_KERNEL` says otherwise.
    pub fn detect() -> Backend {
        static B: OnceLock<Backend> = OnceLock::new();
        *B.get_or_init(|| {
            let want = std::env::var("GPCD_KERNEL").unwrap_or_default();
            let has512 = has_avx512();
            match want.as_str() {
                "portable" => Backend::Portable,
                _ if has512 => Backend::Avx512,
                _ => Backend::Portable,
            }
        })
    }
}

/// Arithmetic precision of the MLP layers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// f32 everywhere (the reference; parity tests run in this mode).
    #[default]
    F32,
    /// bf16 inputs (weights and activations rounded to bfloat16) with f32 accumulation, on
    /// AMX tiles where the CPU has them; falls back to f32 elsewhere.
    Bf16,
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" | "fp32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(format!("unknown precision {s:?} (f32, bf16)")),
        }
    }
}

/// Process-wide counters of dense-layer work, off unless a bench turns them on with
/// [`enable_stats`]: FLOPs issued and the *thread CPU time* spent inside [`Dense`] forward
/// calls, summed over threads (so time a thread waits for a core on a shared machine does
/// not count).
static STAT_ON: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
static STAT_FLOPS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
static STAT_NANOS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Turns the dense-layer counters on or off (they cost two clock reads per call).
pub fn enable_stats(on: bool) {
    STAT_ON.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// `(flops, cpu_seconds)` of all dense-layer calls since the last [`reset_stats`].
pub fn stats() -> (u64, f64) {
    use std::sync::atomic::Ordering::Relaxed;
    (
        STAT_FLOPS.load(Relaxed),
        STAT_NANOS.load(Relaxed) as f64 * 1e-9,
    )
}

/// Zeroes the counters of [`stats`].
pub fn reset_stats() {
    use std::sync::atomic::Ordering::Relaxed;
    STAT_FLOPS.store(0, Relaxed);
    STAT_NANOS.store(0, Relaxed);
}

/// CPU time of the calling thread in nanoseconds (Linux x86-64: `clock_gettime(
/// CLOCK_THREAD_CPUTIME_ID)`; elsewhere wall-clock time since a fixed instant).
pub fn thread_cpu_ns() -> u64 {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        let mut ts = [0i64; 2];
        let ret: i64;
        // SAFETY: clock_gettime(CLOCK_THREAD_CPUTIME_ID = 3, &ts) writes 16 bytes into `ts`.
        unsafe {
            std::arch::asm!(
                "syscall",
                inlateout("rax") 228i64 => ret,
                in("rdi") 3i64,
                in("rsi") ts.as_mut_ptr(),
                lateout("rcx") _,
                lateout("r11") _,
                options(nostack)
            );
        }
        if ret == 0 {
            return (ts[0] as u64) * 1_000_000_000 + ts[1] as u64;
        }
    }
    static T0: OnceLock<std::time::Instant> = OnceLock::new();
    T0.get_or_init(std::time::Instant::now).elapsed().as_nanos() as u64
}

/// Columns per packed panel (two zmm vectors of f32).
const NR: usize = 32;
/// Rows per micro-kernel tile.
pub(crate) const MR: usize = 14;
/// Largest `n_in` the stack-packed A block supports.
const KMAX: usize = 512;

/// A linear layer `y = x · Wᵀ + b`, `W` of shape `(n_out, n_in)` (PyTorch layout).
#[derive(Clone, Debug)]
pub struct Dense {
    /// Input channels.
    pub n_in: usize,
    /// Output channels.
    pub n_out: usize,
    /// `W`, row-major `(n_out, n_in)`.
    pub weight: Vec<f32>,
    /// Bias padded with zeros to a multiple of [`NR`].
    bias: Vec<f32>,
    /// `Wᵀ` packed in panels of `NR` columns (`k`-major inside a panel); the last panel is
    /// 16 wide when at most 16 columns remain.
    packed: Vec<f32>,
    /// bf16 packing for AMX, built on demand.
    amx: OnceLock<Option<super::amx::AmxWeights>>,
}

/// What a [`Precision::Bf16`] request runs on this CPU: `"amx bf16"`, or `"f32 (no AMX-BF16)"`
/// (the f32 kernels: a `vdpbf16ps` kernel for AVX512_BF16 without AMX was slower than the f32
/// one on Zen 4, BENCHMARKS.md).
pub fn bf16_path() -> &'static str {
    if super::amx::available() {
        "amx bf16"
    } else {
        "f32 (no AMX-BF16)"
    }
}

impl Dense {
    /// A layer from `W` `(n_out, n_in)` row-major and an optional bias (`n_out`).
    pub fn new(n_in: usize, n_out: usize, weight: Vec<f32>, bias: Option<Vec<f32>>) -> Dense {
        assert_eq!(weight.len(), n_in * n_out, "Dense weight size");
        let npad = n_out.div_ceil(NR) * NR;
        let mut b = vec![0.0f32; npad];
        if let Some(bias) = bias {
            assert_eq!(bias.len(), n_out, "Dense bias size");
            b[..n_out].copy_from_slice(&bias);
        }
        let mut packed = Vec::with_capacity(npad * n_in);
        let mut p0 = 0;
        while p0 < n_out {
            let width = panel_width(n_out - p0);
            for k in 0..n_in {
                for j in 0..width {
                    let col = p0 + j;
                    packed.push(if col < n_out {
                        weight[col * n_in + k]
                    } else {
                        0.0
                    });
                }
            }
            p0 += NR;
        }
        Dense {
            n_in,
            n_out,
            weight,
            bias: b,
            packed,
            amx: OnceLock::new(),
        }
    }

    /// The bias (`n_out` values).
    pub fn bias(&self) -> &[f32] {
        &self.bias[..self.n_out]
    }

    /// FLOPs of one forward pass over `rows` rows (2·rows·n_in·n_out).
    pub fn flops(&self, rows: usize) -> u64 {
        2 * rows as u64 * self.n_in as u64 * self.n_out as u64
    }

    /// `y[r·ldy + j] = epi(x[r·ldx .. r·ldx + n_in] · W[j]ᵀ)` for `r < rows`, `j < n_out`.
    ///
    /// Only the first `n_out` columns of each `y` row are written (and read when
    /// accumulating). Panics when a slice is too short for `rows` and the strides.
    pub fn forward(
        &self,
        x: &[f32],
        ldx: usize,
        rows: usize,
        y: &mut [f32],
        ldy: usize,
        epi: Epilogue,
    ) {
        self.forward_with(Backend::detect(), Precision::F32, x, ldx, rows, y, ldy, epi)
    }

    /// [`Dense::forward`] in the given precision (bf16 uses AMX where available).
    pub fn forward_prec(
        &self,
        prec: Precision,
        x: &[f32],
        ldx: usize,
        rows: usize,
        y: &mut [f32],
        ldy: usize,
        epi: Epilogue,
    ) {
        self.forward_with(Backend::detect(), prec, x, ldx, rows, y, ldy, epi)
    }

    /// [`Dense::forward`] on an explicit back end (tests and benches compare them).
    pub fn forward_with(
        &self,
        backend: Backend,
        prec: Precision,
        x: &[f32],
        ldx: usize,
        rows: usize,
        y: &mut [f32],
        ldy: usize,
        epi: Epilogue,
    ) {
        if rows == 0 {
            return;
        }
        assert!(ldx >= self.n_in && ldy >= self.n_out, "Dense strides");
        assert!(
            x.len() >= (rows - 1) * ldx + self.n_in,
            "Dense input too short"
        );
        assert!(
            y.len() >= (rows - 1) * ldy + self.n_out,
            "Dense output too short"
        );
        // SAFETY: bounds checked above; x and y are distinct borrows.
        unsafe {
            self.forward_ptr(
                backend,
                prec,
                x.as_ptr(),
                ldx,
                rows,
                y.as_mut_ptr(),
                ldy,
                epi,
            )
        }
    }

    /// In-place variant over one row-major buffer (`ld` floats per row): reads columns
    /// `[in_off, in_off + n_in)` and writes columns `[out_off, out_off + n_out)` of each of the
    /// first `rows` rows. The two column ranges must not overlap.
    pub fn forward_columns(
        &self,
        prec: Precision,
        buf: &mut [f32],
        ld: usize,
        rows: usize,
        in_off: usize,
        out_off: usize,
        epi: Epilogue,
    ) {
        if rows == 0 {
            return;
        }
        assert!(
            in_off + self.n_in <= out_off || out_off + self.n_out <= in_off,
            "Dense::forward_columns: overlapping column ranges"
        );
        assert!(
            in_off + self.n_in <= ld && out_off + self.n_out <= ld,
            "Dense strides"
        );
        assert!(buf.len() >= rows * ld, "Dense buffer too short");
        let base = buf.as_mut_ptr();
        // SAFETY: both pointers derive from `buf`; reads and writes touch disjoint columns of
        // rows inside the checked length.
        unsafe {
            self.forward_ptr(
                Backend::detect(),
                prec,
                base.add(in_off),
                ld,
                rows,
                base.add(out_off),
                ld,
                epi,
            )
        }
    }

    /// # Safety
    /// `x` must be readable for `rows` rows of `n_in` values at stride `ldx`, `y` readable and
    /// writable for `rows` rows of `n_out` values at stride `ldy`, and the written elements
    /// must not overlap the read ones.
    #[allow(clippy::too_many_arguments)]
    unsafe fn forward_ptr(
        &self,
        backend: Backend,
        prec: Precision,
        x: *const f32,
        ldx: usize,
        rows: usize,
        y: *mut f32,
        ldy: usize,
        epi: Epilogue,
    ) {
        use std::sync::atomic::Ordering::Relaxed;
        if !STAT_ON.load(Relaxed) {
            // SAFETY: forwarded caller contract.
            unsafe { self.forward_ptr_inner(backend, prec, x, ldx, rows, y, ldy, epi) };
            return;
        }
        let t0 = thread_cpu_ns();
        // SAFETY: forwarded caller contract.
        unsafe { self.forward_ptr_inner(backend, prec, x, ldx, rows, y, ldy, epi) };
        STAT_NANOS.fetch_add(thread_cpu_ns().saturating_sub(t0), Relaxed);
        STAT_FLOPS.fetch_add(self.flops(rows), Relaxed);
    }

    /// # Safety
    /// As [`Dense::forward_ptr`].
    #[allow(clippy::too_many_arguments)]
    unsafe fn forward_ptr_inner(
        &self,
        backend: Backend,
        prec: Precision,
        x: *const f32,
        ldx: usize,
        rows: usize,
        y: *mut f32,
        ldy: usize,
        epi: Epilogue,
    ) {
        if prec == Precision::Bf16
            && let Some(w) = self.amx_weights()
        {
            // SAFETY: amx_weights() is Some only when AMX is usable in this process; the
            // caller guarantees the pointer ranges.
            unsafe { super::amx::forward(w, &self.bias, x, ldx, rows, y, ldy, epi) };
            return;
        }
        match backend {
            #[cfg(target_arch = "x86_64")]
            Backend::Avx512 if self.n_in <= KMAX && has_avx512() => {
                // SAFETY: AVX-512F is present; the caller guarantees the pointer ranges.
                unsafe { avx512::forward(self, x, ldx, rows, y, ldy, epi) }
            }
            _ => unsafe { portable_forward(self, x, ldx, rows, y, ldy, epi) },
        }
    }

    fn amx_weights(&self) -> Option<&super::amx::AmxWeights> {
        self.amx
            .get_or_init(|| {
                (super::amx::available() && super::amx::available_for(self.n_in, self.n_out))
                    .then(|| super::amx::AmxWeights::new(&self.weight, self.n_in, self.n_out))
            })
            .as_ref()
    }
}

fn panel_width(remaining: usize) -> usize {
    if remaining <= 16 { 16 } else { NR }
}

/// Reference-quality fallback: `gemm` crate for the product, scalar epilogue.
///
/// # Safety
/// As [`Dense::forward_ptr`].
unsafe fn portable_forward(
    d: &Dense,
    x: *const f32,
    ldx: usize,
    rows: usize,
    y: *mut f32,
    ldy: usize,
    epi: Epilogue,
) {
    let (k, n) = (d.n_in, d.n_out);
    let row = |r: usize| unsafe { std::slice::from_raw_parts_mut(y.add(r * ldy), n) };
    if !epi.accumulate {
        for r in 0..rows {
            row(r).fill(0.0);
        }
    }
    // SAFETY: dst/lhs/rhs pointers with the given strides stay inside the caller's ranges:
    // dst (rows × n, stride ldy), lhs (rows × k, stride ldx), rhs = Wᵀ read from W (n × k).
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            y,
            1,
            ldy as isize,
            true,
            x,
            1,
            ldx as isize,
            d.weight.as_ptr(),
            k as isize,
            1,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    if epi.bias || epi.relu {
        for r in 0..rows {
            for (j, v) in row(r).iter_mut().enumerate() {
                if epi.bias {
                    *v += d.bias[j];
                }
                if epi.relu && *v < 0.0 {
                    *v = 0.0;
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Dense, Epilogue, MR, NR, panel_width};
    use std::arch::x86_64::*;

    /// Drives the micro-kernel over row blocks (outer) and column panels (inner).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn forward(
        d: &Dense,
        xp: *const f32,
        ldx: usize,
        rows: usize,
        yp: *mut f32,
        ldy: usize,
        epi: Epilogue,
    ) {
        let k = d.n_in;
        let n = d.n_out;
        // Panels outer (a 32-column panel of B stays in L1), row blocks inner.
        let mut p0 = 0;
        let mut off = 0;
        while p0 < n {
            let width = panel_width(n - p0);
            let valid = (n - p0).min(width);
            let b = unsafe { d.packed.as_ptr().add(off) };
            let bias = unsafe { d.bias.as_ptr().add(p0) };
            let mut r0 = 0;
            while r0 < rows {
                let mr = MR.min(rows - r0);
                let a = unsafe { xp.add(r0 * ldx) };
                let c = unsafe { yp.add(r0 * ldy + p0) };
                unsafe {
                    if width == NR {
                        dispatch::<2>(mr, k, a, ldx, b, c, ldy, bias, valid, epi);
                    } else {
                        dispatch::<1>(mr, k, a, ldx, b, c, ldy, bias, valid, epi);
                    }
                }
                r0 += mr;
            }
            off += width * k;
            p0 += NR;
        }
    }

    #[inline(always)]
    unsafe fn dispatch<const NV: usize>(
        mr: usize,
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        bias: *const f32,
        valid: usize,
        epi: Epilogue,
    ) {
        macro_rules! go {
            ($($m:literal)*) => {
                match mr {
                    $($m => unsafe { tile::<$m, NV>(k, a, lda, b, c, ldc, bias, valid, epi) },)*
                    _ => unreachable!(),
                }
            };
        }
        go!(1 2 3 4 5 6 7 8 9 10 11 12 13 14)
    }

    /// One `M × (16·NV)` tile: `M` rows of A (row stride `lda`) times one packed B panel.
    #[target_feature(enable = "avx512f")]
    unsafe fn tile<const M: usize, const NV: usize>(
        k: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        bias: *const f32,
        valid: usize,
        epi: Epilogue,
    ) {
        let mut acc = [[_mm512_setzero_ps(); NV]; M];
        let mut rowp = [a; M];
        for (r, p) in rowp.iter_mut().enumerate() {
            *p = unsafe { a.add(r * lda) };
        }
        let mut bp = b;
        for kk in 0..k {
            let mut bv = [_mm512_setzero_ps(); NV];
            for v in 0..NV {
                bv[v] = unsafe { _mm512_loadu_ps(bp.add(16 * v)) };
            }
            for r in 0..M {
                let av = _mm512_set1_ps(unsafe { *rowp[r].add(kk) });
                for v in 0..NV {
                    acc[r][v] = _mm512_fmadd_ps(av, bv[v], acc[r][v]);
                }
            }
            bp = unsafe { bp.add(16 * NV) };
        }
        let mut masks = [0u16; NV];
        for v in 0..NV {
            let lanes = valid.saturating_sub(16 * v).min(16);
            masks[v] = if lanes == 16 {
                0xffff
            } else {
                ((1u32 << lanes) - 1) as u16
            };
        }
        let zero = _mm512_setzero_ps();
        for v in 0..NV {
            let bv = if epi.bias {
                unsafe { _mm512_loadu_ps(bias.add(16 * v)) }
            } else {
                zero
            };
            for r in 0..M {
                let dst = unsafe { c.add(r * ldc + 16 * v) };
                let mut s = _mm512_add_ps(acc[r][v], bv);
                if epi.accumulate {
                    s = _mm512_add_ps(s, unsafe { _mm512_maskz_loadu_ps(masks[v], dst) });
                }
                if epi.relu {
                    s = _mm512_max_ps(s, zero);
                }
                unsafe { _mm512_mask_storeu_ps(dst, masks[v], s) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::util::Rng;

    fn reference(
        d: &Dense,
        x: &[f32],
        ldx: usize,
        rows: usize,
        y: &mut [f32],
        ldy: usize,
        e: Epilogue,
    ) {
        for r in 0..rows {
            for j in 0..d.n_out {
                let mut s = 0.0f64;
                for kk in 0..d.n_in {
                    s += x[r * ldx + kk] as f64 * d.weight[j * d.n_in + kk] as f64;
                }
                if e.bias {
                    s += d.bias()[j] as f64;
                }
                if e.accumulate {
                    s += y[r * ldy + j] as f64;
                }
                if e.relu {
                    s = s.max(0.0);
                }
                y[r * ldy + j] = s as f32;
            }
        }
    }

    #[test]
    fn backends_match_reference_on_odd_shapes() {
        let mut rng = Rng::new(11);
        let mut rand =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect() };
        for &(k, n, rows) in &[
            (3, 24, 5),
            (72, 12, 33),
            (128, 128, 29),
            (60, 24, 14),
            (128, 3, 17),
            (168, 48, 40),
            (5, 40, 1),
        ] {
            let d = Dense::new(k, n, rand(k * n), Some(rand(n)));
            let ldx = k + 3;
            let ldy = n + 5;
            let x = rand(rows * ldx);
            let y0 = rand(rows * ldy);
            for e in [
                Epilogue::LINEAR,
                Epilogue::RELU,
                Epilogue::ACCUMULATE,
                Epilogue::ACCUMULATE_RELU,
                Epilogue::default(),
            ] {
                let mut want = y0.clone();
                reference(&d, &x, ldx, rows, &mut want, ldy, e);
                let mut backends = vec![Backend::Portable];
                if has_avx512() {
                    backends.push(Backend::Avx512);
                }
                for b in backends {
                    let mut got = y0.clone();
                    d.forward_with(b, Precision::F32, &x, ldx, rows, &mut got, ldy, e);
                    for r in 0..rows {
                        for j in 0..ldy {
                            let (g, w) = (got[r * ldy + j], want[r * ldy + j]);
                            if j >= n {
                                assert_eq!(g, y0[r * ldy + j], "padding column touched");
                            } else {
                                assert!(
                                    (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                                    "{b:?} {e:?} k{k} n{n} r{r} j{j}: {g} vs {w}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn amx_bf16_matches_bf16_rounded_reference() {
        if !super::super::amx::available() {
            eprintln!("SKIP amx_bf16_matches_bf16_rounded_reference: no AMX-BF16 on this CPU");
            return;
        }
        use super::super::amx::{bf16_bits, bf16_to_f32};
        let r16 = |v: f32| bf16_to_f32(bf16_bits(v));
        let mut rng = Rng::new(12);
        let mut rand =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect() };
        for &(k, n, rows) in &[
            (128, 128, 29),
            (60, 128, 70),
            (168, 48, 33),
            (128, 64, 1),
            (232, 96, 64),
        ] {
            let d = Dense::new(k, n, rand(k * n), Some(rand(n)));
            let dr = Dense::new(
                k,
                n,
                d.weight.iter().map(|&v| r16(v)).collect(),
                Some(d.bias().to_vec()),
            );
            let ldx = k + 1;
            let ldy = n + 2;
            let x = rand(rows * ldx);
            let xr: Vec<f32> = x.iter().map(|&v| r16(v)).collect();
            let y0 = rand(rows * ldy);
            for e in [Epilogue::RELU, Epilogue::ACCUMULATE, Epilogue::default()] {
                let mut want = y0.clone();
                reference(&dr, &xr, ldx, rows, &mut want, ldy, e);
                let mut got = y0.clone();
                d.forward_prec(Precision::Bf16, &x, ldx, rows, &mut got, ldy, e);
                for r in 0..rows {
                    for j in 0..ldy {
                        let (g, w) = (got[r * ldy + j], want[r * ldy + j]);
                        if j >= n {
                            assert_eq!(g, y0[r * ldy + j]);
                        } else {
                            assert!(
                                (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                                "k{k} n{n} r{r} j{j}: {g} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn bf16_rounding_is_nearest_even() {
        use super::super::amx::{bf16_bits, bf16_to_f32};
        assert_eq!(bf16_bits(1.0), 0x3f80);
        // 1 + 2^-8 is a tie between 1 and 1 + 2^-7: rounds to even (1.0).
        assert_eq!(bf16_to_f32(bf16_bits(1.0 + 1.0 / 256.0)), 1.0);
        assert_eq!(bf16_to_f32(bf16_bits(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        assert!(bf16_to_f32(bf16_bits(f32::NAN)).is_nan());
    }
}
