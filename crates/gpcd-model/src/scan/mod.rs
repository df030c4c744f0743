//! `gpcd-scan`: a learned gradient field for LiDAR and depth frames, in metres, along beams.
//!
//! The object backbones (Score, PSR) work on unit-sphere patches and move points in any
//! direction; a LiDAR or depth frame needs neither. Here a point only moves along its beam
//! (the ray from the sensor origin, where range noise acts), by a few learned steps:
//!
//! 1. neighbourhoods once per frame: the range image's window (organised frames, ring fields,
//!    or rings estimated from beam elevations), else 3-D k-NN;
//! 2. the frame's range noise σ(range), estimated robustly from the frame (or given);
//! 3. each step computes [`features`] (range fits of the neighbours that are not across a
//!    depth edge, in σ units) and a small MLP ([`net`]) returns the range update in σ;
//! 4. before the steps, a per-laser range bias (one offset per range-image row, as Velodyne
//!    sensors have) is calibrated frame-wide from other-row neighbours, at most `bias_bound`
//!    metres per row;
//! 5. every point's displacement by the steps is bounded by `bound` σ (and `max_move`,
//!    metres) around its calibrated range, so a point moves at most `bias_bound + bound·σ`
//!    and never by metres;
//! 6. on range images, mixed pixels (returns floating in the gap of a depth edge, [`mixed`])
//!    are found after the bias calibration, flagged ([`Patch::flags`]), kept out of every
//!    other point's neighbourhood and not moved: they keep their input bits.
//!
//! Points keep their order, count, beam (azimuth/elevation) and every non-xyz byte; points
//! that do not move keep their exact input bits. The shipped weights (models/gpcd-scan.*)
//! are embedded in the binary and were made by `gpcd train scan` on replay-data-gen frames.

pub mod features;
pub mod mixed;
pub mod net;
pub mod pass;
pub mod row_bias;
pub mod uniform;

use crate::kernels::Precision;
use crate::weights::WeightFile;
use features::{Beams, NeighbourhoodConfig, Neighbourhoods, NoiseProfile};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{GridLayout, GridPos, Point3};
use gpcd_denoise::{Denoiser, FrameMode, MethodSpec, Patch, PatchReport, StepControl, TileSpec};
use mixed::MixedConfig;
use net::ScanNet;
use rayon::prelude::*;
use std::path::Path;
use std::sync::Arc;
use uniform::TangentialUniNet;

/// The CPU paths the scan model runs on this machine (for bench output): the range-image
/// feature pass and the step network.
pub fn cpu_paths() -> String {
    format!(
        "range-image features {}, step network {}",
        pass::FeaturePath::detect().name(),
        crate::head_mlp::HeadPath::detect().name()
    )
}

/// The shipped scan model, embedded at build time.
pub const EMBEDDED: &[u8] = crate::shipped::GPCD_SCAN.bytes;

/// Where the embedded weights came from (for `gpcd methods`).
pub const EMBEDDED_NAME: &str = "models/gpcd-scan.safetensors (embedded)";

/// Parameters `gpcd-scan` accepts.
pub const PARAMS: &[&str] = &[
    "steps",
    "sigma",
    "bound",
    "max_move",
    "origin",
    "half_rows",
    "half_cols",
    "half_cols_row",
    "k",
    "edge_sigmas",
    "edge_fraction",
    "wrap",
    "precision",
    "bias_rounds",
    "bias_bound",
    "image_steps",
    "image_half_rows",
    "image_half_cols",
    "image_half_cols_row",
    "image_bias_rounds",
    "bias_cross_fraction",
    "uninet",
    "uninet_weights",
    "uninet_step",
    "uninet_passes",
    "uninet_bound",
    "mixed_sigmas",
    "mixed_sweeps",
    "mixed_columns",
    "mixed_column_floor",
];

/// The UniNet file the scan UniNet pass uses unless `uninet_weights` names another.
pub const UNINET_WEIGHTS: &str = uniform::WEIGHTS;

/// Which frame classes get the tangential UniNet pass ([`uniform`]) after the range
/// steps. LiDAR sweeps never do: their points must stay on their beams (rings, azimuths).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum UniNetClasses {
    /// No class (the default).
    #[default]
    Off,
    /// Unorganised k-NN clouds ([`FrameClass::Cloud`]).
    Cloud,
    /// Depth cameras' organised images ([`FrameClass::Image`]): points leave their pixels'
    /// rays, which breaks the organisation; only on request.
    Image,
    /// Both.
    CloudImage,
}

impl UniNetClasses {
    /// `off`, `cloud`, `image` or `cloud+image`.
    pub fn parse(s: &str) -> Result<UniNetClasses> {
        match s {
            "off" => Ok(UniNetClasses::Off),
            "cloud" => Ok(UniNetClasses::Cloud),
            "image" => Ok(UniNetClasses::Image),
            "cloud+image" | "image+cloud" => Ok(UniNetClasses::CloudImage),
            _ => Err(Error::invalid(
                "uninet",
                format!("{s:?}: off, cloud, image or cloud+image (never sweeps)"),
            )),
        }
    }

    /// Whether frames of `class` get the pass (never [`FrameClass::Sweep`]).
    pub fn applies(self, class: FrameClass) -> bool {
        matches!(
            (self, class),
            (
                UniNetClasses::Cloud | UniNetClasses::CloudImage,
                FrameClass::Cloud
            ) | (
                UniNetClasses::Image | UniNetClasses::CloudImage,
                FrameClass::Image
            )
        )
    }
}

/// Rounds of the joint per-laser bias solve at inference (`bias_rounds`; the trainer uses
/// [`features::BIAS_ROUNDS`], 3). Two: on validation frames (seeds 2001/2003, σ 1 / 3 cm)
/// the third round lowered the RMS to the surface by up to 8 % (HDL-64E 14.08 / 13.14 →
/// 13.03 / 12.09 mm at 3 cm), but cost ~15 ms per HDL-64E frame, which took the daemon's
/// p99 from 90.6 to 119.9 ms with 18 of 600 frames deadline-cut (`bench-latency --replay
/// hdl64 --seconds 60`, idle 2-core VM; BENCHMARKS.md).
pub const BIAS_ROUNDS: usize = 2;

/// Points per task of a frame's cheap per-point loops (step updates, output positions, bias
/// shifts): a VLP-16 frame (~27K points) runs them on one thread, where splitting cost more
/// CPU than it saved; an HDL-64E frame (~131K) on 4 tasks.
pub const PER_POINT_CHUNK: usize = 32_768;

/// Steps run on depth cameras' images by default (at most the model's).
pub const IMAGE_STEPS: usize = 2;

/// Per-row bias rounds on depth cameras' images by default (where the model's metadata does
/// not say): none. A camera has no per-laser range offsets, and on validation frames (ToF,
/// seeds 2001/2003) calibrating its image rows raised the error (models/gpcd-scan.md).
pub const IMAGE_BIAS_ROUNDS: usize = 0;

/// Rows from which a range image that is not a full 360° sweep counts as a depth camera's
/// image ([`FrameClass::Image`]): more than any LiDAR has lasers (128); depth cameras have
/// 144 (SR4000-class ToF) to 480 (Kinect class) rows or more.
pub const IMAGE_MIN_ROWS: u32 = 129;

/// What kind of frame a run sees, chosen from its structure; each class has its own
/// [`ClassSettings`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FrameClass {
    /// A LiDAR sweep (rings), or any range image with fewer than [`IMAGE_MIN_ROWS`] rows
    /// or going once round the sensor.
    #[default]
    Sweep,
    /// A dense range image that is not a full sweep: a depth camera's.
    Image,
    /// No grid: 3-D k-NN neighbourhoods (unorganised depth clouds). Uses the sweep's
    /// settings (`k` and the edge thresholds; no row bias without rows).
    Cloud,
}

impl FrameClass {
    /// The class of a range image from its cells (`pos`, one per point) and whether it
    /// goes once round the sensor.
    pub fn of_grid(pos: &[GridPos], full_sweep: bool) -> FrameClass {
        let rows = pos
            .iter()
            .filter(|p| p.is_some())
            .map(|p| p.row + 1)
            .max()
            .unwrap_or(0);
        if !full_sweep && rows >= IMAGE_MIN_ROWS {
            FrameClass::Image
        } else {
            FrameClass::Sweep
        }
    }

    /// Lower-case name (`sweep`, `image`, `cloud`).
    pub fn name(self) -> &'static str {
        match self {
            FrameClass::Sweep => "sweep",
            FrameClass::Image => "image",
            FrameClass::Cloud => "cloud",
        }
    }
}

/// How one [`FrameClass`] is processed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClassSettings {
    pub neighbourhood: NeighbourhoodConfig,
    /// Learned steps to run (at most the model's).
    pub steps: usize,
    /// Rounds of per-row (per-laser) bias calibration; 0 = off.
    pub bias_rounds: usize,
    /// The mixed-pixel detector.
    pub mixed: MixedConfig,
}

/// Metadata keys of a scan model that set the image class's windows (absent: the sweep's,
/// as models made before per-class windows were trained) and bias rounds (absent:
/// [`IMAGE_BIAS_ROUNDS`]).
pub const IMAGE_META_KEYS: [&str; 4] = [
    "image.half_rows",
    "image.half_cols",
    "image.half_cols_row",
    "image.bias_rounds",
];

/// Metadata key of a scan model that records the sweeps' bias-fit range fraction it was
/// trained with ([`NeighbourhoodConfig::bias_cross_fraction`]; absent: the default).
pub const BIAS_CROSS_META_KEY: &str = "bias_cross_fraction";

/// The image-class windows and bias rounds a model was trained with, from its metadata
/// ([`IMAGE_META_KEYS`]); `sweep` where a key is absent or unreadable.
pub fn image_settings_of(
    meta: &std::collections::BTreeMap<String, String>,
    sweep: &NeighbourhoodConfig,
) -> (NeighbourhoodConfig, usize) {
    let get = |k: &str, d: u32| meta.get(k).and_then(|v| v.parse().ok()).unwrap_or(d);
    let cfg = NeighbourhoodConfig {
        half_rows: get(IMAGE_META_KEYS[0], sweep.half_rows),
        half_cols: get(IMAGE_META_KEYS[1], sweep.half_cols),
        half_cols_row: get(IMAGE_META_KEYS[2], sweep.half_cols_row),
        ..*sweep
    };
    let rounds = get(IMAGE_META_KEYS[3], IMAGE_BIAS_ROUNDS as u32) as usize;
    (cfg, rounds)
}

/// Range-image neighbourhoods of a grid and its class: `image` settings for a depth
/// camera's image, `sweep` otherwise ([`FrameClass::of_grid`]). `full_sweep`: the columns
/// go once round the sensor (windows continue across the seam where `wrap` allows).
pub fn grid_neighbourhoods(
    pos: &[GridPos],
    full_sweep: bool,
    sweep: &NeighbourhoodConfig,
    image: &NeighbourhoodConfig,
) -> (Neighbourhoods, FrameClass) {
    let class = FrameClass::of_grid(pos, full_sweep);
    let cfg = if class == FrameClass::Image {
        image
    } else {
        sweep
    };
    (Neighbourhoods::from_grid(pos, full_sweep, cfg), class)
}

/// The scan denoiser.
#[derive(Clone, Debug)]
pub struct ScanDenoiser {
    pub net: Arc<ScanNet>,
    /// Steps to run (at most the model's).
    pub steps: usize,
    /// Range noise, cloud units; `None` = estimated per frame.
    pub sigma: Option<f32>,
    /// Largest total displacement, in σ.
    pub bound: f32,
    /// Largest total displacement, cloud units (`None` = only `bound`).
    pub max_move: Option<f32>,
    /// Sensor position in the cloud's frame.
    pub origin: Point3,
    pub neighbourhood: NeighbourhoodConfig,
    pub precision: Precision,
    /// Rounds of per-row (per-laser) bias calibration; 0 = off.
    pub bias_rounds: usize,
    /// Settings for depth cameras' images ([`FrameClass::Image`]); `steps`,
    /// `neighbourhood` and `bias_rounds` above serve sweeps and k-NN clouds.
    pub image: ClassSettings,
    /// Largest per-row bias correction, cloud units (metres).
    pub bias_bound: f32,
    /// The mixed-pixel detector of sweeps (the image class has its own in `image`).
    pub mixed: MixedConfig,
    /// Where the weights came from.
    pub source: String,
    /// Classes that get the tangential UniNet pass, and the pass (loaded unless `Off`).
    pub uninet_classes: UniNetClasses,
    pub uninet: Option<TangentialUniNet>,
    /// Feature-pass buffers kept from frame to frame (shared by clones).
    scratch: Arc<ScratchPool>,
}

/// Feature-pass buffers ([`pass::FeatureScratch`]) kept between frames: one set per frame
/// in flight (a daemon stream has one), at most [`ScratchPool::KEEP`] sets kept.
#[derive(Debug, Default)]
struct ScratchPool(std::sync::Mutex<Vec<pass::FeatureScratch>>);

impl ScratchPool {
    /// Sets kept at most (more frames at once allocate and drop their own).
    const KEEP: usize = 2;

    /// A kept set, or a new empty one.
    fn take(&self) -> pass::FeatureScratch {
        self.0
            .lock()
            .ok()
            .and_then(|mut v| v.pop())
            .unwrap_or_default()
    }

    /// Keeps `s` for a later frame (drops it when [`ScratchPool::KEEP`] are kept).
    fn put(&self, s: pass::FeatureScratch) {
        if let Ok(mut v) = self.0.lock()
            && v.len() < Self::KEEP
        {
            v.push(s);
        }
    }
}

/// What one frame's run found (for tests and benches).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScanReport {
    pub steps: u32,
    /// Range-image neighbourhoods (true) or k-NN (false).
    pub grid: bool,
    /// The class the frame was run as.
    pub class: FrameClass,
    /// Steps the class planned (before any deadline cut).
    pub planned: u32,
    pub noise: Option<NoiseProfile>,
    /// Tangential UniNet passes run ([`uniform`]); 0 where the class has none.
    pub uninet_passes: u32,
    /// Indices of the points flagged as mixed pixels (ascending; not moved).
    pub mixed: Vec<u32>,
}

fn parse_origin(s: &str) -> Result<Point3> {
    let v: Vec<f32> = s
        .split(',')
        .map(|c| c.trim().parse::<f32>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| Error::invalid("origin", format!("{s:?}: expected x,y,z")))?;
    match v[..] {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([x, y, z]),
        _ => Err(Error::invalid("origin", format!("{s:?}: expected x,y,z"))),
    }
}

impl ScanDenoiser {
    /// Builds from a method spec: weights from `spec.weights` or the embedded model.
    pub fn from_spec(spec: &MethodSpec) -> Result<ScanDenoiser> {
        spec.check_keys(PARAMS)?;
        let (file, source) = match &spec.weights {
            Some(p) => (WeightFile::open(p)?, p.display().to_string()),
            None => (
                WeightFile::from_bytes(Path::new(EMBEDDED_NAME), EMBEDDED)?,
                EMBEDDED_NAME.to_string(),
            ),
        };
        let net = ScanNet::load(file)?;
        // One step by default: the second trained step helps HDL-64E and Kinect frames but
        // is not stable on every frame (models/gpcd-scan.md); `steps=2` runs it.
        let steps: usize = spec.param("steps", 1)?;
        if steps == 0 || steps > net.steps.len() {
            return Err(Error::invalid(
                "steps",
                format!("{steps}: this model has 1..={} steps", net.steps.len()),
            ));
        }
        let positive = |k: &str, v: f32| -> Result<f32> {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(Error::invalid(k, format!("{v}: must be a positive number")))
            }
        };
        let sigma = spec
            .param_opt::<f32>("sigma")?
            .map(|s| positive("sigma", s))
            .transpose()?;
        let max_move = spec
            .param_opt::<f32>("max_move")?
            .map(|s| positive("max_move", s))
            .transpose()?;
        let bound = positive("bound", spec.param("bound", 3.0f32)?)?;
        let origin = match spec.param_opt::<String>("origin")? {
            Some(s) => parse_origin(&s)?,
            None => [0.0; 3],
        };
        let d = NeighbourhoodConfig::default();
        let neighbourhood = NeighbourhoodConfig {
            half_rows: spec.param("half_rows", d.half_rows)?.min(3),
            half_cols: spec.param("half_cols", d.half_cols)?.min(8),
            half_cols_row: spec.param("half_cols_row", d.half_cols_row)?.min(16),
            k: spec.param("k", d.k)?.clamp(3, 64),
            edge_sigmas: positive("edge_sigmas", spec.param("edge_sigmas", d.edge_sigmas)?)?,
            edge_fraction: positive(
                "edge_fraction",
                spec.param("edge_fraction", d.edge_fraction)?,
            )?,
            wrap: spec.param("wrap", d.wrap)?,
            bias_cross_fraction: positive(
                "bias_cross_fraction",
                spec.param(
                    "bias_cross_fraction",
                    net.metadata
                        .get(BIAS_CROSS_META_KEY)
                        .and_then(|v| v.parse().ok())
                        .unwrap_or(d.bias_cross_fraction),
                )?,
            )?,
        };
        let precision = match spec.param("precision", "f32".to_string())?.as_str() {
            "f32" => Precision::F32,
            "bf16" => Precision::Bf16,
            p => return Err(Error::invalid("precision", format!("{p:?}: f32 or bf16"))),
        };
        let bias_rounds = spec.param("bias_rounds", BIAS_ROUNDS)?.min(10);
        // Depth cameras' images: the windows the model was trained with for them (its
        // metadata), then any `image_*` parameter.
        let (image_nb, image_rounds) = image_settings_of(&net.metadata, &neighbourhood);
        let image_steps: usize = spec.param("image_steps", IMAGE_STEPS.min(net.steps.len()))?;
        if image_steps == 0 || image_steps > net.steps.len() {
            return Err(Error::invalid(
                "image_steps",
                format!(
                    "{image_steps}: this model has 1..={} steps",
                    net.steps.len()
                ),
            ));
        }
        let image = ClassSettings {
            neighbourhood: NeighbourhoodConfig {
                half_rows: spec.param("image_half_rows", image_nb.half_rows)?.min(3),
                half_cols: spec.param("image_half_cols", image_nb.half_cols)?.min(8),
                half_cols_row: spec
                    .param("image_half_cols_row", image_nb.half_cols_row)?
                    .min(16),
                ..image_nb
            },
            steps: image_steps,
            bias_rounds: spec.param("image_bias_rounds", image_rounds)?.min(10),
            mixed: MixedConfig::default(),
        };
        let bias_bound = spec.param("bias_bound", features::BIAS_BOUND_M)?;
        crate::methods::check_non_negative("bias_bound", bias_bound, "")?;
        let uninet_classes = UniNetClasses::parse(&spec.param("uninet", "off".to_string())?)?;
        let uninet = if uninet_classes == UniNetClasses::Off {
            None
        } else {
            Some(TangentialUniNet::from_spec(
                spec,
                UNINET_WEIGHTS,
                uniform::PASSES,
            )?)
        };
        // Mixed pixels: sweeps test along rows only by default (rows are lasers, whose
        // residual range offsets make a row look like a gap: the column test cost VLP-16
        // and HDL-64E validation frames precision, models/gpcd-scan.md); with
        // `mixed_columns=true` its threshold there is at least `mixed_column_floor` × range.
        let given: Option<f32> = spec.param_opt("mixed_sigmas")?;
        if let Some(s) = given {
            crate::methods::check_non_negative("mixed_sigmas", s, " (0 = no mixed-pixel flags)")?;
        }
        let columns: Option<bool> = spec.param_opt("mixed_columns")?;
        // Sweeps are tested only on request (`mixed_sweeps=true`): there the detector
        // reaches precision 0.84–0.91 and recall 0.36–0.56 of the floating returns
        // (held-out, models/gpcd-scan.md), short of the 0.9 asked, and it costs about
        // 20 ms of CPU per HDL-64E frame, which the daemon's 100 ms budget cannot spare.
        let sweeps = spec.param("mixed_sweeps", false)?;
        let mixed = MixedConfig {
            sigmas: if sweeps {
                given.unwrap_or(mixed::SWEEP_MIXED_SIGMAS)
            } else {
                0.0
            },
            columns: columns.unwrap_or(false),
            column_floor: spec.param("mixed_column_floor", mixed::SWEEP_COLUMN_FLOOR)?,
        };
        let image = ClassSettings {
            mixed: MixedConfig {
                sigmas: given.unwrap_or(mixed::MIXED_SIGMAS),
                columns: columns.unwrap_or(true),
                column_floor: 0.0,
            },
            ..image
        };
        Ok(ScanDenoiser {
            uninet_classes,
            uninet,
            net: Arc::new(net),
            mixed,
            bias_rounds,
            image,
            bias_bound,
            steps,
            sigma,
            bound,
            max_move,
            origin,
            neighbourhood,
            precision,
            source,
            scratch: Arc::default(),
        })
    }

    /// The sweep (and k-NN cloud) class's settings.
    pub fn sweep_settings(&self) -> ClassSettings {
        ClassSettings {
            neighbourhood: self.neighbourhood,
            steps: self.steps,
            bias_rounds: self.bias_rounds,
            mixed: self.mixed,
        }
    }

    /// Neighbourhoods of a frame and its class: the given grid, else estimated rings, else
    /// k-NN.
    pub fn neighbourhoods(
        &self,
        points: &[Point3],
        grid: Option<&[GridPos]>,
    ) -> (Neighbourhoods, FrameClass) {
        let (sweep, image) = (&self.neighbourhood, &self.image.neighbourhood);
        if let Some(g) = grid.filter(|g| g.len() == points.len() && g.iter().any(|p| p.is_some())) {
            let full = features::sweeps_full_circle(points, g, self.origin);
            return grid_neighbourhoods(g, full, sweep, image);
        }
        match GridLayout::estimate(points, self.origin) {
            Some(layout) => grid_neighbourhoods(&layout.pos, layout.wrap_cols, sweep, image),
            None => (Neighbourhoods::from_knn(points, sweep), FrameClass::Cloud),
        }
    }

    /// Denoises one whole frame in place (finite points, sensor frame); returns what ran.
    pub fn denoise_frame(
        &self,
        points: &mut [Point3],
        grid: Option<&[GridPos]>,
        control: &StepControl,
    ) -> Result<ScanReport> {
        let n = points.len();
        let mut report = ScanReport {
            planned: control.planned(self.steps as u32),
            ..ScanReport::default()
        };
        if n == 0 {
            return Ok(report);
        }
        let (nb, class) = {
            let _s = tracing::debug_span!("scan_neighbourhoods", n).entered();
            self.neighbourhoods(points, grid)
        };
        let set = match class {
            FrameClass::Image => self.image,
            FrameClass::Sweep | FrameClass::Cloud => self.sweep_settings(),
        };
        let cfg = &set.neighbourhood;
        report.grid = nb.grid;
        report.class = class;
        let mut beams = Beams::new(points, self.origin);
        let noise = match self.sigma {
            Some(s) => NoiseProfile::constant(s),
            None => {
                let _s = tracing::debug_span!("scan_noise").entered();
                NoiseProfile::estimate(&beams, &nb, cfg)
            }
        };
        tracing::debug!(knots = ?noise.knots, grid = nb.grid, "scan noise profile");
        let r_in = beams.ranges.clone();
        if set.bias_rounds > 0 {
            let _s = tracing::debug_span!("scan_bias").entered();
            let shift = row_bias::calibrate_row_bias(
                &mut beams,
                &nb,
                &noise,
                cfg,
                set.bias_rounds,
                self.bias_bound,
            );
            tracing::debug!(?shift, "per-row bias");
        }
        // Mixed pixels at the calibrated ranges: flagged, left where they are, and nobody's
        // neighbour in the steps.
        let flagged = {
            let _s = tracing::debug_span!("scan_mixed").entered();
            mixed::detect(&beams, &nb, &noise, cfg, &set.mixed)
        };
        report.mixed = (0..n as u32).filter(|&i| flagged[i as usize]).collect();
        let nb = if report.mixed.is_empty() {
            nb
        } else {
            nb.without(&flagged)
        };
        tracing::debug!(mixed = report.mixed.len(), "mixed pixels");
        let r0 = beams.ranges.clone();
        // σ at each point's calibrated range (a step's unit) and its displacement bound.
        let (sigma0, limit): (Vec<f32>, Vec<f32>) = r0
            .par_iter()
            .with_min_len(4096)
            .map(|&r| {
                let s = noise.at(r);
                let b = self.bound * s;
                (s, self.max_move.map_or(b, |m| b.min(m)))
            })
            .unzip();
        let planned = control.planned(set.steps as u32);
        report.planned = planned;
        let mut done = 0u32;
        let mut scratch = self.scratch.take();
        while done < planned && control.may_start(done) {
            let _s = tracing::debug_span!("scan_step", step = done).entered();
            {
                let _s = tracing::debug_span!("scan_features").entered();
                let path = pass::FeaturePath::detect();
                pass::features_into(path, &beams, &nb, &noise, cfg, &mut scratch);
            }
            let y = {
                let _s = tracing::debug_span!("scan_mlp").entered();
                let (y, path) = self
                    .net
                    .forward(done as usize, &scratch.out, self.precision);
                tracing::debug!(path, "scan step network");
                y
            };
            beams
                .ranges
                .par_iter_mut()
                .enumerate()
                .with_min_len(PER_POINT_CHUNK)
                .for_each(|(i, r)| {
                    // Zero-range returns (drivers' "no return") stay where they are.
                    if r_in[i] <= 0.0 || !y[i].is_finite() || flagged[i] {
                        return;
                    }
                    let step = y[i].clamp(-self.bound, self.bound) * sigma0[i];
                    *r = (*r + step).clamp(r0[i] - limit[i], r0[i] + limit[i]);
                });
            done += 1;
        }
        self.scratch.put(scratch);
        points
            .par_iter_mut()
            .enumerate()
            .with_min_len(PER_POINT_CHUNK)
            .for_each(|(i, p)| {
                if r_in[i] > 0.0 && !flagged[i] && beams.ranges[i] != r_in[i] {
                    *p = beams.point(i, beams.ranges[i]);
                }
            });
        if let Some(u) = self
            .uninet
            .as_ref()
            .filter(|_| self.uninet_classes.applies(class))
        {
            // Zero-range returns ("no return") and flagged mixed pixels neither move nor
            // count as neighbours.
            let movable: Vec<bool> = r_in
                .iter()
                .zip(&flagged)
                .map(|(&r, &f)| r > 0.0 && !f)
                .collect();
            report.uninet_passes = u.apply(points, Some(&movable), control)?.passes;
        }
        report.steps = done;
        report.noise = Some(noise);
        Ok(report)
    }
}

impl Denoiser for ScanDenoiser {
    fn name(&self) -> &str {
        "gpcd-scan"
    }

    /// One tile per frame: neighbourhoods come from the scan's own structure.
    fn tile_spec(&self) -> TileSpec {
        TileSpec {
            max_owned: usize::MAX / 2,
            halo: 0.0,
            halo_neighbours: 0,
            min_points: 8,
        }
    }

    fn frame_mode(&self) -> Option<FrameMode> {
        Some(FrameMode::Sensor)
    }

    fn uses_grid(&self) -> bool {
        true
    }

    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport> {
        let n = patch.n_owned;
        let grid = patch.grid.map(|g| &g[..n.min(g.len())]);
        let rep = self.denoise_frame(&mut patch.points[..n], grid, control)?;
        for &i in &rep.mixed {
            if let Some(f) = patch.flags.get_mut(i as usize) {
                *f = true;
            }
        }
        Ok(PatchReport {
            steps_done: rep.steps,
            steps_planned: rep.planned,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cells(rows: u32, cols: u32) -> Vec<GridPos> {
        (0..rows)
            .flat_map(|row| (0..cols).map(move |col| GridPos { row, col }))
            .collect()
    }

    #[test]
    fn frames_after_a_larger_one_get_the_bits_of_a_fresh_denoiser() {
        // The kept feature buffers hold a larger frame's values when the next one runs.
        let noisy = |rows, cols, seed: u64| {
            let (mut pts, pos) = features::tests::sweep(rows, cols, std::f64::consts::TAU);
            for (k, p) in pts.iter_mut().enumerate() {
                let h = ((k as u64 ^ seed).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as f32
                    / (1u64 << 24) as f32;
                p.iter_mut().for_each(|c| *c *= 1.0 + (h - 0.5) * 0.01);
            }
            (pts, pos)
        };
        let spec = MethodSpec::parse("gpcd-scan").unwrap();
        let kept = ScanDenoiser::from_spec(&spec).unwrap();
        let (mut big, big_pos) = noisy(32, 600, 1);
        kept.denoise_frame(&mut big, Some(&big_pos), &StepControl::UNLIMITED)
            .unwrap();
        for seed in [2, 3] {
            let (pts, pos) = noisy(16, 360, seed);
            let (mut a, mut b) = (pts.clone(), pts.clone());
            let fresh = ScanDenoiser::from_spec(&spec).unwrap();
            let ra = kept
                .denoise_frame(&mut a, Some(&pos), &StepControl::UNLIMITED)
                .unwrap();
            let rb = fresh
                .denoise_frame(&mut b, Some(&pos), &StepControl::UNLIMITED)
                .unwrap();
            assert_eq!(ra, rb);
            let moved = a.iter().zip(&pts).filter(|(p, q)| p != q).count();
            assert!(moved > pts.len() / 2, "only {moved} points moved");
            let bits = |v: &[Point3]| v.iter().flatten().map(|c| c.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&b), "seed {seed}");
        }
    }

    #[test]
    fn frame_classes_follow_the_grid() {
        // (rows, cols, full sweep, class): a 64-laser sweep, a 128-row LiDAR sector, a ToF
        // and a Kinect-class image, and many rows but once round the sensor.
        let cases = [
            (64, 900, true, FrameClass::Sweep),
            (128, 300, false, FrameClass::Sweep),
            (144, 176, false, FrameClass::Image),
            (480, 640, false, FrameClass::Image),
            (200, 900, true, FrameClass::Sweep),
        ];
        for (rows, cols, full, want) in cases {
            assert_eq!(
                FrameClass::of_grid(&cells(rows, cols), full),
                want,
                "{rows}×{cols}"
            );
        }
        // Empty cells do not count as rows.
        let mut pos = cells(144, 4);
        for p in &mut pos[4 * 100..] {
            *p = GridPos::NONE;
        }
        assert_eq!(FrameClass::of_grid(&pos, false), FrameClass::Sweep);
    }

    #[test]
    fn image_settings_come_from_the_metadata_else_the_sweeps() {
        let sweep = NeighbourhoodConfig::default();
        let none = std::collections::BTreeMap::new();
        let (cfg, rounds) = image_settings_of(&none, &sweep);
        assert_eq!((cfg, rounds), (sweep, IMAGE_BIAS_ROUNDS));
        let meta: std::collections::BTreeMap<String, String> = IMAGE_META_KEYS
            .iter()
            .zip(["2", "4", "9", "1"])
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        let (cfg, rounds) = image_settings_of(&meta, &sweep);
        assert_eq!(
            (cfg.half_rows, cfg.half_cols, cfg.half_cols_row, rounds),
            (2, 4, 9, 1)
        );
        assert_eq!(cfg.edge_sigmas, sweep.edge_sigmas);
    }
}
