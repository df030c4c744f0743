//! Small mesh builders for scene assembly: quads, tessellated rectangles, cylinders and
//! transformed copies of gpcd's procedural primitives. World frame: Z up, metres.

use crate::pose::Pose;
use gpcd_core::geometry::{Point3, TriMesh};

/// A mesh under construction (vertices and faces appended in place).
#[derive(Default)]
pub struct MeshBuf {
    /// The mesh built so far.
    pub mesh: TriMesh,
}

impl MeshBuf {
    /// Appends the quad `a b c d` (counter-clockwise seen from the side its normal points to).
    pub fn quad(&mut self, a: Point3, b: Point3, c: Point3, d: Point3) {
        let v = &mut self.mesh.vertices;
        let base = v.len() as u32;
        v.extend([a, b, c, d]);
        self.mesh
            .faces
            .extend([[base, base + 1, base + 2], [base, base + 2, base + 3]]);
    }

    /// Appends a horizontal rectangle `[x0, x1] × [y0, y1]` at height `z`, split into cells of
    /// at most `cell` metres, facing up (`up = true`) or down.
    pub fn grid(&mut self, x0: f32, x1: f32, y0: f32, y1: f32, z: f32, cell: f32, up: bool) {
        self.grid_fn(x0, x1, y0, y1, cell, up, |_, _| z);
    }

    /// [`MeshBuf::grid`] with the height of each vertex given by `z(x, y)`.
    pub fn grid_fn(
        &mut self,
        x0: f32,
        x1: f32,
        y0: f32,
        y1: f32,
        cell: f32,
        up: bool,
        z: impl Fn(f32, f32) -> f32,
    ) {
        let nx = (((x1 - x0) / cell).ceil() as u32).max(1);
        let ny = (((y1 - y0) / cell).ceil() as u32).max(1);
        let base = self.mesh.vertices.len() as u32;
        for j in 0..=ny {
            for i in 0..=nx {
                let x = x0 + (x1 - x0) * i as f32 / nx as f32;
                let y = y0 + (y1 - y0) * j as f32 / ny as f32;
                self.mesh.vertices.push([x, y, z(x, y)]);
            }
        }
        for j in 0..ny {
            for i in 0..nx {
                let a = base + j * (nx + 1) + i;
                let (b, c, d) = (a + 1, a + nx + 2, a + nx + 1);
                if up {
                    self.mesh.faces.extend([[a, b, c], [a, c, d]]);
                } else {
                    self.mesh.faces.extend([[a, c, b], [a, d, c]]);
                }
            }
        }
    }

    /// Appends `m` transformed by `scale` (per axis, applied first) then `pose`.
    pub fn add(&mut self, m: &TriMesh, scale: [f32; 3], pose: &Pose) {
        self.mesh.append(&transformed(m, scale, pose));
    }

    /// Takes the mesh out.
    pub fn finish(self) -> TriMesh {
        self.mesh
    }
}

/// `m` scaled per axis and then moved by `pose`.
pub fn transformed(m: &TriMesh, scale: [f32; 3], pose: &Pose) -> TriMesh {
    let vertices = m
        .vertices
        .iter()
        .map(|p| pose.apply_f32([p[0] * scale[0], p[1] * scale[1], p[2] * scale[2]]))
        .collect();
    TriMesh {
        vertices,
        faces: m.faces.clone(),
    }
}

/// A closed cylinder around the z axis from z = 0 to z = `height`, `segments` sides.
pub fn cylinder(radius: f32, height: f32, segments: u32) -> TriMesh {
    let n = segments.max(3);
    let mut v = Vec::with_capacity(2 * n as usize + 2);
    for i in 0..n {
        let a = i as f32 / n as f32 * std::f32::consts::TAU;
        let (s, c) = a.sin_cos();
        v.push([radius * c, radius * s, 0.0]);
        v.push([radius * c, radius * s, height]);
    }
    let bottom = v.len() as u32;
    v.push([0.0, 0.0, 0.0]);
    v.push([0.0, 0.0, height]);
    let top = bottom + 1;
    let mut f = Vec::with_capacity(4 * n as usize);
    for i in 0..n {
        let j = (i + 1) % n;
        let (a0, a1, b0, b1) = (2 * i, 2 * i + 1, 2 * j, 2 * j + 1);
        f.push([a0, b0, b1]);
        f.push([a0, b1, a1]);
        f.push([bottom, b0, a0]);
        f.push([top, a1, b1]);
    }
    TriMesh {
        vertices: v,
        faces: f,
    }
}

/// An axis-aligned box spanning `lo`..`hi` (12 triangles, outward normals).
pub fn aabb(lo: Point3, hi: Point3) -> TriMesh {
    let h = [
        (hi[0] - lo[0]) / 2.0,
        (hi[1] - lo[1]) / 2.0,
        (hi[2] - lo[2]) / 2.0,
    ];
    let c = [
        (hi[0] + lo[0]) as f64 / 2.0,
        (hi[1] + lo[1]) as f64 / 2.0,
        (hi[2] + lo[2]) as f64 / 2.0,
    ];
    let b = gpcd_core::geometry::primitives::cuboid(h);
    transformed(&b, [1.0; 3], &Pose::from_ypr(0.0, 0.0, 0.0, c))
}

/// A box with a narrower top: bottom `lo`..`hi` in x/y, the top face inset by `inset` metres
/// on every side (a car cabin).
pub fn tapered_box(lo: Point3, hi: Point3, inset: f32) -> TriMesh {
    let mut m = aabb(lo, hi);
    let (cx, cy) = ((lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0);
    for p in &mut m.vertices {
        if p[2] >= hi[2] {
            p[0] += if p[0] > cx { -inset } else { inset };
            p[1] += if p[1] > cy { -inset } else { inset };
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cylinder_area_and_grid_count() {
        let c = cylinder(0.5, 2.0, 256);
        let expect = 2.0 * std::f64::consts::PI * 0.5 * 2.0 + 2.0 * std::f64::consts::PI * 0.25;
        assert!((c.area() - expect).abs() / expect < 1e-3, "{}", c.area());
        for f in 0..c.faces.len() {
            let n = c.face_normal(f);
            let [a, b, d] = c.triangle(f);
            let m = [(a[0] + b[0] + d[0]) / 3.0, (a[1] + b[1] + d[1]) / 3.0];
            let z = (a[2] + b[2] + d[2]) / 3.0 - 1.0;
            // Outward: radial on the side, ±z on the caps.
            assert!(n[0] * m[0] + n[1] * m[1] + n[2] * z > 0.0);
        }
        let mut g = MeshBuf::default();
        g.grid(0.0, 10.0, 0.0, 3.0, 0.0, 1.0, true);
        assert_eq!(g.mesh.faces.len(), 2 * 10 * 3);
        assert!((g.mesh.area() - 30.0).abs() < 1e-4);
        assert!(g.mesh.face_normal(0)[2] > 0.99);
    }
}
