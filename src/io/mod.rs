//! File formats: point clouds (xyz, ply, pcd, npy) and meshes (off/coff, obj, ply), chosen by
//! extension, plus atomic writes. (Readers and writers being written; signatures are fixed.)

pub mod atomic;
pub mod frame;
pub mod torch;

use crate::error::Result;
use crate::geometry::{PointCloud, TriMesh};
use std::path::Path;

/// Reads a point cloud; the format comes from the extension (`.xyz`/`.txt`, `.ply`, `.pcd`, `.npy`).
pub fn read_cloud(path: &Path) -> Result<PointCloud> {
    unimplemented!("io::read_cloud is being written ({})", path.display())
}

/// Writes a point cloud atomically (temp file + rename); format from the extension.
pub fn write_cloud(path: &Path, cloud: &PointCloud) -> Result<()> {
    unimplemented!(
        "io::write_cloud is being written ({}, {} points)",
        path.display(),
        cloud.len()
    )
}

/// Reads a triangle mesh (`.off` incl. COFF, `.obj`, `.ply`); polygons are fan-triangulated.
pub fn read_mesh(path: &Path) -> Result<TriMesh> {
    unimplemented!("io::read_mesh is being written ({})", path.display())
}

/// Writes a triangle mesh atomically (`.off`, `.obj`, `.ply`).
pub fn write_mesh(path: &Path, mesh: &TriMesh) -> Result<()> {
    unimplemented!(
        "io::write_mesh is being written ({}, {} faces)",
        path.display(),
        mesh.faces.len()
    )
}
