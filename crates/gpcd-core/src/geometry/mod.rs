//! Geometry: point clouds, normalisation, spatial queries, meshes and sampling.
//!
//! Coordinates are f32 xyz in whatever frame and unit the data came in, unless a function
//! says otherwise; metric code normalises with [`Normalization`] first.

pub mod bvh;
pub mod cloud;
pub mod fps;
pub mod knn;
pub mod mesh;
pub mod primitives;
pub mod range_image;
pub mod sampling;
pub mod triangle;

pub use bvh::{Bvh, ClosestHit, RayHit};
pub use cloud::{Attribute, AttributeData, Normalization, PointCloud, bbox_centre};
pub use fps::farthest_point_sampling;
pub use knn::{KnnIndex, Neighbours};
pub use mesh::TriMesh;
pub use range_image::{GridLayout, GridPos, RangeImage};

/// A 3-vector of f32 (a point or a direction).
pub type Point3 = [f32; 3];

#[inline]
pub(crate) fn sub(a: Point3, b: Point3) -> Point3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub(crate) fn dot(a: Point3, b: Point3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub fn cross(a: Point3, b: Point3) -> Point3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Squared Euclidean distance.
#[inline]
pub fn dist2(a: Point3, b: Point3) -> f32 {
    let d = sub(a, b);
    dot(d, d)
}

/// A uniformly random rotation matrix (from a random unit quaternion).
pub fn random_rotation(rng: &mut crate::util::Rng) -> [[f32; 3]; 3] {
    let (u1, u2, u3) = (rng.uniform(), rng.uniform(), rng.uniform());
    let tau = std::f64::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (x, y, z, w) = (
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
        b * (tau * u3).cos(),
    );
    let m = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    m.map(|r| r.map(|v| v as f32))
}
