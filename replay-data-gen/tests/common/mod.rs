//! Shared builders for the simulator tests: tiny scenes with known geometry and sensors
//! without noise.
#![allow(dead_code)]

use gpcd_core::geometry::TriMesh;
use replay_data_gen::material::Material;
use replay_data_gen::noise::NoiseSpec;
use replay_data_gen::scene::shapes::transformed;
use replay_data_gen::scene::{ObjectClass, Scene, SceneBuilder};
use replay_data_gen::sensor::{CameraSpec, LidarSpec, SensorKind, SensorSpec};
use replay_data_gen::sim::{DEFAULT_START_NS, OutputFrame, SimOptions};
use replay_data_gen::{Trajectory, pose::Pose};

/// A scene of (mesh, material name) parts, one object each, plus extra materials.
pub fn scene_of(parts: &[(TriMesh, &str)], extra: &[Material]) -> Scene {
    let mut b = SceneBuilder::new("test");
    for m in extra {
        b.materials_mut().upsert(m.clone());
    }
    for (i, (mesh, mat)) in parts.iter().enumerate() {
        let id = b.object(ObjectClass::Object, format!("part_{i}"));
        let mi = b.material(mat).unwrap();
        b.add(id, mesh, mi);
    }
    b.build().unwrap()
}

/// `mesh` moved to `at` (no rotation).
pub fn at(mesh: TriMesh, at: [f64; 3]) -> TriMesh {
    transformed(&mesh, [1.0; 3], &Pose::from_ypr(0.0, 0.0, 0.0, at))
}

/// A material with the given reflectivity.
pub fn material(name: &str, reflectivity: f32, mirror: bool) -> Material {
    Material {
        name: name.into(),
        reflectivity,
        color: [100, 100, 100],
        mirror,
    }
}

/// A LiDAR with the given elevations and azimuth sweep, no noise.
pub fn lidar(vertical_deg: &[f64], az: (f64, f64, f64), max_range: f64) -> SensorSpec {
    SensorSpec {
        name: "test-lidar".into(),
        description: String::new(),
        kind: SensorKind::Lidar,
        rate_hz: 10.0,
        frame_id: "test".into(),
        lidar: Some(LidarSpec {
            vertical_deg: vertical_deg.to_vec(),
            azimuth_step_deg: az.2,
            azimuth_start_deg: az.0,
            azimuth_end_deg: az.1,
            max_range,
            min_range: 0.0,
        }),
        camera: None,
        structured_light: None,
        noise: NoiseSpec::none(),
    }
}

/// A ToF camera, no noise.
pub fn tof(w: u32, h: u32, fov: f64, max_range: f64, backfolding: bool) -> SensorSpec {
    SensorSpec {
        name: "test-tof".into(),
        description: String::new(),
        kind: SensorKind::Tof,
        rate_hz: 30.0,
        frame_id: "tof".into(),
        lidar: None,
        camera: Some(CameraSpec {
            width: w,
            height: h,
            hfov_deg: fov,
            vfov_deg: fov,
            max_range,
            min_range: 0.0,
            backfolding,
        }),
        structured_light: None,
        noise: NoiseSpec::none(),
    }
}

/// Options for a sensor standing at `position` looking along +x.
pub fn standing(position: [f64; 3], seed: u64) -> SimOptions {
    SimOptions {
        seed,
        start_ns: DEFAULT_START_NS,
        output_frame: OutputFrame::World,
        trajectory: Trajectory::Static {
            position,
            yaw_deg: 0.0,
            pitch_deg: 0.0,
        },
    }
}

/// Distance between two points.
pub fn dist(a: [f32; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] as f64 - b[0], a[1] as f64 - b[1], a[2] as f64 - b[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}
