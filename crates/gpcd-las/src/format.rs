//! The LAS container at the byte level: header fields by offset, VLRs and EVLRs as raw blobs,
//! point-record layouts, and the LAS 1.4 Extra Bytes descriptor.
//!
//! Cleaning never decodes a record into fields it would have to re-encode: the header is
//! copied and patched in place (bounds, offsets, counts of records), VLRs are copied as their
//! exact bytes, EVLRs are streamed from the input, and records are edited only at the bytes
//! that hold X/Y/Z (and the classification byte for `--classify-noise`). "Byte-identical"
//! for everything else is therefore by construction.

use gpcd_core::error::{Error, Result};
use gpcd_core::io::alloc::zeroed;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Record length (bytes) of each standard point format 0–10, without extra bytes.
pub const FORMAT_LEN: [u16; 11] = [20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67];

/// Byte offset of the classification inside a record: the low 5 bits of byte 15 for point
/// formats 0–5 (bits 5–7 are the synthetic/key-point/withheld flags), the whole byte 16 for
/// formats 6–10.
pub const fn class_offset(format: u8) -> usize {
    if format <= 5 { 15 } else { 16 }
}

/// The classification of one record.
pub fn classification(format: u8, record: &[u8]) -> u8 {
    let b = record[class_offset(format)];
    if format <= 5 { b & 0x1F } else { b }
}

/// Sets the classification of one record, keeping the flag bits of formats 0–5.
pub fn set_classification(format: u8, record: &mut [u8], class: u8) {
    let o = class_offset(format);
    if format <= 5 {
        record[o] = (record[o] & 0xE0) | (class & 0x1F);
    } else {
        record[o] = class;
    }
}

/// Byte and bit of the withheld flag: bit 7 of byte 15 for formats 0–5 (beside the
/// classification), bit 2 of the classification-flags byte 15 for formats 6–10.
fn withheld_bit(format: u8) -> (usize, u8) {
    if format <= 5 { (15, 0x80) } else { (15, 0x04) }
}

/// Whether a record's withheld flag is set.
pub fn withheld(format: u8, record: &[u8]) -> bool {
    let (o, b) = withheld_bit(format);
    record[o] & b != 0
}

/// Sets a record's withheld flag (nothing else changes).
pub fn set_withheld(format: u8, record: &mut [u8]) {
    let (o, b) = withheld_bit(format);
    record[o] |= b;
}

/// A record's return number (1–5 in formats 0–5, 1–15 in 6–10; 0 in broken files).
pub fn return_number(format: u8, record: &[u8]) -> u8 {
    if format <= 5 {
        record[14] & 0x07
    } else {
        record[14] & 0x0F
    }
}

/// Point counts of a file whose points were filtered: the total and by return number
/// (index 0 = return 1), for the header.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PointCounts {
    /// Points written.
    pub total: u64,
    /// Points written with return number 1..=15.
    pub by_return: [u64; 15],
}

impl PointCounts {
    /// Counts one record.
    #[inline]
    pub fn add(&mut self, format: u8, record: &[u8]) {
        self.total += 1;
        if let r @ 1..=15 = return_number(format, record) {
            self.by_return[r as usize - 1] += 1;
        }
    }
}

/// The raw X/Y/Z integers of a record (bytes 0..12, little endian, every format).
#[inline]
pub fn xyz_raw(record: &[u8]) -> [i32; 3] {
    let r = |o: usize| i32::from_le_bytes([record[o], record[o + 1], record[o + 2], record[o + 3]]);
    [r(0), r(4), r(8)]
}

/// Overwrites the raw X/Y/Z integers of a record.
#[inline]
pub fn set_xyz_raw(record: &mut [u8], xyz: [i32; 3]) {
    for a in 0..3 {
        record[4 * a..4 * a + 4].copy_from_slice(&xyz[a].to_le_bytes());
    }
}

/// Header byte offsets (ASPRS LAS 1.0–1.4).
pub mod off {
    pub const VERSION_MAJOR: usize = 24;
    pub const VERSION_MINOR: usize = 25;
    pub const HEADER_SIZE: usize = 94;
    pub const OFFSET_TO_POINTS: usize = 96;
    pub const NUM_VLRS: usize = 100;
    pub const FORMAT: usize = 104;
    pub const RECORD_LEN: usize = 105;
    pub const LEGACY_COUNT: usize = 107;
    /// Legacy points by return 1–5 (u32 each).
    pub const LEGACY_BY_RETURN: usize = 111;
    pub const SCALE: usize = 131;
    pub const OFFSET: usize = 155;
    /// max x, min x, max y, min y, max z, min z (f64 each).
    pub const BOUNDS: usize = 179;
    pub const WAVEFORM_START: usize = 227;
    pub const EVLR_START: usize = 235;
    pub const NUM_EVLRS: usize = 243;
    pub const COUNT_64: usize = 247;
    /// LAS 1.4 points by return 1–15 (u64 each).
    pub const BY_RETURN_64: usize = 255;
}

/// VLR header length (bytes).
pub const VLR_HEADER: usize = 54;
/// EVLR header length (bytes).
pub const EVLR_HEADER: usize = 60;
/// LASzip VLR identity.
pub const LASZIP_USER_ID: &str = "laszip encoded";
/// User id of COPC's records (info VLR 1, hierarchy EVLR 1000).
pub const COPC_USER_ID: &str = "copc";
/// LASzip VLR record id.
pub const LASZIP_RECORD_ID: u16 = 22204;
/// Extra Bytes VLR identity (LAS 1.4 R15 §2.5.3).
pub const EXTRA_BYTES_USER_ID: &str = "LASF_Spec";
/// Extra Bytes VLR record id.
pub const EXTRA_BYTES_RECORD_ID: u16 = 4;
/// Size of one Extra Bytes descriptor.
pub const EXTRA_BYTES_DESCRIPTOR: usize = 192;

fn rd_u16(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}
fn rd_u32(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
fn rd_u64(b: &[u8], o: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[o..o + 8]);
    u64::from_le_bytes(a)
}
fn rd_f64(b: &[u8], o: usize) -> f64 {
    f64::from_bits(rd_u64(b, o))
}

/// A fixed-width, NUL-padded ASCII field as a string (up to the first NUL).
fn fixed_str(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

/// One VLR as its exact bytes (54-byte header + payload).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Vlr {
    /// Header and payload, exactly as in the file.
    pub bytes: Vec<u8>,
}

impl Vlr {
    /// Builds a VLR from its parts (reserved = 0).
    pub fn new(user_id: &str, record_id: u16, description: &str, data: &[u8]) -> Result<Self> {
        let len = u16::try_from(data.len())
            .map_err(|_| Error::invalid("VLR", format!("payload of {} bytes", data.len())))?;
        let mut bytes = vec![0u8; VLR_HEADER];
        put_fixed(&mut bytes[2..18], user_id);
        bytes[18..20].copy_from_slice(&record_id.to_le_bytes());
        bytes[20..22].copy_from_slice(&len.to_le_bytes());
        put_fixed(&mut bytes[22..54], description);
        bytes.extend_from_slice(data);
        Ok(Vlr { bytes })
    }

    /// The user id (up to the first NUL).
    pub fn user_id(&self) -> String {
        fixed_str(&self.bytes[2..18])
    }

    /// The record id.
    pub fn record_id(&self) -> u16 {
        rd_u16(&self.bytes, 18)
    }

    /// The payload.
    pub fn data(&self) -> &[u8] {
        &self.bytes[VLR_HEADER..]
    }

    fn is(&self, user: &str, record: u16) -> bool {
        self.record_id() == record && self.user_id() == user
    }
}

fn put_fixed(dst: &mut [u8], s: &str) {
    let b = s.as_bytes();
    let n = b.len().min(dst.len());
    dst[..n].copy_from_slice(&b[..n]);
}

/// One EVLR: its 60-byte header and where its payload sits in the input (payloads can be
/// large, e.g. waveform data, so they are streamed at write time, never held in memory).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Evlr {
    /// Offset of the EVLR header in the input file.
    pub file_offset: u64,
    /// The header bytes, exactly as in the file.
    pub header: [u8; EVLR_HEADER],
    /// Payload length (bytes).
    pub data_len: u64,
}

impl Evlr {
    /// The user id.
    pub fn user_id(&self) -> String {
        fixed_str(&self.header[2..18])
    }
    /// The record id.
    pub fn record_id(&self) -> u16 {
        rd_u16(&self.header, 18)
    }
    /// Total bytes (header + payload).
    pub fn len(&self) -> u64 {
        EVLR_HEADER as u64 + self.data_len
    }
    /// Whether the record is header-only.
    pub fn is_empty(&self) -> bool {
        self.data_len == 0
    }
}

/// Everything about an input LAS/LAZ file except its point records, read and validated.
#[derive(Clone, Debug)]
pub struct LasLayout {
    /// The file.
    pub path: PathBuf,
    /// Its size in bytes.
    pub file_len: u64,
    /// The public header block, `header_size` bytes as in the file (incl. any user padding).
    pub header: Vec<u8>,
    /// (major, minor).
    pub version: (u8, u8),
    /// Base point format 0–10 (compression bits removed).
    pub format: u8,
    /// Whether the points are LASzip-compressed.
    pub compressed: bool,
    /// Bytes per record (format length + extra bytes).
    pub record_len: u16,
    /// Number of point records.
    pub n_points: u64,
    /// Coordinate scale per axis (metres per integer step for survey data).
    pub scale: [f64; 3],
    /// Coordinate offset per axis.
    pub offset: [f64; 3],
    /// Offset of the first point record (or of the LAZ chunk-table pointer).
    pub offset_to_points: u64,
    /// The VLRs in file order (the LASzip VLR included, for compressed input).
    pub vlrs: Vec<Vlr>,
    /// Bytes between the last VLR and the point data (kept verbatim; e.g. LAS 1.0's 0xDDCC).
    pub vlr_padding: Vec<u8>,
    /// The EVLRs (LAS 1.4 list, or LAS 1.3's waveform data packet record).
    pub evlrs: Vec<Evlr>,
    /// LAZ: whether the chunk-parallel decoder may read this file. It needs a chunk table,
    /// and it sizes buffers from that table and from the LASzip VLR's chunk size, so it is
    /// used only when those are bounded by the file (otherwise the sequential decoder runs,
    /// which sizes nothing from them).
    pub laz_parallel: bool,
}

/// The most bytes one decoded LAZ chunk may take for the chunk-parallel decoder (it buffers
/// `chunk_size × record_len` for a file's last fixed-size chunk): 64 MiB, i.e. 1M points of
/// 67 bytes, 20× the usual 50,000-point chunks.
const MAX_PARALLEL_CHUNK_BYTES: u64 = 64 << 20;

fn malformed(path: &Path, reason: impl Into<String>) -> Error {
    Error::malformed(path, "LAS", reason)
}

impl LasLayout {
    /// Reads and validates the header, VLRs and EVLR directory of `path`.
    ///
    /// Errors (one line each): not a LAS file, unsupported version or point format, header
    /// fields that contradict each other or the file size, and truncated files (an
    /// uncompressed file shorter than its point records, a LAZ file whose chunk table lies
    /// past the end).
    pub fn open(path: &Path) -> Result<Self> {
        let mut f = File::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = f.metadata().map_err(|e| Error::io(path, e))?.len();
        let m = |r: String| malformed(path, r);
        if file_len < 227 {
            return Err(m(format!(
                "truncated header: the file has {file_len} bytes, a LAS header needs at least 227"
            )));
        }
        let mut head = vec![0u8; 227];
        f.read_exact(&mut head).map_err(|e| Error::io(path, e))?;
        if &head[0..4] != b"LASF" {
            return Err(m(format!(
                "bad file signature {:?} (expected \"LASF\")",
                String::from_utf8_lossy(&head[0..4])
            )));
        }
        let version = (head[off::VERSION_MAJOR], head[off::VERSION_MINOR]);
        if version.0 != 1 || version.1 > 4 {
            return Err(m(format!(
                "unsupported LAS version {}.{} (supported: 1.0–1.4)",
                version.0, version.1
            )));
        }
        let min_header = match version.1 {
            0..=2 => 227,
            3 => 235,
            _ => 375,
        };
        let header_size = rd_u16(&head, off::HEADER_SIZE) as u64;
        if header_size < min_header || header_size > file_len {
            return Err(m(format!(
                "header size {header_size} is invalid for LAS {}.{} (needs ≥ {min_header}, file has {file_len} bytes)",
                version.0, version.1
            )));
        }
        let mut header = head;
        header.resize(header_size as usize, 0);
        f.read_exact(&mut header[227..])
            .map_err(|e| Error::io(path, e))?;

        let offset_to_points = rd_u32(&header, off::OFFSET_TO_POINTS) as u64;
        if offset_to_points < header_size {
            return Err(m(format!(
                "offset to point data {offset_to_points} lies inside the {header_size}-byte header"
            )));
        }
        if offset_to_points > file_len {
            return Err(m(format!(
                "truncated, or a corrupt offset to point data: the points should start at byte {offset_to_points} but the file ends at {file_len}"
            )));
        }
        let raw_format = header[off::FORMAT];
        let compressed = raw_format & 0x80 != 0;
        let format = raw_format & 0x3F;
        if format > 10 {
            return Err(m(format!(
                "unsupported point format {format} (supported: 0–10)"
            )));
        }
        if format >= 6 && version.1 < 4 {
            tracing::warn!(
                "{}: point format {format} in a LAS 1.{} file (needs 1.4); reading anyway",
                path.display(),
                version.1
            );
        }
        let record_len = rd_u16(&header, off::RECORD_LEN);
        if record_len < FORMAT_LEN[format as usize] {
            return Err(m(format!(
                "point record length {record_len} is shorter than point format {format}'s {} bytes",
                FORMAT_LEN[format as usize]
            )));
        }
        let legacy = rd_u32(&header, off::LEGACY_COUNT) as u64;
        let n_points = if version.1 >= 4 {
            let n64 = rd_u64(&header, off::COUNT_64);
            if n64 == 0 { legacy } else { n64 }
        } else {
            legacy
        };
        let scale = [
            rd_f64(&header, off::SCALE),
            rd_f64(&header, off::SCALE + 8),
            rd_f64(&header, off::SCALE + 16),
        ];
        let offset = [
            rd_f64(&header, off::OFFSET),
            rd_f64(&header, off::OFFSET + 8),
            rd_f64(&header, off::OFFSET + 16),
        ];
        if scale.iter().any(|s| !s.is_finite() || *s <= 0.0)
            || offset.iter().any(|o| !o.is_finite())
        {
            return Err(m(format!(
                "coordinate scale {scale:?} / offset {offset:?} must be finite with positive scales"
            )));
        }

        // VLRs: between the header and the point data.
        let n_vlrs = rd_u32(&header, off::NUM_VLRS) as u64;
        let mut vlrs = Vec::new();
        let mut pos = header_size;
        for k in 0..n_vlrs {
            if pos + VLR_HEADER as u64 > offset_to_points {
                return Err(m(format!(
                    "VLR {k} of {n_vlrs} starts at byte {pos}, past the start of point data ({offset_to_points})"
                )));
            }
            let mut bytes = vec![0u8; VLR_HEADER];
            f.read_exact(&mut bytes).map_err(|e| Error::io(path, e))?;
            let len = rd_u16(&bytes, 20) as u64;
            if pos + VLR_HEADER as u64 + len > offset_to_points {
                return Err(m(format!(
                    "VLR {k} ({} {}) of {len} bytes runs past the start of point data ({offset_to_points})",
                    fixed_str(&bytes[2..18]),
                    rd_u16(&bytes, 18)
                )));
            }
            bytes.resize(VLR_HEADER + len as usize, 0);
            f.read_exact(&mut bytes[VLR_HEADER..])
                .map_err(|e| Error::io(path, e))?;
            pos += VLR_HEADER as u64 + len;
            vlrs.push(Vlr { bytes });
        }
        let mut vlr_padding =
            zeroed((offset_to_points - pos) as usize, "VLR padding").map_err(m)?;
        f.read_exact(&mut vlr_padding)
            .map_err(|e| Error::io(path, e))?;

        let mut layout = LasLayout {
            path: path.to_path_buf(),
            file_len,
            header,
            version,
            format,
            compressed,
            record_len,
            n_points,
            scale,
            offset,
            offset_to_points,
            vlrs,
            vlr_padding,
            evlrs: Vec::new(),
            laz_parallel: false,
        };
        layout.laz_parallel = layout.check_point_data(&mut f)?;
        layout.evlrs = layout.read_evlrs(&mut f)?;
        Ok(layout)
    }

    /// The LASzip VLR's data (compressed input).
    pub fn laszip_vlr(&self) -> Option<&[u8]> {
        self.vlrs
            .iter()
            .find(|v| v.is(LASZIP_USER_ID, LASZIP_RECORD_ID))
            .map(Vlr::data)
    }

    /// End of the uncompressed point records (LAS only).
    fn end_of_points(&self) -> u64 {
        self.offset_to_points + self.n_points * self.record_len as u64
    }

    /// Checks that the point data fits the file; for LAZ, returns whether the chunk-parallel
    /// decoder may read it ([`LasLayout::laz_parallel`]).
    fn check_point_data(&self, f: &mut File) -> Result<bool> {
        let path = &self.path;
        if !self.compressed {
            let need = self.n_points.checked_mul(self.record_len as u64);
            match need {
                Some(need) if self.offset_to_points + need <= self.file_len => Ok(false),
                _ => Err(malformed(
                    path,
                    format!(
                        "truncated: the header announces {} points of {} bytes after byte {}, but the file ends at {}",
                        self.n_points, self.record_len, self.offset_to_points, self.file_len
                    ),
                )),
            }
        } else {
            let Some(laszip) = self
                .vlrs
                .iter()
                .find(|v| v.is(LASZIP_USER_ID, LASZIP_RECORD_ID))
            else {
                return Err(malformed(
                    path,
                    "compressed point format bit set but no LASzip VLR",
                ));
            };
            // An empty file may stop after the VLRs; if it has a chunk table, the decoder
            // still reads it (a 1.2 header whose legacy count is 0 included), so check it.
            if self.n_points == 0 && self.offset_to_points + 8 > self.file_len {
                return Ok(false);
            }
            if self.offset_to_points + 8 > self.file_len {
                return Err(malformed(
                    path,
                    "truncated: no compressed point data after the VLRs",
                ));
            }
            f.seek(SeekFrom::Start(self.offset_to_points))
                .map_err(|e| Error::io(path, e))?;
            let mut b = [0u8; 8];
            f.read_exact(&mut b).map_err(|e| Error::io(path, e))?;
            // Where the decoder will look for the chunk table (laz's rule): this offset if it
            // points past itself; otherwise (-1: the writer could not seek back) the last 8
            // bytes of the file; otherwise there is none and the chunks are scanned.
            let start = self.offset_to_points as i64;
            let mut table = i64::from_le_bytes(b);
            if table <= start {
                f.seek(SeekFrom::End(-8))
                    .and_then(|_| f.read_exact(&mut b))
                    .map_err(|e| Error::io(path, e))?;
                table = i64::from_le_bytes(b);
                if table <= start {
                    table = 0;
                }
            }
            if table > 0 && table as u64 + 8 > self.file_len {
                return Err(malformed(
                    path,
                    format!(
                        "truncated LAZ: the chunk table should be at byte {table} but the file ends at {}",
                        self.file_len
                    ),
                ));
            }
            let vlr = laz::LazVlr::from_buffer(laszip.data())
                .map_err(|e| malformed(path, format!("bad LASzip VLR: {e}")))?;
            let parallel = if table > 0 {
                self.check_chunk_count(f, table as u64, laszip.data())?;
                self.check_chunk_table(f, table as u64, &vlr)?
            } else {
                false
            };
            let end = if table > 0 {
                table as u64
            } else {
                self.file_len
            };
            self.check_layer_sizes(f, &vlr, end)?;
            Ok(parallel)
        }
    }

    /// The chunk table's entries (its count already checked): byte counts within the point
    /// data, variable point counts within the file's points. Returns whether the parallel
    /// decoder's buffers stay bounded ([`MAX_PARALLEL_CHUNK_BYTES`]).
    fn check_chunk_table(&self, f: &mut File, table: u64, vlr: &laz::LazVlr) -> Result<bool> {
        let path = &self.path;
        let bad = |r: String| malformed(path, format!("corrupt LAZ chunk table: {r}"));
        f.seek(SeekFrom::Start(self.offset_to_points))
            .map_err(|e| Error::io(path, e))?;
        let entries = laz::laszip::ChunkTable::read_from(&mut *f, vlr)
            .map_err(|e| bad(format!("unreadable ({e})")))?;
        let entries = entries.as_ref();
        let data_bytes = table - (self.offset_to_points + 8);
        let bytes: u64 = entries
            .iter()
            .map(|e| e.byte_count)
            .fold(0, u64::saturating_add);
        if bytes > data_bytes {
            return Err(bad(format!(
                "its chunks add up to {bytes} bytes, but the point data has {data_bytes}"
            )));
        }
        let record = u64::from(self.record_len);
        if vlr.uses_variable_size_chunks() {
            let points: u64 = entries
                .iter()
                .map(|e| e.point_count)
                .fold(0, u64::saturating_add);
            if points > self.n_points {
                return Err(bad(format!(
                    "its chunks add up to {points} points, but the header has {}",
                    self.n_points
                )));
            }
            Ok(true)
        } else {
            Ok(u64::from(vlr.chunk_size()) * record <= MAX_PARALLEL_CHUNK_BYTES)
        }
    }

    /// Layered LAZ (point formats 6–10, item versions 3 and 4): every chunk starts with its
    /// first point raw, the chunk's point count and one byte size per layer, and the decoder
    /// sizes a buffer from each layer size before reading it. So walk the chunks (each one's
    /// header says where the next begins) and refuse layer sizes that run past `end` (the
    /// chunk table, or the end of the file): a 5 KB file claiming a 4 GiB layer would abort
    /// the process inside the decoder.
    fn check_layer_sizes(&self, f: &mut File, vlr: &laz::LazVlr, end: u64) -> Result<()> {
        let path = &self.path;
        let bad = |r: String| malformed(path, format!("corrupt LAZ chunk: {r}"));
        let mut raw = 0u64;
        let mut layers = 0u64;
        // The bytes the decoder reads raw for each item's first point and its layer count,
        // by item type (the VLR's own item sizes are not what the decoder goes by).
        for item in vlr.items() {
            use laz::LazItemType as T;
            let (bytes, n) = match item.item_type() {
                T::Point14 => (30, 9),
                T::RGB14 => (6, 1),
                T::RGBNIR14 => (8, 2),
                T::WavePacket14 => (29, 1),
                T::Byte14(n) => (u64::from(n), u64::from(n)),
                // Items of LAS ≤ 1.3 are not layered: nothing is sized from the data.
                _ => return Ok(()),
            };
            raw += bytes;
            layers += n;
        }
        let mut at = self.offset_to_points + 8;
        if self.n_points == 0 {
            return Ok(());
        }
        // The item list alone (up to 65,535 bytes of VLR) can declare ~7·10⁸ layers: check
        // that chunk 0's header fits before sizing a buffer from it.
        let head = layers.saturating_mul(4).saturating_add(4);
        if at.saturating_add(raw).saturating_add(head) > end {
            return Err(bad(format!(
                "chunk 0's header needs {raw} raw bytes and {layers} layer sizes from byte {at}, past byte {end}"
            )));
        }
        let mut points = 0u64;
        let mut sizes = zeroed(head as usize, "LAZ layer sizes").map_err(bad)?;
        let mut chunk = 0u64;
        while points < self.n_points {
            let head_end = at + raw + sizes.len() as u64;
            if head_end > end {
                return Err(bad(format!(
                    "chunk {chunk}'s header (bytes {at}..{head_end}) runs past byte {end}"
                )));
            }
            f.seek(SeekFrom::Start(at + raw))
                .and_then(|_| f.read_exact(&mut sizes))
                .map_err(|e| Error::io(path, e))?;
            let count = u32::from_le_bytes([sizes[0], sizes[1], sizes[2], sizes[3]]);
            let body: u64 = sizes[4..]
                .chunks_exact(4)
                .map(|b| u64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
                .sum();
            if count == 0 || head_end + body > end {
                return Err(bad(format!(
                    "chunk {chunk} at byte {at} claims {count} points in {body} bytes of layers, \
                     but only {} bytes are left",
                    end - head_end
                )));
            }
            points += u64::from(count);
            at = head_end + body;
            chunk += 1;
        }
        Ok(())
    }

    /// The chunk table's chunk count must be one the file can hold: at most one chunk per
    /// point, per byte of compressed data, and (fixed-size chunks, the LASzip VLR's
    /// `chunk_size`) one more than the points need. The decoder allocates an entry per chunk
    /// before reading them, so a lying count (0xFFFFFFFF: 64 GiB) would otherwise abort.
    fn check_chunk_count(&self, f: &mut File, table: u64, laszip: &[u8]) -> Result<()> {
        let path = &self.path;
        f.seek(SeekFrom::Start(table))
            .map_err(|e| Error::io(path, e))?;
        let mut b = [0u8; 8];
        f.read_exact(&mut b).map_err(|e| Error::io(path, e))?;
        let count = u64::from(u32::from_le_bytes([b[4], b[5], b[6], b[7]]));
        let data_bytes = table.saturating_sub(self.offset_to_points + 8);
        let mut most = self.n_points.min(data_bytes);
        if laszip.len() >= 16 {
            let chunk_size = u32::from_le_bytes([laszip[12], laszip[13], laszip[14], laszip[15]]);
            if chunk_size != u32::MAX && chunk_size > 0 {
                most = most.min(self.n_points.div_ceil(u64::from(chunk_size)) + 1);
            }
        }
        // No points: an empty table, or one empty chunk.
        let (least, most) = if self.n_points == 0 {
            (0, 1)
        } else {
            (1, most)
        };
        if count < least || count > most {
            return Err(malformed(
                path,
                format!(
                    "corrupt LAZ chunk table: it claims {count} chunks for {} points in {data_bytes} bytes of point data (at most {most} possible)",
                    self.n_points
                ),
            ));
        }
        Ok(())
    }

    fn read_evlrs(&self, f: &mut File) -> Result<Vec<Evlr>> {
        let path = &self.path;
        let (start, count) = if self.version.1 >= 4 {
            (
                rd_u64(&self.header, off::EVLR_START),
                rd_u32(&self.header, off::NUM_EVLRS) as u64,
            )
        } else if self.version.1 == 3 {
            let w = rd_u64(&self.header, off::WAVEFORM_START);
            (w, u64::from(w != 0))
        } else {
            (0, 0)
        };
        if count == 0 {
            return Ok(Vec::new());
        }
        if !self.compressed && start < self.end_of_points() {
            return Err(malformed(
                path,
                format!(
                    "first EVLR at byte {start} overlaps the point records (they end at {})",
                    self.end_of_points()
                ),
            ));
        }
        let mut out = Vec::new();
        let mut pos = start;
        for k in 0..count {
            if pos + EVLR_HEADER as u64 > self.file_len {
                return Err(malformed(
                    path,
                    format!(
                        "truncated: EVLR {k} of {count} should start at byte {pos} but the file ends at {}",
                        self.file_len
                    ),
                ));
            }
            f.seek(SeekFrom::Start(pos))
                .map_err(|e| Error::io(path, e))?;
            let mut header = [0u8; EVLR_HEADER];
            f.read_exact(&mut header).map_err(|e| Error::io(path, e))?;
            let data_len = rd_u64(&header, 20);
            let end = pos
                .checked_add(EVLR_HEADER as u64)
                .and_then(|p| p.checked_add(data_len));
            match end {
                Some(end) if end <= self.file_len => {}
                _ => {
                    return Err(malformed(
                        path,
                        format!(
                            "truncated: EVLR {k} ({} {}) of {data_len} bytes at byte {pos} runs past the end ({})",
                            fixed_str(&header[2..18]),
                            rd_u16(&header, 18),
                            self.file_len
                        ),
                    ));
                }
            }
            out.push(Evlr {
                file_offset: pos,
                header,
                data_len,
            });
            pos += EVLR_HEADER as u64 + data_len;
        }
        Ok(out)
    }

    /// Extra bytes per record beyond the standard format.
    pub fn extra_bytes(&self) -> u16 {
        self.record_len - FORMAT_LEN[self.format as usize]
    }

    /// Raw integer → file coordinate relative to the offset (metres for survey data).
    #[inline]
    pub fn rel(&self, raw: [i32; 3]) -> [f64; 3] {
        [
            raw[0] as f64 * self.scale[0],
            raw[1] as f64 * self.scale[1],
            raw[2] as f64 * self.scale[2],
        ]
    }

    /// Raw integer → absolute file coordinate (`raw × scale + offset`).
    #[inline]
    pub fn absolute(&self, raw: [i32; 3]) -> [f64; 3] {
        let r = self.rel(raw);
        [
            r[0] + self.offset[0],
            r[1] + self.offset[1],
            r[2] + self.offset[2],
        ]
    }

    /// Absolute file coordinate → the nearest raw integer, `None` outside the i32 range.
    #[inline]
    pub fn raw_of(&self, p: [f64; 3]) -> Option<[i32; 3]> {
        let mut raw = [0i32; 3];
        for a in 0..3 {
            let v = ((p[a] - self.offset[a]) / self.scale[a]).round();
            if !(v >= i32::MIN as f64 && v <= i32::MAX as f64) {
                return None;
            }
            raw[a] = v as i32;
        }
        Some(raw)
    }

    /// The header's bounds (absolute file coordinates), `(min, max)`; as the file claims them.
    pub fn header_bounds(&self) -> ([f64; 3], [f64; 3]) {
        let b = |k: usize| rd_f64(&self.header, off::BOUNDS + 8 * k);
        ([b(1), b(3), b(5)], [b(0), b(2), b(4)])
    }

    /// The Extra Bytes VLR (or EVLR index) if present.
    fn extra_bytes_vlr(&self) -> Option<usize> {
        self.vlrs
            .iter()
            .position(|v| v.is(EXTRA_BYTES_USER_ID, EXTRA_BYTES_RECORD_ID))
    }
}

/// What the output file looks like next to its input.
#[derive(Clone, Debug)]
pub struct OutputLayout {
    /// Header bytes with the layout fields patched; bounds and EVLR offsets are filled by
    /// [`OutputLayout::finish_header`].
    pub header: Vec<u8>,
    /// VLRs in output order (LASzip VLR last when compressed).
    pub vlrs: Vec<Vlr>,
    /// Bytes kept between the VLRs and the point data.
    pub vlr_padding: Vec<u8>,
    /// Output record length.
    pub record_len: u16,
    /// Whether the output is LAZ.
    pub compressed: bool,
    /// The LASzip VLR used for compression.
    pub laz_vlr: Option<laz::LazVlr>,
    /// The input's EVLRs that are written after the points, in order.
    pub evlrs: Vec<Evlr>,
    /// COPC records (VLRs and EVLRs of user `copc`) left out: the output is re-chunked in
    /// input order, so its COPC hierarchy would point at stale offsets; it is plain LAS/LAZ.
    pub dropped_copc: usize,
}

/// A per-record integer attribute read from raw records: a standard field or an Extra Bytes
/// dimension (its raw stored value; a descriptor's scale and offset are not applied).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecordField {
    /// Byte offset in the record.
    pub offset: usize,
    /// Stored type: Extra Bytes data types 1–10 (1 u8 … 10 f64).
    pub data_type: u8,
    /// Bits kept after shifting right by `shift` (a bit field), all bits when 0.
    pub mask: u8,
    pub shift: u8,
}

impl RecordField {
    /// The value of one record (floats rounded to the nearest integer; saturating).
    #[inline]
    pub fn read(&self, rec: &[u8]) -> i64 {
        let b = &rec[self.offset..];
        let le = |n: usize| {
            let mut a = [0u8; 8];
            a[..n].copy_from_slice(&b[..n]);
            u64::from_le_bytes(a)
        };
        match self.data_type {
            1 if self.mask != 0 => ((b[0] >> self.shift) & self.mask) as i64,
            1 => b[0] as i64,
            2 => b[0] as i8 as i64,
            3 => le(2) as u16 as i64,
            4 => le(2) as u16 as i16 as i64,
            5 => le(4) as u32 as i64,
            6 => le(4) as u32 as i32 as i64,
            7 => le(8).min(i64::MAX as u64) as i64,
            8 => le(8) as i64,
            9 => f32::from_bits(le(4) as u32).round() as i64,
            _ => f64::from_bits(le(8)).round() as i64,
        }
    }
}

/// Byte offset of the point source ID (formats 0–5: 18, formats 6–10: 20).
pub fn point_source_offset(format: u8) -> usize {
    if format <= 5 { 18 } else { 20 }
}

/// A record's point source ID (the flight line, pass or sweep it came from).
pub fn point_source_id(format: u8, record: &[u8]) -> u16 {
    let o = point_source_offset(format);
    u16::from_le_bytes([record[o], record[o + 1]])
}

impl LasLayout {
    /// The per-record field `name`: `user_data`, `point_source_id`, `scanner_channel`
    /// (formats 6–10), or an Extra Bytes dimension of that name (case-insensitive; integer
    /// or float types, single values). A clear error names the dimensions the file has.
    pub fn record_field(&self, name: &str) -> Result<RecordField> {
        let std = |offset, data_type| RecordField {
            offset,
            data_type,
            mask: 0,
            shift: 0,
        };
        match name {
            "user_data" => return Ok(std(17, 1)),
            "point_source_id" => return Ok(std(point_source_offset(self.format), 3)),
            "scanner_channel" if self.format >= 6 => {
                return Ok(RecordField {
                    offset: 15,
                    data_type: 1,
                    mask: 0x3,
                    shift: 4,
                });
            }
            "scanner_channel" => {
                return Err(Error::invalid(
                    "--laser-field",
                    format!(
                        "{}: point format {} has no scanner channel (formats 6-10 do)",
                        self.path.display(),
                        self.format
                    ),
                ));
            }
            _ => {}
        }
        let mut names = Vec::new();
        if let Some(v) = self.extra_bytes_vlr() {
            let mut offset = FORMAT_LEN[self.format as usize] as usize;
            for d in self.vlrs[v].data().chunks_exact(EXTRA_BYTES_DESCRIPTOR) {
                let here = fixed_str(&d[4..36]);
                let size = descriptor_size(d);
                if here.eq_ignore_ascii_case(name) {
                    if !(1..=10).contains(&d[2]) {
                        return Err(Error::invalid(
                            "--laser-field",
                            format!(
                                "{}: extra dimension {here:?} has data type {}, not a single number",
                                self.path.display(),
                                d[2]
                            ),
                        ));
                    }
                    if offset + size > self.record_len as usize {
                        return Err(malformed(
                            &self.path,
                            format!("extra dimension {here:?} lies past the record's end"),
                        ));
                    }
                    return Ok(std(offset, d[2]));
                }
                names.push(here);
                offset += size;
            }
        }
        Err(Error::invalid(
            "--laser-field",
            format!(
                "{}: no field {name:?}; it has user_data, point_source_id{}{}",
                self.path.display(),
                if self.format >= 6 {
                    ", scanner_channel"
                } else {
                    ""
                },
                if names.is_empty() {
                    " and no extra dimensions".to_string()
                } else {
                    format!(" and the extra dimensions {}", names.join(", "))
                }
            ),
        ))
    }
}

/// Name of the added displacement dimension (Extra Bytes descriptor).
pub const DISPLACEMENT_NAME: &str = "gpcd_displacement";

/// A 192-byte Extra Bytes descriptor for one f32 value (data type 9) named `name`.
pub fn f32_descriptor(name: &str, description: &str) -> [u8; EXTRA_BYTES_DESCRIPTOR] {
    let mut d = [0u8; EXTRA_BYTES_DESCRIPTOR];
    d[2] = 9; // data_type: float
    d[3] = 0; // options: no no_data/min/max/scale/offset
    put_fixed(&mut d[4..36], name);
    put_fixed(&mut d[160..192], description);
    d
}

/// A descriptor for `n` undocumented bytes (data type 0, options = byte count), used to
/// describe extra bytes the input carried without a descriptor, so offsets stay right.
fn undocumented_descriptor(n: u8) -> [u8; EXTRA_BYTES_DESCRIPTOR] {
    let mut d = [0u8; EXTRA_BYTES_DESCRIPTOR];
    d[2] = 0;
    d[3] = n;
    put_fixed(&mut d[4..36], "undocumented");
    d
}

/// Bytes per value of Extra Bytes data types 1–10 (and their deprecated 2/3-vectors 11–30).
fn descriptor_size(d: &[u8]) -> usize {
    const SIZES: [usize; 11] = [0, 1, 1, 2, 2, 4, 4, 8, 8, 4, 8];
    match d[2] {
        0 => d[3] as usize,
        t @ 1..=10 => SIZES[t as usize],
        t @ 11..=20 => 2 * SIZES[(t - 10) as usize],
        t @ 21..=30 => 3 * SIZES[(t - 20) as usize],
        _ => 0,
    }
}

impl OutputLayout {
    /// Plans the output: compression on or off, an optional f32 displacement dimension, and
    /// the LASzip VLR (`laszip`: the input's, when its chunks are copied with their chunking;
    /// `None`: a fresh one for the point format, LASzip's default chunks).
    pub fn plan(
        input: &LasLayout,
        compressed: bool,
        displacement_field: bool,
        laszip: Option<&[u8]>,
    ) -> Result<Self> {
        let add = if displacement_field { 4u16 } else { 0 };
        let record_len = input
            .record_len
            .checked_add(add)
            .ok_or_else(|| Error::invalid("record length", "too long to add a dimension"))?;
        let copc = |user: String| user == COPC_USER_ID;
        let mut vlrs: Vec<Vlr> = input
            .vlrs
            .iter()
            .filter(|v| !v.is(LASZIP_USER_ID, LASZIP_RECORD_ID) && !copc(v.user_id()))
            .cloned()
            .collect();
        let evlrs: Vec<Evlr> = input
            .evlrs
            .iter()
            .filter(|e| !copc(e.user_id()))
            .cloned()
            .collect();
        let dropped_copc = input.vlrs.iter().filter(|v| copc(v.user_id())).count()
            + (input.evlrs.len() - evlrs.len());
        if displacement_field {
            if input.extra_bytes_vlr().is_none()
                && input.evlrs.iter().any(|e| {
                    e.record_id() == EXTRA_BYTES_RECORD_ID && e.user_id() == EXTRA_BYTES_USER_ID
                })
            {
                return Err(Error::invalid(
                    "--displacement-field",
                    "the input describes its extra bytes in an EVLR; adding a dimension there is not supported",
                ));
            }
            let desc = f32_descriptor(DISPLACEMENT_NAME, "gpcd denoise displacement length (m)");
            let existing = input.extra_bytes_vlr().map(|i| input.vlrs[i].clone());
            let mut data = existing
                .as_ref()
                .map(|v| v.data().to_vec())
                .unwrap_or_default();
            data.truncate(data.len() / EXTRA_BYTES_DESCRIPTOR * EXTRA_BYTES_DESCRIPTOR);
            let described: usize = data
                .chunks(EXTRA_BYTES_DESCRIPTOR)
                .map(descriptor_size)
                .sum();
            let mut gap = (input.extra_bytes() as usize).saturating_sub(described);
            while gap > 0 {
                let n = gap.min(255);
                data.extend_from_slice(&undocumented_descriptor(n as u8));
                gap -= n;
            }
            data.extend_from_slice(&desc);
            let description = existing
                .as_ref()
                .map(|v| fixed_str(&v.bytes[22..54]))
                .unwrap_or_else(|| "Extra Bytes".to_string());
            let vlr = Vlr::new(
                EXTRA_BYTES_USER_ID,
                EXTRA_BYTES_RECORD_ID,
                &description,
                &data,
            )?;
            match vlrs
                .iter()
                .position(|v| v.is(EXTRA_BYTES_USER_ID, EXTRA_BYTES_RECORD_ID))
            {
                Some(i) => vlrs[i] = vlr,
                None => vlrs.push(vlr),
            }
        }
        let laz_vlr = if compressed {
            let (v, data) = match laszip {
                Some(data) => (
                    laz::LazVlr::from_buffer(data)
                        .map_err(|e| Error::invalid("LASzip VLR", e.to_string()))?,
                    data.to_vec(),
                ),
                None => {
                    let extra = record_len - FORMAT_LEN[input.format as usize];
                    let v = laz::LazVlrBuilder::default()
                        .with_point_format(input.format, extra)
                        .map_err(|e| Error::invalid("LAZ point format", e.to_string()))?
                        .build();
                    let mut data = Vec::new();
                    v.write_to(&mut data).map_err(Error::IoPlain)?;
                    (v, data)
                }
            };
            vlrs.push(Vlr::new(
                LASZIP_USER_ID,
                LASZIP_RECORD_ID,
                "https://laszip.org",
                &data,
            )?);
            Some(v)
        } else {
            None
        };
        let mut header = input.header.clone();
        let vlr_bytes: usize = vlrs.iter().map(|v| v.bytes.len()).sum();
        let offset_to_points = header.len() + vlr_bytes + input.vlr_padding.len();
        let offset_to_points = u32::try_from(offset_to_points)
            .map_err(|_| Error::invalid("VLRs", "offset to point data exceeds 4 GiB"))?;
        header[off::OFFSET_TO_POINTS..off::OFFSET_TO_POINTS + 4]
            .copy_from_slice(&offset_to_points.to_le_bytes());
        header[off::NUM_VLRS..off::NUM_VLRS + 4]
            .copy_from_slice(&(vlrs.len() as u32).to_le_bytes());
        header[off::FORMAT] = input.format | if compressed { 0x80 } else { 0 };
        header[off::RECORD_LEN..off::RECORD_LEN + 2].copy_from_slice(&record_len.to_le_bytes());
        Ok(OutputLayout {
            header,
            vlrs,
            vlr_padding: input.vlr_padding.clone(),
            record_len,
            compressed,
            laz_vlr,
            evlrs,
            dropped_copc,
        })
    }

    /// The header with final bounds (file coordinates, offset included), EVLR positions and,
    /// when points were left out, their counts (`counts`; `None` keeps the input's).
    ///
    /// `evlr_start` is where the first EVLR was written; the LAS 1.3/1.4 waveform-data pointer
    /// is moved with its EVLR when it pointed at one, and kept otherwise (external `.wdp`).
    /// Legacy (32-bit) counts stay 0 where the input left them 0 (LAS 1.4 point formats 6–10).
    pub fn finish_header(
        &self,
        input: &LasLayout,
        bounds: Option<([f64; 3], [f64; 3])>,
        evlr_start: u64,
        counts: Option<&PointCounts>,
    ) -> Vec<u8> {
        let mut h = self.header.clone();
        if let Some(c) = counts {
            let legacy = rd_u32(&h, off::LEGACY_COUNT) != 0 && c.total <= u32::MAX as u64;
            let put32 = |h: &mut Vec<u8>, o: usize, v: u64| {
                h[o..o + 4].copy_from_slice(&(if legacy { v as u32 } else { 0 }).to_le_bytes());
            };
            put32(&mut h, off::LEGACY_COUNT, c.total);
            for r in 0..5 {
                put32(&mut h, off::LEGACY_BY_RETURN + 4 * r, c.by_return[r]);
            }
            if input.version.1 >= 4 && h.len() >= off::BY_RETURN_64 + 15 * 8 {
                h[off::COUNT_64..off::COUNT_64 + 8].copy_from_slice(&c.total.to_le_bytes());
                for r in 0..15 {
                    let o = off::BY_RETURN_64 + 8 * r;
                    h[o..o + 8].copy_from_slice(&c.by_return[r].to_le_bytes());
                }
            }
        }
        let (lo, hi) = bounds.unwrap_or(([0.0; 3], [0.0; 3]));
        // A bound that still encloses the points and is within one quantisation step of the
        // input's (writers round bounds outward to the grid) keeps the input's bytes, so a
        // run that moves nothing reproduces the header exactly.
        let mut put = |o: usize, v: f64, outward: f64, step: f64| {
            let old = rd_f64(&h, o);
            let slack = (old - v) * outward;
            let tol = 1e-9 * v.abs().max(1.0);
            if !(slack >= -tol && slack <= step + tol) {
                h[o..o + 8].copy_from_slice(&v.to_le_bytes());
            }
        };
        for a in 0..3 {
            let o = off::BOUNDS + 16 * a;
            put(o, hi[a], 1.0, input.scale[a]);
            put(o + 8, lo[a], -1.0, input.scale[a]);
        }
        let mut new_pos = Vec::with_capacity(self.evlrs.len());
        let mut p = evlr_start;
        for e in &self.evlrs {
            new_pos.push(p);
            p += e.len();
        }
        if input.version.1 >= 3 {
            let w = rd_u64(&h, off::WAVEFORM_START);
            if let Some(k) = self.evlrs.iter().position(|e| e.file_offset == w) {
                h[off::WAVEFORM_START..off::WAVEFORM_START + 8]
                    .copy_from_slice(&new_pos[k].to_le_bytes());
            }
        }
        if input.version.1 >= 4 {
            let s = if self.evlrs.is_empty() { 0 } else { evlr_start };
            if !self.evlrs.is_empty() || rd_u64(&h, off::EVLR_START) != 0 {
                h[off::EVLR_START..off::EVLR_START + 8].copy_from_slice(&s.to_le_bytes());
            }
            h[off::NUM_EVLRS..off::NUM_EVLRS + 4]
                .copy_from_slice(&(self.evlrs.len() as u32).to_le_bytes());
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn withheld_flag_per_format_family() {
        let mut r = vec![0u8; 28];
        r[15] = 0b0010_0010; // synthetic flag, class 2
        assert!(!withheld(1, &r));
        set_withheld(1, &mut r);
        assert_eq!(r[15], 0b1010_0010);
        assert!(withheld(1, &r) && classification(1, &r) == 2);
        let mut r = vec![0u8; 30];
        r[15] = 0b0001_0001; // channel 1, synthetic
        r[16] = 6;
        set_withheld(6, &mut r);
        assert_eq!((r[15], r[16]), (0b0001_0101, 6));
        assert!(withheld(6, &r));
    }

    #[test]
    fn classification_bits_per_format_family() {
        // Format 1: byte 15 = flags (bits 5-7) | class (bits 0-4).
        let mut r = vec![0u8; 28];
        r[15] = 0b1010_0010; // withheld + synthetic flags, class 2
        assert_eq!(classification(1, &r), 2);
        set_classification(1, &mut r, 7);
        assert_eq!(r[15], 0b1010_0111);
        assert_eq!(classification(1, &r), 7);
        // Format 6: byte 16 is the class, byte 15 holds flags/channel and is untouched.
        let mut r = vec![0u8; 30];
        r[15] = 0xAB;
        r[16] = 200;
        assert_eq!(classification(6, &r), 200);
        set_classification(6, &mut r, 7);
        assert_eq!((r[15], r[16]), (0xAB, 7));
    }

    #[test]
    fn descriptor_layout_and_sizes() {
        let d = f32_descriptor("abc", "desc");
        assert_eq!(d.len(), 192);
        assert_eq!(d[2], 9);
        assert_eq!(&d[4..7], b"abc");
        assert_eq!(d[7], 0);
        assert_eq!(&d[160..164], b"desc");
        assert_eq!(descriptor_size(&d), 4);
        assert_eq!(descriptor_size(&undocumented_descriptor(7)), 7);
        let mut v3 = [0u8; 192];
        v3[2] = 30; // deprecated 3 x double
        assert_eq!(descriptor_size(&v3), 24);
    }

    #[test]
    fn xyz_roundtrip() {
        let mut r = vec![0u8; 20];
        set_xyz_raw(&mut r, [-5, i32::MAX, 123_456]);
        assert_eq!(xyz_raw(&r), [-5, i32::MAX, 123_456]);
    }
}
