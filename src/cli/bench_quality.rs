//! `gpcd bench-quality`: the paper-style quality table on the PU-Net test set.

use crate::cli::denoise::parse_params;
use anyhow::bail;
use gpcd::bench::quality::{self, QualityConfig};
use gpcd::denoise::MethodSpec;
use gpcd::model::protocol::Protocol;
use std::path::PathBuf;

/// Denoise the PU-Net test set (score-denoise data layout) with registry methods and print
/// CD and P2M (×1e4) and uniformity (×1e3) per noise level, like the papers' tables, plus
/// seconds per cloud and the published CD where one exists.
///
/// Inputs: DIR/examples/PUNet_{res}_poisson_{noise}/*.xyz; ground truth:
/// DIR/PUNet/pointclouds/test/{res}_poisson/*.xyz; meshes: DIR/PUNet/meshes/test/*.off.
/// Metrics follow the papers: prediction and GT normalised with the GT's unit-sphere
/// transform (P2M with the mesh's).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Root of the score-denoise data layout (e.g. /work/data/PointCloudDenoise-data).
    #[arg(long)]
    pub data: PathBuf,
    /// Comma-separated registry methods (see `gpcd methods`), each `name[:key=value,...]`;
    /// `weights=PATH` names a weights file, e.g. `psr,gpcd-psr:weights=u.safetensors`.
    #[arg(long, default_value = "score,psr")]
    pub methods: String,
    /// Comma-separated point counts.
    #[arg(long, default_value = "10000", value_delimiter = ',')]
    pub resolutions: Vec<u32>,
    /// Comma-separated noise levels as in the folder names (fraction of the radius).
    #[arg(long, default_value = "0.01,0.02,0.03", value_delimiter = ',')]
    pub noise: Vec<String>,
    /// Only these shapes (comma-separated file stems, e.g. camel,duck). Default: all.
    #[arg(long, value_delimiter = ',')]
    pub shapes: Option<Vec<String>>,
    /// Protocol of the learned methods: paper (published) or preserve (point-preserving).
    #[arg(long, default_value = "paper")]
    pub protocol: Protocol,
    /// Whole-procedure iterations. Default: the published choice under the paper protocol (2
    /// for Score-based methods at 3 % noise, else 1); 1 under the preserve protocol.
    #[arg(long)]
    pub iterations: Option<u32>,
    /// MLP precision of the learned methods (f32 or bf16).
    #[arg(long)]
    pub precision: Option<String>,
    /// Extra parameters for every method, key=value (repeatable).
    #[arg(short = 'p', long = "param")]
    pub params: Vec<String>,
    /// Save every output cloud and its timing under this folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Reuse outputs already saved under --out (makes long sweeps resumable).
    #[arg(long, requires = "out")]
    pub resume: bool,
    /// Instead of the published (Gaussian) inputs, make inputs from the GT clouds with this
    /// noise model at each --noise level (fraction of the GT's unit-sphere radius; seeded
    /// per shape and level, identical for every method).
    #[arg(long, value_parser = super::common::named::<gpcd::noise::NoiseKind>())]
    pub synthesize: Option<gpcd::noise::NoiseKind>,
    /// Write PNG figures into this folder: per shape and level `{shape}_{res}_{level}.png`, a
    /// strip noisy / GT / each method's output coloured by the distance to the GT (on the
    /// noisy input's scale), and `seconds-per-cloud.png`, a histogram per method.
    #[arg(long)]
    pub figures: Option<PathBuf>,
    /// Panel size of the figure strips in pixels (square).
    #[arg(long, default_value_t = 256, requires = "figures")]
    pub panel: u32,
    /// Print one JSON line per table cell instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.methods.trim().is_empty() || args.resolutions.is_empty() || args.noise.is_empty() {
        bail!("--methods, --resolutions and --noise must not be empty");
    }
    let extra = parse_params(&args.params)?;
    let methods: Vec<MethodSpec> = MethodSpec::parse_list(&args.methods)?
        .into_iter()
        .map(|mut s| {
            if let Some(p) = &args.precision
                && matches!(s.name.as_str(), "score" | "psr" | "gpcd-score" | "gpcd-psr")
            {
                s.params.push(("precision".into(), p.clone()));
            }
            s.params.extend(extra.iter().cloned());
            s
        })
        .collect();
    let cfg = QualityConfig {
        data: args.data,
        methods,
        resolutions: args.resolutions,
        noises: args.noise,
        shapes: args.shapes,
        protocol: args.protocol,
        iterations: args.iterations,
        out: args.out,
        resume: args.resume,
        synthesize: args.synthesize,
        figures: args.figures.map(|dir| quality::FigureOptions {
            dir,
            panel: args.panel,
        }),
    };
    let bar = gpcd::util::progress::bar(0, "clouds");
    let results = quality::run(&cfg, |r| {
        bar.inc(1);
        bar.set_message(format!(
            "{} {} {} {}: CD {:.3}",
            r.tag,
            r.resolution,
            r.noise,
            r.shape,
            r.eval.cd * 1e4
        ));
    })?;
    bar.finish_and_clear();
    let mut rows = quality::summarize(&results);
    let dataset = if gpcd::io::dataset::is_validation_set(&cfg.data) {
        // Held-out training shapes: the paper's PU-Net numbers do not apply.
        for r in &mut rows {
            r.paper_cd_e4 = None;
        }
        "validation shapes"
    } else {
        "PU-Net"
    };
    if args.json {
        for r in &rows {
            println!("{}", serde_json::to_string(r)?);
        }
    } else {
        print!("{}", quality::table(&rows, dataset));
    }
    Ok(())
}
