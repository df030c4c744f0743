//! A minimal reader for the zip archives `torch.save` writes (since PyTorch 1.6): entries are
//! *stored* (uncompressed), so reading one is a slice of the file. We parse the central
//! directory and refuse compressed or ZIP64 archives with a clear error.

use crate::error::{Error, Result};

/// One stored entry: its name and where its bytes are.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Entry {
    pub name: String,
    offset: usize,
    size: usize,
}

fn u16le(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?))
}
fn u32le(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

fn bad(msg: impl Into<String>) -> Error {
    Error::Other(format!("zip: {}", msg.into()))
}

/// True when `bytes` starts like a zip archive.
pub fn is_zip(bytes: &[u8]) -> bool {
    bytes.starts_with(b"PK\x03\x04")
}

/// Lists the entries of a stored-only zip archive.
pub fn entries(b: &[u8]) -> Result<Vec<Entry>> {
    // End of central directory: signature PK\5\6, within the last 64 KiB + 22 bytes.
    let min = b.len().saturating_sub(22 + 65_535);
    let eocd = (min..b.len().saturating_sub(21))
        .rev()
        .find(|&i| b[i..].starts_with(b"PK\x05\x06"))
        .ok_or_else(|| bad("no end-of-central-directory record (truncated file?)"))?;
    let count = u16le(b, eocd + 10).ok_or_else(|| bad("short EOCD"))? as usize;
    let cd_off = u32le(b, eocd + 16).ok_or_else(|| bad("short EOCD"))? as usize;
    if count == 0xFFFF || cd_off == 0xFFFF_FFFF {
        return Err(bad("ZIP64 archives are not supported"));
    }
    let mut out = Vec::with_capacity(count.min(65_536));
    let mut at = cd_off;
    for _ in 0..count {
        if u32le(b, at) != Some(0x0201_4b50) {
            return Err(bad(format!("bad central directory entry at byte {at}")));
        }
        let method = u16le(b, at + 10).ok_or_else(|| bad("short entry"))?;
        let csize = u32le(b, at + 20).ok_or_else(|| bad("short entry"))? as usize;
        let usize_ = u32le(b, at + 24).ok_or_else(|| bad("short entry"))? as usize;
        let nlen = u16le(b, at + 28).ok_or_else(|| bad("short entry"))? as usize;
        let xlen = u16le(b, at + 30).ok_or_else(|| bad("short entry"))? as usize;
        let clen = u16le(b, at + 32).ok_or_else(|| bad("short entry"))? as usize;
        let local = u32le(b, at + 42).ok_or_else(|| bad("short entry"))? as usize;
        let name = b
            .get(at + 46..at + 46 + nlen)
            .ok_or_else(|| bad("entry name past the end"))?;
        let name = String::from_utf8_lossy(name).into_owned();
        if method != 0 || csize != usize_ {
            return Err(bad(format!(
                "entry {name:?} is compressed (method {method}); only stored entries are supported"
            )));
        }
        // Local header: 30 bytes + name + extra (its own lengths).
        if u32le(b, local) != Some(0x0403_4b50) {
            return Err(bad(format!("bad local header for {name:?}")));
        }
        let ln = u16le(b, local + 26).ok_or_else(|| bad("short local header"))? as usize;
        let lx = u16le(b, local + 28).ok_or_else(|| bad("short local header"))? as usize;
        let offset = local + 30 + ln + lx;
        if offset + csize > b.len() {
            return Err(bad(format!("entry {name:?} runs past the end of the file")));
        }
        out.push(Entry {
            name,
            offset,
            size: csize,
        });
        at += 46 + nlen + xlen + clen;
    }
    Ok(out)
}

/// The bytes of `entry` within `archive`.
pub fn data<'a>(archive: &'a [u8], entry: &Entry) -> &'a [u8] {
    &archive[entry.offset..entry.offset + entry.size]
}
