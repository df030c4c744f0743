//! # gpcd-denoise — the one denoiser interface and the engine that drives any denoiser
//!
//! Holds the [`Denoiser`] trait with its [`Patch`] / [`StepControl`] / [`TileSpec`], the
//! tiling [`Engine`], the frame path ([`pipeline`]: [`FrameSource`] → [`FramePath`] →
//! [`FrameSink`], the one checks → range image → engine sequence every frame-by-frame entry
//! point runs), [`MethodSpec`] (a method asked for by name), and the classical methods
//! ([`laplacian`], [`classical`]). Learned methods implement the same trait one layer up, in
//! `gpcd-model`, whose registry maps method names to denoisers.
//!
//! A [`Denoiser`] only ever sees one *patch*: a tile's owned points followed by halo
//! context, already mapped into the model frame. The [`engine`] decides tiles, frames,
//! parallelism and deadlines, so every entry point (CLI files, LAS batches, the zenoh daemon)
//! runs the same pipeline and every method (learned or classical) plugs in the same way.

pub mod classical;
pub mod engine;
pub mod laplacian;
pub mod pipeline;
pub mod spec;

pub use engine::{
    Engine, EngineConfig, EngineOutput, FlaggedPoints, FrameMode, PerPoint, RunReport,
};
pub use gpcd_core::geometry::range_image;
pub use pipeline::{Denoised, FrameError, FramePath, FrameSink, FrameSource, SourceFrame};
pub use spec::MethodSpec;

use gpcd_core::error::Result;
use gpcd_core::geometry::{GridPos, Point3};
use std::time::Instant;

/// One tile handed to a denoiser.
pub struct Patch<'a> {
    /// Positions in the model frame: the owned points first (`..n_owned`), then halo
    /// context. The denoiser moves them in place; only the owned ones are kept.
    pub points: &'a mut [Point3],
    /// How many of `points` (from the front) belong to this tile.
    pub n_owned: usize,
    /// Cloud units per model unit (e.g. metres per unit-sphere radius), for methods whose
    /// parameters are given in the cloud's own units.
    pub units_per_model_unit: f64,
    /// Per-point outlier flags (same length as `points`); methods that classify set them.
    pub flags: &'a mut [bool],
    /// Each point's cell in the frame's range image (same length as `points`), when the
    /// caller knows the frame's grid (organised clouds, ring fields); `None` otherwise.
    pub grid: Option<&'a [GridPos]>,
    /// Each point's beam origin (where the sensor was when it measured the point), in the
    /// same frame and units as `points` (same length), when the caller knows it (a survey's
    /// trajectory, a sensor-frame sweep); NaN entries = unknown. Handed over only to methods
    /// that ask for it ([`Denoiser::uses_origins`]); `None` otherwise.
    pub origins: Option<&'a [Point3]>,
    /// Each point's calibration group (same length as `points`), when the caller knows it:
    /// the laser of a multi-beam scanner, per point source (a survey's sweep or pass), whose
    /// range offset is one unknown shared by the group. [`LASER_UNKNOWN`] = not known (halo
    /// points from another file). Handed over with the origins, to methods that use them.
    pub lasers: Option<&'a [u32]>,
}

impl<'a> Patch<'a> {
    /// A patch of bare positions: `n_owned` of `points` owned, the cloud's units as the
    /// model's (`units_per_model_unit` 1), no range-image grid, beam origins or lasers.
    /// `flags` must have one entry per point.
    pub fn new(points: &'a mut [Point3], n_owned: usize, flags: &'a mut [bool]) -> Patch<'a> {
        Patch {
            points,
            n_owned,
            units_per_model_unit: 1.0,
            flags,
            grid: None,
            origins: None,
            lasers: None,
        }
    }
}

/// A [`Patch::lasers`] entry for a point whose calibration group is not known.
pub const LASER_UNKNOWN: u32 = u32::MAX;

/// When to stop iterating: a wall-clock deadline and/or a step cap (anytime schedules).
#[derive(Clone, Copy, Debug, Default)]
pub struct StepControl {
    /// Stop starting new steps at this instant.
    pub deadline: Option<Instant>,
    /// Never run more than this many steps (degraded mode).
    pub max_steps: Option<u32>,
}

impl StepControl {
    /// No deadline, no cap.
    pub const UNLIMITED: StepControl = StepControl {
        deadline: None,
        max_steps: None,
    };

    /// Whether step number `done` (0-based count of finished steps) may start now.
    #[inline]
    pub fn may_start(&self, done: u32) -> bool {
        if self.max_steps.is_some_and(|m| done >= m) {
            return false;
        }
        self.deadline.is_none_or(|d| Instant::now() < d)
    }

    /// Steps a method will run out of `planned`, before the deadline is considered.
    pub fn planned(&self, planned: u32) -> u32 {
        self.max_steps.map_or(planned, |m| m.min(planned))
    }
}

/// What a denoiser did to one patch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PatchReport {
    /// Iterations completed (1 for single-pass methods).
    pub steps_done: u32,
    /// Iterations the method would have run without a deadline or cap.
    pub steps_planned: u32,
}

impl PatchReport {
    /// True when the patch stopped before its full schedule.
    pub fn was_cut(&self) -> bool {
        self.steps_done < self.steps_planned
    }
}

/// Preferred tiling of a method; the engine may override it from configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TileSpec {
    /// Most owned points per tile.
    pub max_owned: usize,
    /// Halo width as a fraction of the tile's largest box extent.
    pub halo: f32,
    /// Caps the halo width at the method's reach where nonzero: the distance within which a
    /// typical owned point has this many owned neighbours (the 90th percentile over a sample
    /// of the tile's points; cloud units). The fraction alone grows with a tile's longest
    /// side, so an elongated tile (a street survey's strip) carried several times its own
    /// points as halo; a method whose receptive field is a neighbour count says it here.
    /// Nonzero also keeps tile cuts out of dense layers (a median cut through a road's noise
    /// hands both halves the whole road as halo). 0 = the fraction only, largest-extent cuts.
    pub halo_neighbours: usize,
    /// Fewest points (owned + halo) the method can work with; smaller patches pass through.
    pub min_points: usize,
}

impl Default for TileSpec {
    fn default() -> Self {
        TileSpec {
            max_owned: 4096,
            halo: 0.15,
            halo_neighbours: 0,
            min_points: 8,
        }
    }
}

/// A point-cloud denoising method (score, psr, gpcd-*, bilateral, jet, …).
pub trait Denoiser: Send + Sync {
    /// Short method name as used on the command line.
    fn name(&self) -> &str;

    /// Preferred tiling.
    fn tile_spec(&self) -> TileSpec {
        TileSpec::default()
    }

    /// The patch frame this method needs whatever the caller configured, e.g.
    /// [`FrameMode::Sensor`] for methods that use the beam geometry; `None` = the caller's.
    fn frame_mode(&self) -> Option<FrameMode> {
        None
    }

    /// Whether the method uses [`Patch::grid`] (callers then compute the frame's grid).
    fn uses_grid(&self) -> bool {
        false
    }

    /// Whether the method uses [`Patch::origins`] (callers then hand each point's beam
    /// origin over, and refuse to run it without them).
    fn uses_origins(&self) -> bool {
        false
    }

    /// Denoises one patch in place, honouring `control` between iterations.
    fn denoise_patch(&self, patch: &mut Patch<'_>, control: &StepControl) -> Result<PatchReport>;

    /// The two-pass form of a flag-only method, when it has one: the engine then runs
    /// [`ScoredFlagger`] instead of [`Denoiser::denoise_patch`] (see [`crate::engine`]).
    fn scored(&self) -> Option<&dyn ScoredFlagger> {
        None
    }
}

/// A flag-only method whose decision for a point is a statistic of per-point scores over a
/// patch (e.g. mean k-NN distance against the patch's mean and spread), where a point's score
/// depends only on the points within a known distance of it (its **reach**).
///
/// The engine ([`crate::engine`]) then computes each point's score once, in the patch that
/// owns it (halo points are candidates there, not queries), and reuses it in every other
/// patch whose box holds the point's whole reach; only the halo points near a patch's outer
/// border (whose neighbourhood the patch cuts off) are scored again in that patch. The flags
/// are those of scoring every point of every patch in its own patch, without the repeated
/// searches. Points are never moved.
pub trait ScoredFlagger: Send + Sync {
    /// Scores of the first `rows` of `points` (one patch in its frame), each against all of
    /// `points`, and each score's reach (same units as `points`): any point set that holds
    /// every point within `reach[i]` of point `i` gives it the same score (up to f32
    /// rounding). A NaN score is no score (never flagged, left out of statistics).
    fn scores(&self, points: &[Point3], rows: usize) -> (Vec<f64>, Vec<f32>);

    /// The scores of [`ScoredFlagger::scores`] (the same values) by a search that suits a
    /// few rows among many points (no index built). Default: [`ScoredFlagger::scores`].
    fn scores_exhaustive(&self, points: &[Point3], rows: usize) -> Vec<f64> {
        self.scores(points, rows).0
    }

    /// Flags of the owned points (`flags`, one per owned point) from the scores of all
    /// members of their patch (`scores`: owned first, then halo; NaN entries left out).
    fn flags_from(&self, scores: &[f64], flags: &mut [bool]);
}

/// The method that moves nothing (and reports no step run), so the engine hands every point
/// back bit for bit: the I/O-only baseline of throughput benches, and a control in tests.
#[derive(Clone, Copy, Debug, Default)]
pub struct Identity;

impl Denoiser for Identity {
    fn name(&self) -> &str {
        "io-only"
    }
    fn denoise_patch(&self, _patch: &mut Patch<'_>, _control: &StepControl) -> Result<PatchReport> {
        Ok(PatchReport::default())
    }
}
