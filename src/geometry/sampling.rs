//! Surface sampling of meshes. (Being written; signatures are fixed.)

use crate::error::Result;
use crate::geometry::{Point3, TriMesh};

/// `n` points uniformly distributed over the surface (area-weighted face choice, uniform
/// barycentrics), with the face index of each sample.
pub fn sample_area_weighted(
    mesh: &TriMesh,
    n: usize,
    seed: u64,
) -> Result<(Vec<Point3>, Vec<u32>)> {
    unimplemented!(
        "sampling::sample_area_weighted is being written ({} faces, {n}, {seed})",
        mesh.faces.len()
    )
}

/// Exactly `n` points with Poisson-disk (blue-noise) spacing over the surface, by weighted
/// sample elimination from a denser area-weighted sample.
pub fn poisson_disk(mesh: &TriMesh, n: usize, seed: u64) -> Result<Vec<Point3>> {
    unimplemented!(
        "sampling::poisson_disk is being written ({} faces, {n}, {seed})",
        mesh.faces.len()
    )
}
