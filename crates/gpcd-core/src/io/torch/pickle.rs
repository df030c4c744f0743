//! A small Python-pickle virtual machine: the subset of opcodes `torch.save` emits
//! (protocols 2–5), producing a plain [`Value`] tree. Nothing is executed: globals become
//! [`Value::Global`], calls become [`Value::Call`], and the few torch constructors we need
//! (`_rebuild_tensor_v2`, `_rebuild_parameter`, `OrderedDict`) are interpreted structurally.

use crate::error::{Error, Result};
use std::collections::HashMap;

/// A decoded pickle value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer wider than 64 bits, as little-endian two's-complement bytes.
    BigInt(Vec<u8>),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// Insertion-ordered key/value pairs (dicts and OrderedDicts).
    Dict(Vec<(Value, Value)>),
    /// A reference to `module.name` (class or function), never resolved.
    Global {
        module: String,
        name: String,
    },
    /// `callable(*args)` with an optional `__setstate__` state from BUILD.
    Call {
        callable: Box<Value>,
        args: Box<Value>,
        state: Option<Box<Value>>,
    },
    /// A torch storage reference (from a persistent id).
    Storage(StorageRef),
    /// A torch tensor view into a storage.
    Tensor(TensorRef),
}

/// `('storage', storage_type, key, location, numel, ...)` as torch writes persistent ids.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StorageRef {
    /// Storage class name, e.g. `FloatStorage`, `LongStorage`.
    pub kind: String,
    /// Key of the raw data (zip entry name / legacy key).
    pub key: String,
    /// Elements in the storage.
    pub numel: u64,
}

/// A tensor as `_rebuild_tensor_v2(storage, offset, size, stride, ...)` describes it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorRef {
    pub storage: StorageRef,
    /// Offset into the storage, in elements.
    pub offset: u64,
    pub shape: Vec<u64>,
    /// Strides in elements.
    pub stride: Vec<u64>,
}

impl Value {
    /// The string inside a `Str`.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The value under string key `key` of a dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items
                .iter()
                .find(|(k, _)| k.as_str() == Some(key))
                .map(|(_, v)| v),
            _ => None,
        }
    }
}

fn err(at: usize, msg: impl std::fmt::Display) -> Error {
    Error::Other(format!("pickle: byte {at}: {msg}"))
}

enum Item {
    Mark,
    V(Value),
}

/// Runs the pickle starting at `bytes[0]`; returns the value and the bytes consumed.
pub fn unpickle(bytes: &[u8]) -> Result<(Value, usize)> {
    let mut vm = Vm {
        b: bytes,
        at: 0,
        stack: Vec::new(),
        memo: HashMap::new(),
    };
    let v = vm.run()?;
    Ok((v, vm.at))
}

struct Vm<'a> {
    b: &'a [u8],
    at: usize,
    stack: Vec<Item>,
    memo: HashMap<u32, Value>,
}

impl Vm<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8]> {
        if self.b.len() - self.at < n {
            return Err(err(self.at, format!("truncated ({n} bytes needed)")));
        }
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn le<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn line(&mut self) -> Result<String> {
        let start = self.at;
        let end = self.b[start..]
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| err(start, "unterminated text line"))?;
        self.at = start + end + 1;
        String::from_utf8(self.b[start..start + end].to_vec())
            .map_err(|_| err(start, "line is not UTF-8"))
    }
    fn text(&mut self, n: usize) -> Result<String> {
        let at = self.at;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| err(at, "string is not UTF-8"))
    }
    fn push(&mut self, v: Value) {
        self.stack.push(Item::V(v));
    }
    fn pop(&mut self) -> Result<Value> {
        match self.stack.pop() {
            Some(Item::V(v)) => Ok(v),
            Some(Item::Mark) => Err(err(self.at, "unexpected MARK on the stack")),
            None => Err(err(self.at, "stack underflow")),
        }
    }
    fn top(&mut self) -> Result<&mut Value> {
        let at = self.at;
        match self.stack.last_mut() {
            Some(Item::V(v)) => Ok(v),
            _ => Err(err(at, "no value on the stack")),
        }
    }
    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let mut out = Vec::new();
        loop {
            match self.stack.pop() {
                Some(Item::Mark) => break,
                Some(Item::V(v)) => out.push(v),
                None => return Err(err(self.at, "MARK not found")),
            }
        }
        out.reverse();
        Ok(out)
    }
    fn memo_put(&mut self, key: u32) -> Result<()> {
        let v = self.top()?.clone();
        self.memo.insert(key, v);
        Ok(())
    }
    fn memo_get(&mut self, key: u32) -> Result<()> {
        let v = self
            .memo
            .get(&key)
            .cloned()
            .ok_or_else(|| err(self.at, format!("memo key {key} missing")))?;
        self.push(v);
        Ok(())
    }

    fn run(&mut self) -> Result<Value> {
        loop {
            let at = self.at;
            let op = self.u8()?;
            match op {
                0x80 => {
                    self.u8()?; // PROTO
                }
                0x95 => {
                    self.take(8)?; // FRAME
                }
                b'.' => return self.pop(),
                b'}' => self.push(Value::Dict(Vec::new())),
                b']' => self.push(Value::List(Vec::new())),
                b')' => self.push(Value::Tuple(Vec::new())),
                0x8f => self.push(Value::List(Vec::new())), // EMPTY_SET (as a list)
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'(' => self.stack.push(Item::Mark),
                b'q' => {
                    let k = self.u8()? as u32;
                    self.memo_put(k)?
                }
                b'r' => {
                    let k = u32::from_le_bytes(self.le()?);
                    self.memo_put(k)?
                }
                0x94 => {
                    let k = self.memo.len() as u32;
                    self.memo_put(k)?
                }
                b'h' => {
                    let k = self.u8()? as u32;
                    self.memo_get(k)?
                }
                b'j' => {
                    let k = u32::from_le_bytes(self.le()?);
                    self.memo_get(k)?
                }
                b'J' => {
                    let v = i32::from_le_bytes(self.le()?);
                    self.push(Value::Int(v as i64))
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(v as i64))
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.le()?);
                    self.push(Value::Int(v as i64))
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        self.u8()? as usize
                    } else {
                        u32::from_le_bytes(self.le()?) as usize
                    };
                    let raw = self.take(n)?;
                    if n > 8 {
                        let big = raw.to_vec();
                        self.push(Value::BigInt(big));
                        continue;
                    }
                    let mut v: i64 = 0;
                    for (i, &byte) in raw.iter().enumerate() {
                        v |= (byte as i64) << (8 * i);
                    }
                    if n > 0 && n < 8 && raw[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n);
                    }
                    self.push(Value::Int(v))
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.le()?);
                    self.push(Value::Float(v))
                }
                b'X' => {
                    let n = u32::from_le_bytes(self.le()?) as usize;
                    let s = self.text(n)?;
                    self.push(Value::Str(s))
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let s = self.text(n)?;
                    self.push(Value::Str(s))
                }
                0x8d => {
                    let n = u64::from_le_bytes(self.le()?) as usize;
                    let s = self.text(n)?;
                    self.push(Value::Str(s))
                }
                b'T' | b'U' | b'B' | b'C' | 0x8e => {
                    let n = match op {
                        b'T' | b'B' => u32::from_le_bytes(self.le()?) as usize,
                        0x8e => u64::from_le_bytes(self.le()?) as usize,
                        _ => self.u8()? as usize,
                    };
                    let v = self.take(n)?.to_vec();
                    self.push(Value::Bytes(v))
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.push(Value::Global { module, name })
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(module), Value::Str(name)) => {
                            self.push(Value::Global { module, name })
                        }
                        _ => return Err(err(at, "STACK_GLOBAL needs two strings")),
                    }
                }
                b't' => {
                    let v = self.pop_mark()?;
                    self.push(Value::Tuple(v))
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut v = Vec::with_capacity(n);
                    for _ in 0..n {
                        v.push(self.pop()?);
                    }
                    v.reverse();
                    self.push(Value::Tuple(v))
                }
                b'l' => {
                    let v = self.pop_mark()?;
                    self.push(Value::List(v))
                }
                b'd' => {
                    let v = self.pop_mark()?;
                    let d = pairs(v, at)?;
                    self.push(Value::Dict(d))
                }
                b'a' => {
                    let v = self.pop()?;
                    match self.top()? {
                        Value::List(l) => l.push(v),
                        _ => return Err(err(at, "APPEND to a non-list")),
                    }
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark()?;
                    match self.top()? {
                        Value::List(l) => l.extend(items),
                        _ => return Err(err(at, "APPENDS to a non-list")),
                    }
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    dict_insert(self.top()?, vec![(k, v)], at)?
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let p = pairs(items, at)?;
                    dict_insert(self.top()?, p, at)?
                }
                b'Q' => {
                    let pid = self.pop()?;
                    self.push(Value::Storage(storage_from_pid(&pid, at)?))
                }
                b'R' | 0x81 => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    self.push(reduce(callable, args, at)?)
                }
                b'b' => {
                    let state = self.pop()?;
                    // BUILD on an OrderedDict / tensor etc. only sets attributes we ignore.
                    if let Value::Call { state: s, .. } = self.top()? {
                        *s = Some(Box::new(state))
                    }
                }
                b'0' => {
                    self.stack.pop();
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.push(v)
                }
                other => return Err(err(at, format!("unsupported opcode 0x{other:02x}"))),
            }
        }
    }
}

fn pairs(items: Vec<Value>, at: usize) -> Result<Vec<(Value, Value)>> {
    if !items.len().is_multiple_of(2) {
        return Err(err(at, "odd number of dict items"));
    }
    let mut out = Vec::with_capacity(items.len() / 2);
    let mut it = items.into_iter();
    while let (Some(k), Some(v)) = (it.next(), it.next()) {
        out.push((k, v));
    }
    Ok(out)
}

fn dict_insert(target: &mut Value, items: Vec<(Value, Value)>, at: usize) -> Result<()> {
    match target {
        Value::Dict(d) => {
            for (k, v) in items {
                match d.iter_mut().find(|(dk, _)| *dk == k) {
                    Some(slot) => slot.1 = v,
                    None => d.push((k, v)),
                }
            }
            Ok(())
        }
        _ => Err(err(at, "SETITEM(S) on a non-dict")),
    }
}

fn storage_from_pid(pid: &Value, at: usize) -> Result<StorageRef> {
    let Value::Tuple(t) = pid else {
        return Err(err(at, "persistent id is not a tuple"));
    };
    match t.as_slice() {
        [
            Value::Str(tag),
            kind,
            Value::Str(key),
            _location,
            Value::Int(numel),
            ..,
        ] if tag == "storage" => {
            let kind = match kind {
                Value::Global { name, .. } => name.clone(),
                Value::Str(s) => s.clone(),
                _ => return Err(err(at, "storage type is not a class")),
            };
            Ok(StorageRef {
                kind,
                key: key.clone(),
                numel: u64::try_from(*numel).map_err(|_| err(at, "negative storage size"))?,
            })
        }
        _ => Err(err(
            at,
            "persistent id is not ('storage', type, key, location, numel)",
        )),
    }
}

fn ints(v: &Value, at: usize, what: &str) -> Result<Vec<u64>> {
    match v {
        Value::Tuple(items) | Value::List(items) => items
            .iter()
            .map(|x| match x {
                Value::Int(i) if *i >= 0 => Ok(*i as u64),
                _ => Err(err(at, format!("{what} holds a non-integer"))),
            })
            .collect(),
        _ => Err(err(at, format!("{what} is not a tuple"))),
    }
}

fn reduce(callable: Value, args: Value, at: usize) -> Result<Value> {
    if let Value::Global { module, name } = &callable {
        match (module.as_str(), name.as_str()) {
            ("collections", "OrderedDict") => return Ok(Value::Dict(Vec::new())),
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                let Value::Tuple(a) = &args else {
                    return Err(err(at, "tensor rebuild without an argument tuple"));
                };
                if a.len() < 4 {
                    return Err(err(at, "tensor rebuild with too few arguments"));
                }
                let Value::Storage(storage) = &a[0] else {
                    return Err(err(at, "tensor rebuild without a storage"));
                };
                let Value::Int(offset) = a[1] else {
                    return Err(err(at, "tensor storage offset is not an integer"));
                };
                return Ok(Value::Tensor(TensorRef {
                    storage: storage.clone(),
                    offset: offset.max(0) as u64,
                    shape: ints(&a[2], at, "tensor size")?,
                    stride: ints(&a[3], at, "tensor stride")?,
                }));
            }
            ("torch._utils", "_rebuild_parameter") => {
                if let Value::Tuple(a) = &args
                    && let Some(t @ Value::Tensor(_)) = a.first()
                {
                    return Ok(t.clone());
                }
                return Err(err(at, "parameter rebuild without a tensor"));
            }
            _ => {}
        }
    }
    Ok(Value::Call {
        callable: Box::new(callable),
        args: Box::new(args),
        state: None,
    })
}
