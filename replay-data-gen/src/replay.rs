//! Replaying recorded frames over zenoh at sensor rate.
//!
//! A [`Replayer`] owns a publisher on a given [`zenoh::Session`] (so tests can run publisher
//! and subscriber sessions in one process) and publishes frames on an absolute schedule
//! (frame k at `t0 + k / rate`, so delays do not accumulate), `CongestionControl::Drop`,
//! `Priority::RealTime`, express. With `restamp`, each published frame gets the next sequence
//! number (1-based, continuing across loops) and the wall-clock publish time as its stamp.

use crate::error::{Error, Result};
use gpcd::io::frame::{Frame, native};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use zenoh::Wait;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::qos::{CongestionControl, Priority};

/// Payload encoding on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WireEncoding {
    /// gpcd's native frame encoding (`gpcd::io::frame::native`).
    Native,
    /// ROS 2 `sensor_msgs/PointCloud2` as CDR with the rmw_zenoh attachment.
    Ros2,
}

impl std::str::FromStr for WireEncoding {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "native" => Ok(WireEncoding::Native),
            "ros2" => Ok(WireEncoding::Ros2),
            o => Err(Error::config("encoding", format!("{o:?} is not native or ros2"))),
        }
    }
}

/// The zenoh encoding tag of native frames.
pub const NATIVE_ENCODING_SCHEMA: &str = "gpcd/native-frame-v1";

/// What to publish and how fast.
#[derive(Clone, Debug)]
pub struct ReplayConfig {
    /// Key expression to publish on.
    pub key: String,
    /// Frames per second (> 0).
    pub rate_hz: f64,
    /// Payload encoding.
    pub encoding: WireEncoding,
    /// Give every published frame the next sequence number and the publish time as its stamp.
    pub restamp: bool,
}

/// Counters of a replay.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ReplayStats {
    /// Frames published.
    pub published: u64,
    /// Frames published later than their slot by more than one period.
    pub late: u64,
    /// Bytes of payload published.
    pub bytes: u64,
}

/// A zenoh peer configuration for loopback use: mode peer, multicast scouting off, the given
/// listen and connect endpoints (e.g. `tcp/127.0.0.1:7447`).
pub fn peer_config(listen: &[String], connect: &[String]) -> Result<zenoh::Config> {
    let z = |e: Box<dyn std::error::Error + Send + Sync>| Error::Zenoh(e.to_string());
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#).map_err(z)?;
    c.insert_json5("scouting/multicast/enabled", "false").map_err(z)?;
    let list = |v: &[String]| {
        serde_json::to_string(v).map_err(|e| Error::config("endpoints", e.to_string()))
    };
    c.insert_json5("listen/endpoints", &list(listen)?).map_err(z)?;
    c.insert_json5("connect/endpoints", &list(connect)?).map_err(z)?;
    Ok(c)
}

fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Publishes frames on one key.
pub struct Replayer {
    publisher: zenoh::pubsub::Publisher<'static>,
    cfg: ReplayConfig,
    next_seq: u64,
}

impl Replayer {
    /// Declares the publisher on `session`.
    pub async fn new(session: &zenoh::Session, cfg: ReplayConfig) -> Result<Replayer> {
        if !(cfg.rate_hz > 0.0 && cfg.rate_hz.is_finite()) {
            return Err(Error::config("rate", format!("must be > 0, got {}", cfg.rate_hz)));
        }
        let key = zenoh::key_expr::KeyExpr::try_from(cfg.key.clone())
            .map_err(|e| Error::config(format!("key {:?}", cfg.key), e.to_string()))?;
        let encoding = match cfg.encoding {
            WireEncoding::Native => {
                Encoding::APPLICATION_OCTET_STREAM.with_schema(NATIVE_ENCODING_SCHEMA)
            }
            WireEncoding::Ros2 => Encoding::APPLICATION_CDR,
        };
        let publisher = session
            .declare_publisher(key)
            .encoding(encoding)
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::RealTime)
            .express(true)
            .await
            .map_err(|e| Error::Zenoh(e.to_string()))?;
        Ok(Replayer {
            publisher,
            cfg,
            next_seq: 1,
        })
    }

    /// Waits until at least one subscriber matches the key, up to `timeout`. Returns whether one did.
    pub async fn wait_for_subscriber(&self, timeout: Duration) -> Result<bool> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let m = self
                .publisher
                .matching_status()
                .await
                .map_err(|e| Error::Zenoh(e.to_string()))?;
            if m.matching() {
                return Ok(true);
            }
            if tokio::time::Instant::now() >= deadline {
                return Ok(false);
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// Encodes and publishes one frame now (restamped per the config); returns the sequence
    /// number it carried.
    pub async fn publish(&mut self, frame: &Frame) -> Result<u64> {
        let (payload, _) = self.encode(frame)?;
        let seq = self.publish_bytes(payload, frame).await?;
        Ok(seq)
    }

    fn encode(&mut self, frame: &Frame) -> Result<(Vec<u8>, u64)> {
        let mut f = std::borrow::Cow::Borrowed(frame);
        if self.cfg.restamp {
            let g = f.to_mut();
            g.seq = self.next_seq;
            g.stamp_ns = now_ns();
        }
        let seq = f.seq;
        let bytes = match self.cfg.encoding {
            WireEncoding::Native => native::encode(&f),
            WireEncoding::Ros2 => {
                return Err(Error::config(
                    "encoding ros2",
                    "the PointCloud2 CDR codec (gpcd::io::frame::ros2) has not landed yet; use --encoding native",
                ));
            }
        };
        Ok((bytes, seq))
    }

    async fn publish_bytes(&mut self, payload: Vec<u8>, frame: &Frame) -> Result<u64> {
        let seq = if self.cfg.restamp { self.next_seq } else { frame.seq };
        self.publisher
            .put(ZBytes::from(payload))
            .await
            .map_err(|e| Error::Zenoh(e.to_string()))?;
        self.next_seq += 1;
        Ok(seq)
    }

    /// Publishes `frames` in order at the configured rate, `loops` times (None = forever).
    pub async fn run(&mut self, frames: &[Frame], loops: Option<u64>) -> Result<ReplayStats> {
        if frames.is_empty() {
            return Err(Error::config("replay", "no frames to publish"));
        }
        let period = Duration::from_secs_f64(1.0 / self.cfg.rate_hz);
        let t0 = tokio::time::Instant::now();
        let mut stats = ReplayStats::default();
        let mut k: u64 = 0;
        let mut pass = 0u64;
        while loops.is_none_or(|n| pass < n) {
            for f in frames {
                let slot = t0 + period.mul_f64(k as f64);
                tokio::time::sleep_until(slot).await;
                if tokio::time::Instant::now() > slot + period {
                    stats.late += 1;
                }
                let (payload, _) = self.encode(f)?;
                stats.bytes += payload.len() as u64;
                self.publish_bytes(payload, f).await?;
                stats.published += 1;
                k += 1;
            }
            pass += 1;
            tracing::debug!(pass, published = stats.published, "replay pass done");
        }
        Ok(stats)
    }

    /// The publisher's key expression.
    pub fn key(&self) -> String {
        self.publisher.key_expr().to_string()
    }

    /// Undeclares the publisher.
    pub fn close(self) -> Result<()> {
        self.publisher
            .undeclare()
            .wait()
            .map_err(|e| Error::Zenoh(e.to_string()))
    }
}
