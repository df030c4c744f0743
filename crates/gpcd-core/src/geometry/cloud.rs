//! The owned point-cloud type and unit-sphere normalisation.

use crate::error::{Error, Result};
use crate::geometry::Point3;

/// Values of one per-point attribute, one entry per point.
#[derive(Clone, Debug, PartialEq)]
pub enum AttributeData {
    U8(Vec<u8>),
    I8(Vec<i8>),
    U16(Vec<u16>),
    I16(Vec<i16>),
    U32(Vec<u32>),
    I32(Vec<i32>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl AttributeData {
    /// Number of points this column covers.
    pub fn len(&self) -> usize {
        match self {
            AttributeData::U8(v) => v.len(),
            AttributeData::I8(v) => v.len(),
            AttributeData::U16(v) => v.len(),
            AttributeData::I16(v) => v.len(),
            AttributeData::U32(v) => v.len(),
            AttributeData::I32(v) => v.len(),
            AttributeData::F32(v) => v.len(),
            AttributeData::F64(v) => v.len(),
        }
    }

    /// True when the column has no entries.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Value `i` widened to f64 (for text output and colouring).
    pub fn get_f64(&self, i: usize) -> f64 {
        match self {
            AttributeData::U8(v) => v[i] as f64,
            AttributeData::I8(v) => v[i] as f64,
            AttributeData::U16(v) => v[i] as f64,
            AttributeData::I16(v) => v[i] as f64,
            AttributeData::U32(v) => v[i] as f64,
            AttributeData::I32(v) => v[i] as f64,
            AttributeData::F32(v) => v[i] as f64,
            AttributeData::F64(v) => v[i],
        }
    }

    /// A new column holding the entries at `indices`, in that order.
    pub fn select(&self, indices: &[usize]) -> AttributeData {
        fn pick<T: Copy>(v: &[T], idx: &[usize]) -> Vec<T> {
            idx.iter().map(|&i| v[i]).collect()
        }
        match self {
            AttributeData::U8(v) => AttributeData::U8(pick(v, indices)),
            AttributeData::I8(v) => AttributeData::I8(pick(v, indices)),
            AttributeData::U16(v) => AttributeData::U16(pick(v, indices)),
            AttributeData::I16(v) => AttributeData::I16(pick(v, indices)),
            AttributeData::U32(v) => AttributeData::U32(pick(v, indices)),
            AttributeData::I32(v) => AttributeData::I32(pick(v, indices)),
            AttributeData::F32(v) => AttributeData::F32(pick(v, indices)),
            AttributeData::F64(v) => AttributeData::F64(pick(v, indices)),
        }
    }
}

/// A named per-point attribute (intensity, ring, time, normal_x, …).
#[derive(Clone, Debug, PartialEq)]
pub struct Attribute {
    pub name: String,
    pub data: AttributeData,
}

/// An owned point cloud: contiguous f32 xyz plus optional named per-point attributes.
///
/// Invariant (checked by [`PointCloud::with_attribute`] and [`PointCloud::validate_attributes`]):
/// every attribute column has exactly `xyz.len()` entries.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// Positions, one `[x, y, z]` per point, in the cloud's own frame and unit.
    pub xyz: Vec<Point3>,
    /// Extra per-point columns, in file order.
    pub attributes: Vec<Attribute>,
    /// `(rows, columns)` of an organised cloud (a depth image or an organised LiDAR frame,
    /// row-major, `rows × columns == len()`, NaN where there is no return); `None` for an
    /// unorganised one. Writers that can keep it (PCD) do.
    pub organised: Option<(u32, u32)>,
}

impl PointCloud {
    /// A cloud with positions only.
    pub fn new(xyz: Vec<Point3>) -> Self {
        PointCloud {
            xyz,
            attributes: Vec::new(),
            organised: None,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// Adds an attribute column; fails when its length differs from the point count.
    pub fn with_attribute(mut self, name: impl Into<String>, data: AttributeData) -> Result<Self> {
        let name = name.into();
        if data.len() != self.xyz.len() {
            return Err(Error::Mismatch(format!(
                "attribute {name:?} has {} values for {} points",
                data.len(),
                self.xyz.len()
            )));
        }
        self.attributes.push(Attribute { name, data });
        Ok(self)
    }

    /// The attribute called `name`, if any.
    pub fn attribute(&self, name: &str) -> Option<&AttributeData> {
        self.attributes
            .iter()
            .find(|a| a.name == name)
            .map(|a| &a.data)
    }

    /// Checks that every attribute column has one entry per point.
    pub fn validate_attributes(&self) -> Result<()> {
        for a in &self.attributes {
            if a.data.len() != self.xyz.len() {
                return Err(Error::Mismatch(format!(
                    "attribute {:?} has {} values for {} points",
                    a.name,
                    a.data.len(),
                    self.xyz.len()
                )));
            }
        }
        Ok(())
    }

    /// Fails with a one-line error when the cloud is empty or holds NaN/inf; `what` names the
    /// cloud in the message ("prediction", "input.xyz", …).
    pub fn check_finite_nonempty(&self, what: &str) -> Result<()> {
        check_points(&self.xyz, what)
    }

    /// A new cloud with the points (and attributes) at `indices`, in that order.
    pub fn select(&self, indices: &[usize]) -> PointCloud {
        PointCloud {
            xyz: indices.iter().map(|&i| self.xyz[i]).collect(),
            attributes: self
                .attributes
                .iter()
                .map(|a| Attribute {
                    name: a.name.clone(),
                    data: a.data.select(indices),
                })
                .collect(),
            organised: None,
        }
    }
}

/// Fails when `points` is empty or holds a non-finite coordinate.
pub fn check_points(points: &[Point3], what: &str) -> Result<()> {
    if points.is_empty() {
        return Err(Error::Empty {
            what: what.to_string(),
        });
    }
    if let Some(index) = points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
        return Err(Error::NonFinite {
            what: what.to_string(),
            index,
        });
    }
    Ok(())
}

/// A similarity transform `p ↦ (p − center) / scale`, computed in f64.
///
/// [`Normalization::unit_sphere`] is the convention of the metrics and of both backbones:
/// centre = (max + min) / 2 per axis of the reference, scale = max ‖v − centre‖.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalization {
    /// Subtracted first, in the cloud's own unit.
    pub center: [f64; 3],
    /// Divided by second (cloud units per normalised unit), > 0.
    pub scale: f64,
}

/// Centre of the axis-aligned bounding box of `points` (same frame and units as the points);
/// the origin for an empty slice.
pub fn bbox_centre(points: &[Point3]) -> [f64; 3] {
    if points.is_empty() {
        return [0.0; 3];
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a] as f64);
            hi[a] = hi[a].max(p[a] as f64);
        }
    }
    [
        (hi[0] + lo[0]) / 2.0,
        (hi[1] + lo[1]) / 2.0,
        (hi[2] + lo[2]) / 2.0,
    ]
}

impl Normalization {
    /// The identity transform.
    pub const IDENTITY: Normalization = Normalization {
        center: [0.0; 3],
        scale: 1.0,
    };

    /// The unit-sphere normalisation of `reference` (bounding-box centre, max norm).
    ///
    /// A single point (or all points equal) gets scale 1 so the transform stays invertible.
    pub fn unit_sphere(reference: &[Point3]) -> Result<Self> {
        check_points(reference, "reference cloud")?;
        let center = bbox_centre(reference);
        let scale = reference
            .iter()
            .map(|p| {
                let d = [
                    p[0] as f64 - center[0],
                    p[1] as f64 - center[1],
                    p[2] as f64 - center[2],
                ];
                (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
            })
            .fold(0.0f64, f64::max);
        let scale = if scale > 0.0 { scale } else { 1.0 };
        Ok(Normalization { center, scale })
    }

    /// Maps one point into the normalised frame.
    #[inline]
    pub fn forward(&self, p: Point3) -> Point3 {
        [
            ((p[0] as f64 - self.center[0]) / self.scale) as f32,
            ((p[1] as f64 - self.center[1]) / self.scale) as f32,
            ((p[2] as f64 - self.center[2]) / self.scale) as f32,
        ]
    }

    /// Maps one normalised point back into the original frame.
    #[inline]
    pub fn inverse(&self, p: Point3) -> Point3 {
        [
            (p[0] as f64 * self.scale + self.center[0]) as f32,
            (p[1] as f64 * self.scale + self.center[1]) as f32,
            (p[2] as f64 * self.scale + self.center[2]) as f32,
        ]
    }

    /// Normalises `points` in place.
    pub fn apply(&self, points: &mut [Point3]) {
        for p in points {
            *p = self.forward(*p);
        }
    }

    /// Undoes [`Normalization::apply`] in place.
    pub fn invert(&self, points: &mut [Point3]) {
        for p in points {
            *p = self.inverse(*p);
        }
    }

    /// A normalised copy of `points`.
    pub fn applied(&self, points: &[Point3]) -> Vec<Point3> {
        points.iter().map(|&p| self.forward(p)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_sphere_roundtrip_and_max_norm_is_one() {
        let pts = vec![
            [1.0, 2.0, 3.0],
            [3.0, 2.0, 1.0],
            [2.0, 5.0, 2.0],
            [0.0, 0.0, 0.0],
        ];
        let n = Normalization::unit_sphere(&pts).unwrap();
        assert_eq!(n.center, [1.5, 2.5, 1.5]);
        let q = n.applied(&pts);
        let maxn = q
            .iter()
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .fold(0.0f32, f32::max);
        assert!((maxn - 1.0).abs() < 1e-6);
        let mut back = q.clone();
        n.invert(&mut back);
        for (a, b) in back.iter().zip(&pts) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn empty_and_nan_are_errors() {
        assert!(matches!(
            Normalization::unit_sphere(&[]),
            Err(Error::Empty { .. })
        ));
        let e = Normalization::unit_sphere(&[[0.0, f32::NAN, 0.0]]).unwrap_err();
        assert!(matches!(e, Error::NonFinite { index: 0, .. }));
    }

    #[test]
    fn attribute_length_is_checked() {
        let c = PointCloud::new(vec![[0.0; 3]; 3]);
        assert!(
            c.clone()
                .with_attribute("i", AttributeData::U8(vec![1, 2]))
                .is_err()
        );
        let c = c
            .with_attribute("i", AttributeData::U8(vec![1, 2, 3]))
            .unwrap();
        let s = c.select(&[2, 0]);
        assert_eq!(s.attribute("i"), Some(&AttributeData::U8(vec![3, 1])));
    }
}
