//! Scene files (TOML). Built-in scenes are the files in `config/scenes/`, compiled in; any
//! other path is read from disk. Schema (every section optional except `name`):
//!
//! ```toml
//! name = "objects"
//! [street]                 # a procedural street (see StreetParams for every key)
//! length = 200.0
//! [ground]                 # a flat floor: square of side `size` at height `z`
//! size = 20.0
//! material = "concrete"
//! [[material]]             # extra or overriding materials
//! name = "shiny"
//! reflectivity = 0.9
//! mirror = true
//! [[primitive]]            # procedural shapes: sphere, torus, box, plane, cylinder
//! shape = "sphere"
//! radius = 0.5
//! position = [0.0, 0.0, 1.0]
//! [[mesh]]                 # OFF/OBJ/PLY meshes; "shared:" paths resolve under ../shared
//! path = "shared:data/cgal-meshes/bunny00.off"
//! up = "y"                 # the file is Y-up (PU-Net meshes): rotated to Z-up
//! fit = 1.0                # scale so the largest extent is 1 m (or `scale = s`)
//! anchor = "bottom"        # bottom (default) | center | origin
//! position = [0.0, 0.0, 0.0]
//! rotation_deg = [0.0, 0.0, 30.0]   # about x, then y, then z (world axes)
//! [trajectory]             # default sensor path (see Trajectory)
//! kind = "turntable"
//! ```

use super::street::{StreetParams, build_street};
use super::{ObjectClass, Scene, SceneBuilder, shapes};
use crate::error::{Error, Result};
use crate::material::Material;
use crate::pose::Pose;
use crate::trajectory::Trajectory;
use gpcd_core::geometry::TriMesh;
use gpcd_core::geometry::primitives;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Built-in scene files: (name, TOML text).
pub const BUILTIN_SCENES: &[(&str, &str)] = &[
    ("street", include_str!("../../../config/scenes/street.toml")),
    (
        "street-small",
        include_str!("../../../config/scenes/street-small.toml"),
    ),
    (
        "objects",
        include_str!("../../../config/scenes/objects.toml"),
    ),
    (
        "bunny-turntable",
        include_str!("../../../config/scenes/bunny-turntable.toml"),
    ),
];

/// A parsed scene file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// Scene name.
    pub name: String,
    /// A procedural street.
    #[serde(default)]
    pub street: Option<StreetParams>,
    /// A flat floor.
    #[serde(default)]
    pub ground: Option<GroundSpec>,
    /// Extra materials.
    #[serde(default, rename = "material")]
    pub materials: Vec<Material>,
    /// Procedural shapes.
    #[serde(default, rename = "primitive")]
    pub primitives: Vec<PrimitiveSpec>,
    /// Meshes from files.
    #[serde(default, rename = "mesh")]
    pub meshes: Vec<MeshSpec>,
    /// The default sensor trajectory.
    #[serde(default)]
    pub trajectory: Option<Trajectory>,
    /// Folder that relative mesh paths resolve against.
    #[serde(skip)]
    pub base_dir: PathBuf,
}

/// A square floor at height `z`, side `size` metres.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundSpec {
    pub size: f32,
    #[serde(default)]
    pub z: f32,
    #[serde(default = "concrete")]
    pub material: String,
    /// Tessellation cell size, metres.
    #[serde(default = "one")]
    pub cell: f32,
}

fn concrete() -> String {
    "concrete".into()
}
fn default_material() -> String {
    "default".into()
}
fn one() -> f32 {
    1.0
}
fn object_class() -> ObjectClass {
    ObjectClass::Object
}

/// A procedural shape (gpcd's primitives plus a cylinder), in metres.
#[derive(Clone, Debug, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case")]
pub enum Shape {
    /// Icosphere (20·4^subdivisions faces).
    Sphere {
        radius: f32,
        #[serde(default = "three")]
        subdivisions: u32,
    },
    /// Torus around z.
    Torus {
        major: f32,
        minor: f32,
        #[serde(default = "sixty_four")]
        segments: u32,
    },
    /// Axis-aligned box of full size `size`.
    Box { size: [f32; 3] },
    /// Square in z = 0, side `size`.
    Plane {
        size: f32,
        #[serde(default = "one_u")]
        cells: u32,
    },
    /// Closed cylinder around z, from 0 to `height`.
    Cylinder {
        radius: f32,
        height: f32,
        #[serde(default = "sixty_four")]
        segments: u32,
    },
}

fn three() -> u32 {
    3
}
fn sixty_four() -> u32 {
    64
}
fn one_u() -> u32 {
    1
}

impl Shape {
    /// The mesh of the shape in its own frame.
    pub fn mesh(&self) -> TriMesh {
        match *self {
            Shape::Sphere {
                radius,
                subdivisions,
            } => primitives::icosphere(radius, subdivisions.min(7)),
            Shape::Torus {
                major,
                minor,
                segments,
            } => primitives::torus(major, minor, segments, (segments / 2).max(3)),
            Shape::Box { size } => {
                primitives::cuboid([size[0] / 2.0, size[1] / 2.0, size[2] / 2.0])
            }
            Shape::Plane { size, cells } => primitives::plane(size, cells.clamp(1, 2048)),
            Shape::Cylinder {
                radius,
                height,
                segments,
            } => shapes::cylinder(radius, height, segments),
        }
    }
}

/// A placed procedural shape.
#[derive(Clone, Debug, Deserialize)]
pub struct PrimitiveSpec {
    #[serde(flatten)]
    pub shape: Shape,
    /// Where the shape's origin goes, metres.
    #[serde(default)]
    pub position: [f64; 3],
    /// Rotation about world x, then y, then z, degrees.
    #[serde(default)]
    pub rotation_deg: [f64; 3],
    #[serde(default = "default_material")]
    pub material: String,
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default = "object_class")]
    pub class: ObjectClass,
}

/// How a file mesh is anchored before rotation and translation.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum Anchor {
    /// Bounding-box centre in x/y, bottom at z = 0.
    #[default]
    Bottom,
    /// Bounding-box centre at the origin.
    Center,
    /// Keep the file's coordinates.
    Origin,
}

/// Which axis is up in a mesh file.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum Up {
    #[default]
    Z,
    Y,
}

/// A mesh file placed in the scene.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeshSpec {
    /// OFF/OBJ/PLY path: absolute, relative to the scene file, or `shared:<rel>`.
    pub path: String,
    #[serde(default)]
    pub position: [f64; 3],
    #[serde(default)]
    pub rotation_deg: [f64; 3],
    /// Uniform scale (applied after `up`, before `fit`).
    #[serde(default)]
    pub scale: Option<f32>,
    /// Scale so that the largest bounding-box extent is `fit` metres.
    #[serde(default)]
    pub fit: Option<f32>,
    #[serde(default)]
    pub anchor: Anchor,
    #[serde(default)]
    pub up: Up,
    #[serde(default = "default_material")]
    pub material: String,
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default = "object_class")]
    pub class: ObjectClass,
}

impl SceneSpec {
    /// Parses scene TOML; `base_dir` is where relative mesh paths resolve.
    pub fn parse(text: &str, origin: &Path, base_dir: PathBuf) -> Result<SceneSpec> {
        let mut s: SceneSpec = toml::from_str(text).map_err(|e| Error::Toml {
            path: origin.to_path_buf(),
            reason: e.to_string().replace('\n', " "),
        })?;
        s.base_dir = base_dir;
        Ok(s)
    }

    /// A built-in scene by name, or a scene file by path.
    pub fn load(name_or_path: &str) -> Result<SceneSpec> {
        if let Some((_, text)) = BUILTIN_SCENES.iter().find(|(n, _)| *n == name_or_path) {
            return SceneSpec::parse(
                text,
                Path::new(&format!("<built-in scene {name_or_path}>")),
                PathBuf::from("."),
            );
        }
        let p = Path::new(name_or_path);
        if !p.exists() {
            let names: Vec<&str> = BUILTIN_SCENES.iter().map(|(n, _)| *n).collect();
            return Err(Error::config(
                format!("scene {name_or_path:?}"),
                format!(
                    "neither a built-in scene ({}) nor an existing file",
                    names.join(", ")
                ),
            ));
        }
        let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
        let dir = p
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        SceneSpec::parse(&text, p, dir)
    }

    /// The trajectory to use when none is given: the file's, or a default.
    pub fn default_trajectory(&self) -> Trajectory {
        match (&self.trajectory, &self.street) {
            (Some(t), _) => t.clone(),
            (None, Some(st)) => Trajectory::street_drive(st),
            (None, None) => Trajectory::default(),
        }
    }

    fn resolve(&self, path: &str) -> Result<PathBuf> {
        if let Some(rel) = path.strip_prefix("shared:") {
            return gpcd_core::util::paths::shared_path(rel).ok_or_else(|| {
                Error::config(
                    format!("mesh {path:?}"),
                    "not found under the shared folder (set GPCD_SHARED_DIR)",
                )
            });
        }
        let p = Path::new(path);
        Ok(if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        })
    }

    /// Builds the scene (the procedural parts are drawn from `seed`).
    pub fn build(&self, seed: u64) -> Result<Scene> {
        let mut b = SceneBuilder::new(&self.name);
        for m in &self.materials {
            if !(0.0..=1.0).contains(&m.reflectivity) {
                return Err(Error::config(
                    format!("material {:?}", m.name),
                    format!("reflectivity {} is outside 0–1", m.reflectivity),
                ));
            }
            b.materials_mut().upsert(m.clone());
        }
        if let Some(st) = &self.street {
            validate_street(st)?;
            build_street(&mut b, st, seed)?;
        }
        if let Some(g) = &self.ground {
            if !(g.size > 0.0 && g.size.is_finite() && g.cell > 0.0) {
                return Err(Error::config("ground", "size and cell must be positive"));
            }
            let mat = b.material(&g.material)?;
            let id = b.object(ObjectClass::Ground, "ground");
            let mut m = shapes::MeshBuf::default();
            let h = g.size / 2.0;
            m.grid(-h, h, -h, h, g.z, g.cell.max(g.size / 512.0), true);
            b.add(id, &m.finish(), mat);
        }
        for (i, p) in self.primitives.iter().enumerate() {
            let mat = b.material(&p.material)?;
            let name = p
                .name
                .clone()
                .unwrap_or_else(|| format!("primitive_{}", i + 1));
            let id = b.object(p.class, name);
            let pose = placement(p.position, p.rotation_deg);
            b.add(
                id,
                &shapes::transformed(&p.shape.mesh(), [1.0; 3], &pose),
                mat,
            );
        }
        for (i, m) in self.meshes.iter().enumerate() {
            let path = self.resolve(&m.path)?;
            if !path.is_file() {
                return Err(Error::config(
                    format!("mesh {:?}", m.path),
                    format!("{} is not a file", path.display()),
                ));
            }
            let mesh = gpcd_core::io::read_mesh(&path)?;
            let placed = place_mesh(&mesh, m)
                .map_err(|reason| Error::config(format!("mesh {}", path.display()), reason))?;
            let mat = b.material(&m.material)?;
            let name = m.name.clone().unwrap_or_else(|| {
                path.file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_else(|| format!("mesh_{}", i + 1))
            });
            let id = b.object(m.class, name);
            b.add(id, &placed, mat);
        }
        b.build()
    }
}

fn placement(position: [f64; 3], rotation_deg: [f64; 3]) -> Pose {
    Pose::from_euler_xyz(
        rotation_deg[0].to_radians(),
        rotation_deg[1].to_radians(),
        rotation_deg[2].to_radians(),
        position,
    )
}

fn validate_street(st: &StreetParams) -> Result<()> {
    let positive = [
        ("length", st.length),
        ("road_width", st.road_width),
        ("sidewalk_width", st.sidewalk_width),
        ("ground_cell", st.ground_cell),
        ("building_depth", st.building_depth),
        ("floor_height", st.floor_height),
        ("bay_width", st.bay_width),
    ];
    for (name, v) in positive {
        if !(v > 0.0 && v.is_finite()) {
            return Err(Error::config(
                format!("street.{name}"),
                format!("must be positive, got {v}"),
            ));
        }
    }
    if st.length > 5000.0 || st.ground_cell < 0.05 {
        return Err(Error::config(
            "street",
            "length ≤ 5000 m and ground_cell ≥ 0.05 m keep the mesh a sane size",
        ));
    }
    for (name, r) in [
        ("building_width", st.building_width),
        ("building_height", st.building_height),
        ("building_gap", st.building_gap),
    ] {
        if !(r[0] >= 0.0 && r[1] >= r[0] && r[1].is_finite()) {
            return Err(Error::config(
                format!("street.{name}"),
                format!("must be a range [lo, hi] with 0 ≤ lo ≤ hi, got {r:?}"),
            ));
        }
    }
    if st.building_width[0] <= 0.5 {
        return Err(Error::config(
            "street.building_width",
            "minimum must exceed 0.5 m",
        ));
    }
    Ok(())
}

/// Applies up-axis conversion, scale/fit, anchoring and the placement pose.
fn place_mesh(mesh: &TriMesh, m: &MeshSpec) -> std::result::Result<TriMesh, String> {
    if mesh.faces.is_empty() {
        return Err("has no faces".into());
    }
    let mut v: Vec<[f32; 3]> = mesh
        .vertices
        .iter()
        .map(|p| match m.up {
            Up::Z => *p,
            // Y-up to Z-up: rotate +90° about x (y → z, z → −y).
            Up::Y => [p[0], -p[2], p[1]],
        })
        .collect();
    if let Some(i) = v.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(format!("vertex {i} is not finite"));
    }
    let s = m.scale.unwrap_or(1.0);
    if !(s > 0.0 && s.is_finite()) {
        return Err(format!("scale must be positive, got {s}"));
    }
    v.iter_mut()
        .for_each(|p| *p = [p[0] * s, p[1] * s, p[2] * s]);
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in &v {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    if let Some(fit) = m.fit {
        let ext = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max);
        if !(fit > 0.0 && fit.is_finite() && ext > 0.0) {
            return Err(format!(
                "fit must be positive and the mesh non-degenerate (fit {fit}, extent {ext})"
            ));
        }
        let k = fit / ext;
        v.iter_mut()
            .for_each(|p| *p = [p[0] * k, p[1] * k, p[2] * k]);
        for a in 0..3 {
            lo[a] *= k;
            hi[a] *= k;
        }
    }
    let shift = match m.anchor {
        Anchor::Origin => [0.0; 3],
        Anchor::Center => [
            -(lo[0] + hi[0]) / 2.0,
            -(lo[1] + hi[1]) / 2.0,
            -(lo[2] + hi[2]) / 2.0,
        ],
        Anchor::Bottom => [-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]],
    };
    v.iter_mut()
        .for_each(|p| *p = [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]);
    let pose = placement(m.position, m.rotation_deg);
    Ok(shapes::transformed(
        &TriMesh {
            vertices: v,
            faces: mesh.faces.clone(),
        },
        [1.0; 3],
        &pose,
    ))
}
