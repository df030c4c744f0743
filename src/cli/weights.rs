//! `gpcd weights`: shows what a safetensors weights file holds and edits its metadata.

use anyhow::{Context, bail};
use gpcd::model::weights::{WeightFile, with_metadata};
use std::path::PathBuf;

/// Show a weights file's tensors and metadata, or edit its metadata.
///
/// Prints the tensor count, the number of values, and every `__metadata__` entry. With --set /
/// --unset the metadata is rewritten in place (atomically; only the header changes, every
/// tensor byte is kept). UniNet files read `activation`, `dense_above` and `dense_activation`
/// from here (see `gpcd methods`).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The safetensors file.
    pub file: PathBuf,
    /// Set a metadata entry, KEY=VALUE (repeatable).
    #[arg(long, value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Remove a metadata entry (repeatable).
    #[arg(long, value_name = "KEY")]
    pub unset: Vec<String>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut edits = Vec::new();
    for kv in &args.set {
        let Some((k, v)) = kv.split_once('=').filter(|(k, _)| !k.is_empty()) else {
            bail!("--set {kv:?}: expected KEY=VALUE");
        };
        edits.push((k.to_string(), Some(v.to_string())));
    }
    edits.extend(args.unset.iter().map(|k| (k.clone(), None)));
    if !edits.is_empty() {
        let bytes = std::fs::read(&args.file)
            .with_context(|| format!("cannot read {}", args.file.display()))?;
        let out = with_metadata(&args.file, &bytes, &edits)?;
        gpcd::io::atomic::write_atomic(&args.file, |w| {
            std::io::Write::write_all(w, &out).map_err(|e| gpcd::Error::io(&args.file, e))
        })?;
    }
    let file = WeightFile::open(&args.file)?;
    println!(
        "{}: {} tensors, {} f32 values",
        args.file.display(),
        file.remaining().len(),
        file.value_count()
    );
    for (k, v) in file.metadata() {
        println!("  {k} = {v}");
    }
    Ok(())
}
