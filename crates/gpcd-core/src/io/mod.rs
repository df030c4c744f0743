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

pub mod alloc;
pub mod atomic;
pub(crate) mod columns;
pub mod dataset;
pub mod frame;
pub(crate) mod lzf;
pub mod npy;
pub mod obj;
pub mod off;
pub mod pcd;
pub mod ply;
pub(crate) mod text;
pub mod torch;
pub mod xyz;

use crate::error::{Error, Result};
use crate::geometry::{PointCloud, TriMesh};
use std::path::{Path, PathBuf};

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

/// The plain files directly inside `dir` whose extension is one of `extensions` (compared
/// without regard to case), sorted by path. Entries that cannot be read are skipped.
pub fn files_with_extension(dir: &Path, extensions: &[&str]) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| extensions.iter().any(|x| e.eq_ignore_ascii_case(x)))
                && p.is_file()
        })
        .collect();
    files.sort();
    Ok(files)
}

#[cfg(test)]
mod robustness {
    //! Every prefix and many random corruptions of a valid file, in every format and
    //! encoding, must parse to `Ok` or `Err` — never panic, never allocate absurdly.

    use super::*;
    use crate::geometry::{AttributeData, primitives};
    use crate::util::Rng;

    type Parser = fn(&[u8], &Path) -> Result<()>;

    fn fixtures() -> Vec<(&'static str, Vec<u8>, Parser)> {
        let mesh = primitives::icosphere(1.0, 0);
        let cloud = PointCloud::new(mesh.vertices.clone())
            .with_attribute("i", AttributeData::U16((0..12).collect()))
            .unwrap()
            .with_attribute(
                "t",
                AttributeData::F64((0..12).map(|v| v as f64 * 0.1).collect()),
            )
            .unwrap();
        let p = Path::new("f");
        let mut out: Vec<(&'static str, Vec<u8>, Parser)> = Vec::new();
        let buf = |f: &dyn Fn(&mut Vec<u8>) -> std::io::Result<()>| {
            let mut v = Vec::new();
            f(&mut v).unwrap();
            v
        };
        for (name, enc) in [
            ("ply ascii", ply::PlyEncoding::Ascii),
            ("ply le", ply::PlyEncoding::BinaryLittleEndian),
            ("ply be", ply::PlyEncoding::BinaryBigEndian),
        ] {
            out.push((name, buf(&|w| ply::write_mesh_to(w, &mesh, enc)), |d, p| {
                ply::parse_mesh(d, p).map(|_| ())
            }));
            out.push((
                name,
                buf(&|w| ply::write_cloud_to(w, &cloud, enc)),
                |d, p| ply::parse_cloud(d, p).map(|_| ()),
            ));
        }
        for enc in [pcd::PcdEncoding::Ascii, pcd::PcdEncoding::Binary] {
            out.push((
                "pcd",
                buf(&|w| pcd::write_cloud_to(w, &cloud, enc)),
                |d, p| pcd::parse(d, p).map(|_| ()),
            ));
        }
        // binary_compressed: the binary file's records transposed per field, LZF-packed.
        let n = cloud.len();
        let mut soa = Vec::new();
        for a in 0..3 {
            for q in &cloud.xyz {
                soa.extend_from_slice(&q[a].to_le_bytes());
            }
        }
        for a in &cloud.attributes {
            for i in 0..n {
                columns::write_bin(&a.data, i, false, &mut soa).unwrap();
            }
        }
        let comp = lzf::compress(&soa);
        let mut f = format!(
            "VERSION 0.7\nFIELDS x y z i t\nSIZE 4 4 4 2 8\nTYPE F F F U F\nCOUNT 1 1 1 1 1\n\
WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary_compressed\n"
        )
        .into_bytes();
        f.extend_from_slice(&(comp.len() as u32).to_le_bytes());
        f.extend_from_slice(&(soa.len() as u32).to_le_bytes());
        f.extend_from_slice(&comp);
        let back = pcd::parse(&f, p).unwrap();
        assert_eq!(back, cloud);
        out.push(("pcd compressed", f, |d, p| pcd::parse(d, p).map(|_| ())));
        out.push(("npy", buf(&|w| npy::write(w, &cloud)), |d, p| {
            npy::parse(d, p).map(|_| ())
        }));
        out.push(("xyz", buf(&|w| xyz::write(w, &cloud)), |d, p| {
            xyz::parse(d, p).map(|_| ())
        }));
        out.push(("off", buf(&|w| off::write(w, &mesh)), |d, p| {
            off::parse(d, p).map(|_| ())
        }));
        out.push(("obj", buf(&|w| obj::write(w, &mesh)), |d, p| {
            obj::parse(d, p).map(|_| ())
        }));
        out
    }

    #[test]
    fn truncations_and_corruptions_never_panic() {
        let p = Path::new("f");
        let mut rng = Rng::new(42);
        for (name, data, parse) in fixtures() {
            assert!(
                parse(&data, p).is_ok(),
                "{name}: the fixture itself must parse"
            );
            let mut short_failures = 0;
            for len in 0..data.len() {
                if parse(&data[..len], p).is_err() {
                    short_failures += 1;
                }
            }
            // Formats with declared counts notice most truncations (a text file cut at a line
            // boundary may still be valid); OBJ and XYZ declare nothing, so any prefix that
            // ends on a whole line is a valid smaller file.
            let declares_counts = !matches!(name, "obj" | "xyz");
            assert!(
                !declares_counts || short_failures * 2 > data.len(),
                "{name}: {short_failures} of {}",
                data.len()
            );
            for _ in 0..5000 {
                let mut d = data.clone();
                for _ in 0..1 + rng.below(4) {
                    let i = rng.below(d.len());
                    d[i] = match rng.below(4) {
                        0 => 0xff,
                        1 => b'9',
                        2 => b'\n',
                        _ => rng.next_u64() as u8,
                    };
                }
                let _ = parse(&d, p);
            }
        }
    }
}
