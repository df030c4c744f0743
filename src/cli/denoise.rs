//! `gpcd denoise`: denoise one point file with any registry method.

use crate::cli::common::{check_cloud_output, cloud_grid, load_cloud_with_gaps, save_cloud};
use anyhow::bail;
use gpcd::denoise::StepControl;
use gpcd::geometry::PointCloud;
use gpcd::model::protocol::{CloudOutput, Progress, Protocol};
use gpcd::model::registry::{self, MethodSpec};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// Denoise a point cloud (any supported point format) with a learned backbone or a classical
/// method.
///
/// Coordinates are read in the file's own unit and frame and written back in the same ones.
/// Object clouds are denoised in the unit-sphere frame of the whole cloud (bounding-box
/// centre, max norm), which is the frame the published models were trained in.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input cloud (.xyz/.txt, .ply, .pcd, .npy).
    pub input: PathBuf,
    /// Output cloud; the format comes from the extension.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Method name (see `gpcd methods`): gpcd-psr (GPCD++ on PSR), gpcd-score, score, psr,
    /// bilateral, jet, laplacian, …. `auto` = gpcd-psr on the published PSR weights when
    /// ../shared/models has them, else bilateral (better than GPCD++ on our own weights so far);
    /// stderr says which ran. With --weights, `auto` is gpcd-psr.
    #[arg(long, default_value = "auto")]
    pub method: String,
    /// Gradient-ascent steps per patch (default: the method's schedule, Score 30, PSR 50).
    #[arg(long)]
    pub steps: Option<u32>,
    /// `paper`: the published protocol (Score: FPS seeds, 1000-point patches, FPS merge back
    /// to N points, so points are resampled and attributes dropped; PSR: whole cloud).
    /// `preserve`: point-preserving tiles; the output has the input's points in the input's
    /// order, attributes kept. Classical methods run the same way under both.
    #[arg(long, default_value = "preserve")]
    pub protocol: Protocol,
    /// Times the whole procedure runs, output fed back in (the Score paper uses 2 at 3 %
    /// noise). Default 1.
    #[arg(long)]
    pub iterations: Option<u32>,
    /// Weights file: for score/psr the backbone (default: ../shared/models/<method>-denoise
    /// .safetensors), for gpcd-* the UniNet (default: the embedded uninet-<backbone>); also
    /// `embedded:<name>` for a file built into the binary (`gpcd methods` lists them).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// MLP precision of the learned methods: f32 (default) or bf16 (AMX tiles where the CPU
    /// has them, else f32).
    #[arg(long)]
    pub precision: Option<String>,
    /// Extra method parameters as key=value (repeatable), e.g. -p tile=4000.
    #[arg(short = 'p', long = "param")]
    pub params: Vec<String>,
    /// Stop starting new steps after this many milliseconds (anytime result).
    #[arg(long)]
    pub deadline_ms: Option<u64>,
    /// What a point the method flagged (gpcd-scan's mixed pixels, an outlier method's
    /// outliers) becomes: `nan` (x, y, z NaN, PCL's invalid-point convention; count, order
    /// and attributes kept) or `keep` (as the method left it).
    #[arg(long, value_parser = super::common::named::<gpcd::denoise::FlaggedPoints>(), default_value = "nan")]
    pub flagged: gpcd::denoise::FlaggedPoints,
    /// Print one JSON summary line on stdout (method, protocol, points, seconds, steps,
    /// flagged).
    #[arg(long)]
    pub json: bool,
}

/// Parses `key=value` strings.
pub fn parse_params(items: &[String]) -> anyhow::Result<Vec<(String, String)>> {
    items
        .iter()
        .map(|kv| match kv.split_once('=') {
            Some((k, v)) if !k.is_empty() => Ok((k.trim().to_string(), v.trim().to_string())),
            _ => bail!("--param {kv:?}: expected key=value"),
        })
        .collect()
}

/// Builds the method spec from the common flags.
pub fn method_spec(
    method: &str,
    weights: Option<PathBuf>,
    steps: Option<u32>,
    iterations: Option<u32>,
    precision: Option<&str>,
    params: &[String],
) -> anyhow::Result<MethodSpec> {
    let mut spec = MethodSpec::named(method);
    spec.weights = weights;
    if let Some(s) = steps {
        spec.params.push(("steps".into(), s.to_string()));
    }
    if let Some(i) = iterations {
        spec.params.push(("iterations".into(), i.to_string()));
    }
    if let Some(p) = precision {
        spec.params.push(("precision".into(), p.to_string()));
    }
    spec.params.extend(parse_params(params)?);
    Ok(spec)
}

/// Runs `work` while drawing a progress bar from `progress` (patches) on stderr.
pub fn with_progress<T: Send>(
    what: &str,
    progress: &Progress,
    work: impl FnOnce() -> T + Send,
) -> T {
    let bar = gpcd::util::progress::bar(0, what);
    let finished = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|s| {
        s.spawn(|| {
            while !finished.load(Ordering::Relaxed) {
                let total = progress.total.load(Ordering::Relaxed);
                bar.set_length(total.max(1));
                bar.set_position(progress.done.load(Ordering::Relaxed));
                std::thread::sleep(Duration::from_millis(100));
            }
        });
        let out = work();
        finished.store(true, Ordering::Relaxed);
        bar.finish_and_clear();
        out
    })
}

/// The method `--method` names, resolving `auto` ([`crate::cli::common::auto_method`]).
fn chosen_method(args: &Args) -> anyhow::Result<String> {
    if args.method != "auto" {
        return Ok(args.method.clone());
    }
    if args.weights.is_some() {
        return Ok("gpcd-psr".into());
    }
    crate::cli::common::auto_method()
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let method = chosen_method(&args)?;
    let spec = method_spec(
        &method,
        args.weights.clone(),
        args.steps,
        args.iterations,
        args.precision.as_deref(),
        &args.params,
    )?;
    check_cloud_output(&args.output)?;
    gpcd::io::atomic::refuse_input_as_output(&args.input, &args.output)?;
    // Non-finite points (organised clouds' "no return" entries) pass through untouched.
    let cloud = load_cloud_with_gaps(&args.input, "input")?;
    let grid = cloud_grid(&cloud);
    let method = registry::build_cloud(&spec, args.protocol)?;
    let control = StepControl {
        deadline: args
            .deadline_ms
            .map(|ms| Instant::now() + Duration::from_millis(ms)),
        max_steps: None,
    };
    let progress = Progress::default();
    let started = Instant::now();
    let mut out: CloudOutput = with_progress("patches", &progress, || {
        method.run_grid(
            &cloud.xyz,
            grid.as_ref().map(|g| &g.pos[..]),
            &control,
            &progress,
        )
    })?;
    let seconds = started.elapsed().as_secs_f64();
    let flagged = args.flagged.apply(&mut out.points, &out.flags);
    let result = if out.preserves_order {
        let mut c = cloud.clone();
        c.xyz = out.points;
        c
    } else {
        if !cloud.attributes.is_empty() {
            eprintln!(
                "warning: the {} protocol resamples points; {} attribute column(s) dropped (use --protocol preserve to keep them)",
                method.protocol(),
                cloud.attributes.len()
            );
        }
        PointCloud::new(out.points)
    };
    save_cloud(&args.output, &result)?;
    let r = &out.report;
    if args.json {
        let line = serde_json::json!({
            "method": method.name(),
            "protocol": method.protocol(),
            "points": result.len(),
            "seconds": seconds,
            "steps": r.steps_max,
            "steps_min": r.steps_min,
            "steps_planned": r.steps_planned,
            "patches": r.patches,
            "points_processed": r.points_processed,
            "flagged": flagged,
            "flagged_as": args.flagged.name(),
            "threads": rayon::current_num_threads(),
        });
        println!("{line}");
    } else {
        eprintln!(
            "{} ({}): {} points in {:.2} s, {} patches, steps {}..{} of {}, {flagged} flagged (--flagged {})",
            method.name(),
            method.protocol(),
            result.len(),
            seconds,
            r.patches,
            r.steps_min,
            r.steps_max,
            r.steps_planned,
            args.flagged.name()
        );
    }
    Ok(())
}
