//! XYZ text clouds (the score-denoise format): one point per line, whitespace-separated
//! numbers `x y z [c3 c4 …]`. `#` starts a comment; blank lines are skipped. Every line must
//! have the same number of columns (at least 3); columns after the third become f32
//! attributes named `c3`, `c4`, … (the 0-based column index).
//!
//! Writing prints x, y, z and then every attribute as a further column, each value as the
//! shortest text that reads back to the same number (attribute names are not stored).

use crate::error::{Error, Result};
use crate::geometry::{AttributeData, PointCloud};
use crate::io::columns::{flat_attribute_name, write_f32, write_text};
use crate::io::text::{Lines, max_records, show};
use std::io::Write;
use std::path::Path;

const FORMAT: &str = "XYZ";

/// Parses an XYZ file's bytes; `path` is only used in error messages.
pub fn parse(data: &[u8], path: &Path) -> Result<PointCloud> {
    let bad = |reason: String| Error::malformed(path, FORMAT, reason);
    let mut lines = Lines::new(data);
    // Every point line has at least 6 bytes ("1 2 3\n"): a bound proportional to the file.
    let mut xyz = Vec::with_capacity(max_records(data.len(), 6));
    let mut extra: Vec<Vec<f32>> = Vec::new();
    let mut ncols: Option<(usize, usize)> = None; // (columns, first data line)
    let mut vals: Vec<f32> = Vec::with_capacity(8);
    while let Some(line) = lines.next_content(b'#') {
        let (no, s) = line.map_err(|l| bad(format!("line {l}: not valid UTF-8 text")))?;
        vals.clear();
        for tok in s.split_ascii_whitespace() {
            let v: f32 = tok
                .parse()
                .map_err(|_| bad(format!("line {no}: {} is not a number", show(tok))))?;
            vals.push(v);
        }
        match ncols {
            None => {
                if vals.len() < 3 {
                    return Err(bad(format!(
                        "line {no}: {} value(s), need at least x y z",
                        vals.len()
                    )));
                }
                ncols = Some((vals.len(), no));
                extra = vec![Vec::new(); vals.len() - 3];
            }
            Some((n, first)) if n != vals.len() => {
                return Err(bad(format!(
                    "line {no}: {} value(s), expected {n} as on line {first}",
                    vals.len()
                )));
            }
            Some(_) => {}
        }
        xyz.push([vals[0], vals[1], vals[2]]);
        for (col, &v) in extra.iter_mut().zip(&vals[3..]) {
            col.push(v);
        }
    }
    let mut cloud = PointCloud::new(xyz);
    for (i, col) in extra.into_iter().enumerate() {
        cloud = cloud.with_attribute(flat_attribute_name(i + 3), AttributeData::F32(col))?;
    }
    Ok(cloud)
}

/// Writes `cloud` as XYZ text: `x y z` then each attribute, one point per line.
pub fn write(w: &mut dyn Write, cloud: &PointCloud) -> std::io::Result<()> {
    let mut line = String::with_capacity(64);
    for (i, p) in cloud.xyz.iter().enumerate() {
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
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("t.xyz")
    }

    #[test]
    fn reads_comments_blank_lines_and_extra_columns() {
        let src = b"# header\n1 2 3 0.5\n\n  4 5 6 -1e-3  # trailing\r\n7 8 9 nan\n";
        let c = parse(src, p()).unwrap();
        assert_eq!(
            c.xyz,
            vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
        );
        let AttributeData::F32(v) = c.attribute("c3").unwrap() else {
            panic!("c3 should be f32")
        };
        assert_eq!(&v[..2], &[0.5, -1e-3]);
        assert!(v[2].is_nan());
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let pts = vec![
            [0.1f32, -2.5e-7, 3.4028235e38],
            [f32::MIN_POSITIVE, 1.0 / 3.0, -0.0],
        ];
        let c = PointCloud::new(pts.clone())
            .with_attribute("i", AttributeData::U16(vec![7, 65535]))
            .unwrap();
        let mut out = Vec::new();
        write(&mut out, &c).unwrap();
        let back = parse(&out, p()).unwrap();
        for (a, b) in back.xyz.iter().zip(&pts) {
            for k in 0..3 {
                assert_eq!(a[k].to_bits(), b[k].to_bits());
            }
        }
        assert_eq!(
            back.attribute("c3"),
            Some(&AttributeData::F32(vec![7.0, 65535.0]))
        );
        assert!(String::from_utf8(out).unwrap().starts_with("0.1 -2.5e-7 "));
    }

    #[test]
    fn malformed_lines_are_named() {
        let e = parse(b"1 2 3\n4 5\n", p()).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("expected 3"), "{e}");
        let e = parse(b"1 2 3\n4 5 x6\n", p()).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("\"x6\""), "{e}");
        let e = parse(b"\n1 2\n", p()).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("at least"), "{e}");
        let e = parse(b"1 2 3\n\xff 1 1\n", p()).unwrap_err().to_string();
        assert!(e.contains("UTF-8"), "{e}");
        // Empty / comment-only files give an empty cloud (the caller decides).
        assert!(parse(b"# nothing\n\n", p()).unwrap().is_empty());
    }
}
