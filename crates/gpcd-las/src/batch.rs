//! Many files at once: which outputs a file or folder argument names, how the memory limit
//! is shared between parallel jobs, and the job pool that cleans them with [`clean_file`](crate::pipeline::clean_file).

use crate::memory::mib;
use crate::neighbours::FolderHalos;
use crate::pipeline::{CleanOptions, CleanSummary, clean_file_in};
use crate::records::Ignore;
use gpcd_core::error::{Error, Result};
use gpcd_core::util::progress;
use gpcd_denoise::{Denoiser, TileSpec};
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

/// One of `count` disjoint parts of a folder (`--shard I/N`), for array jobs on a cluster
/// scheduler: a file belongs to shard `fnv1a(file name) mod count`. The name alone decides,
/// so every process of an array agrees without talking to the others, and a file added to the
/// folder later does not move the others to other shards.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// This shard, `0..count`.
    pub index: u64,
    /// Shards in all (at least 1).
    pub count: u64,
}

impl std::str::FromStr for Shard {
    type Err = String;

    /// `I/N` with `0 <= I < N`.
    fn from_str(s: &str) -> std::result::Result<Shard, String> {
        let bad = || format!("{s:?}: expected I/N with 0 <= I < N (e.g. 0/4)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse::<u64>().map_err(|_| bad())?,
            n.trim().parse::<u64>().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// Whether the file at `path` (by its name) belongs to this shard.
    pub fn owns(&self, path: &Path) -> bool {
        let name = path.file_name().unwrap_or_default().as_encoded_bytes();
        // FNV-1a, 64 bit: stable across platforms and Rust versions (std's hasher is not).
        let h = name.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
            (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
        });
        h % self.count == self.index
    }
}

/// The (input, output) pairs of one command.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// Inputs in name order with their outputs.
    pub pairs: Vec<(PathBuf, PathBuf)>,
    /// Whether the input was a folder (then one failed file does not stop the others).
    pub folder: bool,
    /// Every input of the folder, in name order, whatever [`Batch::shard`] and
    /// [`Batch::skip_existing`] keep: the files that give halos to their neighbours.
    pub all_inputs: Vec<PathBuf>,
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
                all_inputs: vec![input.to_path_buf()],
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
            .iter()
            .cloned()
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
            all_inputs: inputs,
        })
    }

    /// Keeps the files of one shard only.
    pub fn shard(&mut self, shard: Shard) {
        self.pairs.retain(|(i, _)| shard.owns(i));
    }

    /// Leaves out the files whose output exists (outputs appear atomically, so an existing
    /// output is a complete one: a re-run resumes where an interrupted one stopped); returns
    /// the inputs left out.
    pub fn skip_existing(&mut self) -> Vec<PathBuf> {
        let (done, todo): (Vec<_>, Vec<_>) = std::mem::take(&mut self.pairs)
            .into_iter()
            .partition(|(_, o)| o.exists());
        self.pairs = todo;
        done.into_iter().map(|(i, _)| i).collect()
    }

    /// The inputs to clean, in order.
    pub fn inputs(&self) -> Vec<PathBuf> {
        self.pairs.iter().map(|p| p.0.clone()).collect()
    }

    /// The border rings the files to clean need from their neighbours among
    /// [`Batch::all_inputs`] ([`FolderHalos::prepare`]), for a method with tile spec `spec`;
    /// `width_m` = the halo width in metres (`None`: automatic), ring files under
    /// `scratch_parent`.
    pub fn folder_halos(
        &self,
        width_m: Option<f64>,
        spec: TileSpec,
        ignore: &Ignore,
        scratch_parent: &Path,
    ) -> Result<FolderHalos> {
        FolderHalos::prepare(
            &self.all_inputs,
            &self.inputs(),
            width_m,
            (spec.max_owned, spec.halo),
            ignore,
            scratch_parent,
        )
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
    /// job in folder mode a progress bar counts files. `halos`, prepared for
    /// [`Batch::inputs`], gives each file its neighbours' border points.
    pub fn run(
        &self,
        jobs: usize,
        method: &dyn Denoiser,
        flagger: Option<&dyn Denoiser>,
        opts: &CleanOptions,
        halos: Option<&FolderHalos>,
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
                        let ctx = halos.and_then(|h| h.context(k));
                        let r = clean_file_in(i, o, ctx.as_ref(), method, flagger, opts)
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
    fn shards_split_a_folder_into_disjoint_parts_that_cover_it() {
        let names: Vec<PathBuf> = (0..200)
            .map(|i| PathBuf::from(format!("/survey/tile_{i:04}.laz")))
            .collect();
        let shards: Vec<Shard> = (0..3).map(|i| format!("{i}/3").parse().unwrap()).collect();
        let mut sizes = [0usize; 3];
        for n in &names {
            let owners: Vec<usize> = (0..3).filter(|&s| shards[s].owns(n)).collect();
            assert_eq!(owners.len(), 1, "{} owned by {owners:?}", n.display());
            sizes[owners[0]] += 1;
        }
        // 200 names hashed into 3 shards: each gets a fair part.
        assert!(sizes.iter().all(|&s| (45..=90).contains(&s)), "{sizes:?}");
        // The folder does not matter, only the name.
        assert_eq!(
            shards[1].owns(Path::new("/a/x.las")),
            shards[1].owns(Path::new("/b/x.las"))
        );
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        assert_eq!(" 2 / 5".parse::<Shard>(), Ok(Shard { index: 2, count: 5 }));
    }

    #[test]
    fn memory_is_shared_above_the_baseline() {
        assert_eq!(Batch::memory_share(100, 20, 4).unwrap(), 20);
        assert!(Batch::memory_share(10, 20, 1).is_err());
    }
}
