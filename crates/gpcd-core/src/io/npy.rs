//! NumPy `.npy` arrays as clouds.
//!
//! Reading: format versions 1.0, 2.0 and 3.0; dtype `<f4`, `<f8`, `>f4`, `>f8` (also `=`/`|`
//! native little-endian spellings); C or Fortran order; shape `(N, C)` with C ≥ 3. Columns
//! 0–2 are x, y, z; further columns become f32/f64 attributes named `c3`, `c4`, … (the
//! column index). Shape `(N, 3)` with N = 0 is an empty cloud.
//!
//! Writing: version 1.0, `<f4`, C order, shape `(N, 3 + A)`: positions then every attribute
//! converted to f32 (attribute names are not stored).

use crate::error::{Error, Result};
use crate::geometry::PointCloud;
use crate::io::columns::{assemble, decode_strided, flat_attribute_name};
use crate::io::frame::Datatype;
use std::io::Write;
use std::path::Path;

const FORMAT: &str = "NPY";
const MAGIC: &[u8] = b"\x93NUMPY";

struct Header {
    dt: Datatype,
    big: bool,
    fortran: bool,
    shape: Vec<usize>,
    data_start: usize,
}

/// The value of `'key':` in the header dict text, up to the next top-level `,` or `}`.
fn dict_value<'a>(dict: &'a str, key: &str) -> Option<&'a str> {
    let k1 = format!("'{key}'");
    let k2 = format!("\"{key}\"");
    let at = dict.find(&k1).or_else(|| dict.find(&k2))? + k1.len();
    let rest = dict[at..].trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0i32;
    for (i, c) in rest.char_indices() {
        match c {
            '(' | '[' => depth += 1,
            ')' | ']' => depth -= 1,
            ',' | '}' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
        if depth < 0 {
            return None;
        }
    }
    None
}

fn parse_header(data: &[u8]) -> std::result::Result<Header, String> {
    if !data.starts_with(MAGIC) {
        return Err("byte 0: no \\x93NUMPY magic".into());
    }
    let major = *data.get(6).ok_or("byte 6: file ends inside the preamble")?;
    let (len, start) = match major {
        1 => {
            let b = data
                .get(8..10)
                .ok_or("byte 8: file ends inside the preamble")?;
            (u16::from_le_bytes([b[0], b[1]]) as usize, 10)
        }
        2 | 3 => {
            let b = data
                .get(8..12)
                .ok_or("byte 8: file ends inside the preamble")?;
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
        }
        v => return Err(format!("byte 6: unsupported format version {v}")),
    };
    let hdr = data
        .get(start..start + len)
        .ok_or_else(|| format!("byte {start}: header of {len} bytes runs past the end"))?;
    let dict = std::str::from_utf8(hdr).map_err(|_| format!("byte {start}: header is not text"))?;
    let descr = dict_value(dict, "descr").ok_or("header has no 'descr'")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let (dt, big) = match descr {
        "<f4" | "=f4" | "|f4" => (Datatype::F32, false),
        "<f8" | "=f8" | "|f8" => (Datatype::F64, false),
        ">f4" => (Datatype::F32, true),
        ">f8" => (Datatype::F64, true),
        other => {
            return Err(format!(
                "dtype {other:?} is not supported (need float32 or float64: '<f4', '<f8', '>f4', '>f8')"
            ));
        }
    };
    let fortran = match dict_value(dict, "fortran_order") {
        Some("False") => false,
        Some("True") => true,
        _ => return Err("header has no valid 'fortran_order'".into()),
    };
    let shape_txt = dict_value(dict, "shape").ok_or("header has no 'shape'")?;
    let inner = shape_txt
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| format!("shape {shape_txt} is not a tuple"))?;
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.trim_end_matches('L').parse::<usize>())
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|_| format!("shape {shape_txt} is not a tuple of sizes"))?;
    Ok(Header {
        dt,
        big,
        fortran,
        shape,
        data_start: start + len,
    })
}

/// The most columns (x, y, z and attributes) a cloud file may have.
const MAX_COLUMNS: usize = 4096;

/// Parses a `.npy` file's bytes; `path` is only used in error messages.
pub fn parse(data: &[u8], path: &Path) -> Result<PointCloud> {
    let bad = |reason: String| Error::malformed(path, FORMAT, reason);
    let h = parse_header(data).map_err(bad)?;
    let (n, c) = match h.shape.as_slice() {
        [n, c] if *c >= 3 => (*n, *c),
        [0] => (0, 3),
        s => {
            return Err(bad(format!(
                "shape {s:?} is not (N, C) with C >= 3 columns (x, y, z, …)"
            )));
        }
    };
    // Each column becomes an attribute; `(0, C)` needs no bytes, so C is bounded on its own.
    if c > MAX_COLUMNS {
        return Err(bad(format!(
            "shape ({n}, {c}): more than {MAX_COLUMNS} columns is not a point cloud"
        )));
    }
    let size = h.dt.size();
    let need = n.checked_mul(c).and_then(|v| v.checked_mul(size));
    let avail = data.len() - h.data_start;
    match need {
        Some(b) if b <= avail => {}
        _ => {
            return Err(bad(format!(
                "byte {}: shape ({n}, {c}) of {size}-byte values needs {} bytes, only {avail} present",
                h.data_start,
                need.map_or("too many".into(), |b| b.to_string())
            )));
        }
    }
    let body = &data[h.data_start..];
    let columns = (0..c)
        .map(|j| {
            // C order: element (i, j) at (i·C + j)·size; Fortran order: (j·N + i)·size.
            let (base, stride) = if h.fortran {
                (j * n * size, size)
            } else {
                (j * size, c * size)
            };
            let name = match j {
                0 => "x".to_string(),
                1 => "y".to_string(),
                2 => "z".to_string(),
                j => flat_attribute_name(j),
            };
            decode_strided(body, n, h.dt, base, stride, h.big)
                .map(|col| (name, col))
                .map_err(|e| bad(format!("shape ({n}, {c}): {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    assemble(columns).map_err(bad)
}

/// Writes `cloud` as a version 1.0 `<f4` array of shape (N, 3 + attributes), C order.
pub fn write(w: &mut dyn Write, cloud: &PointCloud) -> std::io::Result<()> {
    let c = 3 + cloud.attributes.len();
    let dict = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {c}), }}",
        cloud.len()
    );
    // Pad with spaces so the data starts on a 64-byte boundary; the header ends with '\n'.
    let unpadded = MAGIC.len() + 2 + 2 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let hlen = dict.len() + pad + 1;
    let hlen16 = u16::try_from(hlen)
        .map_err(|_| std::io::Error::other("npy header too long for version 1.0"))?;
    w.write_all(MAGIC)?;
    w.write_all(&[1, 0])?;
    w.write_all(&hlen16.to_le_bytes())?;
    w.write_all(dict.as_bytes())?;
    w.write_all(&vec![b' '; pad])?;
    w.write_all(b"\n")?;
    let mut row = Vec::with_capacity(4 * c);
    for (i, p) in cloud.xyz.iter().enumerate() {
        row.clear();
        for &v in p {
            row.extend_from_slice(&v.to_le_bytes());
        }
        for a in &cloud.attributes {
            row.extend_from_slice(&(a.data.get_f64(i) as f32).to_le_bytes());
        }
        w.write_all(&row)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::AttributeData;

    fn p() -> &'static Path {
        Path::new("t.npy")
    }

    /// A hand-built file: any version, dtype, order and shape.
    fn npy(version: u8, descr: &str, fortran: bool, shape: &str, body: &[u8]) -> Vec<u8> {
        let dict = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}\n",
            if fortran { "True" } else { "False" }
        );
        let mut f = MAGIC.to_vec();
        f.extend_from_slice(&[version, 0]);
        if version == 1 {
            f.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        } else {
            f.extend_from_slice(&(dict.len() as u32).to_le_bytes());
        }
        f.extend_from_slice(dict.as_bytes());
        f.extend_from_slice(body);
        f
    }

    #[test]
    fn write_read_round_trip_and_alignment() {
        let c = PointCloud::new(vec![[0.1, -2.0, 3.5e-8], [f32::NAN, 1.0, 2.0]])
            .with_attribute("i", AttributeData::U16(vec![3, 65535]))
            .unwrap();
        let mut out = Vec::new();
        write(&mut out, &c).unwrap();
        let hlen = u16::from_le_bytes([out[8], out[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        assert_eq!(out.len(), 10 + hlen + 2 * 4 * 4);
        let back = parse(&out, p()).unwrap();
        assert_eq!(back.xyz[0], c.xyz[0]);
        assert!(back.xyz[1][0].is_nan());
        assert_eq!(
            back.attribute("c3"),
            Some(&AttributeData::F32(vec![3.0, 65535.0]))
        );
    }

    #[test]
    fn versions_dtypes_and_orders() {
        let rows = [[1.0f64, 2.0, 3.0, 10.0], [4.0, 5.0, 6.0, 20.0]];
        for version in [1u8, 2, 3] {
            for (descr, big, f64_) in [
                ("<f4", false, false),
                (">f4", true, false),
                ("<f8", false, true),
                (">f8", true, true),
            ] {
                for fortran in [false, true] {
                    let mut body = Vec::new();
                    let mut push = |v: f64| {
                        let b = if f64_ {
                            if big {
                                v.to_be_bytes().to_vec()
                            } else {
                                v.to_le_bytes().to_vec()
                            }
                        } else if big {
                            (v as f32).to_be_bytes().to_vec()
                        } else {
                            (v as f32).to_le_bytes().to_vec()
                        };
                        body.extend(b);
                    };
                    if fortran {
                        for j in 0..4 {
                            for r in &rows {
                                push(r[j]);
                            }
                        }
                    } else {
                        for r in &rows {
                            for &v in r {
                                push(v);
                            }
                        }
                    }
                    let f = npy(version, descr, fortran, "(2, 4)", &body);
                    let c = parse(&f, p()).unwrap();
                    assert_eq!(
                        c.xyz,
                        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
                        "{version} {descr} {fortran}"
                    );
                    assert_eq!(c.attribute("c3").unwrap().get_f64(1), 20.0);
                }
            }
        }
        assert!(
            parse(&npy(1, "<f4", false, "(0, 3)", &[]), p())
                .unwrap()
                .is_empty()
        );
    }

    #[test]
    fn malformed_and_huge() {
        let body = vec![0u8; 24];
        for (f, want) in [
            (b"NUMPY".to_vec(), "magic"),
            (npy(4, "<f4", false, "(2, 3)", &body), "version 4"),
            (npy(1, "<i4", false, "(2, 3)", &body), "not supported"),
            (npy(1, "<f4", false, "(2, 2)", &body), "C >= 3"),
            (npy(1, "<f4", false, "(2, 3, 1)", &body), "C >= 3"),
            (npy(1, "<f4", false, "(3, 3)", &body), "only 24 present"),
            (
                npy(1, "<f4", false, "(18446744073709551615, 3)", &body),
                "too many",
            ),
            (
                npy(1, "<f4", false, "(100000000000, 3)", &body),
                "only 24 present",
            ),
            (npy(1, "<f4", false, "[2, 3]", &body), "not a tuple"),
            // No rows, so no bytes needed, but each column would be an attribute.
            (npy(1, "<f4", false, "(0, 600000000)", &[]), "columns"),
            (
                npy(1, "<f4", false, "(0, 4611686018427387904)", &[]),
                "columns",
            ),
        ] {
            let e = parse(&f, p()).unwrap_err().to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        }
        let mut f = npy(1, "<f4", false, "(2, 3)", &body);
        f[8] = 0xff;
        f[9] = 0xff;
        let e = parse(&f, p()).unwrap_err().to_string();
        assert!(e.contains("runs past the end"), "{e}");
    }
}
