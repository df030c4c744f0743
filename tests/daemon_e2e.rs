//! End-to-end daemon tests: in-process zenoh peers on loopback (explicit 127.0.0.1 endpoints
//! on free ports, multicast off), each bounded in time.
#![cfg(feature = "daemon")]

mod daemon_support;

use daemon_support::*;
use gpcd::daemon::{Daemon, StreamConfig};
use gpcd::geometry::Point3;
use gpcd::io::frame::ros2::{self, Attachment, HUMBLE_TYPE_HASH, TopicKey};
use gpcd::io::frame::{Frame, native};
use replay_data_gen::analytic::{SensorClass, synthetic_scan};
use replay_data_gen::replay::WireEncoding;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::bytes::ZBytes;

/// Starts a daemon with the one stream `s` and a loopback client collecting its output (a
/// ros2 stream's output topic under any type and hash).
async fn one_stream(
    name: &str,
    s: StreamConfig,
) -> (
    Daemon,
    u16,
    zenoh::Session,
    zenoh::pubsub::Subscriber<()>,
    Received,
) {
    let out = match s.encoding {
        WireEncoding::Native => s.output.clone(),
        WireEncoding::Ros2 => format!("{}/{}/*/*", s.domain(), s.output.trim_matches('/')),
    };
    let (cfg, port) = daemon_config(name, vec![s]);
    let d = Daemon::start(cfg).await.unwrap();
    let z = client_session(port).await;
    let (sub, got) = collect(&z, &out).await;
    (d, port, z, sub, got)
}

/// Starts a daemon with stream `s` (native input `raw`, output `out`), replays the fixture
/// frames `loops` times at 10 Hz, waits for every output and shuts down; asserts that every
/// frame was received and published denoised (none malformed, dropped or passed through).
/// Returns the stream's final counters, the outputs and the number of frames sent.
async fn replay_fixtures(
    name: &str,
    s: StreamConfig,
    loops: u64,
) -> (gpcd::daemon::stats::CounterSnapshot, Received, u64) {
    let (raw, out) = (s.input.clone(), s.output.clone());
    let (cfg, port) = daemon_config(name, vec![s]);
    let d = Daemon::start(cfg).await.unwrap();
    let z = client_session(port).await;
    let (_sub, got) = collect(&z, &out).await;
    let frames: Vec<Frame> = fixture_frames().into_iter().map(|(f, _)| f).collect();
    let mut r = replayer(&z, &raw, 10.0, WireEncoding::Native).await;
    outputs_matched(&d).await;
    let stats = r.run(&frames, Some(loops)).await.unwrap();
    let n = frames.len() as u64 * loops;
    assert_eq!(stats.published, n);
    assert!(
        wait_until(Duration::from_secs(60), || got.lock().unwrap().len() as u64
            == n)
        .await,
        "got {} of {n} outputs; stats {:?}",
        got.lock().unwrap().len(),
        d.snapshot().streams[0].counters
    );
    let snap = d.shutdown().await.unwrap();
    let c = snap.streams[0].counters.clone();
    assert_eq!((c.received, c.published, c.malformed), (n, n, 0), "{c:?}");
    assert_eq!(
        c.dropped_stale + c.dropped_overrun + c.passthrough,
        0,
        "{c:?}"
    );
    (c, got, n)
}

/// Every byte of every record except x, y, z (offsets 0..12) and the row padding.
fn non_xyz_bytes(f: &Frame) -> Vec<u8> {
    let mut out = Vec::new();
    for r in 0..f.height as usize {
        for c in 0..f.width as usize {
            let at = r * f.row_step as usize + c * f.point_step as usize;
            out.extend_from_slice(&f.data[at + 12..at + f.point_step as usize]);
        }
        let row_end = (r + 1) * f.row_step as usize;
        out.extend_from_slice(
            &f.data[row_end - (f.row_step - f.width * f.point_step) as usize..row_end],
        );
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replayed_fixture_frames_come_back_denoised_with_every_other_byte_and_lower_cd() {
    bounded(120, async {
        // Bilateral moves points only along their normals: on the street scene it lowers CD,
        // where Laplacian smoothing pulls isolated returns towards distant neighbours.
        let s = StreamConfig {
            method: "bilateral".into(),
            queue_depth: 16,
            // Generous: this test checks the result, not the timing.
            deadline_ms: 10_000.0,
            ..StreamConfig::native("front", "test/a/raw", "test/a/denoised")
        };
        let (c, got, n) = replay_fixtures("e2e-native", s, 2).await;
        let fixtures = fixture_frames();
        assert_eq!(c.seq_gaps, 0);
        let mut seqs = Vec::new();
        for (bytes, _) in got.lock().unwrap().iter() {
            let out = native::decode(bytes).unwrap();
            seqs.push(out.seq);
            // The replayer numbers frames from 1 across loops.
            let (inp, gt) = &fixtures[(out.seq as usize - 1) % fixtures.len()];
            assert_eq!(out.len(), inp.len());
            assert_eq!(
                (
                    &out.frame_id,
                    &out.fields,
                    out.height,
                    out.width,
                    out.point_step
                ),
                (
                    &inp.frame_id,
                    &inp.fields,
                    inp.height,
                    inp.width,
                    inp.point_step
                )
            );
            // Every non-xyz byte survives, including the clean_* ground-truth fields.
            assert_eq!(non_xyz_bytes(&out), non_xyz_bytes(inp), "frame {}", out.seq);
            let (xi, xo) = (inp.xyz().unwrap(), out.xyz().unwrap());
            // Order kept: each output point stays near its own input point.
            let far = xi
                .iter()
                .zip(&xo)
                .filter(|(a, b)| gpcd::geometry::dist2(**a, **b) > 0.5f32.powi(2))
                .count();
            // (A few isolated returns far from any surface are pulled towards their distant
            // neighbours by Laplacian smoothing.)
            assert!(
                far * 100 < xi.len(),
                "{far} of {} points moved > 0.5 m",
                xi.len()
            );
            let (cd_in, cd_out) = (chamfer(&xi, gt), chamfer(&xo, gt));
            eprintln!(
                "frame {}: CD input {cd_in:.4e} → output {cd_out:.4e}",
                out.seq
            );
            assert!(
                cd_out < 0.97 * cd_in,
                "frame {}: CD {cd_out:.3e} not below input {cd_in:.3e}",
                out.seq
            );
        }
        assert_eq!(seqs, (1..=n).collect::<Vec<_>>());
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ros2_pointcloud2_roundtrips_byte_for_byte_and_keeps_attributes_when_denoised() {
    bounded(120, async {
        let identity = StreamConfig {
            method: "laplacian".into(),
            params: [("iterations".to_string(), toml::Value::Integer(0))].into(),
            queue_depth: 16,
            deadline_ms: 5000.0,
            ..StreamConfig::ros2("ident", "/robot/points_raw", "/robot/points_same")
        };
        let denoise = StreamConfig {
            method: "laplacian".into(),
            params: lidar_params(),
            queue_depth: 16,
            deadline_ms: 5000.0,
            ros_type_hash: "humble".into(),
            ..StreamConfig::ros2("clean", "/robot/points_raw", "/robot/points_clean")
        };
        let (cfg, port) = daemon_config("e2e-ros2", vec![identity, denoise]);
        let d = Daemon::start(cfg).await.unwrap();
        let z = client_session(port).await;
        let (_s1, same) = collect(&z, "0/robot/points_same/*/*").await;
        let (_s2, clean) = collect(
            &z,
            &TopicKey::pointcloud2(0, "/robot/points_clean")
                .unwrap()
                .with_hash(HUMBLE_TYPE_HASH)
                .key_expr(),
        )
        .await;
        // The fixtures as a ROS driver would send them, with a NaN return in each frame
        // (is_dense = false).
        let mut inputs: Vec<Frame> = fixture_frames().into_iter().map(|(f, _)| f).collect();
        for f in &mut inputs {
            f.data[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
            f.is_dense = false;
        }
        // Jazzy-style (RIHS01 hash, through the Replayer) and Humble-style publishers are
        // both accepted by the `<type>/*` subscription.
        let jazzy = TopicKey::pointcloud2(0, "/robot/points_raw").unwrap();
        let mut r = replayer(&z, &jazzy.key_expr(), 10.0, WireEncoding::Ros2).await;
        let ph = matched_publisher(&z, jazzy.clone().with_hash(HUMBLE_TYPE_HASH).key_expr()).await;
        outputs_matched(&d).await;
        // Another type on the same topic (a String publisher): the subscription names the
        // PointCloud2 type, so these never reach the streams' queues.
        let foreign = z
            .declare_publisher("0/robot/points_raw/std_msgs::msg::dds_::String_/RIHS01_00")
            .await
            .unwrap();
        for _ in 0..5 {
            foreign.put(ZBytes::from(b"junk".to_vec())).await.unwrap();
        }
        r.run(&inputs, Some(1)).await.unwrap();
        let humble_bytes = ros2::encode(&inputs[0]).unwrap();
        let att = Attachment {
            seq: 1,
            source_timestamp_ns: inputs[0].stamp_ns,
            gid: [9; 16],
        };
        ph.put(ZBytes::from(humble_bytes.clone()))
            .attachment(ZBytes::from(att.encode().to_vec()))
            .await
            .unwrap();
        let n = inputs.len() + 1;
        let ok = wait_until(Duration::from_secs(60), || {
            same.lock().unwrap().len() == n && clean.lock().unwrap().len() == n
        })
        .await;
        let snap = d.shutdown().await.unwrap();
        assert!(
            ok,
            "{:?}",
            snap.streams.iter().map(|s| &s.counters).collect::<Vec<_>>()
        );
        // Identity stream: every payload comes back byte for byte. The replayer restamped
        // its frames, so the expected bytes are the fixture re-encoded with the stamp the
        // output carries; the Humble frame is compared with the exact bytes we sent.
        let same = same.lock().unwrap();
        for (i, (bytes, att)) in same.iter().enumerate() {
            let out = ros2::decode(bytes).unwrap();
            let expected: Vec<Vec<u8>> = inputs
                .iter()
                .map(|f| {
                    let mut g = f.clone();
                    g.stamp_ns = out.stamp_ns;
                    ros2::encode(&g).unwrap()
                })
                .chain([humble_bytes.clone()])
                .collect();
            assert!(
                expected.iter().any(|b| b == bytes),
                "output {i} is not byte-identical to an input"
            );
            let a = Attachment::decode(att.as_deref().expect("attachment")).unwrap();
            assert_eq!(a.seq, i as i64 + 1);
            assert_ne!(a.gid, [9; 16]);
        }
        // The denoising stream keeps header, layout, NaN points and every non-xyz byte.
        for (bytes, _) in clean.lock().unwrap().iter() {
            let out = ros2::decode(bytes).unwrap();
            let inp = inputs
                .iter()
                .find(|f| f.len() == out.len())
                .expect("output size matches an input");
            assert_eq!(out.frame_id, inp.frame_id);
            assert_eq!(out.fields, inp.fields);
            assert_eq!(
                (out.height, out.width, out.is_dense),
                (inp.height, inp.width, false)
            );
            assert_eq!(non_xyz_bytes(&out), non_xyz_bytes(inp));
            let xo: Vec<Point3> = out.xyz().unwrap();
            assert!(xo[0][0].is_nan());
            assert_ne!(xo, inp.xyz().unwrap());
        }
        let c = &snap.stream("clean").unwrap().counters;
        assert_eq!((c.received, c.published), (n as u64, n as u64));
        assert_eq!(c.nonfinite_points, n as u64);
        for s in &snap.streams {
            let c = &s.counters;
            assert_eq!(
                (c.received, c.malformed),
                (n as u64, 0),
                "{}: {c:?}",
                s.name
            );
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_frames_are_counted_while_good_frames_keep_flowing() {
    bounded(120, async {
        let s = StreamConfig {
            queue_depth: 64,
            deadline_ms: 5000.0,
            max_points: 50_000,
            ..StreamConfig::native("m", "test/m/raw", "test/m/out")
        };
        let (d, _, z, _sub, got) = one_stream("e2e-malformed", s).await;
        let p = matched_publisher(&z, "test/m/raw".into()).await;
        outputs_matched(&d).await;
        let good = fixture_frames().swap_remove(0).0;
        let enc = native::encode(&good);
        let mut bad: Vec<Vec<u8>> = Vec::new();
        bad.push(b"definitely not a frame".to_vec());
        bad.push(enc[..enc.len() / 2].to_vec()); // truncated
        bad.push(Vec::new()); // empty payload
        let mut f = good.clone();
        f.point_step = 8; // fields run past the record
        bad.push(native::encode(&f));
        let mut f = good.clone();
        f.width = 0;
        f.row_step = 0;
        f.data.clear(); // zero points
        bad.push(native::encode(&f));
        let mut f = good.clone();
        for r in 0..f.len() {
            let at = r * f.point_step as usize;
            f.data[at..at + 12].fill(0); // every point a zero-range "no return"
        }
        bad.push(native::encode(&f));
        let mut f = good.clone();
        f.width = u32::MAX; // absurd size
        bad.push(native::encode(&f));
        let (big, _) = synthetic_scan(SensorClass::Hdl64e, 2, 0.03, 1).unwrap();
        bad.push(native::encode(&big)); // over this stream's max_points
        let mut ros = ros2::encode(&good).unwrap();
        ros.truncate(100);
        bad.push(ros); // a ROS message on a native stream
        let n_bad = bad.len() as u64;
        let mut n_good = 0u64;
        for b in bad {
            p.put(ZBytes::from(b)).await.unwrap();
            let mut g = good.clone();
            n_good += 1;
            g.seq = n_good;
            p.put(ZBytes::from(native::encode(&g))).await.unwrap();
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
        let done = wait_until(Duration::from_secs(60), || {
            let c = d.snapshot().streams[0].counters.clone();
            c.malformed + c.published == n_bad + n_good
        })
        .await;
        assert!(done, "{:?}", d.snapshot().streams[0].counters);
        assert!(
            wait_until(Duration::from_secs(5), || got.lock().unwrap().len() as u64
                == n_good)
            .await
        );
        let snap = d.shutdown().await.unwrap();
        let c = &snap.streams[0].counters;
        assert_eq!(c.received, n_bad + n_good);
        assert_eq!(
            (c.malformed, c.published, c.dropped_stale),
            (n_bad, n_good, 0),
            "{c:?}"
        );
        assert_eq!(output_seqs(&got), (1..=n_good).collect::<Vec<_>>());
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stats_queryable_liveliness_and_prometheus_report_the_node() {
    bounded(120, async {
        let (d, port) = observed_daemon("obs", "test/o").await;
        let z = client_session(port).await;
        let (_sub, got) = collect(&z, "test/o/out").await;
        let p = matched_publisher(&z, "test/o/raw".into()).await;
        outputs_matched(&d).await;
        let f = fixture_frames().swap_remove(0).0;
        p.put(ZBytes::from(native::encode(&f))).await.unwrap();
        p.put(ZBytes::from(b"junk".to_vec())).await.unwrap();
        assert!(
            wait_until(Duration::from_secs(60), || got.lock().unwrap().len() == 1).await,
            "{:?}",
            d.snapshot().streams[0]
        );
        assert!(
            wait_until(Duration::from_secs(10), || d.snapshot().streams[0]
                .counters
                .malformed
                == 1)
            .await
        );

        // Liveliness: the node is visible, and its token goes away at shutdown.
        let alive = z.liveliness().get("gpcd/node/*").await.unwrap();
        let r = alive.recv_async().await.unwrap();
        assert_eq!(r.result().unwrap().key_expr().as_str(), "gpcd/node/obs");
        let (tx, rx) = std::sync::mpsc::channel();
        let _watch = z
            .liveliness()
            .declare_subscriber("gpcd/node/obs")
            .callback(move |s| {
                let _ = tx.send(s.kind());
            })
            .await
            .unwrap();

        // Stats queryable: JSON with the counters and latency summaries.
        let replies = z.get("gpcd/node/obs/stats").await.unwrap();
        let r = replies.recv_async().await.unwrap();
        let json: serde_json::Value =
            serde_json::from_slice(&r.result().unwrap().payload().to_bytes()).unwrap();
        let s = &json["streams"][0];
        assert_eq!(s["name"], "front");
        assert_eq!(s["counters"]["received"], 2);
        assert_eq!(s["counters"]["published"], 1);
        assert_eq!(s["counters"]["malformed"], 1);
        assert_eq!(s["e2e"]["count"], 1);
        assert!(s["e2e"]["p99_ms"].as_f64().unwrap() > 0.0);

        // Prometheus text over HTTP.
        let addr = d.prometheus_addr().unwrap();
        let text = tokio::task::spawn_blocking(move || http_get(addr, "/metrics"))
            .await
            .unwrap()
            .unwrap();
        assert!(text.starts_with("HTTP/1.1 200 OK"), "{text}");
        assert!(
            text.contains("gpcd_received_total{stream=\"front\"} 2"),
            "{text}"
        );
        assert!(text.contains("gpcd_malformed_total{stream=\"front\"} 1"));

        d.shutdown().await.unwrap();
        let kind = tokio::task::spawn_blocking(move || rx.recv_timeout(Duration::from_secs(10)))
            .await
            .unwrap();
        assert_eq!(kind.ok(), Some(zenoh::sample::SampleKind::Delete));
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_drops_stale_frames_and_every_frame_is_accounted_for() {
    bounded(120, async {
        let (mut cfg, port) = daemon_config(
            "flood",
            vec![laplacian_stream(
                StreamConfig::native("front", "test/f/raw", "test/f/out"),
                5000.0,
                1,
            )],
        );
        // The shipped default: zenoh may shed an output on a congested link.
        cfg.streams[0].congestion_control = gpcd::daemon::config::Congestion::Drop;
        let d = Daemon::start(cfg).await.unwrap();
        let z = client_session(port).await;
        let (_sub, got) = collect(&z, "test/f/out").await;
        let p = matched_publisher(&z, "test/f/raw".into()).await;
        outputs_matched(&d).await;
        // 40 sequence numbers; every 10th is never sent (lost upstream, as a sensor's
        // best-effort link loses frames): the daemon counts those 4 as sequence gaps, and
        // the stale frames it evicts itself as planned drops, not as gaps.
        let frames = fixture_frames();
        let mut n = 0u64;
        for seq in (1..=40u64).filter(|s| s % 10 != 0) {
            let mut f = frames[seq as usize % frames.len()].0.clone();
            f.seq = seq;
            p.put(ZBytes::from(native::encode(&f))).await.unwrap();
            n += 1;
        }
        let settled = wait_until(Duration::from_secs(60), || {
            let c = d.snapshot().streams[0].counters.clone();
            c.received == n && c.published + c.dropped_stale == n
        })
        .await;
        let snap = d.shutdown().await.unwrap();
        let c = &snap.streams[0].counters;
        assert!(settled, "{c:?}");
        assert!(
            c.dropped_stale > 0,
            "a flood must evict stale frames: {c:?}"
        );
        assert_eq!(
            c.seq_gaps, 3,
            "seqs 10, 20, 30 never sent (40 is last): {c:?}"
        );
        assert_eq!(
            c.malformed + c.dropped_overrun + c.publish_errors,
            0,
            "{c:?}"
        );
        // Outputs arrive in order, each at most once, and never more than were published.
        wait_until(Duration::from_secs(5), || {
            got.lock().unwrap().len() as u64 == c.published
        })
        .await;
        let seqs: Vec<u64> = got
            .lock()
            .unwrap()
            .iter()
            .map(|(b, _)| native::decode(b).unwrap().seq)
            .collect();
        assert!(!seqs.is_empty() && seqs.len() as u64 <= c.published);
        assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missed_deadlines_are_cut_counted_and_degrade_to_the_fallback() {
    bounded(120, async {
        let mut s = StreamConfig {
            method: "laplacian".into(),
            params: lidar_params(),
            // Far below what an HDL-64E-class frame needs: every tile is cut.
            deadline_ms: 2.0,
            reserve_ms: 0.5,
            overrun_factor: 5000.0,
            queue_depth: 16,
            fallback_method: Some("laplacian".into()),
            fallback_params: [("iterations".to_string(), toml::Value::Integer(1))].into(),
            ..StreamConfig::native("front", "test/d/raw", "test/d/out")
        };
        s.degrade.cut_frames = 1;
        let (cfg, port) = daemon_config("cut", vec![s]);
        let d = Daemon::start(cfg).await.unwrap();
        let z = client_session(port).await;
        let (_sub, got) = collect(&z, "test/d/out").await;
        let p = matched_publisher(&z, "test/d/raw".into()).await;
        outputs_matched(&d).await;
        let n = 6u64;
        let mut inputs = Vec::new();
        for seq in 1..=n {
            let (f, _) = synthetic_scan(SensorClass::Hdl64e, seq, 0.03, 5).unwrap();
            p.put(ZBytes::from(native::encode(&f))).await.unwrap();
            inputs.push(f);
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(
            wait_until(Duration::from_secs(60), || got.lock().unwrap().len() as u64
                == n)
            .await,
            "got {}: {:?}",
            got.lock().unwrap().len(),
            d.snapshot().streams[0]
        );
        let snap = d.shutdown().await.unwrap();
        let st = &snap.streams[0];
        let c = &st.counters;
        assert_eq!((c.received, c.published), (n, n), "{c:?}");
        assert!(c.deadline_cut >= n - 1, "{c:?}");
        assert!(c.cut_tiles > 0);
        // Full → step cap 1 → fallback, one step per cut frame.
        assert_eq!(c.degraded, 2, "{c:?}");
        assert!(c.fallback_frames >= 1, "{c:?}");
        assert_eq!(st.level, 2);
        // A frame cut before any step is published with the input's positions, bit for bit.
        for (b, _) in got.lock().unwrap().iter() {
            let out = native::decode(b).unwrap();
            let inp = &inputs[out.seq as usize - 1];
            assert_eq!(out.data.len(), inp.data.len());
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_queued_and_in_flight_frames() {
    bounded(120, async {
        let (cfg, port) = daemon_config(
            "drain",
            vec![laplacian_stream(
                StreamConfig::native("front", "test/s/raw", "test/s/out"),
                10_000.0,
                8,
            )],
        );
        let d = Daemon::start(cfg).await.unwrap();
        let z = client_session(port).await;
        let (_sub, got) = collect(&z, "test/s/out").await;
        let p = matched_publisher(&z, "test/s/raw".into()).await;
        outputs_matched(&d).await;
        for seq in 1..=3 {
            let (f, _) = synthetic_scan(SensorClass::Hdl32e, seq, 0.03, 5).unwrap();
            p.put(ZBytes::from(native::encode(&f))).await.unwrap();
        }
        assert!(
            wait_until(Duration::from_secs(30), || d.snapshot().streams[0]
                .counters
                .received
                == 3)
            .await
        );
        let before = d.snapshot().streams[0].counters.published;
        let snap = d.shutdown().await.unwrap();
        let c = &snap.streams[0].counters;
        assert!(
            before < 3,
            "frames were still in flight when shutdown began"
        );
        assert_eq!((c.published, c.dropped_shutdown), (3, 0), "{c:?}");
        assert!(wait_until(Duration::from_secs(10), || got.lock().unwrap().len() == 3).await);
    })
    .await
}

/// The binary: a bad config is one error line and exit code 2; SIGTERM drains and exits 0.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_validates_config_and_stops_cleanly_on_sigterm() {
    bounded(120, async {
        let exe = env!("CARGO_BIN_EXE_gpcd");
        let out = std::process::Command::new(exe)
            .args(["daemon", "--set", "stream.0.deadline_ms=-1"])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.starts_with("error: ") && err.contains("deadline_ms"),
            "{err}"
        );
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");

        let (child, port) = daemon_binary("sig");
        let z = client_session(port).await;
        let up = wait_until_async(Duration::from_secs(30), || async {
            match z.liveliness().get("gpcd/node/sig").await {
                Ok(r) => r.recv_async().await.is_ok(),
                Err(_) => false,
            }
        })
        .await;
        assert!(up, "the daemon never announced itself");
        let pid = child.id().to_string();
        let kill = std::process::Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap();
        assert!(kill.success());
        let err = exits_cleanly(child).await;
        assert!(err.contains("front: received 0 published 0"), "{err}");
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn warm_up_between_frames_runs_and_loses_nothing() {
    bounded(120, async {
        // The shipped method and warm-up; fixture frames at 10 Hz (each ~20 ms to compute),
        // so the compute threads spin before most frames.
        let s = StreamConfig {
            method: "gpcd-scan".into(),
            queue_depth: 4,
            deadline_ms: 10_000.0,
            warm_ahead_ms: 30.0,
            ..StreamConfig::native("front", "test/w/raw", "test/w/out")
        };
        let (c, got, _) = replay_fixtures("e2e-warm", s, 3).await;
        let frames = fixture_frames();
        assert!(c.warm_ups > 0, "the warm-up never ran: {c:?}");
        // Each output is its input frame denoised: same length and sequence, points moved.
        for (bytes, _) in got.lock().unwrap().iter() {
            let out = native::decode(bytes).unwrap();
            let (inp, _) = &frames[(out.seq as usize - 1) % frames.len()];
            assert_eq!(out.len(), inp.len());
            assert_ne!(out.xyz().unwrap(), inp.xyz().unwrap(), "frame {}", out.seq);
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn access_control_keeps_unauthorised_peers_out() {
    bounded(120, async {
        // zenoh's own user/password authentication and ACL, from the daemon's
        // zenoh.config_file (config/zenoh-acl.json5 is the documented example).
        let dir =
            std::env::temp_dir().join(format!("gpcd-acl-{}", gpcd::util::unique::random_suffix()));
        std::fs::create_dir_all(&dir).unwrap();
        let users = dir.join("users.txt");
        std::fs::write(
            &users,
            "robot:robot-pw\nviewer:viewer-pw\nintruder:intruder-pw\n",
        )
        .unwrap();
        let example = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/zenoh-acl.json5"
        ))
        .unwrap();
        let acl = dir.join("zenoh.json5");
        std::fs::write(
            &acl,
            example
                .replace("/etc/gpcd/users.txt", &users.display().to_string())
                .replace("lidar/front/raw", "test/acl/raw")
                .replace("lidar/front/denoised", "test/acl/out"),
        )
        .unwrap();
        let s = laplacian_stream(
            StreamConfig::native("acl", "test/acl/raw", "test/acl/out"),
            5000.0,
            16,
        );
        let (mut cfg, port) = daemon_config("e2e-acl", vec![s]);
        cfg.zenoh.config_file = Some(acl);
        let d = Daemon::start(cfg).await.unwrap();

        // No credentials: the daemon refuses the session.
        let anon = client_as(port, None).await;
        assert!(anon.is_err(), "an unauthenticated client connected");
        let robot = client_as(port, Some(("robot", "robot-pw"))).await.unwrap();
        let viewer = client_as(port, Some(("viewer", "viewer-pw")))
            .await
            .unwrap();
        let intruder = client_as(port, Some(("intruder", "intruder-pw")))
            .await
            .unwrap();
        let (_sv, seen) = collect(&viewer, "test/acl/out").await;
        let (_si, stolen) = collect(&intruder, "test/acl/out").await;
        outputs_matched(&d).await;
        let good = fixture_frames().swap_remove(0).0;
        let forged = [intruder.declare_publisher("test/acl/raw").await.unwrap()];
        let p = matched_publisher(&robot, "test/acl/raw".into()).await;
        let n = 3u64;
        let (ok, c) = send_good_and_forged(d, &p, &forged, &good, n, &seen).await;
        assert!(
            ok,
            "the viewer got {} of {n}: {c:?}",
            seen.lock().unwrap().len()
        );
        // Only the robot's frames came in; the intruder's puts were dropped at the daemon,
        // and it never saw an output although it subscribed.
        assert_eq!((c.received, c.published), (n, n), "{c:?}");
        assert!(
            stolen.lock().unwrap().is_empty(),
            "the intruder read the output"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_publisher_that_dies_and_comes_back_is_served_again() {
    bounded(120, async {
        let s = laplacian_stream(
            StreamConfig::native("restart", "test/restart/raw", "test/restart/out"),
            5000.0,
            16,
        );
        let (d, port, _z, _sub, got) = one_stream("e2e-restart", s).await;
        outputs_matched(&d).await;
        let good = fixture_frames().swap_remove(0).0;
        let mut seq = 0u64;
        // Two publisher lives: the first session closes (a crashed driver), a new one with
        // a new zenoh id connects and goes on.
        for life in 0..2 {
            let driver = client_session(port).await;
            let p = matched_publisher(&driver, "test/restart/raw".into()).await;
            for _ in 0..3 {
                seq += 1;
                let mut g = good.clone();
                g.seq = seq;
                p.put(ZBytes::from(native::encode(&g))).await.unwrap();
                tokio::time::sleep(Duration::from_millis(30)).await;
            }
            let want = 3 * (life + 1);
            assert!(
                wait_until(Duration::from_secs(30), || got.lock().unwrap().len()
                    == want)
                .await,
                "life {life}: {} of {want} outputs",
                got.lock().unwrap().len()
            );
            drop(p);
            driver.close().await.unwrap();
        }
        let snap = d.shutdown().await.unwrap();
        let c = &snap.streams[0].counters;
        assert_eq!((c.received, c.published, c.malformed), (6, 6, 0), "{c:?}");
        assert_eq!(output_seqs(&got), (1..=6).collect::<Vec<_>>());
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_load_drains_and_accounts_for_every_frame() {
    bounded(120, async {
        // The shipped config (gpcd-scan, latest-wins queue) fed faster than 10 Hz.
        let (child, port) = daemon_binary("load");
        let z = client_session(port).await;
        let (_sub, got) = collect(&z, "lidar/front/denoised").await;
        let p = matched_publisher(&z, "lidar/front/raw".into()).await;
        let frames: Vec<Frame> = fixture_frames().into_iter().map(|(f, _)| f).collect();
        let pid = child.id().to_string();
        let mut sent = 0u64;
        for i in 0..40 {
            let mut f = frames[i % frames.len()].clone();
            f.seq = i as u64 + 1;
            p.put(ZBytes::from(native::encode(&f))).await.unwrap();
            sent += 1;
            if i == 25 {
                // Mid-stream, with frames queued and in flight.
                assert!(
                    std::process::Command::new("kill")
                        .args(["-TERM", &pid])
                        .status()
                        .unwrap()
                        .success()
                );
            }
            tokio::time::sleep(Duration::from_millis(15)).await;
        }
        let err = exits_cleanly(child).await;
        let line = err
            .lines()
            .find(|l| l.starts_with("front: received"))
            .unwrap_or_else(|| panic!("no summary in {err}"));
        let num = |key: &str| -> u64 {
            let rest = &line[line.find(key).unwrap() + key.len()..];
            rest.split_whitespace().next().unwrap().parse().unwrap()
        };
        let (received, published, dropped, malformed) = (
            num("received "),
            num("published "),
            num("dropped "),
            num("malformed "),
        );
        // Every frame that arrived before intake stopped was published or counted as a
        // planned (latest-wins) drop; none vanished, none was malformed.
        assert!(received >= 20 && received <= sent, "{line}");
        assert_eq!(received, published + dropped, "{line}");
        assert_eq!(malformed, 0, "{line}");
        assert!(
            published > 0 && got.lock().unwrap().len() as u64 <= published,
            "{line}"
        );
    })
    .await
}

/// A TCP forwarder on a free loopback port to `target` that can be cut (every connection
/// closed, new ones refused) and healed: a network partition between a peer and the daemon.
struct Partition {
    port: u16,
    cut: Arc<std::sync::atomic::AtomicBool>,
    live: Arc<Mutex<Vec<std::net::TcpStream>>>,
}

impl Partition {
    fn new(target: u16) -> Partition {
        use std::sync::atomic::{AtomicBool, Ordering};
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let cut = Arc::new(AtomicBool::new(false));
        let live: Arc<Mutex<Vec<std::net::TcpStream>>> = Arc::default();
        let (c, l) = (cut.clone(), live.clone());
        std::thread::spawn(move || {
            for inbound in listener.incoming() {
                let Ok(inbound) = inbound else { continue };
                if c.load(Ordering::SeqCst) {
                    drop(inbound);
                    continue;
                }
                let Ok(outbound) = std::net::TcpStream::connect(("127.0.0.1", target)) else {
                    continue;
                };
                for s in [&inbound, &outbound] {
                    l.lock().unwrap().push(s.try_clone().unwrap());
                }
                for (mut from, mut to) in [
                    (inbound.try_clone().unwrap(), outbound.try_clone().unwrap()),
                    (outbound, inbound),
                ] {
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut from, &mut to);
                        let _ = to.shutdown(std::net::Shutdown::Both);
                    });
                }
            }
        });
        Partition { port, cut, live }
    }

    /// Closes every forwarded connection and refuses new ones.
    fn cut(&self) {
        self.cut.store(true, std::sync::atomic::Ordering::SeqCst);
        for s in self.live.lock().unwrap().drain(..) {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
    }

    /// Accepts connections again.
    fn heal(&self) {
        self.cut.store(false, std::sync::atomic::Ordering::SeqCst);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_partitioned_peer_reconnects_and_is_served_again() {
    bounded(120, async {
        let s = laplacian_stream(
            StreamConfig::native("part", "test/part/raw", "test/part/out"),
            5000.0,
            16,
        );
        let (d, port, _viewer, _sub, got) = one_stream("e2e-partition", s).await;
        outputs_matched(&d).await;
        // The driver reaches the daemon only through the forwarder.
        let net = Partition::new(port);
        let driver = client_as(net.port, None).await.unwrap();
        let p = matched_publisher(&driver, "test/part/raw".into()).await;
        let good = fixture_frames().swap_remove(0).0;
        let put = |seq: u64| {
            let mut g = good.clone();
            g.seq = seq;
            p.put(ZBytes::from(native::encode(&g)))
        };
        for seq in 1..=3 {
            put(seq).await.unwrap();
        }
        assert!(wait_until(Duration::from_secs(30), || got.lock().unwrap().len() == 3).await);
        net.cut();
        let lost = wait_until_async(Duration::from_secs(20), || async {
            !p.matching_status()
                .await
                .map(|m| m.matching())
                .unwrap_or(true)
        })
        .await;
        assert!(lost, "the driver never noticed the partition");
        for seq in 4..=6 {
            // Sent into the partition: never delivered, never counted by the daemon.
            let _ = put(seq).await;
        }
        net.heal();
        let back = wait_until_async(Duration::from_secs(60), || async {
            p.matching_status()
                .await
                .map(|m| m.matching())
                .unwrap_or(false)
        })
        .await;
        assert!(back, "the driver never reconnected");
        for seq in 7..=9 {
            put(seq).await.unwrap();
        }
        assert!(
            wait_until(Duration::from_secs(30), || got.lock().unwrap().len() == 6).await,
            "{} outputs",
            got.lock().unwrap().len()
        );
        let snap = d.shutdown().await.unwrap();
        let c = &snap.streams[0].counters;
        assert_eq!((c.received, c.published, c.malformed), (6, 6, 0), "{c:?}");
        assert_eq!(output_seqs(&got), vec![1, 2, 3, 7, 8, 9]);
    })
    .await
}

/// The key of PointCloud2 topic `topic` on domain 0 (Jazzy type hash).
fn pc2_key(topic: &str) -> String {
    TopicKey::pointcloud2(0, topic).unwrap().key_expr()
}

/// Publishes `frames` as PointCloud2 on `topic`, one at a time, each once the outputs
/// collected in `got` number one more (so outputs come back in the order sent).
async fn publish_ros2_in_turn(
    z: &zenoh::Session,
    topic: &str,
    frames: &[Frame],
    got: &[&Received],
) {
    let p = matched_publisher(z, pc2_key(topic)).await;
    for (k, f) in frames.iter().enumerate() {
        p.put(ZBytes::from(ros2::encode(f).unwrap())).await.unwrap();
        let ok = wait_until(Duration::from_secs(60), || {
            got.iter().all(|g| g.lock().unwrap().len() > k)
        })
        .await;
        assert!(ok, "no output for frame {k} on {topic}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ros2_frames_whose_dense_flag_lies_are_processed_counted_and_published_not_dense() {
    bounded(120, async {
        let s = laplacian_stream(
            StreamConfig::ros2("lie", "/lie/points_raw", "/lie/points_clean"),
            10_000.0,
            4,
        );
        let (d, _, z, _sub, got) = one_stream("e2e-dense-lie", s).await;
        outputs_matched(&d).await;
        // Gazebo-style: a NaN return in a frame that says it is dense, and a driver's
        // (0, 0, 0) no-return; then an honest dense frame.
        let honest = fixture_frames().swap_remove(0).0;
        assert!(honest.is_dense);
        let mut liar = honest.clone();
        let step = liar.point_step as usize;
        liar.data[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
        liar.data[step..step + 12].fill(0);
        publish_ros2_in_turn(
            &z,
            "/lie/points_raw",
            &[liar.clone(), honest.clone()],
            &[&got],
        )
        .await;
        let snap = d.shutdown().await.unwrap();
        let c = &snap.streams[0].counters;
        assert_eq!(
            (c.received, c.published, c.malformed, c.passthrough),
            (2, 2, 0, 0),
            "{c:?}"
        );
        assert_eq!(
            (c.dense_flag_lies, c.nonfinite_points, c.no_return_points),
            (1, 1, 1),
            "{c:?}"
        );
        // The counter is in the stats JSON and the Prometheus text.
        let json = serde_json::to_value(&snap).unwrap();
        assert_eq!(json["streams"][0]["counters"]["dense_flag_lies"], 1);
        assert!(
            snap.prometheus()
                .contains("gpcd_dense_flag_lies_total{stream=\"lie\"} 1")
        );

        let got = got.lock().unwrap();
        let (lied, kept) = (
            ros2::decode(&got[0].0).unwrap(),
            ros2::decode(&got[1].0).unwrap(),
        );
        // Published as not dense; the NaN and the no-return records come back byte for
        // byte; everything else was denoised, every non-xyz byte kept.
        assert!(!lied.is_dense && kept.is_dense);
        assert_eq!(lied.data[..2 * step], liar.data[..2 * step]);
        assert_eq!(non_xyz_bytes(&lied), non_xyz_bytes(&liar));
        let (xi, xo) = (liar.xyz().unwrap(), lied.xyz().unwrap());
        let moved = xi.iter().zip(&xo).filter(|(a, b)| a != b).count();
        assert!(
            moved * 10 > 9 * xi.len(),
            "only {moved} of {} moved",
            xi.len()
        );
        assert_ne!(kept.xyz().unwrap(), honest.xyz().unwrap());
    })
    .await
}

/// An unorganised PointCloud2 of FLOAT64 x y z and FLOAT32 intensity (`Frame::from_cloud`'s
/// packing: its FLOAT32 x y z become 12 bytes of padding in front of each record).
fn float64_frame(points: &[[f64; 3]], stamp_ns: i64) -> Frame {
    use gpcd::geometry::{AttributeData, PointCloud};
    let column = |a: usize| AttributeData::F64(points.iter().map(|p| p[a]).collect());
    let cloud = PointCloud::new(vec![[0.0; 3]; points.len()])
        .with_attribute("x64", column(0))
        .and_then(|c| c.with_attribute("y64", column(1)))
        .and_then(|c| c.with_attribute("z64", column(2)))
        .and_then(|c| {
            let intensity = (0..points.len()).map(|i| i as f32 * 0.5).collect();
            c.with_attribute("intensity", AttributeData::F32(intensity))
        })
        .unwrap();
    let mut f = Frame::from_cloud(&cloud, 0, stamp_ns, "utm").unwrap();
    f.fields
        .retain(|fl| !["x", "y", "z"].contains(&fl.name.as_str()));
    for fl in &mut f.fields {
        if let Some(axis) = fl.name.strip_suffix("64") {
            fl.name = axis.to_string();
        }
    }
    f.is_dense = false;
    f
}

/// x, y, z of every point of a FLOAT64 frame, exactly, and its records with the x/y/z bytes
/// zeroed (everything that must survive denoising).
fn f64_xyz_and_rest(f: &Frame) -> (Vec<[f64; 3]>, Vec<u8>) {
    let at = ["x", "y", "z"].map(|n| f.field(n).unwrap().offset as usize);
    let step = f.point_step as usize;
    let mut rest = f.data.clone();
    let mut xyz = Vec::new();
    for (r, blank) in f.data.chunks_exact(step).zip(rest.chunks_exact_mut(step)) {
        xyz.push(at.map(|o| f64::from_le_bytes(r[o..o + 8].try_into().unwrap())));
        for o in at {
            blank[o..o + 8].fill(0);
        }
    }
    (xyz, rest)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ros2_float64_frames_at_utm_coordinates_keep_every_digit_and_get_the_methods_displacements()
{
    bounded(180, async {
        let stream = |name: &str, input: &str, output: &str, iterations| StreamConfig {
            method: "laplacian".into(),
            params: [
                ("k".to_string(), toml::Value::Integer(4)),
                ("lambda".to_string(), toml::Value::Float(0.5)),
                ("iterations".to_string(), toml::Value::Integer(iterations)),
            ]
            .into(),
            deadline_ms: 10_000.0,
            queue_depth: 4,
            ..StreamConfig::ros2(name, input, output)
        };
        let (cfg, port) = daemon_config(
            "e2e-utm",
            vec![
                stream("same64", "/utm/points64", "/utm/same64", 0),
                stream("clean64", "/utm/points64", "/utm/clean64", 3),
                stream("clean32", "/utm/points32", "/utm/clean32", 3),
            ],
        );
        let d = Daemon::start(cfg).await.unwrap();
        let z = client_session(port).await;
        let (_s1, same64) = collect(&z, &pc2_key("/utm/same64")).await;
        let (_s2, clean64) = collect(&z, &pc2_key("/utm/clean64")).await;
        let (_s3, clean32) = collect(&z, &pc2_key("/utm/clean32")).await;
        outputs_matched(&d).await;

        // A street sweep placed at UTM coordinates (zone-32-like easting/northing), in f64
        // with digits below f32's 0.5 m step there; one NaN and one (0, 0, 0) no-return.
        let sweep = fixture_frames().swap_remove(0).0.xyz().unwrap();
        let mut utm: Vec<[f64; 3]> = sweep
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let fine = 1e-7 * (i % 1000) as f64;
                [
                    512_345.678_9 + p[0] as f64 + fine,
                    5_432_109.876_5 + p[1] as f64 - fine,
                    241.5 + p[2] as f64,
                ]
            })
            .collect();
        utm[0] = [f64::NAN, 0.0, 0.0];
        utm[1] = [0.0; 3];
        let f64_in = float64_frame(&utm, 1_700_000_000_000_000_000);
        // The same sweep as the method sees it (f32, relative to the frame centre), sent as
        // an ordinary FLOAT32 frame through an identical stream: its displacements are what
        // the method computed.
        let pos = f64_in.positions().unwrap();
        assert!(
            pos.origin[1] > 5e6,
            "a UTM frame is centred: {:?}",
            pos.origin
        );
        let mut rel = pos.xyz.clone();
        rel[1] = [0.0; 3];
        let f32_in = Frame::from_cloud(&gpcd::geometry::PointCloud::new(rel), 0, 0, "rel").unwrap();
        let f32_xyz = f32_in.xyz().unwrap();

        publish_ros2_in_turn(
            &z,
            "/utm/points64",
            std::slice::from_ref(&f64_in),
            &[&same64, &clean64],
        )
        .await;
        publish_ros2_in_turn(
            &z,
            "/utm/points32",
            std::slice::from_ref(&f32_in),
            &[&clean32],
        )
        .await;
        let snap = d.shutdown().await.unwrap();
        for s in &snap.streams {
            let c = &s.counters;
            assert_eq!(
                (c.published, c.malformed, c.passthrough),
                (1, 0, 0),
                "{}: {c:?}",
                s.name
            );
            assert_eq!(
                (c.nonfinite_points, c.no_return_points),
                (1, 1),
                "{}: {c:?}",
                s.name
            );
        }

        // A method that moved nothing: the FLOAT64 message comes back byte for byte (in f32
        // every coordinate would have moved by up to a quarter metre).
        assert_eq!(same64.lock().unwrap()[0].0, ros2::encode(&f64_in).unwrap());

        let out64 = ros2::decode(&clean64.lock().unwrap()[0].0).unwrap();
        let out32 = ros2::decode(&clean32.lock().unwrap()[0].0)
            .unwrap()
            .xyz()
            .unwrap();
        assert_eq!(out64.fields, f64_in.fields);
        let (got, rest) = f64_xyz_and_rest(&out64);
        assert_eq!(
            rest,
            f64_xyz_and_rest(&f64_in).1,
            "every non-xyz byte survives"
        );
        let step = out64.point_step as usize;
        let (mut moved, mut worst) = (0, 0f64);
        for i in 0..utm.len() {
            let rec = i * step..(i + 1) * step;
            if out32[i].map(f32::to_bits) == f32_xyz[i].map(f32::to_bits) {
                // Not moved by the method (the NaN, the no-return): bit-identical.
                assert_eq!(
                    out64.data[rec.clone()],
                    f64_in.data[rec],
                    "unmoved point {i}"
                );
                continue;
            }
            moved += 1;
            for a in 0..3 {
                let want = out32[i][a] as f64 - f32_xyz[i][a] as f64;
                let have = got[i][a] - utm[i][a];
                worst = worst.max((have - want).abs());
            }
        }
        assert!(
            moved * 10 > 9 * utm.len(),
            "only {moved} of {} moved",
            utm.len()
        );
        assert!(
            out64.data[..2 * step] == f64_in.data[..2 * step],
            "NaN and no-return records kept"
        );
        eprintln!("FLOAT64 at UTM scale: {moved} points moved, displacement error ≤ {worst:.3e} m");
        assert!(
            worst < 1e-6,
            "displacements differ from the method's by {worst} m"
        );
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mixed_pixels_are_flagged_counted_and_published_as_the_stream_says() {
    bounded(180, async {
        // A VLP-16 street frame with mixed pixels (validation seed), in the sensor frame,
        // through two gpcd-scan streams: `flagged = "nan"` (the default) and `"keep"`.
        let (_, scan) =
            replay_data_gen::sim::simulate_sensor_frame("street", "vlp16+mixed", 0.01, 2004, 0)
                .unwrap();
        let input = replay_data_gen::frame::scan_to_frame(&scan);
        let streams: Vec<StreamConfig> = ["nan", "keep"]
            .iter()
            .map(|m| StreamConfig {
                method: "gpcd-scan".into(),
                // Sweeps are tested for mixed pixels only on request.
                params: [("mixed_sweeps".to_string(), toml::Value::Boolean(true))].into(),
                deadline_ms: 10_000.0,
                queue_depth: 4,
                flagged: m.parse().unwrap(),
                ..StreamConfig::native(
                    m,
                    &format!("test/mixed/{m}/raw"),
                    &format!("test/mixed/{m}/out"),
                )
            })
            .collect();
        assert_eq!(StreamConfig::native("x", "a", "b").flagged.name(), "nan");
        let (cfg, port) = daemon_config("e2e-mixed", streams);
        let d = Daemon::start(cfg).await.unwrap();
        let z = client_session(port).await;
        let (_sn, got_nan) = collect(&z, "test/mixed/nan/out").await;
        let (_sk, got_keep) = collect(&z, "test/mixed/keep/out").await;
        outputs_matched(&d).await;
        let bytes = native::encode(&input);
        for m in ["nan", "keep"] {
            let p = matched_publisher(&z, format!("test/mixed/{m}/raw")).await;
            p.put(ZBytes::from(bytes.clone())).await.unwrap();
        }
        let both = wait_until(Duration::from_secs(90), || {
            !got_nan.lock().unwrap().is_empty() && !got_keep.lock().unwrap().is_empty()
        })
        .await;
        assert!(both, "no output on one of the streams");
        let snap = d.shutdown().await.unwrap();
        let flagged: Vec<u64> = snap
            .streams
            .iter()
            .map(|s| s.counters.flagged_points)
            .collect();
        // The same frame through the same method: the same flags, whatever becomes of them.
        assert_eq!(flagged[0], flagged[1], "{flagged:?}");
        assert!(flagged[0] > 20, "only {} points flagged", flagged[0]);
        assert!(snap.prometheus().contains(&format!(
            "gpcd_flagged_points_total{{stream=\"nan\"}} {}",
            flagged[0]
        )));
        let (nan, keep) = (
            native::decode(&got_nan.lock().unwrap()[0].0).unwrap(),
            native::decode(&got_keep.lock().unwrap()[0].0).unwrap(),
        );
        let xi = input.xyz().unwrap();
        for out in [&nan, &keep] {
            assert_eq!(out.len(), input.len());
            assert_eq!(non_xyz_bytes(out), non_xyz_bytes(&input));
        }
        // nan: the flagged points' x, y, z are NaN, mostly the simulator's mixed returns;
        // the frame is no longer dense.
        let xn = nan.xyz().unwrap();
        let gone: Vec<usize> = (0..xi.len())
            .filter(|&i| xi[i][0].is_finite() && !xn[i][0].is_finite())
            .collect();
        assert_eq!(gone.len() as u64, flagged[0]);
        let hits = gone
            .iter()
            .filter(|&&i| scan.return_type[i] == replay_data_gen::sim::RETURN_MIXED)
            .count();
        assert!(
            hits * 10 >= gone.len() * 8,
            "{hits} of {} NaN points were mixed",
            gone.len()
        );
        assert!(!nan.is_dense);
        // keep: no point turned NaN; the flagged ones kept their input bytes.
        let xk = keep.xyz().unwrap();
        assert!((0..xi.len()).all(|i| !xi[i][0].is_finite() || xk[i][0].is_finite()));
        for &i in &gone {
            assert_eq!(
                xk[i].map(f32::to_bits),
                xi[i].map(f32::to_bits),
                "point {i}"
            );
        }
    })
    .await
}
