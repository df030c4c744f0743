//! Scenes: one triangle mesh in the world frame (Z up, metres) whose every triangle is
//! tagged with an object id and a material, plus the BVH the sensors cast rays against.
//!
//! Scenes come from a scene TOML (`config/scenes/*.toml`): an optional procedural street
//! ([`street`]), procedural primitives, OFF/OBJ/PLY meshes placed with a pose and scale, extra
//! materials, and a default sensor trajectory.

pub mod shapes;
pub mod spec;
pub mod street;

use crate::error::{Error, Result};
use crate::material::MaterialTable;
use gpcd_core::geometry::{Bvh, TriMesh};
use serde::Serialize;

pub use spec::SceneSpec;

/// What an object is (drives the LAS classification of its points).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectClass {
    Road,
    Sidewalk,
    Kerb,
    Ground,
    Building,
    Car,
    Pole,
    Tree,
    Pedestrian,
    /// A mesh or primitive placed by a scene file.
    Object,
}

impl ObjectClass {
    /// ASPRS LAS classification code: ground 2, high vegetation 5, building 6, others 1
    /// (unclassified).
    pub fn las_class(self) -> u8 {
        match self {
            ObjectClass::Road | ObjectClass::Sidewalk | ObjectClass::Kerb | ObjectClass::Ground => {
                2
            }
            ObjectClass::Tree => 5,
            ObjectClass::Building => 6,
            _ => 1,
        }
    }
}

/// One object of the scene. Object ids start at 1; 0 means "no object".
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SceneObject {
    /// The object id written with every point that hits it.
    pub id: u32,
    /// What the object is.
    pub class: ObjectClass,
    /// A human-readable name (`building_3`, `bunny`, …).
    pub name: String,
}

/// A tagged triangle mesh with its BVH. Immutable once built.
pub struct Scene {
    /// Scene name (from the scene file).
    pub name: String,
    /// All triangles, world frame, metres.
    pub mesh: TriMesh,
    /// Object id of each face (`face_object[f]`, ≥ 1).
    pub face_object: Vec<u32>,
    /// Material index of each face into [`Scene::materials`].
    pub face_material: Vec<u16>,
    /// The material table.
    pub materials: MaterialTable,
    /// Objects; `objects[id - 1].id == id`.
    pub objects: Vec<SceneObject>,
    /// The BVH over `mesh` (face ids are mesh face indices).
    pub bvh: Bvh,
}

impl Scene {
    /// The object with id `id`.
    pub fn object(&self, id: u32) -> Option<&SceneObject> {
        id.checked_sub(1).and_then(|i| self.objects.get(i as usize))
    }

    /// Number of triangles.
    pub fn triangles(&self) -> usize {
        self.mesh.faces.len()
    }
}

/// Builds a [`Scene`] object by object.
pub struct SceneBuilder {
    name: String,
    mesh: TriMesh,
    face_object: Vec<u32>,
    face_material: Vec<u16>,
    materials: MaterialTable,
    objects: Vec<SceneObject>,
}

impl SceneBuilder {
    /// An empty scene with the built-in materials.
    pub fn new(name: &str) -> Self {
        SceneBuilder {
            name: name.into(),
            mesh: TriMesh::default(),
            face_object: Vec::new(),
            face_material: Vec::new(),
            materials: MaterialTable::default(),
            objects: Vec::new(),
        }
    }

    /// The material table (to add materials before geometry refers to them).
    pub fn materials_mut(&mut self) -> &mut MaterialTable {
        &mut self.materials
    }

    /// Index of the material `name`.
    pub fn material(&self, name: &str) -> Result<u16> {
        self.materials.index(name).ok_or_else(|| {
            let known: Vec<&str> = self
                .materials
                .materials
                .iter()
                .map(|m| m.name.as_str())
                .collect();
            Error::config(
                format!("material {name:?}"),
                format!("unknown (known: {})", known.join(", ")),
            )
        })
    }

    /// Declares a new object and returns its id.
    pub fn object(&mut self, class: ObjectClass, name: impl Into<String>) -> u32 {
        let id = self.objects.len() as u32 + 1;
        self.objects.push(SceneObject {
            id,
            class,
            name: name.into(),
        });
        id
    }

    /// Adds the faces of `part` to object `id` with material index `material`.
    pub fn add(&mut self, id: u32, part: &TriMesh, material: u16) {
        let n = part.faces.len();
        self.mesh.append(part);
        self.face_object.extend(std::iter::repeat_n(id, n));
        self.face_material.extend(std::iter::repeat_n(material, n));
    }

    /// Finishes the scene and builds its BVH. Fails on an empty scene or non-finite vertices.
    pub fn build(self) -> Result<Scene> {
        let _span = tracing::info_span!("scene_build", scene = %self.name).entered();
        if self.mesh.faces.is_empty() {
            return Err(Error::config(
                format!("scene {:?}", self.name),
                "has no triangles",
            ));
        }
        if let Some(i) = self
            .mesh
            .vertices
            .iter()
            .position(|p| p.iter().any(|c| !c.is_finite()))
        {
            return Err(Error::config(
                format!("scene {:?}", self.name),
                format!("vertex {i} is not finite"),
            ));
        }
        let t = std::time::Instant::now();
        let bvh = Bvh::new(&self.mesh);
        tracing::info!(
            triangles = self.mesh.faces.len(),
            objects = self.objects.len(),
            bvh_ms = t.elapsed().as_secs_f64() * 1e3,
            "scene built"
        );
        Ok(Scene {
            name: self.name,
            mesh: self.mesh,
            face_object: self.face_object,
            face_material: self.face_material,
            materials: self.materials,
            objects: self.objects,
            bvh,
        })
    }
}
