//! File formats: point clouds (xyz, ply, pcd, npy) and meshes (off/coff, obj, ply), chosen by
//! extension (case-insensitive), plus atomic writes and the wire-frame codecs.
//!
//! | extension      | read cloud | write cloud | read mesh | write mesh |
//! |----------------|------------|-------------|-----------|------------|
//! | `.xyz`, `.txt` | yes        | text        |           |            |
//! | `.ply`         | ascii, binary LE/BE | binary LE | ascii, binary LE/BE | binary LE |
//! | `.pcd`         | ascii, binary, binary_compressed | binary | |        |
//! | `.npy`         | v1–v3, f4/f8, either order | v1 `<f4` | |           |
//! | `.off`         |            |             | OFF, COFF, NOFF, … | OFF |
//! | `.obj`         |            |             | yes       | yes        |
//!
//! Readers load the whole file, check declared counts against its size before allocating,
//! and report malformed content as [`Error::Malformed`] naming the line or byte offset.
//! NaN/inf coordinates are read as they are; validation is the caller's choice
//! ([`PointCloud::check_finite_nonempty`]). Every writer goes through
//! [`atomic::write_atomic`], so a failed write never leaves a partial file.

pub mod atomic;
pub(crate) mod columns;
pub mod frame;
pub(crate) mod lzf;
pub mod npy;
pub mod obj;
pub mod off;
pub mod pcd;
pub mod ply;
pub(crate) mod text;
pub mod xyz;

use crate::error::{Error, Result};
use crate::geometry::{PointCloud, TriMesh};
use std::path::Path;

/// Point-cloud formats by extension, as listed in errors.
pub const CLOUD_EXTENSIONS: &str = ".xyz, .txt, .ply, .pcd, .npy";
/// Mesh formats by extension, as listed in errors.
pub const MESH_EXTENSIONS: &str = ".off, .obj, .ply";

/// A point-cloud file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CloudFormat {
    Xyz,
    Ply,
    Pcd,
    Npy,
}

/// A mesh file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    Off,
    Obj,
    Ply,
}

fn extension(path: &Path) -> String {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
}

/// The cloud format of `path` from its extension (case-insensitive).
pub fn cloud_format(path: &Path) -> Result<CloudFormat> {
    let ext = extension(path);
    Ok(match ext.as_str() {
        "xyz" | "txt" => CloudFormat::Xyz,
        "ply" => CloudFormat::Ply,
        "pcd" => CloudFormat::Pcd,
        "npy" => CloudFormat::Npy,
        _ => {
            return Err(Error::UnsupportedFormat {
                path: path.to_path_buf(),
                ext,
                supported: CLOUD_EXTENSIONS,
            });
        }
    })
}

/// The mesh format of `path` from its extension (case-insensitive).
pub fn mesh_format(path: &Path) -> Result<MeshFormat> {
    let ext = extension(path);
    Ok(match ext.as_str() {
        "off" => MeshFormat::Off,
        "obj" => MeshFormat::Obj,
        "ply" => MeshFormat::Ply,
        _ => {
            return Err(Error::UnsupportedFormat {
                path: path.to_path_buf(),
                ext,
                supported: MESH_EXTENSIONS,
            });
        }
    })
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Reads a point cloud; the format comes from the extension (`.xyz`/`.txt`, `.ply`, `.pcd`,
/// `.npy`). Positions are f32 in the file's own frame and unit; other per-point values
/// become attributes (see each format module for names and types).
pub fn read_cloud(path: &Path) -> Result<PointCloud> {
    let format = cloud_format(path)?;
    let _span = tracing::info_span!("read_cloud", path = %path.display()).entered();
    let t = std::time::Instant::now();
    let data = read_bytes(path)?;
    let cloud = match format {
        CloudFormat::Xyz => xyz::parse(&data, path)?,
        CloudFormat::Ply => ply::parse_cloud(&data, path)?,
        CloudFormat::Pcd => pcd::parse(&data, path)?,
        CloudFormat::Npy => npy::parse(&data, path)?,
    };
    tracing::debug!(points = cloud.len(), attributes = cloud.attributes.len(), elapsed = ?t.elapsed(), "read");
    Ok(cloud)
}

/// Writes a point cloud atomically (temp file + rename); format from the extension.
/// PLY is written binary little-endian, PCD `DATA binary`, NPY `<f4`, XYZ as text; use the
/// format modules' `write_*_to` functions for other encodings.
pub fn write_cloud(path: &Path, cloud: &PointCloud) -> Result<()> {
    let format = cloud_format(path)?;
    cloud.validate_attributes()?;
    let _span =
        tracing::info_span!("write_cloud", path = %path.display(), points = cloud.len()).entered();
    atomic::write_atomic(path, |w| {
        match format {
            CloudFormat::Xyz => xyz::write(w, cloud),
            CloudFormat::Ply => ply::write_cloud_to(w, cloud, ply::PlyEncoding::BinaryLittleEndian),
            CloudFormat::Pcd => pcd::write_cloud_to(w, cloud, pcd::PcdEncoding::Binary),
            CloudFormat::Npy => npy::write(w, cloud),
        }
        .map_err(|e| Error::io(path, e))
    })
}

/// Reads a triangle mesh (`.off` incl. COFF, `.obj`, `.ply`); polygons are fan-triangulated.
/// Every face index is checked against the vertex count.
pub fn read_mesh(path: &Path) -> Result<TriMesh> {
    let format = mesh_format(path)?;
    let _span = tracing::info_span!("read_mesh", path = %path.display()).entered();
    let data = read_bytes(path)?;
    let mesh = match format {
        MeshFormat::Off => off::parse(&data, path)?,
        MeshFormat::Obj => obj::parse(&data, path)?,
        MeshFormat::Ply => ply::parse_mesh(&data, path)?,
    };
    tracing::debug!(
        vertices = mesh.vertices.len(),
        faces = mesh.faces.len(),
        "read"
    );
    Ok(mesh)
}

/// Writes a triangle mesh atomically (`.off`, `.obj`, `.ply` binary little-endian).
pub fn write_mesh(path: &Path, mesh: &TriMesh) -> Result<()> {
    let format = mesh_format(path)?;
    // Never write a mesh whose faces name missing vertices.
    let n = mesh.vertices.len();
    if let Some((i, f)) =
        (mesh.faces.iter().enumerate()).find(|(_, f)| f.iter().any(|&v| v as usize >= n))
    {
        return Err(Error::Mismatch(format!(
            "face {i} refers to vertex {f:?} but the mesh has {n} vertices"
        )));
    }
    let _span = tracing::info_span!("write_mesh", path = %path.display()).entered();
    atomic::write_atomic(path, |w| {
        match format {
            MeshFormat::Off => off::write(w, mesh),
            MeshFormat::Obj => obj::write(w, mesh),
            MeshFormat::Ply => ply::write_mesh_to(w, mesh, ply::PlyEncoding::BinaryLittleEndian),
        }
        .map_err(|e| Error::io(path, e))
    })
}
