//! `gpcd clean`: out-of-core LAS/LAZ cleaning, one file or a whole folder.

use anyhow::bail;
use gpcd::denoise::Denoiser;
use gpcd::las::batch::{Batch, OutputFormat, Shard};
use gpcd::las::memory::{mib, parse_size, peak_rss, planning_baseline};
use gpcd::las::{CleanOptions, CleanSummary, Ignore, ModelFrame, NoiseMark};
use gpcd::model::registry::{METHODS, MethodSpec, build, for_surveys};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// Whether report lines go to stderr: when the cleaned file itself is written to stdout.
static REPORT_TO_STDERR: AtomicBool = AtomicBool::new(false);

/// `println!` for the command's report (stderr while stdout carries the output file).
macro_rules! report {
    ($($t:tt)*) => {
        if REPORT_TO_STDERR.load(Ordering::Relaxed) {
            eprintln!($($t)*)
        } else {
            println!($($t)*)
        }
    };
}

/// Clean LAS/LAZ survey files (or every .las/.laz in a folder) out of core.
///
/// Only X/Y/Z change (re-quantised with the file's scale/offset; header bounds updated); every
/// other byte of every point record, all VLRs/EVLRs, the point format and the version are kept,
/// and points keep their input order. Output appears atomically or not at all. LAZ or LAS
/// output follows the output extension.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input .las/.laz file, or a folder: every .las/.laz directly inside it is cleaned.
    /// `-` reads a LAS or LAZ file from stdin (spooled to the scratch folder first: cleaning
    /// reads the points twice).
    pub input: PathBuf,

    /// Output file (.las or .laz), or the output folder in folder mode (created if missing).
    /// `-` writes the cleaned file to stdout (LAS, or LAZ with `--format laz`; the report
    /// goes to stderr), for pipelines such as `pdal pipeline --stdin` or `curl … | gpcd clean`.
    #[arg(short, long)]
    pub output: PathBuf,

    /// Method (see `gpcd methods`). `auto` (default) classifies outliers and moves no point,
    /// as survey tools do: `outlier-stat` flags, --noise-class marks. Name a method to smooth
    /// (moves points): laplacian, bilateral, jet, gpcd-fit, gpcd-psr, … Some run with survey
    /// defaults here: gpcd-fit without its tangential UniNet passes (closer to the surface on
    /// street surveys, 2.7× as fast; `--param uninet=on` brings them back).
    #[arg(long, default_value = "auto")]
    pub method: String,

    /// Method parameter `key=value` (repeatable; units per method, lengths in metres for
    /// classical methods).
    #[arg(long = "param", value_name = "K=V")]
    pub params: Vec<String>,

    /// Weights file for learned methods (default: the method's survey weights where it has
    /// some, for gpcd-fit embedded:gpcd-fit-survey.safetensors, else its own default).
    #[arg(long)]
    pub weights: Option<PathBuf>,

    /// With a smoothing method: also mark outliers (--noise-class) and leave their coordinates
    /// alone, instead of ignoring outlier flags. The flags come from --noise-method (run first
    /// on each patch) and from the method itself. Always on with `--method auto`.
    #[arg(long)]
    pub classify_noise: bool,

    /// How outliers are marked: `low` = ASPRS class 7 (low point / noise; the PDAL/LAStools
    /// convention), `high` = class 18 (high noise, LAS 1.4), `withheld` = the withheld flag
    /// (classification kept).
    #[arg(long, default_value = "low", value_parser = ["low", "high", "withheld"])]
    pub noise_class: String,

    /// Leave noise out of the output instead of marking it: the outliers this run finds
    /// (implies --classify-noise) and the points already classified as noise (7, 18). The
    /// header's point counts (total and by return) follow. Off by default: surveys keep every
    /// point.
    #[arg(long)]
    pub remove_noise: bool,

    /// Points left out of denoising — never neighbours, never moved, never re-flagged,
    /// written back as they were: a comma-separated list of ASPRS classes and `withheld`, or
    /// `none`. Default: points already classified as noise (7, 18) and withheld points.
    #[arg(long, value_name = "LIST", default_value = "7,18,withheld")]
    pub ignore_class: String,

    /// Outlier flagging method used with --classify-noise: a method name, or `none` to use only
    /// flags the main method sets. Default: `outlier-stat` when that method is available.
    #[arg(long)]
    pub noise_method: Option<String>,

    /// Parameter `key=value` for --noise-method (repeatable).
    #[arg(long = "noise-param", value_name = "K=V")]
    pub noise_params: Vec<String>,

    /// Memory limit for the whole command (e.g. 2GiB, 512MiB, 8GB), shared by --jobs files.
    #[arg(long, default_value = "2GiB")]
    pub max_memory: String,

    /// Noise standard deviation in metres, converted to the file's units (feet, US survey
    /// feet: from its WKT or GeoTIFF CRS record; files without one are taken as metres;
    /// refused for files in degrees). Default: estimated per tile as the median
    /// nearest-neighbour distance (the local point spacing).
    #[arg(long, value_name = "METRES")]
    pub noise_scale: Option<f64>,

    /// Frame the method works in: `metres` (classical methods; their lengths are metres
    /// whatever the file's unit), `model` (learned backbones:
    /// scaled so the noise scale is --model-noise units), or `auto` (model for score, psr,
    /// gpcd-*; metres otherwise).
    #[arg(long, default_value = "auto")]
    pub frame: String,

    /// Noise level in model units that learned backbones were trained on (fraction of the
    /// unit-sphere radius).
    #[arg(long, default_value_t = 0.015)]
    pub model_noise: f64,

    /// Add an f32 extra-bytes dimension `gpcd_displacement` (metres moved), described in the
    /// LAS 1.4 Extra Bytes VLR.
    #[arg(long)]
    pub displacement_field: bool,

    /// Largest displacement of a point, in standard deviations of the noise estimated per tile
    /// (local plane fits): a smoothing method never moves a point further. `inf` = no bound.
    #[arg(long, value_name = "SIGMAS", default_value_t = gpcd::las::MAX_MOVE_SIGMAS)]
    pub max_move_sigmas: f64,

    /// Halo ring width around each tile, in metres (converted like --noise-scale). Default:
    /// from the point density (twice the engine's halo around a typical patch).
    #[arg(long, value_name = "METRES")]
    pub halo: Option<f64>,

    /// Files cleaned in parallel in folder mode (the memory limit is split between them).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,

    /// Folder mode: clean only shard I of N (0 <= I < N), for array jobs on a cluster
    /// scheduler, e.g. `--shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT` or
    /// `--shard $JOB_COMPLETION_INDEX/N` (Kubernetes Indexed Job). A file's shard follows from
    /// its name alone; the N shards together produce exactly the files of one run.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,

    /// Folder mode: leave out files whose output already exists (outputs appear atomically,
    /// so a re-run after an interruption resumes with the files not yet done).
    #[arg(long)]
    pub skip_existing: bool,

    /// Folder mode: clean each file on its own, without the border points of its neighbours
    /// as halos (by default the files whose boxes lie within the halo width of each other are
    /// cleaned as one surface, so no seam shows at tile edges).
    #[arg(long)]
    pub no_folder_halos: bool,

    /// Folder for scratch files (default: the output's folder). Needs about 50 bytes per point.
    #[arg(long)]
    pub temp_dir: Option<PathBuf>,

    /// Output format in folder mode and for `-o -`: `las`, `laz`, or `same` as each input.
    #[arg(long, value_parser = super::common::named::<OutputFormat>(), default_value = "same")]
    pub format: OutputFormat,

    /// The survey's trajectory, for `--method beam` (points moved only along their own
    /// beams): a text file of `time x y z` lines (optionally `time x y z roll pitch
    /// heading`; whitespace or commas; `#` comments; one header line allowed), time in the
    /// LAS files' GPS time base, positions of the scanner's optical centre in their CRS and
    /// units, times strictly increasing. Each point's beam origin is the position
    /// interpolated at its GPS time; points outside the trajectory's span are counted and
    /// left unmoved. Needs a point format with GPS time (1, 3-10).
    #[arg(long, value_name = "FILE")]
    pub trajectory: Option<PathBuf>,

    /// With --trajectory: the field saying which laser of a multi-beam scanner measured
    /// each point, e.g. an extra dimension `ring` (as Velodyne/Ouster exports write it),
    /// `user_data` or `scanner_channel`. `--method beam` then also estimates and removes each
    /// laser's range offset (its calibration error, a few cm) per point source ID (sweep or
    /// pass), before smoothing; moves stay within --max-move-sigmas.
    #[arg(long, value_name = "NAME", requires = "trajectory")]
    pub laser_field: Option<String>,

    /// LAZ to LAZ: compress every record again even when only classes change. By default a
    /// classify-only clean of LAS 1.4 LAZ (point formats 6-8) codes the classification layer
    /// alone and copies every other layer of the input's chunks (the same points, the
    /// input's chunking, about 1.6x faster end to end); this option re-chunks the output with
    /// LASzip's default chunks instead.
    #[arg(long)]
    pub full_recompress: bool,

    /// Also write the summary (all files) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn known(name: &str) -> bool {
    METHODS.iter().any(|m| m.0 == name)
}

fn is_learned(name: &str) -> bool {
    matches!(name, "score" | "psr") || name.starts_with("gpcd")
}

fn print_summary(s: &CleanSummary) {
    report!(
        "{} -> {}: {} points in, {} out (point format {}, {} -> {} B/record)",
        s.input.display(),
        s.output.display(),
        s.points_in,
        s.points_out,
        s.point_format,
        s.record_len_in,
        s.record_len_out
    );
    report!(
        "  method {}: moved {} points, mean displacement {:.4} m, p99 {:.4} m, max {:.4} m",
        s.method,
        s.moved,
        s.mean_displacement,
        s.p99_displacement,
        s.max_displacement
    );
    if let Some(n) = s.noise_sigma {
        report!(
            "  noise σ {:.4} m (median of tiles; {:.4}..{:.4}); {} points' moves cut to the bound",
            n[1],
            n[0],
            n[2],
            s.bounded
        );
    }
    if s.removed > 0 {
        report!(
            "  {} noise points left out of the output (--remove-noise)",
            s.removed
        );
    }
    if s.outside_trajectory > 0 {
        report!(
            "  {} points' GPS time lies outside the trajectory: no beam origin, left unmoved",
            s.outside_trajectory
        );
    }
    if s.ignored > 0 {
        report!(
            "  {} points left out (--ignore-class): kept as they were",
            s.ignored
        );
    }
    if let Some(u) = &s.units {
        report!("  units: {}", u.describe());
    }
    if s.dropped_copc > 0 {
        report!(
            "  COPC: {} COPC record(s) left out; the output is plain {} in input order (not COPC)",
            s.dropped_copc,
            if s.output
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("laz"))
            {
                "LAZ"
            } else {
                "LAS"
            }
        );
    }
    let ns = match s.noise_scale {
        Some(n) if s.noise_scale_given => format!("{:.4} m (given)", n[0]),
        Some(n) => format!(
            "{:.4} m median of per-tile estimates ({:.4}..{:.4})",
            n[1], n[0], n[2]
        ),
        None => "not used (metres frame)".to_string(),
    };
    let from_files = if s.context_points > 0 {
        format!(", {} border points of neighbouring files", s.context_points)
    } else {
        String::new()
    };
    report!(
        "  tiles {} (largest {} points, limit {}), halo {:.2} m ({} halo points{from_files}), noise scale {ns}",
        s.tiles,
        s.largest_tile,
        s.max_tile_points,
        s.halo_width,
        s.halo_points
    );
    if s.withheld > 0 {
        report!(
            "  flagged {} outliers; {} newly withheld",
            s.flagged,
            s.withheld
        );
    } else if s.flagged > 0 || !s.class_changes.is_empty() {
        let changes: Vec<String> = s
            .class_changes
            .iter()
            .map(|(f, t, n)| format!("{f}->{t}: {n}"))
            .collect();
        report!(
            "  flagged {} outliers; class changes: {}",
            s.flagged,
            if changes.is_empty() {
                "none (pass --classify-noise to mark them as class 7)".to_string()
            } else {
                changes.join(", ")
            }
        );
    }
    if s.laz_relabelled {
        report!(
            "  LAZ: classification layer coded again, every other layer copied from the input's chunks"
        );
    }
    let pps = if s.wall > 0.0 {
        s.points_in as f64 / s.wall
    } else {
        0.0
    };
    report!(
        "  wall {:.2} s ({:.0} points/s; scan {:.2}, partition {:.2}, denoise {:.2}, write {:.2}); peak RSS {} (budget {})",
        s.wall,
        pps,
        s.times.scan,
        s.times.partition,
        s.times.denoise,
        s.times.write,
        s.peak_rss.map(mib).unwrap_or_else(|| "n/a".into()),
        mib(s.memory_budget)
    );
}

/// The main method, the weights it loads (where it names some) and the method:
/// `--method auto` is the outlier classifier (nothing moves).
fn main_method(args: &Args) -> anyhow::Result<(String, Option<PathBuf>, Box<dyn Denoiser>)> {
    let params = crate::cli::denoise::parse_params(&args.params)?;
    let spec = |name: &str| MethodSpec {
        name: name.into(),
        weights: args.weights.clone(),
        params: params.clone(),
    };
    if args.method != "auto" {
        // A method's survey defaults (registry::SURVEY_PARAMS, SURVEY_WEIGHTS) first;
        // --param and --weights win.
        let survey = for_surveys(&spec(&args.method))?;
        return Ok((args.method.clone(), survey.weights.clone(), build(&survey)?));
    }
    let (name, defaults) = CLASSIFY_ONLY;
    // The defaults first: a --param of the same name comes later and wins.
    Ok((
        name.to_string(),
        None,
        build(&spec(name).with_defaults(defaults))?,
    ))
}

/// What `--method auto` runs: outlier flags only, no point moved. k = 8, alpha = 4: on
/// synthetic street scans with 0.5 % injected outliers, precision 0.970 / 0.977 and recall
/// 0.943 / 0.949 on the tuning seeds (2001, 2002), 0.975 / 0.984 and 0.922 / 0.944 on held-out
/// seeds 7, 8; the method's own default (k = 16, alpha = 1) flags ten times too many (precision
/// 0.09). `cargo run --release --example las_noise_pr` reproduces the table (BENCHMARKS.md).
const CLASSIFY_ONLY: (&str, &[(&str, &str)]) = ("outlier-stat", &[("k", "8"), ("alpha", "4")]);

/// The outlier flagger run before the main method under --classify-noise.
fn noise_flagger(args: &Args, method_name: &str) -> anyhow::Result<Option<Box<dyn Denoiser>>> {
    if args.method == "auto" {
        if args.noise_method.is_some() {
            bail!(
                "--noise-method chooses the flagger for a smoothing --method; with auto, pass --method outlier-radius (or another flagger) instead"
            );
        }
        return Ok(None);
    }
    if !(args.classify_noise || args.remove_noise) {
        if args.noise_method.is_some() {
            bail!("--noise-method needs --classify-noise or --remove-noise");
        }
        return Ok(None);
    }
    let name = match args.noise_method.as_deref() {
        Some("none") => None,
        Some(n) => Some(n.to_string()),
        None if known("outlier-stat") && method_name != "outlier-stat" => {
            Some("outlier-stat".to_string())
        }
        None => {
            if !method_name.starts_with("outlier") {
                eprintln!(
                    "warning: no outlier method is available; only flags set by {method_name} become class 7"
                );
            }
            None
        }
    };
    name.map(|n| {
        Ok(build(&MethodSpec {
            name: n,
            weights: None,
            params: crate::cli::denoise::parse_params(&args.noise_params)?,
        })?)
    })
    .transpose()
}

/// Parses `--ignore-class`.
fn ignore_set(list: &str) -> anyhow::Result<Ignore> {
    let mut ig = Ignore::NONE;
    if list.trim() == "none" {
        return Ok(ig);
    }
    for item in list.split(',').map(str::trim).filter(|t| !t.is_empty()) {
        if item == "withheld" {
            ig.withheld = true;
            continue;
        }
        match item.parse::<u8>() {
            Ok(c) => ig.classes[c as usize] = true,
            Err(_) => bail!(
                "--ignore-class {item:?}: expected ASPRS class numbers (0-255), `withheld`, or `none`"
            ),
        }
    }
    Ok(ig)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (method_name, weights, method) = main_method(&args)?;
    let flagger = noise_flagger(&args, &method_name)?;
    let frame = match args.frame.as_str() {
        "metres" | "meters" => ModelFrame::Metres,
        "model" => ModelFrame::Model {
            noise_fraction: args.model_noise,
        },
        "auto" if is_learned(&method_name) => ModelFrame::Model {
            noise_fraction: args.model_noise,
        },
        "auto" => ModelFrame::Metres,
        other => bail!("--frame {other:?}: expected auto, metres or model"),
    };
    if !(args.model_noise > 0.0 && args.model_noise.is_finite()) {
        bail!("--model-noise must be a positive number");
    }
    if let Some(s) = args.noise_scale
        && !(s > 0.0 && s.is_finite())
    {
        bail!("--noise-scale must be a positive number of metres");
    }
    if let Some(h) = args.halo
        && !(h >= 0.0 && h.is_finite())
    {
        bail!("--halo must be a non-negative number of metres");
    }
    if args.max_move_sigmas.is_nan() || args.max_move_sigmas <= 0.0 {
        bail!("--max-move-sigmas must be a positive number (or inf for no bound)");
    }
    let trajectory = match &args.trajectory {
        Some(p) => Some(std::sync::Arc::new(gpcd::las::Trajectory::load(p)?)),
        None => None,
    };
    let limit = parse_size(&args.max_memory)?;
    let baseline = planning_baseline();
    let piped = Piped::open(&args)?;
    if let Some(w) = &weights {
        report!("method {method_name}: weights {}", w.display());
    }
    let mut batch = match &piped {
        Some(p) => Batch::plan(&p.input, &p.output, OutputFormat::Same)?,
        None => Batch::plan(&args.input, &args.output, args.format)?,
    };
    if let Some(shard) = args.shard {
        if !batch.folder {
            bail!("--shard splits a folder: give a folder as the input");
        }
        batch.shard(shard);
    }
    if args.skip_existing {
        let done = batch.skip_existing();
        if !done.is_empty() {
            report!(
                "{} file(s) left out: their outputs exist (--skip-existing)",
                done.len()
            );
        }
    }
    if batch.pairs.is_empty() {
        report!("nothing to clean: no file of this shard is left to do");
        return Ok(());
    }
    let jobs = batch.jobs(args.jobs);
    let opts = CleanOptions {
        memory_budget: Batch::memory_share(limit, baseline, jobs)?,
        classify_noise: args.classify_noise || args.remove_noise || args.method == "auto",
        remove_noise: args.remove_noise,
        ignore: ignore_set(&args.ignore_class)?,
        noise_mark: NoiseMark::ALL
            .iter()
            .find(|(n, _)| *n == args.noise_class)
            .map(|(_, m)| *m)
            .unwrap_or(NoiseMark::Class(gpcd::las::NOISE_CLASS)),
        noise_scale: args.noise_scale,
        frame,
        displacement_field: args.displacement_field,
        halo: args.halo,
        temp_dir: args.temp_dir.clone(),
        compress: None,
        progress: jobs == 1,
        // Classification alone moves nothing: no noise estimate needed.
        max_move_sigmas: (args.method != "auto" && args.max_move_sigmas.is_finite())
            .then_some(args.max_move_sigmas),
        trajectory,
        laser_field: args.laser_field.clone(),
        relabel_layers: !args.full_recompress,
        ..CleanOptions::default()
    };
    let halos = if batch.folder && !args.no_folder_halos && batch.all_inputs.len() > 1 {
        let mut spec = method.tile_spec();
        if let Some(f) = &flagger {
            spec.halo = spec.halo.max(f.tile_spec().halo);
        }
        let parent = args.temp_dir.clone().unwrap_or_else(|| args.output.clone());
        let h = batch.folder_halos(args.halo, spec, &opts.ignore, &parent)?;
        report!(
            "halos across files: {} border points within {:.2} file units of the tiles' edges",
            h.ring_points,
            h.width
        );
        Some(h)
    } else {
        None
    };
    let results = batch.run(
        jobs,
        method.as_ref(),
        flagger.as_deref(),
        &opts,
        halos.as_ref(),
    );
    let mut failed = Vec::new();
    let mut ok = Vec::new();
    for (r, (input, _)) in results.into_iter().zip(&batch.pairs) {
        match r {
            Ok(s) => {
                print_summary(&s);
                ok.push(s);
            }
            Err(e) if !batch.folder => bail!("{e}"),
            Err(e) => {
                eprintln!("error: {e}");
                failed.push(input.display().to_string());
            }
        }
    }
    if batch.folder {
        let pts: u64 = ok.iter().map(|s| s.points_in).sum();
        report!(
            "{} of {} files cleaned, {} points; peak RSS {} (limit {})",
            ok.len(),
            batch.pairs.len(),
            pts,
            peak_rss().map(mib).unwrap_or_else(|| "n/a".into()),
            mib(limit)
        );
    }
    if let Some(j) = &args.json {
        let text = serde_json::to_string_pretty(&ok)?;
        gpcd::io::atomic::write_atomic(j, |w| {
            use std::io::Write;
            w.write_all(text.as_bytes()).map_err(gpcd::Error::IoPlain)
        })?;
    }
    if let Some(p) = &piped {
        p.send_output()?;
    }
    match (failed.len(), batch.pairs.len()) {
        (0, _) => Ok(()),
        (f, n) => bail!("{f} of {n} files failed: {}", failed.join(", ")),
    }
}

/// `-` as input or output: stdin spooled to a scratch file, stdout fed from one.
struct Piped {
    input: PathBuf,
    output: PathBuf,
    to_stdout: bool,
    /// Holds the spooled input and the output until they are sent; removed on drop.
    _scratch: gpcd::las::spill::Scratch,
}

impl Piped {
    /// `None` unless the input or the output is `-`.
    fn open(args: &Args) -> anyhow::Result<Option<Piped>> {
        let dash = |p: &Path| p.as_os_str() == "-";
        let (from_stdin, to_stdout) = (dash(&args.input), dash(&args.output));
        if !from_stdin && !to_stdout {
            return Ok(None);
        }
        if args.input.is_dir() {
            bail!("-o - writes one file to stdout: the input must be a file, not a folder");
        }
        if args.shard.is_some() {
            bail!("--shard splits a folder: give a folder as the input");
        }
        let parent = args.temp_dir.clone().unwrap_or_else(|| {
            if to_stdout {
                std::env::temp_dir()
            } else {
                args.output
                    .parent()
                    .filter(|p| !p.as_os_str().is_empty())
                    .map(Path::to_path_buf)
                    .unwrap_or_else(|| PathBuf::from("."))
            }
        });
        let scratch = gpcd::las::spill::Scratch::new(&parent)?;
        let input = if from_stdin {
            let p = scratch.path().join("stdin.las");
            let mut f = std::fs::File::create(&p)?;
            let n = std::io::copy(&mut std::io::stdin().lock(), &mut f)?;
            f.flush()?;
            if n == 0 {
                bail!("stdin: no data (expected a LAS or LAZ file)");
            }
            p
        } else {
            args.input.clone()
        };
        let output = if to_stdout {
            let laz = match args.format {
                OutputFormat::Laz => true,
                OutputFormat::Las => false,
                OutputFormat::Same => gpcd::las::LasLayout::open(&input)?.compressed,
            };
            REPORT_TO_STDERR.store(true, Ordering::Relaxed);
            scratch
                .path()
                .join(if laz { "stdout.laz" } else { "stdout.las" })
        } else {
            args.output.clone()
        };
        Ok(Some(Piped {
            input,
            output,
            to_stdout,
            _scratch: scratch,
        }))
    }

    /// Copies the finished output to stdout (nothing when the output was a file).
    fn send_output(&self) -> anyhow::Result<()> {
        if !self.to_stdout || !self.output.exists() {
            return Ok(());
        }
        let mut f = std::fs::File::open(&self.output)?;
        let mut out = std::io::stdout().lock();
        std::io::copy(&mut f, &mut out)?;
        out.flush()?;
        Ok(())
    }
}
