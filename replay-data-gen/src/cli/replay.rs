//! `replay-data-gen replay`: publish a folder's native frames over zenoh at sensor rate.

use anyhow::Context;
use replay_data_gen::replay::{ReplayConfig, Replayer, WireEncoding, peer_config, ros2_topic_key};
use std::path::PathBuf;
use std::time::Duration;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Folder written by `scan` (its frame_*.gpcf files are published in name order).
    dir: PathBuf,
    /// Zenoh key expression to publish on, e.g. `lidar/front/raw`. With `--encoding ros2`, a
    /// ROS topic starting with `/` (e.g. `/points_raw`) becomes its rmw_zenoh key
    /// `<domain>/points_raw/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_…`.
    #[arg(long)]
    key: String,
    /// ROS 2 domain id for a `/topic` key with `--encoding ros2`.
    #[arg(long, default_value_t = 0)]
    domain: u32,
    /// Frames per second.
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Start again from the first frame after the last, until interrupted.
    #[arg(long = "loop")]
    looping: bool,
    /// Payload encoding: native (gpcd frame) or ros2 (PointCloud2 CDR).
    #[arg(long, default_value = "native")]
    encoding: String,
    /// Keep the recorded seq/stamps instead of numbering frames from 1 and stamping them with
    /// the publish time.
    #[arg(long)]
    keep_stamps: bool,
    /// Never drop a frame: wait when zenoh's transmit queue is full (by default a frame that
    /// finds the queue full is dropped, as a live sensor's would be).
    #[arg(long)]
    lossless: bool,
    /// Endpoints the embedded peer listens on (repeatable).
    #[arg(long, default_values_t = ["tcp/127.0.0.1:7447".to_string()])]
    listen: Vec<String>,
    /// Endpoints to connect to (repeatable), e.g. a router or the daemon's peer.
    #[arg(long)]
    connect: Vec<String>,
    /// Seconds to wait for a subscriber before publishing (0: start at once).
    #[arg(long, default_value_t = 10.0)]
    wait_subscriber: f64,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let encoding: WireEncoding = a.encoding.parse()?;
    let key = if encoding == WireEncoding::Ros2 && a.key.starts_with('/') {
        ros2_topic_key(a.domain, &a.key)?
    } else {
        a.key.clone()
    };
    let frames = replay_data_gen::load_frames(&a.dir)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async move {
        let cfg = peer_config(&a.listen, &a.connect)?;
        let session = zenoh::open(cfg)
            .await
            .map_err(|e| anyhow::anyhow!("opening the zenoh session: {e}"))?;
        let mut rep = Replayer::new(
            &session,
            ReplayConfig {
                key,
                rate_hz: a.rate,
                encoding,
                restamp: !a.keep_stamps,
                lossless: a.lossless,
            },
        )
        .await?;
        if a.wait_subscriber > 0.0 {
            let found = rep
                .wait_for_subscriber(Duration::from_secs_f64(a.wait_subscriber))
                .await?;
            if !found {
                eprintln!(
                    "no subscriber after {} s; publishing anyway",
                    a.wait_subscriber
                );
            }
        }
        eprintln!(
            "publishing {} frames on {} at {} Hz{}",
            frames.len(),
            rep.key(),
            a.rate,
            if a.looping {
                " (looping; Ctrl-C stops)"
            } else {
                ""
            }
        );
        let loops = if a.looping { None } else { Some(1) };
        let stats = tokio::select! {
            r = rep.run(&frames, loops) => r?,
            _ = tokio::signal::ctrl_c() => {
                eprintln!("interrupted");
                return Ok(());
            }
        };
        eprintln!(
            "published {} frames ({} bytes), {} late",
            stats.published, stats.bytes, stats.late
        );
        rep.close()?;
        session
            .close()
            .await
            .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok(())
    })
}
