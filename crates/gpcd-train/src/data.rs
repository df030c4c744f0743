//! Training data: clean clouds (unit-sphere normalised), and noisy 1K-point training patches
//! whose ground truth is the noise-free position of the very same points.
//!
//! A patch (shared/spec/gpcdpp.md, backbones.md): pick a random seed point of a clean cloud;
//! take its `patch_size · 1.5` nearest clean points; add Gaussian noise σ ~ U(σ_min, σ_max)
//! (unit-sphere units); keep the `patch_size` noisy points nearest the noisy seed (the same as
//! taking the seed's kNN in a fully noised cloud, without noising the whole cloud); apply a
//! random scale U(s_min, s_max) and a uniformly random rotation; centre on the noisy seed
//! unless `centre = false` (the cloud frame, which the published weights were trained in).
//! The backbone trainer records the choice in its weights (`patch_frame`), and the
//! protocols centre the patches of such weights at inference
//! ([`gpcd_model::PatchFrame`]). Every random choice comes from `Rng::stream(seed, index)`, so patch `index` is
//! the same in every run and on any number of threads — which is what makes training
//! deterministic and resumable.
//!
//! Clean clouds are Poisson-disk samples (10K–50K points) of meshes: the procedural shapes
//! of [`crate::shapes`] and the CGAL meshes that are not PU-Net test shapes. They are
//! cached in one safetensors file (`clean.{i}` tensors, names in the metadata) so a resumed
//! run does not resample.

use crate::shapes::Family;
use gpcd_core::error::{Error, Result};
use gpcd_core::geometry::knn::KnnIndex;
use gpcd_core::geometry::random_rotation;
use gpcd_core::geometry::{Normalization, Point3, TriMesh, dist2};
use gpcd_core::noise::NoiseKind;
use gpcd_core::util::Rng;
use gpcd_model::params::{ParamSet, TensorFile};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

/// A clean cloud in its unit-sphere frame, with a spatial index.
pub struct CleanCloud {
    /// Where it came from (`proc/blob-3`, `cgal/bunny00`, …).
    pub name: String,
    /// Points, unit-sphere normalised (bounding-box centre, max norm 1).
    pub points: Vec<Point3>,
    index: KnnIndex,
}

impl CleanCloud {
    /// Normalises `points` to the unit sphere and indexes them.
    pub fn new(name: &str, points: Vec<Point3>) -> Result<Self> {
        let norm = Normalization::unit_sphere(&points)?;
        let points = norm.applied(&points);
        let index = KnnIndex::new(&points);
        Ok(CleanCloud {
            name: name.to_string(),
            points,
            index,
        })
    }

    /// The spatial index over [`CleanCloud::points`].
    pub fn index(&self) -> &KnnIndex {
        &self.index
    }
}

/// How patches are cut and perturbed.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PatchConfig {
    /// Points per patch (1000).
    pub patch_size: usize,
    /// Noise level range in unit-sphere units ([0.005, 0.02]): the Gaussian σ, or the
    /// level s of the other models of [`gpcd_core::noise::NoiseKind`].
    pub sigma: [f32; 2],
    /// Noise models, one drawn uniformly per patch (`["gaussian"]`, the paper's training
    /// noise). Absent from the serialised config when the default, so older runs resume.
    #[serde(skip_serializing_if = "is_gaussian_only")]
    pub noise: Vec<NoiseKind>,
    /// Random scale range ([0.8, 1.2]).
    pub scale: [f32; 2],
    /// Uniformly random rotation (true).
    pub rotate: bool,
    /// Centre the patch on its noisy seed (true). False keeps the cloud's unit-sphere frame
    /// (scaled and rotated about the origin), the frame the published Score and PSR weights
    /// were trained and are run in; PSR runs on whole clouds and its encoder sees absolute
    /// coordinates. A backbone trained on centred patches is run on centred patches (its
    /// weights record `patch_frame = seed`). Absent from the serialised config when true, so
    /// older runs still resume.
    #[serde(skip_serializing_if = "is_true")]
    pub centre: bool,
}

fn is_true(b: &bool) -> bool {
    *b
}

fn is_gaussian_only(k: &[NoiseKind]) -> bool {
    k == [NoiseKind::Gaussian]
}

impl Default for PatchConfig {
    fn default() -> Self {
        PatchConfig {
            patch_size: 1000,
            sigma: [0.005, 0.02],
            noise: vec![NoiseKind::Gaussian],
            scale: [0.8, 1.2],
            rotate: true,
            centre: true,
        }
    }
}

impl PatchConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        let ok_range = |r: [f32; 2]| r[0].is_finite() && r[1].is_finite() && r[0] <= r[1];
        if self.patch_size < 16 {
            return Err(Error::invalid("patch_size", "must be at least 16"));
        }
        if !ok_range(self.sigma) || self.sigma[0] < 0.0 {
            return Err(Error::invalid(
                "sigma",
                format!("bad range {:?}", self.sigma),
            ));
        }
        if self.noise.is_empty() {
            return Err(Error::invalid("noise", "needs at least one noise model"));
        }
        if !ok_range(self.scale) || self.scale[0] <= 0.0 {
            return Err(Error::invalid(
                "scale",
                format!("bad range {:?}", self.scale),
            ));
        }
        Ok(())
    }
}

/// One training patch.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainPatch {
    /// Noisy points (model frame: scaled, rotated, centred on the noisy seed).
    pub noisy: Vec<Point3>,
    /// Noise-free positions of the same points, same order and frame.
    pub clean: Vec<Point3>,
    /// Clean surface around the patch: the `1.2 · patch_size` clean points nearest the seed,
    /// same frame (the backbone objectives' target set).
    pub context: Vec<Point3>,
    /// Noise σ used, in the patch frame (σ times the random scale).
    pub sigma: f32,
    /// Index of the source cloud.
    pub cloud: usize,
}

fn rotate(m: &[[f32; 3]; 3], p: Point3) -> Point3 {
    [
        m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2],
        m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2],
        m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2],
    ]
}

/// Cuts training patch `index` from `cloud` (deterministic in `(seed, index)`).
pub fn make_patch(cloud: &CleanCloud, cfg: &PatchConfig, seed: u64, index: u64) -> TrainPatch {
    let mut rng = Rng::stream(seed, index);
    let n = cloud.points.len();
    let size = cfg.patch_size.min(n);
    let centre = rng.below(n);
    let sigma = rng.range(cfg.sigma[0] as f64, cfg.sigma[1] as f64) as f32;
    let scale = rng.range(cfg.scale[0] as f64, cfg.scale[1] as f64) as f32;
    // Always drawn, so switching rotation off leaves the rest of the stream unchanged.
    let drawn = random_rotation(&mut rng);
    let rot = if cfg.rotate {
        drawn
    } else {
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    };
    // Drawn only from a mix, so one-model (Gaussian) configs keep their old streams.
    let kind = match cfg.noise.as_slice() {
        [] => NoiseKind::Gaussian,
        [one] => *one,
        many => many[rng.below(many.len())],
    };
    let ask = (size + size / 2).min(n);
    let cand: Vec<u32> = cloud
        .index
        .knn(&cloud.points[centre], ask)
        .into_iter()
        .map(|(i, _)| i)
        .collect();
    // Displacements in the cloud's unit-sphere frame, before the patch's rotation (as the
    // axis-aligned models act on whole clouds).
    let noise = |rng: &mut Rng| -> Point3 {
        gpcd_core::noise::sample_displacement(kind, sigma as f64, rng).map(|d| d as f32)
    };
    let noisy_all: Vec<Point3> = cand
        .iter()
        .map(|&i| {
            let p = cloud.points[i as usize];
            let d = noise(&mut rng);
            [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
        })
        .collect();
    // The seed is the first candidate (distance 0); keep the nearest noisy points to it.
    let s = noisy_all[0];
    let origin = if cfg.centre { s } else { [0.0; 3] };
    let mut order: Vec<usize> = (0..cand.len()).collect();
    order.sort_by(|&a, &b| {
        dist2(noisy_all[a], s)
            .total_cmp(&dist2(noisy_all[b], s))
            .then(a.cmp(&b))
    });
    order.truncate(size);
    let frame = |p: Point3| -> Point3 {
        let q = [
            (p[0] - origin[0]) * scale,
            (p[1] - origin[1]) * scale,
            (p[2] - origin[2]) * scale,
        ];
        rotate(&rot, q)
    };
    let noisy = order.iter().map(|&o| frame(noisy_all[o])).collect();
    let clean = order
        .iter()
        .map(|&o| frame(cloud.points[cand[o] as usize]))
        .collect();
    let context = cloud
        .index
        .knn(&cloud.points[centre], (size + size / 5).min(n))
        .into_iter()
        .map(|(i, _)| frame(cloud.points[i as usize]))
        .collect();
    TrainPatch {
        noisy,
        clean,
        context,
        sigma: sigma * scale,
        cloud: 0,
    }
}

/// Train and validation clouds.
#[derive(Default)]
pub struct Dataset {
    /// Training clouds.
    pub train: Vec<CleanCloud>,
    /// Held-out validation clouds (never used for gradients).
    pub val: Vec<CleanCloud>,
}

/// Which split a patch comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Training clouds.
    Train,
    /// Held-out clouds.
    Val,
}

impl Dataset {
    /// Patch `index` of `split`: the cloud is chosen uniformly (weighted by nothing), then cut
    /// by [`make_patch`]. The validation stream is disjoint from the training stream.
    pub fn patch(
        &self,
        split: Split,
        cfg: &PatchConfig,
        seed: u64,
        index: u64,
    ) -> Result<TrainPatch> {
        let (clouds, salt) = match split {
            Split::Train => (&self.train, 0x7472_6169_6e00_0000u64),
            Split::Val => (&self.val, 0x7661_6c00_0000_0000u64),
        };
        if clouds.is_empty() {
            return Err(Error::Empty {
                what: format!("{split:?} split of the dataset"),
            });
        }
        let mut pick = Rng::stream(seed ^ salt, index);
        let c = pick.below(clouds.len());
        let mut p = make_patch(&clouds[c], cfg, seed ^ salt ^ 1, index);
        p.cloud = c;
        Ok(p)
    }

    /// Writes every clean cloud into one safetensors file (`train.{i}` / `val.{i}`, names in
    /// the metadata).
    pub fn save(&self, path: &Path, metadata: &BTreeMap<String, String>) -> Result<()> {
        let mut ps = ParamSet::new();
        let mut meta = metadata.clone();
        for (split, clouds) in [("train", &self.train), ("val", &self.val)] {
            for (i, c) in clouds.iter().enumerate() {
                let data: Vec<f32> = c.points.iter().flatten().copied().collect();
                ps.add(&format!("{split}.{i}"), &[c.points.len(), 3], data, false)?;
                meta.insert(format!("{split}.{i}"), c.name.clone());
            }
        }
        ps.save(path, &meta)
    }

    /// Reads a file written by [`Dataset::save`]; returns it with the file's metadata.
    pub fn load(path: &Path) -> Result<(Self, BTreeMap<String, String>)> {
        let file = TensorFile::read(path)?;
        let mut ds = Dataset::default();
        for (split, dst) in [("train", &mut ds.train), ("val", &mut ds.val)] {
            for i in 0.. {
                let key = format!("{split}.{i}");
                let Some((shape, data)) = file.get(&key) else {
                    break;
                };
                if shape.len() != 2 || shape[1] != 3 {
                    return Err(Error::malformed(
                        path,
                        "dataset",
                        format!("{key}: shape {shape:?}"),
                    ));
                }
                let pts: Vec<Point3> = data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
                let name = file.metadata.get(&key).cloned().unwrap_or(key.clone());
                dst.push(CleanCloud::new(&name, pts)?);
            }
        }
        Ok((ds, file.metadata))
    }
}

/// Meshes of ../shared/data/cgal-meshes that are evaluation shapes and must never be
/// trained on: the PU-Net test set (camel, cow, elephant, elk, eight, fandisk, Icosahedron,
/// Octahedron, pig) and, by name, the PCNet test set's cylinder.
pub const CGAL_TEST_SHAPES: &[&str] = &[
    "camel",
    "cow",
    "elephant",
    "elk",
    "eight",
    "fandisk",
    "pig",
    "icosahedron",
    "octahedron",
    "cylinder",
];

/// The other PU-Net and PCNet test shapes by name (none of them is a CGAL mesh). A training
/// mesh of the same name is dropped even where it is a different model: PU-Net's training
/// split has its own `star`.
pub const OTHER_TEST_SHAPES: &[&str] = &[
    "casting",
    "chair",
    "coverrear_lp",
    "duck",
    "genus3",
    "horse",
    "kitten",
    "moai",
    "quadric",
    "sculpt",
    "star",
    "box_push",
    "boxunion",
    "column_head",
    "dragon",
    "galera",
    "happy",
    "netsuke",
    "star_smooth",
];

/// True when a mesh file stem names an evaluation shape ([`CGAL_TEST_SHAPES`],
/// [`OTHER_TEST_SHAPES`], plus any `fandisk*` variant), compared case-insensitively.
pub fn is_test_shape(stem: &str) -> bool {
    let s = stem.to_ascii_lowercase();
    s.starts_with("fandisk")
        || CGAL_TEST_SHAPES.contains(&s.as_str())
        || OTHER_TEST_SHAPES.contains(&s.as_str())
}

/// The PU-Net training meshes: `$GPCD_PUNET_DIR/PUNet/meshes/train` (default
/// `/work/data/PointCloudDenoise-data`, the score-denoise layout).
pub fn punet_train_dir() -> std::path::PathBuf {
    std::env::var_os("GPCD_PUNET_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from("/work/data/PointCloudDenoise-data"))
        .join("PUNet/meshes/train")
}

/// Where the clean clouds come from.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Procedural shapes (cycling through `families`).
    pub procedural: usize,
    /// The procedural families to cycle through (lower-case names, e.g. `["frame"]`).
    /// Default: the first seven ([`Family::DEFAULT_SET`]; `frame` is opt-in). Absent from
    /// the serialised config when the default, so older runs and dataset caches still match.
    #[serde(skip_serializing_if = "is_default_families")]
    pub families: Vec<Family>,
    /// Use the CGAL meshes of ../shared/data/cgal-meshes (test shapes excluded).
    pub cgal: bool,
    /// Use PU-Net's training split ([`punet_train_dir`]; never its test shapes: every mesh
    /// named like a PU-Net or PCNet test shape is dropped, [`is_test_shape`]). Absent from the
    /// serialised config when false, so older runs and dataset caches still match.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub punet_train: bool,
    /// Samples drawn of each PU-Net training mesh (with `punet_train`), each of its own size
    /// in `points`; every copy is held out when the first is (a mesh is never on both sides
    /// of the split), and the copies follow all other sources, so the sources before them
    /// keep their sizes and split. Absent from the serialised config when 1 (the default).
    #[serde(skip_serializing_if = "is_one")]
    pub punet_copies: usize,
    /// Further procedural shapes, cycling through `extra_families`, after every other source
    /// (so the sources before them keep their sizes and split; named `proc-extra/…`, every
    /// `val_every`-th of them held out): more of the families a run must not lose (thin
    /// plates) without changing which shapes an earlier config held out. Absent from the
    /// serialised config when 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub extra_procedural: usize,
    /// The families of `extra_procedural` (lower-case names). Absent when empty.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub extra_families: Vec<Family>,
    /// Further meshes (paths) to sample, e.g. the user's own data; a file named like a
    /// PU-Net or PCNet test shape ([`is_test_shape`]) is refused.
    pub meshes: Vec<std::path::PathBuf>,
    /// Poisson-disk sample size range per shape, drawn uniformly per shape.
    pub points: [usize; 2],
    /// Further small samples of every source (each mesh, procedural shape and extra shape
    /// once per round), sized uniformly in `small_points`, after every other source (so the
    /// sources before them keep their sizes and split), named `name#sK`, each on its
    /// original's side of the split: clouds of a few thousand points, where a wide pooling
    /// reach covers a large part of the shape. Absent from the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub small_copies: usize,
    /// Sample size range of the `small_copies` (points). Absent when the default.
    #[serde(skip_serializing_if = "is_default_small_points")]
    pub small_points: [usize; 2],
    /// Every `val_every`-th source (1-based positions val_every, 2·val_every, …) is held out
    /// for validation; 0 = no validation split.
    pub val_every: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

pub(crate) fn is_one(n: &usize) -> bool {
    *n == 1
}

/// [`DataConfig::small_points`]'s default: 1,500–5,000 points.
const DEFAULT_SMALL_POINTS: [usize; 2] = [1_500, 5_000];

fn is_default_small_points(p: &[usize; 2]) -> bool {
    *p == DEFAULT_SMALL_POINTS
}

fn is_default_families(f: &[Family]) -> bool {
    f == Family::DEFAULT_SET
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            procedural: 35,
            families: Family::DEFAULT_SET.to_vec(),
            cgal: true,
            punet_train: false,
            punet_copies: 1,
            extra_procedural: 0,
            extra_families: Vec::new(),
            meshes: Vec::new(),
            points: [10_000, 50_000],
            small_copies: 0,
            small_points: DEFAULT_SMALL_POINTS,
            val_every: 5,
        }
    }
}

/// The `.off` meshes of `dir` that are not named like a test shape ([`is_test_shape`]), as
/// (`prefix/stem`, path) in file-name order.
fn training_meshes(dir: &Path, prefix: &str) -> Result<Vec<(String, std::path::PathBuf)>> {
    let mut kept = Vec::new();
    for p in gpcd_core::io::files_with_extension(dir, &["off"])? {
        let stem = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        if is_test_shape(&stem) {
            tracing::debug!(mesh = %p.display(), "named like a test shape: not trained on");
        } else {
            kept.push((format!("{prefix}/{stem}"), p));
        }
    }
    Ok(kept)
}

/// Lists the mesh sources of `cfg` (procedural shapes generated, meshes read) with their
/// sample sizes and split, deterministically from `seed`.
pub fn mesh_sources(cfg: &DataConfig, seed: u64) -> Result<Vec<MeshSource>> {
    for (range, key) in [
        (cfg.points, "data.points"),
        (cfg.small_points, "data.small_points"),
    ] {
        if range[0] < 100 || range[0] > range[1] {
            return Err(Error::invalid(
                key,
                format!("bad range {range:?} (at least 100 points)"),
            ));
        }
    }
    if cfg.punet_copies == 0 {
        return Err(Error::invalid(
            "data.punet_copies",
            "0 (at least 1: the number of samples drawn of each PU-Net training mesh)",
        ));
    }
    for (count, families, key) in [
        (cfg.procedural, &cfg.families, "procedural"),
        (
            cfg.extra_procedural,
            &cfg.extra_families,
            "extra_procedural",
        ),
    ] {
        if count > 0 && families.is_empty() {
            let families_key = key.replace("procedural", "families");
            return Err(Error::invalid(
                format!("data.{families_key}"),
                format!("empty, but data.{key} = {count} shapes asked for"),
            ));
        }
    }
    let mut named: Vec<(String, TriMesh)> = Vec::new();
    let procs = crate::shapes::procedural_set(cfg.procedural, &cfg.families, seed);
    let meshes: Vec<(String, TriMesh)> = procs
        .par_iter()
        .map(|(name, fam, s)| Ok((name.clone(), crate::shapes::generate(*fam, *s)?)))
        .collect::<Result<_>>()?;
    named.extend(meshes);
    let mut files: Vec<(String, std::path::PathBuf)> = Vec::new();
    if cfg.cgal {
        let dir = gpcd_core::util::paths::shared_path("data/cgal-meshes").ok_or_else(|| {
            Error::invalid(
                "data.cgal",
                "../shared/data/cgal-meshes not found (set GPCD_SHARED_DIR or cgal = false)",
            )
        })?;
        files.extend(training_meshes(&dir, "cgal")?);
    }
    if cfg.punet_train {
        let dir = punet_train_dir();
        if !dir.is_dir() {
            return Err(Error::invalid(
                "data.punet_train",
                format!(
                    "{} not found (set GPCD_PUNET_DIR to the score-denoise data folder, or punet_train = false)",
                    dir.display()
                ),
            ));
        }
        files.extend(training_meshes(&dir, "punet-train")?);
    }
    for p in &cfg.meshes {
        let stem = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        // A folder's test-named files are skipped; a file the user names is refused, so a
        // config cannot train on a test shape without anyone noticing.
        if is_test_shape(&stem) {
            return Err(Error::invalid(
                "data.meshes",
                format!(
                    "{} is named like a PU-Net or PCNet test shape; the trainer never trains on test shapes (rename it if it is another mesh)",
                    p.display()
                ),
            ));
        }
        files.push((format!("mesh/{stem}"), p.clone()));
    }
    for (name, path) in files {
        named.push((name, gpcd_core::io::read_mesh(&path)?));
    }
    let mut rng = Rng::stream(seed, 0x5053_4f55_5243_4553);
    let mut size = || cfg.points[0] + rng.below(cfg.points[1] - cfg.points[0] + 1);
    let mut sources: Vec<MeshSource> = named
        .into_iter()
        .enumerate()
        .map(|(i, (name, mesh))| MeshSource {
            name,
            mesh,
            points: size(),
            val: cfg.val_every > 0 && (i + 1) % cfg.val_every == 0,
            copy: 1,
        })
        .collect();
    if cfg.punet_train {
        append_copies(&mut sources, "punet-train/", cfg.punet_copies, &mut size);
    }
    let extras = crate::shapes::procedural_set(
        cfg.extra_procedural,
        &cfg.extra_families,
        seed ^ 0x4558_5452_4153,
    );
    let meshes: Vec<TriMesh> = extras
        .par_iter()
        .map(|(_, fam, s)| crate::shapes::generate(*fam, *s))
        .collect::<Result<_>>()?;
    for (k, ((name, _, _), mesh)) in extras.into_iter().zip(meshes).enumerate() {
        sources.push(MeshSource {
            name: name.replacen("proc/", "proc-extra/", 1),
            mesh,
            points: size(),
            val: cfg.val_every > 0 && (k + 1) % cfg.val_every == 0,
            copy: 1,
        });
    }
    if cfg.small_copies > 0 {
        let mut rng = Rng::stream(seed, 0x0053_4d41_4c4c);
        let [lo, hi] = cfg.small_points;
        append_small(&mut sources, cfg.small_copies, || {
            lo + rng.below(hi - lo + 1)
        });
    }
    Ok(sources)
}

/// Appends `rounds` further samples of every first sample (`copy == 1`), in rounds (round 1
/// of each, then round 2, …), named `name#sK`, each sized by `size`, on its original's side
/// of the split and numbered after the samples its mesh already has.
fn append_small(sources: &mut Vec<MeshSource>, rounds: usize, mut size: impl FnMut() -> usize) {
    let originals: Vec<usize> = (0..sources.len())
        .filter(|&i| sources[i].copy == 1)
        .collect();
    let mut samples: Vec<usize> = originals
        .iter()
        .map(|&i| {
            let stem = format!("{}#", sources[i].name);
            sources
                .iter()
                .filter(|s| s.name == sources[i].name || s.name.starts_with(&stem))
                .count()
        })
        .collect();
    for round in 1..=rounds {
        for (k, &i) in originals.iter().enumerate() {
            samples[k] += 1;
            let extra = sources[i].resampled(format!("#s{round}"), size(), samples[k]);
            sources.push(extra);
        }
    }
}

/// Appends `copies − 1` further samples of every source named `prefix…`, in rounds (copy 2
/// of each, then copy 3, …), named `name#copy`, each sized by `size`, on its original's side
/// of the split.
fn append_copies(
    sources: &mut Vec<MeshSource>,
    prefix: &str,
    copies: usize,
    mut size: impl FnMut() -> usize,
) {
    let originals: Vec<usize> = (0..sources.len())
        .filter(|&i| sources[i].name.starts_with(prefix))
        .collect();
    for copy in 2..=copies {
        for &i in &originals {
            let extra = sources[i].resampled(format!("#{copy}"), size(), copy);
            sources.push(extra);
        }
    }
}

/// One source mesh of the dataset and how many points to sample from it.
pub struct MeshSource {
    /// Name (`proc/…` or `cgal/…`).
    pub name: String,
    /// The mesh.
    pub mesh: TriMesh,
    /// Poisson-disk sample size.
    pub points: usize,
    /// Validation (held out) or training.
    pub val: bool,
    /// Which sample of its mesh this is (1 = the first; `data.punet_copies`).
    pub copy: usize,
}

impl MeshSource {
    /// A further sample of this source's mesh: named `name` + `suffix`, `points` points,
    /// sample number `copy`, on this source's side of the split.
    fn resampled(&self, suffix: String, points: usize, copy: usize) -> MeshSource {
        MeshSource {
            name: self.name.clone() + &suffix,
            mesh: self.mesh.clone(),
            points,
            val: self.val,
            copy,
        }
    }
}

/// Poisson-disk samples every source (in parallel) into a [`Dataset`].
pub fn sample_sources(sources: &[MeshSource], seed: u64) -> Result<Dataset> {
    let _span = tracing::info_span!("sample_sources", n = sources.len()).entered();
    let clouds: Vec<(bool, CleanCloud)> = sources
        .par_iter()
        .enumerate()
        .map(|(i, s)| -> Result<(bool, CleanCloud)> {
            let pts = gpcd_core::geometry::sampling::poisson_disk(
                &s.mesh,
                s.points,
                Rng::stream(seed, i as u64).next_u64(),
            )?;
            Ok((s.val, CleanCloud::new(&s.name, pts)?))
        })
        .collect::<Result<_>>()?;
    let mut ds = Dataset::default();
    for (val, c) in clouds {
        if val {
            ds.val.push(c);
        } else {
            ds.train.push(c);
        }
    }
    Ok(ds)
}

/// The dataset of `cfg`: read from `cache` when that file was built from the same config
/// and seed, otherwise generated (shapes, meshes, Poisson-disk sampling) and written there.
pub fn load_or_build(cfg: &DataConfig, seed: u64, cache: &Path) -> Result<Dataset> {
    let key = serde_json::to_string(cfg).unwrap_or_default();
    if cache.exists() {
        let (ds, meta) = Dataset::load(cache)?;
        if meta.get("data_config") == Some(&key) && meta.get("seed") == Some(&seed.to_string()) {
            return Ok(ds);
        }
        tracing::info!(cache = %cache.display(), "dataset cache is for another config; rebuilding");
    }
    let sources = mesh_sources(cfg, seed)?;
    let ds = sample_sources(&sources, seed)?;
    let mut meta = BTreeMap::new();
    meta.insert("data_config".to_string(), key);
    meta.insert("seed".to_string(), seed.to_string());
    ds.save(cache, &meta)?;
    Ok(ds)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere_cloud(n: usize) -> CleanCloud {
        // Fibonacci sphere: uniform, deterministic.
        let pts = (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - y * y).sqrt();
                let th = i as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                [(r * th.cos()) as f32, y as f32, (r * th.sin()) as f32]
            })
            .collect();
        CleanCloud::new("sphere", pts).unwrap()
    }

    #[test]
    fn rotations_are_orthonormal_with_det_one() {
        let mut r = Rng::new(1);
        for _ in 0..20 {
            let m = random_rotation(&mut r);
            for i in 0..3 {
                for j in 0..3 {
                    let d: f32 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
                    assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5);
                }
            }
            let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
            assert!((det - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn patches_are_deterministic_and_gt_is_the_same_points_without_noise() {
        let cloud = sphere_cloud(20_000);
        let cfg = PatchConfig {
            rotate: false,
            scale: [1.0, 1.0],
            ..PatchConfig::default()
        };
        let a = make_patch(&cloud, &cfg, 5, 17);
        let b = make_patch(&cloud, &cfg, 5, 17);
        assert_eq!(a, b);
        assert_ne!(a, make_patch(&cloud, &cfg, 5, 18));
        assert_eq!(a.noisy.len(), 1000);
        assert_eq!(a.clean.len(), 1000);
        // Without rotation/scale the clean points are sphere points shifted by the seed offset,
        // and noisy − clean has the drawn σ per coordinate.
        let mut var = 0f64;
        for (n, c) in a.noisy.iter().zip(&a.clean) {
            for k in 0..3 {
                var += ((n[k] - c[k]) as f64).powi(2);
            }
        }
        let sd = (var / 3000.0).sqrt();
        assert!(
            (sd / a.sigma as f64 - 1.0).abs() < 0.1,
            "sd {sd} vs σ {}",
            a.sigma
        );
        assert!(a.sigma >= 0.005 && a.sigma <= 0.02);
        // Centred on the noisy seed: the first point of the patch.
        assert!(a.noisy.iter().any(|p| p == &[0.0, 0.0, 0.0]));
        // Uncentred: the same points in the cloud's own frame (here, on the unit sphere), the
        // rest of the random stream unchanged.
        let u = make_patch(
            &cloud,
            &PatchConfig {
                centre: false,
                ..cfg.clone()
            },
            5,
            17,
        );
        assert_eq!(u.sigma, a.sigma);
        let shift: Vec<f32> = (0..3).map(|k| u.noisy[0][k] - a.noisy[0][k]).collect();
        for (pu, pa) in u.noisy.iter().zip(&a.noisy) {
            for k in 0..3 {
                assert!((pu[k] - pa[k] - shift[k]).abs() < 1e-5);
            }
        }
        for c in &u.clean {
            let r = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
            assert!(
                (r - 1.0).abs() < 1e-3,
                "clean point off the unit sphere: {r}"
            );
        }
        // The defaults serialise as before (old checkpoints' configs still match).
        let json = serde_json::to_string(&PatchConfig::default()).unwrap();
        assert!(!json.contains("centre"), "{json}");
        let mixed: PatchConfig = toml::from_str("noise = [\"gaussian\", \"discrete\"]").unwrap();
        assert_eq!(mixed.noise, vec![NoiseKind::Gaussian, NoiseKind::Discrete]);
        assert!(serde_json::to_string(&mixed).unwrap().contains("discrete"));
        let data = serde_json::to_string(&DataConfig::default()).unwrap();
        assert!(!data.contains("families"), "{data}");
        let frames: DataConfig = toml::from_str("families = [\"frame\", \"tube\"]").unwrap();
        assert_eq!(frames.families, vec![Family::Frame, Family::Tube]);
        assert!(serde_json::to_string(&frames).unwrap().contains("families"));
        assert!(toml::from_str::<DataConfig>("families = [\"chair\"]").is_err());
        assert!(
            serde_json::to_string(&PatchConfig {
                centre: false,
                ..PatchConfig::default()
            })
            .unwrap()
            .contains("\"centre\":false")
        );
    }

    #[test]
    fn patches_draw_each_configured_noise_model() {
        let cloud = sphere_cloud(5_000);
        let cfg = PatchConfig {
            sigma: [0.02, 0.02],
            scale: [1.0, 1.0],
            rotate: false,
            noise: vec![NoiseKind::Discrete],
            ..PatchConfig::default()
        };
        let p = make_patch(&cloud, &cfg, 4, 0);
        let moves: Vec<f32> = p
            .noisy
            .iter()
            .zip(&p.clean)
            .map(|(a, b)| dist2(*a, *b).sqrt())
            .collect();
        // Discrete noise: no move (probability 0.4) or exactly s along one axis.
        assert!(
            moves.iter().all(|&m| m < 1e-5 || (m - 0.02).abs() < 1e-5),
            "{moves:?}"
        );
        let still = moves.iter().filter(|&&m| m < 1e-5).count() as f64 / moves.len() as f64;
        assert!((0.3..0.5).contains(&still), "{still}");
        // Unidirectional: moves along x only (no rotation).
        let ux = PatchConfig {
            noise: vec![NoiseKind::Unidirectional],
            ..cfg.clone()
        };
        let p = make_patch(&cloud, &ux, 4, 1);
        for (a, b) in p.noisy.iter().zip(&p.clean) {
            assert!((a[1] - b[1]).abs() < 1e-6 && (a[2] - b[2]).abs() < 1e-6);
        }
        // A mix draws both models across patches, each patch from one.
        let mix = PatchConfig {
            noise: vec![NoiseKind::Discrete, NoiseKind::Uniform],
            ..cfg.clone()
        };
        let mut kinds = [0usize; 2];
        for i in 0..24 {
            let p = make_patch(&cloud, &mix, 4, i);
            let d: Vec<f32> = p
                .noisy
                .iter()
                .zip(&p.clean)
                .map(|(a, b)| dist2(*a, *b).sqrt())
                .collect();
            let discrete = d.iter().all(|&m| m < 1e-5 || (m - 0.02).abs() < 1e-5);
            // Uniform in the ball of radius s: inside it, with moves of every length.
            assert!(discrete || d.iter().all(|&m| m <= 0.02 + 1e-6));
            kinds[usize::from(!discrete)] += 1;
        }
        assert!(kinds[0] > 0 && kinds[1] > 0, "{kinds:?}");
        assert!(
            PatchConfig {
                noise: vec![],
                ..cfg
            }
            .validate()
            .is_err()
        );
    }

    #[test]
    fn rotation_and_scale_preserve_the_noisy_clean_geometry() {
        let cloud = sphere_cloud(5_000);
        let cfg = PatchConfig::default();
        let p = make_patch(&cloud, &cfg, 1, 3);
        // Distances between clean points scale uniformly: compare to the unscaled patch.
        let plain = make_patch(
            &cloud,
            &PatchConfig {
                rotate: false,
                scale: [1.0, 1.0],
                ..cfg.clone()
            },
            1,
            3,
        );
        let d = |v: &[Point3], i: usize, j: usize| dist2(v[i], v[j]).sqrt();
        let ratio = d(&p.clean, 0, 10) / d(&plain.clean, 0, 10);
        let ratio2 = d(&p.clean, 5, 400) / d(&plain.clean, 5, 400);
        assert!((ratio - ratio2).abs() < 1e-3 && (0.8..=1.2).contains(&ratio));
    }

    #[test]
    fn dataset_round_trips_and_splits_are_disjoint_streams() {
        let ds = Dataset {
            train: vec![sphere_cloud(3000), sphere_cloud(2000)],
            val: vec![sphere_cloud(2500)],
        };
        let dir = std::env::temp_dir().join(format!("gpcd-ds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("clean.safetensors");
        ds.save(&path, &BTreeMap::new()).unwrap();
        let (back, meta) = Dataset::load(&path).unwrap();
        assert_eq!(back.train.len(), 2);
        assert_eq!(back.val.len(), 1);
        assert_eq!(back.train[1].points, ds.train[1].points);
        assert_eq!(meta.get("val.0").map(String::as_str), Some("sphere"));
        let cfg = PatchConfig {
            patch_size: 500,
            ..PatchConfig::default()
        };
        let t = ds.patch(Split::Train, &cfg, 9, 0).unwrap();
        let v = ds.patch(Split::Val, &cfg, 9, 0).unwrap();
        assert_eq!(v.cloud, 0);
        assert_ne!(t.noisy, v.noisy);
        assert!(Dataset::default().patch(Split::Val, &cfg, 9, 0).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn copies_of_a_mesh_stay_on_its_side_of_the_split() {
        let source = |name: &str, val: bool| MeshSource {
            name: name.into(),
            mesh: TriMesh::default(),
            points: 10,
            val,
            copy: 1,
        };
        let mut sources = vec![
            source("proc/a", false),
            source("punet-train/b", false),
            source("punet-train/c", true),
        ];
        let mut next = 100;
        append_copies(&mut sources, "punet-train/", 3, || {
            next += 1;
            next
        });
        let got: Vec<(&str, usize, bool, usize)> = sources
            .iter()
            .map(|s| (s.name.as_str(), s.points, s.val, s.copy))
            .collect();
        assert_eq!(
            got,
            [
                ("proc/a", 10, false, 1),
                ("punet-train/b", 10, false, 1),
                ("punet-train/c", 10, true, 1),
                ("punet-train/b#2", 101, false, 2),
                ("punet-train/c#2", 102, true, 2),
                ("punet-train/b#3", 103, false, 3),
                ("punet-train/c#3", 104, true, 3),
            ]
        );
        let cfg = DataConfig {
            punet_copies: 0,
            ..DataConfig::default()
        };
        assert!(mesh_sources(&cfg, 1).is_err());
    }

    #[test]
    fn extra_shapes_follow_the_others_and_leave_their_sizes_and_split_alone() {
        let base = DataConfig {
            procedural: 6,
            families: vec![Family::Blob, Family::Thin],
            cgal: false,
            val_every: 3,
            ..DataConfig::default()
        };
        let more = DataConfig {
            extra_procedural: 4,
            extra_families: vec![Family::Thin],
            ..base.clone()
        };
        let view = |c: &DataConfig| -> Vec<(String, usize, bool)> {
            mesh_sources(c, 5)
                .unwrap()
                .into_iter()
                .map(|s| (s.name, s.points, s.val))
                .collect()
        };
        let (a, b) = (view(&base), view(&more));
        assert_eq!(b.len(), 10);
        assert_eq!(a[..], b[..6]);
        let extra: Vec<(&str, bool)> = b[6..].iter().map(|(n, _, v)| (n.as_str(), *v)).collect();
        assert_eq!(
            extra,
            [
                ("proc-extra/thin-0", false),
                ("proc-extra/thin-1", false),
                ("proc-extra/thin-2", true),
                ("proc-extra/thin-3", false),
            ]
        );
        let no_families = DataConfig {
            extra_families: Vec::new(),
            ..more
        };
        assert!(mesh_sources(&no_families, 5).is_err());
    }

    #[test]
    fn small_samples_follow_every_source_on_its_side_of_the_split() {
        let base = DataConfig {
            procedural: 3,
            families: vec![Family::Blob],
            cgal: false,
            val_every: 3,
            points: [10_000, 20_000],
            ..DataConfig::default()
        };
        let small = DataConfig {
            small_copies: 2,
            small_points: [1_500, 2_000],
            ..base.clone()
        };
        let view = |c: &DataConfig| -> Vec<(String, usize, bool, usize)> {
            mesh_sources(c, 5)
                .unwrap()
                .into_iter()
                .map(|s| (s.name, s.points, s.val, s.copy))
                .collect()
        };
        let (a, b) = (view(&base), view(&small));
        assert_eq!(b.len(), 9);
        assert_eq!(
            a[..],
            b[..3],
            "the sources before keep their sizes and split"
        );
        for (k, (name, points, val, copy)) in b[3..].iter().enumerate() {
            let (orig, round) = (&a[k % 3], 1 + k / 3);
            assert_eq!(*name, format!("{}#s{round}", orig.0));
            assert!((1_500..=2_000).contains(points), "{name}: {points}");
            assert_eq!(*val, orig.2, "{name} on its original's side");
            assert_eq!(*copy, 1 + round);
        }
        // Serialised only when asked for, so older configs and their caches still match.
        let key = serde_json::to_string(&base).unwrap();
        assert!(!key.contains("small"), "{key}");
        assert!(
            serde_json::to_string(&small)
                .unwrap()
                .contains("small_copies")
        );
        let bad = DataConfig {
            small_points: [2_000, 1_500],
            ..small
        };
        assert!(mesh_sources(&bad, 5).is_err());
    }

    #[test]
    fn a_mesh_the_config_names_like_a_test_shape_is_refused() {
        let dir = std::env::temp_dir().join(format!("gpcd-meshcfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let off = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
        for stem in ["camel", "tri"] {
            std::fs::write(dir.join(format!("{stem}.off")), off).unwrap();
        }
        let cfg = |stem: &str| DataConfig {
            procedural: 0,
            cgal: false,
            meshes: vec![dir.join(format!("{stem}.off"))],
            ..DataConfig::default()
        };
        let refused = mesh_sources(&cfg("camel"), 1).err().map(|e| e.to_string());
        let kept = mesh_sources(&cfg("tri"), 1).map(|s| s.len());
        std::fs::remove_dir_all(&dir).ok();
        let refused = refused.expect("camel.off is a PU-Net test shape");
        assert!(refused.contains("test shape"), "{refused}");
        assert_eq!(kept.unwrap(), 1);
    }

    #[test]
    fn training_meshes_drop_every_file_named_like_a_test_shape() {
        let dir = std::env::temp_dir().join(format!("gpcd-meshdir-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for stem in ["star", "Kitten", "bunny", "cad", "fandisk_large", "notes"] {
            let ext = if stem == "notes" { "txt" } else { "off" };
            std::fs::write(dir.join(format!("{stem}.{ext}")), "OFF\n0 0 0\n").unwrap();
        }
        let kept: Vec<String> = training_meshes(&dir, "punet-train")
            .unwrap()
            .into_iter()
            .map(|(name, _)| name)
            .collect();
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(kept, ["punet-train/bunny", "punet-train/cad"]);
        for s in [
            "camel",
            "star",
            "STAR_smooth",
            "genus3",
            "dragon",
            "coverrear_Lp",
        ] {
            assert!(is_test_shape(s), "{s}");
        }
        for s in ["ChineseDragon-10kv", "star-1", "bunny", "pyramid-1"] {
            assert!(!is_test_shape(s), "{s}");
        }
    }
}
