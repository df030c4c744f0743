//! ROS 2 `sensor_msgs/msg/PointCloud2` exactly as rmw_zenoh carries it: the CDR payload, the
//! zenoh key expression of a topic, and the per-sample attachment.
//!
//! ## Payload (CDR, XCDR1)
//! A 4-byte encapsulation header (`00 01 00 00` = little-endian CDR, `00 00 00 00` =
//! big-endian CDR; the last two bytes are options), then the message with natural alignment
//! **relative to the byte after the header**:
//!
//! | field | encoding |
//! |---|---|
//! | header.stamp.sec, .nanosec | i32, u32 |
//! | header.frame_id | string: u32 length including the NUL, bytes, NUL |
//! | height, width | u32, u32 (align 4) |
//! | fields | u32 count; each: name (string), offset u32 (align 4), datatype u8, count u32 (align 4) |
//! | is_bigendian | bool (u8) |
//! | point_step, row_step | u32, u32 (align 4) |
//! | data | u32 length (align 4), then the raw bytes |
//! | is_dense | bool (u8) |
//!
//! [`decode`] reads either byte order and copies `data` once into the [`Frame`]; [`encode`]
//! writes little-endian CDR with zero padding. Every length is checked against the bytes
//! left before anything is allocated, so truncated or absurd messages are errors, never
//! panics or huge allocations. `is_bigendian` describes the *point records* and is carried
//! as is (the records are never byte-swapped; [`Frame::xyz`] reads them in their own order).
//!
//! ## Key expression
//! `<domain>/<topic>/<dds type name>/<type hash>`, the topic without leading/trailing `/`
//! (inner `/` kept), e.g.
//! `0/points_raw/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_9198…b2b5` ([`TopicKey`]).
//!
//! ## Attachment
//! 33 bytes: `i64 LE` sequence number (from 1), `i64 LE` source timestamp (ns since the Unix
//! epoch), LEB128 length `0x10`, the 16-byte source GID ([`Attachment`]).

use super::{Datatype, Frame, MAX_DATA_BYTES, PointField};
use crate::error::{Error, Result};
use crate::io::alloc;

/// Encapsulation header of little-endian CDR (what this module writes).
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// DDS type name of `sensor_msgs/msg/PointCloud2` as it appears in rmw_zenoh key expressions.
pub const POINTCLOUD2_TYPE: &str = "sensor_msgs::msg::dds_::PointCloud2_";
/// RIHS01 type hash of `sensor_msgs/msg/PointCloud2` (ROS 2 ≥ Iron; check `ros2 topic info -v`).
/// Source: ros2/rcl `rcl/test/rcl/test_type_hash.cpp` (at 36b76680f64a), whose
/// `sensor_msgs__msg__PointCloud2__TYPE_HASH__copy` is "copied directly from generated code":
/// version 1, bytes `91 98 ca bf … 24 ba e2 b5`.
pub const POINTCLOUD2_TYPE_HASH: &str =
    "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5";
/// What Humble's rmw_zenoh puts in the type-hash slot.
pub const HUMBLE_TYPE_HASH: &str = "TypeHashNotSupported";
/// Size of an rmw_zenoh attachment in bytes.
pub const ATTACHMENT_LEN: usize = 33;

/// Most fields a decoded message may declare (real drivers use < 16).
const MAX_FIELDS: u32 = 1024;
/// Fewest bytes one serialised PointField can take (a zero-length name 4, offset 4,
/// datatype 1, padding 3, count 4), used to refuse absurd field counts before allocating.
const MIN_FIELD_BYTES: usize = 16;

// ---------------------------------------------------------------------------------------
// Payload
// ---------------------------------------------------------------------------------------

/// Serialises `frame` as a PointCloud2 CDR payload (little-endian, with the encapsulation
/// header). `frame.seq` is not part of the message (rmw_zenoh carries it in the
/// [`Attachment`]). Fails when the stamp does not fit `builtin_interfaces/Time` (i32 seconds)
/// or a length does not fit u32.
pub fn encode(frame: &Frame) -> Result<Vec<u8>> {
    let mut w = Writer {
        out: Vec::with_capacity(
            64 + frame.frame_id.len() + 24 * frame.fields.len() + frame.data.len(),
        ),
    };
    w.out.extend_from_slice(&CDR_LE_HEADER);
    let (sec, nanosec) = split_stamp(frame.stamp_ns)?;
    w.u32(sec as u32);
    w.u32(nanosec);
    w.string(&frame.frame_id)?;
    w.u32(frame.height);
    w.u32(frame.width);
    w.u32(len_u32(frame.fields.len(), "field count")?);
    for f in &frame.fields {
        w.string(&f.name)?;
        w.u32(f.offset);
        w.out.push(f.datatype as u8);
        w.u32(f.count);
    }
    w.out.push(u8::from(frame.is_bigendian));
    w.u32(frame.point_step);
    w.u32(frame.row_step);
    w.u32(len_u32(frame.data.len(), "data length")?);
    w.out.extend_from_slice(&frame.data);
    w.out.push(u8::from(frame.is_dense));
    Ok(w.out)
}

/// A PointCloud2 message up to its size: header, height and width.
struct Head {
    sec: i32,
    nanosec: u32,
    frame_id: String,
    height: u32,
    width: u32,
}

impl Head {
    /// Reads the encapsulation and the message up to `width`; returns the reader there.
    fn read(bytes: &[u8]) -> Result<(Reader<'_>, Head)> {
        if bytes.len() < 4 {
            return Err(Error::Frame(format!(
                "CDR payload of {} bytes has no encapsulation header",
                bytes.len()
            )));
        }
        let big = match (bytes[0], bytes[1]) {
            (0, 1) => false,
            (0, 0) => true,
            (a, b) => {
                return Err(Error::Frame(format!(
                    "unsupported CDR encapsulation {a:02x} {b:02x} (want 00 01 or 00 00)"
                )));
            }
        };
        let mut r = Reader {
            b: &bytes[4..],
            at: 0,
            big,
        };
        let sec = r.u32("header.stamp.sec")? as i32;
        let nanosec = r.u32("header.stamp.nanosec")?;
        if nanosec >= 1_000_000_000 {
            return Err(Error::Frame(format!(
                "header.stamp.nanosec {nanosec} is not below 1e9"
            )));
        }
        let frame_id = r.string("header.frame_id")?;
        let height = r.u32("height")?;
        let width = r.u32("width")?;
        Ok((
            r,
            Head {
                sec,
                nanosec,
                frame_id,
                height,
                width,
            },
        ))
    }
}

/// The number of points (height × width) a PointCloud2 CDR payload declares, read from its
/// header without decoding (or copying) the point data: for size caps applied before the copy.
pub fn declared_points(bytes: &[u8]) -> Result<u64> {
    let (_, h) = Head::read(bytes)?;
    Ok(h.height as u64 * h.width as u64)
}

/// Deserialises a PointCloud2 CDR payload (either byte order) into a validated [`Frame`]
/// (`seq` = 0: the sequence number travels in the [`Attachment`]). The point data is copied
/// once. Up to 3 trailing bytes (end-of-message alignment padding some writers add) are
/// accepted; anything longer is an error.
pub fn decode(bytes: &[u8]) -> Result<Frame> {
    let (mut r, head) = Head::read(bytes)?;
    let nf = r.u32("fields length")?;
    if nf > MAX_FIELDS || nf as usize > r.left() / MIN_FIELD_BYTES {
        return Err(Error::Frame(format!(
            "fields length {nf} is absurd for {} remaining bytes",
            r.left()
        )));
    }
    let mut fields = alloc::vec_for(nf as usize, "fields").map_err(Error::Frame)?;
    for _ in 0..nf {
        let name = r.string("field name")?;
        let offset = r.u32("field offset")?;
        let datatype = Datatype::from_code(r.u8("field datatype")?)?;
        let count = r.u32("field count")?;
        fields.push(PointField {
            name,
            offset,
            datatype,
            count,
        });
    }
    let is_bigendian = r.bool("is_bigendian")?;
    let point_step = r.u32("point_step")?;
    let row_step = r.u32("row_step")?;
    let dlen = r.u32("data length")? as u64;
    if dlen > MAX_DATA_BYTES {
        return Err(Error::Frame(format!(
            "data length {dlen} exceeds the limit {MAX_DATA_BYTES}"
        )));
    }
    let data = alloc::copy(r.take(dlen as usize, "data")?, "data").map_err(Error::Frame)?;
    let is_dense = r.bool("is_dense")?;
    if r.left() > 3 {
        return Err(Error::Frame(format!(
            "{} trailing bytes after the PointCloud2 message",
            r.left()
        )));
    }
    let f = Frame {
        seq: 0,
        stamp_ns: head.sec as i64 * 1_000_000_000 + head.nanosec as i64,
        frame_id: head.frame_id,
        height: head.height,
        width: head.width,
        fields,
        is_bigendian,
        point_step,
        row_step,
        data,
        is_dense,
    };
    f.validate()?;
    Ok(f)
}

/// `(sec, nanosec)` of a stamp in ns since the epoch (nanosec in `[0, 1e9)`).
fn split_stamp(stamp_ns: i64) -> Result<(i32, u32)> {
    let sec = stamp_ns.div_euclid(1_000_000_000);
    let nanosec = stamp_ns.rem_euclid(1_000_000_000) as u32;
    let sec = i32::try_from(sec).map_err(|_| {
        Error::Frame(format!(
            "stamp {stamp_ns} ns does not fit builtin_interfaces/Time (i32 seconds)"
        ))
    })?;
    Ok((sec, nanosec))
}

fn len_u32(n: usize, what: &str) -> Result<u32> {
    u32::try_from(n).map_err(|_| Error::Frame(format!("{what} {n} does not fit u32")))
}

/// Little-endian CDR writer; offsets are relative to the byte after the 4-byte header.
struct Writer {
    out: Vec<u8>,
}

impl Writer {
    fn align(&mut self, n: usize) {
        while !(self.out.len() - 4).is_multiple_of(n) {
            self.out.push(0);
        }
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.out.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) -> Result<()> {
        self.u32(len_u32(s.len() + 1, "string length")?);
        self.out.extend_from_slice(s.as_bytes());
        self.out.push(0);
        Ok(())
    }
}

/// CDR reader over the message body (after the header), either byte order.
struct Reader<'a> {
    b: &'a [u8],
    at: usize,
    big: bool,
}

impl<'a> Reader<'a> {
    fn left(&self) -> usize {
        self.b.len() - self.at
    }
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.left() < n {
            return Err(Error::Frame(format!(
                "truncated at byte {} reading {what} ({n} bytes needed, {} left)",
                self.at + 4,
                self.left()
            )));
        }
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn align(&mut self, n: usize, what: &str) -> Result<()> {
        let pad = (n - self.at % n) % n;
        self.take(pad, what).map(|_| ())
    }
    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }
    fn bool(&mut self, what: &str) -> Result<bool> {
        match self.u8(what)? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(Error::Frame(format!("{what} is {v}, not a bool"))),
        }
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        self.align(4, what)?;
        let s = self.take(4, what)?;
        let a = [s[0], s[1], s[2], s[3]];
        Ok(if self.big {
            u32::from_be_bytes(a)
        } else {
            u32::from_le_bytes(a)
        })
    }
    fn string(&mut self, what: &str) -> Result<String> {
        let n = self.u32(what)? as usize;
        if n == 0 {
            // Not valid CDR (the NUL is always counted) but harmless: an empty string.
            return Ok(String::new());
        }
        let s = self.take(n, what)?;
        let (body, nul) = s.split_at(n - 1);
        if nul != [0] {
            return Err(Error::Frame(format!("{what} is not NUL-terminated")));
        }
        String::from_utf8(body.to_vec()).map_err(|_| Error::Frame(format!("{what} is not UTF-8")))
    }
}

// ---------------------------------------------------------------------------------------
// Key expressions
// ---------------------------------------------------------------------------------------

/// An rmw_zenoh data key expression `<domain>/<topic>/<type>/<hash>`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TopicKey {
    /// ROS domain id (`ROS_DOMAIN_ID`, 0 by default).
    pub domain: u32,
    /// Topic without leading/trailing `/`, inner `/` kept (`lidar/points`).
    pub topic: String,
    /// DDS type name, e.g. [`POINTCLOUD2_TYPE`].
    pub type_name: String,
    /// Type hash, e.g. [`POINTCLOUD2_TYPE_HASH`] or [`HUMBLE_TYPE_HASH`].
    pub type_hash: String,
}

/// Strips leading/trailing `/` and checks that every chunk is a non-empty literal (no zenoh
/// wildcards or reserved characters).
fn normalize_chunks(s: &str, what: &str) -> Result<String> {
    let t = s.trim_matches('/');
    if t.is_empty() {
        return Err(Error::invalid(what, format!("{s:?} is empty")));
    }
    for chunk in t.split('/') {
        if chunk.is_empty() {
            return Err(Error::invalid(what, format!("{s:?} has an empty segment")));
        }
        if chunk.contains(['*', '$', '?', '#']) || chunk.starts_with('@') {
            return Err(Error::invalid(
                what,
                format!("{s:?} contains a zenoh wildcard or reserved character"),
            ));
        }
    }
    Ok(t.to_string())
}

impl TopicKey {
    /// The key of a PointCloud2 topic with the RIHS01 hash (Jazzy and later).
    /// `topic` may be given ROS-style (`/lidar/points`).
    pub fn pointcloud2(domain: u32, topic: &str) -> Result<TopicKey> {
        Ok(TopicKey {
            domain,
            topic: normalize_chunks(topic, "ROS topic")?,
            type_name: POINTCLOUD2_TYPE.into(),
            type_hash: POINTCLOUD2_TYPE_HASH.into(),
        })
    }

    /// The same key with another type hash (e.g. [`HUMBLE_TYPE_HASH`]).
    pub fn with_hash(mut self, hash: &str) -> TopicKey {
        self.type_hash = hash.to_string();
        self
    }

    /// The key expression to publish on.
    pub fn key_expr(&self) -> String {
        format!(
            "{}/{}/{}/{}",
            self.domain, self.topic, self.type_name, self.type_hash
        )
    }

    /// The key expression to subscribe with: this key's type exactly, any hash
    /// (`<domain>/<topic>/<type>/*`), so Humble and Jazzy publishers of the type are both
    /// accepted and samples of any other type on the same topic never reach the subscriber
    /// (where they could evict good frames from a latest-wins queue).
    pub fn subscribe_expr(&self) -> String {
        format!("{}/{}/{}/*", self.domain, self.topic, self.type_name)
    }

    /// Parses a concrete key expression (no wildcards) into its parts.
    pub fn parse(ke: &str) -> Result<TopicKey> {
        let chunks: Vec<&str> = ke.split('/').collect();
        if chunks.len() < 4 {
            return Err(Error::invalid(
                "rmw_zenoh key",
                format!("{ke:?} is not <domain>/<topic>/<type>/<hash>"),
            ));
        }
        let domain = chunks[0].parse::<u32>().map_err(|_| {
            Error::invalid(
                "rmw_zenoh key",
                format!("{ke:?}: domain {:?} is not a number", chunks[0]),
            )
        })?;
        let n = chunks.len();
        let topic = normalize_chunks(&chunks[1..n - 2].join("/"), "ROS topic")?;
        let type_name = normalize_chunks(chunks[n - 2], "DDS type name")?;
        let type_hash = normalize_chunks(chunks[n - 1], "type hash")?;
        Ok(TopicKey {
            domain,
            topic,
            type_name,
            type_hash,
        })
    }

    /// The ROS-style topic name (`/lidar/points`).
    pub fn ros_name(&self) -> String {
        format!("/{}", self.topic)
    }
}

// ---------------------------------------------------------------------------------------
// Attachment
// ---------------------------------------------------------------------------------------

/// rmw_zenoh's per-sample attachment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Attachment {
    /// Publisher sequence number (from 1).
    pub seq: i64,
    /// Source timestamp, ns since the Unix epoch.
    pub source_timestamp_ns: i64,
    /// Global id of the publishing entity.
    pub gid: [u8; 16],
}

impl Attachment {
    /// The 33-byte wire form: `i64 LE, i64 LE, 0x10, gid`.
    pub fn encode(&self) -> [u8; ATTACHMENT_LEN] {
        let mut out = [0u8; ATTACHMENT_LEN];
        out[..8].copy_from_slice(&self.seq.to_le_bytes());
        out[8..16].copy_from_slice(&self.source_timestamp_ns.to_le_bytes());
        out[16] = 16;
        out[17..].copy_from_slice(&self.gid);
        out
    }

    /// Parses the wire form; the GID length is read as LEB128 and must be 16, and nothing
    /// may follow the GID.
    pub fn decode(b: &[u8]) -> Result<Attachment> {
        let err = |m: String| Error::Frame(format!("rmw_zenoh attachment: {m}"));
        if b.len() < 17 {
            return Err(err(format!("{} bytes, need at least 17", b.len())));
        }
        let i64_at = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[i..i + 8]);
            i64::from_le_bytes(a)
        };
        let (seq, ts) = (i64_at(0), i64_at(8));
        let mut len: u64 = 0;
        let mut at = 16;
        for shift in (0..64).step_by(7) {
            let byte = *b
                .get(at)
                .ok_or_else(|| err("truncated GID length".into()))?;
            at += 1;
            len |= u64::from(byte & 0x7F) << shift;
            if byte & 0x80 == 0 {
                break;
            }
            if shift >= 63 {
                return Err(err("GID length LEB128 too long".into()));
            }
        }
        if len != 16 {
            return Err(err(format!("GID length {len}, want 16")));
        }
        if b.len() != at + 16 {
            return Err(err(format!(
                "{} bytes after the GID length, want 16",
                b.len() - at
            )));
        }
        let mut gid = [0u8; 16];
        gid.copy_from_slice(&b[at..]);
        Ok(Attachment {
            seq,
            source_timestamp_ns: ts,
            gid,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::frame::tests::velodyne_like;

    fn field(name: &str, offset: u32, datatype: Datatype) -> PointField {
        PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        }
    }

    /// Two points, fields x y z (FLOAT32) + ring (UINT16), point_step 16, frame "lidar".
    fn small() -> Frame {
        let mut data = Vec::new();
        for (p, ring) in [([1.0f32, 2.0, 3.0], 5u16), ([-1.0, 0.5, 0.25], 6)] {
            for c in p {
                data.extend_from_slice(&c.to_le_bytes());
            }
            data.extend_from_slice(&ring.to_le_bytes());
            data.extend_from_slice(&[0xEE, 0xEE]); // padding of the record
        }
        Frame {
            seq: 0,
            stamp_ns: 1_700_000_000 * 1_000_000_000 + 123,
            frame_id: "lidar".into(),
            height: 1,
            width: 2,
            fields: vec![
                field("x", 0, Datatype::F32),
                field("y", 4, Datatype::F32),
                field("z", 8, Datatype::F32),
                field("ring", 12, Datatype::U16),
            ],
            is_bigendian: false,
            point_step: 16,
            row_step: 32,
            data,
            is_dense: true,
        }
    }

    /// The message of [`small`], written out by hand from the layout table in
    /// shared/spec/rust-notes.md (offsets are relative to the byte after the header).
    fn small_golden() -> Vec<u8> {
        let mut g: Vec<u8> = vec![0x00, 0x01, 0x00, 0x00]; // CDR_LE encapsulation
        g.extend([0x00, 0xF1, 0x53, 0x65]); // sec 1_700_000_000 = 0x6553F100      @0
        g.extend([0x7B, 0x00, 0x00, 0x00]); // nanosec 123                          @4
        g.extend([0x06, 0x00, 0x00, 0x00]); // frame_id length 6 (incl. NUL)        @8
        g.extend(b"lidar\0"); //                                                  @12..18
        g.extend([0x00, 0x00]); // pad to 20
        g.extend([0x01, 0x00, 0x00, 0x00]); // height 1                             @20
        g.extend([0x02, 0x00, 0x00, 0x00]); // width 2                              @24
        g.extend([0x04, 0x00, 0x00, 0x00]); // 4 fields                             @28
        for (name, off, dt) in [(b"x", 0u8, 7u8), (b"y", 4, 7), (b"z", 8, 7)] {
            g.extend([0x02, 0x00, 0x00, 0x00]); // name length 2
            g.extend(name);
            g.push(0); // NUL
            g.extend([0x00, 0x00]); // pad to 4
            g.extend([off, 0x00, 0x00, 0x00]); // offset
            g.push(dt); // FLOAT32
            g.extend([0x00, 0x00, 0x00]); // pad to 4
            g.extend([0x01, 0x00, 0x00, 0x00]); // count 1
        } // each field is 20 bytes: @32, @52, @72
        g.extend([0x05, 0x00, 0x00, 0x00]); // "ring" length 5                      @92
        g.extend(b"ring\0"); //                                                   @96..101
        g.extend([0x00, 0x00, 0x00]); // pad to 104
        g.extend([0x0C, 0x00, 0x00, 0x00]); // offset 12                            @104
        g.push(0x04); // UINT16                                                     @108
        g.extend([0x00, 0x00, 0x00]); // pad to 112
        g.extend([0x01, 0x00, 0x00, 0x00]); // count 1                              @112
        g.push(0x00); // is_bigendian false                                         @116
        g.extend([0x00, 0x00, 0x00]); // pad to 120
        g.extend([0x10, 0x00, 0x00, 0x00]); // point_step 16                        @120
        g.extend([0x20, 0x00, 0x00, 0x00]); // row_step 32                          @124
        g.extend([0x20, 0x00, 0x00, 0x00]); // data length 32                       @128
        g.extend([0x00, 0x00, 0x80, 0x3F]); // x = 1.0                              @132
        g.extend([0x00, 0x00, 0x00, 0x40]); // y = 2.0
        g.extend([0x00, 0x00, 0x40, 0x40]); // z = 3.0
        g.extend([0x05, 0x00, 0xEE, 0xEE]); // ring 5, record padding
        g.extend([0x00, 0x00, 0x80, 0xBF]); // x = -1.0
        g.extend([0x00, 0x00, 0x00, 0x3F]); // y = 0.5
        g.extend([0x00, 0x00, 0x80, 0x3E]); // z = 0.25
        g.extend([0x06, 0x00, 0xEE, 0xEE]); // ring 6, record padding
        g.push(0x01); // is_dense true                                              @164
        g
    }

    #[test]
    fn golden_bytes_match_the_hand_computed_layout() {
        let g = small_golden();
        assert_eq!(g.len(), 4 + 165);
        assert_eq!(encode(&small()).unwrap(), g);
        assert_eq!(decode(&g).unwrap(), small());
    }

    #[test]
    fn roundtrip_is_byte_exact_for_organised_padded_nan_clouds() {
        let mut f = velodyne_like(64); // organised 2 × 32, point_step 32, row padding 8
        f.seq = 0;
        f.stamp_ns = -1_500_000_001; // negative stamps: sec -2, nanosec 499_999_999
        let nan = f32::NAN.to_le_bytes();
        f.data[0..4].copy_from_slice(&nan);
        f.is_dense = false;
        let b = encode(&f).unwrap();
        let g = decode(&b).unwrap();
        assert_eq!(g, f);
        assert_eq!(encode(&g).unwrap(), b);
        assert!(g.xyz().unwrap()[0][0].is_nan());
        assert_eq!(g.height, 2);
        // frame_id with odd lengths exercises every padding amount.
        for id in ["", "a", "ab", "abc", "abcd", "base_link/velodyne"] {
            let mut h = small();
            h.frame_id = id.into();
            let b = encode(&h).unwrap();
            assert_eq!(decode(&b).unwrap(), h, "frame_id {id:?}");
        }
    }

    #[test]
    fn big_endian_cdr_and_big_endian_records() {
        // A big-endian CDR message built by byte-swapping every u32 of the LE golden.
        let le = small_golden();
        let mut be = le.clone();
        be[1] = 0x00;
        // u32 positions (body offsets) from the golden layout.
        let mut u32_at = vec![0, 4, 8, 20, 24, 28];
        for k in 0..3 {
            u32_at.extend([32 + 20 * k, 32 + 20 * k + 8, 32 + 20 * k + 16]);
        }
        u32_at.extend([92, 104, 112, 120, 124, 128]);
        for o in u32_at {
            be[4 + o..4 + o + 4].reverse();
        }
        assert_eq!(decode(&be).unwrap(), small());

        // Big-endian point records are carried as they are and read in their own order.
        let mut f = small();
        f.is_bigendian = true;
        for i in 0..2 {
            for k in 0..3 {
                f.data[16 * i + 4 * k..16 * i + 4 * k + 4].reverse();
            }
        }
        let g = decode(&encode(&f).unwrap()).unwrap();
        assert_eq!(g.data, f.data);
        assert_eq!(g.xyz().unwrap(), vec![[1.0, 2.0, 3.0], [-1.0, 0.5, 0.25]]);
    }

    #[test]
    fn every_truncation_is_an_error_and_absurd_lengths_are_refused() {
        let g = small_golden();
        for cut in 0..g.len() {
            assert!(decode(&g[..cut]).is_err(), "cut at {cut}");
        }
        // Trailing alignment padding is tolerated, more is not.
        let mut p = g.clone();
        p.extend([0, 0, 0]);
        assert!(decode(&p).is_ok());
        p.push(0);
        assert!(decode(&p).is_err());
        // Absurd declared lengths: frame_id, field count, field name, data.
        for at in [8usize, 28, 32, 128] {
            let mut x = g.clone();
            x[4 + at..4 + at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
            let e = decode(&x).unwrap_err().to_string();
            assert!(
                e.contains("truncated") || e.contains("absurd") || e.contains("exceeds the limit"),
                "absurd length at {at}: {e}"
            );
        }
        // Bad encapsulation, non-bool flags, unknown datatype, bad nanosec.
        let corrupt = |at: usize, v: u8| {
            let mut x = g.clone();
            x[at] = v;
            decode(&x)
        };
        assert!(corrupt(0, 1).is_err());
        assert!(corrupt(1, 2).is_err());
        assert!(corrupt(4 + 116, 2).is_err());
        assert!(corrupt(4 + 164, 7).is_err());
        assert!(corrupt(4 + 52 + 12, 9).is_err());
        assert!(corrupt(4 + 7, 0x3C).is_err()); // nanosec 0x3C00007B > 1e9
        // Data length that disagrees with row_step × height.
        let mut f = small();
        f.data.truncate(16);
        assert!(decode(&encode(&f).unwrap()).is_err());
        // Flip every byte: never a panic.
        for i in 0..g.len() {
            let mut x = g.clone();
            x[i] ^= 0xFF;
            let _ = decode(&x);
        }
    }

    #[test]
    fn stamps_that_do_not_fit_are_refused() {
        let mut f = small();
        f.stamp_ns = i64::MAX;
        assert!(encode(&f).is_err());
        f.stamp_ns = i32::MIN as i64 * 1_000_000_000;
        assert_eq!(decode(&encode(&f).unwrap()).unwrap().stamp_ns, f.stamp_ns);
    }

    #[test]
    fn key_expressions_build_and_parse() {
        let k = TopicKey::pointcloud2(0, "/points_raw").unwrap();
        assert_eq!(
            k.key_expr(),
            "0/points_raw/sensor_msgs::msg::dds_::PointCloud2_/\
             RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
        );
        assert_eq!(
            k.subscribe_expr(),
            "0/points_raw/sensor_msgs::msg::dds_::PointCloud2_/*"
        );
        assert_eq!(TopicKey::parse(&k.key_expr()).unwrap(), k);
        let h = TopicKey::pointcloud2(42, "/robot1/lidar/points/")
            .unwrap()
            .with_hash(HUMBLE_TYPE_HASH);
        assert_eq!(
            h.key_expr(),
            "42/robot1/lidar/points/sensor_msgs::msg::dds_::PointCloud2_/TypeHashNotSupported"
        );
        let p = TopicKey::parse(&h.key_expr()).unwrap();
        assert_eq!(p.topic, "robot1/lidar/points");
        assert_eq!(p.ros_name(), "/robot1/lidar/points");
        assert_eq!(p.type_hash, HUMBLE_TYPE_HASH);
        for bad in ["", "/", "a//b", "lidar/*", "a/**", "@x"] {
            assert!(TopicKey::pointcloud2(0, bad).is_err(), "{bad:?}");
        }
        for bad in ["0/t/ty", "x/t/ty/h", "0//ty/h", "0/t/*/h"] {
            assert!(TopicKey::parse(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn attachment_is_33_bytes_and_roundtrips() {
        let a = Attachment {
            seq: 1,
            source_timestamp_ns: 1_700_000_000_000_000_001,
            gid: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 0xFF],
        };
        let b = a.encode();
        let mut want = vec![1, 0, 0, 0, 0, 0, 0, 0];
        want.extend(1_700_000_000_000_000_001i64.to_le_bytes());
        want.push(0x10);
        want.extend(a.gid);
        assert_eq!(b.to_vec(), want);
        assert_eq!(Attachment::decode(&b).unwrap(), a);
        for cut in 0..b.len() {
            assert!(Attachment::decode(&b[..cut]).is_err());
        }
        let mut long = b.to_vec();
        long.push(0);
        assert!(Attachment::decode(&long).is_err());
        let mut wrong = b;
        wrong[16] = 0x11;
        assert!(Attachment::decode(&wrong).is_err());
        // A (non-minimal) two-byte LEB128 encoding of 16 is still 16.
        let mut two = b[..16].to_vec();
        two.extend([0x90, 0x00]);
        two.extend(a.gid);
        assert_eq!(Attachment::decode(&two).unwrap(), a);
        let mut endless = b[..16].to_vec();
        endless.extend([0xFF; 20]);
        assert!(Attachment::decode(&endless).is_err());
    }
}
