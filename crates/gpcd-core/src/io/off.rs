//! OFF meshes (Geomview Object File Format): `OFF`, `COFF`, `NOFF`, `CNOFF`, `STOFF` and
//! their combinations, text only.
//!
//! Layout: the keyword line (optional), then `nv nf ne` (on the keyword line or the next
//! content line), then `nv` vertex lines and `nf` face lines. `#` starts a comment; blank
//! lines are skipped. A vertex line's first three numbers are x, y, z (colours, normals and
//! texture coordinates after them are ignored, so COFF's RGB or RGBA both work). A face
//! line is `k i_1 … i_k [colour]`; polygons are fan-triangulated and faces with fewer than
//! three corners are dropped. Binary OFF and 4D/nD variants are rejected with a clear error.
//!
//! Writing: `OFF`, `nv nf 0`, shortest round-trip coordinates, triangles `3 a b c`.

use crate::error::{Error, Result};
use crate::geometry::TriMesh;
use crate::io::alloc::vec_for;
use crate::io::columns::write_f32;
use crate::io::text::{Lines, max_records, show};
use std::io::Write;
use std::path::Path;

const FORMAT: &str = "OFF";

fn count(tok: Option<&str>, what: &str, no: usize) -> std::result::Result<usize, String> {
    let t = tok.ok_or_else(|| format!("line {no}: missing the {what} count"))?;
    t.parse()
        .map_err(|_| format!("line {no}: {what} count {} is not a count", show(t)))
}

/// Whether `kw` is an OFF keyword we read; `Err` for variants we do not.
fn keyword(kw: &str) -> Option<std::result::Result<(), String>> {
    let core = kw.strip_prefix("ST").unwrap_or(kw);
    let core = core.strip_prefix('C').unwrap_or(core);
    let core = core.strip_prefix('N').unwrap_or(core);
    if core == "OFF" {
        return Some(Ok(()));
    }
    if core.ends_with("OFF") && (core.starts_with('4') || core.starts_with('n')) {
        return Some(Err(format!("{kw}: 4D / nD OFF is not supported")));
    }
    None
}

/// Parses an OFF file's bytes; `path` is only used in error messages.
pub fn parse(data: &[u8], path: &Path) -> Result<TriMesh> {
    let _span = tracing::debug_span!("off", path = %path.display()).entered();
    parse_inner(data).map_err(|e| Error::malformed(path, FORMAT, e))
}

fn parse_inner(data: &[u8]) -> std::result::Result<TriMesh, String> {
    let mut lines = Lines::new(data);
    let (mut no, line) = need(&mut lines, "the header")?;
    let mut toks: Vec<&str> = line.split_ascii_whitespace().collect();
    let first = toks.first().copied().unwrap_or("");
    if let Some(k) = keyword(first) {
        k.map_err(|e| format!("line {no}: {e}"))?;
        toks.remove(0);
        if toks.first() == Some(&"BINARY") {
            return Err(format!("line {no}: binary OFF is not supported"));
        }
        // Counts on the keyword line, or on the next content line.
        if toks.is_empty() {
            let (n2, l2) = need(&mut lines, "the counts line")?;
            no = n2;
            toks = l2.split_ascii_whitespace().collect();
        }
    } else if first.parse::<usize>().is_err() {
        // Not a keyword and not a headerless counts line.
        return Err(format!(
            "line {no}: not an OFF file (starts with {})",
            show(first)
        ));
    }
    let nv = count(toks.first().copied(), "vertex", no)?;
    let nf = count(toks.get(1).copied(), "face", no)?;
    // Preallocate no more than the rest of the file can hold (a vertex line has at least
    // "0 0 0\n", a face line "0\n"), so an absurd header cannot allocate absurdly; a short
    // file then fails below with the count it reached.
    let left = lines.remaining();
    let mut vertices = vec_for(nv.min(max_records(left, 6)), "vertices")?;
    for i in 0..nv {
        let (no, s) = content(&mut lines)
            .ok_or_else(|| format!("file ends after {i} of {nv} vertices"))??;
        let mut t = s.split_ascii_whitespace();
        let mut p = [0f32; 3];
        for (k, v) in p.iter_mut().enumerate() {
            let tok = t
                .next()
                .ok_or_else(|| format!("line {no}: vertex {i} has {k} coordinate(s), need 3"))?;
            *v = tok
                .parse()
                .map_err(|_| format!("line {no}: vertex {i}: {} is not a number", show(tok)))?;
        }
        vertices.push(p);
    }
    let mut faces = vec_for(nf.min(max_records(left, 2)), "faces")?;
    let mut dropped = 0usize;
    let mut poly: Vec<u32> = Vec::new();
    for i in 0..nf {
        let (no, s) =
            content(&mut lines).ok_or_else(|| format!("file ends after {i} of {nf} faces"))??;
        let mut t = s.split_ascii_whitespace();
        let k = count(t.next(), "corner", no)?;
        poly.clear();
        for c in 0..k {
            let tok = t
                .next()
                .ok_or_else(|| format!("line {no}: face {i} lists {c} of {k} corners"))?;
            let v: u32 = tok
                .parse()
                .ok()
                .filter(|&v: &u32| (v as usize) < nv)
                .ok_or_else(|| {
                    format!(
                        "line {no}: face {i}: corner {} is not a vertex index below {nv}",
                        show(tok)
                    )
                })?;
            poly.push(v);
        }
        if k < 3 {
            dropped += 1;
            continue;
        }
        for w in poly[1..].windows(2) {
            faces.push([poly[0], w[0], w[1]]);
        }
    }
    if dropped > 0 {
        tracing::warn!(dropped, "OFF faces with fewer than 3 corners dropped");
    }
    Ok(TriMesh { vertices, faces })
}

type Content<'a> = Option<std::result::Result<(usize, &'a str), String>>;

fn content<'a>(lines: &mut Lines<'a>) -> Content<'a> {
    lines
        .next_content(b'#')
        .map(|r| r.map_err(|l| format!("line {l}: not valid UTF-8 text")))
}

fn need<'a>(lines: &mut Lines<'a>, what: &str) -> std::result::Result<(usize, &'a str), String> {
    content(lines).ok_or_else(|| format!("file ends before {what}"))?
}

/// Writes `mesh` as OFF.
pub fn write(w: &mut dyn Write, mesh: &TriMesh) -> std::io::Result<()> {
    writeln!(w, "OFF\n{} {} 0", mesh.vertices.len(), mesh.faces.len())?;
    let mut line = String::new();
    for p in &mesh.vertices {
        line.clear();
        for (k, &c) in p.iter().enumerate() {
            if k > 0 {
                line.push(' ');
            }
            write_f32(c, &mut line);
        }
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    for f in &mesh.faces {
        writeln!(w, "3 {} {} {}", f[0], f[1], f[2])?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t.off")
    }

    #[test]
    fn round_trip() {
        let m = crate::geometry::primitives::icosphere(1.0, 1);
        let mut out = Vec::new();
        write(&mut out, &m).unwrap();
        assert_eq!(parse(&out, p()).unwrap(), m);
    }

    #[test]
    fn variants_counts_comments_and_polygons() {
        let quad = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ];
        for src in [
            "OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
            "OFF 4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
            "# comment\n\nCOFF\n# more\n4 1 0\n\n0 0 0 255 0 0 255\n1 0 0 1 1 1\n1 1 0 0.5 0.5 0.5 1\n0 1 0 9 9 9\n4 0 1 2 3 255 255 255\n",
            "NOFF\r\n4 1 4\r\n0 0 0 0 0 1\r\n1 0 0 0 0 1\r\n1 1 0 0 0 1\r\n0 1 0 0 0 1 # tail\r\n4 0 1 2 3\r\n",
            "CNOFF\n4 2 0\n0 0 0 0 0 1 1 1 1\n1 0 0 0 0 1 1 1 1\n1 1 0 0 0 1 1 1 1\n0 1 0 0 0 1 1 1 1\n4 0 1 2 3\n2 0 1\n",
            "4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
            "\tOFF\n\t4 1 0\n\t0.0 0.0 0.0\n\t1 0 0\n1 1 0\n0 1 0\n\t4 0 1 2 3",
        ] {
            let m = parse(src.as_bytes(), p()).unwrap_or_else(|e| panic!("{e}\n{src}"));
            assert_eq!(m.vertices, quad, "{src}");
            assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]], "{src}");
        }
    }

    #[test]
    fn malformed_inputs_name_the_line() {
        for (src, want) in [
            (
                "OFF\n3 1 0\n0 0 0\n1 0 0\n",
                "file ends after 2 of 3 vertices",
            ),
            (
                "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n",
                "file ends after 0 of 1 faces",
            ),
            (
                "OFF\n3 1 0\n0 0 0\n1 0\n0 1 0\n3 0 1 2\n",
                "line 4: vertex 1 has 2",
            ),
            (
                "OFF\n3 1 0\n0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n",
                "line 4: vertex 1: \"x\"",
            ),
            (
                "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n",
                "line 6: face 0: corner \"3\"",
            ),
            (
                "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n",
                "corner \"-1\"",
            ),
            ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n4 0 1 2\n", "lists 3 of 4"),
            ("OFF\nthree 1 0\n", "line 2: vertex count \"three\""),
            ("OFF\n3\n", "line 2: missing the face count"),
            ("PLY\n", "not an OFF file"),
            ("4OFF\n", "4D"),
            ("OFF BINARY\n", "binary OFF"),
            ("", "file ends before the header"),
            (
                "OFF\n99999999999 99999999999 0\n0 0 0\n",
                "after 1 of 99999999999 vertices",
            ),
        ] {
            let e = parse(src.as_bytes(), p()).unwrap_err().to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        }
    }
}
