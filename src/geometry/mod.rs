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
pub mod sampling;
pub mod triangle;

pub use bvh::{Bvh, ClosestHit, RayHit};
pub use cloud::{Attribute, AttributeData, Normalization, PointCloud, bbox_centre};
pub use fps::farthest_point_sampling;
pub use knn::{KnnIndex, Neighbours};
pub use mesh::TriMesh;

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
pub(crate) fn cross(a: Point3, b: Point3) -> Point3 {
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
