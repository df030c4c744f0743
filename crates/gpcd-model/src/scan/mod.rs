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
//!    and never by metres.
//!
//! Points keep their order, count, beam (azimuth/elevation) and every non-xyz byte; points
//! that do not move keep their exact input bits. The shipped weights (models/gpcd-scan.*)
//! are embedded in the binary and were made by `gpcd train scan` on replay-data-gen frames.

pub mod features;
pub mod image_features;
pub mod net;

use crate::kernels::Precision;
use crate::weights::WeightFile;
use features::{Beams, NeighbourhoodConfig, Neighbourhoods, NoiseProfile};
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{GridLayout, Point3};
use gpcd_denoise::{Denoiser, FrameMode, MethodSpec, Patch, PatchReport, StepControl, TileSpec};
use net::ScanNet;
use std::path::Path;
use std::sync::Arc;

/// The CPU paths the scan model runs on this machine (for bench output): the range-image
/// feature pass and the step network.
pub fn cpu_paths() -> String {
    format!(
        "range-image features {}, step network {}",
        image_features::FeaturePath::detect().name(),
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
];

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
    /// Largest per-row bias correction, cloud units (metres).
    pub bias_bound: f32,
    /// Where the weights came from.
    pub source: String,
}

/// What one frame's run found (for tests and benches).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScanReport {
    pub steps: u32,
    /// Range-image neighbourhoods (true) or k-NN (false).
    pub grid: bool,
    pub noise: Option<NoiseProfile>,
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
        };
        let precision = match spec.param("precision", "f32".to_string())?.as_str() {
            "f32" => Precision::F32,
            "bf16" => Precision::Bf16,
            p => return Err(Error::invalid("precision", format!("{p:?}: f32 or bf16"))),
        };
        let bias_rounds = spec.param("bias_rounds", features::BIAS_ROUNDS)?.min(10);
        let bias_bound = spec.param("bias_bound", features::BIAS_BOUND_M)?;
        if !(bias_bound.is_finite() && bias_bound >= 0.0) {
            return Err(Error::invalid(
                "bias_bound",
                format!("{bias_bound}: must be ≥ 0"),
            ));
        }
        Ok(ScanDenoiser {
            net: Arc::new(net),
            bias_rounds,
            bias_bound,
            steps,
            sigma,
            bound,
            max_move,
            origin,
            neighbourhood,
            precision,
            source,
        })
    }

    /// Neighbourhoods of a frame: the given grid, else estimated rings, else k-NN.
    pub fn neighbourhoods(
        &self,
        points: &[Point3],
        grid: Option<&[gpcd_core::geometry::GridPos]>,
    ) -> Neighbourhoods {
        if let Some(g) = grid.filter(|g| g.len() == points.len() && g.iter().any(|p| p.is_some())) {
            let wrap =
                self.neighbourhood.wrap && features::sweeps_full_circle(points, g, self.origin);
            return Neighbourhoods::from_grid(g, wrap, &self.neighbourhood);
        }
        match GridLayout::estimate(points, self.origin) {
            Some(layout) => {
                Neighbourhoods::from_grid(&layout.pos, layout.wrap_cols, &self.neighbourhood)
            }
            None => Neighbourhoods::from_knn(points, &self.neighbourhood),
        }
    }

    /// Denoises one whole frame in place (finite points, sensor frame); returns what ran.
    pub fn denoise_frame(
        &self,
        points: &mut [Point3],
        grid: Option<&[gpcd_core::geometry::GridPos]>,
        control: &StepControl,
    ) -> Result<ScanReport> {
        let n = points.len();
        let mut report = ScanReport::default();
        if n == 0 {
            return Ok(report);
        }
        let nb = {
            let _s = tracing::debug_span!("scan_neighbourhoods", n).entered();
            self.neighbourhoods(points, grid)
        };
        report.grid = nb.grid;
        let mut beams = Beams::new(points, self.origin);
        let noise = match self.sigma {
            Some(s) => NoiseProfile::constant(s),
            None => {
                let _s = tracing::debug_span!("scan_noise").entered();
                NoiseProfile::estimate(&beams, &nb, &self.neighbourhood)
            }
        };
        tracing::debug!(knots = ?noise.knots, grid = nb.grid, "scan noise profile");
        let r_in = beams.ranges.clone();
        if self.bias_rounds > 0 {
            let _s = tracing::debug_span!("scan_bias").entered();
            let shift = features::calibrate_row_bias(
                &mut beams,
                &nb,
                &noise,
                &self.neighbourhood,
                self.bias_rounds,
                self.bias_bound,
            );
            tracing::debug!(?shift, "per-row bias");
        }
        let r0 = beams.ranges.clone();
        let limit: Vec<f32> = r0
            .iter()
            .map(|&r| {
                let b = self.bound * noise.at(r);
                self.max_move.map_or(b, |m| b.min(m))
            })
            .collect();
        let planned = control.planned(self.steps as u32);
        let mut done = 0u32;
        while done < planned && control.may_start(done) {
            let _s = tracing::debug_span!("scan_step", step = done).entered();
            let f = {
                let _s = tracing::debug_span!("scan_features").entered();
                features::features(&beams, &nb, &noise, &self.neighbourhood)
            };
            let y = {
                let _s = tracing::debug_span!("scan_mlp").entered();
                let (y, path) = self.net.forward(done as usize, &f, self.precision);
                tracing::debug!(path, "scan step network");
                y
            };
            for i in 0..n {
                let r = beams.ranges[i];
                // Zero-range returns (drivers' "no return") stay where they are.
                if r_in[i] <= 0.0 || !y[i].is_finite() {
                    continue;
                }
                let step = y[i].clamp(-self.bound, self.bound) * noise.at(r0[i]);
                beams.ranges[i] = (r + step).clamp(r0[i] - limit[i], r0[i] + limit[i]);
            }
            done += 1;
        }
        for i in 0..n {
            if r_in[i] > 0.0 && beams.ranges[i] != r_in[i] {
                points[i] = beams.point(i, beams.ranges[i]);
            }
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
        Ok(PatchReport {
            steps_done: rep.steps,
            steps_planned: control.planned(self.steps as u32),
        })
    }
}
