//! PLY (Stanford polygon files) for point clouds and meshes.
//!
//! Reading: `ascii`, `binary_little_endian` and `binary_big_endian` bodies; every element is
//! parsed (unknown ones are skipped). The `vertex` element needs `x`, `y`, `z` (float or
//! double; integers are converted); every other scalar vertex property becomes a typed
//! attribute under its own name. List properties of the vertex element are skipped. The
//! `face` element's `vertex_indices` (or `vertex_index`) list may use any integer type for
//! the count and the indices; polygons are fan-triangulated, faces with fewer than three
//! corners are dropped.
//!
//! Writing: `binary_little_endian` by default ([`write_cloud`]/[`write_mesh`] in
//! [`crate::io`]): exact, compact and read by every PLY tool. Ascii and big-endian are
//! available through [`write_cloud_to`]/[`write_mesh_to`]. Positions are written as `float`,
//! attributes with their own type, faces as `list uchar int vertex_indices`.
//!
//! Declared element counts are checked against the bytes that follow the header before
//! anything is allocated.
//!
//! [`write_cloud`]: crate::io::write_cloud
//! [`write_mesh`]: crate::io::write_mesh

use crate::error::{Error, Result};
use crate::geometry::{AttributeData, PointCloud, TriMesh};
use crate::io::alloc::vec_for;
use crate::io::columns::{
    assemble, datatype, int_from_bytes, int_from_text, new_column, push_bytes, push_text,
    write_bin, write_f32, write_f32_bin, write_text,
};
use crate::io::frame::Datatype;
use crate::io::text::{Lines, show};
use std::io::Write;
use std::path::Path;

const FORMAT: &str = "PLY";

/// Body encoding of a PLY file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyEncoding {
    /// Text, one element record per line.
    Ascii,
    /// Binary, little-endian scalars (the default for writing).
    BinaryLittleEndian,
    /// Binary, big-endian scalars.
    BinaryBigEndian,
}

#[derive(Clone, Debug)]
enum PropKind {
    Scalar(Datatype),
    List { count: Datatype, item: Datatype },
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    kind: PropKind,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

impl Element {
    /// The fewest body bytes one record can take: binary scalars and list counts at their
    /// size; ascii at least one digit and a separator per scalar or list count.
    fn min_record_bytes(&self, enc: PlyEncoding) -> usize {
        self.props
            .iter()
            .map(|p| match (&p.kind, enc) {
                (_, PlyEncoding::Ascii) => 2,
                (PropKind::Scalar(dt), _) => dt.size(),
                (PropKind::List { count, .. }, _) => count.size(),
            })
            .sum()
    }
}

struct Header {
    encoding: PlyEncoding,
    elements: Vec<Element>,
    body_start: usize,
    header_lines: usize,
}

fn type_from_name(name: &str) -> Option<Datatype> {
    Some(match name {
        "char" | "int8" => Datatype::I8,
        "uchar" | "uint8" => Datatype::U8,
        "short" | "int16" => Datatype::I16,
        "ushort" | "uint16" => Datatype::U16,
        "int" | "int32" => Datatype::I32,
        "uint" | "uint32" => Datatype::U32,
        "float" | "float32" => Datatype::F32,
        "double" | "float64" => Datatype::F64,
        _ => return None,
    })
}

fn type_name(dt: Datatype) -> &'static str {
    match dt {
        Datatype::I8 => "char",
        Datatype::U8 => "uchar",
        Datatype::I16 => "short",
        Datatype::U16 => "ushort",
        Datatype::I32 => "int",
        Datatype::U32 => "uint",
        Datatype::F32 => "float",
        Datatype::F64 => "double",
    }
}

fn parse_header(data: &[u8], path: &Path) -> Result<Header> {
    let bad = |reason: String| Error::malformed(path, FORMAT, reason);
    let mut lines = Lines::new(data);
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut first = true;
    loop {
        let (no, line) = match lines.next_line() {
            None => return Err(bad("header has no end_header line".into())),
            Some(Err(l)) => return Err(bad(format!("line {l}: header is not text"))),
            Some(Ok(x)) => x,
        };
        let mut toks = line.split_ascii_whitespace();
        let Some(key) = toks.next() else {
            continue;
        };
        if first {
            if key != "ply" {
                return Err(bad(
                    "line 1: not a PLY file (first line is not \"ply\")".into()
                ));
            }
            first = false;
            continue;
        }
        match key {
            "format" => {
                encoding = Some(match toks.next() {
                    Some("ascii") => PlyEncoding::Ascii,
                    Some("binary_little_endian") => PlyEncoding::BinaryLittleEndian,
                    Some("binary_big_endian") => PlyEncoding::BinaryBigEndian,
                    other => {
                        return Err(bad(format!(
                            "line {no}: unknown format {}",
                            show(other.unwrap_or(""))
                        )));
                    }
                });
            }
            "comment" | "obj_info" => {}
            "element" => {
                let (Some(name), Some(count)) = (toks.next(), toks.next()) else {
                    return Err(bad(format!("line {no}: element needs a name and a count")));
                };
                let count: usize = count.parse().map_err(|_| {
                    bad(format!(
                        "line {no}: element count {} is not a count",
                        show(count)
                    ))
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            "property" => {
                let Some(el) = elements.last_mut() else {
                    return Err(bad(format!("line {no}: property before any element")));
                };
                let ty = |t: Option<&str>| -> Result<Datatype> {
                    let t = t.unwrap_or("");
                    type_from_name(t)
                        .ok_or_else(|| bad(format!("line {no}: unknown property type {}", show(t))))
                };
                let first = toks.next();
                let kind = if first == Some("list") {
                    let count = ty(toks.next())?;
                    let item = ty(toks.next())?;
                    if matches!(count, Datatype::F32 | Datatype::F64) {
                        return Err(bad(format!(
                            "line {no}: list count type must be an integer"
                        )));
                    }
                    PropKind::List { count, item }
                } else {
                    PropKind::Scalar(ty(first)?)
                };
                let Some(name) = toks.next() else {
                    return Err(bad(format!("line {no}: property has no name")));
                };
                el.props.push(Property {
                    name: name.to_string(),
                    kind,
                });
            }
            "end_header" => break,
            other => {
                return Err(bad(format!(
                    "line {no}: unknown header keyword {}",
                    show(other)
                )));
            }
        }
    }
    let encoding = encoding.ok_or_else(|| bad("header has no format line".into()))?;
    Ok(Header {
        encoding,
        elements,
        body_start: lines.byte_pos(),
        header_lines: lines.line_no(),
    })
}

/// Where values come from: ascii lines or a binary byte stream.
enum Body<'a> {
    Ascii {
        lines: Lines<'a>,
        toks: std::str::SplitAsciiWhitespace<'a>,
        line: usize,
        base_line: usize,
    },
    Binary {
        data: &'a [u8],
        pos: usize,
        base: usize,
        big: bool,
    },
}

impl<'a> Body<'a> {
    /// Where we are, for error messages.
    fn position(&self) -> String {
        match self {
            Body::Ascii {
                line, base_line, ..
            } => format!("line {}", line + base_line),
            Body::Binary { pos, base, .. } => format!("byte {}", pos + base),
        }
    }

    fn begin_record(&mut self) -> std::result::Result<(), String> {
        if let Body::Ascii {
            lines, toks, line, ..
        } = self
        {
            loop {
                match lines.next_line() {
                    None => return Err("file ends early".into()),
                    Some(Err(_)) => return Err("not valid UTF-8 text".into()),
                    Some(Ok((n, s))) => {
                        *line = n;
                        if !s.trim().is_empty() {
                            *toks = s.split_ascii_whitespace();
                            return Ok(());
                        }
                    }
                }
            }
        }
        Ok(())
    }

    fn end_record(&mut self) -> std::result::Result<(), String> {
        if let Body::Ascii { toks, .. } = self
            && let Some(t) = toks.next()
        {
            return Err(format!("unexpected extra value {}", show(t)));
        }
        Ok(())
    }

    /// Reads one scalar of type `dt`, appending it to `col` when given.
    fn scalar(
        &mut self,
        dt: Datatype,
        col: Option<&mut AttributeData>,
    ) -> std::result::Result<(), String> {
        match self {
            Body::Ascii { toks, .. } => {
                let t = toks.next().ok_or("too few values")?;
                match col {
                    Some(c) => {
                        if !push_text(c, t) {
                            return Err(format!("{} is not a {}", show(t), type_name(dt)));
                        }
                    }
                    None => {
                        if t.parse::<f64>().is_err() {
                            return Err(format!("{} is not a number", show(t)));
                        }
                    }
                }
            }
            Body::Binary { data, pos, big, .. } => {
                let end = *pos + dt.size();
                let b = data.get(*pos..end).ok_or("file ends early")?;
                if let Some(c) = col {
                    push_bytes(c, b, *big);
                }
                *pos = end;
            }
        }
        Ok(())
    }

    /// Reads one integer of type `dt` (list counts and indices).
    fn int(&mut self, dt: Datatype) -> std::result::Result<i64, String> {
        match self {
            Body::Ascii { toks, .. } => {
                let t = toks.next().ok_or("too few values")?;
                int_from_text(t).ok_or_else(|| format!("{} is not an integer", show(t)))
            }
            Body::Binary { data, pos, big, .. } => {
                let end = *pos + dt.size();
                let b = data.get(*pos..end).ok_or("file ends early")?;
                *pos = end;
                int_from_bytes(dt, b, *big).ok_or_else(|| "non-integral list value".to_string())
            }
        }
    }

    /// Skips `n` values of type `dt`.
    fn skip(&mut self, dt: Datatype, n: usize) -> std::result::Result<(), String> {
        match self {
            Body::Binary { data, pos, .. } => {
                let end = n
                    .checked_mul(dt.size())
                    .and_then(|b| b.checked_add(*pos))
                    .filter(|&e| e <= data.len())
                    .ok_or("file ends early")?;
                *pos = end;
                Ok(())
            }
            Body::Ascii { .. } => (0..n).try_for_each(|_| self.scalar(dt, None)),
        }
    }
}

/// What a caller wants from a PLY file.
struct Parsed {
    cloud: PointCloud,
    faces: Option<Vec<[u32; 3]>>,
}

fn parse(data: &[u8], path: &Path, want_faces: bool) -> Result<Parsed> {
    let _span = tracing::debug_span!("ply", path = %path.display()).entered();
    let bad = |reason: String| Error::malformed(path, FORMAT, reason);
    let h = parse_header(data, path)?;
    let body = &data[h.body_start..];

    // Declared sizes against the bytes present, before allocating anything.
    let mut need: u128 = 0;
    for el in &h.elements {
        need += el.count as u128 * el.min_record_bytes(h.encoding) as u128;
    }
    // An ascii body may omit the final newline.
    let slack = if h.encoding == PlyEncoding::Ascii {
        1
    } else {
        0
    };
    if need > body.len() as u128 + slack {
        let counts: Vec<String> = h
            .elements
            .iter()
            .map(|e| format!("{} {}", e.count, e.name))
            .collect();
        return Err(bad(format!(
            "header declares {} needing at least {need} bytes, but only {} bytes follow the header",
            counts.join(", "),
            body.len()
        )));
    }

    let mut src = match h.encoding {
        PlyEncoding::Ascii => Body::Ascii {
            lines: Lines::new(body),
            toks: "".split_ascii_whitespace(),
            line: 0,
            base_line: h.header_lines,
        },
        enc => Body::Binary {
            data: body,
            pos: 0,
            base: h.body_start,
            big: enc == PlyEncoding::BinaryBigEndian,
        },
    };

    let mut vertex_cols: Option<Vec<(String, AttributeData)>> = None;
    let mut faces: Option<Vec<[u32; 3]>> = None;
    for el in &h.elements {
        let done = vertex_cols.is_some() && (!want_faces || faces.is_some());
        if done {
            break;
        }
        let is_vertex = el.name == "vertex" && vertex_cols.is_none();
        let is_face = want_faces && el.name == "face" && faces.is_none();
        let face_list = if is_face {
            let i = el
                .props
                .iter()
                .position(|p| {
                    matches!(p.kind, PropKind::List { .. })
                        && (p.name == "vertex_indices" || p.name == "vertex_index")
                })
                .ok_or_else(|| bad("face element has no vertex_indices list".into()))?;
            Some(i)
        } else {
            None
        };
        let room = |e: String| bad(format!("element {} {}: {e}", el.name, el.count));
        let mut cols: Vec<Option<AttributeData>> = el
            .props
            .iter()
            .map(|p| match p.kind {
                PropKind::Scalar(dt) if is_vertex => new_column(dt, el.count).map(Some),
                _ => Ok(None),
            })
            .collect::<std::result::Result<_, _>>()
            .map_err(room)?;
        let mut tris: Vec<[u32; 3]> =
            vec_for(if is_face { el.count } else { 0 }, "faces").map_err(room)?;
        let mut poly: Vec<i64> = Vec::new();
        // An element without properties has empty records: nothing to read, however many
        // the header declares (looping over them would take forever for a count near 2^64).
        let records = if el.props.is_empty() { 0 } else { el.count };
        for r in 0..records {
            let ctx =
                |src: &Body, e: String| bad(format!("{}: {} {r}: {e}", src.position(), el.name));
            src.begin_record().map_err(|e| ctx(&src, e))?;
            for (pi, p) in el.props.iter().enumerate() {
                match p.kind {
                    PropKind::Scalar(dt) => src
                        .scalar(dt, cols[pi].as_mut())
                        .map_err(|e| ctx(&src, e))?,
                    PropKind::List { count, item } => {
                        let n = src.int(count).map_err(|e| ctx(&src, e))?;
                        let n = usize::try_from(n)
                            .map_err(|_| ctx(&src, format!("negative list length {n}")))?;
                        if face_list == Some(pi) {
                            poly.clear();
                            for _ in 0..n {
                                poly.push(src.int(item).map_err(|e| ctx(&src, e))?);
                            }
                            fan(&poly, &mut tris).map_err(|e| ctx(&src, e))?;
                        } else {
                            src.skip(item, n).map_err(|e| ctx(&src, e))?;
                        }
                    }
                }
            }
            src.end_record().map_err(|e| ctx(&src, e))?;
        }
        if is_vertex {
            vertex_cols = Some(
                el.props
                    .iter()
                    .zip(cols)
                    .filter_map(|(p, c)| c.map(|c| (p.name.clone(), c)))
                    .collect(),
            );
        }
        if is_face {
            faces = Some(tris);
        }
    }
    let cols = vertex_cols.ok_or_else(|| bad("no vertex element".into()))?;
    let cloud = assemble(cols).map_err(|e| bad(format!("vertex element: {e}")))?;
    Ok(Parsed { cloud, faces })
}

/// Fan-triangulates one polygon, checking indices are non-negative and fit u32.
fn fan(poly: &[i64], out: &mut Vec<[u32; 3]>) -> std::result::Result<(), String> {
    let idx = |v: i64| u32::try_from(v).map_err(|_| format!("vertex index {v} out of range"));
    if poly.len() < 3 {
        return Ok(());
    }
    let a = idx(poly[0])?;
    for w in poly[1..].windows(2) {
        out.push([a, idx(w[0])?, idx(w[1])?]);
    }
    Ok(())
}

/// Parses a PLY point cloud: the vertex element with all its scalar properties.
pub fn parse_cloud(data: &[u8], path: &Path) -> Result<PointCloud> {
    Ok(parse(data, path, false)?.cloud)
}

/// Parses a PLY mesh: vertex positions and the fan-triangulated face element.
pub fn parse_mesh(data: &[u8], path: &Path) -> Result<TriMesh> {
    let p = parse(data, path, true)?;
    let faces = p.faces.ok_or_else(|| {
        Error::malformed(path, FORMAT, "no face element (a point cloud, not a mesh)")
    })?;
    TriMesh::new(p.cloud.xyz, faces).map_err(|e| Error::malformed(path, FORMAT, e.to_string()))
}

/// A property name safe for a PLY header (no whitespace).
fn header_name(name: &str) -> String {
    let n: String = name
        .chars()
        .map(|c| if c.is_whitespace() { '_' } else { c })
        .collect();
    if n.is_empty() { "_".into() } else { n }
}

fn write_header(
    w: &mut dyn Write,
    enc: PlyEncoding,
    n_vertices: usize,
    attributes: &[(String, Datatype)],
    n_faces: Option<usize>,
) -> std::io::Result<()> {
    let format = match enc {
        PlyEncoding::Ascii => "ascii",
        PlyEncoding::BinaryLittleEndian => "binary_little_endian",
        PlyEncoding::BinaryBigEndian => "binary_big_endian",
    };
    let mut h = format!("ply\nformat {format} 1.0\ncomment written by gpcd\n");
    h += &format!("element vertex {n_vertices}\n");
    h += "property float x\nproperty float y\nproperty float z\n";
    for (name, dt) in attributes {
        h += &format!("property {} {}\n", type_name(*dt), header_name(name));
    }
    if let Some(f) = n_faces {
        h += &format!("element face {f}\nproperty list uchar int vertex_indices\n");
    }
    h += "end_header\n";
    w.write_all(h.as_bytes())
}

/// Writes the vertex records: positions as float, then each attribute in its own type.
fn write_vertices(
    w: &mut dyn Write,
    enc: PlyEncoding,
    xyz: &[[f32; 3]],
    attributes: &[&AttributeData],
) -> std::io::Result<()> {
    let big = enc == PlyEncoding::BinaryBigEndian;
    let mut line = String::new();
    for (i, p) in xyz.iter().enumerate() {
        if enc == PlyEncoding::Ascii {
            line.clear();
            for (k, &c) in p.iter().enumerate() {
                if k > 0 {
                    line.push(' ');
                }
                write_f32(c, &mut line);
            }
            for a in attributes {
                line.push(' ');
                write_text(a, i, &mut line);
            }
            line.push('\n');
            w.write_all(line.as_bytes())?;
        } else {
            for &c in p {
                write_f32_bin(c, big, w)?;
            }
            for a in attributes {
                write_bin(a, i, big, w)?;
            }
        }
    }
    Ok(())
}

/// Writes a point cloud as PLY with the given encoding (vertex element only).
pub fn write_cloud_to(
    w: &mut dyn Write,
    cloud: &PointCloud,
    enc: PlyEncoding,
) -> std::io::Result<()> {
    let attrs: Vec<(String, Datatype)> = cloud
        .attributes
        .iter()
        .map(|a| (a.name.clone(), datatype(&a.data)))
        .collect();
    write_header(w, enc, cloud.len(), &attrs, None)?;
    let cols: Vec<&AttributeData> = cloud.attributes.iter().map(|a| &a.data).collect();
    write_vertices(w, enc, &cloud.xyz, &cols)
}

/// Writes a triangle mesh as PLY with the given encoding.
pub fn write_mesh_to(w: &mut dyn Write, mesh: &TriMesh, enc: PlyEncoding) -> std::io::Result<()> {
    write_header(w, enc, mesh.vertices.len(), &[], Some(mesh.faces.len()))?;
    write_vertices(w, enc, &mesh.vertices, &[])?;
    let big = enc == PlyEncoding::BinaryBigEndian;
    for f in &mesh.faces {
        if enc == PlyEncoding::Ascii {
            writeln!(w, "3 {} {} {}", f[0], f[1], f[2])?;
        } else {
            w.write_all(&[3u8])?;
            for &v in f {
                // Indices are validated < vertex count, and PLY `int` is i32.
                let v = v as i32;
                w.write_all(&if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                })?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t.ply")
    }

    fn sample_cloud() -> PointCloud {
        PointCloud::new(vec![
            [0.1, -2.0, 3.5e-8],
            [1.0, f32::NAN, -0.0],
            [7.0, 8.0, 9.0],
        ])
        .with_attribute("intensity", AttributeData::U16(vec![1, 65535, 3]))
        .unwrap()
        .with_attribute("nx", AttributeData::F64(vec![0.25, -1.0, 1e300]))
        .unwrap()
        .with_attribute("ring", AttributeData::I8(vec![-3, 0, 127]))
        .unwrap()
    }

    fn same_cloud(a: &PointCloud, b: &PointCloud) {
        assert_eq!(a.len(), b.len());
        for (p, q) in a.xyz.iter().zip(&b.xyz) {
            for k in 0..3 {
                assert_eq!(p[k].to_bits(), q[k].to_bits());
            }
        }
        assert_eq!(a.attributes, b.attributes);
    }

    #[test]
    fn cloud_round_trips_in_every_encoding() {
        let c = sample_cloud();
        for enc in [
            PlyEncoding::Ascii,
            PlyEncoding::BinaryLittleEndian,
            PlyEncoding::BinaryBigEndian,
        ] {
            let mut out = Vec::new();
            write_cloud_to(&mut out, &c, enc).unwrap();
            let back = parse_cloud(&out, p()).unwrap();
            same_cloud(&back, &c);
        }
    }

    #[test]
    fn mesh_round_trips_in_every_encoding() {
        let m = crate::geometry::primitives::torus(1.0, 0.3, 8, 6);
        for enc in [
            PlyEncoding::Ascii,
            PlyEncoding::BinaryLittleEndian,
            PlyEncoding::BinaryBigEndian,
        ] {
            let mut out = Vec::new();
            write_mesh_to(&mut out, &m, enc).unwrap();
            assert_eq!(parse_mesh(&out, p()).unwrap(), m);
            // As a cloud, the same file gives the vertices.
            assert_eq!(parse_cloud(&out, p()).unwrap().xyz, m.vertices);
        }
    }

    /// A hand-written big-endian file: double xyz, a uchar property, an extra element before
    /// the faces, a quad with ushort count and uint indices.
    #[test]
    fn big_endian_doubles_polygons_and_unknown_elements() {
        let mut f = b"ply\r\nformat binary_big_endian 1.0\r\ncomment hand made\r\n\
element vertex 4\r\nproperty double x\r\nproperty double y\r\nproperty double z\r\n\
property uchar red\r\nelement edge 1\r\nproperty int a\r\nproperty list uchar uchar junk\r\n\
element face 2\r\nproperty uchar flags\r\nproperty list ushort uint vertex_indices\r\nend_header\r\n"
            .to_vec();
        for (i, v) in [
            [0.0f64, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.5],
        ]
        .iter()
        .enumerate()
        {
            for c in v {
                f.extend_from_slice(&c.to_be_bytes());
            }
            f.push(10 * i as u8);
        }
        f.extend_from_slice(&7i32.to_be_bytes());
        f.extend_from_slice(&[2, 9, 9]);
        // Face 0: a quad; face 1: a degenerate 2-gon (dropped).
        f.push(1);
        f.extend_from_slice(&4u16.to_be_bytes());
        for i in [0u32, 1, 2, 3] {
            f.extend_from_slice(&i.to_be_bytes());
        }
        f.push(0);
        f.extend_from_slice(&2u16.to_be_bytes());
        for i in [0u32, 1] {
            f.extend_from_slice(&i.to_be_bytes());
        }
        let m = parse_mesh(&f, p()).unwrap();
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(m.vertices[3], [0.0, 1.0, 0.5]);
        let c = parse_cloud(&f, p()).unwrap();
        assert_eq!(
            c.attribute("red"),
            Some(&AttributeData::U8(vec![0, 10, 20, 30]))
        );
    }

    #[test]
    fn ascii_with_polygons_and_extra_face_properties() {
        let src = "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n\
property float z\nelement face 1\nproperty list uchar int vertex_index\nproperty float quality\n\
end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n\n-1 -1 0\n5 0 1 2 3 4 0.5\n";
        let m = parse_mesh(src.as_bytes(), p()).unwrap();
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 3, 4]]);
    }

    #[test]
    fn malformed_inputs_name_the_place() {
        let head = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
property float z\nend_header\n";
        let cases: &[(&str, &str)] = &[
            ("1 2 3\n4 5 \n", "line 9: vertex 1: too few values"),
            (
                "1 2 3\n4 5 6 7\n",
                "line 9: vertex 1: unexpected extra value",
            ),
            ("1 2 3\n4 q 6\n", "line 9: vertex 1: \"q\" is not a float"),
            ("1 2 3\n", "declares 2 vertex"),
        ];
        for (body, want) in cases {
            let e = parse_cloud(format!("{head}{body}").as_bytes(), p())
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        }
        for (src, want) in [
            ("plx\n", "not a PLY file"),
            ("ply\nformat ascii 1.0\nelement vertex 1\n", "no end_header"),
            ("ply\nformat weird 1.0\nend_header\n", "unknown format"),
            (
                "ply\nformat ascii 1.0\nproperty float x\nend_header\n",
                "before any element",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n",
                "unknown property type",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
                "no y/z field",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex -1\nend_header\n",
                "is not a count",
            ),
        ] {
            let e = parse_cloud(src.as_bytes(), p()).unwrap_err().to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        }
        // Truncated binary: the error names a byte offset.
        let mut out = Vec::new();
        write_cloud_to(&mut out, &sample_cloud(), PlyEncoding::BinaryLittleEndian).unwrap();
        let e = parse_cloud(&out[..out.len() - 3], p())
            .unwrap_err()
            .to_string();
        assert!(e.contains("only"), "{e}");
        // A face index beyond the vertices.
        let src = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n";
        let e = parse_mesh(src.as_bytes(), p()).unwrap_err().to_string();
        assert!(e.contains("vertex"), "{e}");
        let e = parse_mesh(head.replace("vertex 2", "vertex 0").as_bytes(), p())
            .unwrap_err()
            .to_string();
        assert!(e.contains("no face element"), "{e}");
    }

    #[test]
    fn huge_declared_counts_fail_before_allocating() {
        for src in [
            "ply\nformat binary_little_endian 1.0\nelement vertex 18446744073709551615\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0",
            "ply\nformat ascii 1.0\nelement vertex 4000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n",
            "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement face 900000000000\nproperty list uchar int vertex_indices\nend_header\n\x03",
        ] {
            let e = parse_cloud(src.as_bytes(), p()).unwrap_err().to_string();
            assert!(e.contains("only") && e.contains("follow the header"), "{e}");
        }
        // A huge list length inside the body is caught as "file ends early".
        let mut f = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n\
property float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n"
            .to_vec();
        f.extend(std::iter::repeat_n(0u8, 36));
        f.extend_from_slice(&u32::MAX.to_le_bytes());
        let e = parse_mesh(&f, p()).unwrap_err().to_string();
        assert!(e.contains("ends early"), "{e}");
    }

    #[test]
    fn elements_without_properties_take_no_time() {
        // 2^64 − 1 empty records before the vertices: no bytes to read, so no loop either.
        for fmt in ["binary_little_endian", "binary_big_endian", "ascii"] {
            let mut f = format!(
                "ply\nformat {fmt} 1.0\nelement junk 18446744073709551615\nelement vertex 1\n\
property float x\nproperty float y\nproperty float z\nend_header\n"
            )
            .into_bytes();
            if fmt == "ascii" {
                f.extend_from_slice(b"1 2 3\n");
            } else {
                let big = fmt == "binary_big_endian";
                for v in [1.0f32, 2.0, 3.0] {
                    f.extend(if big {
                        v.to_be_bytes()
                    } else {
                        v.to_le_bytes()
                    });
                }
            }
            let c = parse_cloud(&f, p()).unwrap();
            assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0]], "{fmt}");
        }
    }
}
