//! File I/O on real data: every shared CGAL mesh and the PU-Net test meshes load (and survive
//! a write/read round trip through every mesh format), every cloud format round-trips through
//! the extension dispatch, and bad paths give clear errors.

use gpcd::Error;
use gpcd::geometry::{AttributeData, PointCloud, TriMesh};
use gpcd::io::{read_cloud, read_mesh, write_cloud, write_mesh};
use std::path::{Path, PathBuf};

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gpcd-io-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Vertex and face counts from an OFF header, parsed independently of the reader (skip
/// comments/blank lines; counts follow the keyword, on its line or the next).
fn off_counts(path: &Path) -> (usize, usize) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut toks = text
        .lines()
        .map(|l| l.split('#').next().unwrap_or(""))
        .flat_map(|l| l.split_whitespace())
        .skip_while(|t| t.ends_with("OFF"));
    let nv = toks.next().unwrap().parse().unwrap();
    let nf = toks.next().unwrap().parse().unwrap();
    (nv, nf)
}

fn check_mesh_dir(dir: &Path, tag: &str) -> usize {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("off")))
        .collect();
    files.sort();
    let out = tmp_dir(tag);
    for path in &files {
        let m = read_mesh(path).unwrap_or_else(|e| panic!("{e}"));
        let (nv, nf) = off_counts(path);
        assert_eq!(m.vertices.len(), nv, "{}", path.display());
        // Triangles only in these files, so the triangle count is the declared face count.
        assert_eq!(m.faces.len(), nf, "{}", path.display());
        assert!(m.vertices.iter().flatten().all(|c| c.is_finite()));
        assert!(m.area() > 0.0, "{}", path.display());
        TriMesh::new(m.vertices.clone(), m.faces.clone()).unwrap();
        for ext in ["ply", "obj", "off"] {
            let p = out.join(format!("m.{ext}"));
            write_mesh(&p, &m).unwrap();
            // Compare without printing whole meshes on failure.
            let back = read_mesh(&p).unwrap();
            assert!(back == m, "{} changed via .{ext}", path.display());
        }
    }
    std::fs::remove_dir_all(&out).unwrap();
    files.len()
}

#[test]
fn every_shared_cgal_mesh_loads_and_round_trips() {
    let Some(dir) =
        gpcd::util::paths::shared_or_skip("data/cgal-meshes", "every_shared_cgal_mesh_loads")
    else {
        return;
    };
    let n = check_mesh_dir(&dir, "cgal");
    assert!(n >= 20, "only {n} meshes in {}", dir.display());
    // dino.off is COFF (RGBA per vertex).
    let dino = dir.join("dino.off");
    if dino.exists() {
        assert!(std::fs::read_to_string(&dino).unwrap().starts_with("COFF"));
        assert_eq!(
            read_mesh(&dino).unwrap().vertices.len(),
            off_counts(&dino).0
        );
    }
}

fn punet_dir() -> Option<PathBuf> {
    let d = std::env::var_os("GPCD_PUNET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/work/data/PointCloudDenoise-data"));
    if d.join("PUNet").is_dir() {
        Some(d)
    } else {
        eprintln!(
            "SKIP PU-Net tests: {} not found (set GPCD_PUNET_DIR to the score-denoise data folder)",
            d.display()
        );
        None
    }
}

#[test]
fn punet_test_meshes_and_clouds_load() {
    let Some(d) = punet_dir() else {
        return;
    };
    let meshes = d.join("PUNet/meshes/test");
    assert!(check_mesh_dir(&meshes, "punet") >= 20);
    let cloud = d.join("PUNet/pointclouds/test/10000_poisson/camel.xyz");
    if cloud.exists() {
        let c = read_cloud(&cloud).unwrap();
        assert_eq!(c.len(), 10000);
        c.check_finite_nonempty("camel").unwrap();
    }
}

#[test]
fn every_cloud_format_round_trips_through_the_extension() {
    let dir = tmp_dir("clouds");
    let pts: Vec<[f32; 3]> = (0..257)
        .map(|i| {
            let t = i as f32 * 0.37;
            [t.sin(), t.cos() * 1e-3, t * 1e5]
        })
        .collect();
    let c = PointCloud::new(pts.clone())
        .with_attribute(
            "intensity",
            AttributeData::F32((0..257).map(|i| i as f32 / 7.0).collect()),
        )
        .unwrap();
    for name in ["a.xyz", "a.TXT", "a.ply", "a.PLY", "a.pcd", "a.npy"] {
        let p = dir.join(name);
        write_cloud(&p, &c).unwrap();
        let back = read_cloud(&p).unwrap();
        assert_eq!(back.xyz, pts, "{name}");
        // Headerless formats name extra columns by index, the others keep the name.
        let attr = back.attribute("intensity").or_else(|| back.attribute("c3"));
        assert_eq!(attr, c.attribute("intensity"), "{name}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_paths_and_extensions_are_clear_errors() {
    let dir = tmp_dir("bad");
    let e = read_cloud(&dir.join("x.las2")).unwrap_err();
    assert!(matches!(e, Error::UnsupportedFormat { .. }));
    let msg = e.to_string();
    assert!(msg.contains(".xyz") && msg.contains(".npy"), "{msg}");
    let e = read_mesh(&dir.join("x.stl")).unwrap_err().to_string();
    assert!(e.contains(".off") && e.contains(".obj"), "{e}");
    let e = read_cloud(&dir.join("noext")).unwrap_err();
    assert!(matches!(e, Error::UnsupportedFormat { .. }));
    let e = read_cloud(&dir.join("missing.xyz")).unwrap_err();
    assert!(matches!(e, Error::Io { .. }), "{e}");
    // Writing into a folder that does not exist fails cleanly and leaves nothing behind.
    let e = write_cloud(&dir.join("nope/out.xyz"), &PointCloud::new(vec![[0.0; 3]]));
    assert!(e.is_err());
    // A mesh with a dangling face index is refused before anything is written.
    let bad = TriMesh {
        vertices: vec![[0.0; 3]; 2],
        faces: vec![[0, 1, 2]],
    };
    let target = dir.join("bad.off");
    assert!(matches!(write_mesh(&target, &bad), Err(Error::Mismatch(_))));
    assert!(!target.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}
