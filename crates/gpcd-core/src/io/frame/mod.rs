//! Point-cloud *frames*: the unit a sensor stream carries. Layout follows ROS 2
//! `sensor_msgs/PointCloud2` (named fields at byte offsets inside fixed-size point records),
//! so every field of the input (intensity, ring, time, …) travels with its point untouched and
//! only x/y/z are rewritten. Codecs: [`native`] (ours) and [`ros2`] (CDR as rmw_zenoh carries it); [`ros2_graph`]: the
//! rmw_zenoh liveliness tokens that make a ROS 2 topic's endpoints visible.

pub mod native;
pub mod ros2;
pub mod ros2_graph;
mod wire;

pub use wire::{FrameCodec, NativeCodec, Outgoing, Received, Ros2Codec, SourceSeq, WireEncoding};

use crate::error::{Error, Result};
use crate::geometry::GridLayout;
use crate::geometry::{Attribute, AttributeData, Point3, PointCloud};

/// Upper bound on points per frame accepted by decoders (a 128-beam LiDAR turn is ~0.3 M).
pub const MAX_POINTS: u64 = 16 << 20;
/// Upper bound on a frame's point data in bytes.
pub const MAX_DATA_BYTES: u64 = 1 << 30;

/// A finite point closer than this to its frame's origin (frame units: 1 µm in metres) is a
/// no-return: LiDAR drivers (Ouster, organised Velodyne/Hesai clouds) write the cells of
/// missing returns as (0, 0, 0) instead of NaN.
pub const NO_RETURN_RANGE: f64 = 1e-6;

/// FLOAT64 frames whose returns all lie within this distance of the origin on every axis
/// (frame units) are handed to methods as they are: f32 resolves them to 61 µm or better, and
/// a sensor-frame cloud keeps its sensor at the origin for the methods that need it there.
/// Farther frames (map or UTM coordinates, where f32 steps are up to 0.5 m) are handed over
/// relative to the bounding-box centre of their returns.
pub const F64_IN_PLACE: f64 = 1024.0;

/// A frame's positions as methods take them ([`Frame::positions`]), and what the write-back
/// ([`Frame::write_moved`]) needs to know about them.
#[derive(Clone, Debug, PartialEq)]
pub struct Positions {
    /// One per point, row-major: the point minus `origin`, as f32; NaN/inf kept as read.
    pub xyz: Vec<Point3>,
    /// What was subtracted, frame units: zero for FLOAT32 frames and for FLOAT64 frames
    /// within [`F64_IN_PLACE`], else the bounding-box centre of the returns.
    pub origin: [f64; 3],
    /// Indices (ascending) of the finite points within [`NO_RETURN_RANGE`] of the frame's
    /// origin: no-returns by driver convention.
    pub no_return: Vec<u32>,
    /// Points with a NaN/inf coordinate.
    pub nonfinite: usize,
}

/// Scalar type of a field (PointCloud2 datatype codes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Datatype {
    I8 = 1,
    U8 = 2,
    I16 = 3,
    U16 = 4,
    I32 = 5,
    U32 = 6,
    F32 = 7,
    F64 = 8,
}

impl Datatype {
    /// From the PointCloud2 code.
    pub fn from_code(code: u8) -> Result<Self> {
        Ok(match code {
            1 => Datatype::I8,
            2 => Datatype::U8,
            3 => Datatype::I16,
            4 => Datatype::U16,
            5 => Datatype::I32,
            6 => Datatype::U32,
            7 => Datatype::F32,
            8 => Datatype::F64,
            c => return Err(Error::Frame(format!("unknown field datatype code {c}"))),
        })
    }

    /// Bytes per scalar.
    pub fn size(self) -> usize {
        match self {
            Datatype::I8 | Datatype::U8 => 1,
            Datatype::I16 | Datatype::U16 => 2,
            Datatype::I32 | Datatype::U32 | Datatype::F32 => 4,
            Datatype::F64 => 8,
        }
    }
}

/// One named field inside each point record.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PointField {
    /// Field name (`x`, `y`, `z`, `intensity`, `ring`, `t`, …).
    pub name: String,
    /// Byte offset inside the point record.
    pub offset: u32,
    /// Scalar type.
    pub datatype: Datatype,
    /// Number of scalars (1 for ordinary fields).
    pub count: u32,
}

/// A frame of points in PointCloud2 layout.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Sequence number from the source (1-based in rmw_zenoh).
    pub seq: u64,
    /// Acquisition time, nanoseconds since the Unix epoch.
    pub stamp_ns: i64,
    /// Coordinate frame name (ROS `header.frame_id`).
    pub frame_id: String,
    /// Rows (1 for unorganised clouds).
    pub height: u32,
    /// Points per row.
    pub width: u32,
    /// Field layout of each point record.
    pub fields: Vec<PointField>,
    /// Multi-byte scalars are big-endian.
    pub is_bigendian: bool,
    /// Bytes per point record.
    pub point_step: u32,
    /// Bytes per row (≥ width × point_step).
    pub row_step: u32,
    /// The point records, `height × row_step` bytes.
    pub data: Vec<u8>,
    /// True when no point is invalid (NaN).
    pub is_dense: bool,
}

/// Where x, y and z live in a record.
#[derive(Clone, Copy, Debug)]
struct XyzLayout {
    offsets: [usize; 3],
    datatype: Datatype,
}

impl Frame {
    /// Number of points (`width × height`).
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// True when the frame has no points.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The field called `name`.
    pub fn field(&self, name: &str) -> Option<&PointField> {
        self.fields.iter().find(|f| f.name == name)
    }

    /// Checks sizes and layout: data length, record bounds of every field, x/y/z present as
    /// F32 or F64 with one scalar each, and the global limits.
    pub fn validate(&self) -> Result<()> {
        let n = self.width as u64 * self.height as u64;
        if n > MAX_POINTS {
            return Err(Error::Frame(format!(
                "{n} points exceeds the limit of {MAX_POINTS}"
            )));
        }
        if (self.row_step as u64) < self.width as u64 * self.point_step as u64 {
            return Err(Error::Frame(format!(
                "row_step {} < width {} × point_step {}",
                self.row_step, self.width, self.point_step
            )));
        }
        let need = self.row_step as u64 * self.height as u64;
        if self.data.len() as u64 != need {
            return Err(Error::Frame(format!(
                "data has {} bytes, layout needs {need} (height {} × row_step {})",
                self.data.len(),
                self.height,
                self.row_step
            )));
        }
        for f in &self.fields {
            let end = f.offset as u64 + f.datatype.size() as u64 * f.count as u64;
            if end > self.point_step as u64 {
                return Err(Error::Frame(format!(
                    "field {:?} ends at byte {end}, beyond point_step {}",
                    f.name, self.point_step
                )));
            }
        }
        self.xyz_layout().map(|_| ())
    }

    fn xyz_layout(&self) -> Result<XyzLayout> {
        let mut offsets = [0usize; 3];
        let mut dt = None;
        for (a, name) in ["x", "y", "z"].iter().enumerate() {
            let f = self
                .field(name)
                .ok_or_else(|| Error::Frame(format!("no {name:?} field")))?;
            if !matches!(f.datatype, Datatype::F32 | Datatype::F64) || f.count != 1 {
                return Err(Error::Frame(format!(
                    "field {name:?} must be one FLOAT32 or FLOAT64, found {:?}×{}",
                    f.datatype, f.count
                )));
            }
            if dt.is_some_and(|d| d != f.datatype) {
                return Err(Error::Frame("x, y, z have different datatypes".into()));
            }
            dt = Some(f.datatype);
            offsets[a] = f.offset as usize;
        }
        Ok(XyzLayout {
            offsets,
            datatype: dt.unwrap_or(Datatype::F32),
        })
    }

    /// Byte offset of point `i` (row-major) in `data`.
    #[inline]
    fn record(&self, i: usize) -> usize {
        let w = self.width as usize;
        (i / w) * self.row_step as usize + (i % w) * self.point_step as usize
    }

    /// x, y, z of point `i` as stored (f64 holds FLOAT32 and FLOAT64 exactly).
    #[inline]
    fn point_f64(&self, i: usize, l: &XyzLayout) -> [f64; 3] {
        let r = self.record(i);
        let mut p = [0f64; 3];
        for a in 0..3 {
            p[a] = read_float(
                &self.data[r + l.offsets[a]..],
                l.datatype,
                self.is_bigendian,
            );
        }
        p
    }

    /// Positions of all points in the frame's own coordinates, as f32 (FLOAT64 rounded;
    /// NaN stays NaN). Validates first. Methods take [`Frame::positions`] instead.
    pub fn xyz(&self) -> Result<Vec<Point3>> {
        self.validate()?;
        let l = self.xyz_layout()?;
        Ok((0..self.len())
            .map(|i| {
                let p = self.point_f64(i, &l);
                [p[0] as f32, p[1] as f32, p[2] as f32]
            })
            .collect())
    }

    /// The positions to hand to a method: f32 relative to [`Positions::origin`] (see
    /// [`F64_IN_PLACE`]), with the NaN/inf count and the zero-range no-returns found in the
    /// frame's own coordinates. Validates first.
    pub fn positions(&self) -> Result<Positions> {
        self.validate()?;
        let l = self.xyz_layout()?;
        let n = self.len();
        let near0 = |p: [f64; 3]| p[0] * p[0] + p[1] * p[1] + p[2] * p[2] < NO_RETURN_RANGE.powi(2);
        let origin = match l.datatype {
            Datatype::F64 => {
                let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
                for i in 0..n {
                    let p = self.point_f64(i, &l);
                    if p.iter().all(|c| c.is_finite()) && !near0(p) {
                        for a in 0..3 {
                            lo[a] = lo[a].min(p[a]);
                            hi[a] = hi[a].max(p[a]);
                        }
                    }
                }
                let far = (0..3).any(|a| lo[a] < -F64_IN_PLACE || hi[a] > F64_IN_PLACE);
                if far {
                    [0, 1, 2].map(|a| lo[a] + (hi[a] - lo[a]) / 2.0)
                } else {
                    [0.0; 3]
                }
            }
            _ => [0.0; 3],
        };
        let mut out = Positions {
            xyz: crate::io::alloc::vec_for(n, "points").map_err(Error::Frame)?,
            origin,
            no_return: Vec::new(),
            nonfinite: 0,
        };
        for i in 0..n {
            let p = self.point_f64(i, &l);
            if !p.iter().all(|c| c.is_finite()) {
                out.nonfinite += 1;
            } else if near0(p) {
                out.no_return.push(i as u32);
            }
            out.xyz.push([0, 1, 2].map(|a| (p[a] - origin[a]) as f32));
        }
        Ok(out)
    }

    /// The values of the scalar field `name` as non-negative integers (ring, row, column
    /// fields of any datatype; negative or non-finite values become `u32::MAX`), or `None`
    /// when there is no such field. Validates first.
    pub fn field_u32(&self, name: &str) -> Result<Option<Vec<u32>>> {
        self.validate()?;
        let Some(f) = self.field(name) else {
            return Ok(None);
        };
        let (off, dt, big) = (f.offset as usize, f.datatype, self.is_bigendian);
        let mut out = Vec::with_capacity(self.len());
        for i in 0..self.len() {
            let b = &self.data[self.record(i) + off..];
            let v: f64 = match dt {
                Datatype::I8 => b[0] as i8 as f64,
                Datatype::U8 => b[0] as f64,
                Datatype::I16 => i16::from_le_bytes(bytes(b, big)) as f64,
                Datatype::U16 => u16::from_le_bytes(bytes(b, big)) as f64,
                Datatype::I32 => i32::from_le_bytes(bytes(b, big)) as f64,
                Datatype::U32 => u32::from_le_bytes(bytes(b, big)) as f64,
                Datatype::F32 => f32::from_le_bytes(bytes(b, big)) as f64,
                Datatype::F64 => f64::from_le_bytes(bytes(b, big)),
            };
            out.push(if v.is_finite() && v >= 0.0 && v < u32::MAX as f64 {
                v as u32
            } else {
                u32::MAX
            });
        }
        Ok(Some(out))
    }

    /// The range-image grid this frame declares for its `points` (see
    /// [`GridLayout::for_frame`]): organised when `height > 1`, else from a `ring` field.
    /// The sensor is assumed at the frame's origin.
    pub fn scan_grid(&self, points: &[Point3]) -> Result<Option<GridLayout>> {
        let rings = if self.height > 1 {
            None
        } else {
            self.field_u32("ring")?
        };
        Ok(GridLayout::for_frame(
            points,
            self.height,
            self.width,
            rings.as_deref(),
            [0.0; 3],
        ))
    }

    /// Overwrites x/y/z of every point with `points` (same count, same order), in the fields'
    /// own datatype and byte order; every other byte of the records is left untouched.
    pub fn set_xyz(&mut self, points: &[Point3]) -> Result<()> {
        self.validate()?;
        if points.len() != self.len() {
            return Err(Error::Mismatch(format!(
                "{} positions for a frame of {} points",
                points.len(),
                self.len()
            )));
        }
        let l = self.xyz_layout()?;
        for (i, p) in points.iter().enumerate() {
            let r = self.record(i);
            for a in 0..3 {
                write_float(
                    &mut self.data[r + l.offsets[a]..],
                    l.datatype,
                    self.is_bigendian,
                    p[a] as f64,
                );
            }
        }
        Ok(())
    }

    /// Writes back what a method made of `before` (this frame's [`Frame::positions`]):
    /// `after` holds one position per point in the same coordinates. A point whose `after`
    /// has the bits of its `before` keeps its record byte for byte (no-returns, NaN entries,
    /// points the method did not move); a moved FLOAT64 point becomes its stored value plus
    /// the displacement `after − before`, added in f64, so neither the frame's offset nor the
    /// digits f32 cannot hold are lost; a moved FLOAT32 point becomes `origin + after`.
    /// Returns the number of points rewritten.
    pub fn write_moved(&mut self, before: &Positions, after: &[Point3]) -> Result<usize> {
        self.validate()?;
        if before.xyz.len() != self.len() || after.len() != self.len() {
            return Err(Error::Mismatch(format!(
                "{} positions before and {} after for a frame of {} points",
                before.xyz.len(),
                after.len(),
                self.len()
            )));
        }
        let l = self.xyz_layout()?;
        let mut moved = 0;
        for (i, (b, a)) in before.xyz.iter().zip(after).enumerate() {
            if (0..3).all(|k| b[k].to_bits() == a[k].to_bits()) {
                continue;
            }
            moved += 1;
            let stored = self.point_f64(i, &l);
            let r = self.record(i);
            for k in 0..3 {
                let v = match l.datatype {
                    Datatype::F64 => stored[k] + (a[k] as f64 - b[k] as f64),
                    _ => before.origin[k] + a[k] as f64,
                };
                write_float(
                    &mut self.data[r + l.offsets[k]..],
                    l.datatype,
                    self.is_bigendian,
                    v,
                );
            }
        }
        Ok(moved)
    }

    /// Packs a cloud into an unorganised frame: x, y, z as FLOAT32, then each attribute as
    /// one scalar field of its own type, little-endian, no padding.
    pub fn from_cloud(
        cloud: &PointCloud,
        seq: u64,
        stamp_ns: i64,
        frame_id: &str,
    ) -> Result<Frame> {
        cloud.validate_attributes()?;
        let mut fields = Vec::new();
        let mut offset = 0u32;
        for name in ["x", "y", "z"] {
            fields.push(PointField {
                name: name.into(),
                offset,
                datatype: Datatype::F32,
                count: 1,
            });
            offset += 4;
        }
        for a in &cloud.attributes {
            let dt = attribute_datatype(&a.data);
            fields.push(PointField {
                name: a.name.clone(),
                offset,
                datatype: dt,
                count: 1,
            });
            offset += dt.size() as u32;
        }
        let step = offset as usize;
        let n = cloud.len();
        let mut data = vec![0u8; n * step];
        for (i, p) in cloud.xyz.iter().enumerate() {
            let r = &mut data[i * step..(i + 1) * step];
            for a in 0..3 {
                r[4 * a..4 * a + 4].copy_from_slice(&p[a].to_le_bytes());
            }
        }
        for (a, f) in cloud.attributes.iter().zip(&fields[3..]) {
            for i in 0..n {
                let at = i * step + f.offset as usize;
                write_attribute(&mut data[at..], &a.data, i);
            }
        }
        Ok(Frame {
            seq,
            stamp_ns,
            frame_id: frame_id.to_string(),
            height: 1,
            width: n as u32,
            fields,
            is_bigendian: false,
            point_step: step as u32,
            row_step: (n * step) as u32,
            data,
            is_dense: cloud.xyz.iter().all(|p| p.iter().all(|c| c.is_finite())),
        })
    }

    /// Unpacks every point into a cloud: positions plus one attribute per non-xyz field
    /// (fields with count > 1 become `name_0`, `name_1`, …).
    pub fn to_cloud(&self) -> Result<PointCloud> {
        let xyz = self.xyz()?;
        let n = self.len();
        let mut attributes = Vec::new();
        for f in self
            .fields
            .iter()
            .filter(|f| !matches!(f.name.as_str(), "x" | "y" | "z"))
        {
            for c in 0..f.count as usize {
                let name = if f.count == 1 {
                    f.name.clone()
                } else {
                    format!("{}_{c}", f.name)
                };
                let off = f.offset as usize + c * f.datatype.size();
                let data = read_column(self, n, off, f.datatype);
                attributes.push(Attribute { name, data });
            }
        }
        Ok(PointCloud {
            xyz,
            attributes,
            organised: (self.height > 1).then_some((self.height, self.width)),
        })
    }
}

fn attribute_datatype(d: &AttributeData) -> Datatype {
    match d {
        AttributeData::U8(_) => Datatype::U8,
        AttributeData::I8(_) => Datatype::I8,
        AttributeData::U16(_) => Datatype::U16,
        AttributeData::I16(_) => Datatype::I16,
        AttributeData::U32(_) => Datatype::U32,
        AttributeData::I32(_) => Datatype::I32,
        AttributeData::F32(_) => Datatype::F32,
        AttributeData::F64(_) => Datatype::F64,
    }
}

fn write_attribute(out: &mut [u8], d: &AttributeData, i: usize) {
    match d {
        AttributeData::U8(v) => out[0] = v[i],
        AttributeData::I8(v) => out[..1].copy_from_slice(&v[i].to_le_bytes()),
        AttributeData::U16(v) => out[..2].copy_from_slice(&v[i].to_le_bytes()),
        AttributeData::I16(v) => out[..2].copy_from_slice(&v[i].to_le_bytes()),
        AttributeData::U32(v) => out[..4].copy_from_slice(&v[i].to_le_bytes()),
        AttributeData::I32(v) => out[..4].copy_from_slice(&v[i].to_le_bytes()),
        AttributeData::F32(v) => out[..4].copy_from_slice(&v[i].to_le_bytes()),
        AttributeData::F64(v) => out[..8].copy_from_slice(&v[i].to_le_bytes()),
    }
}

fn bytes<const N: usize>(b: &[u8], big: bool) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(&b[..N]);
    if big {
        a.reverse();
    }
    a
}

fn read_column(f: &Frame, n: usize, off: usize, dt: Datatype) -> AttributeData {
    let big = f.is_bigendian;
    let at = |i: usize| &f.data[f.record(i) + off..];
    match dt {
        Datatype::U8 => AttributeData::U8((0..n).map(|i| at(i)[0]).collect()),
        Datatype::I8 => AttributeData::I8((0..n).map(|i| at(i)[0] as i8).collect()),
        Datatype::U16 => AttributeData::U16(
            (0..n)
                .map(|i| u16::from_le_bytes(bytes(at(i), big)))
                .collect(),
        ),
        Datatype::I16 => AttributeData::I16(
            (0..n)
                .map(|i| i16::from_le_bytes(bytes(at(i), big)))
                .collect(),
        ),
        Datatype::U32 => AttributeData::U32(
            (0..n)
                .map(|i| u32::from_le_bytes(bytes(at(i), big)))
                .collect(),
        ),
        Datatype::I32 => AttributeData::I32(
            (0..n)
                .map(|i| i32::from_le_bytes(bytes(at(i), big)))
                .collect(),
        ),
        Datatype::F32 => AttributeData::F32(
            (0..n)
                .map(|i| f32::from_le_bytes(bytes(at(i), big)))
                .collect(),
        ),
        Datatype::F64 => AttributeData::F64(
            (0..n)
                .map(|i| f64::from_le_bytes(bytes(at(i), big)))
                .collect(),
        ),
    }
}

/// An x/y/z scalar (FLOAT32 or FLOAT64) as f64, exactly.
#[inline]
fn read_float(b: &[u8], dt: Datatype, big: bool) -> f64 {
    match dt {
        Datatype::F64 => f64::from_le_bytes(bytes(b, big)),
        _ => f32::from_le_bytes(bytes(b, big)) as f64,
    }
}

/// Writes an x/y/z scalar in the field's datatype (FLOAT32 rounds to nearest).
#[inline]
fn write_float(b: &mut [u8], dt: Datatype, big: bool, v: f64) {
    match dt {
        Datatype::F64 => {
            let mut a = v.to_le_bytes();
            if big {
                a.reverse();
            }
            b[..8].copy_from_slice(&a);
        }
        _ => {
            let mut a = (v as f32).to_le_bytes();
            if big {
                a.reverse();
            }
            b[..4].copy_from_slice(&a);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A Velodyne-like frame: x y z intensity ring time, organised 2 × n/2, with padding.
    pub fn velodyne_like(n: u32) -> Frame {
        let fields = vec![
            PointField {
                name: "x".into(),
                offset: 0,
                datatype: Datatype::F32,
                count: 1,
            },
            PointField {
                name: "y".into(),
                offset: 4,
                datatype: Datatype::F32,
                count: 1,
            },
            PointField {
                name: "z".into(),
                offset: 8,
                datatype: Datatype::F32,
                count: 1,
            },
            PointField {
                name: "intensity".into(),
                offset: 16,
                datatype: Datatype::F32,
                count: 1,
            },
            PointField {
                name: "ring".into(),
                offset: 20,
                datatype: Datatype::U16,
                count: 1,
            },
            PointField {
                name: "time".into(),
                offset: 24,
                datatype: Datatype::F32,
                count: 1,
            },
        ];
        let point_step = 32u32;
        let (height, width) = (2u32, n / 2);
        let row_step = width * point_step + 8;
        let mut data = vec![0u8; (row_step * height) as usize];
        for r in 0..height {
            for c in 0..width {
                let i = r * width + c;
                let at = (r * row_step + c * point_step) as usize;
                let p = [i as f32 * 0.1, 1.0 + i as f32, -(i as f32)];
                for a in 0..3 {
                    data[at + 4 * a..at + 4 * a + 4].copy_from_slice(&p[a].to_le_bytes());
                }
                data[at + 16..at + 20].copy_from_slice(&(i as f32 * 2.0).to_le_bytes());
                data[at + 20..at + 22].copy_from_slice(&((i % 16) as u16).to_le_bytes());
                data[at + 24..at + 28].copy_from_slice(&(i as f32 * 1e-5).to_le_bytes());
                data[at + 28] = 0xAB; // padding byte that must survive
            }
        }
        Frame {
            seq: 7,
            stamp_ns: 1_700_000_000_123_456_789,
            frame_id: "velodyne".into(),
            height,
            width,
            fields,
            is_bigendian: false,
            point_step,
            row_step,
            data,
            is_dense: true,
        }
    }

    #[test]
    fn xyz_roundtrip_keeps_every_other_byte() {
        let f = velodyne_like(10);
        let pts = f.xyz().unwrap();
        assert_eq!(pts[3], [0.3, 4.0, -3.0]);
        let mut g = f.clone();
        let moved: Vec<Point3> = pts.iter().map(|p| [p[0] + 1.0, p[1], p[2] - 1.0]).collect();
        g.set_xyz(&moved).unwrap();
        assert_eq!(g.xyz().unwrap(), moved);
        for i in 0..f.len() {
            let r = f.record(i);
            assert_eq!(f.data[r + 12..r + 32], g.data[r + 12..r + 32]);
        }
        assert_eq!(f.data[f.data.len() - 8..], g.data[g.data.len() - 8..]);
    }

    #[test]
    fn cloud_roundtrip_and_validation_errors() {
        let c = PointCloud::new(vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
            .with_attribute("ring", AttributeData::U16(vec![3, 9]))
            .unwrap()
            .with_attribute("t", AttributeData::F64(vec![0.5, 0.25]))
            .unwrap();
        let f = Frame::from_cloud(&c, 1, 2, "lidar").unwrap();
        assert_eq!(f.point_step, 12 + 2 + 8);
        assert_eq!(f.to_cloud().unwrap(), c);
        let mut bad = f.clone();
        bad.data.pop();
        assert!(matches!(bad.validate(), Err(Error::Frame(_))));
        let mut bad = f.clone();
        bad.fields.retain(|x| x.name != "z");
        assert!(bad.xyz().is_err());
        let mut bad = f;
        bad.point_step = 4;
        assert!(bad.validate().is_err());
    }

    /// An unorganised frame of FLOAT64 x y z (offsets 0, 8, 16) and FLOAT32 intensity (24),
    /// point_step 32 with 4 padding bytes 0xCD.
    pub fn float64_frame(points: &[[f64; 3]]) -> Frame {
        let f64_field = |name: &str, offset| PointField {
            name: name.into(),
            offset,
            datatype: Datatype::F64,
            count: 1,
        };
        let mut data = Vec::new();
        for (i, p) in points.iter().enumerate() {
            for c in p {
                data.extend_from_slice(&c.to_le_bytes());
            }
            data.extend_from_slice(&(i as f32).to_le_bytes());
            data.extend_from_slice(&[0xCD; 4]);
        }
        Frame {
            seq: 1,
            stamp_ns: 0,
            frame_id: "utm".into(),
            height: 1,
            width: points.len() as u32,
            fields: vec![
                f64_field("x", 0),
                f64_field("y", 8),
                f64_field("z", 16),
                PointField {
                    name: "intensity".into(),
                    offset: 24,
                    datatype: Datatype::F32,
                    count: 1,
                },
            ],
            is_bigendian: false,
            point_step: 32,
            row_step: 32 * points.len() as u32,
            data,
            is_dense: false,
        }
    }

    #[test]
    fn float64_at_utm_scale_is_centred_and_moved_points_get_the_f64_displacement() {
        // A 60 m patch of ground at UTM coordinates, with digits f32 cannot hold there.
        let mut pts: Vec<[f64; 3]> = (0..200)
            .map(|i| {
                let (u, v) = ((i % 20) as f64 * 3.0, (i / 20) as f64 * 6.0);
                [
                    500_123.456_789 + u + 1e-4 * i as f64,
                    5_000_987.654_321 + v,
                    231.012_345 + 0.01 * (i % 7) as f64,
                ]
            })
            .collect();
        pts[5] = [f64::NAN, 0.0, 0.0];
        pts[6] = [0.0; 3]; // a zero-range no-return
        let f = float64_frame(&pts);
        // Rounding to f32 in place loses up to a quarter metre here.
        let rounded = f.xyz().unwrap();
        let lost = (rounded[0][1] as f64 - pts[0][1]).abs();
        assert!(
            lost > 0.01,
            "f32 at y≈5e6 should lose centimetres, lost {lost}"
        );

        let pos = f.positions().unwrap();
        assert_eq!((pos.nonfinite, &pos.no_return[..]), (1, &[6u32][..]));
        // Centred on the bounding box of the returns (the NaN and the zero excluded).
        assert!((pos.origin[0] - (500_123.456_789 + 28.5 + 0.00995)).abs() < 1e-6);
        assert!((pos.origin[1] - (5_000_987.654_321 + 27.0)).abs() < 1e-6);
        for (i, (p, q)) in pts.iter().zip(&pos.xyz).enumerate() {
            if i == 5 || i == 6 {
                continue;
            }
            for a in 0..3 {
                let back = pos.origin[a] + q[a] as f64;
                assert!(
                    (back - p[a]).abs() < 1e-5,
                    "point {i} axis {a}: {back} vs {}",
                    p[a]
                );
            }
        }

        // A method moved every third point by a few centimetres (in f32, relative).
        let delta = [0.0123f32, -0.0456, 0.0789];
        let mut after = pos.xyz.clone();
        for (i, q) in after.iter_mut().enumerate() {
            if i % 3 == 0 && i != 6 {
                for a in 0..3 {
                    q[a] += delta[a];
                }
            }
        }
        let mut g = f.clone();
        let moved = g.write_moved(&pos, &after).unwrap();
        assert_eq!(moved, (0..200).filter(|i| i % 3 == 0 && *i != 6).count());
        let l = g.xyz_layout().unwrap();
        let stored: Vec<[f64; 3]> = (0..g.len()).map(|i| g.point_f64(i, &l)).collect();
        for i in 0..f.len() {
            let (r0, r1) = (i * 32, (i + 1) * 32);
            // Every non-xyz byte survives; unmoved points are bit-identical.
            assert_eq!(g.data[r0 + 24..r1], f.data[r0 + 24..r1], "point {i}");
            if i % 3 != 0 || i == 6 {
                assert_eq!(g.data[r0..r1], f.data[r0..r1], "unmoved point {i}");
                continue;
            }
            for a in 0..3 {
                // The displacement the method computed, to well under a millimetre.
                let want = after[i][a] as f64 - pos.xyz[i][a] as f64;
                let got = stored[i][a] - pts[i][a];
                assert!(
                    (got - want).abs() < 1e-6,
                    "point {i} axis {a}: {got} vs {want}"
                );
                assert!((got - delta[a] as f64).abs() < 1e-5, "point {i} axis {a}");
            }
        }
        // Mismatched lengths are refused.
        assert!(g.write_moved(&pos, &after[1..]).is_err());
    }

    #[test]
    fn float32_and_nearby_float64_frames_are_not_shifted() {
        let mut f = velodyne_like(8);
        f.data[0..12].fill(0); // point 0 at the origin: a no-return
        let pos = f.positions().unwrap();
        assert_eq!(pos.origin, [0.0; 3]);
        assert_eq!(pos.xyz, f.xyz().unwrap());
        assert_eq!((pos.nonfinite, &pos.no_return[..]), (0, &[0u32][..]));
        // A method result equal to the input rewrites nothing; a moved point is written as is.
        let mut g = f.clone();
        assert_eq!(g.write_moved(&pos, &pos.xyz).unwrap(), 0);
        assert_eq!(g.data, f.data);
        let mut after = pos.xyz.clone();
        after[3] = [9.5, -1.25, 0.5];
        assert_eq!(g.write_moved(&pos, &after).unwrap(), 1);
        assert_eq!(g.xyz().unwrap(), after);

        // A sensor-frame FLOAT64 cloud stays in place (its sensor at the origin).
        let near = float64_frame(&[[1000.0, -3.5, 0.25], [-2.0, 1023.9, 7.0]]);
        let pos = near.positions().unwrap();
        assert_eq!(pos.origin, [0.0; 3]);
        assert_eq!(pos.xyz, vec![[1000.0, -3.5, 0.25], [-2.0, 1023.9, 7.0]]);
    }

    #[test]
    fn big_endian_and_f64_positions() {
        let mut f = velodyne_like(4);
        f.is_bigendian = true;
        for i in 0..f.len() {
            let r = f.record(i);
            for k in 0..3 {
                f.data[r + 4 * k..r + 4 * k + 4].reverse();
            }
        }
        assert_eq!(f.xyz().unwrap()[1], [0.1, 2.0, -1.0]);
        let c = PointCloud::new(vec![[1.5, -2.0, 3.25]]);
        let mut g = Frame::from_cloud(&c, 0, 0, "").unwrap();
        // Re-describe as F64 xyz.
        g.fields = vec![
            PointField {
                name: "x".into(),
                offset: 0,
                datatype: Datatype::F64,
                count: 1,
            },
            PointField {
                name: "y".into(),
                offset: 8,
                datatype: Datatype::F64,
                count: 1,
            },
            PointField {
                name: "z".into(),
                offset: 16,
                datatype: Datatype::F64,
                count: 1,
            },
        ];
        g.point_step = 24;
        g.row_step = 24;
        g.data = [1.5f64, -2.0, 3.25]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(g.xyz().unwrap(), vec![[1.5, -2.0, 3.25]]);
    }
}
