//! `gpcd bench-speed`: the backbones' speed, measured side by side in one run.
//!
//! 1. **Peak**: an FMA-throughput micro-benchmark (24 independent zmm accumulator chains of
//!    `vfmadd` on each thread, 32 FLOPs per instruction; 12 ymm chains, 16 FLOPs, on CPUs
//!    with AVX2 but no AVX-512) gives the machine's achievable fp32
//!    peak per core and over all threads, measured now, under the same load as the rest.
//! 2. **Kernels**: the [`Dense`] layer (128 → 128, the backbones' hot shape) on the f32
//!    AVX-512 micro-kernel, the portable `gemm`-crate path and AMX bf16, single-threaded.
//! 3. **Pipelines**: Score and PSR on one cloud with the paper and the point-preserving
//!    protocol, f32 and bf16; wall time per cloud (best and median of `reps`), MLP FLOPs
//!    counted inside the dense layers, and the kernels' achieved GFLOP/s per core (FLOPs over
//!    the CPU time spent inside dense-layer calls).

use gpcd_core::error::Result;
use gpcd_core::geometry::Point3;
use gpcd_core::util::Rng;
use gpcd_core::util::cpu;
use gpcd_denoise::StepControl;
use gpcd_model::kernels::{self, Backend, Dense, Epilogue, Precision};
#[cfg(target_arch = "x86_64")]
use gpcd_model::lanes::{Avx2, Avx512, Lanes};
use gpcd_model::protocol::{Progress, Protocol};
use gpcd_model::registry::{self, MethodSpec};
use std::time::Instant;

/// Measured fp32 FMA throughput.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Peak {
    /// GFLOP/s of one thread.
    pub per_core: f64,
    /// GFLOP/s of `threads` threads running at once.
    pub all: f64,
    pub threads: usize,
    /// Instruction set used ("avx512f", "avx2+fma", or "scalar" without either).
    pub isa: &'static str,
}

impl Peak {
    /// What the measurement ran, e.g. "avx512f; 24 chains x 16 lanes x 2 FLOP".
    pub fn chains(&self) -> String {
        let shape = match self.isa {
            "avx512f" => "24 chains x 16 lanes x 2 FLOP",
            "avx2+fma" => "12 chains x 8 lanes x 2 FLOP",
            _ => "8 chains x mul_add",
        };
        format!("{}; {shape}", self.isa)
    }
}

/// `C` independent FMA chains of width `L` (`C` + 2 registers in all), `2·W` FLOP per
/// instruction; the caller enables `L`'s target features.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn fma_chains<L: Lanes, const C: usize>(iters: u64) -> f32 {
    // SAFETY (every call below): the caller enabled L's target features.
    let mut acc = [unsafe { L::zero() }; C];
    let a = unsafe { L::splat(0.999_999) };
    let b = unsafe { L::splat(1e-7) };
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = unsafe { L::fmadd(*v, a, b) };
        }
    }
    let mut s = unsafe { L::zero() };
    for v in acc {
        s = unsafe { L::add(s, v) };
    }
    let mut lanes = [0f32; 16];
    unsafe { L::store(s, &mut lanes) };
    lanes[..L::W].iter().sum()
}

/// 24 zmm chains (26 of the 32 registers).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_chains_avx512(iters: u64) -> f32 {
    // SAFETY: AVX-512F is enabled here.
    unsafe { fma_chains::<Avx512, 24>(iters) }
}

/// 12 ymm chains (14 of the 16 registers).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains_avx2(iters: u64) -> f32 {
    // SAFETY: AVX2 and FMA are enabled here.
    unsafe { fma_chains::<Avx2, 12>(iters) }
}

/// The widest FMA instruction set the peak measurement can use on this CPU.
fn fma_isa() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if cpu::has_avx512() {
            return "avx512f";
        }
        if cpu::has_avx2_fma() {
            return "avx2+fma";
        }
    }
    "scalar"
}

/// `vdpbf16ps` chains: 16 lanes × 2 products × 2 FLOP = 64 FLOP per instruction.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn dpbf16_chains(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_set1_ps(0.0); 24];
    let a = _mm512_cvtne2ps_pbh(_mm512_set1_ps(1.0), _mm512_set1_ps(1.0));
    let b = _mm512_cvtne2ps_pbh(_mm512_set1_ps(1e-7), _mm512_set1_ps(1e-7));
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm512_dpbf16_ps(*v, a, b);
        }
    }
    let mut s = _mm512_setzero_ps();
    for v in acc {
        s = _mm512_add_ps(s, v);
    }
    _mm512_reduce_add_ps(s)
}

/// Single-thread throughput of AVX512_BF16 dot products (GFLOP/s, best of `reps` short
/// runs), or `None` without the instruction.
pub fn dpbf16_peak(reps: usize) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        if cpu::has_avx512_bf16() {
            let iters = 300_000;
            let mut best: f64 = 0.0;
            for _ in 0..(10 * reps).max(10) {
                let t = Instant::now();
                // SAFETY: AVX512_BF16 detected.
                let r = unsafe { dpbf16_chains(iters) };
                std::hint::black_box(r);
                best = best.max((iters * 24 * 64) as f64 / t.elapsed().as_secs_f64() / 1e9);
            }
            return Some(best);
        }
    }
    let _ = reps;
    None
}

fn fma_gflops(iters: u64) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        let t = Instant::now();
        let flops = match fma_isa() {
            "avx512f" => {
                // SAFETY: AVX-512F detected.
                std::hint::black_box(unsafe { fma_chains_avx512(iters) });
                iters * 24 * 32
            }
            "avx2+fma" => {
                // SAFETY: AVX2 and FMA detected.
                std::hint::black_box(unsafe { fma_chains_avx2(iters) });
                iters * 12 * 16
            }
            _ => 0,
        };
        if flops > 0 {
            return flops as f64 / t.elapsed().as_secs_f64() / 1e9;
        }
    }
    // Scalar fallback (mul_add chains the compiler keeps in registers).
    let t = Instant::now();
    let mut acc = [0.0f32; 8];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = v.mul_add(0.999_999, 1e-7);
        }
    }
    std::hint::black_box(acc);
    (iters * 8 * 2) as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// The FMA-throughput peak: best of many short runs (~15 ms each, so that some of them run
/// undisturbed on a shared machine), on one thread and on `threads` at once.
pub fn peak(threads: usize, reps: usize) -> Peak {
    let iters = 600_000;
    let mut per_core: f64 = 0.0;
    let mut all: f64 = 0.0;
    for _ in 0..(10 * reps).max(10) {
        per_core = per_core.max(fma_gflops(iters));
        let sum: f64 = std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads.max(1))
                .map(|_| s.spawn(|| fma_gflops(iters)))
                .collect();
            hs.into_iter().map(|h| h.join().unwrap_or(0.0)).sum()
        });
        all = all.max(sum);
    }
    Peak {
        per_core,
        all,
        threads,
        isa: fma_isa(),
    }
}

/// One kernel measurement.
#[derive(Clone, Debug, serde::Serialize)]
pub struct KernelRecord {
    pub name: String,
    pub rows: usize,
    pub n_in: usize,
    pub n_out: usize,
    /// Best time per call, seconds.
    pub best_s: f64,
    /// GFLOP/s at the best time (single thread).
    pub gflops: f64,
}

/// Single-threaded `Dense` throughput on the 128 → 128 shape at a few batch sizes.
pub fn kernel_bench(reps: usize) -> Vec<KernelRecord> {
    let mut rng = Rng::new(1);
    let (k, n) = (128usize, 128usize);
    let w: Vec<f32> = (0..k * n).map(|_| rng.range(-0.1, 0.1) as f32).collect();
    let d = Dense::new(k, n, w, Some(vec![0.01; n]));
    let mut out = Vec::new();
    for rows in [128usize, 512, 4096] {
        let x: Vec<f32> = (0..rows * k).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        let mut y = vec![0f32; rows * n];
        let mut variants = vec![(
            "portable f32 (gemm crate)",
            Backend::Portable,
            Precision::F32,
        )];
        if cpu::has_avx512() {
            variants.push(("avx512 f32", Backend::Avx512, Precision::F32));
        }
        if gpcd_model::amx::available() {
            variants.push(("amx bf16", Backend::Avx512, Precision::Bf16));
        }
        for (name, b, p) in variants {
            let calls = (20_000_000 / d.flops(rows)).max(2);
            let mut best = f64::INFINITY;
            for _ in 0..(10 * reps).max(10) {
                let t = Instant::now();
                for _ in 0..calls {
                    d.forward_with(b, p, &x, k, rows, &mut y, n, Epilogue::RELU);
                }
                best = best.min(t.elapsed().as_secs_f64() / calls as f64);
            }
            out.push(KernelRecord {
                name: name.into(),
                rows,
                n_in: k,
                n_out: n,
                best_s: best,
                gflops: d.flops(rows) as f64 / best / 1e9,
            });
        }
    }
    out
}

/// One pipeline measurement.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PipelineRecord {
    pub method: String,
    pub protocol: String,
    pub precision: String,
    pub points: usize,
    pub threads: usize,
    /// Best wall time per cloud, seconds.
    pub best_s: f64,
    /// Median wall time per cloud, seconds.
    pub median_s: f64,
    pub reps: usize,
    /// MLP work per cloud (dense-layer FLOPs), GFLOP.
    pub mlp_gflop: f64,
    /// CPU seconds inside dense-layer calls per cloud (all threads).
    pub kernel_cpu_s: f64,
    /// Dense-layer GFLOP/s per core while inside the kernels.
    pub kernel_gflops_per_core: f64,
    /// Patches (paper) or tiles (preserve) processed.
    pub patches: usize,
    /// Process CPU seconds per cloud (median run; all threads).
    pub cpu_s: f64,
    /// Seconds threads spent runnable but waiting for a core (median run): the shared-machine
    /// noise.
    pub wait_s: f64,
    /// MLP GFLOP over process CPU seconds: everything included, per core.
    pub overall_gflops_per_core: f64,
}

/// `(cpu_ns, runqueue_wait_ns)` summed over this process's live threads, from
/// `/proc/self/task/*/schedstat` (Linux); `None` elsewhere.
pub fn process_sched_ns() -> Option<(u64, u64)> {
    let mut cpu = 0u64;
    let mut wait = 0u64;
    for e in std::fs::read_dir("/proc/self/task").ok()? {
        let p = e.ok()?.path().join("schedstat");
        let text = std::fs::read_to_string(p).ok()?;
        let mut it = text.split_whitespace();
        cpu += it.next()?.parse::<u64>().ok()?;
        wait += it.next()?.parse::<u64>().ok()?;
    }
    Some((cpu, wait))
}

/// A run's method as `bench-scan` names it (`gpcd-fit coarse_draws=1`: parameters included, so
/// two runs of one method tell apart), without the precision, which has its own column.
fn method_label(spec: &MethodSpec) -> String {
    let mut s = spec.clone();
    s.params.retain(|(k, _)| k != "precision");
    crate::scan::label(&s)
}

/// Runs each (method, protocol, precision) `reps` times on `cloud` (after one warm-up run).
pub fn pipeline_bench(
    cloud: &[Point3],
    runs: &[(MethodSpec, Protocol)],
    reps: usize,
    mut on_record: impl FnMut(&PipelineRecord),
) -> Result<Vec<PipelineRecord>> {
    let mut out = Vec::new();
    for (spec, protocol) in runs {
        let method = registry::build_cloud(spec, *protocol)?;
        let prec: String = spec.param("precision", "f32".to_string())?;
        // Warm-up (page faults, AMX weight packing, thread pool).
        let warm = method.run(cloud, &StepControl::UNLIMITED, &Progress::default())?;
        let mut times = Vec::new();
        let mut runs = Vec::new();
        kernels::enable_stats(true);
        for _ in 0..reps.max(1) {
            kernels::reset_stats();
            let s0 = process_sched_ns().unwrap_or((0, 0));
            let t = Instant::now();
            let r = method.run(cloud, &StepControl::UNLIMITED, &Progress::default());
            let wall = t.elapsed().as_secs_f64();
            let s1 = process_sched_ns().unwrap_or((0, 0));
            let (f, k) = kernels::stats();
            if let Err(e) = r {
                kernels::enable_stats(false);
                return Err(e);
            }
            times.push(wall);
            runs.push((
                wall,
                f,
                k,
                (s1.0 - s0.0) as f64 * 1e-9,
                (s1.1 - s0.1) as f64 * 1e-9,
            ));
        }
        kernels::enable_stats(false);
        times.sort_by(f64::total_cmp);
        runs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (_, flops, kern, cpu, wait) = runs[runs.len() / 2];
        let rec = PipelineRecord {
            method: method_label(spec),
            protocol: method.protocol().to_string(),
            precision: prec,
            points: cloud.len(),
            threads: rayon::current_num_threads(),
            best_s: times[0],
            median_s: times[times.len() / 2],
            reps: times.len(),
            mlp_gflop: flops as f64 / 1e9,
            kernel_cpu_s: kern,
            kernel_gflops_per_core: if kern > 0.0 {
                flops as f64 / kern / 1e9
            } else {
                0.0
            },
            patches: warm.report.patches,
            cpu_s: cpu,
            wait_s: wait,
            overall_gflops_per_core: if cpu > 0.0 {
                flops as f64 / cpu / 1e9
            } else {
                0.0
            },
        };
        on_record(&rec);
        out.push(rec);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_runs_label_names_its_parameters_but_not_its_precision() {
        let spec = MethodSpec::parse("gpcd-fit:coarse_draws=1,precision=bf16").unwrap();
        let label = method_label(&spec);
        assert!(label.starts_with("gpcd-fit"), "{label}");
        assert!(label.contains("coarse_draws"), "{label}");
        assert!(
            !label.contains("precision") && !label.contains("bf16"),
            "{label}"
        );
        assert_ne!(
            label,
            method_label(&MethodSpec::parse("gpcd-fit").unwrap()),
            "two runs of one method must tell apart"
        );
    }
}
