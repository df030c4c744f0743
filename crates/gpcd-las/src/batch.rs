//! Many files at once: which outputs a file or folder argument names, how the memory limit
//! is shared between parallel jobs, and the job pool that cleans them with [`clean_file`].

use crate::memory::mib;
use crate::pipeline::{CleanOptions, CleanSummary, clean_file};
use gpcd_core::error::{Error, Result};
use gpcd_core::util::progress;
use gpcd_denoise::Denoiser;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Whether `path` ends in `.las` or `.laz` (any case).
pub fn is_las(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("las") || e.eq_ignore_ascii_case("laz"))
}

/// The output format of folder mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    /// Each output as its input (`.las` stays LAS, `.laz` stays LAZ).
    Same,
    /// Every output uncompressed.
    Las,
    /// Every output compressed.
    Laz,
}

impl OutputFormat {
    /// Every format, in the order `--help` lists them.
    pub const ALL: [OutputFormat; 3] = [OutputFormat::Same, OutputFormat::Las, OutputFormat::Laz];

    /// One line on the format (for `--help`).
    pub fn describe(self) -> &'static str {
        match self {
            OutputFormat::Same => "each output as its input",
            OutputFormat::Las => "every output uncompressed",
            OutputFormat::Laz => "every output compressed",
        }
    }

    /// `same`, `las` or `laz`.
    pub fn name(self) -> &'static str {
        match self {
            OutputFormat::Same => "same",
            OutputFormat::Las => "las",
            OutputFormat::Laz => "laz",
        }
    }
}

/// The (input, output) pairs of one command.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// Inputs in name order with their outputs.
    pub pairs: Vec<(PathBuf, PathBuf)>,
    /// Whether the input was a folder (then one failed file does not stop the others).
    pub folder: bool,
}

impl Batch {
    /// One file to one file, or every `.las`/`.laz` directly inside the folder `input` to
    /// the same names inside `output` (created if missing) in `format`.
    pub fn plan(input: &Path, output: &Path, format: OutputFormat) -> Result<Batch> {
        if !input.is_dir() {
            if !is_las(output) {
                return Err(Error::invalid(
                    "output",
                    format!("{}: the output must end in .las or .laz", output.display()),
                ));
            }
            return Ok(Batch {
                pairs: vec![(input.to_path_buf(), output.to_path_buf())],
                folder: false,
            });
        }
        let inputs = gpcd_core::io::files_with_extension(input, &["las", "laz"])?;
        if inputs.is_empty() {
            return Err(Error::invalid(
                "input",
                format!("{}: no .las/.laz files inside", input.display()),
            ));
        }
        std::fs::create_dir_all(output).map_err(|e| Error::io(output, e))?;
        let pairs = inputs
            .into_iter()
            .map(|i| {
                let mut o = output.join(i.file_name().unwrap_or_default());
                if format != OutputFormat::Same {
                    o.set_extension(format.name());
                }
                (i, o)
            })
            .collect();
        Ok(Batch {
            pairs,
            folder: true,
        })
    }

    /// Files cleaned at once: `jobs` (at least 1), at most one per file.
    pub fn jobs(&self, jobs: usize) -> usize {
        jobs.max(1).min(self.pairs.len())
    }

    /// Each job's memory budget, bytes: what `limit` leaves above the process `baseline`,
    /// split evenly between `jobs`.
    pub fn memory_share(limit: u64, baseline: u64, jobs: usize) -> Result<u64> {
        match limit.saturating_sub(baseline) / jobs.max(1) as u64 {
            0 => Err(Error::invalid(
                "--max-memory",
                format!(
                    "{} is below the process baseline ({})",
                    mib(limit),
                    mib(baseline)
                ),
            )),
            share => Ok(share),
        }
    }

    /// Cleans every pair with `jobs` threads (each takes the next file); the results are in
    /// the order of [`Batch::pairs`], errors as their one-line messages. With more than one
    /// job in folder mode a progress bar counts files.
    pub fn run(
        &self,
        jobs: usize,
        method: &dyn Denoiser,
        flagger: Option<&dyn Denoiser>,
        opts: &CleanOptions,
    ) -> Vec<std::result::Result<CleanSummary, String>> {
        let jobs = self.jobs(jobs);
        let next = AtomicUsize::new(0);
        let done: Mutex<Vec<(usize, std::result::Result<CleanSummary, String>)>> =
            Mutex::new(Vec::new());
        let files_bar =
            (self.folder && jobs > 1).then(|| progress::bar(self.pairs.len() as u64, "files"));
        std::thread::scope(|s| {
            for _ in 0..jobs {
                s.spawn(|| {
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some((i, o)) = self.pairs.get(k) else {
                            break;
                        };
                        let r = clean_file(i, o, method, flagger, opts).map_err(|e| e.to_string());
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
        done.into_iter().map(|(_, r)| r).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh folder holding one-byte files of these names.
    fn folder_of(files: &[&str]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("gpcd-batch-{}", std::process::id()));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).unwrap();
        }
        std::fs::create_dir_all(&dir).unwrap();
        files
            .iter()
            .for_each(|f| std::fs::write(dir.join(f), b"x").unwrap());
        dir
    }

    #[test]
    fn a_folder_maps_every_las_file_to_the_output_folder_in_name_order() {
        let dir = folder_of(&["b.LAZ", "a.las", "notes.txt"]);
        let out = dir.join("out");
        let b = Batch::plan(&dir, &out, OutputFormat::Laz).unwrap();
        assert!(b.folder && out.is_dir());
        assert_eq!(
            b.pairs,
            vec![
                (dir.join("a.las"), out.join("a.laz")),
                (dir.join("b.LAZ"), out.join("b.laz")),
            ]
        );
        let same = Batch::plan(&dir, &out, OutputFormat::Same).unwrap();
        assert_eq!(same.pairs[1].1, out.join("b.LAZ"));
        assert_eq!(b.jobs(8), 2);
        assert_eq!(b.jobs(0), 1);
        // A single file needs a LAS output name; an empty folder is an error.
        assert!(Batch::plan(&dir.join("a.las"), &dir.join("x.xyz"), OutputFormat::Same).is_err());
        let empty = dir.join("out-empty");
        std::fs::create_dir_all(&empty).unwrap();
        assert!(Batch::plan(&empty, &out, OutputFormat::Same).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn memory_is_shared_above_the_baseline() {
        assert_eq!(Batch::memory_share(100, 20, 4).unwrap(), 20);
        assert!(Batch::memory_share(10, 20, 1).is_err());
    }
}
