//! `gpcd bench-las`: points/s of `gpcd clean` on a generated street scan, LAS and LAZ, next to
//! PDAL's `filters.outlier` when a `pdal` binary is installed.

use anyhow::Context;
use gpcd::denoise::Denoiser;
use gpcd::las::memory::{mib, parse_size, peak_rss};
use gpcd::las::synth::{SynthSpec, write_street_scan};
use gpcd::las::{CleanOptions, clean_file};
use gpcd::model::registry::{MethodSpec, build, for_surveys};
use std::path::PathBuf;
use std::time::Instant;

/// Benchmark LAS/LAZ cleaning on a generated mobile-mapping street scan.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Points in the generated scan.
    #[arg(long, default_value_t = 10_000_000)]
    pub points: u64,

    /// Working folder (generated inputs, outputs, scratch). Reused inputs are not regenerated.
    #[arg(long, default_value = "target/bench-las")]
    pub dir: PathBuf,

    /// Method to run (see `gpcd methods`), or `io-only`: a method that moves nothing, to
    /// measure the pipeline itself (scan, tiling, spills, write).
    #[arg(long, default_value = "laplacian")]
    pub method: String,

    /// Method parameter `key=value` (repeatable).
    #[arg(long = "param", value_name = "K=V")]
    pub params: Vec<String>,

    /// Memory budget for each clean (e.g. 2GiB).
    #[arg(long, default_value = "2GiB")]
    pub max_memory: String,

    /// Point format of the generated scan (LAS 1.4).
    #[arg(long, default_value_t = 7)]
    pub point_format: u8,

    /// Containers to run: `las`, `laz` or both (comma separated).
    #[arg(long, default_value = "las,laz")]
    pub formats: String,

    /// Only generate the inputs.
    #[arg(long)]
    pub generate_only: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.dir)
        .with_context(|| format!("creating {}", args.dir.display()))?;
    let budget = parse_size(&args.max_memory)?;
    // As `gpcd clean` runs it: the method's survey defaults, then --param.
    let spec = for_surveys(&MethodSpec {
        name: args.method.clone(),
        weights: None,
        params: crate::cli::denoise::parse_params(&args.params)?,
    })?;
    let method: Box<dyn Denoiser> = if args.method == "io-only" {
        Box::new(gpcd::denoise::Identity)
    } else {
        build(&spec)?
    };
    println!(
        "| input | points | MB | method | wall s | points/s | scan | partition | denoise | write | peak RSS |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let mut relabelled = false;
    for ext in args.formats.split(',').map(str::trim) {
        let compress = match ext {
            "las" => false,
            "laz" => true,
            other => anyhow::bail!("--formats: unknown container {other:?}"),
        };
        let input = args.dir.join(format!(
            "street-{}-pf{}.{ext}",
            args.points, args.point_format
        ));
        if !input.exists() {
            let t = Instant::now();
            let tmp = args.dir.join(format!(".gen-{}.{ext}", std::process::id()));
            write_street_scan(
                &tmp,
                &SynthSpec {
                    points: args.points,
                    seed: 7,
                    minor: 4,
                    format: args.point_format,
                    compress,
                    vlrs: true,
                    evlrs: 1,
                    profile_step: 0.02,
                    rays_per_profile: 2000,
                    ..SynthSpec::default()
                },
            )?;
            std::fs::rename(&tmp, &input)?;
            eprintln!(
                "generated {} in {:.1} s",
                input.display(),
                t.elapsed().as_secs_f64()
            );
        }
        if args.generate_only {
            continue;
        }
        let output = args.dir.join(format!("cleaned-{}.{ext}", args.points));
        let opts = CleanOptions {
            memory_budget: budget.saturating_sub(gpcd::las::memory::planning_baseline()),
            progress: true,
            // As `gpcd clean` runs them: flag-only methods move nothing, so no noise estimate
            // for a displacement bound.
            max_move_sigmas: if args.method.starts_with("outlier") || args.method == "io-only" {
                None
            } else {
                CleanOptions::default().max_move_sigmas
            },
            ..CleanOptions::default()
        };
        let s = clean_file(&input, &output, method.as_ref(), None, &opts)?;
        relabelled |= s.laz_relabelled;
        let mb = std::fs::metadata(&input).map(|m| m.len()).unwrap_or(0) as f64 / 1e6;
        println!(
            "| {} | {} | {:.0} | {} | {:.2} | {:.0} | {:.2} | {:.2} | {:.2} | {:.2} | {} |",
            input.file_name().unwrap_or_default().to_string_lossy(),
            s.points_in,
            mb,
            s.method,
            s.wall,
            s.points_in as f64 / s.wall.max(1e-9),
            s.times.scan,
            s.times.partition,
            s.times.denoise,
            s.times.write,
            s.peak_rss.or_else(peak_rss).map(mib).unwrap_or_default()
        );
        let _ = std::fs::remove_file(&output);
        pdal_row(&input, s.points_in, &args.dir, ext);
    }
    println!(
        "(short sorts of the fits and k-NN selections: {}; gpcd-fit's feature pooling: {})",
        gpcd::util::order::sort_path(),
        gpcd::model::fit::features::pool_path()
    );
    if relabelled {
        println!(
            "(LAZ write: only the classification layer coded again, every other layer copied from the input's chunks)"
        );
    }
    Ok(())
}

/// Times `pdal translate IN OUT outlier` (statistical, mean_k 8, multiplier 2: PDAL's
/// defaults, classifying noise as 7) when PDAL is installed.
fn pdal_row(input: &std::path::Path, points: u64, dir: &std::path::Path, ext: &str) {
    let have = std::process::Command::new("pdal")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !have {
        println!("| (PDAL filters.outlier: `pdal` not installed) | | | | | | | | | | |");
        return;
    }
    let out = dir.join(format!("pdal-out.{ext}"));
    let t = Instant::now();
    let st = std::process::Command::new("pdal")
        .arg("translate")
        .arg(input)
        .arg(&out)
        .arg("outlier")
        .status();
    let wall = t.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(&out);
    match st {
        Ok(s) if s.success() => println!(
            "| {} | {points} | | pdal filters.outlier | {wall:.2} | {:.0} | | | | | |",
            input.file_name().unwrap_or_default().to_string_lossy(),
            points as f64 / wall.max(1e-9)
        ),
        _ => println!("| (PDAL run failed) | | | | | | | | | | |"),
    }
}
