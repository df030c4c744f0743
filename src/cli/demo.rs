//! `gpcd demo`: the end-to-end job on an embedded default — sample a mesh, add noise,
//! denoise with the best available method, evaluate before and after.

use crate::cli::common::{load_mesh, save_cloud};
use anyhow::{Context, bail};
use gpcd::denoise::{Engine, EngineConfig};
use gpcd::geometry::{Normalization, PointCloud, TriMesh, primitives};
use gpcd::metrics::{EvalReport, UniformityConfig};
use gpcd::model::registry::{self, MethodSpec};
use gpcd::noise::NoiseKind;
use std::path::PathBuf;
use std::time::Instant;

/// The shared mesh used when `--mesh` is not given (a PU-Net test shape).
const DEFAULT_SHARED_MESH: &str = "data/cgal-meshes/camel.off";

/// Run the whole pipeline once: sample a mesh, add noise, denoise, evaluate.
///
/// The mesh (default: ../shared/data/cgal-meshes/camel.off, or a procedural torus when the
/// shared folder is absent) is normalised to the unit sphere (bounding-box centre of the
/// vertices, max vertex norm) and sampled with N Poisson-disk points (the ground truth,
/// seed S). Noise of `--kind` at `--level` × the GT's bounding-sphere radius is added (seed
/// S + 1), the best available denoiser runs through the tiling engine, and CD / P2M / Uni /
/// Hausdorff of the noisy and the denoised cloud are printed (papers' scaling: CD, P2M ×1e4,
/// Uni ×1e3). The mesh and the three clouds are written to `--out`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Mesh to sample (.off, .obj, .ply). Default: the shared camel.off, else a torus.
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Ground-truth points (exact count).
    #[arg(long, default_value_t = 10_000)]
    pub points: usize,
    /// Noise model.
    #[arg(long, value_parser = super::common::named::<NoiseKind>(), default_value = "gaussian")]
    pub kind: NoiseKind,
    /// Noise level as a fraction of the bounding-sphere radius (0.02 = 2 %).
    #[arg(long, default_value_t = 0.02)]
    pub level: f64,
    /// Seed for sampling (the noise uses seed + 1).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Denoising method (see `gpcd methods`). Default: the best available.
    #[arg(long)]
    pub method: Option<String>,
    /// Extra method parameters as key=value (repeatable), e.g. -p coarse_draws=1; they apply
    /// to the method run, chosen or default.
    #[arg(short = 'p', long = "param")]
    pub params: Vec<String>,
    /// Folder for mesh.off, gt.xyz, noisy.xyz and denoised.xyz (created if missing).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
}

fn pick_method(
    requested: Option<&str>,
    params: &[String],
) -> anyhow::Result<Box<dyn gpcd::denoise::Denoiser>> {
    // Without --method: the first of registry::AUTO that builds here.
    let name = match requested {
        Some(name) => name.to_string(),
        None => crate::cli::common::auto_method()?,
    };
    let mut spec = MethodSpec::named(&name);
    spec.params = super::denoise::parse_params(params)?;
    Ok(registry::build(&spec)?)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.points < 100 || args.points > 1_000_000 {
        bail!("invalid --points {}: need 100 to 1000000", args.points);
    }
    if !(0.0..=1.0).contains(&args.level) {
        bail!(
            "invalid --level {}: need 0 to 1 (a fraction of the radius)",
            args.level
        );
    }
    let (mesh, mesh_name): (TriMesh, String) = match &args.mesh {
        Some(p) => (load_mesh(p, "--mesh")?, p.display().to_string()),
        None => match gpcd::util::paths::shared_path(DEFAULT_SHARED_MESH) {
            Some(p) => (load_mesh(&p, "default mesh")?, p.display().to_string()),
            None => (
                primitives::torus(1.0, 0.35, 96, 48),
                "procedural torus (R 1, r 0.35; ../shared not found)".to_string(),
            ),
        },
    };
    // Inputs are checked before any method is built, so bad input gives one error line.
    let denoiser = pick_method(args.method.as_deref(), &args.params)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;

    let mesh = mesh.transformed(&mesh.unit_sphere()?);
    let t = Instant::now();
    let gt = gpcd::geometry::sampling::poisson_disk(&mesh, args.points, args.seed)?;
    let t_sample = t.elapsed();
    let radius = Normalization::unit_sphere(&gt)?.scale;
    let s = (args.level * radius) as f32;
    let mut noisy = gt.clone();
    gpcd::noise::add_noise(&mut noisy, args.kind, s, args.seed.wrapping_add(1));

    let t = Instant::now();
    let out = Engine::run(denoiser.as_ref(), &noisy, &EngineConfig::default())?;
    let t_denoise = t.elapsed();
    let denoised = out.points;

    let uni = UniformityConfig::default();
    let t = Instant::now();
    let before = gpcd::metrics::evaluate(&noisy, &gt, Some(&mesh), &uni)?;
    let after = gpcd::metrics::evaluate(&denoised, &gt, Some(&mesh), &uni)?;
    let t_eval = t.elapsed();

    gpcd::io::write_mesh(&args.out.join("mesh.off"), &mesh)?;
    save_cloud(&args.out.join("gt.xyz"), &PointCloud::new(gt))?;
    save_cloud(&args.out.join("noisy.xyz"), &PointCloud::new(noisy))?;
    save_cloud(&args.out.join("denoised.xyz"), &PointCloud::new(denoised))?;

    println!(
        "mesh:    {mesh_name} ({} vertices, {} triangles), normalised to the unit sphere",
        mesh.vertices.len(),
        mesh.faces.len()
    );
    println!(
        "gt:      {} Poisson-disk points, seed {} ({:.2} s)",
        args.points,
        args.seed,
        t_sample.as_secs_f64()
    );
    println!(
        "noise:   {}, level {} of the radius (s = {s:.4}), seed {}",
        args.kind.name(),
        args.level,
        args.seed.wrapping_add(1)
    );
    println!(
        "method:  {} ({} tiles, {:.2} s); metrics {:.2} s",
        denoiser.name(),
        out.report.tiles,
        t_denoise.as_secs_f64(),
        t_eval.as_secs_f64()
    );
    println!(
        "\n{:<10} {:>10} {:>10} {:>10} {:>10}",
        "cloud", "CD ×1e4", "P2M ×1e4", "Uni ×1e3", "Hausdorff"
    );
    for (name, r) in [("noisy", &before), (denoiser.name(), &after)] {
        println!("{}", row(name, r));
    }
    println!(
        "\nwrote {}/{{mesh.off, gt.xyz, noisy.xyz, denoised.xyz}}; re-evaluate with\n  \
gpcd eval --pred {0}/denoised.xyz --gt {0}/gt.xyz --mesh {0}/mesh.off",
        args.out.display()
    );
    Ok(())
}

fn row(name: &str, r: &EvalReport) -> String {
    format!(
        "{name:<10} {:>10.4} {:>10.4} {:>10.4} {:>10.4}",
        r.cd * 1e4,
        r.p2m.unwrap_or(f64::NAN) * 1e4,
        r.uni * 1e3,
        r.hausdorff
    )
}
