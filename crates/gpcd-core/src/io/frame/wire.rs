//! [`WireEncoding`]: which codec a stream's payloads use, chosen once per stream (daemon
//! config, replayer) so that decode and encode never branch on it again.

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
    /// `native` / `ros2` (config and command-line spelling).
    pub fn name(self) -> &'static str {
        match self {
            WireEncoding::Native => "native",
            WireEncoding::Ros2 => "ros2",
        }
    }

    /// Decodes one payload.
    pub fn decode(self, bytes: &[u8]) -> Result<Frame> {
        match self {
            WireEncoding::Native => native::decode(bytes),
            WireEncoding::Ros2 => ros2::decode(bytes),
        }
    }

    /// Encodes one frame.
    pub fn encode(self, frame: &Frame) -> Result<Vec<u8>> {
        match self {
            WireEncoding::Native => Ok(native::encode(frame)),
            WireEncoding::Ros2 => ros2::encode(frame),
        }
    }
}

impl std::str::FromStr for WireEncoding {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "native" => Ok(WireEncoding::Native),
            "ros2" => Ok(WireEncoding::Ros2),
            o => Err(Error::invalid(
                "encoding",
                format!("{o:?} is not native or ros2"),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_encoding_round_trips_a_frame_and_parses_its_name() {
        let frame = super::super::tests::velodyne_like(8);
        for enc in [WireEncoding::Native, WireEncoding::Ros2] {
            let back = enc.decode(&enc.encode(&frame).unwrap()).unwrap();
            assert_eq!(back.xyz().unwrap(), frame.xyz().unwrap(), "{enc:?}");
            assert_eq!(back.data, frame.data, "{enc:?}");
            assert_eq!(enc.name().parse::<WireEncoding>().unwrap(), enc);
        }
        assert!("cdr".parse::<WireEncoding>().is_err());
    }
}
