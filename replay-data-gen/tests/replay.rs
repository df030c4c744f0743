//! Replay over an in-process zenoh peer pair on loopback: every frame arrives once, in order.
#![cfg(feature = "zenoh")]

use gpcd_core::io::frame::native;
use replay_data_gen::replay::{ReplayConfig, Replayer, WireEncoding, peer_config};
use std::time::Duration;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_delivers_every_frame_once_in_order() {
    let frames = replay_data_gen::simulate("street-small", "hokuyo", 3, 7).unwrap();
    assert!(frames.iter().all(|f| !f.is_empty()));
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let publisher = zenoh::open(peer_config(std::slice::from_ref(&ep), &[]).unwrap())
        .await
        .unwrap();
    let subscriber_session = zenoh::open(peer_config(&[], std::slice::from_ref(&ep)).unwrap())
        .await
        .unwrap();
    let key = "test/replay/raw";
    let sub = subscriber_session.declare_subscriber(key).await.unwrap();
    let mut rep = Replayer::new(
        &publisher,
        ReplayConfig {
            key: key.into(),
            rate_hz: 40.0,
            encoding: WireEncoding::Native,
            restamp: true,
            lossless: true,
        },
    )
    .await
    .unwrap();
    assert!(
        rep.wait_for_subscriber(Duration::from_secs(10))
            .await
            .unwrap()
    );
    let t0 = std::time::Instant::now();
    let stats = rep.run(&frames, Some(2)).await.unwrap();
    let took = t0.elapsed().as_secs_f64();
    assert_eq!(stats.published, 6);
    // Six frames at 40 Hz: the last leaves 5 periods after the first.
    assert!(took >= 5.0 / 40.0 - 0.005, "paced: {took}");
    let mut got = Vec::new();
    while got.len() < 6 {
        match tokio::time::timeout(Duration::from_secs(5), sub.recv_async()).await {
            Ok(Ok(sample)) => got.push(native::decode(&sample.payload().to_bytes()).unwrap()),
            _ => break,
        }
    }
    assert_eq!(got.len(), 6, "every frame arrives");
    // Nothing more (no duplicates).
    assert!(
        tokio::time::timeout(Duration::from_millis(300), sub.recv_async())
            .await
            .is_err()
    );
    for (i, f) in got.iter().enumerate() {
        assert_eq!(f.seq, i as u64 + 1, "in order, renumbered from 1");
        assert_eq!(f.data, frames[i % 3].data, "payload intact");
        assert_eq!(f.fields, frames[i % 3].fields);
    }
    assert!(got.windows(2).all(|w| w[1].stamp_ns > w[0].stamp_ns));
    rep.close().unwrap();
    subscriber_session.close().await.unwrap();
    publisher.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ros2_encoding_carries_pointcloud2_cdr_and_the_rmw_attachment() {
    use gpcd_core::io::frame::ros2::{Attachment, TopicKey};
    let frames = replay_data_gen::simulate("street-small", "hokuyo", 2, 3).unwrap();
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let a = zenoh::open(peer_config(std::slice::from_ref(&ep), &[]).unwrap())
        .await
        .unwrap();
    let b = zenoh::open(peer_config(&[], std::slice::from_ref(&ep)).unwrap())
        .await
        .unwrap();
    let key = replay_data_gen::replay::ros2_topic_key(0, "/points_raw").unwrap();
    assert!(key.starts_with("0/points_raw/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_"));
    // Subscribe as a ROS-side reader would: any type hash.
    let sub = b
        .declare_subscriber(
            TopicKey::pointcloud2(0, "/points_raw")
                .unwrap()
                .subscribe_expr(),
        )
        .await
        .unwrap();
    let mut rep = Replayer::new(
        &a,
        ReplayConfig {
            key,
            rate_hz: 50.0,
            encoding: WireEncoding::Ros2,
            restamp: true,
            lossless: true,
        },
    )
    .await
    .unwrap();
    assert!(
        rep.wait_for_subscriber(Duration::from_secs(10))
            .await
            .unwrap()
    );
    rep.run(&frames, Some(1)).await.unwrap();
    for (i, f) in frames.iter().enumerate() {
        let s = tokio::time::timeout(Duration::from_secs(5), sub.recv_async())
            .await
            .unwrap()
            .unwrap();
        let msg = gpcd_core::io::frame::ros2::decode(&s.payload().to_bytes()).unwrap();
        let att = Attachment::decode(&s.attachment().unwrap().to_bytes()).unwrap();
        assert_eq!(att.seq, i as i64 + 1);
        assert_eq!(att.source_timestamp_ns, msg.stamp_ns);
        assert_eq!(msg.data, f.data);
        assert_eq!(msg.fields, f.fields);
        assert_eq!(
            (msg.width, msg.height, &msg.frame_id),
            (f.width, f.height, &f.frame_id)
        );
    }
    rep.close().unwrap();
    b.close().await.unwrap();
    a.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_refuses_bad_settings() {
    let s = zenoh::open(peer_config(&[], &[]).unwrap()).await.unwrap();
    let cfg = |rate: f64, key: &str| ReplayConfig {
        key: key.into(),
        rate_hz: rate,
        encoding: WireEncoding::Native,
        restamp: true,
        lossless: false,
    };
    assert!(Replayer::new(&s, cfg(0.0, "a/b")).await.is_err());
    assert!(Replayer::new(&s, cfg(f64::NAN, "a/b")).await.is_err());
    assert!(Replayer::new(&s, cfg(10.0, "a//b")).await.is_err());
    let mut r = Replayer::new(&s, cfg(10.0, "a/b")).await.unwrap();
    assert!(r.run(&[], Some(1)).await.is_err());
    s.close().await.unwrap();
}
