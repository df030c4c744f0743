//! `gpcd clean`: out-of-core LAS/LAZ cleaning, one file or a whole folder.

use anyhow::{Context, bail};
use gpcd::denoise::Denoiser;
use gpcd::denoise::registry::{METHODS, MethodSpec, build};
use gpcd::las::memory::{current_rss, mib, parse_size, peak_rss};
use gpcd::las::{CleanOptions, CleanSummary, ModelFrame, clean_file};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Clean LAS/LAZ survey files (or every .las/.laz in a folder) out of core.
///
/// Only X/Y/Z change (re-quantised with the file's scale/offset; header bounds updated); every
/// other byte of every point record, all VLRs/EVLRs, the point format and the version are kept,
/// and points keep their input order. Output appears atomically or not at all. LAZ or LAS
/// output follows the output extension.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input .las/.laz file, or a folder: every .las/.laz directly inside it is cleaned.
    pub input: PathBuf,

    /// Output file (.las or .laz), or the output folder in folder mode (created if missing).
    #[arg(short, long)]
    pub output: PathBuf,

    /// Denoising method (see `gpcd methods`). `auto` = gpcd-psr when its weights are found
    /// (models/ and ../shared/models), else laplacian.
    #[arg(long, default_value = "auto")]
    pub method: String,

    /// Method parameter `key=value` (repeatable; units per method, lengths in metres for
    /// classical methods).
    #[arg(long = "param", value_name = "K=V")]
    pub params: Vec<String>,

    /// Weights file for learned methods.
    #[arg(long)]
    pub weights: Option<PathBuf>,

    /// Mark outliers as ASPRS class 7 (low point / noise; PDAL/LAStools convention) and leave
    /// their coordinates alone, instead of ignoring outlier flags. The flags come from
    /// --noise-method (run first on each patch) and from the method itself.
    #[arg(long)]
    pub classify_noise: bool,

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

    /// Noise standard deviation in metres. Default: estimated per tile as the median
    /// nearest-neighbour distance (the local point spacing).
    #[arg(long, value_name = "METRES")]
    pub noise_scale: Option<f64>,

    /// Frame the method works in: `metres` (classical methods), `model` (learned backbones:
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

    /// Halo ring width around each tile, in metres. Default: from the point density (twice the
    /// engine's halo around a typical patch).
    #[arg(long, value_name = "METRES")]
    pub halo: Option<f64>,

    /// Files cleaned in parallel in folder mode (the memory limit is split between them).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,

    /// Folder for scratch files (default: the output's folder). Needs about 50 bytes per point.
    #[arg(long)]
    pub temp_dir: Option<PathBuf>,

    /// Output format in folder mode: `las`, `laz`, or `same` as each input.
    #[arg(long, default_value = "same")]
    pub format: String,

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

fn is_las(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("las") || e.eq_ignore_ascii_case("laz"))
}

fn print_summary(s: &CleanSummary) {
    println!(
        "{} -> {}: {} points in, {} out (point format {}, {} -> {} B/record)",
        s.input.display(),
        s.output.display(),
        s.points_in,
        s.points_out,
        s.point_format,
        s.record_len_in,
        s.record_len_out
    );
    println!(
        "  method {}: moved {} points, mean displacement {:.4} m, max {:.4} m",
        s.method, s.moved, s.mean_displacement, s.max_displacement
    );
    let ns = match s.noise_scale {
        Some(n) if s.noise_scale_given => format!("{:.4} m (given)", n[0]),
        Some(n) => format!(
            "{:.4} m median of per-tile estimates ({:.4}..{:.4})",
            n[1], n[0], n[2]
        ),
        None => "not used (metres frame)".to_string(),
    };
    println!(
        "  tiles {} (largest {} points, limit {}), halo {:.2} m ({} halo points), noise scale {ns}",
        s.tiles, s.largest_tile, s.max_tile_points, s.halo_width, s.halo_points
    );
    if s.flagged > 0 || !s.class_changes.is_empty() {
        let changes: Vec<String> = s
            .class_changes
            .iter()
            .map(|(f, t, n)| format!("{f}->{t}: {n}"))
            .collect();
        println!(
            "  flagged {} outliers; class changes: {}",
            s.flagged,
            if changes.is_empty() {
                "none (pass --classify-noise to mark them as class 7)".to_string()
            } else {
                changes.join(", ")
            }
        );
    }
    let pps = if s.wall > 0.0 {
        s.points_in as f64 / s.wall
    } else {
        0.0
    };
    println!(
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

pub fn run(args: Args) -> anyhow::Result<()> {
    let method_name = if args.method == "auto" {
        // gpcd-psr when its weights (shipped UniNet + backbone) can be found, else laplacian.
        let learned = MethodSpec {
            name: "gpcd-psr".into(),
            weights: args.weights.clone(),
            params: Vec::new(),
        };
        match build(&learned) {
            Ok(_) => "gpcd-psr".to_string(),
            Err(e) => {
                eprintln!("note: --method auto uses laplacian ({e})");
                "laplacian".to_string()
            }
        }
    } else {
        args.method.clone()
    };
    let spec = MethodSpec {
        name: method_name.clone(),
        weights: args.weights.clone(),
        params: crate::cli::denoise::parse_params(&args.params)?,
    };
    let method: Box<dyn Denoiser> = build(&spec)?;
    let flagger: Option<Box<dyn Denoiser>> = if args.classify_noise {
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
        match name {
            Some(n) => Some(build(&MethodSpec {
                name: n,
                weights: None,
                params: crate::cli::denoise::parse_params(&args.noise_params)?,
            })?),
            None => None,
        }
    } else {
        if args.noise_method.is_some() {
            bail!("--noise-method needs --classify-noise");
        }
        None
    };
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
    let limit = parse_size(&args.max_memory)?;
    let baseline = current_rss().unwrap_or(16 << 20);
    let jobs = args.jobs.max(1);

    let folder = args.input.is_dir();
    let pairs: Vec<(PathBuf, PathBuf)> = if folder {
        let mut inputs: Vec<PathBuf> = std::fs::read_dir(&args.input)
            .with_context(|| format!("reading {}", args.input.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && is_las(p))
            .collect();
        inputs.sort();
        if inputs.is_empty() {
            bail!("{}: no .las/.laz files inside", args.input.display());
        }
        std::fs::create_dir_all(&args.output)
            .with_context(|| format!("creating {}", args.output.display()))?;
        inputs
            .into_iter()
            .map(|i| {
                let mut o = args.output.join(i.file_name().unwrap_or_default());
                match args.format.as_str() {
                    "same" => {}
                    "las" | "laz" => {
                        o.set_extension(&args.format);
                    }
                    other => bail!("--format {other:?}: expected same, las or laz"),
                }
                Ok((i, o))
            })
            .collect::<anyhow::Result<_>>()?
    } else {
        if !is_las(&args.output) {
            bail!(
                "{}: the output must end in .las or .laz",
                args.output.display()
            );
        }
        vec![(args.input.clone(), args.output.clone())]
    };

    let jobs = jobs.min(pairs.len());
    let share = limit.saturating_sub(baseline) / jobs as u64;
    if share == 0 {
        bail!(
            "--max-memory {} is below the process baseline ({})",
            mib(limit),
            mib(baseline)
        );
    }
    let opts = CleanOptions {
        memory_budget: share,
        classify_noise: args.classify_noise,
        noise_scale: args.noise_scale,
        frame,
        displacement_field: args.displacement_field,
        halo: args.halo,
        temp_dir: args.temp_dir.clone(),
        compress: None,
        progress: jobs == 1,
        ..CleanOptions::default()
    };

    let next = AtomicUsize::new(0);
    let done: Mutex<Vec<(usize, Result<CleanSummary, String>)>> = Mutex::new(Vec::new());
    let files_bar =
        (folder && jobs > 1).then(|| gpcd::util::progress::bar(pairs.len() as u64, "files"));
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    let Some((i, o)) = pairs.get(k) else { break };
                    let r = clean_file(i, o, method.as_ref(), flagger.as_deref(), &opts)
                        .map_err(|e| e.to_string());
                    if let Some(b) = &files_bar {
                        b.inc(1);
                    }
                    if let Ok(mut d) = done.lock() {
                        d.push((k, r));
                    }
                }
            });
        }
    });
    if let Some(b) = files_bar {
        b.finish_and_clear();
    }
    let mut done = done.into_inner().unwrap_or_default();
    done.sort_by_key(|d| d.0);
    let mut failed = Vec::new();
    let mut ok = Vec::new();
    for (k, r) in done {
        match r {
            Ok(s) => {
                print_summary(&s);
                ok.push(s);
            }
            Err(e) if !folder => bail!("{e}"),
            Err(e) => {
                eprintln!("error: {e}");
                failed.push(pairs[k].0.display().to_string());
            }
        }
    }
    if folder {
        let pts: u64 = ok.iter().map(|s| s.points_in).sum();
        println!(
            "{} of {} files cleaned, {} points; peak RSS {} (limit {})",
            ok.len(),
            pairs.len(),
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
    match (failed.len(), pairs.len()) {
        (0, _) => Ok(()),
        (f, n) => bail!("{f} of {n} files failed: {}", failed.join(", ")),
    }
}
