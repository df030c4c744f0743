//! Input loading and validation shared by the subcommands: every input is checked before any
//! computation starts, so bad input gives one `error: ...` line (exit code 2), never a panic.

use anyhow::{Context, bail};
use gpcd::geometry::cloud::check_points;
use gpcd::geometry::{PointCloud, TriMesh};
use std::path::Path;

/// Reads a cloud and rejects an empty one or one with NaN/inf coordinates. `role` names the
/// input in messages (`--pred`, `input`, …).
pub fn load_cloud(path: &Path, role: &str) -> anyhow::Result<PointCloud> {
    let cloud = gpcd::io::read_cloud(path)?;
    cloud.check_finite_nonempty(&format!("{} ({role})", path.display()))?;
    Ok(cloud)
}

/// Reads a cloud that may hold non-finite points (NaN/inf: organised clouds' missing
/// returns), rejecting an empty one and one with no finite point.
pub fn load_cloud_with_gaps(path: &Path, role: &str) -> anyhow::Result<PointCloud> {
    let cloud = gpcd::io::read_cloud(path)?;
    let what = format!("{} ({role})", path.display());
    if cloud.is_empty() {
        bail!("{what} is empty (no points)");
    }
    if !cloud.xyz.iter().any(|p| p.iter().all(|c| c.is_finite())) {
        bail!(
            "{what}: none of its {} points is finite (all NaN/inf)",
            cloud.len()
        );
    }
    Ok(cloud)
}

/// The range-image grid a cloud declares: organised (PCD `HEIGHT > 1`), else a `ring`
/// attribute; sensor at the origin.
pub fn cloud_grid(cloud: &PointCloud) -> Option<gpcd::geometry::GridLayout> {
    use gpcd::geometry::GridLayout;
    if let Some((h, w)) = cloud.organised {
        return GridLayout::for_frame(&cloud.xyz, h, w, None, [0.0; 3]);
    }
    let ring = cloud.attribute("ring")?;
    let rings: Vec<u32> = (0..ring.len())
        .map(|i| {
            let v = ring.get_f64(i);
            if v.is_finite() && v >= 0.0 && v < u32::MAX as f64 {
                v as u32
            } else {
                u32::MAX
            }
        })
        .collect();
    GridLayout::from_rings(&cloud.xyz, &rings, [0.0; 3])
}

/// Reads a mesh and rejects one without faces, with NaN/inf vertices or with zero area.
/// Resolves `--method auto` ([`gpcd::model::registry::auto`]): the first method that builds
/// here, with one stderr note naming it and why the ones before it were passed over.
pub fn auto_method() -> anyhow::Result<String> {
    let (name, passed) = gpcd::model::registry::auto()?;
    if !passed.is_empty() {
        eprintln!(
            "note: --method auto uses {name}; {} (pass --method to choose)",
            passed.join("; ")
        );
    }
    Ok(name)
}

pub fn load_mesh(path: &Path, role: &str) -> anyhow::Result<TriMesh> {
    let mesh = gpcd::io::read_mesh(path)?;
    let what = format!("{} ({role})", path.display());
    check_points(&mesh.vertices, &format!("{what} vertex list"))?;
    if mesh.faces.is_empty() {
        bail!("{what} has no faces");
    }
    if mesh.area() <= 0.0 {
        bail!("{what} has zero surface area");
    }
    Ok(mesh)
}

/// Fails early when `path` does not name a writable cloud format or its folder is missing
/// (before any work is done).
pub fn check_cloud_output(path: &Path) -> anyhow::Result<()> {
    gpcd::io::cloud_format(path)?;
    check_folder(path)
}

/// Fails early when `path` does not name a writable mesh format or its folder is missing.
pub fn check_mesh_output(path: &Path) -> anyhow::Result<()> {
    gpcd::io::mesh_format(path)?;
    check_folder(path)
}

fn check_folder(path: &Path) -> anyhow::Result<()> {
    match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(dir) if !dir.is_dir() => {
            bail!(
                "cannot write {}: folder {} does not exist",
                path.display(),
                dir.display()
            )
        }
        _ => Ok(()),
    }
}

/// Writes a cloud, naming the file on failure.
pub fn save_cloud(path: &Path, cloud: &PointCloud) -> anyhow::Result<()> {
    gpcd::io::write_cloud(path, cloud).with_context(|| format!("cannot write {}", path.display()))
}

/// A library enum the command line offers by name. The libraries carry no clap derives: each
/// enum lists its values (`ALL`) and spells them (`name`), and [`named`] turns that into a
/// clap parser with the possible values shown in `--help`.
pub trait Named: Copy + Send + Sync + 'static {
    /// Every value, in the order `--help` lists them.
    fn all() -> &'static [Self];
    /// The command-line spelling.
    fn name(self) -> &'static str;
    /// One line for `--help`.
    fn describe(self) -> &'static str;
}

/// `Named` for library enums that have `ALL` and `name()`.
macro_rules! named_enums {
    ($($t:ty),*) => {$(
        impl Named for $t {
            fn all() -> &'static [Self] {
                &<$t>::ALL
            }
            fn name(self) -> &'static str {
                <$t>::name(self)
            }
            fn describe(self) -> &'static str {
                <$t>::describe(self)
            }
        }
    )*};
}

named_enums!(
    gpcd::noise::NoiseKind,
    replay_data_gen::analytic::SensorClass,
    gpcd::denoise::FlaggedPoints
);
#[cfg(feature = "las")]
named_enums!(gpcd::las::batch::OutputFormat);

/// The clap value parser of a [`Named`] enum: `#[arg(value_parser = named::<NoiseKind>())]`.
pub fn named<T: Named>() -> impl clap::builder::TypedValueParser<Value = T> {
    use clap::builder::TypedValueParser;
    let values = T::all()
        .iter()
        .map(|v| clap::builder::PossibleValue::new(v.name()).help(v.describe()));
    clap::builder::PossibleValuesParser::new(values).map(|s| {
        *T::all()
            .iter()
            .find(|v| v.name() == s)
            .expect("PossibleValuesParser only passes listed names")
    })
}
