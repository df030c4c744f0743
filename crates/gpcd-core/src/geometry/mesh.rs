//! Indexed triangle meshes.

use crate::error::{Error, Result};
use crate::geometry::{Normalization, Point3, cross, sub};

/// A triangle mesh: f32 vertex positions and triangles as vertex-index triples.
///
/// Polygons read from files are fan-triangulated by the readers.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions in the mesh's own frame and unit.
    pub vertices: Vec<Point3>,
    /// Triangles, counter-clockwise as stored in the file.
    pub faces: Vec<[u32; 3]>,
}

impl TriMesh {
    /// A mesh from parts; fails when a face names a vertex that does not exist.
    pub fn new(vertices: Vec<Point3>, faces: Vec<[u32; 3]>) -> Result<Self> {
        let n = vertices.len() as u64;
        if let Some((fi, f)) = faces
            .iter()
            .enumerate()
            .find(|(_, f)| f.iter().any(|&v| v as u64 >= n))
        {
            return Err(Error::Mismatch(format!(
                "face {fi} refers to vertex {:?} but the mesh has {n} vertices",
                f
            )));
        }
        Ok(TriMesh { vertices, faces })
    }

    /// Fails with a one-line error unless the mesh has at least one face, every face names
    /// existing vertices and every vertex is finite; `what` names the mesh in the message.
    pub fn check(&self, what: &str) -> Result<()> {
        if self.faces.is_empty() {
            return Err(Error::Empty {
                what: format!("{what} (no faces)"),
            });
        }
        let n = self.vertices.len();
        if let Some((fi, f)) = self
            .faces
            .iter()
            .enumerate()
            .find(|(_, f)| f.iter().any(|&v| v as usize >= n))
        {
            return Err(Error::Mismatch(format!(
                "{what}: face {fi} refers to vertex {f:?} but the mesh has {n} vertices"
            )));
        }
        if let Some(index) = self
            .vertices
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(Error::NonFinite {
                what: format!("{what} vertices"),
                index,
            });
        }
        Ok(())
    }

    /// The three corners of face `f`.
    #[inline]
    pub fn triangle(&self, f: usize) -> [Point3; 3] {
        let [a, b, c] = self.faces[f];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// Area of face `f`.
    pub fn face_area(&self, f: usize) -> f32 {
        let [a, b, c] = self.triangle(f);
        let n = cross(sub(b, a), sub(c, a));
        0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.faces.len())
            .map(|f| self.face_area(f) as f64)
            .sum()
    }

    /// Unit normal of face `f` (zero for a degenerate face).
    pub fn face_normal(&self, f: usize) -> Point3 {
        let [a, b, c] = self.triangle(f);
        let n = cross(sub(b, a), sub(c, a));
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if l > 0.0 {
            [n[0] / l, n[1] / l, n[2] / l]
        } else {
            [0.0; 3]
        }
    }

    /// The unit-sphere normalisation of the vertices (the P2M convention).
    pub fn unit_sphere(&self) -> Result<Normalization> {
        Normalization::unit_sphere(&self.vertices)
    }

    /// A copy with `t` applied to every vertex.
    pub fn transformed(&self, t: &Normalization) -> TriMesh {
        TriMesh {
            vertices: t.applied(&self.vertices),
            faces: self.faces.clone(),
        }
    }

    /// Appends `other`, re-indexing its faces.
    pub fn append(&mut self, other: &TriMesh) {
        let base = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.faces.extend(
            other
                .faces
                .iter()
                .map(|f| [f[0] + base, f[1] + base, f[2] + base]),
        );
    }
}
