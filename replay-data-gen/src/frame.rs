//! The point record of simulator frames, in gpcd's PointCloud2-layout [`Frame`].
//!
//! 48 bytes per point, little-endian, no padding other than byte 31:
//!
//! | offset | field | type | meaning |
//! |---|---|---|---|
//! | 0, 4, 8 | `x y z` | f32 | measured (noisy) position, metres |
//! | 12, 16, 20 | `clean_x clean_y clean_z` | f32 | ground-truth position (on the scene mesh) |
//! | 24 | `intensity` | f32 | intensity proxy, 0–1 (reflectivity, × cos incidence if enabled) |
//! | 28 | `ring` | u16 | LiDAR: elevation rank from the lowest laser; cameras: image row |
//! | 30 | `return_type` | u8 | 0 normal, 1 mixed pixel, 2 mirror ghost |
//! | 32 | `azimuth` | f32 | ray azimuth in the sensor frame, radians in [−π, π), CCW from +x |
//! | 36 | `t` | f32 | time offset from the frame stamp, seconds |
//! | 40 | `range` | f32 | measured (noisy) range along the ray, metres |
//! | 44 | `object_id` | u32 | id of the scene object hit (0 = none) |
//!
//! Sparse LiDAR frames have height 1 and only returns; camera frames are organised
//! (height × width, row-major) with NaN positions where there is no return
//! (`is_dense = false`). Frame `seq` is 1-based, `stamp_ns` is ns since the Unix epoch.

use crate::error::{Error, Result};
use crate::sim::Scan;
use gpcd_core::geometry::AttributeData;
use gpcd_core::io::frame::{Datatype, Frame, PointField};

/// Bytes per point record.
pub const POINT_STEP: u32 = 48;

/// The field table: (name, offset, datatype).
pub const FIELDS: &[(&str, u32, Datatype)] = &[
    ("x", 0, Datatype::F32),
    ("y", 4, Datatype::F32),
    ("z", 8, Datatype::F32),
    ("clean_x", 12, Datatype::F32),
    ("clean_y", 16, Datatype::F32),
    ("clean_z", 20, Datatype::F32),
    ("intensity", 24, Datatype::F32),
    ("ring", 28, Datatype::U16),
    ("return_type", 30, Datatype::U8),
    ("azimuth", 32, Datatype::F32),
    ("t", 36, Datatype::F32),
    ("range", 40, Datatype::F32),
    ("object_id", 44, Datatype::U32),
];

/// The PointField list of simulator frames.
pub fn point_fields() -> Vec<PointField> {
    FIELDS
        .iter()
        .map(|&(name, offset, datatype)| PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        })
        .collect()
}

/// Packs a scan into a frame (layout above).
pub fn scan_to_frame(s: &Scan) -> Frame {
    let n = s.len();
    let step = POINT_STEP as usize;
    let mut data = vec![0u8; n * step];
    for i in 0..n {
        let r = &mut data[i * step..(i + 1) * step];
        let f32s = [
            (0, s.noisy[i][0]),
            (4, s.noisy[i][1]),
            (8, s.noisy[i][2]),
            (12, s.clean[i][0]),
            (16, s.clean[i][1]),
            (20, s.clean[i][2]),
            (24, s.intensity[i]),
            (32, s.azimuth[i]),
            (36, s.t[i]),
            (40, s.range[i]),
        ];
        for (o, v) in f32s {
            r[o..o + 4].copy_from_slice(&v.to_le_bytes());
        }
        r[28..30].copy_from_slice(&s.ring[i].to_le_bytes());
        r[30] = s.return_type[i];
        r[44..48].copy_from_slice(&s.object_id[i].to_le_bytes());
    }
    Frame {
        seq: s.seq,
        stamp_ns: s.stamp_ns,
        frame_id: s.frame_id.clone(),
        height: s.height,
        width: s.width,
        fields: point_fields(),
        is_bigendian: false,
        point_step: POINT_STEP,
        row_step: s.width * POINT_STEP,
        data,
        is_dense: s.noisy.iter().all(|p| p.iter().all(|c| c.is_finite())),
    }
}

/// Unpacks a simulator frame (fields found by name, any layout) into a scan. The pose is
/// not stored in frames and comes back as the identity; materials as unknown.
pub fn frame_to_scan(f: &Frame) -> Result<Scan> {
    let cloud = f.to_cloud()?;
    let col = |name: &str| {
        cloud.attribute(name).ok_or_else(|| {
            Error::Core(gpcd_core::Error::Frame(format!(
                "frame {} has no {name:?} field (not a replay-data-gen frame)",
                f.seq
            )))
        })
    };
    let f32col = |name: &str| -> Result<Vec<f32>> {
        let c = col(name)?;
        Ok((0..c.len()).map(|i| c.get_f64(i) as f32).collect())
    };
    let (cx, cy, cz) = (f32col("clean_x")?, f32col("clean_y")?, f32col("clean_z")?);
    let ring = match col("ring")? {
        AttributeData::U16(v) => v.clone(),
        c => (0..c.len()).map(|i| c.get_f64(i) as u16).collect(),
    };
    let object_id = match col("object_id")? {
        AttributeData::U32(v) => v.clone(),
        c => (0..c.len()).map(|i| c.get_f64(i) as u32).collect(),
    };
    let return_type = match cloud.attribute("return_type") {
        Some(AttributeData::U8(v)) => v.clone(),
        Some(c) => (0..c.len()).map(|i| c.get_f64(i) as u8).collect(),
        None => vec![0; cloud.len()],
    };
    let (intensity, azimuth) = (f32col("intensity")?, f32col("azimuth")?);
    let (t, range) = (f32col("t")?, f32col("range")?);
    let clean = (0..cloud.len()).map(|i| [cx[i], cy[i], cz[i]]).collect();
    Ok(Scan {
        seq: f.seq,
        stamp_ns: f.stamp_ns,
        frame_id: f.frame_id.clone(),
        pose: crate::pose::Pose::IDENTITY,
        height: f.height,
        width: f.width,
        clean,
        noisy: cloud.xyz,
        intensity,
        ring,
        azimuth,
        t,
        range,
        object_id,
        return_type,
        material: vec![u16::MAX; f.len()],
    })
}
