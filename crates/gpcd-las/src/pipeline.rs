//! The cleaning pipeline for one file: scan → partition → denoise tile by tile → write.
//!
//! 1. **Scan** (one streaming pass over the input, `fill_points` chunks of raw records): exact
//!    X/Y/Z bounds and a compact spill of every point (`index, X, Y, Z`, 20 B) in input order;
//!    points of an ignored class or withheld ([`Ignore`]) are marked in the spill and later
//!    left out of every tile's frame (never neighbours, written back unchanged).
//! 2. **Partition** ([`tiling`]): a grid histogram over the spill, tiles cut so
//!    that owned + halo points fit the budget, and one pass that writes every point into its owner
//!    tile's spill file and into the spill files of the tiles whose halo ring covers it. (Reading
//!    the 20-byte spill is much cheaper than decoding LAZ again, and a spill per tile is read
//!    exactly once; re-reading the input per tile would cost `tiles × decode`.)
//! 3. **Denoise**, one tile at a time through the frame path ([`gpcd_denoise::pipeline`]: the
//!    tile files are a [`FrameSource`], the result file a [`FrameSink`]; the engine
//!    parallelises inside a tile): positions relative
//!    to the tile centre are formed in f64 and only then narrowed to f32, the engine runs in
//!    [`FrameMode::Metric`] (metres for classical methods, `noise / model_noise` metres per unit
//!    for learned ones), and each owned point's displacement is re-quantised onto the file's
//!    integer grid: `X' = X + round(dx / scale_x)`. A point the method did not move keeps its
//!    integers exactly. Results go into a per-point file at `index × 13` bytes.
//! 4. **Write** (a second pass over the input, in input order): each raw record is copied with
//!    only bytes 0..12 (X/Y/Z) replaced — or, with `classify_noise`, the classification set to 7
//!    and X/Y/Z kept for flagged points — plus an optional f32 displacement extra-bytes field.
//!    The header is the input's with bounds, offsets and record length patched; VLRs are copied
//!    byte for byte (the LASzip VLR is regenerated for LAZ output) and EVLRs are streamed after
//!    the points. The output is written to a temporary file and renamed.
//!
//! LAZ to LAZ when only classes can change (a flag-only method marking noise by class, no
//! removal, no added dimension, layered point formats 6–8): the scan decodes only the X/Y, Z,
//! class and flag layers and spills 3 bytes per point (`Fields::Geometry`,
//! [`relabel::class_key`]), and the write copies the input's chunks with only their
//! classification layer coded again ([`crate::relabel`]; the input's LASzip VLR and chunking
//! are kept). [`CleanOptions::relabel_layers`] turns it off.
//!
//! Output order is the input order, so every point is written exactly once, where it was.

use crate::format::{self, LasLayout, OutputLayout};
use crate::memory;
use crate::records::{Fields, for_each_chunk, las_err};
pub use crate::records::{HIGH_NOISE_CLASS, Ignore, NOISE_CLASS};
use crate::relabel::{self, ClassKey, RelabelPlan};
use crate::spill::{
    PointResult, RES_NOISE, RES_WRITTEN, Rec, RecReader, RecWriter, ResultFile, Scratch,
};
use crate::tiling::{self, TilingParams, XyScale};
use crate::trajectory::{TimeFile, Trajectory, gps_time};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{KnnIndex, Point3};
use gpcd_core::io::atomic::write_atomic;
use gpcd_denoise::{
    Denoised, Denoiser, EngineConfig, FrameMode, FramePath, FrameSink, FrameSource, Patch,
    PatchReport, SourceFrame, StepControl, TileSpec,
};
use indicatif::ProgressBar;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How a point flagged as noise is marked (its coordinates are never changed).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum NoiseMark {
    /// Set the classification to this class (7 low noise, 18 high noise).
    Class(u8),
    /// Set the withheld flag, keeping the classification.
    Withheld,
}

impl NoiseMark {
    /// Every choice, by its command-line name.
    pub const ALL: [(&'static str, NoiseMark); 3] = [
        ("low", NoiseMark::Class(NOISE_CLASS)),
        ("high", NoiseMark::Class(HIGH_NOISE_CLASS)),
        ("withheld", NoiseMark::Withheld),
    ];
}

/// Displacements of the moved points (metres): a log-spaced histogram from 1 µm to 10 km,
/// enough for a p99 within 1 % without keeping every value.
struct DisplacementHistogram {
    bins: Vec<u64>,
    count: u64,
}

impl DisplacementHistogram {
    const LO: f64 = 1e-6;
    const PER_DECADE: f64 = 230.0; // bin width ≈ 1 %
    const DECADES: f64 = 10.0;

    fn new() -> Self {
        DisplacementHistogram {
            bins: vec![0; (Self::PER_DECADE * Self::DECADES) as usize + 2],
            count: 0,
        }
    }

    fn add(&mut self, d: f64) {
        let b = if d <= Self::LO {
            0
        } else {
            (((d / Self::LO).log10() * Self::PER_DECADE) as usize + 1).min(self.bins.len() - 1)
        };
        self.bins[b] += 1;
        self.count += 1;
    }

    /// The `q` quantile (upper bin edge), 0 when empty.
    fn quantile(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let want = (q * self.count as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (b, &c) in self.bins.iter().enumerate() {
            seen += c;
            if seen >= want {
                return Self::LO * 10f64.powf(b as f64 / Self::PER_DECADE);
            }
        }
        Self::LO * 10f64.powf(Self::DECADES)
    }
}

/// Working memory per point of a tile (owned or halo), bytes: the spilled record, f32
/// position, engine copies and per-patch results, the result record (192 B, measured with
/// VmHWM on the laplacian method, see BENCHMARKS.md, and rounded up), plus 32 B for the k-d
/// tree of the tile's noise estimate: it is dropped before the engine runs, but the allocator
/// does not always hand that memory to the engine's allocations (tests/las_memory.rs went
/// over its limit under load without it).
pub const BYTES_PER_TILE_POINT: u64 = 224;
/// Memory allowed per worker thread for a method's per-patch scratch (kNN trees, activations).
pub const BYTES_PER_THREAD: u64 = 8 << 20;

/// The frame methods see.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub enum ModelFrame {
    /// File units (metres): classical methods, whose parameters are in metres.
    Metres,
    /// Scaled so that the noise scale becomes `noise_fraction` model units: learned backbones,
    /// trained on unit-sphere patches with noise of about 1–2 % of the radius.
    Model {
        /// Noise in model units (default 0.015).
        noise_fraction: f64,
    },
}

/// How to clean.
#[derive(Clone, Debug)]
pub struct CleanOptions {
    /// Memory for this file's working set, bytes (the process baseline not included).
    pub memory_budget: u64,
    /// Mark points the method flags as noise ([`CleanOptions::noise_mark`], keeping their
    /// coordinates) instead of ignoring the flags.
    pub classify_noise: bool,
    /// How flagged points are marked.
    pub noise_mark: NoiseMark,
    /// Points left out of denoising ([`Ignore::noise`] by default).
    pub ignore: Ignore,
    /// Noise standard deviation in metres (converted to the file's units, see [`crate::crs`]);
    /// `None` = per-tile estimate, the median nearest-neighbour distance (see
    /// [`estimate_spacing`]).
    pub noise_scale: Option<f64>,
    /// The frame the method works in.
    pub frame: ModelFrame,
    /// Add an f32 extra-bytes dimension `gpcd_displacement` with each point's displacement (m).
    pub displacement_field: bool,
    /// Halo ring width in metres (converted to the file's units); `None` = automatic from the
    /// point density.
    pub halo: Option<f64>,
    /// Where scratch files go; `None` = the output's folder.
    pub temp_dir: Option<PathBuf>,
    /// Output compressed (LAZ); `None` = from the output extension (`.laz`).
    pub compress: Option<bool>,
    /// Show progress bars (hidden anyway when stderr is not a terminal).
    pub progress: bool,
    /// Deadline / step cap handed to the engine.
    pub control: StepControl,
    /// Bound on each point's displacement, in multiples of the tile's estimated noise σ
    /// ([`estimate_noise`]; with a [`trajectory`](CleanOptions::trajectory), the noise along
    /// the beams, [`range_noise`](gpcd_denoise::classical::beam::range_noise), since points
    /// then move along them; with a [`laser_field`](CleanOptions::laser_field) too, the
    /// larger of that and the noise across lasers,
    /// [`range_noise_across_lasers`](gpcd_denoise::classical::beam::range_noise_across_lasers),
    /// since the moves then also remove the lasers' offsets); `None` = unbounded.
    pub max_move_sigmas: Option<f64>,
    /// Leave noise out of the output instead of marking it: points this run flags (with
    /// `classify_noise`) and points already of class 7 or 18. The header's point counts
    /// follow.
    pub remove_noise: bool,
    /// The survey's trajectory (`--trajectory`): each point's beam origin is the position
    /// at its GPS time, handed to methods that move points along their beams
    /// ([`Denoiser::uses_origins`]). Needs a point format with GPS time.
    pub trajectory: Option<std::sync::Arc<crate::trajectory::Trajectory>>,
    /// The field saying which laser measured each point (`--laser-field`: an Extra Bytes
    /// dimension such as `ring`, or `user_data`, `scanner_channel`;
    /// [`LasLayout::record_field`]). With a trajectory, methods that move points along their
    /// beams also estimate and remove each laser's range offset, per point source ID (a
    /// sweep or pass): [`Patch::lasers`](gpcd_denoise::Patch::lasers).
    pub laser_field: Option<String>,
    /// LAZ in and out with a flag-only method (nothing moves) marking noise by class: code
    /// only the classification layer again and copy every other layer of the input's chunks
    /// ([`crate::relabel`]; the same points, the input's chunking). `false`: compress every
    /// record again (LASzip's default chunks).
    pub relabel_layers: bool,
}

/// The default [`CleanOptions::max_move_sigmas`]: a point is never moved by more than three
/// standard deviations of the locally estimated noise.
pub const MAX_MOVE_SIGMAS: f64 = 3.0;

impl Default for CleanOptions {
    fn default() -> Self {
        CleanOptions {
            memory_budget: 2 << 30,
            classify_noise: false,
            noise_mark: NoiseMark::Class(NOISE_CLASS),
            ignore: Ignore::noise(),
            noise_scale: None,
            frame: ModelFrame::Metres,
            displacement_field: false,
            halo: None,
            temp_dir: None,
            compress: None,
            progress: false,
            control: StepControl::UNLIMITED,
            max_move_sigmas: Some(MAX_MOVE_SIGMAS),
            remove_noise: false,
            trajectory: None,
            laser_field: None,
            relabel_layers: true,
        }
    }
}

/// Seconds per stage.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StageTimes {
    /// Scan pass (decode + bounds + spill).
    pub scan: f64,
    /// Partition (histogram + tile spill files).
    pub partition: f64,
    /// Denoising all tiles (incl. reading tile files, noise estimates).
    pub denoise: f64,
    /// Write pass (decode + patch + encode).
    pub write: f64,
}

/// What cleaning one file did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct CleanSummary {
    /// Input file.
    pub input: PathBuf,
    /// Output file.
    pub output: PathBuf,
    /// Method name.
    pub method: String,
    /// Point format (0–10) and record lengths in → out.
    pub point_format: u8,
    /// Input record length.
    pub record_len_in: u16,
    /// Output record length.
    pub record_len_out: u16,
    /// Points read.
    pub points_in: u64,
    /// Points written (equal to `points_in` unless `remove_noise`).
    pub points_out: u64,
    /// Noise points left out of the output (`remove_noise`).
    pub removed: u64,
    /// Points whose X/Y/Z integers changed.
    pub moved: u64,
    /// Mean displacement over all points (metres, from the file's units), after
    /// re-quantisation.
    pub mean_displacement: f64,
    /// Largest displacement (metres).
    pub max_displacement: f64,
    /// 99th percentile of the moved points' displacements (metres, within 1 %).
    pub p99_displacement: f64,
    /// Points whose displacement was cut to the bound (`max_move_sigmas` × the noise σ).
    pub bounded: u64,
    /// Estimated noise σ of the tiles whose points moved: (min, median, max), metres.
    pub noise_sigma: Option<[f64; 3]>,
    /// Points marked as withheld (with [`NoiseMark::Withheld`]).
    pub withheld: u64,
    /// Points left out of denoising by [`CleanOptions::ignore`] (kept as they were).
    pub ignored: u64,
    /// Points the method flagged as outliers.
    pub flagged: u64,
    /// With a trajectory: points taking part whose GPS time lies outside its span (no beam
    /// origin, so never moved).
    pub outside_trajectory: u64,
    /// `(from_class, to_class, count)` for every classification that changed.
    pub class_changes: Vec<(u8, u8, u64)>,
    /// Tiles processed.
    pub tiles: usize,
    /// Largest tile (owned + halo points).
    pub largest_tile: u64,
    /// Tile point limit from the budget.
    pub max_tile_points: u64,
    /// Halo points processed in total (context overhead).
    pub halo_points: u64,
    /// Halo width (file units).
    pub halo_width: f64,
    /// Border points of neighbouring files added as halo context (folder mode).
    pub context_points: u64,
    /// Tiles that could not be split to the limit.
    pub oversize_tiles: usize,
    /// Noise scale (file units): given, or the per-tile estimates' minimum / median / maximum;
    /// `None` when neither given nor needed (the metres frame).
    pub noise_scale: Option<[f64; 3]>,
    /// Whether `noise_scale` was given rather than estimated.
    pub noise_scale_given: bool,
    /// Frame used.
    pub frame: Option<ModelFrame>,
    /// Engine patches cut by the deadline / step cap.
    pub cut_patches: usize,
    /// COPC records of the input left out of the output (it is re-chunked in input order, so
    /// a COPC hierarchy would be stale): the output is plain LAS/LAZ.
    pub dropped_copc: usize,
    /// The file's coordinate units (from its CRS records).
    pub units: Option<crate::crs::Units>,
    /// Stage times (s).
    pub times: StageTimes,
    /// Wall time (s).
    pub wall: f64,
    /// Memory budget (bytes).
    pub memory_budget: u64,
    /// Process peak RSS (VmHWM) at the end, bytes.
    pub peak_rss: Option<u64>,
    /// LAZ: only the classification layer was coded again, every other layer copied from
    /// the input's chunks ([`CleanOptions::relabel_layers`]).
    pub laz_relabelled: bool,
}

/// A point-preserving denoiser run after an outlier flagger on the same patch: the flagger
/// sets `patch.flags`, then the method moves points.
pub struct Staged<'a> {
    /// Sets flags first.
    pub flagger: &'a dyn Denoiser,
    /// Moves points.
    pub method: &'a dyn Denoiser,
}

impl Denoiser for Staged<'_> {
    fn name(&self) -> &str {
        self.method.name()
    }
    fn tile_spec(&self) -> TileSpec {
        let (a, b) = (self.flagger.tile_spec(), self.method.tile_spec());
        TileSpec {
            min_points: a.min_points.max(b.min_points),
            halo: a.halo.max(b.halo),
            // A cap only where both have one: the flagger's context must fit too.
            halo_neighbours: if a.halo_neighbours == 0 || b.halo_neighbours == 0 {
                0
            } else {
                a.halo_neighbours.max(b.halo_neighbours)
            },
            ..b
        }
    }
    fn uses_origins(&self) -> bool {
        self.flagger.uses_origins() || self.method.uses_origins()
    }
    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let a = self.flagger.denoise_patch(patch, control)?;
        let b = self.method.denoise_patch(patch, control)?;
        Ok(PatchReport {
            steps_done: a.steps_done + b.steps_done,
            steps_planned: a.steps_planned + b.steps_planned,
        })
    }
}

/// The median of `f(index, i)` over up to `sample` points `i` (evenly strided), `None` when
/// `f` gives nothing.
fn sampled_median(n: usize, sample: usize, f: impl Fn(usize) -> Option<f64>) -> Option<f64> {
    let step = (n / sample.max(1)).max(1);
    let mut v: Vec<f64> = (0..n).step_by(step).filter_map(f).collect();
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Some(*m)
}

/// The noise σ of a surface sample (file units): the median over sampled points of the
/// standard deviation of their `k` nearest neighbours along the least-variance direction
/// (local plane fit). Curvature and edges inflate it, so as a displacement bound it errs on the
/// generous side; `None` with fewer than `k + 1` points.
pub fn estimate_noise(points: &[Point3], sample: usize, k: usize) -> Option<f64> {
    noise_in(&KnnIndex::new(points), points, sample, k)
}

/// [`estimate_noise`] with the k-d tree of `points` already built.
fn noise_in(index: &KnnIndex, points: &[Point3], sample: usize, k: usize) -> Option<f64> {
    if points.len() <= k {
        return None;
    }
    sampled_median(points.len(), sample, |i| {
        let nb = index.knn(&points[i], k + 1);
        let m = nb.len() as f64;
        let mut mean = [0f64; 3];
        for &(j, _) in &nb {
            for (a, v) in mean.iter_mut().enumerate() {
                *v += points[j as usize][a] as f64 / m;
            }
        }
        let mut c = [[0f64; 3]; 3];
        for &(j, _) in &nb {
            let p = points[j as usize];
            let d = [0, 1, 2].map(|a| p[a] as f64 - mean[a]);
            for r in 0..3 {
                for q in 0..3 {
                    c[r][q] += d[r] * d[q] / m;
                }
            }
        }
        let (values, _) = gpcd_denoise::classical::local::sym3_eigen(c);
        Some(values[0].max(0.0).sqrt())
    })
}

/// Median distance from up to `sample` points (evenly strided) to their nearest other point,
/// ignoring exact duplicates; `None` with fewer than two distinct points. For scanned
/// surfaces this is the local point spacing; the pipeline uses it as the noise scale when none
/// is given (learned backbones were trained with noise of the order of the spacing).
pub fn estimate_spacing(points: &[Point3], sample: usize) -> Option<f64> {
    spacing_in(&KnnIndex::new(points), points, sample)
}

/// [`estimate_spacing`] with the k-d tree of `points` already built.
fn spacing_in(index: &KnnIndex, points: &[Point3], sample: usize) -> Option<f64> {
    if points.len() < 2 {
        return None;
    }
    sampled_median(points.len(), sample, |i| {
        index
            .knn(&points[i], 8)
            .into_iter()
            .map(|(_, d2)| d2)
            .find(|&d2| d2 > 0.0)
            .map(|d2| (d2 as f64).sqrt())
    })
}

/// Streams the raw records spilled during the scan (LAZ input: decoded once, not twice).
fn for_each_spilled_chunk(
    path: &Path,
    record_len: usize,
    n: u64,
    chunk: usize,
    mut f: impl FnMut(u64, &[u8]) -> Result<()>,
) -> Result<()> {
    let mut r =
        BufReader::with_capacity(1 << 20, File::open(path).map_err(|e| Error::io(path, e))?);
    let mut buf = Vec::new();
    let mut done = 0u64;
    while done < n {
        let m = (chunk as u64).min(n - done) as usize;
        buf.resize(m * record_len, 0);
        r.read_exact(&mut buf).map_err(|e| Error::io(path, e))?;
        f(done, &buf)?;
        done += m as u64;
    }
    Ok(())
}

fn bar(opts: &CleanOptions, n: u64, stage: &str) -> ProgressBar {
    let pb = if opts.progress {
        gpcd_core::util::progress::bar(n, "points")
    } else {
        ProgressBar::hidden()
    };
    pb.set_message(stage.to_string());
    pb
}

/// Memory plan derived from the budget.
#[derive(Clone, Copy, Debug)]
struct Plan {
    chunk: usize,
    max_tile_points: u64,
    max_cells: usize,
    write_buffers: usize,
}

fn plan(budget: u64, record_len_in: u16, record_len_out: u16) -> Result<Plan> {
    let threads = rayon::current_num_threads() as u64;
    let per_thread = BYTES_PER_THREAD * threads;
    // Write pass: input slab, two output slabs (one being written while the next is
    // patched), results, compressed chunks in flight (≤ slab).
    let per_chunk_point = 2 * record_len_in as u64 + 2 * record_len_out as u64 + 16;
    let chunk = (budget / 4 / per_chunk_point).clamp(1 << 14, 1 << 21) as usize;
    let usable = budget.saturating_sub(per_thread);
    let max_tile_points = usable / BYTES_PER_TILE_POINT;
    const MIN_TILE: u64 = 20_000;
    if max_tile_points < MIN_TILE {
        let need = MIN_TILE * BYTES_PER_TILE_POINT + per_thread;
        return Err(Error::invalid(
            "--max-memory",
            format!(
                "{} is too small for {threads} threads; at least {} (plus the process baseline) is needed",
                memory::mib(budget),
                memory::mib(need)
            ),
        ));
    }
    let max_cells = (budget / 128).clamp(4096, 1 << 20) as usize;
    let write_buffers = (budget / 8).min(64 << 20) as usize;
    Ok(Plan {
        chunk,
        max_tile_points,
        max_cells,
        write_buffers,
    })
}

/// Whether the output path asks for LAZ.
pub fn wants_laz(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("laz"))
}

/// Cleans one LAS/LAZ file with `method` (optionally after `flagger`), out of core.
///
/// Every point of `input` is written once to `output`, in input order, with every byte other
/// than X/Y/Z (and, for flagged points under `classify_noise`, the classification) unchanged;
/// all VLRs and EVLRs, the point format and the version are kept. The output appears
/// atomically (temporary file + rename) or not at all.
pub fn clean_file(
    input: &Path,
    output: &Path,
    method: &dyn Denoiser,
    flagger: Option<&dyn Denoiser>,
    opts: &CleanOptions,
) -> Result<CleanSummary> {
    clean_file_in(input, output, None, method, flagger, opts)
}

/// [`clean_file`] with the halo context of neighbouring files (folder mode,
/// [`crate::neighbours`]): their border points within the context's width of this file's
/// X/Y box join the tiles as halo points (neighbours, never written).
pub fn clean_file_in(
    input: &Path,
    output: &Path,
    context: Option<&crate::neighbours::Context<'_>>,
    method: &dyn Denoiser,
    flagger: Option<&dyn Denoiser>,
    opts: &CleanOptions,
) -> Result<CleanSummary> {
    let started = Instant::now();
    let _span = tracing::info_span!("clean", input = %input.display()).entered();
    let layout = LasLayout::open(input)?;
    let units = crate::crs::Units::of(&layout);
    let scale = FileScale::new(&units, opts, input)?;
    gpcd_core::io::atomic::refuse_input_as_output(input, output)?;
    if let Some(parent) = output.parent().filter(|p| !p.as_os_str().is_empty())
        && !parent.is_dir()
    {
        return Err(Error::invalid(
            "output",
            format!("folder {} does not exist", parent.display()),
        ));
    }
    let staged;
    let method: &dyn Denoiser = match flagger {
        Some(fl) => {
            staged = Staged {
                flagger: fl,
                method,
            };
            &staged
        }
        None => method,
    };
    let time_offset = check_trajectory(&layout, method, opts, input)?;
    let laser_field = match (&opts.laser_field, &opts.trajectory) {
        (None, _) => None,
        (Some(name), Some(_)) => Some(layout.record_field(name)?),
        (Some(name), None) => {
            return Err(Error::invalid(
                "--laser-field",
                format!(
                    "{name}: per-laser range offsets are corrected along the beams and need                      the survey's trajectory (--trajectory FILE) for {}",
                    input.display()
                ),
            ));
        }
    };
    let compressed = opts.compress.unwrap_or_else(|| wants_laz(output));
    let mut out_layout = OutputLayout::plan(&layout, compressed, opts.displacement_field, None)?;
    let plan = plan(opts.memory_budget, layout.record_len, out_layout.record_len)?;
    // Classes are all that can change (a flag-only method, noise marked by class, no points
    // removed, no dimension added): LAZ to LAZ re-codes the classification layer alone.
    let relabel = (opts.relabel_layers
        && compressed
        && method.scored().is_some()
        && !opts.remove_noise
        && !opts.displacement_field
        && matches!(opts.noise_mark, NoiseMark::Class(_)))
    .then(|| RelabelPlan::of(&layout, plan.chunk as u64))
    .flatten();
    if let Some(r) = &relabel {
        out_layout = OutputLayout::plan(&layout, true, false, Some(&r.laszip))?;
    }
    if out_layout.dropped_copc > 0 {
        tracing::warn!(
            input = %input.display(),
            records = out_layout.dropped_copc,
            "COPC input: the output is written in input order, not COPC's octree chunks, so \
             its COPC records are left out (the output is plain LAZ/LAS)"
        );
    }
    let scratch_parent = opts
        .temp_dir
        .clone()
        .or_else(|| {
            output
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .map(Path::to_path_buf)
        })
        .unwrap_or_else(|| PathBuf::from("."));
    let scratch = Scratch::new(&scratch_parent)?;
    let mut summary = CleanSummary {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        method: method.name().to_string(),
        point_format: layout.format,
        record_len_in: layout.record_len,
        record_len_out: out_layout.record_len,
        points_in: layout.n_points,
        max_tile_points: plan.max_tile_points,
        memory_budget: opts.memory_budget,
        noise_scale_given: opts.noise_scale.is_some(),
        frame: Some(opts.frame),
        dropped_copc: out_layout.dropped_copc,
        units: Some(units.clone()),
        laz_relabelled: relabel.is_some(),
        ..CleanSummary::default()
    };
    let n = layout.n_points;
    let results = ResultFile::create(&scratch.file("results"), n)?;

    // 1. Scan.
    let t = Instant::now();
    let spill_path = scratch.file("spill");
    // LAZ input: keep the decoded records so the write pass need not decode again (trades
    // `record_len` bytes of scratch disk per point for one full decompression); when
    // relabelling, only each record's class key (3 bytes).
    let raw_spill_path = layout
        .compressed
        .then(|| scratch.file(if relabel.is_some() { "keys" } else { "records" }));
    let mut ignored_points = 0u64;
    // With a trajectory: every record's GPS time, by index.
    let mut times = match (&opts.trajectory, time_offset) {
        (Some(t), Some(off)) => Some((TimeFile::create(&scratch.file("times"))?, t, off)),
        _ => None,
    };
    // With a laser field: every record's calibration group ((point source ID << 16) | laser).
    let mut groups = match laser_field {
        Some(f) => Some((TimeFile::create(&scratch.file("lasers"))?, f)),
        None => None,
    };
    let mut outside = 0u64;
    // Relabelling without beams or lasers needs X/Y/Z, classes and flags only.
    let fields = if relabel.is_some() && times.is_none() && groups.is_none() {
        Fields::Geometry
    } else {
        Fields::All
    };
    let owned_bounds;
    let (lo, hi) = {
        let _s = tracing::info_span!("scan").entered();
        let pb = bar(opts, n, "scan");
        let mut w = RecWriter::create(&spill_path, 1 << 20)?;
        let mut raw_spill = match &raw_spill_path {
            Some(p) => Some(std::io::BufWriter::with_capacity(
                1 << 20,
                File::create(p).map_err(|e| Error::io(p, e))?,
            )),
            None => None,
        };
        let mut lo = [i32::MAX; 3];
        let mut hi = [i32::MIN; 3];
        let rl = layout.record_len as usize;
        let fmt = layout.format;
        let mut context_points = 0u64;
        let mut keys = Vec::new();
        for_each_chunk(&layout, plan.chunk, fields, |first, raw| {
            for (k, rec) in raw.chunks_exact(rl).enumerate() {
                let xyz = format::xyz_raw(rec);
                for a in 0..3 {
                    lo[a] = lo[a].min(xyz[a]);
                    hi[a] = hi[a].max(xyz[a]);
                }
                let ignored = opts.ignore.skips(fmt, rec);
                ignored_points += u64::from(ignored);
                if let Some((tf, traj, off)) = times.as_mut() {
                    let t = gps_time(rec, *off);
                    let (lo, hi) = traj.span();
                    let inside = (lo..=hi).contains(&t);
                    outside += u64::from(!ignored && !inside);
                    tf.push(t)?;
                }
                if let Some((gf, field)) = groups.as_mut() {
                    gf.push(laser_group(fmt, rec, field) as f64)?;
                }
                w.push(&Rec {
                    idx: first + k as u64,
                    owned: true,
                    ignored,
                    xyz,
                })?;
            }
            if let (Some(rs), Some(p)) = (raw_spill.as_mut(), raw_spill_path.as_ref()) {
                let bytes = if relabel.is_some() {
                    keys.clear();
                    keys.extend(raw.chunks_exact(rl).flat_map(relabel::class_key));
                    &keys[..]
                } else {
                    raw
                };
                rs.write_all(bytes).map_err(|e| Error::io(p, e))?;
            }
            pb.inc((raw.len() / rl) as u64);
            Ok(())
        })?;
        owned_bounds = (lo, hi);
        // Neighbouring files' border points: halo context only (not owned, so never
        // written); the tiler's grid covers them.
        if let Some(ctx) = context.filter(|_| n > 0) {
            let a = |raw: [i32; 3]| layout.absolute(raw);
            let (l, h) = (a(lo), a(hi));
            crate::neighbours::for_each_context_point(ctx, [l[0], l[1]], [h[0], h[1]], |p| {
                let Some(xyz) = layout.raw_of(p) else {
                    return Ok(());
                };
                for a in 0..3 {
                    lo[a] = lo[a].min(xyz[a]);
                    hi[a] = hi[a].max(xyz[a]);
                }
                context_points += 1;
                w.push(&Rec {
                    idx: 0,
                    owned: false,
                    ignored: false,
                    xyz,
                })
            })?;
        }
        w.finish()?;
        if let (Some(mut rs), Some(p)) = (raw_spill, raw_spill_path.as_ref()) {
            rs.flush().map_err(|e| Error::io(p, e))?;
        }
        pb.finish_and_clear();
        summary.context_points = context_points;
        (lo, hi)
    };
    summary.times.scan = t.elapsed().as_secs_f64();
    summary.ignored = ignored_points;
    summary.outside_trajectory = outside;
    if outside > 0 {
        tracing::warn!(
            input = %input.display(),
            points = outside,
            "points whose GPS time lies outside the trajectory's span: no beam origin, left unmoved"
        );
    }
    if let Some((tf, _, _)) = times.as_mut() {
        tf.finish()?;
    }
    if let Some((gf, _)) = groups.as_mut() {
        gf.finish()?;
    }

    // 2. Partition.
    let t = Instant::now();
    let spec = method.tile_spec();
    let part = if n > 0 {
        let s = [layout.scale[0], layout.scale[1]];
        let params = TilingParams {
            max_points: plan.max_tile_points,
            halo: scale.halo,
            engine_patch: (spec.max_owned, spec.halo),
            max_cells: plan.max_cells,
            block: 1 << 14,
            write_buffers: plan.write_buffers,
            max_open: 512,
        };
        let p = tiling::partition(
            &spill_path,
            [lo[0] as f64 * s[0], lo[1] as f64 * s[1]],
            [hi[0] as f64 * s[0], hi[1] as f64 * s[1]],
            XyScale(s),
            &params,
            &scratch,
            0,
        )?;
        Some(p)
    } else {
        None
    };
    let _ = std::fs::remove_file(&spill_path);
    summary.times.partition = t.elapsed().as_secs_f64();

    // 3. Denoise tile by tile.
    let t = Instant::now();
    let mut scales = Vec::new();
    if let Some(part) = &part {
        let _s = tracing::info_span!("denoise", tiles = part.tiles.len()).entered();
        summary.tiles = part.tiles.len();
        summary.halo_width = part.halo * scale.metres[0];
        summary.oversize_tiles = part.oversize;
        let pb = bar(opts, n, "denoise");
        let mut source = TileSource {
            layout: &layout,
            tiles: part.tiles.iter(),
            opts,
            scale: &scale,
            results: &results,
            progress: &pb,
            beams: times.as_ref().map(|(tf, traj, _)| (tf, traj.as_ref())),
            lasers: groups.as_ref().map(|(gf, _)| gf),
            // A scored flagger never moves a point: no bound, so no noise estimate for it.
            bounds_moves: opts.max_move_sigmas.is_some() && method.scored().is_none(),
        };
        let mut sink = ResultSink {
            layout: &layout,
            z_factor: scale.z_factor,
            results: &results,
            progress: &pb,
            flagged: 0,
            cut: 0,
            scales: &mut scales,
            max_move_sigmas: opts.max_move_sigmas,
            bounded: 0,
            sigmas: Vec::new(),
        };
        let engine = EngineConfig {
            control: opts.control,
            ..EngineConfig::default()
        };
        FramePath::new(method, engine).drive(&mut source, &mut sink)?;
        summary.flagged += sink.flagged;
        summary.cut_patches += sink.cut;
        summary.bounded = sink.bounded;
        let mut sig = std::mem::take(&mut sink.sigmas);
        sig.sort_by(f64::total_cmp);
        if let (Some(f), Some(l)) = (sig.first(), sig.last()) {
            let m = scale.metres[0];
            summary.noise_sigma = Some([f * m, sig[sig.len() / 2] * m, l * m]);
        }
        for tile in &part.tiles {
            summary.largest_tile = summary.largest_tile.max(tile.total);
            summary.halo_points += tile.total - tile.owned;
        }
        pb.finish_and_clear();
    }
    scales.sort_by(|a, b| a.total_cmp(b));
    if let (Some(f), Some(l)) = (scales.first(), scales.last()) {
        let m = scale.metres[0];
        summary.noise_scale = Some([f * m, scales[scales.len() / 2] * m, l * m]);
    }
    summary.times.denoise = t.elapsed().as_secs_f64();

    // 4. Write.
    let t = Instant::now();
    {
        let _s = tracing::info_span!("write").entered();
        memory::release_freed_heap();
        let points = match (&relabel, raw_spill_path.as_deref()) {
            (Some(plan), Some(keys)) => Points::Relabel {
                plan,
                keys,
                bounds: owned_bounds,
            },
            (_, raw) => Points::Patch { raw_spill: raw },
        };
        write_output(
            &layout,
            &out_layout,
            output,
            &results,
            points,
            opts,
            plan.chunk,
            scale.metres,
            &mut summary,
        )?;
    }
    summary.times.write = t.elapsed().as_secs_f64();
    drop(results);
    drop(scratch);
    summary.wall = started.elapsed().as_secs_f64();
    summary.peak_rss = memory::peak_rss();
    Ok(summary)
}

/// The file's units as the pipeline needs them: metric options converted, Z's unit relative
/// to X/Y's, metres per unit for reports.
struct FileScale {
    /// `--noise-scale` in file (horizontal) units.
    noise_scale: Option<f64>,
    /// `--halo` in file units.
    halo: Option<f64>,
    /// Horizontal units per vertical unit: Z is multiplied by it before denoising so the
    /// cloud is isotropic, and displacements divided by it after.
    z_factor: f64,
    /// File units per metre (the metres frame's `units_per_model_unit`).
    units_per_metre: f64,
    /// Metres per unit of X, Y, Z (1 where unknown, e.g. degrees), for reported displacements.
    metres: [f64; 3],
}

impl FileScale {
    fn new(units: &crate::crs::Units, opts: &CleanOptions, input: &Path) -> Result<FileScale> {
        if units.geographic {
            if opts.noise_scale.is_some() || opts.halo.is_some() {
                return Err(Error::invalid(
                    "--noise-scale/--halo",
                    format!(
                        "{}: coordinates are longitude/latitude in degrees, so a length in metres \
                         has no fixed size in them; reproject to a projected CRS first",
                        input.display()
                    ),
                ));
            }
            tracing::warn!(
                input = %input.display(),
                "coordinates are in degrees (geographic CRS): neighbourhoods mix degrees and \
                 metres; results are only meaningful after reprojection"
            );
            return Ok(FileScale {
                noise_scale: None,
                halo: None,
                z_factor: 1.0,
                units_per_metre: 1.0,
                metres: [1.0; 3],
            });
        }
        let (h, v) = (units.horizontal, units.vertical);
        Ok(FileScale {
            noise_scale: opts.noise_scale.map(|m| m / h),
            halo: opts.halo.map(|m| m / h),
            z_factor: v / h,
            units_per_metre: 1.0 / h,
            metres: [h, h, v],
        })
    }
}

/// One spatial tile as a frame: its spilled records (owned and halo) and their positions
/// relative to the tile centre, f32, file units.
struct TileFrame {
    recs: Vec<Rec>,
    /// Positions of the records that take part (not ignored), in record order.
    local: Vec<Point3>,
    /// For each entry of `local`, its record in `recs`.
    of: Vec<u32>,
    mode: FrameMode,
    noise_scale: Option<f64>,
    /// The tile's noise σ (local units), when displacements are bounded.
    noise_sigma: Option<f64>,
    /// The tile centre subtracted from the positions (file units relative to the offset; Z
    /// before the `z_factor`).
    centre: [f64; 3],
    /// Beam origins of `local` (same frame; NaN for halo points and points outside the
    /// trajectory), with a trajectory.
    origins: Option<Vec<Point3>>,
    /// Calibration groups of `local` (`LASER_UNKNOWN` for halo points), with a laser field.
    lasers: Option<Vec<u32>>,
}

impl SourceFrame for TileFrame {
    fn positions(&self) -> &[Point3] {
        &self.local
    }
    fn frame_mode(&self) -> Option<FrameMode> {
        Some(self.mode)
    }
    fn origins(&self) -> Option<&[Point3]> {
        self.origins.as_deref()
    }
    fn lasers(&self) -> Option<&[u32]> {
        self.lasers.as_deref()
    }
}

/// A record's calibration group: its point source ID (sweep, pass) in the high 16 bits and
/// its laser (`field`'s value, its low 16 bits) in the low ones.
fn laser_group(format: u8, rec: &[u8], field: &format::RecordField) -> u32 {
    (u32::from(format::point_source_id(format, rec)) << 16) | (field.read(rec) as u32 & 0xFFFF)
}

/// The calibration groups of a tile's points: owned points' from the side file, halo
/// points' unknown (as their beam origins are).
fn tile_lasers(frame: &TileFrame, groups: &TimeFile) -> Result<Vec<u32>> {
    let (owned, idx) = owned_records(frame);
    let g = groups.read(&idx)?;
    let mut out = vec![gpcd_denoise::LASER_UNKNOWN; frame.of.len()];
    for (&j, v) in owned.iter().zip(g) {
        out[j] = v as u32;
    }
    Ok(out)
}

/// The owned entries of a tile's `local` and their record indices in the input file.
fn owned_records(frame: &TileFrame) -> (Vec<usize>, Vec<u64>) {
    let owned: Vec<usize> = (0..frame.of.len())
        .filter(|&j| frame.recs[frame.of[j] as usize].owned)
        .collect();
    let idx = owned
        .iter()
        .map(|&j| frame.recs[frame.of[j] as usize].idx)
        .collect();
    (owned, idx)
}

/// The beam origins of a tile's points: the trajectory at each owned point's GPS time, in
/// the tile's local frame. Halo points get none (NaN): a method moves only owned points, and
/// a neighbouring file's border points have no time here.
fn tile_origins(
    layout: &LasLayout,
    frame: &TileFrame,
    times: &TimeFile,
    traj: &Trajectory,
    scale: &FileScale,
) -> Result<Vec<Point3>> {
    let (owned, idx) = owned_records(frame);
    let t = times.read(&idx)?;
    let local =
        crate::trajectory::local_origins(traj, &t, layout.offset, frame.centre, scale.z_factor);
    let mut out = vec![[f32::NAN; 3]; frame.of.len()];
    for (&j, o) in owned.iter().zip(local) {
        out[j] = o;
    }
    Ok(out)
}

/// With a trajectory: the record offset of the GPS time, after checking that the file has
/// one and that the method uses beam origins; without one, that the method does not need
/// them.
fn check_trajectory(
    layout: &LasLayout,
    method: &dyn Denoiser,
    opts: &CleanOptions,
    input: &Path,
) -> Result<Option<usize>> {
    match (&opts.trajectory, method.uses_origins()) {
        (None, false) => Ok(None),
        (None, true) => Err(Error::invalid(
            "--trajectory",
            format!(
                "{} moves points along their beams and needs the survey's trajectory \
                 (--trajectory FILE) for {}",
                method.name(),
                input.display()
            ),
        )),
        (Some(t), false) => Err(Error::invalid(
            "--trajectory",
            format!(
                "{}: method {} does not use beam origins; use --method beam",
                t.source().display(),
                method.name()
            ),
        )),
        (Some(_), true) => crate::trajectory::gps_time_offset(layout.format)
            .map(Some)
            .ok_or_else(|| {
                Error::invalid(
                    "--trajectory",
                    format!(
                        "{}: point format {} has no GPS time, so the points cannot be placed \
                         on the trajectory (formats 1, 3-10 carry it)",
                        input.display(),
                        layout.format
                    ),
                )
            }),
    }
}

/// The partition's tiles, read back from their spill files one at a time (each file is
/// removed once read).
struct TileSource<'a> {
    layout: &'a LasLayout,
    tiles: std::slice::Iter<'a, tiling::TileFile>,
    opts: &'a CleanOptions,
    scale: &'a FileScale,
    /// Tiles whose points are all ignored have nothing to denoise: their results are written
    /// here directly.
    results: &'a ResultFile,
    progress: &'a ProgressBar,
    /// With a trajectory: the records' GPS times and the trajectory (beam origins).
    beams: Option<(&'a TimeFile, &'a Trajectory)>,
    /// With a laser field: the records' calibration groups (as f64).
    lasers: Option<&'a TimeFile>,
    /// Whether displacements are bounded and the method may move points: then each tile's
    /// noise σ is estimated for the bound.
    bounds_moves: bool,
}

impl FrameSource for TileSource<'_> {
    type Frame = TileFrame;

    fn next_frame(&mut self) -> Result<Option<TileFrame>> {
        // The previous tile's buffers are freed by now.
        let trim = memory::release_freed_heap();
        tracing::trace!(secs = trim.as_secs_f64(), "heap trimmed");
        for tile in self.tiles.by_ref() {
            let recs = {
                let _s = tracing::debug_span!("tile_read", points = tile.total).entered();
                RecReader::open(&tile.path, 1 << 14)?.read_all()?
            };
            let _ = std::fs::remove_file(&tile.path);
            if recs.iter().all(|r| r.ignored) {
                let mut res = kept_results(&recs);
                self.progress.inc(res.len() as u64);
                self.results.write(&mut res)?;
                continue;
            }
            let mut frame = tile_frame(self.layout, recs, self.opts, self.scale, self.bounds_moves);
            if let Some((tf, traj)) = self.beams {
                let origins = tile_origins(self.layout, &frame, tf, traj, self.scale)?;
                // Points move along their beams: the bound is in σ of the noise along them.
                if frame.noise_sigma.is_some() {
                    frame.noise_sigma = Some(
                        gpcd_denoise::classical::beam::range_noise(
                            &frame.local,
                            &origins,
                            4000,
                            16,
                        )
                        .unwrap_or(0.0),
                    );
                }
                if let Some(gf) = self.lasers {
                    let lasers = tile_lasers(&frame, gf)?;
                    // Moves that also remove each laser's range offset are bounded by the
                    // noise and the offsets together.
                    if let Some(s) = frame.noise_sigma {
                        let across = gpcd_denoise::classical::beam::range_noise_across_lasers(
                            &frame.local,
                            &origins,
                            &lasers,
                            4000,
                            48,
                        );
                        frame.noise_sigma = Some(across.map_or(s, |a| a.max(s)));
                    }
                    frame.lasers = Some(lasers);
                }
                frame.origins = Some(origins);
            }
            return Ok(Some(frame));
        }
        Ok(None)
    }
}

/// Centres a tile (f64, file units relative to the offset, then narrowed to f32; Z in
/// horizontal units) and picks its patch frame; estimates its noise σ when `bounds_moves`
/// (displacements bounded, a method that may move points).
fn tile_frame(
    layout: &LasLayout,
    recs: Vec<Rec>,
    opts: &CleanOptions,
    scale: &FileScale,
    bounds_moves: bool,
) -> TileFrame {
    let _s = tracing::debug_span!("tile_frame", points = recs.len()).entered();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for r in recs.iter().filter(|r| !r.ignored) {
        let p = layout.rel(r.xyz);
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let c = [
        (lo[0] + hi[0]) / 2.0,
        (lo[1] + hi[1]) / 2.0,
        (lo[2] + hi[2]) / 2.0,
    ];
    let of: Vec<u32> = (0..recs.len() as u32)
        .filter(|&k| !recs[k as usize].ignored)
        .collect();
    let local: Vec<Point3> = {
        use rayon::prelude::*;
        of.par_iter()
            .map(|&k| {
                let r = &recs[k as usize];
                let p = layout.rel(r.xyz);
                [
                    (p[0] - c[0]) as f32,
                    (p[1] - c[1]) as f32,
                    ((p[2] - c[2]) * scale.z_factor) as f32,
                ]
            })
            .collect()
    };
    // The noise scale only matters to the model frame; classical methods work in metres.
    let wants_spacing =
        scale.noise_scale.is_none() && matches!(opts.frame, ModelFrame::Model { .. });
    // One k-d tree for both estimates, built only if one is needed and dropped before the
    // engine runs.
    let index = (wants_spacing || bounds_moves).then(|| KnnIndex::new(&local));
    let noise_scale = match (scale.noise_scale, &index) {
        (Some(s), _) => Some(s),
        (None, Some(ix)) if wants_spacing => {
            Some(spacing_in(ix, &local, 20_000).unwrap_or(layout.scale[0].max(1e-6)))
        }
        _ => None,
    };
    let mode = match (opts.frame, noise_scale) {
        (ModelFrame::Model { noise_fraction }, Some(s)) => FrameMode::Metric {
            units_per_model_unit: s / noise_fraction,
        },
        _ => FrameMode::Metric {
            units_per_model_unit: scale.units_per_metre,
        },
    };
    // Estimated before the engine runs, only when bounding.
    let noise_sigma = match (bounds_moves, &index) {
        (true, Some(ix)) => Some(noise_in(ix, &local, 4000, 16).unwrap_or(0.0)),
        _ => None,
    };
    drop(index);
    TileFrame {
        recs,
        local,
        of,
        mode,
        noise_scale,
        noise_sigma,
        centre: c,
        origins: None,
        lasers: None,
    }
}

/// Writes each owned point's result: its displacement re-quantised onto the file's integer
/// grid (`X' = X + round(dx / scale_x)`; a point the method did not move keeps its integers
/// exactly) and its noise flag.
struct ResultSink<'a> {
    layout: &'a LasLayout,
    /// Horizontal units per vertical unit (the tile's Z was multiplied by it).
    z_factor: f64,
    results: &'a ResultFile,
    progress: &'a ProgressBar,
    flagged: u64,
    cut: usize,
    scales: &'a mut Vec<f64>,
    /// Displacement bound in noise σ (None = unbounded).
    max_move_sigmas: Option<f64>,
    /// Points cut to the bound.
    bounded: u64,
    /// Noise σ of each tile whose points moved (file units).
    sigmas: Vec<f64>,
}

/// The results of a tile's owned, ignored records: written back as they were.
fn kept_results(recs: &[Rec]) -> Vec<PointResult> {
    recs.iter()
        .filter(|r| r.owned && r.ignored)
        .map(|r| PointResult {
            idx: r.idx,
            xyz: r.xyz,
            flags: RES_WRITTEN,
        })
        .collect()
}

impl FrameSink<TileFrame> for ResultSink<'_> {
    fn put(&mut self, tile: TileFrame, d: Denoised) -> Result<()> {
        let out = &d.output;
        tracing::debug!(
            points = tile.local.len(),
            patches = out.report.tiles,
            engine_halo = out.report.halo_points,
            secs = out.report.elapsed.as_secs_f64(),
            noise_scale = tile.noise_scale,
            "tile denoised"
        );
        let _s = tracing::debug_span!("tile_results", points = tile.local.len()).entered();
        let scale = self.layout.scale;
        let moves = out.points.iter().zip(&tile.local).any(|(a, b)| a != b);
        // The bound in the tile's local units, for tiles that moved.
        let bound = match (self.max_move_sigmas, tile.noise_sigma, moves) {
            (Some(f), Some(sigma), true) => {
                self.sigmas.push(sigma);
                Some(f * sigma)
            }
            _ => None,
        };
        let mut res = if moves {
            kept_results(&tile.recs)
        } else {
            // Flag-only (nothing moved): every owned point keeps its integers. One pass in
            // record order: `tile.of` lists the records that take part, in that order, so
            // the engine's flags follow the records.
            debug_assert_eq!(out.flags.len(), tile.of.len());
            let owned = tile.recs.iter().filter(|r| r.owned).count();
            let mut res = Vec::with_capacity(owned);
            let mut flags = out.flags.iter();
            for r in &tile.recs {
                let noise = !r.ignored && flags.next().copied().unwrap_or(false);
                if r.owned {
                    self.flagged += u64::from(noise);
                    res.push(PointResult {
                        idx: r.idx,
                        xyz: r.xyz,
                        flags: RES_WRITTEN | if noise { RES_NOISE } else { 0 },
                    });
                }
            }
            res
        };
        for (j, &k) in tile.of.iter().enumerate().filter(|_| moves) {
            let r = &tile.recs[k as usize];
            if !r.owned {
                continue;
            }
            let mut xyz = r.xyz;
            let mut d = [0f64; 3];
            for (a, da) in d.iter_mut().enumerate() {
                *da = out.points[j][a] as f64 - tile.local[j][a] as f64;
            }
            if let Some(b) = bound {
                let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                if len > b {
                    let f = if len.is_finite() { b / len } else { 0.0 };
                    d.iter_mut().for_each(|v| *v *= f);
                    self.bounded += 1;
                }
            }
            for a in 0..3 {
                let mut dx = d[a];
                if a == 2 {
                    dx /= self.z_factor;
                }
                if dx != 0.0 {
                    let v = r.xyz[a] as f64 + (dx / scale[a]).round();
                    if !(v >= i32::MIN as f64 && v <= i32::MAX as f64) {
                        return Err(Error::invalid(
                            "displacement",
                            format!(
                                "point {} moved outside the file's coordinate range (scale/offset); \
                                 the method diverged or --noise-scale is wrong",
                                r.idx
                            ),
                        ));
                    }
                    xyz[a] = v as i32;
                }
            }
            let noise = out.flags[j];
            self.flagged += u64::from(noise);
            res.push(PointResult {
                idx: r.idx,
                xyz,
                flags: RES_WRITTEN | if noise { RES_NOISE } else { 0 },
            });
        }
        self.progress.inc(res.len() as u64);
        self.results.write(&mut res)?;
        self.cut += out.report.cut_tiles;
        self.scales.extend(tile.noise_scale);
        Ok(())
    }
}

enum Sink<'w, W: Write + Seek + Send + Sync> {
    Las(&'w mut W),
    Laz(laz::ParLasZipCompressor<&'w mut W>),
}

/// How the write pass produces the point records.
enum Points<'a> {
    /// Every record patched (coordinates, class or flag, removal, added dimension) and
    /// written or compressed again; LAZ input's records from the scan's spill when given.
    Patch { raw_spill: Option<&'a Path> },
    /// LAZ chunks copied with only their classification layer coded again
    /// ([`crate::relabel`]): the class keys the scan spilled, the owned points' raw bounds.
    Relabel {
        plan: &'a RelabelPlan,
        keys: &'a Path,
        bounds: ([i32; 3], [i32; 3]),
    },
}

/// What the write pass counted.
struct WriteStats {
    /// Raw bounds of the written points.
    lo: [i32; 3],
    hi: [i32; 3],
    moved: u64,
    sum_disp: f64,
    max_disp: f64,
    hist: DisplacementHistogram,
    withheld: u64,
    /// Points whose class changed, by old class.
    changes: Vec<u64>,
    written: u64,
    counts: format::PointCounts,
    removed: u64,
}

impl WriteStats {
    fn new() -> Self {
        WriteStats {
            lo: [i32::MAX; 3],
            hi: [i32::MIN; 3],
            moved: 0,
            sum_disp: 0.0,
            max_disp: 0.0,
            hist: DisplacementHistogram::new(),
            withheld: 0,
            changes: vec![0; 256],
            written: 0,
            counts: format::PointCounts::default(),
            removed: 0,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn write_output(
    layout: &LasLayout,
    ol: &OutputLayout,
    output: &Path,
    results: &ResultFile,
    points: Points<'_>,
    opts: &CleanOptions,
    chunk: usize,
    metres: [f64; 3],
    summary: &mut CleanSummary,
) -> Result<()> {
    let n = layout.n_points;
    let pb = bar(opts, n, "write");
    let mut st = WriteStats::new();
    write_atomic(output, |w| {
        let io = |e| Error::io(output, e);
        w.write_all(&ol.header).map_err(io)?;
        for v in &ol.vlrs {
            w.write_all(&v.bytes).map_err(io)?;
        }
        w.write_all(&ol.vlr_padding).map_err(io)?;
        match &points {
            Points::Patch { raw_spill } => patch_points(
                w, layout, ol, output, results, *raw_spill, opts, chunk, metres, &pb, &mut st,
            )?,
            Points::Relabel { plan, keys, bounds } => {
                relabel_points(
                    w, layout, output, plan, keys, results, opts, chunk, &pb, &mut st,
                )?;
                (st.lo, st.hi) = *bounds;
            }
        }
        // EVLRs, streamed from the input.
        let evlr_start = w.stream_position().map_err(io)?;
        if !ol.evlrs.is_empty() {
            let mut f = File::open(&layout.path).map_err(|e| Error::io(&layout.path, e))?;
            for e in &ol.evlrs {
                f.seek(SeekFrom::Start(e.file_offset))
                    .map_err(|e| Error::io(&layout.path, e))?;
                let copied = std::io::copy(&mut (&mut f).take(e.len()), w).map_err(io)?;
                if copied != e.len() {
                    return Err(las_err(&layout.path, "truncated EVLR"));
                }
            }
        }
        let bounds = (st.written > 0).then(|| {
            let to_file = |v: [i32; 3]| {
                [
                    v[0] as f64 * layout.scale[0] + layout.offset[0],
                    v[1] as f64 * layout.scale[1] + layout.offset[1],
                    v[2] as f64 * layout.scale[2] + layout.offset[2],
                ]
            };
            (to_file(st.lo), to_file(st.hi))
        });
        let header = ol.finish_header(
            layout,
            bounds,
            evlr_start,
            opts.remove_noise.then_some(&st.counts),
        );
        w.seek(SeekFrom::Start(0)).map_err(io)?;
        w.write_all(&header).map_err(io)?;
        w.seek(SeekFrom::End(0)).map_err(io)?;
        Ok(())
    })?;
    pb.finish_and_clear();
    summary.points_out = st.written;
    summary.removed = st.removed;
    summary.moved = st.moved;
    summary.mean_displacement = if st.written > 0 {
        st.sum_disp / st.written as f64
    } else {
        0.0
    };
    summary.max_displacement = st.max_disp;
    summary.p99_displacement = st.hist.quantile(0.99).min(st.max_disp);
    summary.withheld = st.withheld;
    let to = match opts.noise_mark {
        NoiseMark::Class(c) => c,
        NoiseMark::Withheld => 0,
    };
    summary.class_changes = st
        .changes
        .iter()
        .enumerate()
        .filter(|(_, c)| **c > 0)
        .map(|(from, c)| (from as u8, to, *c))
        .collect();
    Ok(())
}

fn unprocessed(index: u64) -> Error {
    Error::Other(format!(
        "internal error: point {index} was not processed by any tile"
    ))
}

/// [`Points::Patch`]: every record read (from `raw_spill` or the input), patched with its
/// result, and written or compressed on a second thread.
#[allow(clippy::too_many_arguments)]
fn patch_points<W: Write + Seek + Send + Sync>(
    w: &mut W,
    layout: &LasLayout,
    ol: &OutputLayout,
    output: &Path,
    results: &ResultFile,
    raw_spill: Option<&Path>,
    opts: &CleanOptions,
    chunk: usize,
    metres: [f64; 3],
    pb: &ProgressBar,
    st: &mut WriteStats,
) -> Result<()> {
    let n = layout.n_points;
    let rl = layout.record_len as usize;
    let orl = ol.record_len as usize;
    let fmt = layout.format;
    let mut res_reader = results.reader()?;
    let mut res = Vec::new();
    let sink = match &ol.laz_vlr {
        Some(v) => Sink::Laz(
            laz::ParLasZipCompressor::new(&mut *w, v.clone())
                .map_err(|e| Error::invalid("LAZ", e.to_string()))?,
        ),
        None => Sink::Las(&mut *w),
    };
    // Records are read and patched on this thread while the previous chunk is written
    // (or compressed) on another: at most two output chunks exist at a time.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<u8>>(0);
    let (back_tx, back_rx) = std::sync::mpsc::channel::<Vec<u8>>();
    let sink = std::thread::scope(|scope| -> Result<_> {
        let writer = scope.spawn(move || -> Result<_> {
            let io = |e| Error::io(output, e);
            let mut sink = sink;
            for buf in rx {
                match &mut sink {
                    Sink::Las(w) => w.write_all(&buf).map_err(io)?,
                    Sink::Laz(c) => c.compress_many(&buf).map_err(io)?,
                }
                // The reader may have finished and gone: nothing to recycle then.
                let _ = back_tx.send(buf);
            }
            Ok(sink)
        });
        let patch_chunk = |first: u64, raw: &[u8]| -> Result<()> {
            let m = raw.len() / rl;
            res_reader.read(m, &mut res)?;
            // A buffer the writer is done with, or a new one.
            let mut out = back_rx.try_recv().unwrap_or_default();
            out.clear();
            out.reserve(m * orl);
            for (k, rec) in raw.chunks_exact(rl).enumerate() {
                let (new, flags) = res[k];
                if flags & RES_WRITTEN == 0 {
                    return Err(unprocessed(first + k as u64));
                }
                if opts.remove_noise {
                    let class = format::classification(fmt, rec);
                    let noise = (opts.classify_noise && flags & RES_NOISE != 0)
                        || class == NOISE_CLASS
                        || class == HIGH_NOISE_CLASS;
                    if noise {
                        st.removed += 1;
                        continue;
                    }
                    st.counts.add(fmt, rec);
                }
                let start = out.len();
                out.extend_from_slice(rec);
                let o = &mut out[start..start + rl];
                let old = format::xyz_raw(rec);
                let mut disp = 0.0f64;
                if opts.classify_noise && flags & RES_NOISE != 0 {
                    match opts.noise_mark {
                        NoiseMark::Class(class) => {
                            let from = format::classification(fmt, rec);
                            if from != class {
                                st.changes[from as usize] += 1;
                                format::set_classification(fmt, o, class);
                            }
                        }
                        NoiseMark::Withheld => {
                            if !format::withheld(fmt, rec) {
                                st.withheld += 1;
                                format::set_withheld(fmt, o);
                            }
                        }
                    }
                } else if new != old {
                    format::set_xyz_raw(o, new);
                    let mut d2 = 0.0;
                    for a in 0..3 {
                        let d = (new[a] as f64 - old[a] as f64) * layout.scale[a] * metres[a];
                        d2 += d * d;
                    }
                    disp = d2.sqrt();
                    st.moved += 1;
                    st.sum_disp += disp;
                    st.max_disp = st.max_disp.max(disp);
                    st.hist.add(disp);
                }
                let fin = format::xyz_raw(o);
                for a in 0..3 {
                    st.lo[a] = st.lo[a].min(fin[a]);
                    st.hi[a] = st.hi[a].max(fin[a]);
                }
                if orl > rl {
                    out.extend_from_slice(&(disp as f32).to_le_bytes());
                }
            }
            st.written += (out.len() / orl) as u64;
            pb.inc(m as u64);
            // A send fails only when the writer stopped on an error (reported below).
            tx.send(out)
                .map_err(|_| Error::Other("output writer stopped".into()))
        };
        let read = match raw_spill {
            Some(p) => for_each_spilled_chunk(p, rl, n, chunk, patch_chunk),
            None => for_each_chunk(layout, chunk, Fields::All, patch_chunk),
        };
        drop(tx);
        let wrote = writer
            .join()
            .map_err(|_| Error::Other("output writer panicked".into()))?;
        // The writer's own error explains a failed send better than the send does.
        let sink = wrote?;
        read?;
        Ok(sink)
    })?;
    if let Sink::Laz(mut c) = sink {
        c.done().map_err(|e| Error::invalid("LAZ", e.to_string()))?;
    }
    Ok(())
}

/// [`Points::Relabel`]: the input's chunks read in order, relabelled in parallel batches of
/// at most `batch_points` points (one chunk at least), written with a new chunk table.
#[allow(clippy::too_many_arguments)]
fn relabel_points<W: Write + Seek>(
    w: &mut W,
    layout: &LasLayout,
    output: &Path,
    plan: &RelabelPlan,
    keys_path: &Path,
    results: &ResultFile,
    opts: &CleanOptions,
    batch_points: usize,
    pb: &ProgressBar,
    st: &mut WriteStats,
) -> Result<()> {
    use rayon::prelude::*;
    let NoiseMark::Class(mark) = opts.noise_mark else {
        return Err(Error::Other(
            "internal error: relabelling marks noise by class".into(),
        ));
    };
    let io = |e| Error::io(output, e);
    let path = &layout.path;
    let open = |p: &Path| -> Result<BufReader<File>> {
        Ok(BufReader::with_capacity(
            1 << 20,
            File::open(p).map_err(|e| Error::io(p, e))?,
        ))
    };
    let mut input = open(path)?;
    input
        .seek(SeekFrom::Start(plan.data_start))
        .map_err(|e| Error::io(path, e))?;
    let mut keys_in = open(keys_path)?;
    let mut res_reader = results.reader()?;
    let mut res = Vec::new();
    // The chunk-table pointer, set once the table is written.
    let start = w.stream_position().map_err(io)?;
    w.write_all(&(-1i64).to_le_bytes()).map_err(io)?;
    let mut table = laz::laszip::ChunkTable::with_capacity(plan.chunks.len());
    let mut first = 0u64;
    let mut at = 0usize;
    while at < plan.chunks.len() {
        let mut end = at;
        let mut points = 0u64;
        while end < plan.chunks.len()
            && (end == at || points + plan.chunks[end].0 <= batch_points as u64)
        {
            points += plan.chunks[end].0;
            end += 1;
        }
        let mut jobs = Vec::with_capacity(end - at);
        for &(m, bytes) in &plan.chunks[at..end] {
            let m = m as usize;
            let mut data = vec![0u8; bytes as usize];
            input.read_exact(&mut data).map_err(|e| {
                las_err(
                    path,
                    format!("truncated LAZ chunk after {first} points: {e}"),
                )
            })?;
            let mut raw = vec![0u8; 3 * m];
            keys_in
                .read_exact(&mut raw)
                .map_err(|e| Error::io(keys_path, e))?;
            let keys: Vec<ClassKey> = raw.chunks_exact(3).map(|k| [k[0], k[1], k[2]]).collect();
            res_reader.read(m, &mut res)?;
            let mut classes = Vec::with_capacity(m);
            for (k, (key, &(_, flags))) in keys.iter().zip(&res).enumerate() {
                if flags & RES_WRITTEN == 0 {
                    return Err(unprocessed(first + k as u64));
                }
                let from = key[2];
                let noise = opts.classify_noise && flags & RES_NOISE != 0;
                classes.push(if noise && from != mark {
                    st.changes[from as usize] += 1;
                    mark
                } else {
                    from
                });
            }
            jobs.push((data, keys, classes));
            first += m as u64;
        }
        let chunks: Vec<Result<Vec<u8>>> = jobs
            .par_iter()
            .map(|(data, keys, classes)| {
                let mut out = Vec::new();
                plan.items
                    .relabel_chunk(data, keys, classes, &mut out)
                    .map_err(|e| las_err(path, format!("corrupt LAZ chunk: {e}")))?;
                Ok(out)
            })
            .collect();
        for (chunk, &(m, _)) in chunks.into_iter().zip(&plan.chunks[at..end]) {
            let chunk = chunk?;
            w.write_all(&chunk).map_err(io)?;
            table.push(laz::laszip::ChunkTableEntry {
                point_count: m,
                byte_count: chunk.len() as u64,
            });
        }
        pb.inc(points);
        at = end;
    }
    let table_at = w.stream_position().map_err(io)?;
    table.write_to(&mut *w, &plan.vlr).map_err(io)?;
    let end = w.stream_position().map_err(io)?;
    w.seek(SeekFrom::Start(start)).map_err(io)?;
    w.write_all(&(table_at as i64).to_le_bytes()).map_err(io)?;
    w.seek(SeekFrom::Start(end)).map_err(io)?;
    st.written = first;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_estimate_recovers_the_noise_of_a_noisy_plane() {
        let mut rng = gpcd_core::util::Rng::new(3);
        for sigma in [0.002, 0.01, 0.03] {
            let pts: Vec<Point3> = (0..40_000)
                .map(|i| {
                    let (x, y) = ((i % 200) as f64 * 0.05, (i / 200) as f64 * 0.05);
                    [x as f32, y as f32, (sigma * rng.normal()) as f32]
                })
                .collect();
            let got = estimate_noise(&pts, 2000, 16).unwrap();
            assert!(
                got > 0.6 * sigma && got < 1.2 * sigma,
                "σ {sigma}: estimated {got}"
            );
        }
        assert!(estimate_noise(&[[0.0; 3]; 5], 10, 16).is_none());
    }

    #[test]
    fn displacement_p99_is_within_a_bin_of_the_exact_one() {
        let mut h = DisplacementHistogram::new();
        assert_eq!(h.quantile(0.99), 0.0);
        let mut v: Vec<f64> = (1..=10_000).map(|i| 1e-4 * i as f64).collect();
        v.push(50.0); // one far outlier does not move the p99
        for &d in &v {
            h.add(d);
        }
        v.sort_by(f64::total_cmp);
        let exact = v[(0.99 * v.len() as f64).ceil() as usize - 1];
        let got = h.quantile(0.99);
        assert!(got >= exact && got <= exact * 1.011, "{got} vs {exact}");
        // Zero and huge values land in the end bins.
        h.add(0.0);
        h.add(1e9);
        assert!(h.quantile(1.0) >= 1e4);
    }
}
