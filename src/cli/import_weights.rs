//! `gpcd import-weights`: converts an original PyTorch checkpoint of a backbone into the
//! safetensors file our models load.

use anyhow::{Context, bail};
use gpcd::io::torch::{Checkpoint, to_safetensors};
use std::collections::HashMap;
use std::path::PathBuf;

/// Which published network a checkpoint holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Arch {
    /// Score-based denoising network (luost26/score-denoise `pretrained/ckpt.pt`, legacy pickle).
    Score,
    /// Point Set Resampling denoiser (ChenhLiwnl/deep-rs `ckpts/denoise.pth`, zip state dict).
    Psr,
}

impl Arch {
    /// Top-level module names and the trainable parameter count (BatchNorm running
    /// statistics excluded) of the published network.
    fn expected(self) -> (&'static [&'static str], usize) {
        match self {
            Arch::Score => (&["feature_net", "score_net"], 187_291),
            Arch::Psr => (&["encoder", "vecfield"], 266_539),
        }
    }
}

/// Convert a PyTorch checkpoint (legacy pickle or zip) of a backbone into safetensors.
///
/// Reads the file without PyTorch and without running any pickled code, keeps every floating
/// tensor of the state dict under its original name (as f32; BatchNorm running statistics
/// included, `num_batches_tracked` dropped), checks the names and the parameter count against
/// the chosen architecture, and writes OUT atomically.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The architecture the checkpoint must hold.
    #[arg(long, value_enum)]
    pub arch: Arch,
    /// The PyTorch checkpoint (.pt / .pth).
    pub checkpoint: PathBuf,
    /// Output safetensors file.
    #[arg(short, long)]
    pub output: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let ckpt = Checkpoint::read(&args.checkpoint)?;
    let sd = ckpt
        .state_dict()
        .with_context(|| format!("{}: reading the state dict", args.checkpoint.display()))?;
    let (modules, params) = args.arch.expected();
    if let Some((name, _)) = sd
        .iter()
        .find(|(n, _)| !modules.iter().any(|m| n.split('.').next() == Some(*m)))
    {
        bail!(
            "{}: tensor {name:?} does not belong to a {:?} network (expected modules {modules:?})",
            args.checkpoint.display(),
            args.arch
        );
    }
    let trainable: usize = sd
        .iter()
        .filter(|(n, _)| !n.ends_with(".running_mean") && !n.ends_with(".running_var"))
        .map(|(_, t)| t.data.len())
        .sum();
    if trainable != params {
        bail!(
            "{}: {trainable} trainable parameters, a {:?} network has {params}",
            args.checkpoint.display(),
            args.arch
        );
    }
    let mut meta = HashMap::new();
    meta.insert("source".to_string(), args.checkpoint.display().to_string());
    meta.insert(
        "arch".to_string(),
        format!("{:?}", args.arch).to_lowercase(),
    );
    let bytes = to_safetensors(&sd, meta)?;
    gpcd::io::atomic::write_atomic(&args.output, |w| {
        std::io::Write::write_all(w, &bytes).map_err(|e| gpcd::Error::io(&args.output, e))
    })?;
    eprintln!(
        "wrote {} ({} tensors, {trainable} parameters)",
        args.output.display(),
        sd.len()
    );
    Ok(())
}
