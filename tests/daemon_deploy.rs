//! Deployment-facing behaviour of the daemon: Prometheus histograms and drop reasons, the
//! `/healthz` and `/readyz` probes, systemd's notification protocol, JSON logs, the binary
//! running from an empty directory (as in the container image) and the shipped deployment
//! files' daemon arguments.
#![cfg(feature = "daemon")]

mod daemon_support;

use daemon_support::*;
use gpcd::io::frame::native;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::bytes::ZBytes;

/// A fresh, empty scratch folder for test `name`.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gpcd-deploy-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The status line of an HTTP response (`HTTP/1.1 200 OK` → `200`).
fn status(resp: &str) -> &str {
    resp.split_whitespace().nth(1).unwrap_or("")
}

/// Sends SIGTERM to `child`.
fn terminate(child: &std::process::Child) {
    let ok = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill -TERM failed");
}

/// Notification datagrams on `sock` until one equal to or starting with `until` arrives
/// (included), each at most `limit` after the previous; panics on a timeout.
async fn notifications_until(sock: &Arc<UnixDatagram>, until: &'static str) -> Vec<String> {
    let sock = sock.clone();
    tokio::task::spawn_blocking(move || {
        sock.set_read_timeout(Some(Duration::from_secs(30)))
            .unwrap();
        let mut seen = Vec::new();
        let mut buf = [0u8; 512];
        loop {
            let n = sock
                .recv(&mut buf)
                .unwrap_or_else(|e| panic!("no {until:?} after {seen:?}: {e}"));
            let msg = String::from_utf8_lossy(&buf[..n]).into_owned();
            let done = msg.starts_with(until);
            seen.push(msg);
            if done {
                return seen;
            }
        }
    })
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prometheus_histograms_count_every_published_frame_and_the_probes_answer() {
    bounded(120, async {
        let (d, port) = observed_daemon("prom", "test/prom").await;
        let addr = d.prometheus_addr().unwrap();
        let get = move |path: &'static str| {
            tokio::task::spawn_blocking(move || http_get(addr, path).unwrap())
        };
        assert_eq!(status(&get("/healthz").await.unwrap()), "200");
        let ready = get("/readyz").await.unwrap();
        assert_eq!(status(&ready), "200", "{ready}");
        assert_eq!(d.not_ready(), None);

        let z = client_session(port).await;
        let p = matched_publisher(&z, "test/prom/raw".into()).await;
        let frames = fixture_frames();
        for (f, _) in frames.iter().cycle().take(3) {
            p.put(ZBytes::from(native::encode(f))).await.unwrap();
        }
        p.put(ZBytes::from(b"junk".to_vec())).await.unwrap();
        let done = wait_until(Duration::from_secs(60), || {
            let c = &d.snapshot().streams[0].counters;
            c.published == 3 && c.malformed == 1
        })
        .await;
        assert!(done, "{:?}", d.snapshot().streams[0].counters);

        let text = get("/metrics").await.unwrap();
        assert_eq!(status(&text), "200", "{text}");
        let body = text.split("\r\n\r\n").nth(1).unwrap();
        let samples = prom_samples(body);
        let one = |name: &str, labels: &[(&str, &str)]| -> f64 {
            let hits: Vec<_> = samples
                .iter()
                .filter(|s| {
                    s.name == name
                        && labels
                            .iter()
                            .all(|(k, v)| s.labels.get(*k).map(String::as_str) == Some(*v))
                })
                .collect();
            assert_eq!(hits.len(), 1, "{name} {labels:?} in {body}");
            hits[0].value
        };
        // Every stage: cumulative buckets in increasing `le`, the +Inf bucket equal to _count.
        let published = d.snapshot().streams[0].counters.published as f64;
        for (stage, want) in [("e2e", published), ("compute", 3.0), ("queue", 4.0)] {
            let mut buckets: Vec<(f64, f64)> = samples
                .iter()
                .filter(|s| {
                    s.name == "gpcd_latency_seconds_bucket"
                        && s.labels["stream"] == "front"
                        && s.labels["stage"] == stage
                })
                .map(|s| {
                    let le = &s.labels["le"];
                    let le = if le == "+Inf" {
                        f64::INFINITY
                    } else {
                        le.parse().unwrap()
                    };
                    (le, s.value)
                })
                .collect();
            assert!(buckets.len() > 10, "{stage}: {buckets:?}");
            let order: Vec<f64> = buckets.iter().map(|b| b.0).collect();
            buckets.sort_by(|a, b| a.0.total_cmp(&b.0));
            assert_eq!(order, buckets.iter().map(|b| b.0).collect::<Vec<_>>());
            assert!(
                buckets.windows(2).all(|w| w[0].1 <= w[1].1),
                "{stage} buckets not cumulative: {buckets:?}"
            );
            let count = one("gpcd_latency_seconds_count", &[("stage", stage)]);
            assert_eq!(buckets.last().unwrap(), &(f64::INFINITY, count), "{stage}");
            // e2e: one sample per published frame; queue: every frame taken from the queue.
            assert_eq!(count, want, "{stage}");
            let sum = one("gpcd_latency_seconds_sum", &[("stage", stage)]);
            assert!(sum > 0.0 && sum < count * 5.0, "{stage} sum {sum}");
        }
        let drop = |reason| one("gpcd_frames_dropped_total", &[("reason", reason)]);
        assert_eq!(drop("malformed"), 1.0);
        assert_eq!(drop("stale") + drop("overrun") + drop("shutdown"), 0.0);
        assert_eq!(drop("publish_error"), 0.0);
        assert_eq!(
            one(
                "gpcd_build_info",
                &[("version", env!("CARGO_PKG_VERSION")), ("node", "prom")]
            ),
            1.0
        );
        assert_eq!(one("gpcd_ready", &[]), 1.0);
        d.shutdown().await.unwrap();
        assert!(
            tokio::task::spawn_blocking(move || http_get(addr, "/healthz"))
                .await
                .unwrap()
                .is_err(),
            "the endpoint outlived the daemon"
        );
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn under_systemd_the_daemon_notifies_ready_feeds_the_watchdog_and_logs_json() {
    bounded(120, async {
        let dir = scratch("notify");
        let path = dir.join("notify.sock");
        let sock = Arc::new(UnixDatagram::bind(&path).unwrap());
        let (mut cmd, _port) = daemon_command("notify");
        cmd.args(["--log", "info", "--log-format", "json"])
            .env("NOTIFY_SOCKET", &path)
            .env("WATCHDOG_USEC", "200000")
            .env_remove("WATCHDOG_PID")
            .env_remove("RUST_LOG");
        let child = cmd.spawn().unwrap();
        let first = notifications_until(&sock, "READY=1").await;
        assert_eq!(first.len(), 1, "READY=1 must come first: {first:?}");
        assert!(first[0].contains("STATUS=serving 1 stream"), "{first:?}");
        // Every 100 ms (half of WATCHDOG_USEC) while the worker is alive.
        let t0 = Instant::now();
        for _ in 0..3 {
            assert_eq!(notifications_until(&sock, "WATCHDOG=1").await.len(), 1);
        }
        let took = t0.elapsed();
        assert!(took < Duration::from_secs(5), "3 pings took {took:?}");
        terminate(&child);
        let tail = notifications_until(&sock, "STOPPING=1").await;
        assert!(
            tail[..tail.len() - 1].iter().all(|m| m == "WATCHDOG=1"),
            "{tail:?}"
        );
        let err = exits_cleanly(child).await;

        // --log-format json: every stderr line is one JSON object with level, target and
        // fields, including the daemon's own final summary.
        let lines: Vec<serde_json::Value> = err
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l:?}")))
            .collect();
        assert!(lines.len() >= 3, "{err}");
        for l in &lines {
            assert!(l["level"].is_string() && l["target"].is_string(), "{l}");
            assert!(l["fields"]["message"].is_string(), "{l}");
        }
        let has = |target: &str, msg: &str| {
            lines
                .iter()
                .any(|l| l["target"] == target && l["fields"]["message"] == msg)
        };
        assert!(has("gpcd_daemon", "daemon running"), "{err}");
        assert!(has("gpcd_daemon", "feeding the systemd watchdog"), "{err}");
        let summary = lines
            .iter()
            .find(|l| l["fields"]["message"] == "stream summary")
            .unwrap_or_else(|| panic!("no summary in {err}"));
        assert_eq!(summary["fields"]["stream"], "front");
        assert_eq!(summary["fields"]["received"], 0);
        // The one error line of a refused config is a JSON object too (exit code 2).
        let bad = std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"))
            .args([
                "--log-format",
                "json",
                "daemon",
                "--set",
                "stream.0.deadline_ms=-1",
            ])
            .output()
            .unwrap();
        assert_eq!(bad.status.code(), Some(2));
        let err = String::from_utf8_lossy(&bad.stderr);
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        let line: serde_json::Value = serde_json::from_str(err.trim_end()).unwrap();
        assert_eq!(line["level"], "ERROR", "{line}");
        let msg = line["fields"]["message"].as_str().unwrap();
        assert!(msg.contains("deadline_ms"), "{line}");
        std::fs::remove_dir_all(&dir).unwrap();
    })
    .await
}

/// What the container image runs: the binary alone, in a folder without `models/` or
/// `config/` (weights and the default config are compiled in), probed over HTTP and asked
/// for its stats with `--query-stats`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_alone_serves_from_an_empty_folder_and_answers_query_stats() {
    bounded(120, async {
        let dir = scratch("alone");
        let http = std::net::SocketAddr::from(([127, 0, 0, 1], free_port()));
        let (mut cmd, port) = daemon_command("alone");
        cmd.args(["--prometheus", &http.to_string()])
            .current_dir(&dir)
            .env("GPCD_SHARED_DIR", dir.join("no-shared"));
        let child = cmd.spawn().unwrap();
        let ready = wait_until_async(Duration::from_secs(60), || async move {
            tokio::task::spawn_blocking(move || http_get(http, "/readyz"))
                .await
                .unwrap()
                .is_ok_and(|r| status(&r) == "200")
        })
        .await;
        assert!(ready, "/readyz never answered 200");
        let health = tokio::task::spawn_blocking(move || http_get(http, "/healthz"))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(status(&health), "200", "{health}");

        let query = std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"))
            .args(["daemon", "--query-stats", "--connect"])
            .arg(format!("tcp/127.0.0.1:{port}"))
            .current_dir(&dir)
            .output();
        let out = tokio::task::spawn_blocking(move || query.unwrap())
            .await
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{stdout} {:?}", out);
        let node = serde_json::Deserializer::from_str(&stdout)
            .into_iter::<serde_json::Value>()
            .map(|v| v.unwrap())
            .find(|v| v["node"] == "alone")
            .unwrap_or_else(|| panic!("node alone not in {stdout}"));
        assert_eq!(node["ready"], true, "{node}");
        assert_eq!(node["build"]["version"], env!("CARGO_PKG_VERSION"));
        assert!(node["build"]["cpu_path"].is_string(), "{node}");
        assert_eq!(node["streams"][0]["method"], "gpcd-scan", "{node}");
        terminate(&child);
        exits_cleanly(child).await;
        assert!(
            std::fs::read_dir(&dir).unwrap().next().is_none(),
            "the daemon wrote into its working folder"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    })
    .await
}

/// `gpcd daemon --check` with the given arguments (from the repository root): the resolved
/// configuration it prints.
fn check(args: &[String]) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"))
        .arg("daemon")
        .args(args)
        .arg("--check")
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

#[test]
fn the_shipped_deployment_files_pass_the_daemon_check() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // The systemd unit's ExecStart arguments, with its config path pointed at the repo's.
    let unit = std::fs::read_to_string(root.join("deploy/systemd/gpcd.service")).unwrap();
    let exec = unit
        .lines()
        .find_map(|l| l.strip_prefix("ExecStart="))
        .expect("ExecStart in the unit");
    let mut words = exec.split_whitespace().map(|w| {
        w.replace("/etc/gpcd/daemon.toml", "config/daemon.toml")
            .to_string()
    });
    assert!(words.next().is_some_and(|bin| bin.ends_with("/gpcd")));
    let args: Vec<String> = words.collect();
    assert_eq!(args.first().map(String::as_str), Some("daemon"), "{exec}");
    assert!(check(&args[1..]).contains("[node]"));
    // The ROS 2 launch file's config: a ros2 stream on the rmw_zenoh router.
    let ros = check(&["--config".into(), "deploy/ros2/gpcd-ros2.toml".into()]);
    assert!(ros.contains("encoding = \"ros2\""), "{ros}");
    assert!(ros.contains("tcp/127.0.0.1:7447"), "{ros}");
}
