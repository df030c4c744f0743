//! [`WireEncoding`] names a stream's payload format (and its transport content type);
//! [`FrameCodec`] is that format's behaviour as a value, chosen once per stream (daemon config,
//! replayer) so that decoding, encoding and what travels beside a payload never branch on the
//! encoding again.

use super::ros2::{Attachment, POINTCLOUD2_TYPE, TopicKey};
use super::{Frame, native, ros2};
use crate::error::{Error, Result};

/// The payload encoding of a stream's frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WireEncoding {
    /// gpcd's native frame encoding ([`native`]); keys are zenoh keys.
    Native,
    /// ROS 2 `sensor_msgs/PointCloud2` as CDR ([`ros2`]), as rmw_zenoh carries it; keys are
    /// ROS topic names.
    Ros2,
}

impl WireEncoding {
    /// Every encoding, for listings and tests.
    pub const ALL: [WireEncoding; 2] = [WireEncoding::Native, WireEncoding::Ros2];

    /// `native` / `ros2` (config and command-line spelling).
    pub fn name(self) -> &'static str {
        match self {
            WireEncoding::Native => "native",
            WireEncoding::Ros2 => "ros2",
        }
    }

    /// The transport content type, `mime[;schema]` (zenoh's `Encoding` parses this form).
    pub fn content_type(self) -> &'static str {
        match self {
            WireEncoding::Native => "application/octet-stream;gpcd/native-frame-v1",
            WireEncoding::Ros2 => "application/cdr",
        }
    }

    /// The codec of this encoding.
    pub fn codec(self) -> &'static dyn FrameCodec {
        match self {
            WireEncoding::Native => &NativeCodec,
            WireEncoding::Ros2 => &Ros2Codec,
        }
    }
}

impl std::str::FromStr for WireEncoding {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        WireEncoding::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| Error::invalid("encoding", format!("{s:?} is not native or ros2")))
    }
}

/// One payload as it arrived: the key it came on and what travelled beside it.
#[derive(Clone, Copy, Debug)]
pub struct Received<'a> {
    /// The transport key (zenoh key expression) the payload arrived on.
    pub key: &'a str,
    /// The payload bytes.
    pub payload: &'a [u8],
    /// The transport attachment, if any (rmw_zenoh: sequence number, timestamp, GID).
    pub attachment: Option<&'a [u8]>,
}

/// What a publisher stamps on an outgoing payload beside the frame itself.
#[derive(Clone, Copy, Debug)]
pub struct Outgoing {
    /// The publisher's message count (1 for its first message).
    pub seq: i64,
    /// Source timestamp, nanoseconds since the Unix epoch.
    pub stamp_ns: i64,
    /// The publisher's 16-byte global id.
    pub gid: [u8; 16],
}

/// A wire format for frames: payload bytes ⇄ [`Frame`], and what it needs from the transport.
pub trait FrameCodec: Send + Sync {
    /// Checks the key a payload came on and decodes it; metadata carried beside the payload
    /// (the rmw_zenoh sequence number) refines the frame's.
    fn decode(&self, msg: &Received<'_>) -> Result<Frame>;

    /// The points (height × width) a payload declares, read from its header only: lets a
    /// receiver refuse an oversized frame before decoding copies its data.
    fn declared_points(&self, payload: &[u8]) -> Result<u64>;

    /// Encodes one frame.
    fn encode(&self, frame: &Frame) -> Result<Vec<u8>>;

    /// Bytes to attach to an outgoing payload, if the format carries any.
    fn attachment(&self, _out: &Outgoing) -> Option<Vec<u8>> {
        None
    }

    /// The source and sequence number of a payload from its first bytes (`head`, at least
    /// the first 16 when the payload has them) and its attachment, without decoding it;
    /// `None` when the format or this payload carries none (sequence 0 counts as none). Lets
    /// a receiver count the frames lost before it, at arrival.
    fn source_seq(&self, head: &[u8], attachment: Option<&[u8]>) -> Option<SourceSeq>;
}

/// A payload's place in its publisher's sequence ([`FrameCodec::source_seq`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SourceSeq {
    /// The publisher (rmw_zenoh: its GID; native frames carry none: 0).
    pub source: u128,
    /// Its sequence number (from 1).
    pub seq: u64,
}

/// [`WireEncoding::Native`]: any zenoh key, no attachment.
pub struct NativeCodec;

impl FrameCodec for NativeCodec {
    fn decode(&self, msg: &Received<'_>) -> Result<Frame> {
        native::decode(msg.payload)
    }
    fn declared_points(&self, payload: &[u8]) -> Result<u64> {
        native::declared_points(payload)
    }
    fn encode(&self, frame: &Frame) -> Result<Vec<u8>> {
        Ok(native::encode(frame))
    }
    fn source_seq(&self, head: &[u8], _attachment: Option<&[u8]>) -> Option<SourceSeq> {
        let seq = native::peek_seq(head).filter(|&s| s > 0)?;
        Some(SourceSeq { source: 0, seq })
    }
}

/// [`WireEncoding::Ros2`]: `sensor_msgs/PointCloud2` in CDR on rmw_zenoh keys, with its
/// attachment.
pub struct Ros2Codec;

impl FrameCodec for Ros2Codec {
    fn decode(&self, msg: &Received<'_>) -> Result<Frame> {
        let key = TopicKey::parse(msg.key)?;
        if key.type_name != POINTCLOUD2_TYPE {
            return Err(Error::invalid(
                "frame",
                format!(
                    "type {:?} on {:?} is not PointCloud2",
                    key.type_name, msg.key
                ),
            ));
        }
        let mut f = ros2::decode(msg.payload)?;
        // rmw_zenoh's attachment carries the sequence number; a missing or foreign
        // attachment does not make the cloud itself unusable.
        if let Some(a) = msg.attachment
            && let Ok(a) = Attachment::decode(a)
        {
            f.seq = a.seq.max(0) as u64;
        }
        Ok(f)
    }
    fn declared_points(&self, payload: &[u8]) -> Result<u64> {
        ros2::declared_points(payload)
    }
    fn encode(&self, frame: &Frame) -> Result<Vec<u8>> {
        ros2::encode(frame)
    }
    fn source_seq(&self, _head: &[u8], attachment: Option<&[u8]>) -> Option<SourceSeq> {
        let a = Attachment::decode(attachment?).ok()?;
        (a.seq > 0).then(|| SourceSeq {
            source: u128::from_le_bytes(a.gid),
            seq: a.seq as u64,
        })
    }
    fn attachment(&self, out: &Outgoing) -> Option<Vec<u8>> {
        Some(
            Attachment {
                seq: out.seq,
                source_timestamp_ns: out.stamp_ns,
                gid: out.gid,
            }
            .encode()
            .to_vec(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_sequence_numbers_come_from_the_header_or_the_attachment() {
        let mut frame = super::super::tests::velodyne_like(8);
        frame.seq = 42;
        let bytes = native::encode(&frame);
        let native = WireEncoding::Native.codec();
        assert_eq!(
            native.source_seq(&bytes[..16], None),
            Some(SourceSeq { source: 0, seq: 42 })
        );
        assert_eq!(native.source_seq(&bytes[..15], None), None, "too short");
        assert_eq!(native.source_seq(b"NOTAFRAME_______", None), None);
        frame.seq = 0;
        assert_eq!(native.source_seq(&native::encode(&frame)[..16], None), None);
        let ros = WireEncoding::Ros2.codec();
        let att = Attachment {
            seq: 7,
            source_timestamp_ns: 1,
            gid: [3; 16],
        }
        .encode();
        assert_eq!(
            ros.source_seq(&[], Some(&att)),
            Some(SourceSeq {
                source: u128::from_le_bytes([3; 16]),
                seq: 7
            })
        );
        assert_eq!(ros.source_seq(&bytes[..16], None), None);
        assert_eq!(ros.source_seq(&[], Some(&att[..20])), None, "malformed");
    }

    #[test]
    fn each_codec_round_trips_a_frame_and_parses_its_name() {
        let frame = super::super::tests::velodyne_like(8);
        let key = TopicKey::pointcloud2(0, "/points").unwrap().key_expr();
        for enc in WireEncoding::ALL {
            let c = enc.codec();
            let payload = c.encode(&frame).unwrap();
            let back = c
                .decode(&Received {
                    key: &key,
                    payload: &payload,
                    attachment: None,
                })
                .unwrap();
            assert_eq!(back.xyz().unwrap(), frame.xyz().unwrap(), "{enc:?}");
            assert_eq!(back.data, frame.data, "{enc:?}");
            assert_eq!(enc.name().parse::<WireEncoding>().unwrap(), enc);
            // The size from the header alone, also when the point data is cut off.
            let n = frame.height as u64 * frame.width as u64;
            assert_eq!(c.declared_points(&payload).unwrap(), n, "{enc:?}");
            assert_eq!(c.declared_points(&payload[..60]).unwrap(), n, "{enc:?}");
            assert!(c.declared_points(&payload[..10]).is_err(), "{enc:?}");
        }
        assert!("cdr".parse::<WireEncoding>().is_err());
    }

    #[test]
    fn ros2_codec_checks_the_type_and_takes_the_attachment_seq() {
        let c = WireEncoding::Ros2.codec();
        let frame = super::super::tests::velodyne_like(4);
        let payload = c.encode(&frame).unwrap();
        let key = TopicKey::pointcloud2(0, "/points").unwrap().key_expr();
        let att = c
            .attachment(&Outgoing {
                seq: 41,
                stamp_ns: 7,
                gid: [3; 16],
            })
            .unwrap();
        let f = c
            .decode(&Received {
                key: &key,
                payload: &payload,
                attachment: Some(&att),
            })
            .unwrap();
        assert_eq!(f.seq, 41);
        // A foreign attachment keeps the payload's own seq (ROS 2 headers carry none: 0).
        let f = c
            .decode(&Received {
                key: &key,
                payload: &payload,
                attachment: Some(b"xx"),
            })
            .unwrap();
        assert_eq!(f.seq, 0);
        let wrong = key.replace("PointCloud2", "Image");
        let e = c
            .decode(&Received {
                key: &wrong,
                payload: &payload,
                attachment: None,
            })
            .unwrap_err();
        assert!(e.to_string().contains("not PointCloud2"), "{e}");
        assert!(
            WireEncoding::Native
                .codec()
                .attachment(&Outgoing {
                    seq: 1,
                    stamp_ns: 0,
                    gid: [0; 16]
                })
                .is_none()
        );
    }
}
