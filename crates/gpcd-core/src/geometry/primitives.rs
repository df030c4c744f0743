//! Procedural meshes for tests, demos and scene building: icosphere, torus, box, plane.
//! All are closed (except the plane), outward-facing, centred at the origin, in unit sizes.

use crate::geometry::{Point3, TriMesh};
use std::collections::HashMap;

/// An icosphere of radius `radius`: the icosahedron subdivided `subdivisions` times
/// (20·4^s faces), vertices projected onto the sphere.
pub fn icosphere(radius: f32, subdivisions: u32) -> TriMesh {
    let t = (1.0 + 5.0f32.sqrt()) / 2.0;
    let mut v: Vec<Point3> = vec![
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ];
    let mut f: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut mid: HashMap<(u32, u32), u32> = HashMap::new();
        let mut nf = Vec::with_capacity(f.len() * 4);
        let mut midpoint = |a: u32, b: u32, v: &mut Vec<Point3>| -> u32 {
            let key = (a.min(b), a.max(b));
            *mid.entry(key).or_insert_with(|| {
                let (p, q) = (v[a as usize], v[b as usize]);
                v.push([
                    (p[0] + q[0]) / 2.0,
                    (p[1] + q[1]) / 2.0,
                    (p[2] + q[2]) / 2.0,
                ]);
                (v.len() - 1) as u32
            })
        };
        for [a, b, c] in f {
            let ab = midpoint(a, b, &mut v);
            let bc = midpoint(b, c, &mut v);
            let ca = midpoint(c, a, &mut v);
            nf.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = nf;
    }
    for p in &mut v {
        let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        *p = [p[0] / n * radius, p[1] / n * radius, p[2] / n * radius];
    }
    TriMesh {
        vertices: v,
        faces: f,
    }
}

/// A torus around the z axis: tube centre radius `major`, tube radius `minor`,
/// `nu` segments around the axis and `nv` around the tube.
pub fn torus(major: f32, minor: f32, nu: u32, nv: u32) -> TriMesh {
    let (nu, nv) = (nu.max(3), nv.max(3));
    let mut v = Vec::with_capacity((nu * nv) as usize);
    for i in 0..nu {
        let u = i as f32 / nu as f32 * std::f32::consts::TAU;
        for j in 0..nv {
            let w = j as f32 / nv as f32 * std::f32::consts::TAU;
            let r = major + minor * w.cos();
            v.push([r * u.cos(), r * u.sin(), minor * w.sin()]);
        }
    }
    let mut f = Vec::with_capacity((2 * nu * nv) as usize);
    for i in 0..nu {
        for j in 0..nv {
            let a = i * nv + j;
            let b = ((i + 1) % nu) * nv + j;
            let c = ((i + 1) % nu) * nv + (j + 1) % nv;
            let d = i * nv + (j + 1) % nv;
            f.push([a, b, c]);
            f.push([a, c, d]);
        }
    }
    TriMesh {
        vertices: v,
        faces: f,
    }
}

/// An axis-aligned box with half-extents `h`, 12 triangles.
pub fn cuboid(h: Point3) -> TriMesh {
    let mut v = Vec::with_capacity(8);
    for i in 0..8u32 {
        v.push([
            if i & 1 == 0 { -h[0] } else { h[0] },
            if i & 2 == 0 { -h[1] } else { h[1] },
            if i & 4 == 0 { -h[2] } else { h[2] },
        ]);
    }
    let f = vec![
        [0, 2, 3],
        [0, 3, 1], // z-
        [4, 5, 7],
        [4, 7, 6], // z+
        [0, 1, 5],
        [0, 5, 4], // y-
        [2, 6, 7],
        [2, 7, 3], // y+
        [0, 4, 6],
        [0, 6, 2], // x-
        [1, 3, 7],
        [1, 7, 5], // x+
    ];
    TriMesh {
        vertices: v,
        faces: f,
    }
}

/// A square in the z = 0 plane, side `size`, split into `n`×`n` quads (2n² triangles), normal +z.
pub fn plane(size: f32, n: u32) -> TriMesh {
    let n = n.max(1);
    let mut v = Vec::with_capacity(((n + 1) * (n + 1)) as usize);
    for i in 0..=n {
        for j in 0..=n {
            v.push([
                (j as f32 / n as f32 - 0.5) * size,
                (i as f32 / n as f32 - 0.5) * size,
                0.0,
            ]);
        }
    }
    let mut f = Vec::with_capacity((2 * n * n) as usize);
    for i in 0..n {
        for j in 0..n {
            let a = i * (n + 1) + j;
            let b = a + 1;
            let c = a + n + 2;
            let d = a + n + 1;
            f.push([a, b, c]);
            f.push([a, c, d]);
        }
    }
    TriMesh {
        vertices: v,
        faces: f,
    }
}

/// A deterministic noisy test cloud: `n` points on a torus (R = 1, r = 0.4) with 2 %
/// Gaussian noise (of the bounding-sphere radius).
pub fn noisy_torus(n: usize, seed: u64) -> Vec<Point3> {
    let mut r = crate::util::Rng::new(seed);
    (0..n)
        .map(|_| {
            // Area-uniform on the torus by rejection on the tube angle.
            let (u, v) = loop {
                let u = r.range(0.0, std::f64::consts::TAU);
                let v = r.range(0.0, std::f64::consts::TAU);
                if r.uniform() < (1.0 + 0.4 * v.cos()) / 1.4 {
                    break (u, v);
                }
            };
            let rad = 1.0 + 0.4 * v.cos();
            let p = [rad * u.cos(), rad * u.sin(), 0.4 * v.sin()];
            let s = 0.02 * 1.4;
            [
                (p[0] + s * r.normal()) as f32,
                (p[1] + s * r.normal()) as f32,
                (p[2] + s * r.normal()) as f32,
            ]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn noisy_torus_is_deterministic_and_on_the_torus() {
        let a = noisy_torus(2000, 3);
        assert_eq!(a, noisy_torus(2000, 3));
        // Distance to the tube centre circle ≈ 0.4 ± noise.
        let mean: f64 = a
            .iter()
            .map(|p| {
                let rho = ((p[0] * p[0] + p[1] * p[1]) as f64).sqrt();
                ((rho - 1.0).powi(2) + (p[2] as f64).powi(2)).sqrt()
            })
            .sum::<f64>()
            / a.len() as f64;
        assert!((mean - 0.4).abs() < 0.01, "{mean}");
    }

    use super::*;

    #[test]
    fn areas_match_closed_forms() {
        let s = icosphere(1.0, 4);
        assert_eq!(s.faces.len(), 20 * 256);
        let a = s.area();
        assert!((a - 4.0 * std::f64::consts::PI).abs() / a < 0.01, "{a}");
        let t = torus(1.0, 0.25, 128, 64);
        let ta = 4.0 * std::f64::consts::PI.powi(2) * 1.0 * 0.25;
        assert!((t.area() - ta).abs() / ta < 0.01);
        assert!((cuboid([1.0, 2.0, 3.0]).area() - 8.0 * (2.0 + 6.0 + 3.0)).abs() < 1e-4);
        assert!((plane(2.0, 7).area() - 4.0).abs() < 1e-5);
    }

    #[test]
    fn normals_point_outwards() {
        for mesh in [
            icosphere(1.0, 2),
            torus(1.0, 0.3, 32, 16),
            cuboid([1.0, 1.0, 1.0]),
        ] {
            for f in 0..mesh.faces.len() {
                let n = mesh.face_normal(f);
                let [a, b, c] = mesh.triangle(f);
                let centre = [
                    (a[0] + b[0] + c[0]) / 3.0,
                    (a[1] + b[1] + c[1]) / 3.0,
                    (a[2] + b[2] + c[2]) / 3.0,
                ];
                // For the torus the outward direction is away from the tube centre circle.
                let r = (centre[0] * centre[0] + centre[1] * centre[1]).sqrt();
                let out = if mesh.faces.len() == 2 * 32 * 16 {
                    [
                        centre[0] - centre[0] / r,
                        centre[1] - centre[1] / r,
                        centre[2],
                    ]
                } else {
                    centre
                };
                assert!(n[0] * out[0] + n[1] * out[1] + n[2] * out[2] > 0.0);
            }
        }
    }
}
