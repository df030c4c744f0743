//! Surface materials: what the noise model needs to know about a triangle.

use serde::{Deserialize, Serialize};

/// A surface material.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Material {
    /// Name used by scene files (`asphalt`, `glass`, …).
    pub name: String,
    /// Diffuse reflectivity at the sensor wavelength, 0–1. Drives the Blensor drop rule
    /// beyond 50 m and the intensity proxy.
    pub reflectivity: f32,
    /// Display colour (sRGB 0–255), written as PCD `rgb` and LAS RGB.
    #[serde(default = "grey")]
    pub color: [u8; 3],
    /// A specular mirror: with mirror ghosts on, rays reflect off it (Blensor's mirror model).
    #[serde(default)]
    pub mirror: bool,
}

fn grey() -> [u8; 3] {
    [160, 160, 160]
}

impl Material {
    fn new(name: &str, reflectivity: f32, color: [u8; 3], mirror: bool) -> Self {
        Material {
            name: name.into(),
            reflectivity,
            color,
            mirror,
        }
    }
}

/// The built-in material table; scene files may add to it or override entries by name.
///
/// Reflectivities are rough values for a 905 nm laser (dark asphalt ≈ 0.1–0.2, light
/// plaster ≈ 0.5–0.7, retro-reflective road paint ≈ 0.8, glass mostly transmits ≈ 0.05).
pub fn builtin_materials() -> Vec<Material> {
    vec![
        Material::new("default", 0.5, [180, 180, 180], false),
        Material::new("asphalt", 0.15, [60, 60, 64], false),
        Material::new("concrete", 0.35, [170, 170, 165], false),
        Material::new("marking", 0.8, [240, 240, 240], false),
        Material::new("plaster", 0.6, [220, 205, 180], false),
        Material::new("brick", 0.3, [160, 80, 60], false),
        Material::new("roof", 0.2, [110, 60, 50], false),
        Material::new("glass", 0.05, [120, 160, 190], true),
        Material::new("car_paint", 0.5, [200, 30, 30], false),
        Material::new("rubber", 0.05, [25, 25, 25], false),
        Material::new("metal", 0.6, [150, 155, 160], false),
        Material::new("bark", 0.25, [90, 60, 40], false),
        Material::new("foliage", 0.4, [60, 130, 50], false),
        Material::new("clothing", 0.3, [50, 60, 120], false),
        Material::new("skin", 0.45, [225, 180, 150], false),
        Material::new("plastic", 0.5, [200, 200, 210], false),
        Material::new("mirror", 0.9, [230, 230, 240], true),
    ]
}

/// A material table with lookup by name.
#[derive(Clone, Debug, PartialEq)]
pub struct MaterialTable {
    /// Materials; a triangle's material is an index into this list.
    pub materials: Vec<Material>,
}

impl Default for MaterialTable {
    fn default() -> Self {
        MaterialTable {
            materials: builtin_materials(),
        }
    }
}

impl MaterialTable {
    /// The index of the material called `name`.
    pub fn index(&self, name: &str) -> Option<u16> {
        self.materials
            .iter()
            .position(|m| m.name == name)
            .map(|i| i as u16)
    }

    /// Adds `m`, replacing an entry of the same name; returns its index.
    pub fn upsert(&mut self, m: Material) -> u16 {
        match self.index(&m.name) {
            Some(i) => {
                self.materials[i as usize] = m;
                i
            }
            None => {
                self.materials.push(m);
                (self.materials.len() - 1) as u16
            }
        }
    }

    /// Material `i` (the default material for an out-of-range index).
    pub fn get(&self, i: u16) -> &Material {
        self.materials.get(i as usize).unwrap_or(&self.materials[0])
    }
}
