//! The simulator: casts a sensor's rays against a scene for each frame of a trajectory and
//! applies the return and noise model ([`crate::noise`]).
//!
//! Reproducibility: frame k draws from `Rng::stream(seed, k)`-derived streams, one per ray
//! (and one for the per-laser bias), so output is bit-identical for a seed regardless of the
//! number of threads.

use crate::error::{Error, Result};
use crate::noise::NoiseSpec;
use crate::pose::{Pose, axpy3, dot3, normalize3, to32, to64};
use crate::scene::Scene;
use crate::sensor::{CameraSpec, RayPattern, SensorKind, SensorSpec, StructuredLightSpec};
use crate::trajectory::Trajectory;
use gpcd_core::geometry::Point3;
use gpcd_core::util::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// An ordinary return.
pub const RETURN_NORMAL: u8 = 0;
/// A mixed pixel: the range is an average over a beam footprint straddling a depth edge.
pub const RETURN_MIXED: u8 = 1;
/// A mirror ghost: the path was reflected; the point lies along the original ray.
pub const RETURN_GHOST: u8 = 2;

/// Which frame the points are written in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputFrame {
    /// The scene's world frame (points line up with the scene mesh; default).
    #[default]
    World,
    /// The sensor body frame of each frame (x forward, y left, z up).
    Sensor,
}

/// Options of a simulation run.
#[derive(Clone, Debug)]
pub struct SimOptions {
    /// Seed of every random draw of the run.
    pub seed: u64,
    /// Stamp of frame 0, nanoseconds since the Unix epoch; frame k is `k / rate` later.
    pub start_ns: i64,
    /// Coordinate frame of the output points.
    pub output_frame: OutputFrame,
    /// Sensor path.
    pub trajectory: Trajectory,
}

/// 2023-11-14T22:13:20Z: a fixed default so that output does not depend on the clock.
pub const DEFAULT_START_NS: i64 = 1_700_000_000_000_000_000;

/// One simulated frame: per-point columns of equal length (organised row-major for cameras,
/// with NaN positions where there is no return).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Scan {
    /// Sequence number (1-based).
    pub seq: u64,
    /// Frame stamp, ns since the Unix epoch.
    pub stamp_ns: i64,
    /// `header.frame_id`.
    pub frame_id: String,
    /// Sensor pose in the world frame for this frame.
    pub pose: Pose,
    /// Rows × columns (1 × n for sparse LiDAR output).
    pub height: u32,
    pub width: u32,
    /// Measured (noisy) positions, metres.
    pub noisy: Vec<Point3>,
    /// Ground-truth positions (on the scene surface, except mirror ghosts), metres.
    pub clean: Vec<Point3>,
    /// Intensity proxy, 0–1.
    pub intensity: Vec<f32>,
    /// Ring (LiDAR: elevation rank, 0 = lowest; cameras: image row).
    pub ring: Vec<u16>,
    /// Azimuth of the ray in the sensor frame, radians in [−π, π).
    pub azimuth: Vec<f32>,
    /// Time offset from the frame stamp, seconds.
    pub t: Vec<f32>,
    /// Measured (noisy) range along the ray, metres.
    pub range: Vec<f32>,
    /// Object id of the surface hit (0 = none).
    pub object_id: Vec<u32>,
    /// [`RETURN_NORMAL`], [`RETURN_MIXED`] or [`RETURN_GHOST`].
    pub return_type: Vec<u8>,
    /// Material index of the surface hit (in memory only; `u16::MAX` when unknown).
    pub material: Vec<u16>,
}

impl Scan {
    /// Number of point records (returns for sparse scans, pixels for organised ones).
    pub fn len(&self) -> usize {
        self.noisy.len()
    }
    /// True when there are no records.
    pub fn is_empty(&self) -> bool {
        self.noisy.is_empty()
    }
    /// Number of records with a return (finite position).
    pub fn returns(&self) -> usize {
        self.noisy.iter().filter(|p| p[0].is_finite()).count()
    }

    /// The range-image grid of the measured points (organised cameras by pixel, LiDAR by
    /// ring and azimuth about the origin: meaningful for sensor-frame scans).
    pub fn grid(&self) -> Option<gpcd_core::geometry::GridLayout> {
        let rings: Vec<u32> = self.ring.iter().map(|&r| r as u32).collect();
        gpcd_core::geometry::GridLayout::for_frame(
            &self.noisy,
            self.height,
            self.width,
            Some(&rings),
            [0.0; 3],
        )
    }
}

/// One return of one ray.
#[derive(Clone, Copy, Debug)]
struct Ret {
    /// True path length, metres (the clean point is at this distance along the ray).
    clean_d: f64,
    /// Measured range, metres.
    measured: f64,
    intensity: f32,
    object: u32,
    material: u16,
    kind: u8,
}

/// A sensor bound to a scene, ready to produce frames.
pub struct Simulator<'a> {
    scene: &'a Scene,
    spec: SensorSpec,
    rays: RayPattern,
    opts: SimOptions,
}

impl<'a> Simulator<'a> {
    /// Validates the sensor and trajectory and precomputes the ray pattern.
    pub fn new(scene: &'a Scene, spec: SensorSpec, opts: SimOptions) -> Result<Self> {
        opts.trajectory.validate()?;
        let rays = spec.rays()?;
        Ok(Simulator {
            scene,
            spec,
            rays,
            opts,
        })
    }

    /// The sensor preset.
    pub fn sensor(&self) -> &SensorSpec {
        &self.spec
    }

    /// The ray pattern (body frame).
    pub fn rays(&self) -> &RayPattern {
        &self.rays
    }

    /// Sensor pose of frame `k`.
    pub fn pose(&self, k: usize) -> Pose {
        self.opts.trajectory.pose(k, self.spec.rate_hz)
    }

    /// Stamp of frame `k`, ns since the Unix epoch.
    pub fn stamp_ns(&self, k: usize) -> i64 {
        self.opts
            .start_ns
            .saturating_add((k as f64 * 1e9 / self.spec.rate_hz).round() as i64)
    }

    fn frame_seed(&self, k: usize) -> u64 {
        Rng::stream(self.opts.seed, 0x4652_414D_4500_0000 ^ k as u64).next_u64()
    }

    /// Simulates frame `k` (0-based; its sequence number is k + 1).
    pub fn scan(&self, k: usize) -> Result<Scan> {
        let _span = tracing::debug_span!("scan", frame = k, sensor = %self.spec.name).entered();
        let pose = self.pose(k);
        let fseed = self.frame_seed(k);
        let bias = self
            .spec
            .noise
            .draw_bias(self.rays.n_lasers, &mut Rng::stream(fseed, u64::MAX));
        let returns: Vec<Option<Ret>> = match self.spec.kind {
            SensorKind::Lidar => {
                let l = self
                    .spec
                    .lidar
                    .as_ref()
                    .ok_or_else(|| Error::config("sensor", "no [lidar] section"))?;
                self.cast_all(&pose, fseed, &bias, l.min_range, l.max_range, None)
            }
            SensorKind::Tof => {
                let c = self.camera()?;
                let wrap = c.backfolding.then_some(c.max_range / 2.0);
                self.cast_all(&pose, fseed, &bias, c.min_range, c.max_range, wrap)
            }
            SensorKind::StructuredLight => {
                let c = self.camera()?;
                let s = self
                    .spec
                    .structured_light
                    .as_ref()
                    .ok_or_else(|| Error::config("sensor", "no [structured_light] section"))?;
                self.structured_light(&pose, fseed, c, s)
            }
        };
        Ok(self.assemble(k, pose, &returns))
    }

    fn camera(&self) -> Result<&CameraSpec> {
        self.spec
            .camera
            .as_ref()
            .ok_or_else(|| Error::config("sensor", "no [camera] section"))
    }

    fn cast_all(
        &self,
        pose: &Pose,
        fseed: u64,
        bias: &[f64],
        min_r: f64,
        max_r: f64,
        wrap: Option<f64>,
    ) -> Vec<Option<Ret>> {
        let origin = pose.translation;
        (0..self.rays.len())
            .into_par_iter()
            .with_min_len(256)
            .map(|i| {
                let mut rng = Rng::stream(fseed, i as u64);
                let dir = pose.rotate(self.rays.dirs[i]);
                let b = bias[self.rays.laser[i] as usize];
                let mut r = cast_radial(
                    self.scene,
                    &self.spec.noise,
                    origin,
                    dir,
                    min_r,
                    max_r,
                    b,
                    &mut rng,
                )?;
                if let Some(a) = wrap
                    && r.measured >= a
                {
                    r.measured = r.measured.rem_euclid(a);
                }
                Some(r)
            })
            .collect()
    }

    fn structured_light(
        &self,
        pose: &Pose,
        fseed: u64,
        c: &CameraSpec,
        s: &StructuredLightSpec,
    ) -> Vec<Option<Ret>> {
        let (fx, _) = SensorSpec::focal_px(c);
        let fb = fx * s.baseline;
        let origin = pose.translation;
        let projector = pose.apply([0.0, -s.baseline, 0.0]);
        let noise = &self.spec.noise;
        // Pass 1: per pixel, a lit and seen hit and its quantised noisy disparity.
        let first: Vec<Option<(Ret, f64)>> = (0..self.rays.len())
            .into_par_iter()
            .with_min_len(256)
            .map(|i| {
                let body = self.rays.dirs[i];
                let dir = pose.rotate(body);
                let t_max = c.max_range / body[0];
                let h = self
                    .scene
                    .bvh
                    .intersect(to32(origin), to32(dir), t_max as f32)?;
                let t = h.t as f64;
                let depth = t * body[0];
                if depth < c.min_range || depth > c.max_range {
                    return None;
                }
                let p = axpy3(origin, t, dir);
                let v = [
                    p[0] - projector[0],
                    p[1] - projector[1],
                    p[2] - projector[2],
                ];
                let l = dot3(v, v).sqrt();
                let tol = (1e-4 * l).max(1e-3);
                if let Some(ph) =
                    self.scene
                        .bvh
                        .intersect(to32(projector), to32(normalize3(v)), (l - tol) as f32)
                    && (ph.t as f64) < l - tol
                {
                    return None; // in the projector's shadow
                }
                let mut rng = Rng::stream(fseed, i as u64);
                let (refl, cos) = surface(self.scene, h.face, dir);
                if let Some(rule) = &noise.reflectivity
                    && (refl as f64) < rule.min_reflectivity(depth)
                {
                    return None;
                }
                if noise.dropout > 0.0 && rng.uniform() < noise.dropout {
                    return None;
                }
                let disp = fb / depth + s.disparity_sigma_px * rng.normal();
                let q = (disp / s.disparity_step_px).round() * s.disparity_step_px;
                if q <= 0.0 {
                    return None;
                }
                let f = h.face as usize;
                let ret = Ret {
                    clean_d: t,
                    measured: fb / q / body[0],
                    intensity: intensity(noise, refl, cos),
                    object: self.scene.face_object[f],
                    material: self.scene.face_material[f],
                    kind: RETURN_NORMAL,
                };
                Some((ret, q))
            })
            .collect();
        // Pass 2: the window test.
        let (w, h) = (c.width as i64, c.height as i64);
        let half = (s.window / 2) as i64;
        let need = s.window_min_fraction * (s.window * s.window) as f64;
        (0..first.len())
            .into_par_iter()
            .with_min_len(256)
            .map(|i| {
                let (ret, q) = first[i]?;
                let (u, v) = (i as i64 % w, i as i64 / w);
                let mut agree = 0usize;
                for dv in -half..=half {
                    for du in -half..=half {
                        let (uu, vv) = (u + du, v + dv);
                        if uu < 0 || vv < 0 || uu >= w || vv >= h {
                            continue;
                        }
                        if let Some((_, qj)) = first[(vv * w + uu) as usize]
                            && (qj - q).abs() <= s.inlier_px
                        {
                            agree += 1;
                        }
                    }
                }
                (agree as f64 >= need).then_some(ret)
            })
            .collect()
    }

    fn assemble(&self, k: usize, pose: Pose, returns: &[Option<Ret>]) -> Scan {
        let organized = self.rays.organized;
        let mut scan = Scan {
            seq: k as u64 + 1,
            stamp_ns: self.stamp_ns(k),
            frame_id: self.spec.frame_id.clone(),
            pose,
            ..Scan::default()
        };
        let world = self.opts.output_frame == OutputFrame::World;
        let place = |body_dir: [f64; 3], d: f64| -> Point3 {
            let b = [body_dir[0] * d, body_dir[1] * d, body_dir[2] * d];
            to32(if world { pose.apply(b) } else { b })
        };
        for (i, r) in returns.iter().enumerate() {
            let body = self.rays.dirs[i];
            match r {
                Some(r) => {
                    scan.noisy.push(place(body, r.measured));
                    scan.clean.push(place(body, r.clean_d));
                    scan.intensity.push(r.intensity);
                    scan.range.push(r.measured as f32);
                    scan.object_id.push(r.object);
                    scan.return_type.push(r.kind);
                    scan.material.push(r.material);
                }
                None if organized.is_some() => {
                    scan.noisy.push([f32::NAN; 3]);
                    scan.clean.push([f32::NAN; 3]);
                    scan.intensity.push(0.0);
                    scan.range.push(f32::NAN);
                    scan.object_id.push(0);
                    scan.return_type.push(RETURN_NORMAL);
                    scan.material.push(u16::MAX);
                }
                None => continue,
            }
            scan.ring.push(self.rays.ring[i]);
            scan.azimuth.push(self.rays.azimuth[i]);
            scan.t.push(self.rays.t[i]);
        }
        let (h, w) = organized.unwrap_or((1, scan.noisy.len() as u32));
        scan.height = h;
        scan.width = w;
        scan
    }
}

/// Reflectivity of face `f` and |cos| of the incidence angle of `dir` on it.
fn surface(scene: &Scene, f: u32, dir: [f64; 3]) -> (f32, f64) {
    let m = scene.materials.get(scene.face_material[f as usize]);
    let n = to64(scene.mesh.face_normal(f as usize));
    (m.reflectivity, dot3(n, dir).abs())
}

fn intensity(noise: &NoiseSpec, refl: f32, cos: f64) -> f32 {
    if noise.incidence_intensity {
        (refl as f64 * cos) as f32
    } else {
        refl
    }
}

/// Casts one ray of a radial-noise sensor (LiDAR, ToF): mirrors, drop rule, dropout, mixed
/// pixels, bias and Gaussian noise along the ray.
#[allow(clippy::too_many_arguments)]
fn cast_radial(
    scene: &Scene,
    noise: &NoiseSpec,
    origin: [f64; 3],
    dir: [f64; 3],
    min_r: f64,
    max_r: f64,
    bias: f64,
    rng: &mut Rng,
) -> Option<Ret> {
    let h = scene.bvh.intersect(to32(origin), to32(dir), max_r as f32)?;
    let d = h.t as f64;
    if d < min_r {
        return None;
    }
    let mut face = h.face;
    let mut total = d;
    let mut kind = RETURN_NORMAL;
    let mut last_dir = dir;
    if noise.mirror_ghosts {
        let mut p = axpy3(origin, d, dir);
        let mut bounces = 0;
        while scene
            .materials
            .get(scene.face_material[face as usize])
            .mirror
        {
            if bounces >= noise.max_bounces {
                return None;
            }
            let n = to64(scene.mesh.face_normal(face as usize));
            let k = 2.0 * dot3(last_dir, n);
            last_dir = normalize3([
                last_dir[0] - k * n[0],
                last_dir[1] - k * n[1],
                last_dir[2] - k * n[2],
            ]);
            let start = axpy3(p, 1e-4, last_dir);
            let h2 = scene
                .bvh
                .intersect(to32(start), to32(last_dir), (max_r - total) as f32)?;
            total += h2.t as f64 + 1e-4;
            p = axpy3(start, h2.t as f64, last_dir);
            face = h2.face;
            bounces += 1;
            kind = RETURN_GHOST;
        }
    }
    let (refl, cos) = surface(scene, face, last_dir);
    if let Some(rule) = &noise.reflectivity
        && (refl as f64) < rule.min_reflectivity(total)
    {
        return None;
    }
    if noise.dropout > 0.0 && rng.uniform() < noise.dropout {
        return None;
    }
    let mut base = total;
    if let Some(mp) = &noise.mixed_pixels
        && kind == RETURN_NORMAL
    {
        let (mixed, mean) = footprint_range(scene, origin, dir, d, max_r, mp);
        if mixed {
            base = mean;
            kind = RETURN_MIXED;
        }
    }
    let (mu, sigma) = noise.mu_sigma(total);
    let measured = (base + bias + mu + sigma * rng.normal()).max(0.0);
    let f = face as usize;
    Some(Ret {
        clean_d: total,
        measured,
        intensity: intensity(noise, refl, cos),
        object: scene.face_object[f],
        material: scene.face_material[f],
        kind,
    })
}

/// Samples the beam footprint with four rays at the divergence half-angle. Returns whether the
/// footprint straddles a depth edge and the mean range over the samples that hit.
fn footprint_range(
    scene: &Scene,
    origin: [f64; 3],
    dir: [f64; 3],
    d: f64,
    max_r: f64,
    mp: &crate::noise::MixedPixels,
) -> (bool, f64) {
    // Two unit vectors perpendicular to dir.
    let helper = if dir[2].abs() < 0.9 {
        [0.0, 0.0, 1.0]
    } else {
        [1.0, 0.0, 0.0]
    };
    let u = normalize3([
        dir[1] * helper[2] - dir[2] * helper[1],
        dir[2] * helper[0] - dir[0] * helper[2],
        dir[0] * helper[1] - dir[1] * helper[0],
    ]);
    let v = [
        dir[1] * u[2] - dir[2] * u[1],
        dir[2] * u[0] - dir[0] * u[2],
        dir[0] * u[1] - dir[1] * u[0],
    ];
    let tan = (mp.divergence_mrad * 1e-3 / 2.0).tan();
    let mut sum = d;
    let mut n = 1.0;
    let mut edge = false;
    for (a, b) in [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
        let sd = normalize3([
            dir[0] + tan * (a * u[0] + b * v[0]),
            dir[1] + tan * (a * u[1] + b * v[1]),
            dir[2] + tan * (a * u[2] + b * v[2]),
        ]);
        match scene.bvh.intersect(to32(origin), to32(sd), max_r as f32) {
            Some(h) => {
                let r = h.t as f64;
                if (r - d).abs() > mp.edge_threshold {
                    edge = true;
                }
                sum += r;
                n += 1.0;
            }
            None => edge = true,
        }
    }
    (edge, sum / n)
}

/// Simulates `frames` frames of `sensor` over `scene` (both built-in names or TOML paths)
/// with the scene's default trajectory, in the world frame, from `seed`. Returns the scans.
pub fn simulate_scans(
    scene: &str,
    sensor: &str,
    frames: usize,
    seed: u64,
) -> Result<(Scene, Vec<Scan>)> {
    simulate_scans_in(scene, sensor, frames, seed, OutputFrame::World)
}

/// Frame `frame` of `sensor` with its range noise set to `sigma_m` (see
/// [`SensorSpec::with_range_sigma`]) over `scene` built from `seed`, along the scene's default
/// trajectory, in the sensor frame: the scene (for surface distances) and the scan.
pub fn simulate_sensor_frame(
    scene: &str,
    sensor: &str,
    sigma_m: f64,
    seed: u64,
    frame: usize,
) -> Result<(Scene, Scan)> {
    let spec = crate::scene::SceneSpec::load(scene)?;
    let built = spec.build(seed)?;
    let sensor = SensorSpec::load(sensor)?.with_range_sigma(sigma_m);
    let opts = SimOptions {
        seed,
        start_ns: DEFAULT_START_NS,
        output_frame: OutputFrame::Sensor,
        trajectory: spec.default_trajectory(),
    };
    let scan = Simulator::new(&built, sensor, opts)?.scan(frame)?;
    Ok((built, scan))
}

/// [`simulate_scans`] with the points in `output_frame`.
pub fn simulate_scans_in(
    scene: &str,
    sensor: &str,
    frames: usize,
    seed: u64,
    output_frame: OutputFrame,
) -> Result<(Scene, Vec<Scan>)> {
    let spec = crate::scene::SceneSpec::load(scene)?;
    let built = spec.build(seed)?;
    let sensor = SensorSpec::load(sensor)?;
    let opts = SimOptions {
        seed,
        start_ns: DEFAULT_START_NS,
        output_frame,
        trajectory: spec.default_trajectory(),
    };
    let scans = {
        let sim = Simulator::new(&built, sensor, opts)?;
        (0..frames)
            .map(|k| sim.scan(k))
            .collect::<Result<Vec<_>>>()?
    };
    Ok((built, scans))
}
