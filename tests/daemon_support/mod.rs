//! Shared helpers of the daemon tests: loopback sessions on free ports, waiting with a
//! bound, parameters for LiDAR frames, and Chamfer through `gpcd::metrics`.
#![allow(dead_code)]

use gpcd::daemon::{DaemonConfig, StreamConfig};
use gpcd::geometry::Point3;
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Samples collected by [`collect`]: payload and attachment, in arrival order.
pub type Received = Arc<Mutex<Vec<(Vec<u8>, Option<Vec<u8>>)>>>;

/// A subscriber on `key` collecting every sample's payload and attachment.
pub async fn collect(s: &zenoh::Session, key: &str) -> (zenoh::pubsub::Subscriber<()>, Received) {
    let got: Received = Arc::default();
    let g = got.clone();
    let sub = s
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            let att = sample.attachment().map(|a| a.to_bytes().into_owned());
            g.lock()
                .unwrap()
                .push((sample.payload().to_bytes().into_owned(), att));
        })
        .await
        .unwrap();
    (sub, got)
}

/// The sequence numbers of the native frames collected so far, in arrival order.
pub fn output_seqs(got: &Received) -> Vec<u64> {
    got.lock()
        .unwrap()
        .iter()
        .map(|(b, _)| gpcd::io::frame::native::decode(b).unwrap().seq)
        .collect()
}

/// A fresh, empty scratch folder under the system's temporary folder, named `<tag>-<random>`.
pub fn scratch_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("{tag}-{}", gpcd::util::unique::random_suffix()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Waits for a daemon child process; asserts it exited with success; returns its stderr.
pub async fn exits_cleanly(child: std::process::Child) -> String {
    let out = tokio::task::spawn_blocking(move || child.wait_with_output())
        .await
        .unwrap()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{:?}: {err}", out.status);
    err
}

/// Sends SIGTERM to a child process.
pub fn terminate(child: &std::process::Child) {
    let ok = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill -TERM {} failed", child.id());
}

/// The keys of every liveliness token alive under `key_expr`, sorted.
pub async fn alive_tokens(s: &zenoh::Session, key_expr: &str) -> Vec<String> {
    let replies = s
        .liveliness()
        .get(key_expr.to_string())
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let mut keys = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(sample) = r.result() {
            keys.push(sample.key_expr().as_str().to_string());
        }
    }
    keys.sort();
    keys
}

/// A TCP port that was free a moment ago on 127.0.0.1.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("no free loopback port")
}

/// A daemon config on a fresh loopback port (multicast off), with `streams`.
///
/// Outputs are published with `block` so tests can count every output at the subscriber
/// even on a saturated CI machine (with `drop`, zenoh may shed a frame there, unseen by the
/// daemon); the flood test switches back to the default `drop`.
pub fn daemon_config(name: &str, mut streams: Vec<StreamConfig>) -> (DaemonConfig, u16) {
    let port = free_port();
    for s in &mut streams {
        s.congestion_control = gpcd::daemon::config::Congestion::Block;
    }
    let mut c = DaemonConfig {
        streams,
        ..DaemonConfig::default()
    };
    c.node.name = name.into();
    c.node.compute_threads = 2;
    c.node.drain_timeout_ms = 10_000;
    c.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    c.zenoh.multicast_scouting = false;
    c.metrics.log_interval_s = 0;
    (c, port)
}

/// `gpcd daemon` (the shipped config) as a child process on a free loopback port, named
/// `node`, with stderr captured.
pub fn daemon_binary(node: &str) -> (std::process::Child, u16) {
    let (mut c, port) = daemon_command(node);
    (c.spawn().unwrap(), port)
}

/// The command [`daemon_binary`] runs, to add arguments or environment before spawning it.
pub fn daemon_command(node: &str) -> (std::process::Command, u16) {
    let port = free_port();
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_gpcd"));
    c.args([
        "daemon",
        "--listen",
        &format!("tcp/127.0.0.1:{port}"),
        "--set",
        &format!("node.name={node}"),
    ])
    .stderr(std::process::Stdio::piped());
    (c, port)
}

/// `GET path` over HTTP/1.1 from `addr` (blocking): the whole response, head included.
pub fn http_get(addr: std::net::SocketAddr, path: &str) -> std::io::Result<String> {
    use std::io::{Read, Write};
    let mut c = std::net::TcpStream::connect(addr)?;
    c.set_read_timeout(Some(Duration::from_secs(10)))?;
    c.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes())?;
    let mut s = String::new();
    c.read_to_string(&mut s)?;
    Ok(s)
}

/// `base` running the LiDAR Laplacian of [`lidar_params`] under `deadline_ms` with a
/// latest-wins queue of `queue_depth` frames.
pub fn laplacian_stream(base: StreamConfig, deadline_ms: f64, queue_depth: usize) -> StreamConfig {
    StreamConfig {
        method: "laplacian".into(),
        params: lidar_params(),
        deadline_ms,
        queue_depth,
        ..base
    }
}

/// A daemon named `name` with one native stream `front` (`<prefix>/raw` → `<prefix>/out`,
/// the LiDAR Laplacian of [`lidar_params`], 5 s deadline, queue of 8) and its HTTP endpoint
/// (`/metrics`, `/healthz`, `/readyz`) on a free loopback port; with its zenoh port.
pub async fn observed_daemon(name: &str, prefix: &str) -> (gpcd::daemon::Daemon, u16) {
    let (mut cfg, port) = daemon_config(
        name,
        vec![laplacian_stream(
            StreamConfig::native("front", &format!("{prefix}/raw"), &format!("{prefix}/out")),
            5000.0,
            8,
        )],
    );
    cfg.metrics.prometheus_listen = "127.0.0.1:0".into();
    (gpcd::daemon::Daemon::start(cfg).await.unwrap(), port)
}

/// A peer session that connects to the daemon at `port` (no listening, no multicast).
pub async fn client_session(port: u16) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("listen/endpoints", "[]").unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]"))
        .unwrap();
    zenoh::open(c).await.expect("open test session")
}

/// A client session authenticating as `user` (no credentials with `None`) to the daemon (or
/// router) at `port`.
pub async fn client_as(port: u16, user: Option<(&str, &str)>) -> zenoh::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]"))
        .unwrap();
    if let Some((u, p)) = user {
        c.insert_json5("transport/auth/usrpwd/user", &format!("\"{u}\""))
            .unwrap();
        c.insert_json5("transport/auth/usrpwd/password", &format!("\"{p}\""))
            .unwrap();
    }
    zenoh::open(c).await
}

/// Polls `cond` every 20 ms until it holds or `limit` passes; returns whether it held.
pub async fn wait_until<F: FnMut() -> bool>(limit: Duration, mut cond: F) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if cond() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    cond()
}

/// Runs `f` with a hard time bound so a hung test fails instead of blocking CI.
pub async fn bounded<T>(secs: u64, f: impl Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(secs), f)
        .await
        .unwrap_or_else(|_| panic!("test exceeded {secs} s"))
}

/// Waits until every stream of `d` sees a subscriber on its output.
pub async fn outputs_matched(d: &gpcd::daemon::Daemon) {
    let ok = wait_until(Duration::from_secs(20), || {
        d.snapshot().streams.iter().all(|s| s.output_matched)
    })
    .await;
    assert!(ok, "the daemon never saw the test's output subscribers");
}

/// A publisher that waits (Block) rather than drops, once a subscriber matches.
pub async fn matched_publisher(
    s: &zenoh::Session,
    key: String,
) -> zenoh::pubsub::Publisher<'static> {
    let p = s
        .declare_publisher(key)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .expect("declare publisher");
    let t0 = Instant::now();
    while !p
        .matching_status()
        .await
        .map(|m| m.matching())
        .unwrap_or(false)
    {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "daemon never subscribed"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    p
}

/// Puts `n` copies of `frame` (seq 1..=n), 50 ms apart, through `good` and through each of
/// `forged` (peers the daemon must not hear), waits up to 30 s for `n` outputs in `seen`,
/// then shuts `d` down. Returns whether all `n` arrived and the first stream's counters.
pub async fn send_good_and_forged(
    d: gpcd::daemon::Daemon,
    good: &zenoh::pubsub::Publisher<'_>,
    forged: &[zenoh::pubsub::Publisher<'_>],
    frame: &gpcd::io::frame::Frame,
    n: u64,
    seen: &Received,
) -> (bool, gpcd::daemon::stats::CounterSnapshot) {
    for seq in 1..=n {
        let mut g = frame.clone();
        g.seq = seq;
        let bytes = gpcd::io::frame::native::encode(&g);
        for f in forged {
            f.put(bytes.clone()).await.unwrap();
        }
        good.put(bytes).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let ok = wait_until(Duration::from_secs(30), || {
        seen.lock().unwrap().len() as u64 == n
    })
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let snap = d.shutdown().await.unwrap();
    (ok, snap.streams[0].counters.clone())
}

/// Chamfer distance ([`gpcd::metrics::chamfer`]) over the finite points of both clouds.
pub fn chamfer(a: &[Point3], b: &[Point3]) -> f64 {
    let fin = |p: &[Point3]| -> Vec<Point3> {
        p.iter()
            .copied()
            .filter(|q| q.iter().all(|c| c.is_finite()))
            .collect()
    };
    gpcd::metrics::chamfer(&fin(a), &fin(b)).expect("chamfer of two non-empty clouds")
}

/// Laplacian parameters for ring-structured LiDAR frames: k = 4, λ = 0.5, 3 iterations (with
/// `method: "laplacian"`; a stream's default method is gpcd-scan).
pub fn lidar_params() -> std::collections::BTreeMap<String, toml::Value> {
    [
        ("k".to_string(), toml::Value::Integer(4)),
        ("lambda".to_string(), toml::Value::Float(0.5)),
        ("iterations".to_string(), toml::Value::Integer(3)),
    ]
    .into()
}

/// Like [`wait_until`] with an async condition.
pub async fn wait_until_async<F, Fut>(limit: Duration, mut cond: F) -> bool
where
    F: FnMut() -> Fut,
    Fut: Future<Output = bool>,
{
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if cond().await {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    false
}

/// The replay-data-gen fixture frames (`tests/fixtures/replay/frame_*.gpcf`, in name order)
/// with their ground truth (the `clean_x/y/z` fields).
pub fn fixture_frames() -> Vec<(gpcd::io::frame::Frame, Vec<Point3>)> {
    let dir = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/replay"
    ));
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .expect("tests/fixtures/replay")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "gpcf"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no fixture frames in {}", dir.display());
    files
        .iter()
        .map(|p| {
            let f = gpcd::io::frame::native::decode(&std::fs::read(p).unwrap()).unwrap();
            let c = f.to_cloud().unwrap();
            let col = |n: &str| match c.attribute(n) {
                Some(gpcd::geometry::AttributeData::F32(v)) => v.clone(),
                other => panic!("fixture field {n}: {other:?}"),
            };
            let (x, y, z) = (col("clean_x"), col("clean_y"), col("clean_z"));
            let gt = (0..x.len()).map(|i| [x[i], y[i], z[i]]).collect();
            (f, gt)
        })
        .collect()
}

/// A Replayer on `session` publishing on `key` at `rate_hz`, restamping frames (seq from 1,
/// stamp = publish time), once the daemon subscribes.
pub async fn replayer(
    session: &zenoh::Session,
    key: &str,
    rate_hz: f64,
    encoding: replay_data_gen::replay::WireEncoding,
) -> replay_data_gen::replay::Replayer {
    let r = replay_data_gen::replay::Replayer::new(
        session,
        replay_data_gen::replay::ReplayConfig {
            key: key.to_string(),
            rate_hz,
            encoding,
            restamp: true,
            // Tests count every frame: wait rather than drop when the CPU is busy.
            lossless: true,
        },
    )
    .await
    .expect("replayer");
    assert!(
        r.wait_for_subscriber(Duration::from_secs(20))
            .await
            .unwrap(),
        "the daemon never subscribed to {key}"
    );
    r
}

/// Waits until the liveliness tokens alive under `key_expr` are exactly `want` (any order);
/// returns whether they became so within `limit`.
pub async fn tokens_become(
    s: &zenoh::Session,
    key_expr: &str,
    want: &[String],
    limit: Duration,
) -> bool {
    let mut want = want.to_vec();
    want.sort();
    let t0 = Instant::now();
    loop {
        if alive_tokens(s, key_expr).await == want {
            return true;
        }
        if t0.elapsed() > limit {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// One sample line of a Prometheus text exposition.
#[derive(Debug, Clone, PartialEq)]
pub struct PromSample {
    pub name: String,
    pub labels: std::collections::BTreeMap<String, String>,
    pub value: f64,
}

/// Parses the sample lines of a Prometheus text exposition (comments skipped); panics on a
/// line that is not `name{label="value",…} number`.
pub fn prom_samples(text: &str) -> Vec<PromSample> {
    let mut out = Vec::new();
    for line in text
        .lines()
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
    {
        let (series, value) = line.rsplit_once(' ').expect("a sample line");
        let value: f64 = match value {
            "+Inf" => f64::INFINITY,
            v => v
                .parse()
                .unwrap_or_else(|_| panic!("bad value in {line:?}")),
        };
        let (name, rest) = series.split_once('{').unwrap_or((series, "}"));
        let body = rest
            .strip_suffix('}')
            .unwrap_or_else(|| panic!("bad labels in {line:?}"));
        let mut labels = std::collections::BTreeMap::new();
        let mut chars = body.chars().peekable();
        while chars.peek().is_some() {
            let key: String = chars.by_ref().take_while(|&c| c != '=').collect();
            assert_eq!(chars.next(), Some('"'), "unquoted label in {line:?}");
            let mut val = String::new();
            while let Some(c) = chars.next() {
                match c {
                    '\\' => val.push(match chars.next() {
                        Some('n') => '\n',
                        Some(e) => e,
                        None => '\\',
                    }),
                    '"' => break,
                    c => val.push(c),
                }
            }
            labels.insert(key.trim_start_matches(',').to_string(), val);
            if chars.peek() == Some(&',') {
                chars.next();
            }
        }
        out.push(PromSample {
            name: name.to_string(),
            labels,
            value,
        });
    }
    out
}
