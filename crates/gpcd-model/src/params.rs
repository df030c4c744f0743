//! Named parameter sets, their safetensors files, and the Adam optimiser.
//!
//! One format for every weight file the project writes or reads: safetensors, F32, tensor
//! names and shapes as in the networks' PyTorch state dicts (Linear `(out, in)`, 1×1 conv
//! `(out, in, 1)`, biases `(out)`), BatchNorm running statistics as `running_mean` /
//! `running_var` buffers. Training checkpoints are the same files with the Adam moments
//! added under `adam.m.<name>` / `adam.v.<name>` and the trainer's state in the string
//! metadata.

use crate::tensor::Mat;
use crate::weights::{Tensor, WeightFile};
use gpcd_core::error::{Error, Result};
use gpcd_core::io::atomic::write_atomic;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;

/// One named tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    /// State-dict name, e.g. `edge.0.dense.1.weight`.
    pub name: String,
    /// Shape as stored in the file.
    pub shape: Vec<usize>,
    /// Values viewed as a matrix: `shape[0] × Π shape[1..]` (a 1-D tensor is `1 × n`).
    pub value: Mat,
    /// Whether the optimiser updates it (false for BatchNorm running statistics).
    pub trainable: bool,
}

/// An ordered set of named tensors; ids are positions.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ParamSet {
    entries: Vec<Entry>,
    index: HashMap<String, usize>,
}

fn as_mat(shape: &[usize], data: Vec<f32>) -> Mat {
    let (rows, cols) = match shape.len() {
        0 => (1, 1),
        1 => (1, shape[0]),
        _ => (shape[0], shape[1..].iter().product()),
    };
    Mat { rows, cols, data }
}

impl ParamSet {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a tensor and returns its id; fails on a duplicate name or a wrong length.
    pub fn add(
        &mut self,
        name: &str,
        shape: &[usize],
        data: Vec<f32>,
        trainable: bool,
    ) -> Result<usize> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::Mismatch(format!(
                "{name}: shape {shape:?} needs {n} values, got {}",
                data.len()
            )));
        }
        if self.index.contains_key(name) {
            return Err(Error::Mismatch(format!("duplicate tensor name {name}")));
        }
        let id = self.entries.len();
        self.entries.push(Entry {
            name: name.to_string(),
            shape: shape.to_vec(),
            value: as_mat(shape, data),
            trainable,
        });
        self.index.insert(name.to_string(), id);
        Ok(id)
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Every entry in id order.
    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    /// The id of `name`.
    pub fn id(&self, name: &str) -> Result<usize> {
        self.index
            .get(name)
            .copied()
            .ok_or_else(|| Error::Mismatch(format!("no tensor named {name}")))
    }

    /// The value of tensor `id`.
    pub fn get(&self, id: usize) -> &Mat {
        &self.entries[id].value
    }

    /// The value of tensor `id`, mutable.
    pub fn get_mut(&mut self, id: usize) -> &mut Mat {
        &mut self.entries[id].value
    }

    /// The entry of tensor `id`.
    pub fn entry(&self, id: usize) -> &Entry {
        &self.entries[id]
    }

    /// Trainable scalars in total.
    pub fn trainable_count(&self) -> usize {
        self.entries
            .iter()
            .filter(|e| e.trainable)
            .map(|e| e.value.data.len())
            .sum()
    }

    /// Serialises all tensors (plus `extra` tensors, e.g. optimiser moments) and `metadata`.
    pub fn to_bytes(
        &self,
        extra: &[(String, Vec<usize>, &[f32])],
        metadata: &BTreeMap<String, String>,
    ) -> Result<Vec<u8>> {
        let mut bytes: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for e in &self.entries {
            bytes.push((e.name.clone(), e.shape.clone(), f32_bytes(&e.value.data)));
        }
        for (name, shape, data) in extra {
            bytes.push((name.clone(), shape.clone(), f32_bytes(data)));
        }
        let views = bytes
            .iter()
            .map(|(n, s, b)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
            })
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| Error::Other(format!("safetensors view: {e}")))?;
        let meta: HashMap<String, String> = metadata.clone().into_iter().collect();
        safetensors::serialize(views, Some(meta))
            .map_err(|e| Error::Other(format!("safetensors serialise: {e}")))
    }

    /// Writes the set atomically to `path`.
    pub fn save(&self, path: &Path, metadata: &BTreeMap<String, String>) -> Result<()> {
        let bytes = self.to_bytes(&[], metadata)?;
        write_atomic(path, |w| {
            w.write_all(&bytes).map_err(|e| Error::io(path, e))
        })
    }

    /// Overwrites every tensor of this set from the file at `path` by name, checking shapes
    /// (a 1×1 conv `(out, in, 1)` loads into `(out, in)` and vice versa: same values). With
    /// `strict`, a tensor of the set missing from the file is an error; otherwise it keeps
    /// its value. Returns the file's metadata.
    pub fn load_from(&mut self, path: &Path, strict: bool) -> Result<BTreeMap<String, String>> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        self.load_from_bytes(&bytes, path, strict)
    }

    /// [`ParamSet::load_from`] on bytes already read (`path` names them in errors).
    pub fn load_from_bytes(
        &mut self,
        bytes: &[u8],
        path: &Path,
        strict: bool,
    ) -> Result<BTreeMap<String, String>> {
        let file = TensorFile::parse(bytes, path)?;
        for e in &mut self.entries {
            match file.get(&e.name) {
                Some((shape, data)) => {
                    let want: usize = e.shape.iter().product();
                    let squeeze = |s: &[usize]| -> Vec<usize> {
                        let mut v = s.to_vec();
                        while v.len() > 2 && v.last() == Some(&1) {
                            v.pop();
                        }
                        v
                    };
                    if data.len() != want || squeeze(&shape) != squeeze(&e.shape) {
                        return Err(Error::Weights {
                            path: path.to_path_buf(),
                            reason: format!(
                                "{}: shape {shape:?} in the file, {:?} expected",
                                e.name, e.shape
                            ),
                        });
                    }
                    e.value.data = data;
                }
                None if strict => {
                    return Err(Error::Weights {
                        path: path.to_path_buf(),
                        reason: format!("missing tensor {}", e.name),
                    });
                }
                None => {}
            }
        }
        Ok(file.metadata)
    }
}

fn f32_bytes(data: &[f32]) -> Vec<u8> {
    data.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// A parsed safetensors file: every F32 tensor by name, plus the string metadata. The
/// lenient view of [`WeightFile`] (same parser) for sets loaded by name, such as checkpoints.
pub struct TensorFile {
    tensors: BTreeMap<String, Tensor>,
    /// The file's `__metadata__` strings.
    pub metadata: BTreeMap<String, String>,
}

impl TensorFile {
    /// Reads and parses `path`.
    pub fn read(path: &Path) -> Result<Self> {
        Self::from_weights(WeightFile::open(path)?)
    }

    /// Parses safetensors bytes; non-F32 tensors are an error.
    pub fn parse(bytes: &[u8], path: &Path) -> Result<Self> {
        Self::from_weights(WeightFile::from_bytes(path, bytes)?)
    }

    /// The tensors of an opened weight file (after its metadata was checked, say).
    pub fn from_weights(file: WeightFile) -> Result<Self> {
        let (tensors, metadata) = file.into_parts()?;
        Ok(TensorFile { tensors, metadata })
    }

    /// Shape and values of `name`.
    pub fn get(&self, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
        self.tensors
            .get(name)
            .map(|t| (t.shape.clone(), t.data.clone()))
    }

    /// Every tensor name, sorted.
    pub fn names(&self) -> Vec<String> {
        self.tensors.keys().cloned().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn safetensors_round_trip_keeps_names_shapes_values_and_metadata() {
        let mut p = ParamSet::new();
        p.add(
            "a.weight",
            &[2, 3],
            vec![1.0, 2.0, 3.0, 4.0, 5.0, -6.5],
            true,
        )
        .unwrap();
        p.add("a.bias", &[2], vec![0.25, f32::MIN_POSITIVE], true)
            .unwrap();
        p.add("bn.running_var", &[2], vec![1.0, 2.0], false)
            .unwrap();
        let mut meta = BTreeMap::new();
        meta.insert("arch".to_string(), "test".to_string());
        let bytes = p.to_bytes(&[], &meta).unwrap();
        let mut q = p.clone();
        for e in 0..q.len() {
            q.get_mut(e).data.fill(0.0);
        }
        let m = q.load_from_bytes(&bytes, Path::new("mem"), true).unwrap();
        assert_eq!(p, q);
        assert_eq!(m.get("arch").map(String::as_str), Some("test"));
        // Wrong shape and missing tensors are errors.
        let mut r = ParamSet::new();
        r.add("a.weight", &[3, 2], vec![0.0; 6], true).unwrap();
        assert!(r.load_from_bytes(&bytes, Path::new("mem"), true).is_err());
        let mut s = ParamSet::new();
        s.add("missing", &[1], vec![0.0], true).unwrap();
        assert!(s.load_from_bytes(&bytes, Path::new("mem"), true).is_err());
        assert!(s.load_from_bytes(&bytes, Path::new("mem"), false).is_ok());
        assert!(
            ParamSet::new()
                .load_from_bytes(b"garbage", Path::new("mem"), true)
                .is_err()
        );
    }
}
