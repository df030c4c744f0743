//! Classification-only rewrites of LAZ 1.4 layered chunks.
//!
//! LASzip's layered compression (point formats 6–10, item version 3) stores a chunk as its
//! first record verbatim, the chunk's point count, one byte count per layer, then the layers:
//! each attribute (X/Y with returns and scanner channel, Z, classification, flags, intensity,
//! …, RGB, extra bytes) is an arithmetic-coded stream of its own. A clean that changes only
//! classifications (the survey default) therefore needs only the classification layer coded
//! again: [`LayeredItems::relabel_chunk`] copies every other layer's bytes and codes the new
//! classes with LASzip's models for that layer (one model per scanner channel and context:
//! the channel's previous class and whether the point is a single return). The chunk it
//! writes is the one a full re-compression of the relabelled records writes, byte for byte,
//! and costs a small part of one: no other attribute is decoded or coded again.

use crate::format::LasLayout;
use laz::encoders::ArithmeticEncoder;
use laz::models::{ArithmeticModel, ArithmeticModelBuilder};
use laz::{LazItemType, LazVlr};
use std::io::{Cursor, Seek, SeekFrom};

/// Byte of the return number (low 4 bits) and number of returns (high 4 bits) in a point
/// format 6–10 record.
pub const RETURNS_BYTE: usize = 14;
/// Byte of the classification flags (low 4 bits) and scanner channel (bits 4–5).
pub const FLAGS_BYTE: usize = 15;
/// Byte of the classification ([`crate::format::class_offset`] of formats 6–10).
pub const CLASS_BYTE: usize = crate::format::class_offset(6);

/// Layers of the point format 6–10 base item (LASzip `POINT14`, version 3), in chunk order:
/// X/Y + returns + channel, Z, classification, flags, intensity, scan angle, user data,
/// point source ID, GPS time.
const POINT14_LAYERS: usize = 9;
/// Index of the classification layer among them.
const CLASS_LAYER: usize = 2;
/// LASzip's compressor type for layered chunks.
const LAYERED_CHUNKED: u16 = 3;

/// The per-point keys the classification layer's coding needs besides the class itself:
/// `[returns byte, flags byte, class]` of the record (bytes 14–16).
pub type ClassKey = [u8; 3];

/// The key of a point format 6–10 record.
pub fn class_key(record: &[u8]) -> ClassKey {
    [record[RETURNS_BYTE], record[FLAGS_BYTE], record[CLASS_BYTE]]
}

/// The item layout of a LAZ file whose chunks [`LayeredItems::relabel_chunk`] can rewrite.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LayeredItems {
    /// Bytes per record (the items' sizes summed).
    pub record_len: usize,
    /// Layers per chunk (9 for the base item, then 1 for RGB, 2 for RGB + NIR, one per
    /// extra byte).
    pub layers: usize,
}

/// Why a chunk could not be rewritten (a corrupt or inconsistent chunk).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ChunkError(String);

impl LayeredItems {
    /// The layout of a LASzip VLR, when it is layered (compressor type 3) with the base item
    /// `POINT14` version 3 first and then only `RGB14`, `RGBNIR14` or `BYTE14` version 3
    /// items (what LASzip and laz-rs write for point formats 6–8 with or without extra
    /// bytes); `None` otherwise (point formats 0–5, waveform items, version 4 items, …).
    pub fn of(laszip_vlr: &[u8]) -> Option<LayeredItems> {
        let compressor = u16::from_le_bytes([*laszip_vlr.first()?, *laszip_vlr.get(1)?]);
        if compressor != LAYERED_CHUNKED {
            return None;
        }
        let vlr = LazVlr::from_buffer(laszip_vlr).ok()?;
        let items = vlr.items();
        let first = items.first()?;
        if first.item_type() != LazItemType::Point14 || first.version() != 3 || first.size() != 30 {
            return None;
        }
        let mut layers = POINT14_LAYERS;
        let mut record_len = 30usize;
        for item in &items[1..] {
            if item.version() != 3 {
                return None;
            }
            layers += match item.item_type() {
                LazItemType::RGB14 if item.size() == 6 => 1,
                LazItemType::RGBNIR14 if item.size() == 8 => 2,
                LazItemType::Byte14(n) if n == item.size() && n > 0 => usize::from(n),
                _ => return None,
            };
            record_len += usize::from(item.size());
        }
        Some(LayeredItems { record_len, layers })
    }

    /// Rewrites one compressed chunk (`chunk`, its bytes as stored) whose points have the
    /// keys `keys` (decoded from it, in order) with the classes `classes` (one per point),
    /// appending the new chunk to `out`. Errors when the chunk's structure contradicts
    /// itself or `keys` (a count or layer sizes that do not fit).
    pub fn relabel_chunk(
        &self,
        chunk: &[u8],
        keys: &[ClassKey],
        classes: &[u8],
        out: &mut Vec<u8>,
    ) -> Result<(), ChunkError> {
        let bad = |what: String| Err(ChunkError(what));
        let n = keys.len();
        if classes.len() != n {
            return bad(format!("{} classes for {n} points", classes.len()));
        }
        let rl = self.record_len;
        let sizes_at = rl + 4;
        let data_at = sizes_at + 4 * self.layers;
        if n == 0 || chunk.len() < data_at {
            return bad(format!(
                "a chunk of {} bytes cannot hold {n} points",
                chunk.len()
            ));
        }
        let u32_at =
            |o: usize| u32::from_le_bytes([chunk[o], chunk[o + 1], chunk[o + 2], chunk[o + 3]]);
        let count = u32_at(rl) as usize;
        if count != n {
            return bad(format!("the chunk holds {count} points, {n} were decoded"));
        }
        let sizes: Vec<usize> = (0..self.layers)
            .map(|l| u32_at(sizes_at + 4 * l) as usize)
            .collect();
        let total: usize = sizes.iter().sum();
        if total > chunk.len() - data_at {
            return bad(format!(
                "layer sizes ({total} bytes) exceed the chunk ({} bytes after the sizes)",
                chunk.len() - data_at
            ));
        }
        let class_layer = code_classes(keys, classes);
        let class_start = data_at + sizes[0] + sizes[1];
        let class_end = class_start + sizes[CLASS_LAYER];
        out.reserve(chunk.len() + class_layer.len());
        let first = out.len();
        out.extend_from_slice(&chunk[..rl]);
        out[first + CLASS_BYTE] = classes[0];
        out.extend_from_slice(&(n as u32).to_le_bytes());
        for (l, s) in sizes.iter().enumerate() {
            let s = if l == CLASS_LAYER {
                class_layer.len()
            } else {
                *s
            };
            out.extend_from_slice(&(s as u32).to_le_bytes());
        }
        out.extend_from_slice(&chunk[data_at..class_start]);
        out.extend_from_slice(&class_layer);
        out.extend_from_slice(&chunk[class_end..data_at + total]);
        Ok(())
    }
}

/// A LAZ input whose chunks a write pass can relabel: its layered items, its LASzip VLR
/// (written unchanged: the chunks keep their points) and its chunks in file order.
#[derive(Clone, Debug)]
pub struct RelabelPlan {
    pub items: LayeredItems,
    /// The input's LASzip VLR data.
    pub laszip: Vec<u8>,
    /// The same, parsed.
    pub vlr: LazVlr,
    /// (points, bytes) of each chunk, in file order.
    pub chunks: Vec<(u64, u64)>,
    /// File offset of the first chunk (after the chunk-table pointer).
    pub data_start: u64,
}

impl RelabelPlan {
    /// The plan for `layout`, or `None` when its chunks cannot be relabelled one by one: not
    /// layered LAZ ([`LayeredItems::of`]), no chunk table the parallel decoder trusts
    /// ([`LasLayout::laz_parallel`]), chunk point counts that do not add up to the header's,
    /// or a chunk of more than `max_points` points (a pass holds one chunk's keys).
    pub fn of(layout: &LasLayout, max_points: u64) -> Option<RelabelPlan> {
        if !layout.compressed || !layout.laz_parallel || layout.n_points == 0 {
            return None;
        }
        let laszip = layout.laszip_vlr()?;
        let items = LayeredItems::of(laszip)?;
        if items.record_len != usize::from(layout.record_len) {
            return None;
        }
        let vlr = LazVlr::from_buffer(laszip).ok()?;
        let mut f = std::fs::File::open(&layout.path).ok()?;
        f.seek(SeekFrom::Start(layout.offset_to_points)).ok()?;
        let table = laz::laszip::ChunkTable::read_from(&mut f, &vlr).ok()?;
        let mut chunks: Vec<(u64, u64)> = table
            .as_ref()
            .iter()
            .map(|e| (e.point_count, e.byte_count))
            .collect();
        if !vlr.uses_variable_size_chunks() {
            // Fixed-size chunks: the table says nothing of the last chunk's points.
            let size = u64::from(vlr.chunk_size());
            let before = size.checked_mul(chunks.len().checked_sub(1)? as u64)?;
            let last = layout.n_points.checked_sub(before)?;
            if !(1..=size).contains(&last) {
                return None;
            }
            chunks.last_mut()?.0 = last;
        }
        let total = chunks.iter().try_fold(0u64, |s, c| s.checked_add(c.0))?;
        let fits = chunks.iter().all(|c| (1..=max_points).contains(&c.0));
        (total == layout.n_points && fits).then(|| RelabelPlan {
            items,
            laszip: laszip.to_vec(),
            vlr,
            chunks,
            data_start: layout.offset_to_points + 8,
        })
    }
}

/// The scanner channel (0–3) of a key.
fn channel(key: &ClassKey) -> usize {
    usize::from((key[1] >> 4) & 3)
}

/// The classification layer of a chunk as LASzip codes it: empty when no point's class
/// differs from its channel's previous one (the decoder then repeats the first point's).
fn code_classes(keys: &[ClassKey], classes: &[u8]) -> Vec<u8> {
    // Per channel: whether it has been seen, its last class, its models (64 contexts).
    let mut seen = [false; 4];
    let mut last = [0u8; 4];
    let mut models: [Vec<Option<ArithmeticModel>>; 4] = Default::default();
    let mut current = channel(&keys[0]);
    seen[current] = true;
    last[current] = classes[0];
    let mut changed = false;
    let mut encoder = ArithmeticEncoder::new(Cursor::new(Vec::new()));
    for (key, &class) in keys.iter().zip(classes).skip(1) {
        let ch = channel(key);
        if ch != current {
            // A channel seen for the first time starts from the previous channel's point.
            if !seen[ch] {
                seen[ch] = true;
                last[ch] = last[current];
            }
            current = ch;
        }
        let previous = last[current];
        changed |= class != previous;
        let r = key[0] & 0x0F;
        let n = key[0] >> 4;
        let single = r == 1 && r >= n;
        let context = (usize::from(previous & 0x1F) << 1) + usize::from(single);
        let slots = &mut models[current];
        if slots.is_empty() {
            slots.resize_with(64, || None);
        }
        let model = slots[context].get_or_insert_with(|| ArithmeticModelBuilder::new(256).build());
        // Writing to a Vec cannot fail.
        let _ = encoder.encode_symbol(model, u32::from(class));
        last[current] = class;
    }
    if !changed {
        return Vec::new();
    }
    let _ = encoder.done();
    encoder.into_inner().into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;
    use laz::laszip::ChunkTable;

    /// Records of point format `format` with `extra` extra bytes: runs of classes, returns
    /// and channels that change now and then, everything else random.
    fn records(n: usize, format: u8, extra: u16, seed: u64) -> Vec<u8> {
        let rl =
            30 + if format == 7 {
                6
            } else {
                8 * usize::from(format == 8)
            } + extra as usize;
        let mut s = seed;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        let mut out = vec![0u8; n * rl];
        let (mut class, mut channel, mut ret) = (2u8, 0u8, 0x11u8);
        for rec in out.chunks_exact_mut(rl) {
            for b in rec.iter_mut() {
                *b = next() as u8;
            }
            let r = next();
            if r % 29 == 0 {
                class = [1u8, 2, 2, 6, 18, 31][(r >> 8) as usize % 6];
            }
            if r % 13 == 0 {
                channel = (r >> 16) as u8 & 3;
            }
            if r % 5 == 0 {
                let n = 1 + (r >> 24) as u8 % 4;
                ret = (n << 4) | (1 + (r >> 28) as u8 % n);
            }
            rec[RETURNS_BYTE] = ret;
            rec[FLAGS_BYTE] = (rec[FLAGS_BYTE] & 0xCF) | (channel << 4);
            rec[CLASS_BYTE] = class;
        }
        out
    }

    /// Compresses `records` into chunks of `chunk` points: the LAZ point stream and its
    /// chunk table.
    fn compress(records: &[u8], vlr: &LazVlr) -> (Vec<u8>, ChunkTable) {
        let mut c = laz::LasZipCompressor::new(Cursor::new(Vec::new()), vlr.clone()).unwrap();
        c.compress_many(records).unwrap();
        c.done().unwrap();
        let bytes = c.into_inner().into_inner();
        let table = ChunkTable::read_from(Cursor::new(&bytes), vlr).unwrap();
        (bytes, table)
    }

    fn chunks<'a>(bytes: &'a [u8], table: &ChunkTable) -> Vec<&'a [u8]> {
        let mut at = 8usize;
        (0..table.len())
            .map(|i| {
                let len = table[i].byte_count as usize;
                let c = &bytes[at..at + len];
                at += len;
                c
            })
            .collect()
    }

    #[test]
    fn relabelled_chunks_equal_a_full_recompression() {
        for (format, extra) in [(6u8, 0u16), (7, 0), (7, 3), (8, 0)] {
            let vlr = laz::LazVlrBuilder::default()
                .with_point_format(format, extra)
                .unwrap()
                .with_fixed_chunk_size(3000)
                .build();
            let mut data = Vec::new();
            vlr.write_to(&mut data).unwrap();
            let items = LayeredItems::of(&data).expect("layered items");
            let rl = items.record_len;
            // Chunks long enough that LASzip's adaptive models update (a fresh model codes
            // the same bits whatever its context): 3,000 points, few classes.
            let n = 11_000;
            let old = records(n, format, extra, 7 + u64::from(format));
            assert_eq!(old.len(), n * rl);
            // New classes: a few points relabelled (as a cleaner does), a chunk whose classes
            // all become one value (its layer goes empty), one whose equal classes start to
            // differ.
            let mut new = old.clone();
            for (i, rec) in new.chunks_exact_mut(rl).enumerate() {
                if i % 97 == 3 || i % 211 == 0 {
                    rec[CLASS_BYTE] = 7;
                }
                if (3000..6000).contains(&i) {
                    rec[CLASS_BYTE] = 5;
                }
            }
            let mut flat = old.clone();
            for rec in flat.chunks_exact_mut(rl).skip(6000).take(3000) {
                rec[CLASS_BYTE] = 2;
            }
            for (before, after) in [(&old, &new), (&flat, &new), (&new, &flat)] {
                let (b_bytes, b_table) = compress(before, &vlr);
                let (a_bytes, a_table) = compress(after, &vlr);
                let (b_chunks, a_chunks) = (chunks(&b_bytes, &b_table), chunks(&a_bytes, &a_table));
                assert_eq!(b_chunks.len(), 4);
                for (c, (bc, ac)) in b_chunks.iter().zip(&a_chunks).enumerate() {
                    let span = c * 3000 * rl..((c + 1) * 3000).min(n) * rl;
                    let keys: Vec<ClassKey> = before[span.clone()]
                        .chunks_exact(rl)
                        .map(class_key)
                        .collect();
                    let classes: Vec<u8> = after[span]
                        .chunks_exact(rl)
                        .map(|r| r[CLASS_BYTE])
                        .collect();
                    let mut out = Vec::new();
                    items.relabel_chunk(bc, &keys, &classes, &mut out).unwrap();
                    assert_eq!(&out, ac, "format {format}+{extra}, chunk {c}");
                }
            }
        }
    }

    #[test]
    fn layouts_that_cannot_be_relabelled_are_refused() {
        for format in [0u8, 1, 3] {
            let vlr = laz::LazVlrBuilder::default()
                .with_point_format(format, 0)
                .unwrap()
                .build();
            let mut data = Vec::new();
            vlr.write_to(&mut data).unwrap();
            assert_eq!(LayeredItems::of(&data), None, "format {format}");
        }
        assert_eq!(LayeredItems::of(&[3, 0]), None);
        assert_eq!(LayeredItems::of(&[]), None);
    }

    #[test]
    fn inconsistent_chunks_are_errors() {
        let vlr = laz::LazVlrBuilder::default()
            .with_point_format(7, 0)
            .unwrap()
            .build();
        let mut data = Vec::new();
        vlr.write_to(&mut data).unwrap();
        let items = LayeredItems::of(&data).unwrap();
        let recs = records(100, 7, 0, 3);
        let (bytes, table) = compress(&recs, &vlr);
        let chunk = chunks(&bytes, &table)[0];
        let keys: Vec<ClassKey> = recs.chunks_exact(36).map(class_key).collect();
        let classes = vec![2u8; 100];
        let mut out = Vec::new();
        // Too few keys for the chunk's count, a truncated chunk, mismatched classes.
        assert!(
            items
                .relabel_chunk(chunk, &keys[..99], &classes[..99], &mut out)
                .is_err()
        );
        assert!(
            items
                .relabel_chunk(&chunk[..chunk.len() / 2], &keys, &classes, &mut out)
                .is_err()
        );
        assert!(
            items
                .relabel_chunk(&chunk[..40], &keys, &classes, &mut out)
                .is_err()
        );
        assert!(
            items
                .relabel_chunk(chunk, &keys, &classes[..5], &mut out)
                .is_err()
        );
        assert!(items.relabel_chunk(chunk, &[], &[], &mut out).is_err());
        assert!(out.is_empty());
        items
            .relabel_chunk(chunk, &keys, &classes, &mut out)
            .unwrap();
        assert!(!out.is_empty());
    }
}
