//! Several daemons behind one zenoh router (the topology of docs/deploy-multihost.md in
//! miniature): two `gpcd daemon` processes in client mode, each owning the stream its config
//! names; a router session opened by the test stands in for zenohd / rmw_zenohd.
#![cfg(feature = "daemon")]

mod daemon_support;

use daemon_support::*;
use gpcd::io::frame::{Frame, native};
use std::path::{Path, PathBuf};
use std::time::Duration;
use zenoh::bytes::ZBytes;

/// A zenoh router on a free loopback port (multicast off).
async fn router() -> (zenoh::Session, u16) {
    let port = free_port();
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"router\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("listen/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]"))
        .unwrap();
    (zenoh::open(c).await.expect("router session"), port)
}

/// Writes the config of one compute box: node `name`, a client of the router, one native
/// stream `vehicle/lidar/<lidar>/raw` → `…/denoised`.
fn box_config(dir: &Path, name: &str, router: u16, lidar: &str) -> PathBuf {
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(
        &p,
        format!(
            "[node]\nname = \"{name}\"\ncompute_threads = 1\ndrain_timeout_ms = 10000\n\
             [zenoh]\nmode = \"client\"\nconnect = [\"tcp/127.0.0.1:{router}\"]\n\
             [metrics]\nlog_interval_s = 0\n\
             [[stream]]\nname = \"{lidar}\"\ninput = \"vehicle/lidar/{lidar}/raw\"\n\
             output = \"vehicle/lidar/{lidar}/denoised\"\nmethod = \"laplacian\"\n\
             params = {{ k = 4, lambda = 0.5, iterations = 3 }}\ndeadline_ms = 10000.0\n\
             queue_depth = 16\ncongestion_control = \"block\"\n"
        ),
    )
    .unwrap();
    p
}

fn spawn_box(config: &Path) -> std::process::Child {
    std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .args(["daemon", "--config"])
        .arg(config)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// The counter after `key` in a daemon's exit summary line for `stream`.
fn summary(stderr: &str, stream: &str, key: &str) -> u64 {
    let line = stderr
        .lines()
        .find(|l| l.starts_with(&format!("{stream}: received")))
        .unwrap_or_else(|| panic!("no summary of {stream} in {stderr}"));
    let rest = &line[line.find(key).unwrap() + key.len()..];
    rest.split_whitespace().next().unwrap().parse().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_daemons_behind_a_router_each_clean_their_own_stream_once() {
    bounded(180, async {
        let dir = scratch_dir("gpcd-multihost");
        let (_router, port) = router().await;
        let a = spawn_box(&box_config(&dir, "box-a", port, "front"));
        let b = spawn_box(&box_config(&dir, "box-b", port, "rear"));
        let z = client_as(port, None).await.unwrap();

        // Liveliness says which daemon serves what.
        let serving = vec![
            "gpcd/node/box-a/serves/vehicle/lidar/front/denoised".to_string(),
            "gpcd/node/box-b/serves/vehicle/lidar/rear/denoised".to_string(),
        ];
        let up = tokens_become(
            &z,
            "gpcd/node/*/serves/**",
            &serving,
            Duration::from_secs(60),
        )
        .await;
        assert!(up, "{:?}", alive_tokens(&z, "gpcd/node/*/serves/**").await);

        // A third box configured for an output box-a already serves refuses to start.
        let dup = spawn_box(&box_config(&dir, "box-c", port, "front"));
        let out = tokio::task::spawn_blocking(move || dup.wait_with_output())
            .await
            .unwrap()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(
            err.contains("already served by gpcd node \"box-a\""),
            "{err}"
        );

        let (_sf, front) = collect(&z, "vehicle/lidar/front/denoised").await;
        let (_sr, rear) = collect(&z, "vehicle/lidar/rear/denoised").await;
        let pf = matched_publisher(&z, "vehicle/lidar/front/raw".into()).await;
        let pr = matched_publisher(&z, "vehicle/lidar/rear/raw".into()).await;
        let frames: Vec<Frame> = fixture_frames().into_iter().map(|(f, _)| f).collect();
        let frame = |seq: u64| {
            let mut f = frames[seq as usize % frames.len()].clone();
            f.seq = seq;
            ZBytes::from(native::encode(&f))
        };
        let n = 6u64;
        for seq in 1..=n {
            pf.put(frame(seq)).await.unwrap();
            pr.put(frame(seq)).await.unwrap();
            tokio::time::sleep(Duration::from_millis(40)).await;
        }
        let both = wait_until(Duration::from_secs(60), || {
            front.lock().unwrap().len() as u64 >= n && rear.lock().unwrap().len() as u64 >= n
        })
        .await;
        assert!(
            both,
            "front {:?} rear {:?}",
            output_seqs(&front),
            output_seqs(&rear)
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
        // Every frame of both streams cleaned exactly once.
        let all: Vec<u64> = (1..=n).collect();
        assert_eq!(
            (output_seqs(&front), output_seqs(&rear)),
            (all.clone(), all)
        );
        for got in [&front, &rear] {
            for (bytes, _) in got.lock().unwrap().iter() {
                let out = native::decode(bytes).unwrap();
                let inp = &frames[out.seq as usize % frames.len()];
                assert_eq!(out.len(), inp.len());
                assert_ne!(out.xyz().unwrap(), inp.xyz().unwrap(), "frame {}", out.seq);
            }
        }

        // Stopping box-a: its serves token goes, box-b's stream goes on untouched.
        terminate(&a);
        let err_a = exits_cleanly(a).await;
        assert_eq!(summary(&err_a, "front", "published "), n, "{err_a}");
        let down = tokens_become(
            &z,
            "gpcd/node/*/serves/**",
            &serving[1..],
            Duration::from_secs(30),
        )
        .await;
        assert!(
            down,
            "{:?}",
            alive_tokens(&z, "gpcd/node/*/serves/**").await
        );
        let m = 4u64;
        for seq in n + 1..=n + m {
            let _ = pf.put(frame(seq)).await; // nobody serves front any more
            pr.put(frame(seq)).await.unwrap();
            tokio::time::sleep(Duration::from_millis(40)).await;
        }
        assert!(
            wait_until(Duration::from_secs(60), || rear.lock().unwrap().len()
                as u64
                == n + m)
            .await,
            "rear {:?}",
            output_seqs(&rear)
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert_eq!(output_seqs(&rear), (1..=n + m).collect::<Vec<_>>());
        assert_eq!(front.lock().unwrap().len() as u64, n);
        terminate(&b);
        let err_b = exits_cleanly(b).await;
        for (key, want) in [("received ", n + m), ("published ", n + m), ("dropped ", 0)] {
            assert_eq!(summary(&err_b, "rear", key), want, "{key}: {err_b}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    })
    .await
}
