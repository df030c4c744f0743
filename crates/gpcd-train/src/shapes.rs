//! Procedural training shapes: implicit functions polygonised by marching tetrahedra.
//!
//! Families (issue 6): smooth blobs (metaballs), CSG of primitives with sharp edges,
//! extruded star polygons (sharp prisms), thin plates and shells, tubes along closed curves,
//! high-genus solids (perforated plates, rod lattices, linked tori) and superquadrics. Each
//! shape is a pure function of `(family, seed)` and fits in the cube [−1, 1]³.
//!
//! Polygonisation: the implicit `f` (negative inside) is sampled on a regular grid; every
//! cell is split into six tetrahedra around its main diagonal (Freudenthal/Kuhn), and each
//! tetrahedron contributes 0, 1 or 2 triangles with vertices interpolated linearly on its
//! sign-changing edges. Vertices on a grid edge are shared, so the mesh is watertight where
//! the grid resolves the surface. Sharp CSG edges come out bevelled at the grid scale
//! (1/64–1/80 of the box), below the training noise levels.

use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::{Point3, TriMesh};
use gpcd_core::util::Rng;
use rayon::prelude::*;
use std::collections::HashMap;

/// The shape families.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// Smooth metaballs.
    Blob,
    /// Boolean combinations of boxes, spheres, cylinders, tori (sharp edges).
    Csg,
    /// Extruded star polygons (sharp edges and corners).
    Prism,
    /// Thin plates and curved shells.
    Thin,
    /// Tubes along closed curves (knots, Lissajous loops).
    Tube,
    /// High genus: perforated plates, rod lattices, chains of tori.
    Genus,
    /// Superquadrics.
    Superquadric,
    /// Furniture-like frames: plates on thin rod legs with rungs and back rails, ladders,
    /// boxes with rod handles (parts 1.5–4.5 % of the shape's size across).
    Frame,
}

impl Family {
    /// Every family: [`Family::DEFAULT_SET`], then [`Family::Frame`].
    pub const ALL: [Family; 8] = {
        let mut all = [Family::Frame; 8];
        let mut i = 0;
        while i < Self::DEFAULT_SET.len() {
            all[i] = Self::DEFAULT_SET[i];
            i += 1;
        }
        all
    };

    /// The families a data config cycles through by default, in generation order (the
    /// first seven; [`Family::Frame`] came later and is opt-in, so the default training
    /// sets — and the shipped weights' commands — are unchanged).
    pub const DEFAULT_SET: [Family; 7] = [
        Family::Blob,
        Family::Csg,
        Family::Prism,
        Family::Thin,
        Family::Tube,
        Family::Genus,
        Family::Superquadric,
    ];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Family::Blob => "blob",
            Family::Csg => "csg",
            Family::Prism => "prism",
            Family::Thin => "thin",
            Family::Tube => "tube",
            Family::Genus => "genus",
            Family::Superquadric => "superquadric",
            Family::Frame => "frame",
        }
    }
}

type Sdf = Box<dyn Fn(Point3) -> f32 + Send + Sync>;

fn len(v: Point3) -> f32 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn sub(a: Point3, b: Point3) -> Point3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// A rotation (row-major 3×3) applied as `R·p`.
type Rot = [[f32; 3]; 3];

fn apply(r: &Rot, p: Point3) -> Point3 {
    [
        r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2],
        r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2],
        r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2],
    ]
}

/// Local frame: `R` maps world offsets into the primitive's axes (`Rᵀ` of a random rotation).
fn local(r: &Rot, p: Point3, c: Point3) -> Point3 {
    apply(r, sub(p, c))
}

fn sd_box(q: Point3, h: Point3) -> f32 {
    let d = [q[0].abs() - h[0], q[1].abs() - h[1], q[2].abs() - h[2]];
    let outside = len([d[0].max(0.0), d[1].max(0.0), d[2].max(0.0)]);
    outside + d[0].max(d[1]).max(d[2]).min(0.0)
}

fn sd_cylinder_z(q: Point3, r: f32, h: f32) -> f32 {
    let dr = (q[0] * q[0] + q[1] * q[1]).sqrt() - r;
    let dz = q[2].abs() - h;
    len([dr.max(0.0), dz.max(0.0), 0.0]) + dr.max(dz).min(0.0)
}

fn sd_torus_z(q: Point3, big: f32, small: f32) -> f32 {
    let xy = (q[0] * q[0] + q[1] * q[1]).sqrt() - big;
    (xy * xy + q[2] * q[2]).sqrt() - small
}

fn sd_segment(p: Point3, a: Point3, b: Point3) -> f32 {
    let pa = sub(p, a);
    let ba = sub(b, a);
    let t = ((pa[0] * ba[0] + pa[1] * ba[1] + pa[2] * ba[2])
        / (ba[0] * ba[0] + ba[1] * ba[1] + ba[2] * ba[2]).max(1e-12))
    .clamp(0.0, 1.0);
    len([pa[0] - t * ba[0], pa[1] - t * ba[1], pa[2] - t * ba[2]])
}

fn rand_rot(rng: &mut Rng) -> Rot {
    gpcd_core::geometry::random_rotation(rng)
}

fn rand_in(rng: &mut Rng, lo: f32, hi: f32) -> f32 {
    rng.range(lo as f64, hi as f64) as f32
}

fn rand_point(rng: &mut Rng, s: f32) -> Point3 {
    [
        rand_in(rng, -s, s),
        rand_in(rng, -s, s),
        rand_in(rng, -s, s),
    ]
}

/// A random primitive SDF of "size" about `s`, centred within `spread` of the origin.
fn rand_primitive(rng: &mut Rng, s: f32, spread: f32) -> Sdf {
    let c = rand_point(rng, spread);
    let r = rand_rot(rng);
    match rng.below(4) {
        0 => {
            let h = [
                rand_in(rng, 0.4, 1.0) * s,
                rand_in(rng, 0.4, 1.0) * s,
                rand_in(rng, 0.4, 1.0) * s,
            ];
            Box::new(move |p| sd_box(local(&r, p, c), h))
        }
        1 => {
            let rad = rand_in(rng, 0.5, 1.0) * s;
            Box::new(move |p| len(sub(p, c)) - rad)
        }
        2 => {
            let (rad, h) = (rand_in(rng, 0.3, 0.7) * s, rand_in(rng, 0.5, 1.0) * s);
            Box::new(move |p| sd_cylinder_z(local(&r, p, c), rad, h))
        }
        _ => {
            let big = rand_in(rng, 0.5, 0.9) * s;
            let small = rand_in(rng, 0.15, 0.35) * s;
            Box::new(move |p| sd_torus_z(local(&r, p, c), big, small))
        }
    }
}

fn union(a: Sdf, b: Sdf) -> Sdf {
    Box::new(move |p| a(p).min(b(p)))
}

fn difference(a: Sdf, b: Sdf) -> Sdf {
    Box::new(move |p| a(p).max(-b(p)))
}

fn intersection(a: Sdf, b: Sdf) -> Sdf {
    Box::new(move |p| a(p).max(b(p)))
}

/// The implicit function of shape `seed` of `family`, and the grid resolution it needs.
fn implicit(family: Family, seed: u64) -> (Sdf, usize) {
    let mut rng = Rng::stream(seed, family as u64);
    let rng = &mut rng;
    match family {
        Family::Blob => blob(rng),
        Family::Csg => csg(rng),
        Family::Prism => prism(rng),
        Family::Thin => thin(rng),
        Family::Tube => tube(rng),
        Family::Genus => genus(rng),
        Family::Frame => frame(rng),
        Family::Superquadric => superquadric(rng),
    }
}

/// The blob family's signed distance and grid resolution.
fn blob(rng: &mut Rng) -> (Sdf, usize) {
    let n = 3 + rng.below(6);
    let balls: Vec<(Point3, f32, f32)> = (0..n)
        .map(|_| {
            (
                rand_point(rng, 0.45),
                rand_in(rng, 0.2, 0.45),
                rand_in(rng, 0.6, 1.2),
            )
        })
        .collect();
    let thr = rand_in(rng, 0.35, 0.6);
    (
        Box::new(move |p| {
            let s: f32 = balls
                .iter()
                .map(|(c, r, w)| {
                    let d = sub(p, *c);
                    w * (-(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) / (r * r)).exp()
                })
                .sum();
            thr - s
        }),
        96,
    )
}

/// The csg family's signed distance and grid resolution.
fn csg(rng: &mut Rng) -> (Sdf, usize) {
    let mut f = rand_primitive(rng, 0.55, 0.15);
    for _ in 0..2 + rng.below(3) {
        let g = rand_primitive(rng, 0.4, 0.4);
        f = match rng.below(5) {
            0 | 1 => union(f, g),
            2 | 3 => difference(f, g),
            _ => intersection(f, union(g, rand_primitive(rng, 0.6, 0.1))),
        };
    }
    (f, 128)
}

/// The prism family's signed distance and grid resolution.
fn prism(rng: &mut Rng) -> (Sdf, usize) {
    // Star polygon in xy, extruded along z, then rotated.
    let k = 3 + rng.below(6);
    let (r_out, r_in) = (rand_in(rng, 0.6, 0.8), rand_in(rng, 0.25, 0.55));
    let phase = rand_in(rng, 0.0, 6.3);
    let poly: Vec<[f32; 2]> = (0..2 * k)
        .map(|i| {
            let a = phase + i as f32 * std::f32::consts::PI / k as f32;
            let r = if i % 2 == 0 { r_out } else { r_in };
            [r * a.cos(), r * a.sin()]
        })
        .collect();
    let h = rand_in(rng, 0.1, 0.4);
    let rot = rand_rot(rng);
    (
        Box::new(move |p| {
            let q = apply(&rot, p);
            let d2 = sd_polygon(&poly, [q[0], q[1]]);
            let dz = q[2].abs() - h;
            len([d2.max(0.0), dz.max(0.0), 0.0]) + d2.max(dz).min(0.0)
        }),
        128,
    )
}

/// The thin family's signed distance and grid resolution.
fn thin(rng: &mut Rng) -> (Sdf, usize) {
    let rot = rand_rot(rng);
    let t = rand_in(rng, 0.025, 0.05);
    match rng.below(3) {
        0 => {
            let (a, b) = (rand_in(rng, 0.5, 0.8), rand_in(rng, 0.3, 0.8));
            (Box::new(move |p| sd_box(apply(&rot, p), [a, b, t])), 160)
        }
        1 => {
            // Spherical cap shell.
            let big = rand_in(rng, 0.6, 1.2);
            let cut = rand_in(rng, -0.3, 0.4);
            (
                Box::new(move |p| {
                    let q = apply(&rot, p);
                    let c = [0.0, 0.0, -big + 0.6];
                    let shell = (len(sub(q, c)) - big).abs() - t;
                    shell.max(cut - q[2]).max(len(q) - 0.95)
                }),
                160,
            )
        }
        _ => {
            // Bent plate: a sector of a cylindrical shell.
            let big = rand_in(rng, 0.5, 0.9);
            let half = rand_in(rng, 0.3, 0.7);
            let open = rand_in(rng, 0.3, 0.9);
            (
                Box::new(move |p| {
                    let q = apply(&rot, p);
                    let c = [q[0], q[1] + big - 0.3, q[2]];
                    let shell = ((c[0] * c[0] + c[1] * c[1]).sqrt() - big).abs() - t;
                    let ang = c[0].atan2(c[1]).abs() - open * big / big.max(1e-3);
                    shell.max(q[2].abs() - half).max(ang * big)
                }),
                160,
            )
        }
    }
}

/// The tube family's signed distance and grid resolution.
fn tube(rng: &mut Rng) -> (Sdf, usize) {
    let r = rand_in(rng, 0.05, 0.12);
    let kind = rng.below(3);
    let (p, q) = (2 + rng.below(2), 3 + rng.below(3));
    let coef: Vec<f32> = (0..9).map(|_| rand_in(rng, -0.3, 0.3)).collect();
    let n = 240;
    let curve: Vec<Point3> = (0..n)
        .map(|i| {
            let s = i as f32 / n as f32 * std::f32::consts::TAU;
            match kind {
                0 => {
                    // (p, q) torus knot.
                    let rr = 0.45 + 0.2 * (q as f32 * s).cos();
                    [
                        rr * (p as f32 * s).cos(),
                        rr * (p as f32 * s).sin(),
                        0.25 * (q as f32 * s).sin(),
                    ]
                }
                1 => [
                    0.7 * (s).sin(),
                    0.6 * (2.0 * s + coef[0]).sin(),
                    0.5 * (3.0 * s + coef[1]).sin(),
                ],
                _ => {
                    let mut v = [0.55 * s.cos(), 0.55 * s.sin(), 0.0];
                    for h in 0..3 {
                        let f = (h + 2) as f32 * s;
                        v[h] += coef[3 * h] * f.cos() + coef[3 * h + 1] * f.sin();
                    }
                    v
                }
            }
        })
        .collect();
    (
        Box::new(move |x| {
            let mut d = f32::INFINITY;
            for i in 0..curve.len() {
                let a = curve[i];
                let b = curve[(i + 1) % curve.len()];
                // Cheap reject: the segment is short, so its endpoint bounds it.
                let da = len(sub(x, a));
                if da - 0.05 > d {
                    continue;
                }
                d = d.min(sd_segment(x, a, b));
            }
            d - r
        }),
        112,
    )
}

/// The genus family's signed distance and grid resolution.
fn genus(rng: &mut Rng) -> (Sdf, usize) {
    let rot = rand_rot(rng);
    match rng.below(3) {
        0 => {
            // Perforated plate: a × b holes.
            let (a, b) = (2 + rng.below(3), 2 + rng.below(3));
            let t = rand_in(rng, 0.08, 0.15);
            let hole = rand_in(rng, 0.35, 0.7);
            (
                Box::new(move |p| {
                    let q = apply(&rot, p);
                    let plate = sd_box(q, [0.8, 0.8, t]);
                    let (sx, sy) = (1.6 / a as f32, 1.6 / b as f32);
                    let cx = ((q[0] + 0.8) / sx).floor().clamp(0.0, a as f32 - 1.0);
                    let cy = ((q[1] + 0.8) / sy).floor().clamp(0.0, b as f32 - 1.0);
                    let centre = [-0.8 + (cx + 0.5) * sx, -0.8 + (cy + 0.5) * sy];
                    let rh = 0.5 * hole * sx.min(sy);
                    let dh = ((q[0] - centre[0]).powi(2) + (q[1] - centre[1]).powi(2)).sqrt() - rh;
                    plate.max(-dh)
                }),
                128,
            )
        }
        1 => {
            // Rod lattice in a cube (genus grows with the grid).
            let m = 2 + rng.below(2);
            let rad = rand_in(rng, 0.05, 0.09);
            (
                Box::new(move |p| {
                    let q = apply(&rot, p);
                    let s = 1.2 / m as f32;
                    let snap = |v: f32| {
                        let c = ((v + 0.6) / s).round().clamp(0.0, m as f32);
                        -0.6 + c * s
                    };
                    let (gx, gy, gz) = (snap(q[0]), snap(q[1]), snap(q[2]));
                    let dx = ((q[1] - gy).powi(2) + (q[2] - gz).powi(2)).sqrt();
                    let dy = ((q[0] - gx).powi(2) + (q[2] - gz).powi(2)).sqrt();
                    let dz = ((q[0] - gx).powi(2) + (q[1] - gy).powi(2)).sqrt();
                    let rods = dx.min(dy).min(dz) - rad;
                    rods.max(sd_box(q, [0.6 + rad, 0.6 + rad, 0.6 + rad]))
                }),
                128,
            )
        }
        _ => {
            // A chain of linked tori.
            let n = 3 + rng.below(3);
            let big = 0.9 / n as f32 + 0.08;
            let small = rand_in(rng, 0.04, 0.07);
            (
                Box::new(move |p| {
                    let q = apply(&rot, p);
                    let mut d = f32::INFINITY;
                    for i in 0..n {
                        let x0 = -0.85 + big + i as f32 * (1.7 - 2.0 * big) / (n - 1) as f32;
                        let l = [q[0] - x0, q[1], q[2]];
                        let l = if i % 2 == 0 { l } else { [l[0], l[2], l[1]] };
                        d = d.min(sd_torus_z(l, big, small));
                    }
                    d
                }),
                128,
            )
        }
    }
}

/// The frame family's signed distance and grid resolution.
fn frame(rng: &mut Rng) -> (Sdf, usize) {
    let rot = rand_rot(rng);
    let r = rand_in(rng, 0.015, 0.045);
    let mut rods: Vec<(Point3, Point3)> = Vec::new();
    let mut plates: Vec<(Point3, Point3)> = Vec::new();
    match rng.below(3) {
        0 | 1 => {
            // A table / stool (variant 0) or a chair (1): a top plate on 3–4 legs,
            // rungs between the legs, a chair's back of two uprights and rails.
            let chair = rng.below(2) == 1;
            let (a, b) = (rand_in(rng, 0.25, 0.5), rand_in(rng, 0.2, 0.45));
            let t = rand_in(rng, 0.015, 0.04);
            let top = rand_in(rng, -0.1, 0.25);
            let foot = -0.55;
            plates.push(([0.0, 0.0, top], [a, b, t]));
            let inset = rand_in(rng, 0.0, 0.5) * r + r;
            let splay = rand_in(rng, 0.0, 0.08);
            let legs: Vec<[f32; 2]> = if !chair && rng.below(3) == 0 {
                (0..3)
                    .map(|i| {
                        let ang = i as f32 * std::f32::consts::TAU / 3.0;
                        [0.9 * a.min(b) * ang.cos(), 0.9 * a.min(b) * ang.sin()]
                    })
                    .collect()
            } else {
                vec![[-a, -b], [a, -b], [a, b], [-a, b]]
                    .into_iter()
                    .map(|[x, y]| [x - x.signum() * inset, y - y.signum() * inset])
                    .collect()
            };
            let foot_of =
                |l: [f32; 2]| [l[0] * (1.0 + splay * 4.0), l[1] * (1.0 + splay * 4.0), foot];
            for &l in &legs {
                rods.push(([l[0], l[1], top], foot_of(l)));
            }
            let rung_z = rand_in(rng, 0.3, 0.7);
            if rng.below(3) > 0 {
                for i in 0..legs.len() {
                    let (p, q) = (legs[i], legs[(i + 1) % legs.len()]);
                    let at = |l: [f32; 2]| {
                        let f = foot_of(l);
                        let w = rung_z;
                        [
                            l[0] * (1.0 - w) + f[0] * w,
                            l[1] * (1.0 - w) + f[1] * w,
                            top * (1.0 - w) + foot * w,
                        ]
                    };
                    rods.push((at(p), at(q)));
                }
            }
            if chair {
                let high = top + rand_in(rng, 0.3, 0.5);
                let (bl, br) = (legs[3], legs[2]);
                rods.push(([bl[0], bl[1], top], [bl[0], bl[1], high]));
                rods.push(([br[0], br[1], top], [br[0], br[1], high]));
                let rails = 1 + rng.below(3);
                for k in 0..rails {
                    let z = high - k as f32 * (high - top) / (rails + 1) as f32;
                    rods.push(([bl[0], bl[1], z], [br[0], br[1], z]));
                }
            }
        }
        _ => {
            if rng.below(2) == 0 {
                // A ladder: two rails and rungs.
                let w = rand_in(rng, 0.15, 0.3);
                let rungs = 3 + rng.below(4);
                rods.push(([-w, 0.0, -0.6], [-w, 0.0, 0.6]));
                rods.push(([w, 0.0, -0.6], [w, 0.0, 0.6]));
                for k in 0..rungs {
                    let z = -0.5 + k as f32 * 1.0 / (rungs - 1) as f32;
                    rods.push(([-w, 0.0, z], [w, 0.0, z]));
                }
            } else {
                // A box with one or two bent rod handles.
                let h = [
                    rand_in(rng, 0.2, 0.45),
                    rand_in(rng, 0.15, 0.35),
                    rand_in(rng, 0.1, 0.3),
                ];
                plates.push(([0.0; 3], h));
                let lift = rand_in(rng, 0.08, 0.2);
                for side in 0..1 + rng.below(2) {
                    let sx = if side == 0 { 1.0 } else { -1.0 };
                    let x = sx * h[0];
                    let (y0, y1) = (-0.6 * h[1], 0.6 * h[1]);
                    let out = x + sx * lift;
                    rods.push(([x, y0, 0.0], [out, y0, 0.0]));
                    rods.push(([out, y0, 0.0], [out, y1, 0.0]));
                    rods.push(([out, y1, 0.0], [x, y1, 0.0]));
                }
            }
        }
    }
    (
        Box::new(move |p| {
            let q = apply(&rot, p);
            let mut d = f32::INFINITY;
            for &(c, h) in &plates {
                d = d.min(sd_box(sub(q, c), h));
            }
            for &(a, b) in &rods {
                d = d.min(sd_segment(q, a, b) - r);
            }
            d
        }),
        // Rods down to r = 0.015 need cells of ≈ r/2 across ([−1, 1]³ / 256 ≈ 0.008).
        256,
    )
}

/// The superquadric family's signed distance and grid resolution.
fn superquadric(rng: &mut Rng) -> (Sdf, usize) {
    let (e1, e2) = (rand_in(rng, 0.25, 1.6), rand_in(rng, 0.25, 1.6));
    let ax = [
        rand_in(rng, 0.4, 0.85),
        rand_in(rng, 0.4, 0.85),
        rand_in(rng, 0.4, 0.85),
    ];
    let rot = rand_rot(rng);
    (
        Box::new(move |p| {
            let q = apply(&rot, p);
            let (x, y, z) = (
                (q[0] / ax[0]).abs(),
                (q[1] / ax[1]).abs(),
                (q[2] / ax[2]).abs(),
            );
            let xy = (x.powf(2.0 / e2) + y.powf(2.0 / e2)).powf(e2 / e1);
            // Raise the inside-outside function to e1/2 so it grows like a distance.
            (xy + z.powf(2.0 / e1)).powf(e1 / 2.0) - 1.0
        }),
        112,
    )
}

/// Signed distance to a simple polygon in the plane (negative inside).
fn sd_polygon(v: &[[f32; 2]], p: [f32; 2]) -> f32 {
    let n = v.len();
    let mut d = f32::INFINITY;
    let mut inside = false;
    for i in 0..n {
        let a = v[i];
        let b = v[(i + 1) % n];
        let e = [b[0] - a[0], b[1] - a[1]];
        let w = [p[0] - a[0], p[1] - a[1]];
        let t =
            ((w[0] * e[0] + w[1] * e[1]) / (e[0] * e[0] + e[1] * e[1]).max(1e-12)).clamp(0.0, 1.0);
        let q = [w[0] - t * e[0], w[1] - t * e[1]];
        d = d.min((q[0] * q[0] + q[1] * q[1]).sqrt());
        if (a[1] > p[1]) != (b[1] > p[1]) && p[0] < a[0] + (p[1] - a[1]) / (b[1] - a[1]) * e[0] {
            inside = !inside;
        }
    }
    if inside { -d } else { d }
}

/// The six tetrahedra of a cell around its 0–7 diagonal (corner `c` = dx + 2·dy + 4·dz).
const TETS: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 3, 2, 7],
    [0, 2, 6, 7],
    [0, 6, 4, 7],
    [0, 4, 5, 7],
    [0, 5, 1, 7],
];

/// Polygonises `{f < 0}` inside the cube `[-extent, extent]³` on a `res³`-cell grid by
/// marching tetrahedra. Triangles face outwards (towards increasing `f`).
pub fn polygonize<F>(f: &F, extent: f32, res: usize) -> Result<TriMesh>
where
    F: Fn(Point3) -> f32 + Sync + ?Sized,
{
    if res < 2 || !(extent.is_finite() && extent > 0.0) {
        return Err(Error::invalid(
            "polygonize",
            "res ≥ 2 and a positive extent",
        ));
    }
    let nv = res + 1;
    let h = 2.0 * extent / res as f32;
    let pos = |i: usize, j: usize, k: usize| -> Point3 {
        [
            -extent + i as f32 * h,
            -extent + j as f32 * h,
            -extent + k as f32 * h,
        ]
    };
    let mut vals = vec![0f32; nv * nv * nv];
    vals.par_chunks_mut(nv * nv)
        .enumerate()
        .for_each(|(k, slab)| {
            for j in 0..nv {
                for i in 0..nv {
                    let v = f(pos(i, j, k));
                    // Never exactly zero: keeps every crossing strictly inside an edge.
                    slab[j * nv + i] = if v == 0.0 { 1e-12 } else { v };
                }
            }
        });
    if vals.iter().any(|v| !v.is_finite()) {
        return Err(Error::Other(
            "implicit function is not finite on the grid".into(),
        ));
    }
    let gid = |i: usize, j: usize, k: usize| (k * nv + j) * nv + i;
    let mut vertices: Vec<Point3> = Vec::new();
    let mut faces: Vec<[u32; 3]> = Vec::new();
    let mut edge_vertex: HashMap<(u32, u32), u32> = HashMap::new();
    for k in 0..res {
        for j in 0..res {
            for i in 0..res {
                let corner = |c: usize| (i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1));
                let ids: [usize; 8] = std::array::from_fn(|c| {
                    let (a, b, d) = corner(c);
                    gid(a, b, d)
                });
                let signs = ids.map(|g| vals[g] < 0.0);
                if signs.iter().all(|&s| s) || signs.iter().all(|&s| !s) {
                    continue;
                }
                for tet in TETS {
                    let g: [usize; 4] = tet.map(|c| ids[c]);
                    let inside: Vec<usize> = (0..4).filter(|&t| vals[g[t]] < 0.0).collect();
                    if inside.is_empty() || inside.len() == 4 {
                        continue;
                    }
                    let outside: Vec<usize> = (0..4).filter(|&t| vals[g[t]] >= 0.0).collect();
                    let mut vert = |a: usize, b: usize| -> u32 {
                        let (ga, gb) = (g[a], g[b]);
                        let key = (ga.min(gb) as u32, ga.max(gb) as u32);
                        *edge_vertex.entry(key).or_insert_with(|| {
                            let (va, vb) = (vals[ga], vals[gb]);
                            let t = va / (va - vb);
                            let unflat = |x: usize| (x % nv, (x / nv) % nv, x / (nv * nv));
                            let (ia, ja, ka) = unflat(ga);
                            let (ib, jb, kb) = unflat(gb);
                            let (pa, pb) = (pos(ia, ja, ka), pos(ib, jb, kb));
                            vertices.push([
                                pa[0] + t * (pb[0] - pa[0]),
                                pa[1] + t * (pb[1] - pa[1]),
                                pa[2] + t * (pb[2] - pa[2]),
                            ]);
                            (vertices.len() - 1) as u32
                        })
                    };
                    let tris: Vec<[u32; 3]> = match inside.len() {
                        1 | 3 => {
                            let (lone, rest) = if inside.len() == 1 {
                                (inside[0], outside.clone())
                            } else {
                                (outside[0], inside.clone())
                            };
                            vec![[
                                vert(lone, rest[0]),
                                vert(lone, rest[1]),
                                vert(lone, rest[2]),
                            ]]
                        }
                        _ => {
                            let (a, b, c, d) = (inside[0], inside[1], outside[0], outside[1]);
                            let (ac, ad, bd, bc) = (vert(a, c), vert(a, d), vert(b, d), vert(b, c));
                            vec![[ac, ad, bd], [ac, bd, bc]]
                        }
                    };
                    // Orient outwards: away from an inside corner of the tetrahedron.
                    let (ii, jj, kk) = corner(tet[inside[0]]);
                    let pin = pos(ii, jj, kk);
                    for mut t in tris {
                        let [p0, p1, p2] = t.map(|v| vertices[v as usize]);
                        let n = gpcd_core::geometry::cross(sub(p1, p0), sub(p2, p0));
                        let c = [
                            (p0[0] + p1[0] + p2[0]) / 3.0 - pin[0],
                            (p0[1] + p1[1] + p2[1]) / 3.0 - pin[1],
                            (p0[2] + p1[2] + p2[2]) / 3.0 - pin[2],
                        ];
                        if n[0] * c[0] + n[1] * c[1] + n[2] * c[2] < 0.0 {
                            t.swap(1, 2);
                        }
                        if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
                            faces.push(t);
                        }
                    }
                }
            }
        }
    }
    if faces.is_empty() {
        return Err(Error::Empty {
            what: "polygonised surface (the implicit has no zero crossing on the grid)".into(),
        });
    }
    TriMesh::new(vertices, faces)
}

/// Shape `seed` of `family` as a mesh (inside [−1, 1]³).
pub fn generate(family: Family, seed: u64) -> Result<TriMesh> {
    let _span = tracing::debug_span!("shape", family = family.name(), seed).entered();
    let (f, res) = implicit(family, seed);
    // Clip to a ball so no shape touches the grid boundary (the cut is one more sharp edge).
    let clipped = move |p: Point3| f(p).max(len(p) - 0.96);
    polygonize(&clipped, 1.0, res)
}

/// `count` procedural shapes cycling through `families`, named `proc/<family>-<i>`.
/// Empty `families` gives no shapes.
pub fn procedural_set(count: usize, families: &[Family], seed: u64) -> Vec<(String, Family, u64)> {
    if families.is_empty() {
        return Vec::new();
    }
    (0..count)
        .map(|i| {
            let fam = families[i % families.len()];
            let s = Rng::stream(seed, i as u64).next_u64();
            (
                format!("proc/{}-{}", fam.name(), i / families.len()),
                fam,
                s,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn volume(m: &TriMesh) -> f64 {
        // Divergence theorem: Σ (a · (b × c)) / 6 for outward-oriented triangles.
        m.faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|v| m.vertices[v as usize]);
                let x = gpcd_core::geometry::cross(b, c);
                (a[0] * x[0] + a[1] * x[1] + a[2] * x[2]) as f64 / 6.0
            })
            .sum()
    }

    fn boundary_edges(m: &TriMesh) -> usize {
        let mut count: HashMap<(u32, u32), i32> = HashMap::new();
        for f in &m.faces {
            for e in 0..3 {
                let (a, b) = (f[e], f[(e + 1) % 3]);
                *count.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        count.values().filter(|&&c| c != 2).count()
    }

    #[test]
    fn sphere_polygonises_to_a_closed_outward_mesh_of_the_right_size() {
        let r = 0.7f32;
        let m = polygonize(&|p: Point3| len(p) - r, 1.0, 48).unwrap();
        let v = volume(&m);
        let exact = 4.0 / 3.0 * std::f64::consts::PI * (r as f64).powi(3);
        assert!((v / exact - 1.0).abs() < 0.01, "volume {v} vs {exact}");
        let area = m.area();
        let exact_a = 4.0 * std::f64::consts::PI * (r as f64).powi(2);
        assert!(
            (area / exact_a - 1.0).abs() < 0.02,
            "area {area} vs {exact_a}"
        );
        assert_eq!(boundary_edges(&m), 0, "not watertight");
        for p in &m.vertices {
            assert!((len(*p) - r).abs() < 2e-3);
        }
    }

    #[test]
    fn every_family_generates_a_nonempty_watertight_mesh_in_the_unit_cube() {
        for fam in Family::ALL {
            for seed in 0..1 {
                let m = generate(fam, seed).unwrap();
                assert!(
                    m.faces.len() > 1000,
                    "{fam:?} {seed}: {} faces",
                    m.faces.len()
                );
                assert!(m.vertices.iter().flatten().all(|c| c.abs() <= 1.0));
                assert_eq!(boundary_edges(&m), 0, "{fam:?} {seed} not closed");
                assert!(volume(&m) > 1e-3, "{fam:?} {seed}: volume {}", volume(&m));
                // Deterministic.
                assert_eq!(m, generate(fam, seed).unwrap());
            }
        }
    }

    #[test]
    fn bad_grids_and_empty_implicits_are_errors() {
        assert!(polygonize(&|p: Point3| len(p) - 0.5, 1.0, 1).is_err());
        assert!(polygonize(&|_p: Point3| 1.0, 1.0, 8).is_err());
        assert!(polygonize(&|_p: Point3| f32::NAN, 1.0, 8).is_err());
        let set = procedural_set(9, &Family::DEFAULT_SET, 1);
        assert_eq!(set.len(), 9);
        assert_eq!(set[7].0, "proc/blob-1");
        let frames = procedural_set(3, &[Family::Frame], 1);
        assert_eq!(frames[2].0, "proc/frame-2");
        // The same index and seed draw the same shape seed whatever the family list.
        assert_eq!(frames[2].2, set[2].2);
        assert!(procedural_set(3, &[], 1).is_empty());
    }
}
