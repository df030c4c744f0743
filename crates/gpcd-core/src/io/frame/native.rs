//! The native frame encoding, version 1. Little-endian throughout:
//!
//! | bytes | field |
//! |---|---|
//! | 4 | magic `GPCF` |
//! | 2 | version (1) |
//! | 2 | flags: bit 0 is_dense, bit 1 is_bigendian (of the point records) |
//! | 8 | seq (u64) |
//! | 8 | stamp (i64 ns since the Unix epoch) |
//! | 4, 4 | height, width (u32) |
//! | 4, 4 | point_step, row_step (u32) |
//! | 2 | frame_id length L (u16), then L bytes UTF-8 |
//! | 2 | field count F (u16); per field: u8 name length, name bytes, u32 offset, u8 datatype, u32 count |
//! | 8 | data length D (u64), then D bytes of point records (PointCloud2 layout) |
//!
//! Decoding checks every length against the buffer before allocating, so truncated or absurd
//! frames fail with [`Error::Frame`](crate::Error::Frame) instead of allocating or panicking.

use super::{Datatype, Frame, MAX_DATA_BYTES, PointField};
use crate::error::{Error, Result};
use crate::io::alloc;

/// Magic bytes at the start of every native frame.
pub const MAGIC: &[u8; 4] = b"GPCF";
/// The version this code writes and reads.
pub const VERSION: u16 = 1;

/// The sequence number of a native frame from its first 16 bytes (magic, version, flags,
/// seq), without decoding the rest; `None` when `head` is shorter or not a native frame.
pub fn peek_seq(head: &[u8]) -> Option<u64> {
    let seq: [u8; 8] = head.get(8..16)?.try_into().ok()?;
    (head.get(..4)? == MAGIC).then(|| u64::from_le_bytes(seq))
}

/// Encodes a frame (the frame is not validated; decode does that).
pub fn encode(f: &Frame) -> Vec<u8> {
    let mut out = Vec::with_capacity(64 + f.frame_id.len() + 16 * f.fields.len() + f.data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    let flags = u16::from(f.is_dense) | (u16::from(f.is_bigendian) << 1);
    out.extend_from_slice(&flags.to_le_bytes());
    out.extend_from_slice(&f.seq.to_le_bytes());
    out.extend_from_slice(&f.stamp_ns.to_le_bytes());
    for v in [f.height, f.width, f.point_step, f.row_step] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let id = &f.frame_id.as_bytes()[..f.frame_id.len().min(u16::MAX as usize)];
    out.extend_from_slice(&(id.len() as u16).to_le_bytes());
    out.extend_from_slice(id);
    out.extend_from_slice(&(f.fields.len() as u16).to_le_bytes());
    for fl in &f.fields {
        let name = &fl.name.as_bytes()[..fl.name.len().min(255)];
        out.push(name.len() as u8);
        out.extend_from_slice(name);
        out.extend_from_slice(&fl.offset.to_le_bytes());
        out.push(fl.datatype as u8);
        out.extend_from_slice(&fl.count.to_le_bytes());
    }
    out.extend_from_slice(&(f.data.len() as u64).to_le_bytes());
    out.extend_from_slice(&f.data);
    out
}

/// The fixed start of a native frame, up to its size.
struct Head {
    flags: u16,
    seq: u64,
    stamp_ns: i64,
    height: u32,
    width: u32,
}

impl Head {
    fn read(c: &mut Cursor<'_>) -> Result<Head> {
        if c.take(4, "magic")? != MAGIC {
            return Err(Error::Frame("not a native gpcd frame (bad magic)".into()));
        }
        let version = c.u16("version")?;
        if version != VERSION {
            return Err(Error::Frame(format!(
                "unsupported native frame version {version}"
            )));
        }
        Ok(Head {
            flags: c.u16("flags")?,
            seq: c.u64("seq")?,
            stamp_ns: c.u64("stamp")? as i64,
            height: c.u32("height")?,
            width: c.u32("width")?,
        })
    }
}

/// The number of points (height × width) a native frame declares, read from its first 32
/// bytes without decoding (or copying) the rest: for size caps applied before the copy.
pub fn declared_points(bytes: &[u8]) -> Result<u64> {
    let h = Head::read(&mut Cursor { b: bytes, at: 0 })?;
    Ok(h.height as u64 * h.width as u64)
}

struct Cursor<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.b.len() - self.at < n {
            return Err(Error::Frame(format!(
                "truncated at byte {} reading {what} ({n} bytes needed, {} left)",
                self.at,
                self.b.len() - self.at
            )));
        }
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }
    fn u16(&mut self, what: &str) -> Result<u16> {
        Ok(u16::from_le_bytes(
            self.take(2, what)?
                .try_into()
                .map_err(|_| Error::Frame(what.into()))?,
        ))
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(
            self.take(4, what)?
                .try_into()
                .map_err(|_| Error::Frame(what.into()))?,
        ))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8, what)?
                .try_into()
                .map_err(|_| Error::Frame(what.into()))?,
        ))
    }
    fn string(&mut self, n: usize, what: &str) -> Result<String> {
        String::from_utf8(self.take(n, what)?.to_vec())
            .map_err(|_| Error::Frame(format!("{what} is not UTF-8")))
    }
}

/// Decodes and validates a native frame.
pub fn decode(bytes: &[u8]) -> Result<Frame> {
    let mut c = Cursor { b: bytes, at: 0 };
    let Head {
        flags,
        seq,
        stamp_ns,
        height,
        width,
    } = Head::read(&mut c)?;
    let point_step = c.u32("point_step")?;
    let row_step = c.u32("row_step")?;
    let id_len = c.u16("frame_id length")? as usize;
    let frame_id = c.string(id_len, "frame_id")?;
    let nf = c.u16("field count")? as usize;
    let mut fields = Vec::with_capacity(nf.min(256));
    for _ in 0..nf {
        let l = c.u8("field name length")? as usize;
        let name = c.string(l, "field name")?;
        let offset = c.u32("field offset")?;
        let datatype = Datatype::from_code(c.u8("field datatype")?)?;
        let count = c.u32("field count")?;
        fields.push(PointField {
            name,
            offset,
            datatype,
            count,
        });
    }
    let dlen = c.u64("data length")?;
    if dlen > MAX_DATA_BYTES {
        return Err(Error::Frame(format!(
            "data length {dlen} exceeds the limit {MAX_DATA_BYTES}"
        )));
    }
    let data =
        alloc::copy(c.take(dlen as usize, "point data")?, "point data").map_err(Error::Frame)?;
    if c.at != bytes.len() {
        return Err(Error::Frame(format!(
            "{} trailing bytes after the frame",
            bytes.len() - c.at
        )));
    }
    let f = Frame {
        seq,
        stamp_ns,
        frame_id,
        height,
        width,
        fields,
        is_bigendian: flags & 2 != 0,
        point_step,
        row_step,
        data,
        is_dense: flags & 1 != 0,
    };
    f.validate()?;
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::frame::tests::velodyne_like;

    #[test]
    fn roundtrip_is_exact() {
        let f = velodyne_like(100);
        let b = encode(&f);
        assert_eq!(decode(&b).unwrap(), f);
        assert_eq!(encode(&decode(&b).unwrap()), b);
    }

    #[test]
    fn every_truncation_and_corruption_is_an_error_not_a_panic() {
        let b = encode(&velodyne_like(6));
        for cut in 0..b.len() {
            assert!(decode(&b[..cut]).is_err(), "cut at {cut}");
        }
        let mut bad = b.clone();
        bad[0] = b'X';
        assert!(decode(&bad).is_err());
        let mut long = b.clone();
        long.push(0);
        assert!(decode(&long).is_err());
        // An absurd declared data length is refused before allocation.
        let mut huge = b.clone();
        let dl = b.len() - velodyne_like(6).data.len() - 8;
        huge[dl..dl + 8].copy_from_slice(&u64::MAX.to_le_bytes());
        let e = decode(&huge).unwrap_err().to_string();
        assert!(e.contains("exceeds the limit"), "{e}");
        // Under the limit but past the end: refused by the bytes present, before the copy.
        huge[dl..dl + 8].copy_from_slice(&(MAX_DATA_BYTES - 1).to_le_bytes());
        let e = decode(&huge).unwrap_err().to_string();
        assert!(e.contains("reading point data"), "{e}");
        // Flip every byte once: must never panic.
        for i in 0..b.len() {
            let mut x = b.clone();
            x[i] ^= 0xFF;
            let _ = decode(&x);
        }
    }
}
