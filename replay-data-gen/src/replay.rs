//! Replaying recorded frames over zenoh at sensor rate.
//!
//! A [`Replayer`] owns a publisher on a given [`zenoh::Session`] (so tests can run publisher
//! and subscriber sessions in one process) and publishes frames on an absolute schedule
//! (frame k at `t0 + k / rate`, so delays do not accumulate), `CongestionControl::Drop`,
//! `Priority::RealTime`, express. With `restamp`, each published frame gets the next sequence
//! number (1-based, continuing across loops) and the wall-clock publish time as its stamp.

use crate::error::{Error, Result};
use gpcd_core::io::frame::ros2::TopicKey;
use gpcd_core::io::frame::{Frame, Outgoing};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use zenoh::Wait;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::qos::{CongestionControl, Priority};

pub use gpcd_core::io::frame::WireEncoding;

/// The rmw_zenoh key expression of a ROS 2 PointCloud2 topic (`/points_raw` on `domain`),
/// with the RIHS01 type hash (Jazzy and later).
pub fn ros2_topic_key(domain: u32, topic: &str) -> Result<String> {
    Ok(TopicKey::pointcloud2(domain, topic)?.key_expr())
}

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
    /// Wait for room in zenoh's transmit queue instead of dropping the frame when it is full
    /// (`CongestionControl::Block`): for recorded data and tests, where every frame must
    /// arrive. False (drop) behaves like a live sensor, which never waits for a slow reader.
    pub lossless: bool,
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
    c.insert_json5("scouting/multicast/enabled", "false")
        .map_err(z)?;
    let list = |v: &[String]| {
        serde_json::to_string(v).map_err(|e| Error::config("endpoints", e.to_string()))
    };
    c.insert_json5("listen/endpoints", &list(listen)?)
        .map_err(z)?;
    c.insert_json5("connect/endpoints", &list(connect)?)
        .map_err(z)?;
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
    gid: [u8; 16],
}

/// A 16-byte source GID from the session's zenoh id (its hex digits, zero-padded).
fn gid_of(session: &zenoh::Session) -> [u8; 16] {
    let hex = session.zid().to_string();
    let mut gid = [0u8; 16];
    for (i, pair) in hex.as_bytes().chunks(2).take(16).enumerate() {
        let s = std::str::from_utf8(pair).unwrap_or("0");
        gid[i] = u8::from_str_radix(s, 16).unwrap_or(0);
    }
    gid
}

impl Replayer {
    /// Declares the publisher on `session`.
    pub async fn new(session: &zenoh::Session, cfg: ReplayConfig) -> Result<Replayer> {
        if !(cfg.rate_hz > 0.0 && cfg.rate_hz.is_finite()) {
            return Err(Error::config(
                "rate",
                format!("must be > 0, got {}", cfg.rate_hz),
            ));
        }
        let key = zenoh::key_expr::KeyExpr::try_from(cfg.key.clone())
            .map_err(|e| Error::config(format!("key {:?}", cfg.key), e.to_string()))?;
        let encoding = Encoding::from(cfg.encoding.content_type());
        let publisher = session
            .declare_publisher(key)
            .encoding(encoding)
            .congestion_control(if cfg.lossless {
                CongestionControl::Block
            } else {
                CongestionControl::Drop
            })
            .priority(Priority::RealTime)
            .express(true)
            .await
            .map_err(|e| Error::Zenoh(e.to_string()))?;
        Ok(Replayer {
            publisher,
            cfg,
            next_seq: 1,
            gid: gid_of(session),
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
        let (payload, attachment, seq) = self.encode(frame)?;
        self.put(payload, attachment).await?;
        Ok(seq)
    }

    /// The payload, the attachment (ros2 only) and the sequence number of the next publication.
    fn encode(&mut self, frame: &Frame) -> Result<(Vec<u8>, Option<Vec<u8>>, u64)> {
        let mut f = std::borrow::Cow::Borrowed(frame);
        if self.cfg.restamp {
            let g = f.to_mut();
            g.seq = self.next_seq;
            g.stamp_ns = now_ns();
        }
        let seq = f.seq;
        let codec = self.cfg.encoding.codec();
        let attachment = codec.attachment(&Outgoing {
            seq: seq.min(i64::MAX as u64) as i64,
            stamp_ns: f.stamp_ns,
            gid: self.gid,
        });
        Ok((codec.encode(&f)?, attachment, seq))
    }

    async fn put(&mut self, payload: Vec<u8>, attachment: Option<Vec<u8>>) -> Result<()> {
        let mut put = self.publisher.put(ZBytes::from(payload));
        if let Some(a) = attachment {
            put = put.attachment(ZBytes::from(a));
        }
        put.await.map_err(|e| Error::Zenoh(e.to_string()))?;
        self.next_seq += 1;
        Ok(())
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
                let (payload, attachment, _) = self.encode(f)?;
                stats.bytes += payload.len() as u64;
                self.put(payload, attachment).await?;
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
