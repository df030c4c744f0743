//! Cross-check of the metrics against the PU-Net evaluation convention (issue 2).
//!
//! 1. Our own PU-Net-style case: a CGAL mesh Poisson-disk sampled to 10K points (the GT),
//!    2 % Gaussian noise (the prediction), evaluated with `gpcd::metrics::evaluate`.
//! 2. The published noisy input of the PU-Net test set against its GT cloud and mesh.
//!
//! Usage: cargo run --release --no-default-features --example punet_crosscheck [-- SHAPE ...]
//! Reads ../shared/data/cgal-meshes and $PUNET_DIR (default /work/data/PointCloudDenoise-data)
//! at run time; prints CD, P2M ×1e4 and Uni ×1e3. Skips a part whose files are absent.

use gpcd::geometry::{Point3, TriMesh, sampling::poisson_disk};
use gpcd::metrics::{UniformityConfig, evaluate};
use gpcd::noise::{NoiseKind, add_noise};
use std::path::{Path, PathBuf};

fn read_xyz(path: &Path) -> Vec<Point3> {
    gpcd::io::read_cloud(path)
        .unwrap_or_else(|e| panic!("{e}"))
        .xyz
}

fn read_off(path: &Path) -> TriMesh {
    gpcd::io::read_mesh(path).unwrap_or_else(|e| panic!("{e}"))
}

fn line(label: &str, r: &gpcd::metrics::EvalReport) {
    println!(
        "{label:<44} CD {:.3}  P2M {:.3}  (x1e4)   Uni {:.3} (x1e3, {} skipped)   HD {:.4}",
        r.cd * 1e4,
        r.p2m.unwrap_or(f64::NAN) * 1e4,
        r.uni * 1e3,
        r.uni_skipped,
        r.hausdorff
    );
}

fn main() {
    let punet = PathBuf::from(
        std::env::var("PUNET_DIR").unwrap_or_else(|_| "/work/data/PointCloudDenoise-data".into()),
    );
    let args: Vec<String> = std::env::args().skip(1).collect();
    let shapes: Vec<String> = match args.first().map(String::as_str) {
        None => vec!["camel".to_string()],
        Some("all") => {
            let mut v: Vec<String> = std::fs::read_dir(punet.join("PUNet/meshes/test"))
                .map(|d| {
                    d.filter_map(|e| e.ok())
                        .filter_map(|e| {
                            e.file_name()
                                .to_str()?
                                .strip_suffix(".off")
                                .map(String::from)
                        })
                        .collect()
                })
                .unwrap_or_default();
            v.sort();
            v
        }
        Some(_) => args.clone(),
    };
    let cfg = UniformityConfig::default();
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    for shape in &shapes {
        let cgal = gpcd::util::paths::shared_path(&format!("data/cgal-meshes/{shape}.off"));
        let noisy = punet.join(format!("examples/PUNet_10000_poisson_0.02/{shape}.xyz"));
        let gt = punet.join(format!("PUNet/pointclouds/test/10000_poisson/{shape}.xyz"));
        let mesh_p = punet.join(format!("PUNet/meshes/test/{shape}.off"));
        // Our case: the CGAL mesh when the shared folder has it, else the PU-Net mesh.
        let src = cgal
            .map(|p| (p, "CGAL"))
            .or_else(|| mesh_p.exists().then(|| (mesh_p.clone(), "PU-Net")));
        if let Some((p, which)) = src {
            let mesh = read_off(&p);
            let mesh = mesh.transformed(&mesh.unit_sphere().unwrap());
            let gt = poisson_disk(&mesh, 10_000, 1).unwrap();
            let mut pred = gt.clone();
            add_noise(&mut pred, NoiseKind::Gaussian, 0.02, 101);
            let r = evaluate(&pred, &gt, Some(&mesh), &cfg).unwrap();
            line(&format!("{shape}: ours ({which} mesh, PD 10K + 2%)"), &r);
            ours.push(r);
        } else {
            println!("SKIP {shape}: no mesh");
        }
        if noisy.exists() && gt.exists() && mesh_p.exists() {
            let (noisy, gt, mesh) = (read_xyz(&noisy), read_xyz(&gt), read_off(&mesh_p));
            let r = evaluate(&noisy, &gt, Some(&mesh), &cfg).unwrap();
            line(&format!("{shape}: published noisy input vs GT"), &r);
            theirs.push(r);
        } else {
            println!("SKIP {shape}: PU-Net files not under {}", punet.display());
        }
    }
    for (label, rs) in [("mean ours", &ours), ("mean published", &theirs)] {
        if rs.is_empty() {
            continue;
        }
        let n = rs.len() as f64;
        let m = |f: &dyn Fn(&gpcd::metrics::EvalReport) -> f64| rs.iter().map(f).sum::<f64>() / n;
        println!(
            "{label:<44} CD {:.3}  P2M {:.3}  (x1e4)   Uni {:.3} (x1e3)   over {} shapes",
            m(&|r| r.cd) * 1e4,
            m(&|r| r.p2m.unwrap_or(f64::NAN)) * 1e4,
            m(&|r| r.uni) * 1e3,
            rs.len()
        );
    }
}
