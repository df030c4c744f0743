//! Rigid poses in the world frame (Z up, metres, right-handed) and small vector helpers.
//!
//! The sensor body frame follows ROS REP-103: x forward, y left, z up. A pose maps body
//! coordinates to world coordinates: `p_world = R · p_body + t`.

use gpcd_core::geometry::Point3;
use serde::Serialize;

/// A rotation (row-major 3×3, f64) and a translation in metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Pose {
    /// Rotation matrix, rows first.
    pub rotation: [[f64; 3]; 3],
    /// Translation (the body origin in world coordinates), metres.
    pub translation: [f64; 3],
}

impl Default for Pose {
    fn default() -> Self {
        Pose::IDENTITY
    }
}

impl Pose {
    /// The identity pose.
    pub const IDENTITY: Pose = Pose {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
    };

    /// A pose from yaw (about z), pitch (about the new y, positive = nose **down**, as
    /// aircraft) and roll (about the new x), all in radians: `R = Rz(yaw)·Ry(pitch)·Rx(roll)`.
    pub fn from_ypr(yaw: f64, pitch: f64, roll: f64, translation: [f64; 3]) -> Pose {
        let rz = rot_z(yaw);
        let ry = rot_y(pitch);
        let rx = rot_x(roll);
        Pose {
            rotation: matmul(&matmul(&rz, &ry), &rx),
            translation,
        }
    }

    /// A pose from extrinsic rotations about x, then y, then z (radians): `R = Rz·Ry·Rx`.
    pub fn from_euler_xyz(rx: f64, ry: f64, rz: f64, translation: [f64; 3]) -> Pose {
        Pose {
            rotation: matmul(&matmul(&rot_z(rz), &rot_y(ry)), &rot_x(rx)),
            translation,
        }
    }

    /// Rotates a body vector into the world frame.
    #[inline]
    pub fn rotate(&self, v: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [
            r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
            r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
            r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
        ]
    }

    /// Maps a body point into the world frame.
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let q = self.rotate(p);
        [
            q[0] + self.translation[0],
            q[1] + self.translation[1],
            q[2] + self.translation[2],
        ]
    }

    /// Maps a world point into the body frame (`Rᵀ(p − t)`).
    #[inline]
    pub fn inverse_apply(&self, p: [f64; 3]) -> [f64; 3] {
        let d = [
            p[0] - self.translation[0],
            p[1] - self.translation[1],
            p[2] - self.translation[2],
        ];
        let r = &self.rotation;
        [
            r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
            r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
            r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
        ]
    }

    /// [`Pose::apply`] on an f32 point.
    #[inline]
    pub fn apply_f32(&self, p: Point3) -> Point3 {
        to32(self.apply(to64(p)))
    }
}

fn rot_x(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}
fn rot_y(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}
fn rot_z(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

fn matmul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// Widens an f32 point.
#[inline]
pub fn to64(p: Point3) -> [f64; 3] {
    [p[0] as f64, p[1] as f64, p[2] as f64]
}

/// Narrows an f64 point.
#[inline]
pub fn to32(p: [f64; 3]) -> Point3 {
    [p[0] as f32, p[1] as f32, p[2] as f32]
}

/// Dot product.
#[inline]
pub fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `a + t·v`.
#[inline]
pub fn axpy3(a: [f64; 3], t: f64, v: [f64; 3]) -> [f64; 3] {
    [a[0] + t * v[0], a[1] + t * v[1], a[2] + t * v[2]]
}

/// Unit vector in the direction of `v` (zero stays zero).
#[inline]
pub fn normalize3(v: [f64; 3]) -> [f64; 3] {
    let l = dot3(v, v).sqrt();
    if l > 0.0 {
        [v[0] / l, v[1] / l, v[2] / l]
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_pitch_and_inverse() {
        let p = Pose::from_ypr(std::f64::consts::FRAC_PI_2, 0.0, 0.0, [1.0, 2.0, 3.0]);
        // Body forward (x) points to world +y after a 90° yaw.
        let f = p.rotate([1.0, 0.0, 0.0]);
        assert!((f[0]).abs() < 1e-12 && (f[1] - 1.0).abs() < 1e-12);
        // Positive pitch tilts the nose down.
        let q = Pose::from_ypr(0.0, 0.3, 0.0, [0.0; 3]);
        assert!(q.rotate([1.0, 0.0, 0.0])[2] < 0.0);
        let w = p.apply([0.5, -0.25, 2.0]);
        let b = p.inverse_apply(w);
        assert!((b[0] - 0.5).abs() < 1e-12 && (b[1] + 0.25).abs() < 1e-12);
        assert!((b[2] - 2.0).abs() < 1e-12);
    }
}
