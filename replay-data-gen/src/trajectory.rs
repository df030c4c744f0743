//! Sensor trajectories: where the sensor is for frame k. The scene is static; the sensor
//! moves between frames, not within one (Blensor's model).

use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::scene::street::StreetParams;
use serde::{Deserialize, Serialize};

/// A sensor path. Positions in metres (world frame, Z up), angles in degrees.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Trajectory {
    /// The sensor stays put.
    Static {
        position: [f64; 3],
        #[serde(default)]
        yaw_deg: f64,
        /// Positive tilts the sensor's forward axis down.
        #[serde(default)]
        pitch_deg: f64,
    },
    /// Constant-velocity drive: position = start + velocity · (k / rate).
    Drive {
        start: [f64; 3],
        /// Metres per second.
        velocity: [f64; 3],
        /// Heading; defaults to the direction of the velocity (0 when standing still).
        #[serde(default)]
        yaw_deg: Option<f64>,
        #[serde(default)]
        pitch_deg: f64,
    },
    /// Turntable object scan: the sensor circles `centre` at `radius`, `height` above it,
    /// `deg_per_frame` further each frame, looking at the centre.
    Turntable {
        centre: [f64; 3],
        radius: f64,
        #[serde(default)]
        height: f64,
        #[serde(default)]
        start_deg: f64,
        deg_per_frame: f64,
    },
}

impl Default for Trajectory {
    fn default() -> Self {
        Trajectory::Static {
            position: [0.0, 0.0, 1.5],
            yaw_deg: 0.0,
            pitch_deg: 0.0,
        }
    }
}

impl Trajectory {
    /// The default drive through a procedural street: the right travel lane (3.5 m in from the
    /// kerb, clear of parked cars), roof height 1.73 m (KITTI's HDL-64E mount), 10 m/s along
    /// +x, starting up to 40 m before the middle.
    pub fn street_drive(st: &StreetParams) -> Trajectory {
        let start_x = -(st.length as f64 / 2.0 * 0.8).min(40.0);
        let y = -(st.road_width as f64 / 2.0 - 3.5).max(0.0);
        Trajectory::Drive {
            start: [start_x, y, 1.73],
            velocity: [10.0, 0.0, 0.0],
            yaw_deg: None,
            pitch_deg: 0.0,
        }
    }

    /// Checks that every number is finite and the turntable radius positive.
    pub fn validate(&self) -> Result<()> {
        let nums: Vec<f64> = match self {
            Trajectory::Static {
                position,
                yaw_deg,
                pitch_deg,
            } => [position.as_slice(), &[*yaw_deg, *pitch_deg]].concat(),
            Trajectory::Drive {
                start,
                velocity,
                yaw_deg,
                pitch_deg,
            } => [
                start.as_slice(),
                velocity,
                &[yaw_deg.unwrap_or(0.0), *pitch_deg],
            ]
            .concat(),
            Trajectory::Turntable {
                centre,
                radius,
                height,
                start_deg,
                deg_per_frame,
            } => {
                if *radius <= 0.0 {
                    return Err(Error::config("turntable trajectory", "radius must be > 0"));
                }
                [
                    centre.as_slice(),
                    &[*radius, *height, *start_deg, *deg_per_frame],
                ]
                .concat()
            }
        };
        if nums.iter().any(|v| !v.is_finite()) {
            return Err(Error::config("trajectory", "has a non-finite number"));
        }
        Ok(())
    }

    /// The sensor pose for frame `k` at `rate_hz` frames per second.
    pub fn pose(&self, k: usize, rate_hz: f64) -> Pose {
        match *self {
            Trajectory::Static {
                position,
                yaw_deg,
                pitch_deg,
            } => Pose::from_ypr(yaw_deg.to_radians(), pitch_deg.to_radians(), 0.0, position),
            Trajectory::Drive {
                start,
                velocity,
                yaw_deg,
                pitch_deg,
            } => {
                let t = k as f64 / rate_hz;
                let yaw = yaw_deg.map(f64::to_radians).unwrap_or_else(|| {
                    if velocity[0] == 0.0 && velocity[1] == 0.0 {
                        0.0
                    } else {
                        velocity[1].atan2(velocity[0])
                    }
                });
                let p = [
                    start[0] + velocity[0] * t,
                    start[1] + velocity[1] * t,
                    start[2] + velocity[2] * t,
                ];
                Pose::from_ypr(yaw, pitch_deg.to_radians(), 0.0, p)
            }
            Trajectory::Turntable {
                centre,
                radius,
                height,
                start_deg,
                deg_per_frame,
            } => {
                let a = (start_deg + deg_per_frame * k as f64).to_radians();
                let p = [
                    centre[0] + radius * a.cos(),
                    centre[1] + radius * a.sin(),
                    centre[2] + height,
                ];
                // Look at the centre: yaw towards it, pitch down by atan(height / radius).
                let yaw = a + std::f64::consts::PI;
                let pitch = height.atan2(radius);
                Pose::from_ypr(yaw, pitch, 0.0, p)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drive_and_turntable_poses() {
        let d = Trajectory::Drive {
            start: [1.0, 2.0, 1.5],
            velocity: [0.0, 5.0, 0.0],
            yaw_deg: None,
            pitch_deg: 0.0,
        };
        let p = d.pose(4, 10.0);
        assert!((p.translation[1] - 4.0).abs() < 1e-12);
        let fwd = p.rotate([1.0, 0.0, 0.0]);
        assert!((fwd[1] - 1.0).abs() < 1e-12, "heading follows velocity");
        let t = Trajectory::Turntable {
            centre: [0.0, 0.0, 0.5],
            radius: 3.0,
            height: 1.0,
            start_deg: 0.0,
            deg_per_frame: 90.0,
        };
        for k in 0..4 {
            let p = t.pose(k, 10.0);
            // Forward axis points at the centre.
            let f = p.rotate([1.0, 0.0, 0.0]);
            let to_c = [-p.translation[0], -p.translation[1], 0.5 - p.translation[2]];
            let l = (to_c[0] * to_c[0] + to_c[1] * to_c[1] + to_c[2] * to_c[2]).sqrt();
            let cos = (f[0] * to_c[0] + f[1] * to_c[1] + f[2] * to_c[2]) / l;
            assert!((cos - 1.0).abs() < 1e-9, "frame {k}: {cos}");
        }
    }
}
