//! Frame sources → the one frame path → frame sinks.
//!
//! Every entry point that denoises frames one after another hands each frame to
//! [`FramePath::denoise`]: the input checks (no points, more than the caller allows, nothing
//! finite), the masks (NaN/inf entries and the source's no-returns: never handed to the method,
//! so never anyone's neighbour, and passed through with their input bits), the frame's range
//! image when the method uses one, and the [`Engine`] under the frame's
//! [`StepControl`](crate::StepControl). A frame that declared itself dense but carries NaN/inf
//! (Gazebo, older Ouster drivers) is processed as not dense and reported
//! ([`Denoised::dense_flag_lie`]). Entry points differ only in where frames come from and where
//! the results go:
//!
//! | entry point | source | sink |
//! |---|---|---|
//! | `gpcd daemon` | zenoh subscriber → latest-wins queue → `FrameCodec::decode` | `FrameCodec::encode` → zenoh publisher |
//! | `gpcd clean` | `gpcd_las::pipeline::TileSource` (spilled tiles with halos) | `gpcd_las::pipeline::ResultSink` (re-quantised displacements) |
//!
//! Synchronous drivers run a [`FrameSource`] into a [`FrameSink`] with [`FramePath::drive`].
//! The daemon's source is an async queue and each frame has its own deadline and, under
//! degradation, its own method, so it builds a `FramePath` per frame and calls `denoise` on the
//! compute pool itself.
//!
//! [`Engine`]: crate::Engine

use crate::{Denoiser, Engine, EngineConfig, EngineOutput, FrameMode};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{GridPos, Point3};
use std::borrow::Cow;
use std::time::{Duration, Instant};

/// A frame as a source hands it over: positions and what the source knows about them.
pub trait SourceFrame {
    /// Positions in the frame's own units (metres for sensor frames and surveys), one per
    /// point; non-finite entries (no return) pass through unchanged.
    fn positions(&self) -> &[Point3];

    /// Each point's range-image cell, when the frame has sensor structure (organised rows,
    /// ring fields), for `positions`: this frame's [`positions`](SourceFrame::positions) with
    /// its [`no_returns`](SourceFrame::no_returns) set to NaN, so masked points get no cell.
    /// Asked only for methods that use a grid ([`Denoiser::uses_grid`]).
    fn scan_grid(&self, _positions: &[Point3]) -> Result<Option<Vec<GridPos>>> {
        Ok(None)
    }

    /// Each point's beam origin, for `positions` (same frame, units and length; NaN =
    /// unknown), when the source knows where the sensor was (a survey's trajectory). Asked
    /// only for methods that use origins ([`Denoiser::uses_origins`]).
    fn origins(&self) -> Option<&[Point3]> {
        None
    }

    /// Each point's calibration group ([`crate::Patch::lasers`]; same length as
    /// `positions`), when the source knows which laser measured it. Asked with the origins.
    fn lasers(&self) -> Option<&[u32]> {
        None
    }

    /// Points that are no-returns although their positions are finite (a LiDAR driver's
    /// zero-range entries), as the source found them in its own coordinates: indices into
    /// [`positions`](SourceFrame::positions). The path masks them like NaN entries.
    fn no_returns(&self) -> &[u32] {
        &[]
    }

    /// The patch frame for this frame, when it differs from the path's
    /// ([`EngineConfig::frame`]); e.g. a survey tile's own noise scale.
    fn frame_mode(&self) -> Option<FrameMode> {
        None
    }

    /// Whether the source promised no NaN/inf (PointCloud2 `is_dense`). A frame that breaks
    /// the promise is processed as not dense, and [`Denoised::dense_flag_lie`] says so.
    fn declared_dense(&self) -> bool {
        false
    }
}

/// Where frames come from, one at a time, in order.
pub trait FrameSource {
    /// The frame type it yields.
    type Frame: SourceFrame;
    /// The next frame, `None` when the source is exhausted.
    fn next_frame(&mut self) -> Result<Option<Self::Frame>>;
}

/// Where denoised frames go.
pub trait FrameSink<F> {
    /// Takes one frame with what the path made of it.
    fn put(&mut self, frame: F, denoised: Denoised) -> Result<()>;
}

/// Why a frame has no denoised result.
#[derive(Debug)]
pub enum FrameError {
    /// The input is not a usable frame (counted as malformed; nothing to publish).
    Malformed(Error),
    /// The frame is fine but the method failed on it (the input may go out unchanged).
    Method(Error),
}

impl FrameError {
    /// The underlying error, for callers that treat both kinds alike.
    pub fn into_error(self) -> Error {
        match self {
            FrameError::Malformed(e) | FrameError::Method(e) => e,
        }
    }
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::Malformed(e) | FrameError::Method(e) => e.fmt(f),
        }
    }
}

/// One frame's result.
#[derive(Debug)]
pub struct Denoised {
    /// The engine's output: one position (and flag) per input point, in input order.
    pub output: EngineOutput,
    /// Points whose input position was NaN/inf (passed through).
    pub nonfinite: usize,
    /// The source's no-returns that were masked (passed through).
    pub no_returns: usize,
    /// The frame declared itself dense but has NaN/inf points (processed as not dense).
    pub dense_flag_lie: bool,
    /// Time spent on checks and the range image, before the engine started.
    pub prepare: Duration,
    /// Time spent in the engine.
    pub engine: Duration,
}

/// What [`FramePath::drive`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveReport {
    /// Frames taken from the source and put into the sink.
    pub frames: u64,
    /// Points in those frames.
    pub points: u64,
}

/// The one frame path: checks → range image → engine, with the method and engine settings
/// chosen by the caller. Cheap to build per frame.
#[derive(Clone, Copy)]
pub struct FramePath<'d> {
    /// The method.
    pub denoiser: &'d dyn Denoiser,
    /// Tiling, frame and step control.
    pub engine: EngineConfig,
    /// Frames with more points are malformed (the daemon's `max_points`).
    pub max_points: u64,
}

impl<'d> FramePath<'d> {
    /// A path for `denoiser` with `engine`, accepting any number of points.
    pub fn new(denoiser: &'d dyn Denoiser, engine: EngineConfig) -> FramePath<'d> {
        FramePath {
            denoiser,
            engine,
            max_points: u64::MAX,
        }
    }

    /// Checks, masks and denoises one frame. Masked points (NaN/inf, no-returns) come back
    /// with their input bits and are never handed to the method.
    pub fn denoise(&self, frame: &impl SourceFrame) -> std::result::Result<Denoised, FrameError> {
        let t0 = Instant::now();
        let raw = frame.positions();
        let n = raw.len();
        let malformed = |m: String| FrameError::Malformed(Error::invalid("frame", m));
        if n == 0 {
            return Err(malformed("frame has zero points".into()));
        }
        if n as u64 > self.max_points {
            return Err(malformed(format!(
                "{n} points exceeds the stream's max_points {}",
                self.max_points
            )));
        }
        let finite = |p: &Point3| p.iter().all(|c| c.is_finite());
        let nonfinite = raw.iter().filter(|p| !finite(p)).count();
        let dense_flag_lie = frame.declared_dense() && nonfinite > 0;
        if dense_flag_lie {
            tracing::debug!(nonfinite, n, "declared dense but has NaN/inf points");
        }
        // No-returns become NaN for the method (and the grid), their input bits come back.
        let masked: Vec<usize> = frame
            .no_returns()
            .iter()
            .map(|&i| i as usize)
            .filter(|&i| i < n && finite(&raw[i]))
            .collect();
        let xyz: Cow<[Point3]> = if masked.is_empty() {
            Cow::Borrowed(raw)
        } else {
            let mut v = raw.to_vec();
            for &i in &masked {
                v[i] = [f32::NAN; 3];
            }
            Cow::Owned(v)
        };
        if nonfinite == n {
            return Err(malformed(format!("none of the {n} points is finite")));
        }
        if nonfinite + masked.len() >= n {
            return Err(malformed(format!(
                "none of the {n} points is a return ({nonfinite} NaN/inf, {} at zero range)",
                masked.len()
            )));
        }
        let origins = if self.denoiser.uses_origins() {
            match frame.origins() {
                Some(o) if o.len() == n => Some(o),
                Some(o) => {
                    return Err(malformed(format!(
                        "{} beam origins for {n} points",
                        o.len()
                    )));
                }
                None => {
                    return Err(FrameError::Method(Error::invalid(
                        "method",
                        format!(
                            "{} moves points along their beams and needs each point's beam \
                             origin (a trajectory), which this input does not carry",
                            self.denoiser.name()
                        ),
                    )));
                }
            }
        } else {
            None
        };
        let grid = if self.denoiser.uses_grid() {
            let _s = tracing::debug_span!("grid").entered();
            frame.scan_grid(&xyz).map_err(FrameError::Malformed)?
        } else {
            None
        };
        let mut cfg = self.engine;
        if let Some(mode) = frame.frame_mode() {
            cfg.frame = mode;
        }
        let t1 = Instant::now();
        let lasers = match (origins, frame.lasers()) {
            (Some(_), Some(l)) if l.len() == n => Some(l),
            (Some(_), Some(l)) => {
                return Err(malformed(format!("{} laser ids for {n} points", l.len())));
            }
            _ => None,
        };
        let per_point = crate::PerPoint {
            grid: grid.as_deref(),
            origins,
            lasers,
        };
        let mut output =
            Engine::run_with(self.denoiser, &xyz, per_point, &cfg).map_err(FrameError::Method)?;
        for &i in &masked {
            output.points[i] = raw[i];
        }
        Ok(Denoised {
            output,
            nonfinite,
            no_returns: masked.len(),
            dense_flag_lie,
            prepare: t1 - t0,
            engine: t1.elapsed(),
        })
    }

    /// Runs every frame of `source` through the path into `sink`; the first error of any
    /// stage ends the run (batch jobs fail whole rather than leave a partial result). A frame
    /// whose dense flag lies is processed and logged as a warning.
    pub fn drive<S, K>(&self, source: &mut S, sink: &mut K) -> Result<DriveReport>
    where
        S: FrameSource,
        K: FrameSink<S::Frame>,
    {
        let mut report = DriveReport::default();
        while let Some(frame) = source.next_frame()? {
            let denoised = self.denoise(&frame).map_err(FrameError::into_error)?;
            if denoised.dense_flag_lie {
                tracing::warn!(
                    frame = report.frames,
                    nonfinite = denoised.nonfinite,
                    "frame declared dense but has NaN/inf points; processed as not dense"
                );
            }
            report.frames += 1;
            report.points += frame.positions().len() as u64;
            sink.put(frame, denoised)?;
        }
        Ok(report)
    }
}

/// A frame that is just positions: for tests and simple drivers.
impl SourceFrame for Vec<Point3> {
    fn positions(&self) -> &[Point3] {
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::laplacian::Laplacian;
    use crate::{Identity, StepControl};

    struct Frames(std::vec::IntoIter<Vec<Point3>>);
    impl FrameSource for Frames {
        type Frame = Vec<Point3>;
        fn next_frame(&mut self) -> Result<Option<Vec<Point3>>> {
            Ok(self.0.next())
        }
    }
    #[derive(Default)]
    struct Collect(Vec<(Vec<Point3>, Vec<Point3>)>);
    impl FrameSink<Vec<Point3>> for Collect {
        fn put(&mut self, frame: Vec<Point3>, d: Denoised) -> Result<()> {
            self.0.push((frame, d.output.points));
            Ok(())
        }
    }

    fn plane(n: usize, seed: u64) -> Vec<Point3> {
        let mut rng = gpcd_core::util::Rng::new(seed);
        (0..n)
            .map(|i| {
                let (x, y) = ((i % 20) as f32 * 0.05, (i / 20) as f32 * 0.05);
                [x, y, 0.01 * (rng.uniform() as f32 - 0.5)]
            })
            .collect()
    }

    #[test]
    fn drive_runs_each_frame_through_the_engine_in_order() {
        let frames = vec![plane(400, 1), plane(200, 2)];
        let lap = Laplacian {
            k: 8,
            lambda: 0.5,
            iterations: 2,
        };
        let path = FramePath::new(&lap, EngineConfig::default());
        let mut sink = Collect::default();
        let r = path
            .drive(&mut Frames(frames.clone().into_iter()), &mut sink)
            .unwrap();
        assert_eq!(
            r,
            DriveReport {
                frames: 2,
                points: 600
            }
        );
        for ((got_in, got_out), want_in) in sink.0.iter().zip(&frames) {
            assert_eq!(got_in, want_in);
            let direct = Engine::run(&lap, want_in, &EngineConfig::default()).unwrap();
            assert_eq!(got_out, &direct.points, "drive must equal the engine run");
            assert_ne!(got_out, want_in, "laplacian moved nothing");
        }
    }

    struct Dense(Vec<Point3>);
    impl SourceFrame for Dense {
        fn positions(&self) -> &[Point3] {
            &self.0
        }
        fn declared_dense(&self) -> bool {
            true
        }
    }

    #[test]
    fn bad_frames_are_malformed_and_stop_a_drive() {
        let path = FramePath {
            max_points: 100,
            ..FramePath::new(&Identity, EngineConfig::default())
        };
        let is_malformed = |r: std::result::Result<Denoised, FrameError>, what: &str| match r {
            Err(FrameError::Malformed(e)) => assert!(e.to_string().contains(what), "{e}"),
            other => panic!("want malformed ({what}), got {other:?}"),
        };
        is_malformed(path.denoise(&Vec::<Point3>::new()), "zero points");
        is_malformed(path.denoise(&plane(101, 1)), "max_points 100");
        is_malformed(path.denoise(&vec![[f32::NAN; 3]; 4]), "none of the 4");
        let mut holed = plane(10, 1);
        holed[3] = [f32::INFINITY, 0.0, 0.0];
        // Not declared dense: the hole passes through, counted.
        let d = path.denoise(&holed).unwrap();
        assert_eq!((d.nonfinite, d.dense_flag_lie), (1, false));
        assert!(d.output.points[3][0].is_infinite());
        // Declared dense all the same (Gazebo, older Ouster drivers): processed as not dense,
        // the lie reported; an honest dense frame is not flagged.
        let d = path.denoise(&Dense(holed.clone())).unwrap();
        assert_eq!((d.nonfinite, d.dense_flag_lie), (1, true));
        assert!(d.output.points[3][0].is_infinite());
        assert!(!path.denoise(&Dense(plane(10, 1))).unwrap().dense_flag_lie);
        let mut sink = Collect::default();
        let r = path
            .drive(
                &mut DenseFrames(vec![Dense(holed.clone())].into_iter()),
                &mut sink,
            )
            .unwrap();
        assert_eq!(r.frames, 1, "a lying frame does not end a drive");
        // A drive stops at the first bad frame and reports it.
        let mut sink = Collect::default();
        let e = path
            .drive(
                &mut Frames(vec![plane(10, 1), plane(101, 2), plane(10, 3)].into_iter()),
                &mut sink,
            )
            .unwrap_err();
        assert!(e.to_string().contains("max_points"), "{e}");
        assert_eq!(sink.0.len(), 1);
    }

    struct DenseFrames(std::vec::IntoIter<Dense>);
    impl FrameSource for DenseFrames {
        type Frame = Dense;
        fn next_frame(&mut self) -> Result<Option<Dense>> {
            Ok(self.0.next())
        }
    }
    impl FrameSink<Dense> for Collect {
        fn put(&mut self, frame: Dense, d: Denoised) -> Result<()> {
            self.0.push((frame.0, d.output.points));
            Ok(())
        }
    }

    /// An organised frame (`width` points per row) whose driver wrote no-returns as (0, 0, 0).
    struct Organised {
        xyz: Vec<Point3>,
        width: u32,
        zeros: Vec<u32>,
    }
    impl SourceFrame for Organised {
        fn positions(&self) -> &[Point3] {
            &self.xyz
        }
        fn scan_grid(&self, positions: &[Point3]) -> Result<Option<Vec<GridPos>>> {
            Ok(Some(
                gpcd_core::geometry::GridLayout::organised(positions, self.width).pos,
            ))
        }
        fn no_returns(&self) -> &[u32] {
            &self.zeros
        }
    }

    /// Records every point and cell it is handed (owned and halo) and lifts owned points by
    /// 0.5 in z.
    #[derive(Default)]
    struct Recorder(std::sync::Mutex<Vec<(Point3, GridPos)>>);
    impl Denoiser for Recorder {
        fn name(&self) -> &str {
            "recorder"
        }
        fn tile_spec(&self) -> crate::TileSpec {
            crate::TileSpec {
                max_owned: 40,
                halo: 0.5,
                halo_neighbours: 0,
                min_points: 1,
            }
        }
        fn uses_grid(&self) -> bool {
            true
        }
        fn denoise_patch(
            &self,
            p: &mut crate::Patch<'_>,
            _: &StepControl,
        ) -> Result<crate::PatchReport> {
            let grid = p.grid.expect("the organised grid reaches the method");
            self.0
                .lock()
                .unwrap()
                .extend(p.points.iter().copied().zip(grid.iter().copied()));
            for q in &mut p.points[..p.n_owned] {
                q[2] += 0.5;
            }
            Ok(crate::PatchReport {
                steps_done: 1,
                steps_planned: 1,
            })
        }
    }

    #[test]
    fn zero_range_returns_are_masked_like_nan_never_neighbours_and_come_back_unchanged() {
        // 8 rows × 25 columns; cells 7 and 130 are the driver's (0, 0, 0), 64 is NaN.
        let width = 25u32;
        let mut xyz: Vec<Point3> = (0..200)
            .map(|i| [1.0 + (i % 25) as f32 * 0.1, (i / 25) as f32 * 0.1, 0.2])
            .collect();
        xyz[7] = [0.0; 3];
        xyz[130] = [-0.0, 0.0, -0.0];
        xyz[64] = [f32::NAN; 3];
        let frame = Organised {
            xyz: xyz.clone(),
            width,
            zeros: vec![7, 130],
        };
        let rec = Recorder::default();
        let sensor = EngineConfig {
            frame: FrameMode::Sensor,
            ..EngineConfig::default()
        };
        let d = FramePath::new(&rec, sensor).denoise(&frame).unwrap();
        assert_eq!((d.nonfinite, d.no_returns), (1, 2));
        let seen = rec.0.lock().unwrap();
        // Neither the zeros nor the NaN were handed over, as owned points or as context, and
        // every other point came with its organised cell.
        assert!(seen.iter().all(|(p, _)| p.iter().all(|c| c.is_finite())));
        assert!(
            !seen.iter().any(|(p, _)| *p == [0.0; 3]),
            "a zero-range point was handed over"
        );
        let cells: std::collections::BTreeSet<(u32, u32)> =
            seen.iter().map(|(_, g)| (g.row, g.col)).collect();
        let want: std::collections::BTreeSet<(u32, u32)> = (0..200u32)
            .filter(|i| ![7, 64, 130].contains(i))
            .map(|i| (i / width, i % width))
            .collect();
        assert_eq!(cells, want);
        for (i, (a, b)) in xyz.iter().zip(&d.output.points).enumerate() {
            if [7, 64, 130].contains(&i) {
                assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "masked point {i}");
            } else {
                assert_eq!(b[2], a[2] + 0.5, "point {i}");
            }
        }
        // A frame of nothing but no-returns is malformed.
        let empty = Organised {
            xyz: vec![[0.0; 3], [f32::NAN; 3]],
            width: 2,
            zeros: vec![0],
        };
        match FramePath::new(&rec, sensor).denoise(&empty) {
            Err(FrameError::Malformed(e)) => assert!(e.to_string().contains("zero range"), "{e}"),
            other => panic!("want malformed, got {other:?}"),
        }
    }

    #[test]
    fn a_frame_can_choose_its_own_patch_frame() {
        struct Scaled(Vec<Point3>);
        impl SourceFrame for Scaled {
            fn positions(&self) -> &[Point3] {
                &self.0
            }
            fn frame_mode(&self) -> Option<FrameMode> {
                Some(FrameMode::Metric {
                    units_per_model_unit: 1.0,
                })
            }
        }
        let lap = Laplacian {
            k: 8,
            lambda: 0.5,
            iterations: 1,
        };
        let pts = plane(300, 4);
        let cfg = EngineConfig {
            control: StepControl::UNLIMITED,
            ..EngineConfig::default()
        };
        let metric = EngineConfig {
            frame: FrameMode::Metric {
                units_per_model_unit: 1.0,
            },
            ..cfg
        };
        let got = FramePath::new(&lap, cfg)
            .denoise(&Scaled(pts.clone()))
            .unwrap();
        let want = Engine::run(&lap, &pts, &metric).unwrap();
        assert_eq!(got.output.points, want.points);
    }
}
