//! Frame sources → the one frame path → frame sinks.
//!
//! Every entry point that denoises frames one after another hands each frame to
//! [`FramePath::denoise`]: the input checks (no points, more than the caller allows, NaN/inf in
//! a frame that declared none, nothing finite), the frame's range image when the method uses
//! one, and the [`Engine`] under the frame's [`StepControl`](crate::StepControl). Entry points differ only in
//! where frames come from and where the results go:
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
use std::time::{Duration, Instant};

/// A frame as a source hands it over: positions and what the source knows about them.
pub trait SourceFrame {
    /// Positions in the frame's own units (metres for sensor frames and surveys), one per
    /// point; non-finite entries (no return) pass through unchanged.
    fn positions(&self) -> &[Point3];

    /// Each point's range-image cell, when the frame has sensor structure (organised rows,
    /// ring fields). Asked only for methods that use a grid ([`Denoiser::uses_grid`]).
    fn scan_grid(&self) -> Result<Option<Vec<GridPos>>> {
        Ok(None)
    }

    /// The patch frame for this frame, when it differs from the path's
    /// ([`EngineConfig::frame`]); e.g. a survey tile's own noise scale.
    fn frame_mode(&self) -> Option<FrameMode> {
        None
    }

    /// Whether the source promised no NaN/inf (PointCloud2 `is_dense`): a frame that breaks
    /// the promise is malformed.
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

    /// Checks and denoises one frame.
    pub fn denoise(&self, frame: &impl SourceFrame) -> std::result::Result<Denoised, FrameError> {
        let t0 = Instant::now();
        let xyz = frame.positions();
        let n = xyz.len();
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
        let nonfinite = xyz
            .iter()
            .filter(|p| !p.iter().all(|c| c.is_finite()))
            .count();
        if frame.declared_dense() && nonfinite > 0 {
            return Err(malformed(format!(
                "declared dense but {nonfinite} of {n} points are NaN/inf"
            )));
        }
        if nonfinite == n {
            return Err(malformed(format!("none of the {n} points is finite")));
        }
        let grid = if self.denoiser.uses_grid() {
            let _s = tracing::debug_span!("grid").entered();
            frame.scan_grid().map_err(FrameError::Malformed)?
        } else {
            None
        };
        let mut cfg = self.engine;
        if let Some(mode) = frame.frame_mode() {
            cfg.frame = mode;
        }
        let t1 = Instant::now();
        let output = Engine::run_grid(self.denoiser, xyz, grid.as_deref(), &cfg)
            .map_err(FrameError::Method)?;
        Ok(Denoised {
            output,
            nonfinite,
            prepare: t1 - t0,
            engine: t1.elapsed(),
        })
    }

    /// Runs every frame of `source` through the path into `sink`; the first error of any
    /// stage ends the run (batch jobs fail whole rather than leave a partial result).
    pub fn drive<S, K>(&self, source: &mut S, sink: &mut K) -> Result<DriveReport>
    where
        S: FrameSource,
        K: FrameSink<S::Frame>,
    {
        let mut report = DriveReport::default();
        while let Some(frame) = source.next_frame()? {
            let denoised = self.denoise(&frame).map_err(FrameError::into_error)?;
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
        is_malformed(path.denoise(&Dense(holed.clone())), "declared dense");
        // Not declared dense: the hole passes through, counted.
        let d = path.denoise(&holed).unwrap();
        assert_eq!(d.nonfinite, 1);
        assert!(d.output.points[3][0].is_infinite());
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
