//! The daemon in the ROS 2 graph: its rmw_zenoh liveliness tokens, read from a second zenoh
//! session, against strings written out here from rmw_zenoh's format (liveliness_utils.cpp,
//! see crates/gpcd-core/src/io/frame/ros2_graph.rs for the revisions read), and a
//! Rolling/Lyrical-style publisher that sends only to subscriptions it discovered, on the
//! CPU buffer channel `<data key>/_buf_cpu`.
#![cfg(feature = "daemon")]

mod daemon_support;

use daemon_support::*;
use gpcd::daemon::{Daemon, StreamConfig};
use gpcd::io::frame::ros2::{self, Attachment};
use gpcd::io::frame::ros2_graph;
use std::time::Duration;
use zenoh::bytes::ZBytes;

const PC2: &str = "sensor_msgs::msg::dds_::PointCloud2_";
/// The RIHS01 hash of sensor_msgs/msg/PointCloud2 (rcl's test_type_hash.cpp, generated code).
const HASH: &str = "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5";

/// What a Rolling publisher does before its first message: wait for a subscription token on
/// its topic that announces CPU buffers, and derive the channel to write to from it.
async fn discover_cpu_subscription(z: &zenoh::Session, mangled_topic: &str) -> String {
    let t0 = std::time::Instant::now();
    while t0.elapsed() < Duration::from_secs(20) {
        for t in alive_tokens(z, "@ros2_lv/0/**").await {
            let p: Vec<&str> = t.split('/').collect();
            if p.len() == 14 && p[5] == "MS" && p[9] == mangled_topic && p[13] == "backends:cpu:" {
                // <domain>/<topic without the leading '/'>/<type>/<hash>/_buf_cpu
                let topic = p[9].replace('%', "/");
                let topic = topic.trim_start_matches('/');
                return format!("{}/{topic}/{}/{}/_buf_cpu", p[1], p[10], p[11]);
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("no CPU-buffer subscription token on {mangled_topic}")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graph_tokens_are_rmw_zenohs_and_a_rolling_publisher_is_served_on_buf_cpu() {
    bounded(120, async {
        let ros = laplacian_stream(StreamConfig::ros2("front", "/robot/points_raw", "/robot/points_denoised"), 5000.0, 16);
        let native = StreamConfig {
            method: "laplacian".into(),
            params: lidar_params(),
            deadline_ms: 5000.0,
            ..StreamConfig::native("plain", "test/graph/raw", "test/graph/out")
        };
        let (mut cfg, port) = daemon_config("gpcd-graph", vec![ros, native]);
        cfg.ros.namespace = "/robot".into();
        let d = Daemon::start(cfg).await.unwrap();
        let zid = d.zid();
        let z = client_session(port).await;

        // The node (NN), the ros2 stream's subscription (MS, id 1, CPU buffers) and publisher
        // (MP, id 2): root enclave `%`, namespace `/robot` → `%robot`, sensor-data QoS
        // (best effort = 2, keep last 5, the rest rmw_zenoh's defaults: `2::,5:,:,:,,`).
        // The native stream has no tokens in the ROS graph.
        let head = format!("@ros2_lv/0/{zid}/0");
        let nn = format!("{head}/0/NN/%/%robot/gpcd_graph");
        let ms = format!(
            "{head}/1/MS/%/%robot/gpcd_graph/%robot%points_raw/{PC2}/{HASH}/2::,5:,:,:,,/backends:cpu:"
        );
        let mp = format!(
            "{head}/2/MP/%/%robot/gpcd_graph/%robot%points_denoised/{PC2}/{HASH}/2::,5:,:,:,,"
        );
        let ok = tokens_become(&z, "@ros2_lv/**", &[nn, ms, mp.clone()], Duration::from_secs(10)).await;
        assert!(ok, "tokens {:?}", alive_tokens(&z, "@ros2_lv/**").await);
        // Which daemon serves what: one serves token per output.
        let out_key = format!("0/robot/points_denoised/{PC2}/{HASH}");
        assert_eq!(
            alive_tokens(&z, "gpcd/node/*/serves/**").await,
            vec![
                format!("gpcd/node/gpcd-graph/serves/{out_key}"),
                "gpcd/node/gpcd-graph/serves/test/graph/out".to_string()
            ]
        );

        // A Rolling/Lyrical publisher of PointCloud2: it finds the daemon's subscription
        // through its token and writes to the CPU buffer channel only.
        let buf_key = discover_cpu_subscription(&z, "%robot%points_raw").await;
        assert_eq!(buf_key, format!("0/robot/points_raw/{PC2}/{HASH}/_buf_cpu"));
        let (_sub, got) = collect(&z, &out_key).await;
        let (_s2, plain) = collect(&z, "test/graph/out").await;
        outputs_matched(&d).await;
        let p = matched_publisher(&z, buf_key).await;
        let inputs: Vec<_> = fixture_frames()
            .into_iter()
            .enumerate()
            .map(|(i, (mut f, _))| {
                f.stamp_ns = (i as i64 + 1) * 1_000_000_000;
                f
            })
            .collect();
        for (i, f) in inputs.iter().enumerate() {
            let att = Attachment {
                seq: i as i64 + 1,
                source_timestamp_ns: f.stamp_ns,
                gid: [7; 16],
            };
            p.put(ZBytes::from(ros2::encode(f).unwrap()))
                .attachment(ZBytes::from(att.encode().to_vec()))
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
        let n = inputs.len();
        assert!(
            wait_until(Duration::from_secs(60), || got.lock().unwrap().len() == n).await,
            "{} of {n} outputs: {:?}",
            got.lock().unwrap().len(),
            d.snapshot().streams[0].counters
        );
        // The native stream works beside it as before.
        let pn = matched_publisher(&z, "test/graph/raw".into()).await;
        pn.put(ZBytes::from(gpcd::io::frame::native::encode(&inputs[0])))
            .await
            .unwrap();
        assert!(wait_until(Duration::from_secs(30), || plain.lock().unwrap().len() == 1).await);

        let snap = d.shutdown().await.unwrap();
        let c = &snap.stream("front").unwrap().counters;
        assert_eq!((c.received, c.published, c.malformed), (n as u64, n as u64, 0), "{c:?}");
        // Every frame cleaned, in its own header; the attachment GID is the publisher's, as
        // rmw_zenoh derives it from the MP token, numbered from 1.
        let mp_gid = ros2_graph::gid(&mp);
        for (k, (bytes, att)) in got.lock().unwrap().iter().enumerate() {
            let out = ros2::decode(bytes).unwrap();
            let inp = inputs.iter().find(|f| f.stamp_ns == out.stamp_ns).unwrap();
            assert_eq!((out.len(), &out.fields), (inp.len(), &inp.fields));
            assert_ne!(out.xyz().unwrap(), inp.xyz().unwrap(), "frame {k} not cleaned");
            let a = Attachment::decode(att.as_deref().expect("attachment")).unwrap();
            assert_eq!((a.seq, a.gid), (k as i64 + 1, mp_gid));
        }
        // The tokens go with the daemon.
        let gone = tokens_become(&z, "@ros2_lv/**", &[], Duration::from_secs(10)).await
            && tokens_become(&z, "gpcd/node/**", &[], Duration::from_secs(10)).await;
        assert!(gone, "{:?}", alive_tokens(&z, "**").await);
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_takes_domain_and_zenoh_config_from_the_rmw_zenoh_environment() {
    bounded(120, async {
        let dir = scratch_dir("gpcd-graph-env");
        let (configured, overridden) = (free_port(), free_port());
        let cfg = dir.join("daemon.toml");
        std::fs::write(
            &cfg,
            format!(
                "[node]\nname = \"env-node\"\ncompute_threads = 1\n\
                 [zenoh]\nlisten = [\"tcp/127.0.0.1:{configured}\"]\n\
                 [metrics]\nlog_interval_s = 0\n\
                 [[stream]]\nname = \"ros\"\ninput = \"/env/raw\"\noutput = \"/env/out\"\n\
                 encoding = \"ros2\"\nmethod = \"laplacian\"\nros_reliability = \"reliable\"\n\
                 ros_depth = 10\n"
            ),
        )
        .unwrap();
        // The session file sets the zenoh id (nothing in [zenoh] overrides that); the
        // override moves the listener, applied after [zenoh] as rmw_zenoh applies it.
        let session = dir.join("session.json5");
        std::fs::write(&session, "{ id: \"a1b2c3d4e5f60718\" }\n").unwrap();
        let child = std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"))
            .args(["daemon", "--config"])
            .arg(&cfg)
            .env("ROS_DOMAIN_ID", "7")
            .env("ZENOH_SESSION_CONFIG_URI", &session)
            .env(
                "ZENOH_CONFIG_OVERRIDE",
                format!("listen/endpoints=[\"tcp/127.0.0.1:{overridden}\"]"),
            )
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let z = client_session(overridden).await;
        let zid = "a1b2c3d4e5f60718";
        let want = [
            format!("@ros2_lv/7/{zid}/0/0/NN/%/%/env_node"),
            format!(
                "@ros2_lv/7/{zid}/0/1/MS/%/%/env_node/%env%raw/{PC2}/{HASH}/::,10:,:,:,,/backends:cpu:"
            ),
            format!("@ros2_lv/7/{zid}/0/2/MP/%/%/env_node/%env%out/{PC2}/{HASH}/::,10:,:,:,,"),
        ];
        let ok = tokens_become(&z, "@ros2_lv/**", &want, Duration::from_secs(30)).await;
        assert!(ok, "tokens {:?}", alive_tokens(&z, "@ros2_lv/**").await);
        terminate(&child);
        let err = exits_cleanly(child).await;
        assert!(err.contains("ros: received 0 published 0"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    })
    .await
}
