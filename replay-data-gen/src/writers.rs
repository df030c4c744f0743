//! Output writers: native frames, Blensor-style PCD pairs, LAS/LAZ, the tagged scene mesh
//! and the run's `meta.json`. Every file is written atomically (temporary file + rename).

use crate::error::{Error, Result};
use crate::frame::scan_to_frame;
use crate::material::MaterialTable;
use crate::pose::Pose;
use crate::scene::Scene;
use crate::sim::{RETURN_NORMAL, Scan};
use gpcd_core::io::atomic::{create_temp_beside, write_atomic};
use gpcd_core::io::frame::native;
use std::io::Write;
use std::path::{Path, PathBuf};

/// File name of frame `k` (0-based) in a run folder.
pub fn native_name(k: usize) -> String {
    format!("frame_{k:05}.gpcf")
}

/// Writes a scan as one native gpcd frame file (`gpcd_core::io::frame::native` encoding).
pub fn write_native(path: &Path, scan: &Scan) -> Result<()> {
    let bytes = native::encode(&scan_to_frame(scan));
    write_atomic(path, |w| {
        w.write_all(&bytes)
            .map_err(|e| gpcd_core::Error::io(path, e))
    })?;
    Ok(())
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> gpcd_core::Error + '_ {
    move |e| gpcd_core::Error::io(path, e)
}

/// A PCD `rgb` value: 0x00RRGGBB reinterpreted as f32 (the PCL convention).
fn pack_rgb(c: [u8; 3]) -> f32 {
    f32::from_bits(((c[0] as u32) << 16) | ((c[1] as u32) << 8) | c[2] as u32)
}

/// The unit quaternion (w, x, y, z) of a rotation matrix.
pub fn quaternion(r: &[[f64; 3]; 3]) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
        ]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
        ]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [
            (r[0][2] - r[2][0]) / s,
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
        ]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [
            (r[1][0] - r[0][1]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
        ]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// Writes one Blensor-style PCD v0.7 ASCII file: fields `x y z rgb label` (label = object id,
/// rgb = material colour, or grey from intensity when the material is unknown). `clean`
/// selects the ground-truth positions. `viewpoint` is the sensor pose when the points are in
/// the world frame (identity for sensor-frame points).
pub fn write_pcd(
    path: &Path,
    scan: &Scan,
    clean: bool,
    materials: Option<&MaterialTable>,
    viewpoint: &Pose,
) -> Result<()> {
    let pts = if clean { &scan.clean } else { &scan.noisy };
    let t = viewpoint.translation;
    let q = quaternion(&viewpoint.rotation);
    write_atomic(path, |w| {
        let e = io_err(path);
        write!(
            w,
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb label\n\
             SIZE 4 4 4 4 4\nTYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH {}\nHEIGHT {}\n\
             VIEWPOINT {} {} {} {} {} {} {}\nPOINTS {}\nDATA ascii\n",
            scan.width,
            scan.height,
            t[0],
            t[1],
            t[2],
            q[0],
            q[1],
            q[2],
            q[3],
            pts.len()
        )
        .map_err(&e)?;
        for (i, p) in pts.iter().enumerate() {
            let color = match (materials, scan.material.get(i)) {
                (Some(m), Some(&mi)) if mi != u16::MAX => m.get(mi).color,
                _ => {
                    let g = (scan.intensity[i].clamp(0.0, 1.0) * 255.0) as u8;
                    [g, g, g]
                }
            };
            if p[0].is_finite() {
                writeln!(
                    w,
                    "{} {} {} {:e} {}",
                    p[0],
                    p[1],
                    p[2],
                    pack_rgb(color),
                    scan.object_id[i]
                )
            } else {
                writeln!(w, "nan nan nan {:e} 0", pack_rgb([0, 0, 0]))
            }
            .map_err(&e)?;
        }
        Ok(())
    })?;
    Ok(())
}

/// Writes the clean/noisy PCD pair of frame `k` into `dir`: `<name>NNNNN.pcd` and
/// `<name>_noisyNNNNN.pcd` (Blensor's naming).
pub fn write_pcd_pair(
    dir: &Path,
    name: &str,
    k: usize,
    scan: &Scan,
    materials: Option<&MaterialTable>,
    world: bool,
) -> Result<()> {
    let vp = if world { scan.pose } else { Pose::IDENTITY };
    write_pcd(
        &dir.join(format!("{name}{k:05}.pcd")),
        scan,
        true,
        materials,
        &vp,
    )?;
    write_pcd(
        &dir.join(format!("{name}_noisy{k:05}.pcd")),
        scan,
        false,
        materials,
        &vp,
    )
}

/// Writes the scene mesh as binary little-endian PLY with per-face `object_id` (uint) and
/// `material` (ushort) properties, world frame, metres.
pub fn write_scene_ply(path: &Path, scene: &Scene) -> Result<()> {
    let m = &scene.mesh;
    write_atomic(path, |w| {
        let e = io_err(path);
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment replay-data-gen scene {}\n\
             element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
             element face {}\nproperty list uchar int vertex_indices\n\
             property uint object_id\nproperty ushort material\nend_header\n",
            scene.name.replace('\n', " "),
            m.vertices.len(),
            m.faces.len()
        )
        .map_err(&e)?;
        let mut buf = Vec::with_capacity(m.vertices.len() * 12 + m.faces.len() * 19);
        for p in &m.vertices {
            for c in p {
                buf.extend_from_slice(&c.to_le_bytes());
            }
        }
        for (f, tri) in m.faces.iter().enumerate() {
            buf.push(3);
            for v in tri {
                buf.extend_from_slice(&(*v as i32).to_le_bytes());
            }
            buf.extend_from_slice(&scene.face_object[f].to_le_bytes());
            buf.extend_from_slice(&scene.face_material[f].to_le_bytes());
        }
        w.write_all(&buf).map_err(&e)?;
        Ok(())
    })?;
    Ok(())
}

/// One LAS 1.4 extra-bytes dimension: (name, data type code, size, description).
const EXTRA: &[(&str, u8, usize, &str)] = &[
    ("clean_x", 10, 8, "ground-truth x (m)"),
    ("clean_y", 10, 8, "ground-truth y (m)"),
    ("clean_z", 10, 8, "ground-truth z (m)"),
    ("range", 9, 4, "measured range along the ray (m)"),
    ("object_id", 5, 4, "scene object id (0 none)"),
    ("ring", 3, 2, "laser ring / image row"),
    ("return_type", 1, 1, "0 normal 1 mixed 2 ghost"),
    ("azimuth", 9, 4, "ray azimuth, sensor frame (rad)"),
];

/// The LAS 1.4 Extra Bytes VLR (LASF_Spec, record 4): one 192-byte descriptor per dimension.
pub fn extra_bytes_vlr() -> las::Vlr {
    let mut data = Vec::with_capacity(192 * EXTRA.len());
    for &(name, dtype, _, desc) in EXTRA {
        let mut d = [0u8; 192];
        d[2] = dtype; // reserved[2], data_type, options = 0 (no no_data/min/max/scale/offset)
        d[4..4 + name.len()].copy_from_slice(name.as_bytes());
        d[160..160 + desc.len()].copy_from_slice(desc.as_bytes());
        data.extend_from_slice(&d);
    }
    las::Vlr {
        user_id: "LASF_Spec".into(),
        record_id: 4,
        description: "replay-data-gen extra bytes".into(),
        data,
    }
}

/// Bytes of extra data per point.
pub fn extra_bytes_len() -> usize {
    EXTRA.iter().map(|e| e.2).sum()
}

/// Seconds from the Unix epoch to the GPS epoch (1980-01-06), plus the 18 leap seconds
/// since: GPS = Unix − 315,964,800 + 18.
const UNIX_TO_GPS: f64 = -315_964_800.0 + 18.0;

/// A LAS 1.4 / LAZ writer for a whole run: point format 7 (XYZ, intensity, GPS time, RGB) plus
/// extra bytes (clean xyz as f64, range, object id, ring, return type, azimuth) described by
/// an Extra Bytes VLR. Coordinates are the measured (noisy) positions at 1 mm resolution;
/// `point_source_id` is the frame's sequence number (mod 65536); `gps_time` is adjusted
/// standard GPS time of each return; classification is ASPRS ground 2 / high vegetation 5 /
/// building 6 / other 1, and 7 (low noise) for mixed pixels and mirror ghosts.
pub struct LasOutput {
    writer: Option<las::Writer<std::io::BufWriter<std::fs::File>>>,
    tmp: PathBuf,
    /// Removes `tmp` if the process is interrupted before `finish`.
    _registered: gpcd_core::util::cleanup::Registered,
    target: PathBuf,
    points: u64,
}

impl LasOutput {
    /// Starts `path` (`.laz` compresses). `offset` should be near the data (the scene centre).
    pub fn create(path: &Path, offset: [f64; 3]) -> Result<LasOutput> {
        let compress = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("laz"));
        let las_err = |e: las::Error| Error::Las {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let mut b = las::Builder::from((1, 4));
        b.point_format = las::point::Format::new(7).map_err(las_err)?;
        b.point_format.extra_bytes = extra_bytes_len() as u16;
        b.point_format.is_compressed = compress;
        b.gps_time_type = las::GpsTimeType::Standard;
        b.generating_software = "replay-data-gen".into();
        b.transforms = las::Vector {
            x: las::Transform {
                scale: 0.001,
                offset: offset[0].round(),
            },
            y: las::Transform {
                scale: 0.001,
                offset: offset[1].round(),
            },
            z: las::Transform {
                scale: 0.001,
                offset: offset[2].round(),
            },
        };
        b.vlrs.push(extra_bytes_vlr());
        let header = b.into_header().map_err(las_err)?;
        let (tmp, file, registered) = create_temp_beside(path)?;
        let writer = las::Writer::new(std::io::BufWriter::new(file), header).map_err(las_err)?;
        Ok(LasOutput {
            writer: Some(writer),
            tmp,
            _registered: registered,
            target: path.to_path_buf(),
            points: 0,
        })
    }

    fn err(&self, e: las::Error) -> Error {
        Error::Las {
            path: self.target.clone(),
            reason: e.to_string(),
        }
    }

    /// Appends the returns of one scan (records without a return are skipped).
    pub fn push(&mut self, scan: &Scan, scene: Option<&Scene>) -> Result<()> {
        let Some(w) = self.writer.as_mut() else {
            return Err(Error::Las {
                path: self.target.clone(),
                reason: "writer already finished".into(),
            });
        };
        let t0 = scan.stamp_ns as f64 * 1e-9 + UNIX_TO_GPS - 1e9;
        let mut failure = None;
        for i in 0..scan.len() {
            let p = scan.noisy[i];
            if !p.iter().all(|c| c.is_finite()) {
                continue;
            }
            let c = scan.clean[i];
            let mut extra = Vec::with_capacity(extra_bytes_len());
            for v in c {
                extra.extend_from_slice(&(v as f64).to_le_bytes());
            }
            extra.extend_from_slice(&scan.range[i].to_le_bytes());
            extra.extend_from_slice(&scan.object_id[i].to_le_bytes());
            extra.extend_from_slice(&scan.ring[i].to_le_bytes());
            extra.push(scan.return_type[i]);
            extra.extend_from_slice(&scan.azimuth[i].to_le_bytes());
            let class = if scan.return_type[i] != RETURN_NORMAL {
                7
            } else {
                scene
                    .and_then(|s| s.object(scan.object_id[i]))
                    .map_or(1, |o| o.class.las_class())
            };
            let color = match (scene, scan.material[i]) {
                (Some(s), m) if m != u16::MAX => s.materials.get(m).color,
                _ => [128, 128, 128],
            };
            let point = las::Point {
                x: p[0] as f64,
                y: p[1] as f64,
                z: p[2] as f64,
                intensity: (scan.intensity[i].clamp(0.0, 1.0) * 65535.0) as u16,
                return_number: 1,
                number_of_returns: 1,
                classification: las::point::Classification::new(class)
                    .unwrap_or(las::point::Classification::Unclassified),
                user_data: scan.ring[i].min(255) as u8,
                scan_angle: scan.azimuth[i].to_degrees().clamp(-180.0, 180.0),
                point_source_id: (scan.seq % 65536) as u16,
                gps_time: Some(t0 + scan.t[i] as f64),
                color: Some(las::Color::new(
                    color[0] as u16 * 257,
                    color[1] as u16 * 257,
                    color[2] as u16 * 257,
                )),
                extra_bytes: extra,
                ..Default::default()
            };
            if let Err(e) = w.write_point(point) {
                failure = Some(e);
                break;
            }
            self.points += 1;
        }
        match failure {
            Some(e) => Err(self.err(e)),
            None => Ok(()),
        }
    }

    /// Closes the file (header bounds and counts are updated) and moves it into place.
    /// Returns the number of points written.
    pub fn finish(mut self) -> Result<u64> {
        let Some(mut w) = self.writer.take() else {
            return Ok(self.points);
        };
        let r = w.close().map_err(|e| self.err(e));
        drop(w);
        match r {
            Ok(()) => {
                std::fs::rename(&self.tmp, &self.target).map_err(|e| Error::io(&self.target, e))?;
                Ok(self.points)
            }
            Err(e) => {
                let _ = std::fs::remove_file(&self.tmp);
                Err(e)
            }
        }
    }
}

impl Drop for LasOutput {
    fn drop(&mut self) {
        if self.writer.take().is_some() {
            // Not finished: leave nothing behind.
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
