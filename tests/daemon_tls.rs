//! The daemon behind zenoh's TLS transport with client certificates (mutual TLS), as
//! `config/zenoh-tls.json5` configures it, with the test-only certificates of
//! tests/fixtures/tls/. Needs the `tls` feature:
//! `cargo test --release --features tls --test daemon_tls`.
#![cfg(feature = "tls")]

mod daemon_support;

use daemon_support::*;
use gpcd::daemon::{Daemon, StreamConfig};

const CERTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tls");

/// A session reaching the daemon at `tls/localhost:<port>`, trusting the test CA, and
/// presenting `tests/fixtures/tls/<cert>.pem` (with its key) when `cert` is given. In
/// `client` mode `zenoh::open` fails when the daemon refuses the link; a `peer` session opens
/// regardless and keeps retrying in the background.
async fn tls_session(port: u16, mode: &str, cert: Option<&str>) -> zenoh::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    let mut set = |k: &str, v: String| c.insert_json5(k, &v).unwrap();
    set("mode", format!("{mode:?}"));
    set("scouting/multicast/enabled", "false".into());
    set("connect/endpoints", format!("[\"tls/localhost:{port}\"]"));
    if mode == "peer" {
        set("listen/endpoints", "[]".into());
        set("connect/timeout_ms", "0".into());
        set("connect/exit_on_failure", "false".into());
    }
    set(
        "transport/link/tls/root_ca_certificate",
        format!("{:?}", format!("{CERTS}/ca.pem")),
    );
    set("transport/link/tls/enable_mtls", cert.is_some().to_string());
    if let Some(name) = cert {
        set(
            "transport/link/tls/connect_certificate",
            format!("{:?}", format!("{CERTS}/{name}.pem")),
        );
        set(
            "transport/link/tls/connect_private_key",
            format!("{:?}", format!("{CERTS}/{name}.key")),
        );
    }
    zenoh::open(c).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_admits_only_peers_with_a_certificate_from_the_ca() {
    bounded(120, async {
        // The shipped example, pointed at the test certificates.
        let dir = scratch_dir("gpcd-tls");
        let example = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/zenoh-tls.json5"
        ))
        .unwrap();
        assert!(example.contains("enable_mtls: true"), "{example}");
        let conf = dir.join("zenoh.json5");
        std::fs::write(&conf, example.replace("/etc/gpcd/tls", CERTS)).unwrap();
        let s = StreamConfig {
            method: "laplacian".into(),
            params: lidar_params(),
            queue_depth: 16,
            deadline_ms: 5000.0,
            ..StreamConfig::native("tls", "test/tls/raw", "test/tls/out")
        };
        let (mut cfg, port) = daemon_config("e2e-tls", vec![s]);
        cfg.zenoh.listen = vec![format!("tls/127.0.0.1:{port}")];
        cfg.zenoh.config_file = Some(conf);
        let d = Daemon::start(cfg).await.unwrap();

        // Refused at the link: no certificate, or one a different CA signed.
        for cert in [None, Some("stranger")] {
            let r = tls_session(port, "client", cert).await;
            assert!(r.is_err(), "a client with certificate {cert:?} connected");
        }
        // The same two as peers, which open without a link and keep trying to connect.
        let anon = tls_session(port, "peer", None).await.unwrap();
        let stranger = tls_session(port, "peer", Some("stranger")).await.unwrap();
        let client = tls_session(port, "client", Some("client")).await.unwrap();
        let (_sc, seen) = collect(&client, "test/tls/out").await;
        let (_sa, anon_got) = collect(&anon, "test/tls/out").await;
        let (_ss, stranger_got) = collect(&stranger, "test/tls/out").await;
        outputs_matched(&d).await;
        let good = fixture_frames().swap_remove(0).0;
        let forged = [
            anon.declare_publisher("test/tls/raw").await.unwrap(),
            stranger.declare_publisher("test/tls/raw").await.unwrap(),
        ];
        let p = matched_publisher(&client, "test/tls/raw".into()).await;
        let n = 3u64;
        let (ok, c) = send_good_and_forged(d, &p, &forged, &good, n, &seen).await;
        assert!(ok, "the client got {:?}: {c:?}", output_seqs(&seen));
        // Only the certified client's frames came in, each cleaned and published once; the
        // other two never reached the daemon, so they neither injected nor read anything.
        assert_eq!((c.received, c.published), (n, n), "{c:?}");
        assert_eq!(output_seqs(&seen), (1..=n).collect::<Vec<_>>());
        assert!(
            anon_got.lock().unwrap().is_empty(),
            "a peer without a certificate read the output"
        );
        assert!(
            stranger_got.lock().unwrap().is_empty(),
            "a peer with another CA's certificate read the output"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    })
    .await
}
