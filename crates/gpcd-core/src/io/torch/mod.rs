//! Reading PyTorch checkpoints without PyTorch: both the legacy (pre-1.6) sequential pickle
//! format (score-denoise's `ckpt.pt`) and the zip format (deep-rs's `denoise.pth`).
//!
//! Only tensors are materialised; everything else in the pickle stays a passive
//! [`pickle::Value`] tree and no code is ever run. Floating tensors come out as f32.

pub mod pickle;
pub mod zip;

use crate::error::{Error, Result};
use pickle::{StorageRef, TensorRef, Value};
use std::collections::HashMap;
use std::path::Path;

/// A dense row-major f32 tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Named tensors in checkpoint order.
pub type StateDict = Vec<(String, Tensor)>;

/// A parsed checkpoint: the pickled object and its raw storages by key.
pub struct Checkpoint {
    /// The top-level object (usually a dict).
    pub root: Value,
    storages: HashMap<String, Vec<u8>>,
}

/// The legacy format's magic number 0x1950a86a20f9469cfc6c, little-endian.
const LEGACY_MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];

fn elem_size(kind: &str) -> Option<usize> {
    Some(match kind {
        "FloatStorage" | "IntStorage" => 4,
        "DoubleStorage" | "LongStorage" => 8,
        "HalfStorage" | "BFloat16Storage" | "ShortStorage" => 2,
        "ByteStorage" | "CharStorage" | "BoolStorage" => 1,
        _ => return None,
    })
}

fn collect_storages(v: &Value, out: &mut Vec<StorageRef>) {
    match v {
        Value::Storage(s) => out.push(s.clone()),
        Value::Tensor(t) => out.push(t.storage.clone()),
        Value::Tuple(x) | Value::List(x) => x.iter().for_each(|v| collect_storages(v, out)),
        Value::Dict(d) => d.iter().for_each(|(k, v)| {
            collect_storages(k, out);
            collect_storages(v, out)
        }),
        Value::Call { args, state, .. } => {
            collect_storages(args, out);
            if let Some(s) = state {
                collect_storages(s, out)
            }
        }
        _ => {}
    }
}

impl Checkpoint {
    /// Parses a checkpoint file held in memory; `what` names it in errors.
    pub fn parse(bytes: &[u8], what: &Path) -> Result<Self> {
        let ctx = |e: Error| Error::malformed(what, "PyTorch checkpoint", e.to_string());
        if zip::is_zip(bytes) {
            Self::parse_zip(bytes).map_err(ctx)
        } else {
            Self::parse_legacy(bytes).map_err(ctx)
        }
    }

    /// Reads and parses a checkpoint file.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&bytes, path)
    }

    fn parse_zip(bytes: &[u8]) -> Result<Self> {
        let entries = zip::entries(bytes)?;
        let pkl = entries
            .iter()
            .find(|e| e.name.ends_with("/data.pkl") || e.name == "data.pkl")
            .ok_or_else(|| Error::Other("no data.pkl entry".into()))?;
        let prefix = pkl.name.trim_end_matches("data.pkl").to_string();
        let (root, _) = pickle::unpickle(zip::data(bytes, pkl))?;
        let mut storages = HashMap::new();
        for e in &entries {
            if let Some(key) = e.name.strip_prefix(&format!("{prefix}data/")) {
                storages.insert(key.to_string(), zip::data(bytes, e).to_vec());
            }
        }
        Ok(Checkpoint { root, storages })
    }

    fn parse_legacy(bytes: &[u8]) -> Result<Self> {
        let mut at = 0;
        let next = |at: &mut usize| -> Result<Value> {
            let (v, n) = pickle::unpickle(&bytes[*at..])?;
            *at += n;
            Ok(v)
        };
        match next(&mut at)? {
            Value::BigInt(m) if m == LEGACY_MAGIC => {}
            _ => return Err(Error::Other("not a PyTorch file (bad magic number)".into())),
        }
        let _protocol = next(&mut at)?;
        let _sys_info = next(&mut at)?;
        let root = next(&mut at)?;
        let keys = match next(&mut at)? {
            Value::List(k) => k,
            _ => return Err(Error::Other("storage key list missing".into())),
        };
        let mut refs = Vec::new();
        collect_storages(&root, &mut refs);
        let kinds: HashMap<String, String> = refs.into_iter().map(|s| (s.key, s.kind)).collect();
        let mut storages = HashMap::new();
        for k in keys {
            let key = k
                .as_str()
                .ok_or_else(|| Error::Other("storage key is not a string".into()))?
                .to_string();
            let kind = kinds
                .get(&key)
                .ok_or_else(|| Error::Other(format!("storage {key} is not referenced")))?;
            let es = elem_size(kind)
                .ok_or_else(|| Error::Other(format!("unknown storage type {kind}")))?;
            let n = bytes
                .get(at..at + 8)
                .ok_or_else(|| Error::Other(format!("truncated before storage {key}")))?;
            let numel = i64::from_le_bytes(n.try_into().map_err(|_| Error::Other("short".into()))?);
            at += 8;
            let len = usize::try_from(numel)
                .ok()
                .and_then(|n| n.checked_mul(es))
                .filter(|&l| l <= bytes.len() - at)
                .ok_or_else(|| {
                    Error::Other(format!("storage {key} runs past the end of the file"))
                })?;
            storages.insert(key, bytes[at..at + len].to_vec());
            at += len;
        }
        Ok(Checkpoint { root, storages })
    }

    /// Materialises one tensor as row-major f32 (floating storages only).
    pub fn tensor(&self, t: &TensorRef) -> Result<Option<Tensor>> {
        let kind = t.storage.kind.as_str();
        if !matches!(
            kind,
            "FloatStorage" | "DoubleStorage" | "HalfStorage" | "BFloat16Storage"
        ) {
            return Ok(None);
        }
        let raw = self
            .storages
            .get(&t.storage.key)
            .ok_or_else(|| Error::Other(format!("storage {} missing", t.storage.key)))?;
        let es = elem_size(kind).unwrap_or(4);
        let get = |i: u64| -> Result<f32> {
            let at = usize::try_from(i)
                .ok()
                .and_then(|i| i.checked_mul(es))
                .filter(|&a| a + es <= raw.len());
            let at = at.ok_or_else(|| {
                Error::Other(format!("tensor reads past storage {}", t.storage.key))
            })?;
            let b = &raw[at..at + es];
            Ok(match kind {
                "FloatStorage" => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
                "DoubleStorage" => {
                    f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
                }
                "BFloat16Storage" => {
                    f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16)
                }
                _ => f16_to_f32(u16::from_le_bytes([b[0], b[1]])),
            })
        };
        if t.shape.len() != t.stride.len() {
            return Err(Error::Other("tensor size and stride differ in rank".into()));
        }
        let shape: Vec<usize> = t.shape.iter().map(|&s| s as usize).collect();
        // The size comes from the pickle: bound it by the elements the storage holds before
        // allocating (a view that repeats elements through zero strides is refused too).
        let numel = shape.iter().try_fold(1usize, |n, &s| n.checked_mul(s));
        let held = raw.len() / es;
        let numel = numel.filter(|&n| n <= held).ok_or_else(|| {
            Error::Other(format!(
                "tensor of shape {:?} needs more than the {held} elements of storage {}",
                t.shape, t.storage.key
            ))
        })?;
        let mut data = crate::io::alloc::vec_for(numel, "tensor").map_err(Error::Other)?;
        let mut idx = vec![0usize; shape.len()];
        for _ in 0..numel {
            let off = t.offset
                + idx
                    .iter()
                    .zip(&t.stride)
                    .map(|(&i, &s)| i as u64 * s)
                    .sum::<u64>();
            data.push(get(off)?);
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < shape[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        Ok(Some(Tensor { shape, data }))
    }

    /// The state dict: the first dict (searching `state_dict`, `model`, then the root and
    /// nested dicts breadth-first) whose values are tensors. Non-float tensors (e.g.
    /// BatchNorm's `num_batches_tracked`) are dropped.
    pub fn state_dict(&self) -> Result<StateDict> {
        let mut queue: Vec<&Value> = Vec::new();
        for key in ["state_dict", "model", "model_state_dict", "net"] {
            if let Some(v) = self.root.get(key) {
                queue.push(v);
            }
        }
        queue.push(&self.root);
        let mut i = 0;
        while i < queue.len() {
            let v = queue[i];
            i += 1;
            if let Value::Dict(items) = v {
                let tensors = items
                    .iter()
                    .filter(|(_, v)| matches!(v, Value::Tensor(_)))
                    .count();
                if tensors > 0 && tensors * 2 >= items.len() {
                    let mut out = Vec::new();
                    for (k, v) in items {
                        if let (Some(name), Value::Tensor(t)) = (k.as_str(), v)
                            && let Some(t) = self.tensor(t)?
                        {
                            out.push((name.to_string(), t));
                        }
                    }
                    return Ok(out);
                }
                queue.extend(items.iter().map(|(_, v)| v));
            }
        }
        Err(Error::Other(
            "no state dict (a dict of tensors) found in the checkpoint".into(),
        ))
    }
}

/// IEEE half → single precision.
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match (exp, frac) {
        (0, 0) => sign,
        (0, f) => {
            // Subnormal: normalise.
            let mut e = 127 - 15 + 1;
            let mut f = f;
            while f & 0x400 == 0 {
                f <<= 1;
                e -= 1;
            }
            sign | (e << 23) | ((f & 0x3ff) << 13)
        }
        (31, 0) => sign | 0x7f80_0000,
        (31, f) => sign | 0x7f80_0000 | (f << 13),
        (e, f) => sign | ((e + 127 - 15) << 23) | (f << 13),
    };
    f32::from_bits(bits)
}

/// Serialises a state dict as safetensors (F32), with `metadata`.
pub fn to_safetensors(sd: &StateDict, metadata: HashMap<String, String>) -> Result<Vec<u8>> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = sd
        .iter()
        .map(|(n, t)| {
            (
                n.clone(),
                t.shape.clone(),
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            )
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(n, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| Error::Other(format!("tensor {n}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::tensor::serialize(views, Some(metadata))
        .map_err(|e| Error::Other(format!("safetensors: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_precision_conversion() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 5.960_464_5e-8);
        assert!(f16_to_f32(0x7c00).is_infinite());
    }

    #[test]
    fn a_shape_larger_than_its_storage_is_refused_before_allocating() {
        let c = Checkpoint {
            root: Value::None,
            storages: HashMap::from([("0".to_string(), vec![0u8; 16])]),
        };
        let t = |shape: Vec<u64>| TensorRef {
            storage: StorageRef {
                kind: "FloatStorage".into(),
                key: "0".into(),
                numel: 4,
            },
            offset: 0,
            stride: vec![1; shape.len()],
            shape,
        };
        // 2^60 elements (an allocation abort before) and a product that overflows (it wrapped).
        for shape in [vec![1 << 20, 1 << 20, 1 << 20], vec![u64::MAX, 2]] {
            let e = c.tensor(&t(shape)).unwrap_err().to_string();
            assert!(e.contains("more than the 4 elements of storage 0"), "{e}");
        }
        let ok = c.tensor(&t(vec![2, 2])).unwrap().unwrap();
        assert_eq!(ok.data, vec![0.0; 4]);
    }
}
