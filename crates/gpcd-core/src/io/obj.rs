//! Wavefront OBJ meshes (geometry only).
//!
//! Reading: `v x y z [w | r g b]` (the first three numbers are the position) and
//! `f` with corners `i`, `i/t`, `i//n` or `i/t/n`; indices are 1-based, negative ones count
//! back from the last vertex defined so far (`-1` = the latest). Polygons are
//! fan-triangulated; faces with fewer than three corners are dropped. Every other statement
//! (`vt`, `vn`, `g`, `o`, `s`, `usemtl`, `mtllib`, `l`, `p`, …) is ignored. `#` starts a
//! comment; a trailing `\` joins a line with the next.
//!
//! Writing: `v x y z` lines (shortest round-trip numbers) and `f a b c` with 1-based indices.

use crate::error::{Error, Result};
use crate::geometry::TriMesh;
use crate::io::columns::write_f32;
use crate::io::text::{Lines, max_records, show, strip_comment};
use std::io::Write;
use std::path::Path;

const FORMAT: &str = "OBJ";

/// Parses an OBJ file's bytes; `path` is only used in error messages.
pub fn parse(data: &[u8], path: &Path) -> Result<TriMesh> {
    let _span = tracing::debug_span!("obj", path = %path.display()).entered();
    parse_inner(data).map_err(|e| Error::malformed(path, FORMAT, e))
}

fn parse_inner(data: &[u8]) -> std::result::Result<TriMesh, String> {
    let mut lines = Lines::new(data);
    let mut vertices: Vec<[f32; 3]> = Vec::new();
    let mut faces: Vec<[u32; 3]> = Vec::new();
    let mut poly: Vec<u32> = Vec::new();
    let mut joined = String::new();
    let mut dropped = 0usize;
    // A vertex line has at least "v 0 0 0\n" (8 bytes): an upper bound for preallocation.
    vertices.reserve(max_records(data.len(), 8).min(1 << 20));
    while let Some(line) = lines.next_line() {
        let (no, raw) = line.map_err(|l| format!("line {l}: not valid UTF-8 text"))?;
        let mut s = strip_comment(raw, b'#').trim_end();
        if let Some(head) = s.strip_suffix('\\') {
            joined.push_str(head);
            joined.push(' ');
            continue;
        }
        if !joined.is_empty() {
            joined.push_str(s);
            s = &joined;
        }
        let mut t = s.split_ascii_whitespace();
        match t.next() {
            Some("v") => {
                let mut p = [0f32; 3];
                for (k, c) in p.iter_mut().enumerate() {
                    let tok = t.next().ok_or_else(|| {
                        format!("line {no}: vertex has {k} coordinate(s), need 3")
                    })?;
                    *c = tok
                        .parse()
                        .map_err(|_| format!("line {no}: {} is not a number", show(tok)))?;
                }
                vertices.push(p);
            }
            Some("f") => {
                poly.clear();
                let n = vertices.len() as i64;
                for corner in t {
                    let idx = corner.split('/').next().unwrap_or("");
                    let i: i64 = idx.parse().map_err(|_| {
                        format!(
                            "line {no}: face corner {} has no vertex index",
                            show(corner)
                        )
                    })?;
                    let abs = if i > 0 { i - 1 } else { n + i };
                    if i == 0 || abs < 0 || abs >= n {
                        return Err(format!(
                            "line {no}: face corner {} refers to a vertex that does not exist ({n} defined so far)",
                            show(corner)
                        ));
                    }
                    poly.push(abs as u32);
                }
                if poly.len() < 3 {
                    dropped += 1;
                } else {
                    for w in poly[1..].windows(2) {
                        faces.push([poly[0], w[0], w[1]]);
                    }
                }
            }
            _ => {}
        }
        joined.clear();
    }
    if dropped > 0 {
        tracing::warn!(dropped, "OBJ faces with fewer than 3 corners dropped");
    }
    vertices.shrink_to_fit();
    Ok(TriMesh { vertices, faces })
}

/// Writes `mesh` as OBJ.
pub fn write(w: &mut dyn Write, mesh: &TriMesh) -> std::io::Result<()> {
    writeln!(
        w,
        "# written by gpcd: {} vertices, {} triangles",
        mesh.vertices.len(),
        mesh.faces.len()
    )?;
    let mut line = String::new();
    for p in &mesh.vertices {
        line.clear();
        line.push('v');
        for &c in p {
            line.push(' ');
            write_f32(c, &mut line);
        }
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    for f in &mesh.faces {
        writeln!(w, "f {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t.obj")
    }

    #[test]
    fn round_trip() {
        let m = crate::geometry::primitives::torus(1.0, 0.25, 7, 5);
        let mut out = Vec::new();
        write(&mut out, &m).unwrap();
        assert_eq!(parse(&out, p()).unwrap(), m);
    }

    #[test]
    fn corner_forms_negative_indices_and_polygons() {
        let src = "# quad\nmtllib x.mtl\no thing\nv 0 0 0\nv 1 0 0 1.0\nv 1 1 0 0.5 0.5 0.5\n\
vt 0 0\nvn 0 0 1\nv 0 1 0\ng grp\nusemtl m\ns off\nf 1/1/1 2//1 3/1 4\nf -4 -3 \\\n -2\nl 1 2\nf 1 2\n";
        let m = parse(src.as_bytes(), p()).unwrap();
        assert_eq!(m.vertices.len(), 4);
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 1, 2]]);
    }

    #[test]
    fn malformed_inputs_name_the_line() {
        for (src, want) in [
            ("v 0 0\n", "line 1: vertex has 2"),
            ("v 0 0 0\nv 1 x 0\n", "line 2: \"x\" is not a number"),
            ("v 0 0 0\nf 1 2 3\n", "line 2: face corner \"2\""),
            ("v 0 0 0\nf 0 1 1\n", "face corner \"0\""),
            ("v 0 0 0\nf -2 1 1\n", "face corner \"-2\""),
            ("v 0 0 0\nf a/1 1 1\n", "no vertex index"),
        ] {
            let e = parse(src.as_bytes(), p()).unwrap_err().to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        }
        let e = parse(b"v 0 0 0\n\xff\n", p()).unwrap_err().to_string();
        assert!(e.contains("line 2: not valid UTF-8"), "{e}");
    }
}
