//! The held-out validation shapes of a training data config, written in the score-denoise
//! layout that `gpcd bench-quality --data` reads (see [`gpcd_bench::quality`]).
//!
//! Every choice about a method (a loss term, an activation step, which checkpoint to ship)
//! is made by benchmarking whole clouds of these shapes — never the PU-Net or PCNet test
//! shapes. The sources are the ones the trainers hold out (`data.val_every`), so no
//! trainer ever took a gradient on them.
//!
//! Layout under `out` (all in the unit-sphere frame of the mesh, the frame P2M is measured in):
//! - `PUNet/meshes/test/{shape}.off`,
//! - `PUNet/pointclouds/test/{res}_poisson/{shape}.xyz` (Poisson-disk ground truth),
//! - `examples/PUNet_{res}_poisson_{noise}/{shape}.xyz` (Gaussian noise of `noise` × the GT's
//!   unit-sphere radius, seeded as `bench-quality --noise-model gaussian` seeds it).

use crate::data::MeshSource;
use gpcd_core::error::Result;
use gpcd_core::geometry::PointCloud;
use gpcd_core::noise::NoiseKind;
use gpcd_core::util::Rng;
use rayon::prelude::*;
use std::io::Write;
use std::path::Path;

/// The file stem of a source (`proc/blob-3` → `proc-blob-3`).
pub fn shape_stem(source: &str) -> String {
    source.replace(['/', '\\', ' '], "-")
}

/// Writes the validation sources (`val == true`, first samples only) of `sources` under `out` at every
/// resolution (points per cloud) and noise level (fraction of the unit-sphere radius, as
/// the strings `bench-quality --noise` takes). Returns the shape stems written. Every file
/// is written atomically; existing files are replaced.
pub fn write_val_layout(
    sources: &[MeshSource],
    out: &Path,
    resolutions: &[usize],
    noises: &[String],
    seed: u64,
) -> Result<Vec<String>> {
    let _span = tracing::info_span!("val_layout", out = %out.display()).entered();
    // A mesh's further samples (`data.punet_copies`) would write the same shape again.
    let val: Vec<(usize, &MeshSource)> = sources
        .iter()
        .enumerate()
        .filter(|(_, s)| s.val && s.copy == 1)
        .collect();
    let mesh_dir = out.join("PUNet/meshes/test");
    mkdir(&mesh_dir)?;
    for &res in resolutions {
        mkdir(&out.join(format!("PUNet/pointclouds/test/{res}_poisson")))?;
        for noise in noises {
            mkdir(&out.join(format!("examples/PUNet_{res}_poisson_{noise}")))?;
        }
    }
    let stems: Vec<String> = val
        .par_iter()
        .map(|&(i, s)| -> Result<String> {
            let stem = shape_stem(&s.name);
            let norm = s.mesh.unit_sphere()?;
            let mesh = s.mesh.transformed(&norm);
            gpcd_core::io::write_mesh(&mesh_dir.join(format!("{stem}.off")), &mesh)?;
            for &res in resolutions {
                let sample_seed =
                    Rng::stream(seed ^ 0x5641_4c53_4554, i as u64 ^ (res as u64) << 32).next_u64();
                let gt = gpcd_core::geometry::sampling::poisson_disk(&mesh, res, sample_seed)?;
                gpcd_core::io::write_cloud(
                    &out.join(format!("PUNet/pointclouds/test/{res}_poisson/{stem}.xyz")),
                    &PointCloud::new(gt.clone()),
                )?;
                for noise in noises {
                    let noisy =
                        gpcd_core::noise::synthesize_input(&gt, &stem, NoiseKind::Gaussian, noise)?;
                    gpcd_core::io::write_cloud(
                        &out.join(format!("examples/PUNet_{res}_poisson_{noise}/{stem}.xyz")),
                        &PointCloud::new(noisy),
                    )?;
                }
            }
            Ok(stem)
        })
        .collect::<Result<_>>()?;
    let marker = out.join(gpcd_core::io::dataset::VALSET_MARKER);
    let about = serde_json::json!({
        "what": "held-out training shapes (gpcd train val-set), not the PU-Net test set",
        "shapes": &stems, "resolutions": resolutions, "noises": noises, "seed": seed,
    });
    gpcd_core::io::atomic::write_atomic(&marker, |w| {
        w.write_all(about.to_string().as_bytes())
            .map_err(|e| gpcd_core::error::Error::io(&marker, e))
    })?;
    Ok(stems)
}

fn mkdir(d: &Path) -> Result<()> {
    std::fs::create_dir_all(d).map_err(|e| gpcd_core::error::Error::io(d, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use gpcd_core::geometry::dist2;
    use gpcd_core::geometry::primitives;
    use gpcd_core::io::read_cloud;

    #[test]
    fn writes_only_held_out_shapes_in_the_bench_layout() {
        let dir = std::env::temp_dir().join(format!("gpcd-valset-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mk = |name: &str, val: bool, r: f32| MeshSource {
            name: name.into(),
            mesh: primitives::icosphere(r, 3),
            points: 500,
            val,
            copy: 1,
        };
        let mut copy = mk("proc/b#2", true, 3.0);
        copy.copy = 2;
        let sources = vec![mk("proc/a", false, 1.0), mk("proc/b", true, 3.0), copy];
        let noises = vec!["0.02".to_string()];
        let stems = write_val_layout(&sources, &dir, &[400], &noises, 7).unwrap();
        assert_eq!(stems, vec!["proc-b".to_string()]);
        assert!(gpcd_core::io::dataset::is_validation_set(&dir));
        assert!(!dir.join("PUNet/meshes/test/proc-a.off").exists());
        let read = |rel: &str| read_cloud(&dir.join(rel)).unwrap();
        let gt = read("PUNet/pointclouds/test/400_poisson/proc-b.xyz");
        assert_eq!(gt.len(), 400);
        // Unit-sphere frame of the mesh: the radius-3 sphere is scaled down to radius ≈ 1.
        let rmax = gt
            .xyz
            .iter()
            .map(|p| dist2(*p, [0.0; 3]).sqrt())
            .fold(0.0f32, f32::max);
        assert!((0.9..=1.001).contains(&rmax), "{rmax}");
        let noisy = read("examples/PUNet_400_poisson_0.02/proc-b.xyz");
        assert_eq!(noisy.len(), 400);
        let moved = gt
            .xyz
            .iter()
            .zip(&noisy.xyz)
            .map(|(a, b)| dist2(*a, *b).sqrt() as f64)
            .sum::<f64>()
            / 400.0;
        // Mean displacement of 3-D Gaussian noise with σ = 0.02: 0.02·√(8/π) ≈ 0.032.
        assert!((0.025..0.04).contains(&moved), "{moved}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
