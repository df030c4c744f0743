//! Ring-structured synthetic LiDAR frames of a known analytic scene, for the latency bench
//! and the daemon's end-to-end tests: no mesh and no ray tracing, so a frame costs
//! milliseconds (the mesh simulator is [`crate::sim`]).
//!
//! The sensor sits at the origin, 1.8 m above a ground plane (`z = -1.8`), inside a
//! vertical cylindrical wall of radius 25 m, with a few vertical poles around it. Each ring
//! (laser) sweeps the full azimuth; rays are intersected analytically with the scene and the
//! range gets Gaussian noise. Frames are organised (`height` = rings, `width` = azimuth
//! steps) Velodyne-style records: x y z (FLOAT32) intensity (FLOAT32, offset 16) ring
//! (UINT16, 20) time (FLOAT32 s since the sweep start, 24), point_step 32 with padding.

use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::Point3;
use gpcd_core::io::frame::{Datatype, Frame, PointField};
use gpcd_core::util::Rng;

/// A LiDAR class: beams, azimuth steps per 10 Hz sweep, vertical field of view.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SensorClass {
    /// Velodyne VLP-16: 16 beams over −15°…+15°, 1800 steps (0.2°): 28 800 points.
    Vlp16,
    /// Velodyne HDL-32E: 32 beams over −30.67°…+10.67°, 2170 steps: 69 440 points.
    Hdl32e,
    /// Velodyne HDL-64E: 64 beams over −24.9°…+2°, 2048 steps: 131 072 points.
    Hdl64e,
}

impl SensorClass {
    /// Every class, smallest first.
    pub const ALL: [SensorClass; 3] =
        [SensorClass::Vlp16, SensorClass::Hdl32e, SensorClass::Hdl64e];

    /// `(beams, azimuth steps, lowest elevation °, highest elevation °)`.
    pub fn geometry(self) -> (u32, u32, f64, f64) {
        match self {
            SensorClass::Vlp16 => (16, 1800, -15.0, 15.0),
            SensorClass::Hdl32e => (32, 2170, -30.67, 10.67),
            SensorClass::Hdl64e => (64, 2048, -24.9, 2.0),
        }
    }

    /// Points per frame.
    pub fn points(self) -> usize {
        let (b, a, _, _) = self.geometry();
        (b * a) as usize
    }

    /// One line on the class (for `--help`).
    pub fn describe(self) -> &'static str {
        match self {
            SensorClass::Vlp16 => "Velodyne VLP-16: 16 beams over −15°…+15°, 28 800 points",
            SensorClass::Hdl32e => "Velodyne HDL-32E: 32 beams over −30.67°…+10.67°, 69 440 points",
            SensorClass::Hdl64e => "Velodyne HDL-64E: 64 beams over −24.9°…+2°, 131 072 points",
        }
    }

    /// Short name (`vlp16`, `hdl32e`, `hdl64e`).
    pub fn name(self) -> &'static str {
        match self {
            SensorClass::Vlp16 => "vlp16",
            SensorClass::Hdl32e => "hdl32e",
            SensorClass::Hdl64e => "hdl64e",
        }
    }
}

const SENSOR_HEIGHT: f64 = 1.8;
const WALL_RADIUS: f64 = 25.0;
/// Poles: (x, y, radius), metres.
const POLES: [(f64, f64, f64); 5] = [
    (6.0, 2.0, 0.3),
    (-4.0, 7.0, 0.5),
    (-9.0, -3.0, 0.4),
    (3.0, -12.0, 0.8),
    (15.0, 9.0, 1.0),
];

/// Smallest positive ray parameter where `o + t·d` (2-D part) meets a circle.
fn ray_circle(o: [f64; 2], d: [f64; 2], c: [f64; 2], r: f64) -> Option<f64> {
    let (px, py) = (o[0] - c[0], o[1] - c[1]);
    let a = d[0] * d[0] + d[1] * d[1];
    if a < 1e-12 {
        return None;
    }
    let b = 2.0 * (px * d[0] + py * d[1]);
    let cc = px * px + py * py - r * r;
    let disc = b * b - 4.0 * a * cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    [(-b - s) / (2.0 * a), (-b + s) / (2.0 * a)]
        .into_iter()
        .find(|&t| t > 1e-6)
}

/// Range along unit direction `d` from the sensor to the scene.
fn cast(d: [f64; 3]) -> f64 {
    let mut t = f64::INFINITY;
    if d[2] < -1e-9 {
        t = t.min(SENSOR_HEIGHT / -d[2]);
    }
    let o = [0.0, 0.0];
    if let Some(w) = ray_circle(o, [d[0], d[1]], [0.0, 0.0], WALL_RADIUS) {
        t = t.min(w);
    }
    for (x, y, r) in POLES {
        if let Some(p) = ray_circle(o, [d[0], d[1]], [x, y], r) {
            t = t.min(p);
        }
    }
    t
}

fn field(name: &str, offset: u32, datatype: Datatype) -> PointField {
    PointField {
        name: name.into(),
        offset,
        datatype,
        count: 1,
    }
}

/// One sweep of `class` with range noise σ = `noise_m` metres (seeded by `seed` and the
/// frame index `seq`, so frames differ but are reproducible). Returns the noisy frame and
/// the noise-free positions in the same order (the ground truth). The azimuth start turns a
/// little each frame, as on a real spinning sensor.
pub fn synthetic_scan(
    class: SensorClass,
    seq: u64,
    noise_m: f64,
    seed: u64,
) -> Result<(Frame, Vec<Point3>)> {
    if !(noise_m.is_finite() && noise_m >= 0.0) {
        return Err(Error::invalid("noise", format!("{noise_m} m")));
    }
    let (beams, steps, lo, hi) = class.geometry();
    let mut rng = Rng::stream(seed, seq);
    let point_step = 32u32;
    let row_step = steps * point_step;
    let mut data = vec![0u8; (row_step * beams) as usize];
    let mut gt = Vec::with_capacity((beams * steps) as usize);
    let phase = (seq % 97) as f64 * 0.013;
    for b in 0..beams {
        let el = (lo + (hi - lo) * b as f64 / (beams - 1).max(1) as f64).to_radians();
        for s in 0..steps {
            let az = phase + std::f64::consts::TAU * s as f64 / steps as f64;
            let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
            let r = cast(d);
            let rn = r + noise_m * rng.normal();
            let clean = [(d[0] * r) as f32, (d[1] * r) as f32, (d[2] * r) as f32];
            let noisy = [(d[0] * rn) as f32, (d[1] * rn) as f32, (d[2] * rn) as f32];
            gt.push(clean);
            let at = (b * row_step + s * point_step) as usize;
            let rec = &mut data[at..at + point_step as usize];
            for a in 0..3 {
                rec[4 * a..4 * a + 4].copy_from_slice(&noisy[a].to_le_bytes());
            }
            let intensity = (100.0 / (1.0 + r)) as f32;
            rec[16..20].copy_from_slice(&intensity.to_le_bytes());
            rec[20..22].copy_from_slice(&(b as u16).to_le_bytes());
            rec[24..28].copy_from_slice(&((s as f32 / steps as f32) * 0.1).to_le_bytes());
            rec[28..32].copy_from_slice(&[0xA5, 0x5A, b as u8, (s & 0xFF) as u8]);
        }
    }
    let frame = Frame {
        seq,
        stamp_ns: 1_700_000_000_000_000_000 + seq as i64 * 100_000_000,
        frame_id: "lidar".into(),
        height: beams,
        width: steps,
        fields: vec![
            field("x", 0, Datatype::F32),
            field("y", 4, Datatype::F32),
            field("z", 8, Datatype::F32),
            field("intensity", 16, Datatype::F32),
            field("ring", 20, Datatype::U16),
            field("time", 24, Datatype::F32),
        ],
        is_bigendian: false,
        point_step,
        row_step,
        data,
        is_dense: true,
    };
    Ok((frame, gt))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scans_have_the_class_size_and_hit_the_known_scene() {
        for class in [SensorClass::Vlp16] {
            let (f, gt) = synthetic_scan(class, 3, 0.0, 1).unwrap();
            f.validate().unwrap();
            assert_eq!(f.len(), class.points());
            assert_eq!(f.xyz().unwrap(), gt);
            // Every clean point lies on the ground, the wall or a pole.
            for p in &gt {
                let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
                let on_ground = (z + SENSOR_HEIGHT).abs() < 1e-3;
                let on_wall = ((x * x + y * y).sqrt() - WALL_RADIUS).abs() < 1e-3;
                let on_pole = POLES.iter().any(|&(cx, cy, r)| {
                    (((x - cx).powi(2) + (y - cy).powi(2)).sqrt() - r).abs() < 1e-3
                });
                assert!(on_ground || on_wall || on_pole, "{p:?}");
            }
        }
        // Noise moves points along their rays by about σ.
        let (f, gt) = synthetic_scan(SensorClass::Vlp16, 0, 0.03, 9).unwrap();
        let xyz = f.xyz().unwrap();
        let rms = (xyz
            .iter()
            .zip(&gt)
            .map(|(a, b)| gpcd_core::geometry::dist2(*a, *b) as f64)
            .sum::<f64>()
            / gt.len() as f64)
            .sqrt();
        assert!((rms - 0.03).abs() < 0.002, "rms {rms}");
        assert!(synthetic_scan(SensorClass::Vlp16, 0, f64::NAN, 0).is_err());
    }
}
