//! `gpcd train uninet` / `gpcd train backbone`: the Rust trainers.

use anyhow::{Context, bail};
use gpcd::model::backbone::GradientField;
use gpcd::model::kernels::Precision;
use gpcd::model::psr::PsrModel;
use gpcd::model::score::ScoreModel;
use gpcd::train::backbones::{Arch, TapeBackbone};
use gpcd::train::data::load_or_build;
use gpcd::train::fit_backbone::{BackboneTrainConfig, BackboneTrainer};
use gpcd::train::trainer::{RunFiles, Trainable, run as run_training};
use gpcd::train::uninet::{UniNetTrainConfig, UniNetTrainer};
use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Train UniNet or a backbone.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub what: What,
}

#[derive(clap::Subcommand, Debug)]
pub enum What {
    /// Train UniNet on top of a frozen backbone (GPCD++).
    Uninet(UninetArgs),
    /// Train a Score or PSR backbone from scratch, or fine-tune existing weights.
    Backbone(BackboneArgs),
    /// Train the scan model (`gpcd-scan`): range-image gradient steps on simulated LiDAR and
    /// depth frames (replay-data-gen's training split) with per-point ground truth.
    Scan(ScanArgs),
    /// Train the surface-fit field (`gpcd-fit`): per-step MLPs mixing multi-scale jet moves,
    /// on noisy copies of the procedural shapes and the non-test CGAL meshes.
    Fit(FitArgs),
    /// Train the tangential UniNet that runs after `gpcd-fit`'s steps (`uninet=on`), on the
    /// frozen field's own outputs (EMD to the clean points after every pass).
    FitUninet(FitUninetArgs),
    /// Average several trained `gpcd-fit` fields into one file of the same format (hidden
    /// width the sum of theirs): its candidate weights are the mean of the inputs'.
    FitAverage(FitAverageArgs),
    /// Time the trainer's pieces side by side: EMD (auction vs Hungarian), UniNet forward /
    /// training step, backbone steps (inference port vs the trainer's tape form).
    Bench(BenchArgs),
    /// Write the held-out validation shapes of a training config in the score-denoise layout,
    /// so `gpcd bench-quality --data DIR` can compare methods on whole clouds no trainer saw
    /// (tune on these, never on the PU-Net test set).
    ValSet(ValSetArgs),
}

/// Validation benchmark data: for every source the trainers hold out (`data.val_every`), the
/// mesh (unit sphere), a Poisson-disk ground truth per resolution and Gaussian-noise inputs
/// per level, under `DIR/PUNet/...` and `DIR/examples/...` like the PU-Net test set.
#[derive(clap::Args, Debug)]
pub struct ValSetArgs {
    /// Training configuration whose `seed` and `[data]` pick the sources (either trainer's
    /// TOML; other sections are ignored). Default: the built-in data config, seed 1.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output folder (created; existing files are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Points per ground-truth cloud (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "10000")]
    pub resolutions: Vec<usize>,
    /// Gaussian noise levels, fractions of the unit-sphere radius (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0.01,0.02,0.03")]
    pub noise: Vec<String>,
}

/// Trains `gpcd-scan` from scratch (a few minutes on 2 cores with the default config).
///
/// Example: `gpcd train scan --out models/gpcd-scan.safetensors --minutes 20`
#[derive(clap::Args, Debug)]
pub struct ScanArgs {
    /// Training configuration (TOML; every key optional, defaults as in
    /// crates/gpcd-train/src/scan.rs: sources, validation, steps, hidden, epochs, lr, …).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where to write the weights (safetensors; replaced atomically at the end).
    #[arg(long)]
    pub out: PathBuf,
    /// Wall-clock budget for the whole run, minutes (epochs are cut evenly when short).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// JSON-lines log (default: next to --out as <stem>.log.jsonl).
    #[arg(long)]
    pub log_file: Option<PathBuf>,
}

/// Trains `gpcd-fit` from scratch (minutes on 2 cores with the default config).
///
/// After every step the run so far is kept beside --out as `<stem>.partial.safetensors`;
/// running the same command again continues from the step after the last completed one
/// (the completed steps are replayed on the data, bit for bit), and the file is removed once
/// --out is written. A checkpoint of another config is refused: delete it to start over.
///
/// Example: `gpcd train fit --out models/gpcd-fit.safetensors --cache runs/fit-data.safetensors`
#[derive(clap::Args, Debug)]
pub struct FitArgs {
    /// Training configuration (TOML; every key optional, defaults as in
    /// crates/gpcd-train/src/fit_field.rs: seed, [data], steps, hidden, draws, sigma, …).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where to write the weights (safetensors; replaced atomically at the end).
    #[arg(long)]
    pub out: PathBuf,
    /// Keep the sampled clean clouds in this file and reuse them when the data config and
    /// seed match (Poisson-disk sampling of every mesh takes a while).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Wall-clock budget for this sitting, minutes (epochs are cut evenly when short).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// JSON-lines log (default: next to --out as <stem>.log.jsonl).
    #[arg(long)]
    pub log_file: Option<PathBuf>,
}

/// Averages trained `gpcd-fit` fields (the same step count) into one: step by step, the
/// inputs' hidden units side by side, each input's share of the output 1 / inputs, so the
/// result's moves are the mean of the inputs' moves (before the per-step bound).
///
/// Example: `gpcd train fit-average runs/fit-a.safetensors runs/fit-b.safetensors --out
/// runs/fit-ab.safetensors`, then `gpcd denoise in.xyz -o out.xyz --method
/// gpcd-fit:weights=runs/fit-ab.safetensors`
#[derive(clap::Args, Debug)]
pub struct FitAverageArgs {
    /// The fields to average (at least two `gpcd train fit` outputs).
    #[arg(required = true, num_args = 2..)]
    pub inputs: Vec<PathBuf>,
    /// The averaged field (written whole or not at all).
    #[arg(long)]
    pub out: PathBuf,
}

/// Trains the UniNet of `gpcd-fit`'s tangential passes on the frozen field's outputs; a
/// resumable run like `gpcd train uninet`.
///
/// The run lives in `--out`: `checkpoint.safetensors` (resume with `--resume`),
/// `uninet.safetensors` (latest weights), `uninet.best.safetensors` (best validation:
/// mean CD and uniformity against the field's steps alone), `log.jsonl`.
///
/// Example: `gpcd train fit-uninet --config config/train-fit-uninet.toml --out runs/fit-uninet
/// --cache runs/fit-data.safetensors --minutes 30`, then
/// `gpcd denoise in.xyz -o out.xyz --method gpcd-fit:uninet_weights=runs/fit-uninet/uninet.best.safetensors`
#[derive(clap::Args, Debug)]
pub struct FitUninetArgs {
    /// Training configuration (TOML; every key optional, defaults as in
    /// crates/gpcd-train/src/fit_uninet.rs).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run folder (created if missing).
    #[arg(long, default_value = "runs/fit-uninet")]
    pub out: PathBuf,
    /// The sampled clean clouds, shared with `gpcd train fit` (reused when the data config
    /// and seed match). Default: <out>/clean.safetensors.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Continue from this checkpoint (normally <out>/checkpoint.safetensors).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Stop this sitting after this many minutes of wall time (a checkpoint is written).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Override optim.epochs from the config.
    #[arg(long)]
    pub epochs: Option<u32>,
}

/// The part of a training config that chooses the data (both trainers default to seed 1).
#[derive(serde::Deserialize)]
struct DataSection {
    #[serde(default = "default_seed")]
    seed: u64,
    #[serde(default)]
    data: gpcd::train::data::DataConfig,
}

fn default_seed() -> u64 {
    gpcd::train::uninet::UniNetTrainConfig::default().seed
}

impl Default for DataSection {
    fn default() -> Self {
        DataSection {
            seed: default_seed(),
            data: Default::default(),
        }
    }
}

/// Timings of the training pieces (best and median of --reps, wall and process CPU seconds;
/// on a shared machine compare CPU seconds).
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Timed repetitions per item (after one warm-up).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Points of the EMD sets and of the training-size patches.
    #[arg(long, default_value_t = 1000)]
    pub points: usize,
}

/// Train a backbone with its paper's objective (shared/spec/backbones.md) on procedural
/// shapes and the non-test CGAL meshes (or your meshes via `[data] meshes`).
///
/// `--from published` fine-tunes the published weights (../shared/models), `--from PATH`
/// any weights file of the same architecture, `--from scratch` starts from PyTorch's default
/// initialisation. The run folder holds `checkpoint.safetensors` (resume with --resume),
/// `<arch>.safetensors` (the weights, loadable wherever the published ones are) and
/// `log.jsonl`. Deterministic given the seed; resumed runs continue bit-identically.
#[derive(clap::Args, Debug)]
pub struct BackboneArgs {
    /// Architecture.
    #[arg(long, value_enum)]
    pub arch: BackboneArg,
    /// Starting weights: `published`, `scratch` or a safetensors path.
    #[arg(long, default_value = "published")]
    pub from: String,
    /// Training configuration (TOML; every key optional, defaults as in
    /// config/train-backbone.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run folder (created if missing). Default: runs/backbone-<arch>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from this checkpoint (same config and --from).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Stop this sitting after this many minutes (a checkpoint is written).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Override optim.epochs from the config.
    #[arg(long)]
    pub epochs: Option<u32>,
    /// Distil from this frozen teacher (PSR only): a PSR weights file, or `published` for
    /// ../shared/models/psr-denoise.safetensors. Overrides `[teacher] weights`.
    #[arg(long)]
    pub teacher: Option<String>,
    /// The teacher's share of the target, 0..1 (overrides `[teacher] weight`; default 1).
    #[arg(long)]
    pub teacher_weight: Option<f32>,
}

/// Which backbone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackboneArg {
    /// Score-based denoising (Luo & Hu): 30 steps, UniNet from step 20.
    Score,
    /// Point Set Resampling (Chen et al.): 50 steps, UniNet from step 0.
    Psr,
}

impl BackboneArg {
    fn name(self) -> &'static str {
        match self {
            BackboneArg::Score => "score",
            BackboneArg::Psr => "psr",
        }
    }
}

/// Train UniNet (EMD loss, every activated step supervised with its input detached) on a
/// frozen backbone, on procedural shapes and the non-test CGAL meshes.
///
/// The run lives in `--out`: `checkpoint.safetensors` (resume with `--resume`),
/// `uninet.safetensors` (the weights `gpcd denoise --method gpcd-* --weights` takes),
/// `log.jsonl` (one JSON object per step / validation) and `clean.safetensors` (the sampled
/// clean clouds, reused when the data config is unchanged). Training is deterministic given
/// the config's seed, and a resumed run continues bit-identically.
#[derive(clap::Args, Debug)]
pub struct UninetArgs {
    /// Backbone the UniNet is trained on.
    #[arg(long, value_enum)]
    pub backbone: BackboneArg,
    /// Backbone weights (safetensors). Default: the published weights in ../shared/models.
    #[arg(long)]
    pub backbone_weights: Option<PathBuf>,
    /// Training configuration (TOML; every key optional, defaults as in
    /// config/train-uninet.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run folder (created if missing). Default: runs/uninet-<backbone>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from this checkpoint (normally <out>/checkpoint.safetensors). The config must
    /// be the one the run started with; only optim.epochs and [log] may change.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Stop this sitting after this many minutes of wall time (a checkpoint is written);
    /// resume later with --resume.
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Override optim.epochs from the config.
    #[arg(long)]
    pub epochs: Option<u32>,
    /// Start from these UniNet weights (e.g. models/uninet-psr.safetensors, trained on
    /// another backbone) instead of the identity; the architecture must match the config.
    #[arg(long)]
    pub init: Option<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.what {
        What::Uninet(a) => uninet(a),
        What::Backbone(a) => backbone(a),
        What::Scan(a) => scan(a),
        What::Fit(a) => fit(a),
        What::FitUninet(a) => fit_uninet(a),
        What::FitAverage(a) => fit_average(a),
        What::Bench(a) => bench(a),
        What::ValSet(a) => val_set(a),
    }
}

fn val_set(a: ValSetArgs) -> anyhow::Result<()> {
    if a.resolutions.iter().any(|&r| r < 100) {
        bail!("--resolutions: each needs at least 100 points");
    }
    for n in &a.noise {
        let v: f32 = n
            .parse()
            .map_err(|_| anyhow::anyhow!("--noise: {n:?} is not a number"))?;
        gpcd::noise::check_level(v)?;
    }
    let cfg: DataSection = read_config(a.config.as_deref())?;
    let t0 = Instant::now();
    let sources = gpcd::train::data::mesh_sources(&cfg.data, cfg.seed)?;
    let stems = gpcd::train::valset::write_val_layout(
        &sources,
        &a.out,
        &a.resolutions,
        &a.noise,
        cfg.seed,
    )?;
    println!(
        "{} held-out shapes ({}) written to {} in {:.1} s",
        stems.len(),
        stems.join(", "),
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    println!(
        "compare: gpcd bench-quality --data {} --methods ...",
        a.out.display()
    );
    Ok(())
}

/// Checks `--minutes`, creates the JSON-lines log of a one-file trainer (`log_file`, default
/// `<out stem>.log.jsonl`) and writes its first line: the command and the full config.
fn start_run_log(
    out: &Path,
    log_file: Option<&Path>,
    minutes: Option<f64>,
    cfg: &impl serde::Serialize,
    append: bool,
) -> anyhow::Result<(std::fs::File, PathBuf)> {
    use std::io::Write;
    if let Some(m) = minutes
        && !(m.is_finite() && m > 0.0)
    {
        bail!("--minutes must be a positive number");
    }
    let log_path = log_file.map_or_else(|| out.with_extension("log.jsonl"), Path::to_path_buf);
    // A run that continues from a checkpoint adds to its earlier sittings' log.
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(append)
        .truncate(!append)
        .open(&log_path)
        .with_context(|| format!("cannot create {}", log_path.display()))?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    writeln!(
        log,
        "{}",
        serde_json::json!({"event": "start", "command": command, "config": cfg})
    )?;
    Ok((log, log_path))
}

fn fit(a: FitArgs) -> anyhow::Result<()> {
    use std::io::Write;
    let cfg: gpcd::train::fit_field::FitTrainConfig = read_config(a.config.as_deref())?;
    let resumes = gpcd::train::fit_field::partial_path(&a.out).exists();
    let (mut log, log_path) =
        start_run_log(&a.out, a.log_file.as_deref(), a.minutes, &cfg, resumes)?;
    let (reports, meta) =
        gpcd::train::fit_field::train(&cfg, &a.out, a.cache.as_deref(), a.minutes, |v| {
            let _ = writeln!(log, "{v}");
            if v["event"] != "epoch" {
                eprintln!("{v}");
            }
        })?;
    for r in &reports {
        eprintln!(
            "step {}: {} samples, {} epochs, loss {:.4}, validation CD x1e4 {:?} ({:.0} s)",
            r.step, r.samples, r.epochs, r.final_loss, r.val_cd, r.seconds
        );
    }
    eprintln!(
        "wrote {} (default_steps {}, log {})",
        a.out.display(),
        meta.get("default_steps").map_or("?", String::as_str),
        log_path.display()
    );
    Ok(())
}

fn fit_average(a: FitAverageArgs) -> anyhow::Result<()> {
    let inputs: Vec<&std::path::Path> = a.inputs.iter().map(PathBuf::as_path).collect();
    let hidden = gpcd::train::fit_average::average(&inputs, &a.out)?;
    eprintln!(
        "wrote {} (the average of {} fields, hidden {hidden})",
        a.out.display(),
        inputs.len()
    );
    Ok(())
}

fn fit_uninet(a: FitUninetArgs) -> anyhow::Result<()> {
    use std::io::Write;
    let mut cfg: gpcd::train::fit_uninet::FitUniNetConfig = read_config(a.config.as_deref())?;
    if let Some(e) = a.epochs {
        cfg.optim.epochs = e;
    }
    check_common(a.minutes, a.resume.as_deref())?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let cache = a
        .cache
        .clone()
        .unwrap_or_else(|| a.out.join("clean.safetensors"));
    tune_allocator();
    let t0 = Instant::now();
    let data = load_or_build(&cfg.data, cfg.seed, &cache)?;
    eprintln!(
        "{} training / {} validation clouds ready in {:.1} s; denoising them with the frozen field …",
        data.train.len(),
        data.val.len(),
        t0.elapsed().as_secs_f64()
    );
    let files = RunFiles::in_dir(&a.out, "uninet.safetensors");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&files.log)
        .with_context(|| format!("cannot open {}", files.log.display()))?;
    let mut trainer = gpcd::train::fit_uninet::FitUniNetTrainer::new(&data, cfg, |v| {
        let _ = writeln!(log, "{v}");
        eprintln!("{v}");
    })?;
    drop(log);
    if let Some(r) = &a.resume {
        trainer.resume(r)?;
        eprintln!(
            "resumed {} at iteration {}",
            r.display(),
            trainer.state.iteration
        );
    }
    let field = trainer.field_source.clone();
    let v = drive(&mut trainer, &files, a.minutes, &[("field", field)])?;
    println!(
        "validation CD x1e4 {:.3?}, Uni x1e3 {:.3?} (field's steps alone: CD {:.3?}, Uni {:.3?})",
        v.cd, v.uni, trainer.steps_only.cd, trainer.steps_only.uni
    );
    println!(
        "weights: {} (best: {})",
        files.weights.display(),
        files.best.display()
    );
    println!("resume:  --resume {}", files.checkpoint.display());
    Ok(())
}

fn scan(a: ScanArgs) -> anyhow::Result<()> {
    use std::io::Write;
    let cfg: gpcd::train::scan::ScanTrainConfig = read_config(a.config.as_deref())?;
    let (mut log, log_path) = start_run_log(&a.out, a.log_file.as_deref(), a.minutes, &cfg, false)?;
    let (reports, _) = gpcd::train::scan::train(&cfg, &a.out, a.minutes, |v| {
        let _ = writeln!(log, "{v}");
        if v["event"] == "step" || v["event"] == "data" {
            eprintln!("{v}");
        }
    })?;
    for r in &reports {
        eprintln!(
            "step {}: {} samples, {} epochs, val RMS {:.2} -> {:.2} mm, train RMS {:.2} -> {:.2} mm ({:.0} s)",
            r.step,
            r.samples,
            r.epochs,
            r.val_rms_mm.0,
            r.val_rms_mm.1,
            r.train_rms_mm.0,
            r.train_rms_mm.1,
            r.seconds
        );
    }
    eprintln!("wrote {} (log {})", a.out.display(), log_path.display());
    Ok(())
}

fn read_config<T: serde::de::DeserializeOwned + Default>(path: Option<&Path>) -> anyhow::Result<T> {
    match path {
        None => Ok(T::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("bad config {}", p.display()))
        }
    }
}

fn check_common(minutes: Option<f64>, resume: Option<&Path>) -> anyhow::Result<()> {
    if let Some(m) = minutes
        && !(m.is_finite() && m > 0.0)
    {
        bail!("--minutes must be positive, got {m}");
    }
    if let Some(r) = resume
        && !r.is_file()
    {
        bail!("--resume {}: no such checkpoint", r.display());
    }
    Ok(())
}

fn arch_of(b: BackboneArg) -> Arch {
    match b {
        BackboneArg::Score => Arch::Score,
        BackboneArg::Psr => Arch::Psr,
    }
}

fn backbone(args: BackboneArgs) -> anyhow::Result<()> {
    let mut cfg: BackboneTrainConfig = read_config(args.config.as_deref())?;
    if let Some(e) = args.epochs {
        cfg.optim.epochs = e;
    }
    apply_teacher_args(&mut cfg, &args)?;
    cfg.optim.validate()?;
    cfg.patch.validate()?;
    check_common(args.minutes, args.resume.as_deref())?;
    let arch = arch_of(args.arch);
    let (net, init) = match args.from.as_str() {
        "scratch" => (
            TapeBackbone::init(arch, TapeBackbone::published_encoder(arch), cfg.seed)?,
            "scratch".to_string(),
        ),
        "published" => {
            let w = backbone_weights(args.arch, None)?;
            (load_backbone(args.arch, &w)?, "published".to_string())
        }
        path => {
            let p = Path::new(path);
            if !p.is_file() {
                bail!("--from {path}: no such weights file (or use `published` / `scratch`)");
            }
            (load_backbone(args.arch, p)?, p.display().to_string())
        }
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/backbone-{}", args.arch.name())));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    tune_allocator();
    let data = prepare_data(&cfg.data, cfg.seed, &out)?;
    let mut trainer = BackboneTrainer::new(&data, cfg, net, &init)?;
    if let Some(t) = &trainer.teacher {
        eprintln!(
            "teacher {} (xxh3 {}), weight {}",
            t.path.display(),
            t.xxh3,
            t.weight
        );
    }
    if let Some(r) = &args.resume {
        trainer.resume(r)?;
        eprintln!(
            "resumed {} at iteration {}",
            r.display(),
            trainer.state.iteration
        );
    } else {
        trainer.calibrate_bn()?;
    }
    let files = RunFiles::in_dir(&out, &format!("{}.safetensors", args.arch.name()));
    let v = drive(
        &mut trainer,
        &files,
        args.minutes,
        &[("init", init.clone())],
    )?;
    println!(
        "validation: objective {:.4e}  CD {:.4e} (noisy {:.4e})  Uni {}  ({} patches)",
        v.loss,
        v.cd,
        v.cd_noisy,
        v.uni.map_or("-".into(), |u| format!("{u:.4e}")),
        v.patches
    );
    println!("weights: {}", files.weights.display());
    println!("resume:  --resume {}", files.checkpoint.display());
    Ok(())
}

/// `--teacher` / `--teacher-weight` onto the config's `[teacher]`.
fn apply_teacher_args(cfg: &mut BackboneTrainConfig, args: &BackboneArgs) -> anyhow::Result<()> {
    if let Some(t) = &args.teacher {
        let weights = if t == "published" {
            gpcd::train::distill::published_psr().ok_or_else(|| {
                anyhow::anyhow!(
                    "--teacher published: ../shared/models/psr-denoise.safetensors not found; \
                     pass the teacher's path"
                )
            })?
        } else {
            PathBuf::from(t)
        };
        let weight = cfg.teacher.as_ref().map_or(1.0, |c| c.weight);
        cfg.teacher = Some(gpcd::train::distill::TeacherConfig { weights, weight });
    }
    if let Some(w) = args.teacher_weight {
        match &mut cfg.teacher {
            Some(c) => c.weight = w,
            None => bail!("--teacher-weight needs a teacher (--teacher or [teacher] weights)"),
        }
    }
    if let Some(c) = &cfg.teacher {
        c.validate()?;
        if !c.weights.is_file() {
            bail!(
                "teacher weights {}: no such file (the published PSR weights are \
                 ../shared/models/psr-denoise.safetensors)",
                c.weights.display()
            );
        }
    }
    Ok(())
}

fn prepare_data(
    cfg: &gpcd::train::data::DataConfig,
    seed: u64,
    out: &Path,
) -> anyhow::Result<gpcd::train::data::Dataset> {
    let t0 = Instant::now();
    eprintln!(
        "preparing clean clouds ({} procedural shapes, cgal = {}) …",
        cfg.procedural, cfg.cgal
    );
    let data = load_or_build(cfg, seed, &out.join("clean.safetensors"))?;
    eprintln!(
        "{} training / {} validation clouds ready in {:.1} s",
        data.train.len(),
        data.val.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(data)
}

/// Runs the generic training loop with a progress bar (plain lines when stderr is not a
/// terminal) and an optional wall-time budget for this sitting.
fn drive<T: Trainable>(
    trainer: &mut T,
    files: &RunFiles,
    minutes: Option<f64>,
    extra: &[(&str, String)],
) -> anyhow::Result<T::Val> {
    let mut provenance = BTreeMap::new();
    provenance.insert(
        "command".to_string(),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    for (k, v) in extra {
        provenance.insert(k.to_string(), v.clone());
    }
    let total = trainer.optim().total_iters();
    let bar = gpcd::util::progress::bar(total, "steps");
    bar.set_position(trainer.state().iteration);
    let tty = std::io::stderr().is_terminal();
    let start = Instant::now();
    let first = trainer.state().iteration;
    let mut ema: Option<f64> = None;
    let deadline = minutes.map(|m| start + std::time::Duration::from_secs_f64(m * 60.0));
    let v = run_training(
        trainer,
        files,
        &provenance,
        |it, loss| {
            let e = ema.map_or(loss, |e| 0.95 * e + 0.05 * loss);
            ema = Some(e);
            bar.set_position(it);
            bar.set_message(format!("loss {loss:.3e} (avg {e:.3e})"));
            if !tty && it % 10 == 0 {
                let rate = start.elapsed().as_secs_f64() / (it - first).max(1) as f64;
                println!("iter {it}/{total} loss {loss:.4e} avg {e:.4e} ({rate:.1} s/iter)");
            }
        },
        &|| deadline.is_some_and(|d| Instant::now() >= d),
    )?;
    bar.finish_and_clear();
    println!(
        "stopped at iteration {}/{} after {:.1} min this sitting ({:.2} h in all, {} sittings)",
        trainer.state().iteration,
        total,
        start.elapsed().as_secs_f64() / 60.0,
        trainer.state().wall_s / 3600.0,
        trainer.state().sittings
    );
    Ok(v)
}

fn uninet(args: UninetArgs) -> anyhow::Result<()> {
    let mut cfg: UniNetTrainConfig = read_config(args.config.as_deref())?;
    if let Some(e) = args.epochs {
        cfg.optim.epochs = e;
    }
    cfg.optim.validate()?;
    cfg.patch.validate()?;
    check_common(args.minutes, args.resume.as_deref())?;
    if let Some(w) = &args.init
        && !w.is_file()
    {
        bail!("--init {}: no such UniNet weights file", w.display());
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/uninet-{}", args.backbone.name())));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let weights = backbone_weights(args.backbone, args.backbone_weights.as_deref())?;
    tune_allocator();
    // The frozen backbone runs on the inference port (bit-for-bit the method `gpcd denoise`
    // uses; 19x faster than the tape form on PSR, 6x on Score — tests/train_parity.rs ties
    // the two).
    match args.backbone {
        BackboneArg::Score => {
            let b = ScoreModel::load(&weights, Precision::F32)
                .with_context(|| format!("cannot load Score weights {}", weights.display()))?;
            uninet_on(&b, cfg, &args, &out, &weights)
        }
        BackboneArg::Psr => {
            let b = PsrModel::load(&weights, Precision::F32)
                .with_context(|| format!("cannot load PSR weights {}", weights.display()))?;
            uninet_on(&b, cfg, &args, &out, &weights)
        }
    }
}

fn uninet_on<B: GradientField>(
    backbone: &B,
    cfg: UniNetTrainConfig,
    args: &UninetArgs,
    out: &Path,
    weights: &Path,
) -> anyhow::Result<()> {
    let data = prepare_data(&cfg.data, cfg.seed, out)?;
    let mut trainer = UniNetTrainer::new(backbone, &data, cfg)?;
    if let Some(w) = &args.init {
        trainer
            .start_from(w)
            .with_context(|| format!("--init {}", w.display()))?;
    }
    if let Some(r) = &args.resume {
        trainer.resume(r)?;
        eprintln!(
            "resumed {} at iteration {}",
            r.display(),
            trainer.state.iteration
        );
    }
    let files = RunFiles::in_dir(out, "uninet.safetensors");
    let v = drive(
        &mut trainer,
        &files,
        args.minutes,
        &[
            ("backbone_weights", weights.display().to_string()),
            // Where `gpcd-*` finds this backbone when the UniNet is shipped next to it.
            ("backbone_file", backbone_file_name(args)),
            (
                "init",
                args.init
                    .as_ref()
                    .map_or("identity".into(), |p| p.display().to_string()),
            ),
        ],
    )?;
    println!(
        "validation: EMD {:.4e}  CD {}  Uni {}  ({} patches)",
        v.emd,
        v.cd.map_or("-".into(), |c| format!("{c:.4e}")),
        v.uni.map_or("-".into(), |u| format!("{u:.4e}")),
        v.patches
    );
    println!("weights: {}", files.weights.display());
    println!("resume:  --resume {}", files.checkpoint.display());
    Ok(())
}

/// The `backbone_file` metadata of a UniNet: the file name of `--backbone-weights` when that
/// is not the published file (empty = the published weights).
fn backbone_file_name(args: &UninetArgs) -> String {
    let published = format!("{}-denoise.safetensors", args.backbone.name());
    args.backbone_weights
        .as_deref()
        .and_then(Path::file_name)
        .map(|n| n.to_string_lossy().into_owned())
        .filter(|n| *n != published)
        .unwrap_or_default()
}

/// The backbone weights file: the given one, or the published file in ../shared/models.
fn backbone_weights(b: BackboneArg, given: Option<&Path>) -> anyhow::Result<PathBuf> {
    if let Some(p) = given {
        if !p.is_file() {
            bail!("--backbone-weights {}: no such file", p.display());
        }
        return Ok(p.to_path_buf());
    }
    let rel = format!("models/{}-denoise.safetensors", b.name());
    gpcd::util::paths::shared_path(&rel).ok_or_else(|| {
        anyhow::anyhow!(
            "published {} weights not found at ../shared/{rel}; pass --backbone-weights",
            b.name()
        )
    })
}

fn load_backbone(b: BackboneArg, weights: &Path) -> anyhow::Result<TapeBackbone> {
    TapeBackbone::load(arch_of(b), weights)
        .with_context(|| format!("cannot load the {} backbone", b.name()))
}

/// Keeps freed buffers in the heap instead of returning them to the kernel: the trainer
/// allocates and frees the same large activation buffers every step, and with glibc's
/// defaults each one comes back as fresh zeroed pages (measured: system time 0.96 s → 0.38 s
/// on a PSR test of 1.1 s user time).
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_TOP_PAD: i32 = -2;
        const M_MMAP_THRESHOLD: i32 = -3;
        // SAFETY: mallopt only changes glibc allocator tunables; called before any training
        // allocations, with documented parameter codes and positive values.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, 1 << 30);
            mallopt(M_TRIM_THRESHOLD, i32::MAX);
            mallopt(M_TOP_PAD, 256 << 20);
        }
    }
}

fn bench(args: BenchArgs) -> anyhow::Result<()> {
    let r = gpcd::train::bench::run(args.points, args.reps)?;
    for name in &r.skipped {
        eprintln!("skipping {name} steps: published weights not found");
    }
    println!(
        "{:<44} {:>10} {:>10} {:>10}",
        "item", "best s", "median s", "cpu s"
    );
    for row in &r.rows {
        println!(
            "{:<44} {:>10.4} {:>10.4} {:>10}",
            row.name,
            row.best_s,
            row.median_s,
            row.cpu_s.map_or("-".into(), |c| format!("{c:.4}"))
        );
    }
    println!(
        "auction cost {:.6e} vs optimal {:.6e} (bound n*eps = {:.2e})",
        r.auction_cost, r.optimal_cost, r.auction_bound
    );
    Ok(())
}
