//! Typed per-point columns shared by every reader and writer: scalar decoding from bytes
//! (either byte order) and from text, encoding back, and assembling a [`PointCloud`] from
//! named columns. One implementation serves PLY, PCD, NPY and XYZ.

use crate::geometry::{Attribute, AttributeData, Point3, PointCloud};
use crate::io::alloc::vec_for;
use crate::io::frame::Datatype;
use std::fmt::Write as _;
use std::io::Write;

/// A scalar type a column can hold.
pub(crate) trait Scalar: Copy + std::str::FromStr {
    /// Bytes per value.
    const SIZE: usize;
    /// Decodes from exactly `SIZE` bytes.
    fn from_bytes(b: &[u8], big: bool) -> Self;
    /// Bytes in the given order.
    fn write_bin(self, w: &mut dyn Write, big: bool) -> std::io::Result<()>;
    /// Shortest text that reads back to the same value.
    fn write_text(self, out: &mut String);
    /// Parses a text token (integers also accept an integral float such as `3.0`).
    fn parse_text(tok: &str) -> Option<Self>;
}

/// The byte-level half of [`Scalar`], the same for every primitive type.
macro_rules! binary_scalar {
    ($t:ty) => {
        const SIZE: usize = std::mem::size_of::<$t>();
        #[inline]
        fn from_bytes(b: &[u8], big: bool) -> Self {
            let mut a = [0u8; std::mem::size_of::<$t>()];
            a.copy_from_slice(&b[..Self::SIZE]);
            if big {
                <$t>::from_be_bytes(a)
            } else {
                <$t>::from_le_bytes(a)
            }
        }
        fn write_bin(self, w: &mut dyn Write, big: bool) -> std::io::Result<()> {
            w.write_all(&if big {
                self.to_be_bytes()
            } else {
                self.to_le_bytes()
            })
        }
    };
}

macro_rules! int_scalar {
    ($($t:ty),*) => {$(
        impl Scalar for $t {
            binary_scalar!($t);
            fn write_text(self, out: &mut String) {
                let _ = write!(out, "{self}");
            }
            fn parse_text(tok: &str) -> Option<Self> {
                tok.parse::<$t>().ok().or_else(|| {
                    let v = tok.parse::<f64>().ok()?;
                    (v.fract() == 0.0 && v >= <$t>::MIN as f64 && v <= <$t>::MAX as f64)
                        .then_some(v as $t)
                })
            }
        }
    )*};
}
int_scalar!(u8, i8, u16, i16, u32, i32);

macro_rules! float_scalar {
    ($($t:ty),*) => {$(
        impl Scalar for $t {
            binary_scalar!($t);
            fn write_text(self, out: &mut String) {
                // Rust's `{}` and `{:e}` both print the shortest digits that round-trip;
                // exponent form keeps very small / large magnitudes short.
                let a = self.abs();
                let _ = if self.is_nan() {
                    write!(out, "nan")
                } else if self.is_infinite() {
                    write!(out, "{}", if self > 0.0 { "inf" } else { "-inf" })
                } else if a == 0.0 || (1e-5..1e16).contains(&a) {
                    write!(out, "{self}")
                } else {
                    write!(out, "{self:e}")
                };
            }
            #[inline]
            fn parse_text(tok: &str) -> Option<Self> {
                tok.parse::<$t>().ok()
            }
        }
    )*};
}
float_scalar!(f32, f64);

/// Runs `$body` with `$v` bound to the column's typed `Vec`.
macro_rules! with_vec {
    ($col:expr, $v:ident => $body:expr) => {
        match $col {
            AttributeData::U8($v) => $body,
            AttributeData::I8($v) => $body,
            AttributeData::U16($v) => $body,
            AttributeData::I16($v) => $body,
            AttributeData::U32($v) => $body,
            AttributeData::I32($v) => $body,
            AttributeData::F32($v) => $body,
            AttributeData::F64($v) => $body,
        }
    };
}

/// An empty column of type `dt` with room for `cap` values (`cap` from a header, already
/// bounded by the input's size; [`vec_for`] turns a refused allocation into an error).
pub(crate) fn new_column(dt: Datatype, cap: usize) -> Result<AttributeData, String> {
    let what = "column";
    Ok(match dt {
        Datatype::U8 => AttributeData::U8(vec_for(cap, what)?),
        Datatype::I8 => AttributeData::I8(vec_for(cap, what)?),
        Datatype::U16 => AttributeData::U16(vec_for(cap, what)?),
        Datatype::I16 => AttributeData::I16(vec_for(cap, what)?),
        Datatype::U32 => AttributeData::U32(vec_for(cap, what)?),
        Datatype::I32 => AttributeData::I32(vec_for(cap, what)?),
        Datatype::F32 => AttributeData::F32(vec_for(cap, what)?),
        Datatype::F64 => AttributeData::F64(vec_for(cap, what)?),
    })
}

/// The scalar type of a column.
pub(crate) fn datatype(col: &AttributeData) -> Datatype {
    match col {
        AttributeData::U8(_) => Datatype::U8,
        AttributeData::I8(_) => Datatype::I8,
        AttributeData::U16(_) => Datatype::U16,
        AttributeData::I16(_) => Datatype::I16,
        AttributeData::U32(_) => Datatype::U32,
        AttributeData::I32(_) => Datatype::I32,
        AttributeData::F32(_) => Datatype::F32,
        AttributeData::F64(_) => Datatype::F64,
    }
}

/// Appends one value decoded from `b` (at least `size` bytes, the rest ignored).
#[inline]
pub(crate) fn push_bytes(col: &mut AttributeData, b: &[u8], big: bool) {
    with_vec!(col, v => v.push(Scalar::from_bytes(b, big)))
}

/// Appends one value parsed from a text token; `false` when the token does not parse as
/// the column's type (including out-of-range integers).
#[inline]
pub(crate) fn push_text(col: &mut AttributeData, tok: &str) -> bool {
    with_vec!(col, v => match Scalar::parse_text(tok) {
        Some(x) => {
            v.push(x);
            true
        }
        None => false,
    })
}

/// Writes value `i` in binary, big- or little-endian.
#[inline]
pub(crate) fn write_bin(
    col: &AttributeData,
    i: usize,
    big: bool,
    w: &mut dyn Write,
) -> std::io::Result<()> {
    with_vec!(col, v => v[i].write_bin(w, big))
}

/// Writes an f32 in binary, big- or little-endian.
#[inline]
pub(crate) fn write_f32_bin(x: f32, big: bool, w: &mut dyn Write) -> std::io::Result<()> {
    x.write_bin(w, big)
}

/// Reads an integer of type `dt` (list counts, vertex indices); `None` for a float that is
/// not integral.
pub(crate) fn int_from_bytes(dt: Datatype, b: &[u8], big: bool) -> Option<i64> {
    Some(match dt {
        Datatype::U8 => u8::from_bytes(b, big) as i64,
        Datatype::I8 => i8::from_bytes(b, big) as i64,
        Datatype::U16 => u16::from_bytes(b, big) as i64,
        Datatype::I16 => i16::from_bytes(b, big) as i64,
        Datatype::U32 => u32::from_bytes(b, big) as i64,
        Datatype::I32 => i32::from_bytes(b, big) as i64,
        Datatype::F32 => return integral(f32::from_bytes(b, big) as f64),
        Datatype::F64 => return integral(f64::from_bytes(b, big)),
    })
}

/// Parses an integer token (list counts, vertex indices); integral floats are accepted.
pub(crate) fn int_from_text(tok: &str) -> Option<i64> {
    tok.parse::<i64>()
        .ok()
        .or_else(|| integral(tok.parse::<f64>().ok()?))
}

fn integral(v: f64) -> Option<i64> {
    (v.fract() == 0.0 && v.abs() < 9.0e15).then_some(v as i64)
}

/// Appends value `i` as shortest round-trip text.
#[inline]
pub(crate) fn write_text(col: &AttributeData, i: usize, out: &mut String) {
    with_vec!(col, v => v[i].write_text(out))
}

/// Appends an f32 as shortest round-trip text (`nan`, `inf`, `-inf` for non-finite values).
#[inline]
pub(crate) fn write_f32(x: f32, out: &mut String) {
    x.write_text(out)
}

/// Decodes `n` values of type `dt` at `data[base + i * stride]`. The caller has checked
/// that the last value lies inside `data`; an allocation refused for `n` values is an error.
pub(crate) fn decode_strided(
    data: &[u8],
    n: usize,
    dt: Datatype,
    base: usize,
    stride: usize,
    big: bool,
) -> Result<AttributeData, String> {
    let mut col = new_column(dt, n)?;
    fn fill<T: Scalar>(
        v: &mut Vec<T>,
        data: &[u8],
        n: usize,
        base: usize,
        stride: usize,
        big: bool,
    ) {
        v.extend((0..n).map(|i| {
            let at = base + i * stride;
            T::from_bytes(&data[at..at + T::SIZE], big)
        }));
    }
    with_vec!(&mut col, v => fill(v, data, n, base, stride, big));
    Ok(col)
}

/// A column widened to f32 positions (f64 and integers are converted).
fn to_f32(col: &AttributeData) -> Vec<f32> {
    match col {
        AttributeData::F32(v) => v.clone(),
        other => (0..other.len()).map(|i| other.get_f64(i) as f32).collect(),
    }
}

/// Builds a cloud from named columns of equal length: `x`, `y`, `z` become the positions and
/// every other column an attribute, in order. Errors name the missing coordinate.
pub(crate) fn assemble(columns: Vec<(String, AttributeData)>) -> Result<PointCloud, String> {
    let find = |name: &str| columns.iter().position(|(n, _)| n == name);
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        let missing: Vec<&str> = ["x", "y", "z"]
            .into_iter()
            .filter(|n| find(n).is_none())
            .collect();
        return Err(format!("no {} field", missing.join("/")));
    };
    let (xs, ys, zs) = (
        to_f32(&columns[ix].1),
        to_f32(&columns[iy].1),
        to_f32(&columns[iz].1),
    );
    let xyz: Vec<Point3> = xs
        .iter()
        .zip(&ys)
        .zip(&zs)
        .map(|((&x, &y), &z)| [x, y, z])
        .collect();
    let attributes = columns
        .into_iter()
        .enumerate()
        .filter(|(i, _)| ![ix, iy, iz].contains(i))
        .map(|(_, (name, data))| Attribute { name, data })
        .collect();
    Ok(PointCloud {
        xyz,
        attributes,
        organised: None,
    })
}

/// Attributes read from headerless flat files are named by column index: `c3`, `c4`, ….
pub(crate) fn flat_attribute_name(column: usize) -> String {
    format!("c{column}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_text_round_trips_shortest() {
        for x in [
            0.1f32,
            1.0,
            -2.5e-7,
            3.4028235e38,
            f32::MIN_POSITIVE,
            1e-45,
            123456.79,
            -0.0,
        ] {
            let mut s = String::new();
            x.write_text(&mut s);
            let back: f32 = s.parse().unwrap();
            assert_eq!(back.to_bits(), x.to_bits(), "{x} -> {s}");
            assert!(s.len() <= 14, "{s}");
        }
        let mut s = String::new();
        0.1f32.write_text(&mut s);
        assert_eq!(s, "0.1");
        let mut s = String::new();
        f32::NAN.write_text(&mut s);
        assert_eq!(s, "nan");
    }

    #[test]
    fn integer_text_parsing_checks_range() {
        assert_eq!(u8::parse_text("255"), Some(255));
        assert_eq!(u8::parse_text("256"), None);
        assert_eq!(u8::parse_text("-1"), None);
        assert_eq!(i16::parse_text("-3.0"), Some(-3));
        assert_eq!(i32::parse_text("1.5"), None);
        assert_eq!(u32::parse_text("abc"), None);
    }

    #[test]
    fn bytes_both_orders_and_strided_decode() {
        assert_eq!(u16::from_bytes(&[1, 2], false), 0x0201);
        assert_eq!(u16::from_bytes(&[1, 2], true), 0x0102);
        let v = 1.5f32;
        assert_eq!(f32::from_bytes(&v.to_be_bytes(), true), v);
        // Two records of (u8, f32) with stride 5.
        let mut data = vec![7u8];
        data.extend_from_slice(&2.0f32.to_le_bytes());
        data.push(9);
        data.extend_from_slice(&(-1.0f32).to_le_bytes());
        let c = decode_strided(&data, 2, Datatype::F32, 1, 5, false).unwrap();
        assert_eq!(c, AttributeData::F32(vec![2.0, -1.0]));
        let c = decode_strided(&data, 2, Datatype::U8, 0, 5, false).unwrap();
        assert_eq!(c, AttributeData::U8(vec![7, 9]));
    }

    #[test]
    fn assemble_needs_xyz_and_keeps_order() {
        let cols = vec![
            ("i".to_string(), AttributeData::U8(vec![1, 2])),
            ("x".to_string(), AttributeData::F64(vec![1.0, 2.0])),
            ("y".to_string(), AttributeData::F32(vec![3.0, 4.0])),
            ("z".to_string(), AttributeData::I32(vec![5, 6])),
            ("t".to_string(), AttributeData::F32(vec![0.5, 0.25])),
        ];
        let c = assemble(cols).unwrap();
        assert_eq!(c.xyz, vec![[1.0, 3.0, 5.0], [2.0, 4.0, 6.0]]);
        assert_eq!(c.attributes.len(), 2);
        assert_eq!(c.attributes[0].name, "i");
        assert_eq!(c.attributes[1].name, "t");
        let e = assemble(vec![("x".into(), AttributeData::F32(vec![]))]).unwrap_err();
        assert!(e.contains("y/z"), "{e}");
    }
}
