//! `gpcd sample`: Poisson-disk sampling of a mesh surface to an exact point count.

use crate::cli::common::{check_cloud_output, check_mesh_output, load_mesh, save_cloud};
use anyhow::{Context, bail};
use gpcd::geometry::{Normalization, PointCloud};
use std::path::PathBuf;

/// Most points `--points` accepts (the sampler holds a denser candidate set in memory).
const MAX_POINTS: usize = 50_000_000;

/// Sample a mesh surface with exactly N Poisson-disk (blue-noise) points.
///
/// The output is normalised to the unit sphere with the MESH's transform (centre = bounding-box
/// centre of the vertices, scale = largest vertex distance from it), the frame P2M is
/// measured in, so every point lies within radius 1. `--keep-scale` keeps the mesh's own
/// frame and unit. `--mesh-out` writes the mesh in the same frame as the cloud, for
/// `gpcd eval --mesh`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input mesh: .off (OFF/COFF/NOFF…), .obj or .ply. Polygons are fan-triangulated.
    pub mesh: PathBuf,
    /// Exact number of output points.
    #[arg(long, short = 'n', default_value_t = 10_000)]
    pub points: usize,
    /// Random seed; the same seed and mesh give the same points.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output cloud: .xyz/.txt (text), .ply (binary), .pcd (binary) or .npy (float32).
    #[arg(long, short = 'o')]
    pub output: PathBuf,
    /// Keep the mesh's own frame and unit instead of normalising to the unit sphere.
    #[arg(long)]
    pub keep_scale: bool,
    /// Also write the mesh transformed into the output cloud's frame (.off, .obj, .ply).
    #[arg(long)]
    pub mesh_out: Option<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.points == 0 || args.points > MAX_POINTS {
        bail!("invalid --points {}: need 1 to {MAX_POINTS}", args.points);
    }
    check_cloud_output(&args.output)?;
    if let Some(m) = &args.mesh_out {
        check_mesh_output(m)?;
    }
    let mesh = load_mesh(&args.mesh, "mesh")?;
    let t = std::time::Instant::now();
    let mut points = gpcd::geometry::sampling::poisson_disk(&mesh, args.points, args.seed)
        .with_context(|| format!("sampling {}", args.mesh.display()))?;
    let norm = if args.keep_scale {
        Normalization::IDENTITY
    } else {
        mesh.unit_sphere()?
    };
    norm.apply(&mut points);
    tracing::info!(points = points.len(), elapsed = ?t.elapsed(), "sampled");
    save_cloud(&args.output, &PointCloud::new(points))?;
    if let Some(m) = &args.mesh_out {
        gpcd::io::write_mesh(m, &mesh.transformed(&norm))?;
    }
    eprintln!(
        "wrote {} points to {}{}",
        args.points,
        args.output.display(),
        if args.keep_scale {
            " (mesh frame)".to_string()
        } else {
            format!(
                " (unit sphere: centre {:?}, scale {})",
                norm.center, norm.scale
            )
        }
    );
    Ok(())
}
