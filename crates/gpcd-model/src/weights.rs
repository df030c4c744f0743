//! Strict safetensors loading: every tensor a model expects must be present with the exact
//! shape and dtype, and nothing else may be in the file.
//!
//! A model takes its tensors one by one with [`WeightFile::take`] (which names the tensor in
//! any error) and finally calls [`WeightFile::finish`], which rejects files holding tensors the
//! model did not ask for — so a PSR file handed to the Score loader, or a checkpoint of a
//! different architecture, fails with one clear line instead of loading garbage.

use gpcd_core::error::{Error, Result};
use gpcd_core::io::alloc;
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One tensor as stored: shape and little-endian f32 values (row-major).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Dimensions, outermost first (PyTorch order, e.g. Linear weight `(out, in)`).
    pub shape: Vec<usize>,
    /// Values in row-major order.
    pub data: Vec<f32>,
}

/// A parsed safetensors file whose tensors are taken out by name.
#[derive(Debug)]
pub struct WeightFile {
    path: PathBuf,
    tensors: BTreeMap<String, Result<Tensor, String>>,
    metadata: BTreeMap<String, String>,
}

impl WeightFile {
    /// Reads and parses `path`; `embedded:<name>` opens a weights file built into the binary
    /// ([`crate::shipped`]).
    pub fn open(path: &Path) -> Result<Self> {
        if let Some(bytes) = crate::shipped::lookup(path) {
            return Self::from_bytes(path, bytes?);
        }
        // A weights file is read whole: refuse devices and pipes (`/dev/zero` would never
        // end), so what is read is bounded by a size the file system states.
        let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
        if !meta.is_file() {
            return Err(Error::Weights {
                path: path.to_path_buf(),
                reason: "not a regular file".into(),
            });
        }
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(path, &bytes)
    }

    /// Parses an in-memory safetensors buffer; `path` is only used in messages.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let err = |reason: String| Error::Weights {
            path: path.to_path_buf(),
            reason,
        };
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| err(format!("not a valid safetensors file: {e}")))?;
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| err(format!("not a valid safetensors file: {e}")))?;
        let metadata = meta
            .metadata()
            .as_ref()
            .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
            .unwrap_or_default();
        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            // Keep non-f32 tensors as an error to report only if the model asks for them.
            let entry = if view.dtype() == Dtype::F32 {
                // The tensor's bytes are in `bytes` (safetensors checks the offsets), so this
                // is bounded by the file's size; a host short of memory gets an error, not an
                // abort.
                let bytes = view.data();
                let mut data = alloc::vec_for::<f32>(bytes.len() / 4, &format!("tensor `{name}`"))
                    .map_err(err)?;
                data.extend(
                    bytes
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                );
                Ok(Tensor {
                    shape: view.shape().to_vec(),
                    data,
                })
            } else {
                Err(format!(
                    "tensor `{name}` has dtype {:?}, expected F32",
                    view.dtype()
                ))
            };
            tensors.insert(name.to_string(), entry);
        }
        Ok(WeightFile {
            path: path.to_path_buf(),
            tensors,
            metadata,
        })
    }

    /// The file this was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `__metadata__` string map of the file (may be empty).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Checks that the metadata's `format` is `expected` (a model file of another kind, or an
    /// unlabelled one, is refused with both formats named); `what` names the kind in errors.
    pub fn require_format(&self, expected: &str, what: &str) -> Result<()> {
        if self.metadata.get("format").map(String::as_str) == Some(expected) {
            return Ok(());
        }
        Err(Error::invalid(
            what,
            format!(
                "{}: not a {expected} model (metadata format = {:?})",
                self.path.display(),
                self.metadata.get("format")
            ),
        ))
    }

    /// The metadata value `key` as a number (`what` names the model kind in errors).
    pub fn metadata_number(&self, key: &str, what: &str) -> Result<usize> {
        self.metadata
            .get(key)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| {
                Error::invalid(what, format!("metadata {key:?} missing or not a number"))
            })
    }

    /// Removes the linear layer `{name}.weight` `(n_out, n_in)` and `{name}.bias` `(n_out)`
    /// (PyTorch layout) as a [`Dense`](crate::kernels::Dense).
    pub fn take_linear(
        &mut self,
        name: &str,
        n_in: usize,
        n_out: usize,
    ) -> Result<crate::kernels::Dense> {
        let weight = self.take(&format!("{name}.weight"), &[n_out, n_in])?;
        let bias = self.take(&format!("{name}.bias"), &[n_out])?;
        Ok(crate::kernels::Dense::new(n_in, n_out, weight, Some(bias)))
    }

    /// The number of f32 values in the tensors not yet taken (non-f32 tensors count 0).
    pub fn value_count(&self) -> usize {
        self.tensors
            .values()
            .filter_map(|t| t.as_ref().ok())
            .map(|t| t.data.len())
            .sum()
    }

    /// Names not yet taken.
    pub fn remaining(&self) -> Vec<&str> {
        self.tensors.keys().map(String::as_str).collect()
    }

    fn error(&self, reason: String) -> Error {
        Error::Weights {
            path: self.path.clone(),
            reason,
        }
    }

    /// Removes tensor `name`, checking that it is f32 with exactly `shape`; returns its values.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let t = match self.tensors.remove(name) {
            None => {
                return Err(self.error(format!(
                    "missing tensor `{name}` (shape {shape:?}); is this the right model file?"
                )));
            }
            Some(Err(reason)) => return Err(self.error(reason)),
            Some(Ok(t)) => t,
        };
        if t.shape != shape {
            return Err(self.error(format!(
                "tensor `{name}` has shape {:?}, expected {shape:?}",
                t.shape
            )));
        }
        if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
            return Err(self.error(format!(
                "tensor `{name}` holds a non-finite value at flat index {i}"
            )));
        }
        Ok(t.data)
    }

    /// Every tensor and the metadata; fails on the first tensor that is not F32.
    pub fn into_parts(self) -> Result<(BTreeMap<String, Tensor>, BTreeMap<String, String>)> {
        let mut tensors = BTreeMap::new();
        for (name, t) in self.tensors {
            match t {
                Ok(t) => tensors.insert(name, t),
                Err(reason) => {
                    return Err(Error::Weights {
                        path: self.path,
                        reason,
                    });
                }
            };
        }
        Ok((tensors, self.metadata))
    }

    /// Fails when tensors remain that no layer asked for (a different architecture).
    pub fn finish(self) -> Result<()> {
        if self.tensors.is_empty() {
            return Ok(());
        }
        let names: Vec<&str> = self.tensors.keys().map(String::as_str).take(5).collect();
        Err(self.error(format!(
            "{} unexpected tensor(s), e.g. `{}`; is this the right model file?",
            self.tensors.len(),
            names.join("`, `")
        )))
    }
}

/// Returns `bytes` (a safetensors file) with its `__metadata__` edited: each `(key, Some(v))`
/// of `edits` sets `key`, each `(key, None)` removes it. Only the JSON header is rewritten;
/// the tensor bytes are copied unchanged, so every tensor keeps its exact value.
pub fn with_metadata(
    path: &Path,
    bytes: &[u8],
    edits: &[(String, Option<String>)],
) -> Result<Vec<u8>> {
    let err = |reason: String| Error::Weights {
        path: path.to_path_buf(),
        reason,
    };
    SafeTensors::deserialize(bytes)
        .map_err(|e| err(format!("not a valid safetensors file: {e}")))?;
    // Validated above: 8-byte little-endian header length, then the JSON header, then data.
    let n = u64::from_le_bytes(
        bytes[..8]
            .try_into()
            .map_err(|_| err("short file".into()))?,
    ) as usize;
    let (header, data) = bytes[8..].split_at(n);
    let mut header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|e| err(format!("header: {e}")))?;
    let mut meta = match header.remove("__metadata__") {
        Some(serde_json::Value::Object(m)) => m,
        None => serde_json::Map::new(),
        Some(other) => return Err(err(format!("__metadata__ is not a map: {other}"))),
    };
    for (key, value) in edits {
        match value {
            Some(v) => meta.insert(key.clone(), serde_json::Value::String(v.clone())),
            None => meta.remove(key),
        };
    }
    if !meta.is_empty() {
        header.insert("__metadata__".into(), serde_json::Value::Object(meta));
    }
    let mut json = serde_json::to_vec(&header).map_err(|e| err(format!("header: {e}")))?;
    // Keep the data section 8-byte aligned, as safetensors writers do.
    while json.len() % 8 != 0 {
        json.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + json.len() + data.len());
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(data);
    SafeTensors::deserialize(&out).map_err(|e| err(format!("edited header is invalid: {e}")))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;

    #[test]
    fn every_embedded_file_opens_by_its_embedded_path() {
        for f in crate::shipped::FILES {
            let p = crate::shipped::path(f.name);
            let w = WeightFile::open(&p).unwrap_or_else(|e| panic!("{}: {e}", f.name));
            assert!(!w.tensors.is_empty(), "{}", f.name);
        }
        let e = WeightFile::open(Path::new("embedded:missing.safetensors")).unwrap_err();
        assert!(e.to_string().contains("no embedded weights"), "{e}");
    }

    fn file(entries: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
        let views: Vec<(String, TensorView<'_>)> = entries
            .iter()
            .map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        safetensors::serialize(views, None).unwrap()
    }

    fn f32_bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn take_checks_name_shape_dtype_and_leftovers() {
        let bytes = file(&[
            (
                "a.weight",
                Dtype::F32,
                vec![2, 3],
                f32_bytes(&[1., 2., 3., 4., 5., 6.]),
            ),
            ("a.bias", Dtype::F32, vec![2], f32_bytes(&[7., 8.])),
            ("b", Dtype::F16, vec![1], vec![0, 0]),
            ("nan", Dtype::F32, vec![1], f32_bytes(&[f32::NAN])),
        ]);
        let p = Path::new("m.safetensors");
        let mut w = WeightFile::from_bytes(p, &bytes).unwrap();
        assert_eq!(w.take("a.weight", &[2, 3]).unwrap()[5], 6.0);
        let e = w.take("a.bias", &[3]).unwrap_err().to_string();
        assert!(e.contains("a.bias") && e.contains("[2]"), "{e}");
        let e = w.take("b", &[1]).unwrap_err().to_string();
        assert!(e.contains("`b`") && e.contains("F16"), "{e}");
        let e = w.take("missing", &[1]).unwrap_err().to_string();
        assert!(e.contains("missing tensor `missing`"), "{e}");
        let e = w.take("nan", &[1]).unwrap_err().to_string();
        assert!(e.contains("non-finite"), "{e}");
        let mut w = WeightFile::from_bytes(p, &bytes).unwrap();
        w.take("a.weight", &[2, 3]).unwrap();
        let e = w.finish().unwrap_err().to_string();
        assert!(e.contains("3 unexpected"), "{e}");
    }

    #[test]
    fn devices_and_folders_are_refused_before_reading() {
        for p in ["/dev/zero", "/"] {
            let path = Path::new(p);
            if !path.exists() {
                continue;
            }
            let Err(e) = WeightFile::open(path) else {
                panic!("{p}: opened as weights");
            };
            let e = e.to_string();
            assert!(e.contains("not a regular file"), "{p}: {e}");
        }
    }

    #[test]
    fn garbage_is_a_clear_error() {
        let e = WeightFile::from_bytes(Path::new("x"), b"not a file")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("weights x: not a valid safetensors"), "{e}");
        let e = WeightFile::from_bytes(Path::new("x"), &[]).unwrap_err();
        assert!(matches!(e, Error::Weights { .. }));
    }

    #[test]
    fn metadata_edits_keep_every_tensor_byte() {
        let values = f32_bytes(&[1.5, -2.0, 3.25]);
        let views = vec![(
            "w".to_string(),
            TensorView::new(Dtype::F32, vec![3], &values).unwrap(),
        )];
        let mut meta = std::collections::HashMap::new();
        meta.insert("keep".to_string(), "1".to_string());
        meta.insert("drop".to_string(), "2".to_string());
        let bytes = safetensors::serialize(views, Some(meta)).unwrap();
        let p = Path::new("m.safetensors");
        let edits = [
            ("drop".to_string(), None),
            ("new".to_string(), Some("x y".to_string())),
        ];
        let out = with_metadata(p, &bytes, &edits).unwrap();
        let mut w = WeightFile::from_bytes(p, &out).unwrap();
        let m: Vec<(&str, &str)> = w
            .metadata()
            .iter()
            .map(|(k, v)| (k.as_str(), v.as_str()))
            .collect();
        assert_eq!(m, [("keep", "1"), ("new", "x y")]);
        assert_eq!(w.take("w", &[3]).unwrap(), [1.5, -2.0, 3.25]);
        assert!(
            out.ends_with(&values),
            "tensor bytes must be copied unchanged"
        );
        // Removing every key leaves a file without metadata; garbage is an error.
        let bare = with_metadata(p, &out, &[("keep".into(), None), ("new".into(), None)]).unwrap();
        assert!(
            WeightFile::from_bytes(p, &bare)
                .unwrap()
                .metadata()
                .is_empty()
        );
        assert!(with_metadata(p, b"not a file", &edits).is_err());
    }
}
