//! PCD v0.7 (Point Cloud Library) clouds.
//!
//! Reading: `DATA ascii`, `binary` and `binary_compressed` (LZF, column-major after
//! decompression). Header lines `VERSION`, `FIELDS`, `SIZE`, `TYPE`, `COUNT` (default 1),
//! `WIDTH`, `HEIGHT`, `VIEWPOINT`, `POINTS` (default WIDTH × HEIGHT); `#` comments. Fields
//! `x`, `y`, `z` become positions (any numeric type, converted to f32); every other field
//! becomes a typed attribute — `COUNT n > 1` gives `name_0 … name_{n-1}`; padding fields
//! named `_` are dropped. Packed `rgb`/`rgba` floats are kept bit-exact as an f32 attribute.
//! Organised clouds (HEIGHT > 1) are read row-major; their NaN points are kept as they are
//! (the organisation itself is not stored, so a written cloud is unorganised).
//! 64-bit integer fields (`SIZE 8` with `TYPE I`/`U`) are not supported.
//!
//! Writing: `DATA binary` by default (exact and compact); ascii via [`write_cloud_to`].

use crate::error::{Error, Result};
use crate::geometry::{AttributeData, PointCloud};
use crate::io::alloc::vec_for;
use crate::io::columns::{
    assemble, datatype, decode_strided, new_column, push_text, write_bin, write_f32, write_f32_bin,
    write_text,
};
use crate::io::frame::Datatype;
use crate::io::lzf;
use crate::io::text::{Lines, max_records, show};
use std::io::Write;
use std::path::Path;

const FORMAT: &str = "PCD";

/// Body encoding of a PCD file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PcdEncoding {
    /// `DATA ascii`: one point per line.
    Ascii,
    /// `DATA binary`: packed little-endian point records (the default for writing).
    Binary,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Data {
    Ascii,
    Binary,
    Compressed,
}

struct Field {
    name: String,
    dt: Datatype,
    count: usize,
}

fn datatype_from(size: usize, ty: &str) -> std::result::Result<Datatype, String> {
    Ok(match (ty, size) {
        ("I", 1) => Datatype::I8,
        ("U", 1) => Datatype::U8,
        ("I", 2) => Datatype::I16,
        ("U", 2) => Datatype::U16,
        ("I", 4) => Datatype::I32,
        ("U", 4) => Datatype::U32,
        ("F", 4) => Datatype::F32,
        ("F", 8) => Datatype::F64,
        ("I" | "U", 8) => return Err("64-bit integer fields are not supported".into()),
        _ => return Err(format!("unsupported TYPE {ty} with SIZE {size}")),
    })
}

fn type_letter(dt: Datatype) -> &'static str {
    match dt {
        Datatype::I8 | Datatype::I16 | Datatype::I32 => "I",
        Datatype::U8 | Datatype::U16 | Datatype::U32 => "U",
        Datatype::F32 | Datatype::F64 => "F",
    }
}

/// Parses a PCD file's bytes; `path` is only used in error messages.
pub fn parse(data: &[u8], path: &Path) -> Result<PointCloud> {
    let _span = tracing::debug_span!("pcd", path = %path.display()).entered();
    let bad = |reason: String| Error::malformed(path, FORMAT, reason);
    let mut lines = Lines::new(data);
    let mut names: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<String>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let (mut width, mut height, mut points): (Option<usize>, Option<usize>, Option<usize>) =
        (None, None, None);
    let mut body = None;
    while let Some(line) = lines.next_content(b'#') {
        let (no, s) = line.map_err(|l| bad(format!("line {l}: header is not text")))?;
        let mut toks = s.split_ascii_whitespace();
        let key = toks.next().unwrap_or("").to_ascii_uppercase();
        let rest: Vec<&str> = toks.collect();
        let nums = |what: &str| -> Result<Vec<usize>> {
            rest.iter()
                .map(|t| {
                    t.parse::<usize>().map_err(|_| {
                        bad(format!(
                            "line {no}: {what} value {} is not a count",
                            show(t)
                        ))
                    })
                })
                .collect()
        };
        let one = |what: &str| -> Result<usize> {
            match nums(what)?.as_slice() {
                [v] => Ok(*v),
                _ => Err(bad(format!("line {no}: {what} needs one value"))),
            }
        };
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" | "COLUMNS" => names = Some(rest.iter().map(|s| s.to_string()).collect()),
            "SIZE" => sizes = Some(nums("SIZE")?),
            "TYPE" => types = Some(rest.iter().map(|s| s.to_ascii_uppercase()).collect()),
            "COUNT" => counts = Some(nums("COUNT")?),
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => points = Some(one("POINTS")?),
            "DATA" => {
                body = Some(
                    match rest.first().map(|s| s.to_ascii_lowercase()).as_deref() {
                        Some("ascii") => Data::Ascii,
                        Some("binary") => Data::Binary,
                        Some("binary_compressed") => Data::Compressed,
                        other => {
                            return Err(bad(format!(
                                "line {no}: unknown DATA {}",
                                show(other.unwrap_or(""))
                            )));
                        }
                    },
                );
                break;
            }
            other => {
                return Err(bad(format!(
                    "line {no}: unknown header line {}",
                    show(other)
                )));
            }
        }
    }
    let body_kind = body.ok_or_else(|| bad("header has no DATA line".into()))?;
    let header_lines = lines.line_no();
    let names = names.ok_or_else(|| bad("header has no FIELDS line".into()))?;
    let sizes = sizes.ok_or_else(|| bad("header has no SIZE line".into()))?;
    let types = types.ok_or_else(|| bad("header has no TYPE line".into()))?;
    let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
    if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(bad(format!(
            "FIELDS has {} entries but SIZE {}, TYPE {}, COUNT {}",
            names.len(),
            sizes.len(),
            types.len(),
            counts.len()
        )));
    }
    let mut fields = Vec::with_capacity(names.len());
    for (((name, &size), ty), &count) in names.iter().zip(&sizes).zip(&types).zip(&counts) {
        let dt = datatype_from(size, ty).map_err(|e| bad(format!("field {name:?}: {e}")))?;
        if count == 0 || (count > 1 && matches!(name.as_str(), "x" | "y" | "z")) {
            return Err(bad(format!("field {name:?}: COUNT {count} is not allowed")));
        }
        fields.push(Field {
            name: name.clone(),
            dt,
            count,
        });
    }
    // Each output column costs memory even with no points: at most one per byte of input.
    let columns: u128 = fields.iter().map(|f| f.count as u128).sum();
    if columns > data.len() as u128 {
        return Err(bad(format!(
            "COUNT values declare {columns} columns, more than the file's {} bytes",
            data.len()
        )));
    }
    let wh = match (width, height) {
        (Some(w), Some(h)) => Some(
            w.checked_mul(h)
                .ok_or_else(|| bad(format!("WIDTH {w} × HEIGHT {h} overflows")))?,
        ),
        (Some(w), None) => Some(w),
        _ => None,
    };
    let n = match (points, wh) {
        (Some(p), Some(wh)) if p != wh => {
            return Err(bad(format!(
                "POINTS {p} differs from WIDTH × HEIGHT = {wh}"
            )));
        }
        (Some(p), _) => p,
        (None, Some(wh)) => wh,
        (None, None) => return Err(bad("header has neither POINTS nor WIDTH".into())),
    };

    // Bytes per point record (binary) and the offset of each field inside it.
    let mut offsets = Vec::with_capacity(fields.len());
    let mut point_size = 0usize;
    for f in &fields {
        offsets.push(point_size);
        point_size =
            f.dt.size()
                .checked_mul(f.count)
                .and_then(|b| b.checked_add(point_size))
                .ok_or_else(|| bad("point record size overflows".into()))?;
    }
    let start = lines.byte_pos();
    let rest = &data[start..];
    let need = n.checked_mul(point_size);

    // One (name, column) per output column; the field layout decides where values live.
    let mut columns: Vec<(String, AttributeData)> = Vec::new();
    let col_name = |f: &Field, c: usize| {
        if f.count == 1 {
            f.name.clone()
        } else {
            format!("{}_{c}", f.name)
        }
    };
    match body_kind {
        Data::Binary | Data::Compressed => {
            let (buf, aos): (std::borrow::Cow<[u8]>, bool) = if body_kind == Data::Binary {
                match need {
                    Some(b) if b <= rest.len() => (rest[..b].into(), true),
                    _ => {
                        return Err(bad(format!(
                            "byte {start}: {n} points of {point_size} bytes need {} bytes, only {} present",
                            need.map_or("too many".into(), |b| b.to_string()),
                            rest.len()
                        )));
                    }
                }
            } else {
                let hdr = rest.get(..8).ok_or_else(|| {
                    bad(format!("byte {start}: compressed data has no size header"))
                })?;
                let csize = u32::from_le_bytes([hdr[0], hdr[1], hdr[2], hdr[3]]) as usize;
                let usize_ = u32::from_le_bytes([hdr[4], hdr[5], hdr[6], hdr[7]]) as usize;
                if Some(usize_) != need {
                    return Err(bad(format!(
                        "byte {start}: uncompressed size {usize_} differs from {n} points × {point_size} bytes"
                    )));
                }
                let comp = rest.get(8..8 + csize).ok_or_else(|| {
                    bad(format!(
                        "byte {start}: compressed size {csize} but only {} bytes follow",
                        rest.len().saturating_sub(8)
                    ))
                })?;
                let out = lzf::decompress(comp, usize_)
                    .map_err(|e| bad(format!("LZF data at byte {}: {e}", start + 8)))?;
                (out.into(), false)
            };
            // Row-major records (binary) or one block per field (compressed).
            let mut block = 0usize;
            for (f, &off) in fields.iter().zip(&offsets) {
                let fsize = f.dt.size() * f.count;
                for c in 0..f.count {
                    let (base, stride) = if aos {
                        (off + c * f.dt.size(), point_size)
                    } else {
                        (block + c * f.dt.size(), fsize)
                    };
                    if f.name != "_" {
                        let col = decode_strided(&buf, n, f.dt, base, stride, false)
                            .map_err(|e| bad(format!("POINTS {n}: {e}")))?;
                        columns.push((col_name(f, c), col));
                    }
                }
                block += fsize * n;
            }
        }
        Data::Ascii => {
            let total: usize = fields.iter().map(|f| f.count).sum();
            if n > max_records(rest.len(), 2 * total) {
                return Err(bad(format!(
                    "line {}: POINTS {n} cannot fit in the {} bytes that follow",
                    header_lines + 1,
                    rest.len()
                )));
            }
            let mut cols: Vec<(String, AttributeData, bool)> =
                vec_for(total, "COUNT").map_err(bad)?;
            for f in &fields {
                for c in 0..f.count {
                    let col = new_column(f.dt, n).map_err(|e| bad(format!("POINTS {n}: {e}")))?;
                    cols.push((col_name(f, c), col, f.name != "_"));
                }
            }
            let mut body = Lines::new(rest);
            let mut read = 0usize;
            while let Some(line) = body.next_content(b'#') {
                let (l, s) = line
                    .map_err(|l| bad(format!("line {}: not valid UTF-8 text", l + header_lines)))?;
                let no = l + header_lines;
                if read == n {
                    return Err(bad(format!("line {no}: more points than POINTS {n}")));
                }
                let mut toks = s.split_ascii_whitespace();
                for (name, col, _) in cols.iter_mut() {
                    let t = toks.next().ok_or_else(|| {
                        bad(format!("line {no}: too few values (expected {total})"))
                    })?;
                    if !push_text(col, t) {
                        return Err(bad(format!(
                            "line {no}: field {name:?}: {} is not a {:?} value",
                            show(t),
                            datatype(col)
                        )));
                    }
                }
                if toks.next().is_some() {
                    return Err(bad(format!(
                        "line {no}: too many values (expected {total})"
                    )));
                }
                read += 1;
            }
            if read != n {
                return Err(bad(format!("file ends after {read} of POINTS {n} points")));
            }
            columns = cols
                .into_iter()
                .filter(|c| c.2)
                .map(|(name, col, _)| (name, col))
                .collect();
        }
    }
    let mut cloud = assemble(columns).map_err(bad)?;
    if let (Some(w), Some(h)) = (width, height)
        && h > 1
        && w.checked_mul(h) == Some(cloud.len())
        && let (Ok(w), Ok(h)) = (u32::try_from(w), u32::try_from(h))
    {
        cloud.organised = Some((h, w));
    }
    Ok(cloud)
}

/// A field name safe for a PCD header (no whitespace).
fn header_name(name: &str) -> String {
    let n: String = name
        .chars()
        .map(|c| if c.is_whitespace() { '_' } else { c })
        .collect();
    if n.is_empty() { "_".into() } else { n }
}

/// Writes `cloud` as an unorganised PCD v0.7 file (x y z as F 4, then each attribute with
/// its own type).
pub fn write_cloud_to(
    w: &mut dyn Write,
    cloud: &PointCloud,
    enc: PcdEncoding,
) -> std::io::Result<()> {
    let mut names = vec!["x".to_string(), "y".into(), "z".into()];
    let mut dts = vec![Datatype::F32; 3];
    for a in &cloud.attributes {
        names.push(header_name(&a.name));
        dts.push(datatype(&a.data));
    }
    let join = |v: Vec<String>| v.join(" ");
    let n = cloud.len();
    let (height, width) = match cloud.organised {
        Some((h, w)) if h as usize * w as usize == n => (h as usize, w as usize),
        _ => (1, n),
    };
    let header = format!(
        "# .PCD v0.7 - Point Cloud Data file format (written by gpcd)\nVERSION 0.7\nFIELDS {}\n\
SIZE {}\nTYPE {}\nCOUNT {}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {}\n",
        names.join(" "),
        join(dts.iter().map(|d| d.size().to_string()).collect()),
        join(dts.iter().map(|d| type_letter(*d).to_string()).collect()),
        join(vec!["1".to_string(); dts.len()]),
        if enc == PcdEncoding::Ascii {
            "ascii"
        } else {
            "binary"
        }
    );
    w.write_all(header.as_bytes())?;
    let mut line = String::new();
    for (i, p) in cloud.xyz.iter().enumerate() {
        match enc {
            PcdEncoding::Ascii => {
                line.clear();
                for (k, &c) in p.iter().enumerate() {
                    if k > 0 {
                        line.push(' ');
                    }
                    write_f32(c, &mut line);
                }
                for a in &cloud.attributes {
                    line.push(' ');
                    write_text(&a.data, i, &mut line);
                }
                line.push('\n');
                w.write_all(line.as_bytes())?;
            }
            PcdEncoding::Binary => {
                for &c in p {
                    write_f32_bin(c, false, w)?;
                }
                for a in &cloud.attributes {
                    write_bin(&a.data, i, false, w)?;
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t.pcd")
    }

    fn sample_cloud() -> PointCloud {
        // A packed rgb float whose bits are a signalling NaN must survive untouched.
        let rgb = f32::from_bits(0xFF3F_0000);
        PointCloud::new(vec![
            [0.1, -2.0, 3.5e-8],
            [f32::NAN, f32::NAN, f32::NAN],
            [7.0, 8.0, 9.0],
        ])
        .with_attribute("rgb", AttributeData::F32(vec![rgb, 1.0, 2.0]))
        .unwrap()
        .with_attribute("intensity", AttributeData::U8(vec![1, 255, 3]))
        .unwrap()
        .with_attribute("t", AttributeData::F64(vec![0.25, -1.0, 1e300]))
        .unwrap()
    }

    fn bits(c: &PointCloud) -> Vec<u32> {
        let mut v: Vec<u32> = c.xyz.iter().flatten().map(|x| x.to_bits()).collect();
        if let Some(AttributeData::F32(r)) = c.attribute("rgb") {
            v.extend(r.iter().map(|x| x.to_bits()));
        }
        v
    }

    #[test]
    fn binary_round_trip_is_bit_exact() {
        let c = sample_cloud();
        let mut out = Vec::new();
        write_cloud_to(&mut out, &c, PcdEncoding::Binary).unwrap();
        let back = parse(&out, p()).unwrap();
        assert_eq!(bits(&back), bits(&c));
        assert_eq!(back.attributes.len(), 3);
        assert_eq!(back.attribute("t"), c.attribute("t"));
        assert_eq!(back.attribute("intensity"), c.attribute("intensity"));
    }

    #[test]
    fn ascii_round_trip() {
        let c = PointCloud::new(vec![[0.1, -2.0, 3.5e-8], [f32::NAN, 1.0, 2.0]])
            .with_attribute("ring", AttributeData::U16(vec![3, 65535]))
            .unwrap();
        let mut out = Vec::new();
        write_cloud_to(&mut out, &c, PcdEncoding::Ascii).unwrap();
        let back = parse(&out, p()).unwrap();
        assert_eq!(bits(&back), bits(&c));
        assert_eq!(back.attribute("ring"), c.attribute("ring"));
    }

    /// An organised 2×2 cloud with a COUNT 3 normal field and padding, compressed with our
    /// test LZF encoder in PCL's column-major layout.
    #[test]
    fn binary_compressed_organised_with_counts_and_padding() {
        let xyz = [
            [1.0f32, 2.0, 3.0],
            [f32::NAN; 3],
            [4.0, 5.0, 6.0],
            [1.0, 2.0, 3.0],
        ];
        let normals = [
            [0.0f32, 0.0, 1.0],
            [0.0; 3],
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
        ];
        let mut soa = Vec::new();
        for a in 0..3 {
            for p in &xyz {
                soa.extend_from_slice(&p[a].to_le_bytes());
            }
        }
        for n in &normals {
            for v in n {
                soa.extend_from_slice(&v.to_le_bytes());
            }
        }
        soa.extend(std::iter::repeat_n(0xAAu8, 4 * 2)); // `_` padding, 2 bytes per point
        let comp = lzf::compress(&soa);
        let mut f = b"# organised\nVERSION .7\nFIELDS x y z normal _\nSIZE 4 4 4 4 2\n\
TYPE F F F F U\nCOUNT 1 1 1 3 1\nWIDTH 2\nHEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA binary_compressed\n"
            .to_vec();
        f.extend_from_slice(&(comp.len() as u32).to_le_bytes());
        f.extend_from_slice(&(soa.len() as u32).to_le_bytes());
        f.extend_from_slice(&comp);
        let c = parse(&f, p()).unwrap();
        assert_eq!(c.len(), 4);
        assert_eq!(c.xyz[0], [1.0, 2.0, 3.0]);
        assert!(c.xyz[1].iter().all(|v| v.is_nan()));
        assert_eq!(c.xyz[2], [4.0, 5.0, 6.0]);
        let names: Vec<&str> = c.attributes.iter().map(|a| a.name.as_str()).collect();
        assert_eq!(names, ["normal_0", "normal_1", "normal_2"]);
        assert_eq!(
            c.attribute("normal_0"),
            Some(&AttributeData::F32(vec![0.0, 0.0, 1.0, 0.0]))
        );
        assert_eq!(
            c.attribute("normal_2"),
            Some(&AttributeData::F32(vec![1.0, 0.0, 0.0, 1.0]))
        );
        // Corrupt the stream: a clear error, no panic.
        let mut broken = f.clone();
        let k = broken.len() - comp.len();
        broken[k] = 0xE0;
        broken.truncate(k + 1);
        let e = parse(&broken, p()).unwrap_err().to_string();
        assert!(e.contains("compressed size") || e.contains("LZF"), "{e}");
        // Uncompressed size that does not match the fields.
        let mut wrong = f.clone();
        let at = wrong.len() - comp.len() - 4;
        wrong[at..at + 4].copy_from_slice(&999u32.to_le_bytes());
        let e = parse(&wrong, p()).unwrap_err().to_string();
        assert!(e.contains("uncompressed size 999"), "{e}");
    }

    #[test]
    fn malformed_headers_and_bodies() {
        let head =
            "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n";
        for (src, want) in [
            (format!("{head}DATA ascii\n1 2 3\n"), "after 1 of POINTS 2"),
            (
                format!("{head}DATA ascii\n1 2 3\n4 5\n"),
                "line 10: too few values",
            ),
            (
                format!("{head}DATA ascii\n1 2 3\n4 5 6 7\n"),
                "line 10: too many",
            ),
            (
                format!("{head}DATA ascii\n1 2 3\n4 5 six\n"),
                "line 10: field \"z\"",
            ),
            (
                format!("{head}DATA ascii\n1 2 3\n4 5 6\n7 8 9\n"),
                "more points",
            ),
            (format!("{head}DATA binary\n"), "need 24 bytes"),
            (format!("{head}DATA zip\n"), "unknown DATA"),
            (
                format!("{head}DATA binary_compressed\n\x01"),
                "no size header",
            ),
            (
                head.replace("POINTS 2", "POINTS 3") + "DATA ascii\n",
                "differs from WIDTH",
            ),
            (
                head.replace("SIZE 4 4 4", "SIZE 4 4") + "DATA ascii\n",
                "SIZE 2",
            ),
            (
                head.replace("TYPE F F F", "TYPE F F X") + "DATA ascii\n",
                "TYPE X with SIZE 4",
            ),
            (
                head.replace("SIZE 4 4 4", "SIZE 4 4 8")
                    .replace("F F F", "F F U")
                    + "DATA ascii\n",
                "64-bit",
            ),
            (
                head.replace("FIELDS x y z", "FIELDS x y w") + "DATA ascii\n1 2 3\n4 5 6\n",
                "no z field",
            ),
            (head.to_string(), "no DATA"),
        ] {
            let e = parse(src.as_bytes(), p()).unwrap_err().to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        }
    }

    #[test]
    fn huge_declared_counts_fail_before_allocating() {
        let head = |n: &str, data: &str| {
            format!(
                "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA {data}\n"
            )
        };
        for (src, want) in [
            (head("18446744073709551615", "binary"), "too many"),
            (head("1000000000000", "binary") + "abc", "only 3 present"),
            (head("1000000000000", "ascii") + "1 2 3\n", "cannot fit"),
        ] {
            let e = parse(src.as_bytes(), p()).unwrap_err().to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        }
        // No points, but a COUNT that would make 4·10⁹ empty columns (an abort, before).
        let src = "VERSION 0.7\nFIELDS x y z n\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 4000000000\nWIDTH 0\nHEIGHT 1\nPOINTS 0\n";
        for data in ["ascii", "binary"] {
            let e = parse(format!("{src}DATA {data}\n").as_bytes(), p())
                .unwrap_err()
                .to_string();
            assert!(e.contains("declare 4000000003 columns"), "{e}");
        }
        // Compressed: a declared output far beyond what LZF can produce from the input.
        let mut f = head("100000000", "binary_compressed").into_bytes();
        f.extend_from_slice(&2u32.to_le_bytes());
        f.extend_from_slice(&1_200_000_000u32.to_le_bytes());
        f.extend_from_slice(&[0, 0]);
        let e = parse(&f, p()).unwrap_err().to_string();
        assert!(e.contains("cannot come"), "{e}");
    }
}
