//! `gpcd bench-speed`: backbone speed, side by side in one run.

use gpcd::bench::speed;
use gpcd::denoise::MethodSpec;
use gpcd::model::protocol::Protocol;
use std::path::PathBuf;

/// Measure, in one run: the fp32 FMA peak of this machine (micro-benchmark), the dense-layer
/// kernels (f32 AVX-512, portable gemm crate, AMX bf16) and the Score/PSR pipelines per cloud
/// (paper and point-preserving protocols, f32 and bf16) with their kernels' GFLOP/s per core.
///
/// The machine may be shared: every figure is the best of --reps runs; medians are printed
/// too so the noise is visible.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Cloud to denoise (any point format). Default: a generated 10,000-point noisy torus.
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Points of the generated cloud.
    #[arg(long, default_value_t = 10_000)]
    pub points: usize,
    /// Comma-separated registry methods, each `name[:key=value,...]` (e.g.
    /// `psr,gpcd-psr:weights=u.safetensors`).
    #[arg(long, default_value = "score,psr")]
    pub methods: String,
    /// Comma-separated protocols.
    #[arg(long, default_value = "paper,preserve", value_delimiter = ',')]
    pub protocols: Vec<Protocol>,
    /// Comma-separated precisions.
    #[arg(long, default_value = "f32,bf16", value_delimiter = ',')]
    pub precisions: Vec<String>,
    /// Timed repetitions per configuration (after one warm-up).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Skip the pipelines (peak and kernels only).
    #[arg(long)]
    pub kernels_only: bool,
    /// Print JSON lines instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let threads = rayon::current_num_threads();
    let peak = speed::peak(threads, args.reps);
    let kernels = speed::kernel_bench(args.reps);
    if args.json {
        println!("{}", serde_json::json!({"peak": peak}));
        for k in &kernels {
            println!("{}", serde_json::json!({"kernel": k}));
        }
    } else {
        println!(
            "fp32 FMA peak ({}): {:.1} GFLOP/s on 1 thread, {:.1} GFLOP/s on {} threads",
            peak.chains(),
            peak.per_core,
            peak.all,
            peak.threads
        );
        if let Some(bf) = speed::dpbf16_peak(args.reps) {
            println!(
                "AVX512_BF16 vdpbf16ps peak (64 FLOP/instr): {bf:.1} GFLOP/s on 1 thread ({:.2}x the fp32 FMA peak)",
                bf / peak.per_core
            );
        }
        println!("bf16 requests run: {}", gpcd::model::kernels::bf16_path());
        println!("dense 128->128 + bias + ReLU, 1 thread:");
        for k in &kernels {
            println!(
                "  {:<28} rows {:>5}: {:>7.1} GFLOP/s ({:.0} % of the 1-thread fp32 peak)",
                k.name,
                k.rows,
                k.gflops,
                100.0 * k.gflops / peak.per_core
            );
        }
    }
    if args.kernels_only {
        return Ok(());
    }
    let cloud = match &args.input {
        Some(p) => crate::cli::common::load_cloud(p, "--input")?.xyz,
        None => gpcd::geometry::primitives::noisy_torus(args.points, 7),
    };
    let mut runs = Vec::new();
    for m in MethodSpec::parse_list(&args.methods)? {
        for &p in &args.protocols {
            for prec in &args.precisions {
                let mut s = m.clone();
                s.params.push(("precision".into(), prec.clone()));
                runs.push((s, p));
            }
        }
    }
    if !args.json {
        println!(
            "pipelines on {} points, {threads} threads (best / median of {} runs):",
            cloud.len(),
            args.reps
        );
    }
    speed::pipeline_bench(&cloud, &runs, args.reps, |r| {
        if args.json {
            println!("{}", serde_json::json!({"pipeline": r}));
        } else {
            println!(
                "  {:<24} {:<8} {:<5} {:>6.2} s / {:>6.2} s per cloud, {:>3} patches, MLP {:>6.1} GFLOP; kernels {:>6.1} GFLOP/s per core ({:>3.0} % of peak) over {:.2} CPU-s; whole run {:.2} CPU-s ({:.1} GFLOP/s per core), {:.2} s waiting for a core",
                r.method,
                r.protocol,
                r.precision,
                r.best_s,
                r.median_s,
                r.patches,
                r.mlp_gflop,
                r.kernel_gflops_per_core,
                100.0 * r.kernel_gflops_per_core / peak.per_core,
                r.kernel_cpu_s,
                r.cpu_s,
                r.overall_gflops_per_core,
                r.wait_s
            );
        }
    })?;
    Ok(())
}
