//! # replay-data-gen — a Blensor-style LiDAR and depth-camera simulator with ground truth
//!
//! Ray-casts sensor models ([`sensor`]: Velodyne HDL-64E S2 / HDL-32E / VLP-16-class, a
//! generic scanner incl. a Hokuyo-like 2D preset, a ToF camera, Kinect-style structured light)
//! against tagged triangle scenes ([`scene`]: a procedural street from a seed, primitives and
//! OFF/OBJ/PLY meshes placed by a scene TOML) along a [`trajectory`], applies Blensor's noise
//! model plus switchable extras ([`noise`]), and writes every frame with noisy and clean
//! positions, ring, azimuth, time, range, object id and intensity ([`frame`], [`writers`],
//! [`output`]). With the `zenoh` feature, [`replay`] publishes recorded frames at sensor rate.
//!
//! World frame: Z up, metres. Sensor body frame: x forward, y left, z up.
//!
//! In-process use (the daemon's tests):
//! ```no_run
//! let frames = replay_data_gen::simulate("street-small", "vlp16", 3, 7).unwrap();
//! assert_eq!(frames[0].seq, 1);
//! ```

pub mod analytic;
pub mod error;
pub mod frame;
pub mod material;
pub mod noise;
pub mod output;
pub mod pose;
#[cfg(feature = "zenoh")]
pub mod replay;
pub mod scene;
pub mod sensor;
pub mod sim;
pub mod split;
pub mod trajectory;
pub mod writers;

pub use error::{Error, Result};
pub use output::load_frames;
pub use scene::{Scene, SceneSpec};
pub use sensor::SensorSpec;
pub use sim::{OutputFrame, Scan, SimOptions, Simulator, simulate_scans};
pub use trajectory::Trajectory;

/// Simulates `frames` frames of `sensor` (a preset name such as `hdl64` or a TOML path) over
/// `scene` (a built-in scene name such as `street` or a TOML path) from `seed`, along the
/// scene's default trajectory, in the world frame. Returns gpcd frames in the layout of
/// [`frame`] (seq 1, 2, …; stamps from [`sim::DEFAULT_START_NS`] at the sensor rate).
pub fn simulate(
    scene: &str,
    sensor: &str,
    frames: usize,
    seed: u64,
) -> Result<Vec<gpcd_core::io::frame::Frame>> {
    simulate_in(scene, sensor, frames, seed, sim::OutputFrame::World)
}

/// [`simulate`] with the points in `output_frame` ([`sim::OutputFrame::Sensor`]: each
/// frame in its sensor's body frame, as a driver publishes it).
pub fn simulate_in(
    scene: &str,
    sensor: &str,
    frames: usize,
    seed: u64,
    output_frame: sim::OutputFrame,
) -> Result<Vec<gpcd_core::io::frame::Frame>> {
    let (_, scans) = sim::simulate_scans_in(scene, sensor, frames, seed, output_frame)?;
    Ok(scans.iter().map(frame::scan_to_frame).collect())
}
