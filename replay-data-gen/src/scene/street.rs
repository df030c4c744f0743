//! A procedural street from a seed: road with centre markings, kerbs, sidewalks, building
//! facades with recessed windows, parked cars, street lights, trees and pedestrians.
//!
//! Layout (world frame, Z up, metres): the street runs along x over `[-length/2, length/2]`,
//! centred on y = 0; the road surface is z = 0, sidewalks are `kerb_height` higher.

use super::shapes::{MeshBuf, aabb, cylinder, tapered_box, transformed};
use super::{ObjectClass, SceneBuilder};
use crate::error::Result;
use crate::material::Material;
use crate::pose::Pose;
use gpcd_core::geometry::primitives::icosphere;
use gpcd_core::util::Rng;
use serde::{Deserialize, Serialize};

/// Parameters of the procedural street. Lengths in metres; densities per 100 m of street.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StreetParams {
    /// Street length along x.
    pub length: f32,
    /// Road width, kerb to kerb (a parking strip of about 2 m on each side included).
    pub road_width: f32,
    /// Sidewalk width on each side.
    pub sidewalk_width: f32,
    /// Kerb height above the road edge.
    pub kerb_height: f32,
    /// Road camber: cross slope from the crown (centre line) down to the kerbs (0.02 = 2 %).
    pub road_camber: f32,
    /// Ground tessellation cell size.
    pub ground_cell: f32,
    /// Building width range (along the street).
    pub building_width: [f32; 2],
    /// Building height range.
    pub building_height: [f32; 2],
    /// Building depth (away from the street).
    pub building_depth: f32,
    /// Gap between neighbouring buildings, range.
    pub building_gap: [f32; 2],
    /// Storey height.
    pub floor_height: f32,
    /// Window bay width (one window per bay).
    pub bay_width: f32,
    /// Window size `[width, height]`.
    pub window_size: [f32; 2],
    /// Depth of the window recess behind the facade plane.
    pub window_recess: f32,
    /// Parked cars per 100 m (both sides together).
    pub cars_per_100m: f32,
    /// Street lights per 100 m on each side.
    pub poles_per_100m: f32,
    /// Trees per 100 m (both sides).
    pub trees_per_100m: f32,
    /// Pedestrians per 100 m (both sides).
    pub pedestrians_per_100m: f32,
    /// Icosphere subdivisions of tree crowns (20·4^s faces each).
    pub tree_detail: u32,
}

impl Default for StreetParams {
    fn default() -> Self {
        StreetParams {
            length: 200.0,
            road_width: 10.0,
            sidewalk_width: 3.5,
            kerb_height: 0.15,
            road_camber: 0.02,
            ground_cell: 1.0,
            building_width: [10.0, 24.0],
            building_height: [7.0, 22.0],
            building_depth: 12.0,
            building_gap: [0.0, 4.0],
            floor_height: 3.0,
            bay_width: 2.5,
            window_size: [1.3, 1.6],
            window_recess: 0.25,
            cars_per_100m: 14.0,
            poles_per_100m: 4.0,
            trees_per_100m: 16.0,
            pedestrians_per_100m: 14.0,
            tree_detail: 3,
        }
    }
}

/// Appends a procedural street to `b`, drawn from `seed`.
pub fn build_street(b: &mut SceneBuilder, p: &StreetParams, seed: u64) -> Result<()> {
    let _span = tracing::info_span!("street", seed, length = p.length).entered();
    let mut rng = Rng::stream(seed, 0x5743_5245_4554); // "STREET"
    let half = p.length / 2.0;
    let rw = p.road_width / 2.0;
    let kerb_y = rw;
    let walk_y = rw + p.sidewalk_width;
    let kh = p.kerb_height;
    let far_y = walk_y + p.building_depth + 2.0;

    // Road, markings, kerbs, sidewalks.
    let asphalt = b.material("asphalt")?;
    let concrete = b.material("concrete")?;
    let marking = b.material("marking")?;
    let road = b.object(ObjectClass::Road, "road");
    let mut m = MeshBuf::default();
    let camber = p.road_camber;
    // Two halves so the crown line is a row of vertices.
    m.grid_fn(-half, half, -rw, 0.0, p.ground_cell, true, |_, y| {
        camber * (rw + y)
    });
    m.grid_fn(-half, half, 0.0, rw, p.ground_cell, true, |_, y| {
        camber * (rw - y)
    });
    b.add(road, &m.finish(), asphalt);
    let mz = camber * rw + 0.004;
    let mut m = MeshBuf::default();
    let mut x = -half;
    while x + 3.0 <= half {
        m.quad(
            [x, -0.06, mz],
            [x + 3.0, -0.06, mz],
            [x + 3.0, 0.06, mz],
            [x, 0.06, mz],
        );
        x += 9.0;
    }
    b.add(road, &m.finish(), marking);
    for side in [-1.0f32, 1.0] {
        let kerb = b.object(ObjectClass::Kerb, format!("kerb_{}", side_name(side)));
        let mut m = MeshBuf::default();
        let y = side * kerb_y;
        // Vertical face towards the road.
        if side > 0.0 {
            m.quad(
                [-half, y, 0.0],
                [-half, y, kh],
                [half, y, kh],
                [half, y, 0.0],
            );
        } else {
            m.quad(
                [-half, y, 0.0],
                [half, y, 0.0],
                [half, y, kh],
                [-half, y, kh],
            );
        }
        b.add(kerb, &m.finish(), concrete);
        let walk = b.object(
            ObjectClass::Sidewalk,
            format!("sidewalk_{}", side_name(side)),
        );
        let mut m = MeshBuf::default();
        let (y0, y1) = if side > 0.0 {
            (kerb_y, far_y)
        } else {
            (-far_y, -kerb_y)
        };
        m.grid(-half, half, y0, y1, kh, p.ground_cell, true);
        b.add(walk, &m.finish(), concrete);
    }

    // Buildings along both sides.
    let glass = b.material("glass")?;
    let roof = b.material("roof")?;
    let facade_mats = [b.material("plaster")?, b.material("brick")?];
    let mut n_building = 0;
    for side in [-1.0f32, 1.0] {
        let mut x = -half + rng.range(0.0, p.building_gap[1] as f64) as f32;
        loop {
            let w = rng.range(p.building_width[0] as f64, p.building_width[1] as f64) as f32;
            if x + w > half {
                break;
            }
            let h = rng.range(p.building_height[0] as f64, p.building_height[1] as f64) as f32;
            let setback = rng.range(0.0, 1.0) as f32;
            let facade = facade_mats[rng.below(facade_mats.len())];
            n_building += 1;
            let id = b.object(ObjectClass::Building, format!("building_{n_building}"));
            let spec = Facade {
                x0: x,
                x1: x + w,
                y: side * (walk_y + setback),
                side,
                z0: kh,
                height: h,
                depth: p.building_depth,
            };
            let (wall, win) = building(&spec, p);
            b.add(id, &wall, facade);
            b.add(id, &win, glass);
            let top = aabb(
                [x, spec.y.min(spec.y + side * p.building_depth), kh + h],
                [
                    x + w,
                    spec.y.max(spec.y + side * p.building_depth),
                    kh + h + 0.3,
                ],
            );
            b.add(id, &top, roof);
            x += w + rng.range(p.building_gap[0] as f64, p.building_gap[1] as f64) as f32;
        }
    }

    // Parked cars in the outer part of each lane, with random gaps.
    let paint_base = b.materials_mut().materials.len();
    let palette: [[u8; 3]; 6] = [
        [200, 30, 30],
        [30, 60, 180],
        [230, 230, 230],
        [30, 30, 30],
        [150, 150, 155],
        [40, 120, 60],
    ];
    for (i, c) in palette.iter().enumerate() {
        b.materials_mut().upsert(Material {
            name: format!("car_paint_{i}"),
            reflectivity: 0.35 + 0.1 * (i % 4) as f32,
            color: *c,
            mirror: false,
        });
    }
    let rubber = b.material("rubber")?;
    let n_cars = (p.cars_per_100m * p.length / 100.0).round() as usize;
    let mut n_car = 0;
    for side in [-1.0f32, 1.0] {
        let mut x = -half + rng.range(2.0, 10.0) as f32;
        let slots = n_cars.div_ceil(2);
        let spacing = p.length / slots.max(1) as f32;
        for _ in 0..slots {
            if x + 4.5 > half {
                break;
            }
            n_car += 1;
            let id = b.object(ObjectClass::Car, format!("car_{n_car}"));
            let paint = (paint_base + rng.below(palette.len())) as u16;
            let yaw = if side > 0.0 {
                std::f64::consts::PI
            } else {
                0.0
            };
            let pose = Pose::from_ypr(
                yaw + rng.range(-0.03, 0.03),
                0.0,
                0.0,
                [
                    (x + 2.2) as f64,
                    (side * (rw - 1.15)) as f64,
                    (p.road_camber * 1.15) as f64,
                ],
            );
            let (body, cabin, wheels) = car();
            b.add(id, &transformed(&body, [1.0; 3], &pose), paint);
            b.add(id, &transformed(&cabin, [1.0; 3], &pose), glass);
            b.add(id, &transformed(&wheels, [1.0; 3], &pose), rubber);
            x += spacing * rng.range(0.6, 1.4) as f32;
        }
    }

    // Street lights near the kerb.
    let metal = b.material("metal")?;
    let n_poles = (p.poles_per_100m * p.length / 100.0).round() as usize;
    let mut n_pole = 0;
    for side in [-1.0f32, 1.0] {
        for k in 0..n_poles {
            let x = -half + (k as f32 + 0.5) * p.length / n_poles.max(1) as f32;
            n_pole += 1;
            let id = b.object(ObjectClass::Pole, format!("pole_{n_pole}"));
            let y = side * (kerb_y + 0.5);
            let mut m = MeshBuf::default();
            m.add(
                &cylinder(0.09, 6.5, 12),
                [1.0; 3],
                &Pose::from_ypr(0.0, 0.0, 0.0, [x as f64, y as f64, kh as f64]),
            );
            // Arm over the road and a lamp head.
            let (ya, yb) = (y - side * 1.6, y);
            m.mesh.append(&aabb(
                [x - 0.05, ya.min(yb), kh + 6.3],
                [x + 0.05, ya.max(yb), kh + 6.4],
            ));
            m.mesh.append(&aabb(
                [x - 0.25, ya - 0.15, kh + 6.1],
                [x + 0.25, ya + 0.15, kh + 6.3],
            ));
            b.add(id, &m.finish(), metal);
        }
    }

    // Trees on the sidewalks, with irregular crowns.
    let bark = b.material("bark")?;
    let foliage = b.material("foliage")?;
    let n_trees = (p.trees_per_100m * p.length / 100.0).round() as usize;
    let crown_base = icosphere(1.0, p.tree_detail);
    for k in 0..n_trees {
        let side = if k % 2 == 0 { -1.0f32 } else { 1.0 };
        let x = -half + rng.range(0.0, p.length as f64) as f32;
        let y = side * (kerb_y + 1.0 + rng.range(0.0, 0.6) as f32);
        let id = b.object(ObjectClass::Tree, format!("tree_{}", k + 1));
        let trunk_h = rng.range(2.0, 3.5) as f32;
        let trunk = transformed(
            &cylinder(0.14, trunk_h + 0.5, 10),
            [1.0; 3],
            &Pose::from_ypr(0.0, 0.0, 0.0, [x as f64, y as f64, kh as f64]),
        );
        b.add(id, &trunk, bark);
        let r = rng.range(1.3, 2.4) as f32;
        let mut crown = crown_base.clone();
        let mut crng = Rng::stream(seed, 0x7472_6565_0000 + k as u64);
        for v in &mut crown.vertices {
            let s = 1.0 + crng.range(-0.12, 0.12) as f32;
            *v = [v[0] * s, v[1] * s, v[2] * s];
        }
        let crown = transformed(
            &crown,
            [r, r, r * 1.15],
            &Pose::from_ypr(
                0.0,
                0.0,
                0.0,
                [x as f64, y as f64, (kh + trunk_h + r) as f64],
            ),
        );
        b.add(id, &crown, foliage);
    }

    // Pedestrians on the sidewalks.
    let clothing = b.material("clothing")?;
    let skin = b.material("skin")?;
    let n_ped = (p.pedestrians_per_100m * p.length / 100.0).round() as usize;
    let head = icosphere(0.11, 2);
    for k in 0..n_ped {
        let side = if rng.uniform() < 0.5 { -1.0f32 } else { 1.0 };
        let x = -half as f64 + rng.range(0.0, p.length as f64);
        let y = side as f64 * (kerb_y as f64 + rng.range(1.8, p.sidewalk_width as f64 - 0.3));
        let pose = Pose::from_ypr(
            rng.range(0.0, std::f64::consts::TAU),
            0.0,
            0.0,
            [x, y, kh as f64],
        );
        let s = rng.range(0.9, 1.08) as f32;
        let id = b.object(ObjectClass::Pedestrian, format!("pedestrian_{}", k + 1));
        let mut body = MeshBuf::default();
        body.mesh
            .append(&aabb([-0.1, -0.17, 0.0], [0.1, -0.03, 0.85])); // legs
        body.mesh
            .append(&aabb([-0.1, 0.03, 0.0], [0.1, 0.17, 0.85]));
        body.mesh
            .append(&aabb([-0.13, -0.22, 0.85], [0.13, 0.22, 1.45])); // torso
        body.mesh
            .append(&aabb([-0.06, -0.3, 0.8], [0.06, -0.22, 1.42])); // arms
        body.mesh
            .append(&aabb([-0.06, 0.22, 0.8], [0.06, 0.3, 1.42]));
        b.add(id, &transformed(&body.finish(), [s; 3], &pose), clothing);
        let h = transformed(
            &head,
            [s; 3],
            &pose_then(&pose, [0.0, 0.0, 1.58 * s as f64]),
        );
        b.add(id, &h, skin);
    }
    tracing::debug!(
        buildings = n_building,
        cars = n_car,
        trees = n_trees,
        "street laid out"
    );
    Ok(())
}

fn side_name(side: f32) -> &'static str {
    if side > 0.0 { "left" } else { "right" }
}

/// `pose` preceded by a body-frame translation.
fn pose_then(pose: &Pose, offset: [f64; 3]) -> Pose {
    Pose {
        rotation: pose.rotation,
        translation: pose.apply(offset),
    }
}

/// A building block: facade plane at `y` facing the road (towards y = 0).
struct Facade {
    x0: f32,
    x1: f32,
    y: f32,
    side: f32,
    z0: f32,
    height: f32,
    depth: f32,
}

/// The walls (facade with window holes and reveals, side and back walls) and the glass panes.
fn building(
    f: &Facade,
    p: &StreetParams,
) -> (gpcd_core::geometry::TriMesh, gpcd_core::geometry::TriMesh) {
    let mut wall = MeshBuf::default();
    let mut win = MeshBuf::default();
    let s = f.side; // +1: building at y > 0, its facade faces −y.
    let back = f.y + s * f.depth;
    let (z0, z1) = (f.z0, f.z0 + f.height);
    // A point on the facade plane at (x, z), pushed `d` metres into the building.
    let at = |x: f32, z: f32, d: f32| [x, f.y + s * d, z];
    // Emits a facade-plane rectangle [xa, xb] × [za, zb] at depth d, normal towards the road.
    let rect = |m: &mut MeshBuf, xa: f32, xb: f32, za: f32, zb: f32, d: f32| {
        if s > 0.0 {
            m.quad(at(xa, za, d), at(xb, za, d), at(xb, zb, d), at(xa, zb, d));
        } else {
            m.quad(at(xa, za, d), at(xa, zb, d), at(xb, zb, d), at(xb, za, d));
        }
    };
    let floors = ((f.height / p.floor_height).floor() as usize).max(1);
    let bays = (((f.x1 - f.x0) / p.bay_width).floor() as usize).max(1);
    let bay = (f.x1 - f.x0) / bays as f32;
    let fh = f.height / floors as f32;
    let (ww, wh) = (
        p.window_size[0].min(bay * 0.8),
        p.window_size[1].min(fh * 0.8),
    );
    let r = p.window_recess;
    for i in 0..floors {
        let (ca, cb) = (z0 + i as f32 * fh, z0 + (i + 1) as f32 * fh);
        for j in 0..bays {
            let (xa, xb) = (f.x0 + j as f32 * bay, f.x0 + (j + 1) as f32 * bay);
            if i == 0 && j % 3 == 1 {
                // A plain wall panel (door-less ground-floor pier) every third bay.
                rect(&mut wall, xa, xb, ca, cb, 0.0);
                continue;
            }
            let wx0 = (xa + xb - ww) / 2.0;
            let wx1 = wx0 + ww;
            let wz0 = ca + (fh - wh) * 0.55;
            let wz1 = wz0 + wh;
            rect(&mut wall, xa, xb, ca, wz0, 0.0);
            rect(&mut wall, xa, xb, wz1, cb, 0.0);
            rect(&mut wall, xa, wx0, wz0, wz1, 0.0);
            rect(&mut wall, wx1, xb, wz0, wz1, 0.0);
            // Reveals: sill, lintel, jambs, facing into the recess.
            let sill = [
                at(wx0, wz0, 0.0),
                at(wx1, wz0, 0.0),
                at(wx1, wz0, r),
                at(wx0, wz0, r),
            ];
            let lintel = [
                at(wx0, wz1, 0.0),
                at(wx0, wz1, r),
                at(wx1, wz1, r),
                at(wx1, wz1, 0.0),
            ];
            let left = [
                at(wx0, wz0, 0.0),
                at(wx0, wz0, r),
                at(wx0, wz1, r),
                at(wx0, wz1, 0.0),
            ];
            let right = [
                at(wx1, wz0, 0.0),
                at(wx1, wz1, 0.0),
                at(wx1, wz1, r),
                at(wx1, wz0, r),
            ];
            for q in [sill, lintel, left, right] {
                if s > 0.0 {
                    wall.quad(q[0], q[1], q[2], q[3]);
                } else {
                    wall.quad(q[0], q[3], q[2], q[1]);
                }
            }
            rect(&mut win, wx0, wx1, wz0, wz1, r);
            // Window frame: a mullion and a transom, 6 cm square, in front of the glass.
            let (xm, zt) = ((wx0 + wx1) / 2.0, wz0 + 0.62 * wh);
            let (d0, d1) = (r - 0.06, r);
            let (ya, yb) = (f.y + s * d0, f.y + s * d1);
            let (ya, yb) = (ya.min(yb), ya.max(yb));
            wall.mesh
                .append(&aabb([xm - 0.03, ya, wz0], [xm + 0.03, yb, wz1]));
            wall.mesh
                .append(&aabb([wx0, ya, zt - 0.03], [wx1, yb, zt + 0.03]));
        }
    }
    // Side walls and the back wall (normals outwards).
    let (ya, yb) = (f.y.min(back), f.y.max(back));
    wall.quad(
        [f.x0, ya, z0],
        [f.x0, ya, z1],
        [f.x0, yb, z1],
        [f.x0, yb, z0],
    );
    wall.quad(
        [f.x1, ya, z0],
        [f.x1, yb, z0],
        [f.x1, yb, z1],
        [f.x1, ya, z1],
    );
    if s > 0.0 {
        wall.quad(
            [f.x0, yb, z0],
            [f.x0, yb, z1],
            [f.x1, yb, z1],
            [f.x1, yb, z0],
        );
    } else {
        wall.quad(
            [f.x0, ya, z0],
            [f.x1, ya, z0],
            [f.x1, ya, z1],
            [f.x0, ya, z1],
        );
    }
    (wall.finish(), win.finish())
}

/// A car in its own frame (x forward, length 4.4 m, on z = 0): painted body, glass cabin,
/// four wheels.
fn car() -> (
    gpcd_core::geometry::TriMesh,
    gpcd_core::geometry::TriMesh,
    gpcd_core::geometry::TriMesh,
) {
    let body = aabb([-2.2, -0.88, 0.3], [2.2, 0.88, 0.95]);
    let cabin = tapered_box([-1.3, -0.8, 0.95], [1.0, 0.8, 1.45], 0.18);
    let mut wheels = MeshBuf::default();
    let wheel = cylinder(0.33, 0.24, 20);
    for (x, y) in [(-1.35, -0.9), (-1.35, 0.66), (1.35, -0.9), (1.35, 0.66)] {
        // Axis along y: roll the z-axis cylinder by −90° about x.
        let pose = Pose::from_ypr(0.0, 0.0, -std::f64::consts::FRAC_PI_2, [x, y, 0.33]);
        // After the roll the cylinder spans y ∈ [y, y + 0.24].
        wheels.mesh.append(&transformed(&wheel, [1.0; 3], &pose));
    }
    (body, cabin, wheels.finish())
}
