//! Synthetic street scans written as LAS/LAZ, for tests and `gpcd bench-las`.
//!
//! A mobile-mapping profile scanner (2.2 m above the road, rotating in the plane across the
//! driving direction, one profile every `profile_step` metres) drives along +X through a street
//! canyon: road (z = 0, class 2) between two façades (|y| = 12 m, 18 m high, class 6), poles
//! (r = 0.12 m, 6 m, class 1) every 30 m on both sides and parked cars (boxes, class 1) on the
//! right. Each return gets Gaussian range noise (`noise_sigma`) and a fraction of returns is
//! replaced by isolated mid-air outliers (dust / multipath: the range shortened to 20–90 %).
//!
//! Coordinates are survey-like: a UTM-sized offset (512 000 E, 5 403 000 N, 250 m), scale
//! 1 mm. Every other attribute the point format has (intensity, returns, flags, scanner
//! channel, scan angle, user data, point source id, GPS time, RGB, NIR, waveform fields, extra
//! bytes) is filled with varied values so that round-trip tests can compare bytes; user data
//! 255 marks the injected outliers (and only them). The file is
//! written by the `las` crate's own writer (an implementation independent of the cleaner's).

use gpcd_core::error::{Error, Result};
use gpcd_core::util::Rng;
use las::{Builder, Color, Point, Transform, Vector, Vlr, Writer};
use std::io::BufWriter;
use std::path::Path;

/// World offset of the synthetic scans (metres).
pub const ORIGIN: [f64; 3] = [512_000.0, 5_403_000.0, 250.0];

/// What to generate.
#[derive(Clone, Debug)]
pub struct SynthSpec {
    /// Points to write.
    pub points: u64,
    /// Seed.
    pub seed: u64,
    /// LAS version (minor): 2, 3 or 4.
    pub minor: u8,
    /// Point format 0–10.
    pub format: u8,
    /// Extra bytes per record (the first 4, if present, are described as an f32 `test_value`
    /// in an Extra Bytes VLR; the rest stay undocumented).
    pub extra_bytes: u16,
    /// Write LAZ.
    pub compress: bool,
    /// Add custom VLRs (two user records and a GeoKey-like record).
    pub vlrs: bool,
    /// EVLRs to add (LAS 1.4 only): small ones plus one of 100 kB.
    pub evlrs: usize,
    /// Add the records a COPC file carries (the `copc` info VLR first, the `copc` hierarchy
    /// EVLR; LAS 1.4 only), with placeholder payloads: a file that claims to be COPC.
    pub copc: bool,
    /// Range noise σ (m).
    pub noise_sigma: f64,
    /// Fraction of returns turned into isolated outliers.
    pub outlier_fraction: f64,
    /// Along-track distance between profiles (m).
    pub profile_step: f64,
    /// Returns per profile (before sky rays are dropped).
    pub rays_per_profile: usize,
}

impl Default for SynthSpec {
    fn default() -> Self {
        SynthSpec {
            points: 100_000,
            seed: 1,
            minor: 4,
            format: 6,
            extra_bytes: 0,
            compress: false,
            vlrs: true,
            evlrs: 0,
            copc: false,
            noise_sigma: 0.015,
            outlier_fraction: 0.002,
            profile_step: 0.05,
            rays_per_profile: 1000,
        }
    }
}

/// Surface kinds of the scene (for attributes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Surface {
    Road,
    Facade,
    Pole,
    Car,
}

const SENSOR_Z: f64 = 2.2;

/// Nearest hit of the ray from (x, 0, SENSOR_Z) along (0, cos θ, sin θ): range and surface.
fn cast(x: f64, theta: f64) -> Option<(f64, Surface)> {
    let (c, s) = (theta.cos(), theta.sin());
    let mut best: Option<(f64, Surface)> = None;
    let mut take = |t: f64, kind: Surface| {
        if t > 0.05 && best.is_none_or(|b| t < b.0) {
            best = Some((t, kind));
        }
    };
    let z_at = |t: f64| SENSOR_Z + t * s;
    let y_at = |t: f64| t * c;
    if s < 0.0 {
        let t = -SENSOR_Z / s;
        if y_at(t).abs() <= 12.0 {
            take(t, Surface::Road);
        }
    }
    if c.abs() > 1e-9 {
        let t = 12.0 / c.abs();
        if (0.0..=18.0).contains(&z_at(t)) {
            take(t, Surface::Facade);
        }
        // Poles at y = ±7 every 30 m (x = 15 + 30k): the scan plane cuts a vertical strip.
        let dx = (x - 15.0).rem_euclid(30.0).min((15.0 - x).rem_euclid(30.0));
        if dx < 0.12 {
            let half = (0.12f64 * 0.12 - dx * dx).sqrt();
            let t = (7.0 - half) / c.abs();
            if (0.0..=6.0).contains(&z_at(t)) {
                take(t, Surface::Pole);
            }
        }
        // Parked cars on the right (y in [4.0, 5.8]), 4.5 m long every 9 m.
        if c > 0.0 && (x - 3.0).rem_euclid(9.0) < 4.5 {
            let t = 4.0 / c;
            if (0.0..=1.5).contains(&z_at(t)) {
                take(t, Surface::Car);
            }
            if s < 0.0 {
                let t = (1.5 - SENSOR_Z) / s;
                if (4.0..=5.8).contains(&y_at(t)) {
                    take(t, Surface::Car);
                }
            }
        }
    }
    best
}

/// One generated return: world position and attributes.
struct Return {
    p: [f64; 3],
    surface: Surface,
    outlier: bool,
    theta: f64,
    time: f64,
}

/// Generates returns in scan order.
struct Scanner {
    spec: SynthSpec,
    rng: Rng,
    profile: u64,
    ray: usize,
}

impl Scanner {
    fn next(&mut self) -> Return {
        loop {
            if self.ray == self.spec.rays_per_profile {
                self.ray = 0;
                self.profile += 1;
            }
            let k = self.ray;
            self.ray += 1;
            let x = self.profile as f64 * self.spec.profile_step;
            let theta =
                std::f64::consts::TAU * (k as f64 + 0.5) / self.spec.rays_per_profile as f64;
            let Some((t, surface)) = cast(x, theta) else {
                continue;
            };
            let outlier = self.rng.uniform() < self.spec.outlier_fraction;
            let range = if outlier {
                t * self.rng.range(0.2, 0.9)
            } else {
                t + self.spec.noise_sigma * self.rng.normal()
            };
            let time = 1.0e5 + self.profile as f64 * 0.01 + k as f64 * 1e-5;
            return Return {
                p: [
                    ORIGIN[0] + x,
                    ORIGIN[1] + range * theta.cos(),
                    ORIGIN[2] + SENSOR_Z + range * theta.sin(),
                ],
                surface,
                outlier,
                theta,
                time,
            };
        }
    }
}

fn to_point(
    r: &Return,
    spec: &SynthSpec,
    rng: &mut Rng,
    fmt: &las::point::Format,
) -> Result<Point> {
    let base_intensity = match r.surface {
        Surface::Road => 400.0,
        Surface::Facade => 1500.0,
        Surface::Pole => 2500.0,
        Surface::Car => 3000.0,
    };
    let class = if r.outlier {
        1
    } else {
        match r.surface {
            Surface::Road => 2,
            Surface::Facade => 6,
            _ => 1,
        }
    };
    let extended = spec.format >= 6;
    let nret = if extended {
        1 + rng.below(7) as u8
    } else {
        1 + rng.below(5) as u8
    };
    let mut p = Point {
        x: r.p[0],
        y: r.p[1],
        z: r.p[2],
        intensity: (base_intensity + 200.0 * rng.normal()).clamp(0.0, 65535.0) as u16,
        return_number: 1 + rng.below(nret as usize) as u8,
        number_of_returns: nret,
        scan_direction: if rng.below(2) == 0 {
            las::point::ScanDirection::LeftToRight
        } else {
            las::point::ScanDirection::RightToLeft
        },
        is_edge_of_flight_line: rng.below(50) == 0,
        classification: las::point::Classification::new(class)
            .map_err(|e| Error::Other(e.to_string()))?,
        is_synthetic: rng.below(10) == 0,
        is_key_point: rng.below(10) == 0,
        is_withheld: rng.below(20) == 0,
        is_overlap: extended && rng.below(10) == 0,
        scanner_channel: if extended { rng.below(4) as u8 } else { 0 },
        scan_angle: ((r.theta.to_degrees() + 180.0).rem_euclid(360.0) - 180.0).clamp(-90.0, 90.0)
            as f32,
        user_data: if r.outlier { 255 } else { rng.below(255) as u8 },
        point_source_id: 7 + rng.below(3) as u16,
        gps_time: fmt.has_gps_time.then_some(r.time),
        color: fmt.has_color.then(|| Color {
            red: rng.below(65536) as u16,
            green: rng.below(65536) as u16,
            blue: rng.below(65536) as u16,
        }),
        waveform: fmt.has_waveform.then(|| las::raw::point::Waveform {
            wave_packet_descriptor_index: 1,
            byte_offset_to_waveform_data: rng.below(1 << 30) as u64,
            waveform_packet_size_in_bytes: 256,
            return_point_waveform_location: rng.range(0.0, 100.0) as f32,
            x_t: rng.normal() as f32,
            y_t: rng.normal() as f32,
            z_t: rng.normal() as f32,
        }),
        nir: fmt.has_nir.then(|| rng.below(65536) as u16),
        extra_bytes: (0..spec.extra_bytes)
            .map(|_| rng.below(256) as u8)
            .collect(),
    };
    if spec.extra_bytes >= 4 {
        p.extra_bytes[..4].copy_from_slice(&(rng.normal() as f32).to_le_bytes());
    }
    Ok(p)
}

fn bytes(rng: &mut Rng, n: usize) -> Vec<u8> {
    (0..n).map(|_| rng.below(256) as u8).collect()
}

/// Writes a synthetic street scan to `path` with the `las` crate's writer.
pub fn write_street_scan(path: &Path, spec: &SynthSpec) -> Result<()> {
    let las_err = |e: las::Error| Error::Other(format!("{}: {e}", path.display()));
    let mut b = Builder::from((1, spec.minor));
    b.system_identifier = "gpcd synthetic street scan".into();
    b.generating_software = "gpcd synth".into();
    b.file_source_id = 42;
    let mut fmt = las::point::Format::new(spec.format).map_err(las_err)?;
    fmt.extra_bytes = spec.extra_bytes;
    fmt.is_compressed = spec.compress;
    b.point_format = fmt;
    let t = |o: f64| Transform {
        scale: 0.001,
        offset: o,
    };
    b.transforms = Vector {
        x: t(ORIGIN[0]),
        y: t(ORIGIN[1]),
        z: t(ORIGIN[2]),
    };
    let mut rng = Rng::stream(spec.seed, 99);
    if spec.copc {
        b.vlrs.push(Vlr {
            user_id: crate::format::COPC_USER_ID.into(),
            record_id: 1,
            description: "COPC info (test placeholder)".into(),
            data: vec![0; 160],
        });
        b.evlrs.push(Vlr {
            user_id: crate::format::COPC_USER_ID.into(),
            record_id: 1000,
            description: "EPT hierarchy (test placeholder)".into(),
            data: vec![0; 32],
        });
    }
    if spec.vlrs {
        b.vlrs.push(Vlr {
            user_id: "gpcd-test".into(),
            record_id: 1,
            description: "opaque test payload".into(),
            data: bytes(&mut rng, 777),
        });
        b.vlrs.push(Vlr {
            user_id: "LASF_Projection".into(),
            record_id: 34735,
            description: "GeoKeyDirectoryTag (test)".into(),
            // Projected (1024 = 1), UTM 10N (3072 = 32610), metres (3076 = 9001).
            data: [
                1u16, 1, 0, 3, 1024, 0, 1, 1, 3072, 0, 1, 32610, 3076, 0, 1, 9001,
            ]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        });
        b.vlrs.push(Vlr {
            user_id: "gpcd-test".into(),
            record_id: 2,
            description: String::new(),
            data: Vec::new(),
        });
    }
    if spec.extra_bytes >= 4 {
        let d = crate::format::f32_descriptor("test_value", "synthetic f32 attribute");
        b.vlrs.push(Vlr {
            user_id: crate::format::EXTRA_BYTES_USER_ID.into(),
            record_id: crate::format::EXTRA_BYTES_RECORD_ID,
            description: "Extra Bytes".into(),
            data: d.to_vec(),
        });
    }
    for k in 0..spec.evlrs {
        b.evlrs.push(Vlr {
            user_id: "gpcd-test-evlr".into(),
            record_id: 100 + k as u16,
            description: format!("evlr {k}"),
            data: bytes(&mut rng, if k == 0 { 100_000 } else { 1000 + k }),
        });
    }
    let header = b.into_header().map_err(las_err)?;
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = Writer::new(BufWriter::new(file), header).map_err(las_err)?;
    let fmt = *w.header().point_format();
    let mut scanner = Scanner {
        spec: spec.clone(),
        rng: Rng::stream(spec.seed, 1),
        profile: 0,
        ray: 0,
    };
    let mut arng = Rng::stream(spec.seed, 2);
    let mut left = spec.points;
    while left > 0 {
        let m = left.min(100_000);
        let pts = (0..m)
            .map(|_| {
                let r = scanner.next();
                to_point(&r, spec, &mut arng, &fmt)
            })
            .collect::<Result<Vec<_>>>()?;
        let pd = las::PointDataBuilder::new()
            .for_header(w.header())
            .build_from_points(pts)
            .map_err(las_err)?;
        w.write_points(&pd).map_err(las_err)?;
        left -= m;
    }
    w.close().map_err(las_err)?;
    Ok(())
}

/// The X values that cut the points of `path` into `parts` equal parts (reads every point:
/// for test-sized files).
pub fn x_quantile_cuts(path: &Path, parts: usize) -> Result<Vec<f64>> {
    let las_err = |e: las::Error| Error::Other(format!("{}: {e}", path.display()));
    let mut r = las::Reader::from_path(path).map_err(las_err)?;
    let mut xs: Vec<f64> = r
        .read_all()
        .map_err(las_err)?
        .x_raw()
        .map(f64::from)
        .collect();
    xs.sort_by(f64::total_cmp);
    let t = r.header().transforms().x;
    Ok((1..parts.max(1))
        .map(|q| xs[q * xs.len() / parts] * t.scale + t.offset)
        .collect())
}

/// Writes the points of `input` into `cuts.len() + 1` files `tile_K.las` in `dir`, cut across
/// X at `cuts` (file units, ascending; a point at a cut goes to the tile after it), with the
/// input's header otherwise: the tiles of a survey, for folder-mode tests. Reads every point
/// into memory.
pub fn split_along_x(input: &Path, cuts: &[f64], dir: &Path) -> Result<Vec<std::path::PathBuf>> {
    let las_err = |e: las::Error| Error::Other(format!("{}: {e}", input.display()));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut r = las::Reader::from_path(input).map_err(las_err)?;
    let header = r.header().clone();
    let points = r.read_all().map_err(las_err)?;
    let paths: Vec<_> = (0..=cuts.len())
        .map(|k| dir.join(format!("tile_{k}.las")))
        .collect();
    let mut writers = paths
        .iter()
        .map(|p| {
            let h = Builder::from(header.clone()).into_header()?;
            Writer::from_path(p, h)
        })
        .collect::<std::result::Result<Vec<_>, las::Error>>()
        .map_err(las_err)?;
    for p in points.points() {
        let p = p.map_err(las_err)?;
        let k = cuts.iter().filter(|&&c| p.x >= c).count();
        writers[k].write_point(p).map_err(las_err)?;
    }
    for mut w in writers {
        w.close().map_err(las_err)?;
    }
    Ok(paths)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_the_expected_surfaces() {
        // Straight down: the road at 2.2 m.
        let (t, s) = cast(1.0, -std::f64::consts::FRAC_PI_2).unwrap();
        assert!((t - SENSOR_Z).abs() < 1e-9 && s == Surface::Road);
        // Horizontal to the left: the façade at 12 m.
        let (t, s) = cast(1.0, std::f64::consts::PI).unwrap();
        assert!((t - 12.0).abs() < 1e-9 && s == Surface::Facade);
        // Horizontal to the right at a pole station: the pole's near face.
        let (t, s) = cast(15.0, 0.0).unwrap();
        assert!((t - 6.88).abs() < 1e-9 && s == Surface::Pole, "{t} {s:?}");
        // Slightly down to the right beside a car: its side at 4 m.
        let (t, s) = cast(4.0, -0.2).unwrap();
        assert_eq!(s, Surface::Car);
        assert!((t * 0.2f64.cos() - 4.0).abs() < 1e-9);
        // Straight up: sky.
        assert!(cast(1.0, std::f64::consts::FRAC_PI_2).is_none());
    }
}
