//! A minimal HTTP endpoint (`metrics.prometheus_listen`): the Prometheus text exposition on
//! `GET /metrics`, liveness on `GET /healthz` (200 while the process serves HTTP at all) and
//! readiness on `GET /readyz` (200 once the zenoh session, every stream's subscriber and
//! worker are up and every worker is alive; 503 with the reason otherwise).
//!
//! It is bound before the zenoh session opens, so probes see 503 rather than a refused
//! connection while the daemon starts.

use super::Shared;
use gpcd_core::error::{Error, Result};
use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const TEXT: &str = "text/plain; charset=utf-8";

/// The bound endpoint; its task stops when this is dropped.
pub(super) struct Endpoint {
    addr: SocketAddr,
    /// The daemon's state, set once every stream is up.
    shared: Arc<OnceLock<Arc<Shared>>>,
    _task: crate::stream::AbortOnDrop,
}

impl Endpoint {
    /// Binds `addr` and serves until dropped (503 on `/metrics` and `/readyz` until
    /// [`Endpoint::attach`]).
    pub async fn bind(addr: &str) -> Result<Endpoint> {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|e| Error::invalid("metrics.prometheus_listen", format!("{addr}: {e}")))?;
        let bound = listener.local_addr().map_err(Error::IoPlain)?;
        if !bound.ip().is_loopback() {
            tracing::warn!(%bound, "metrics endpoint is reachable from outside this host");
        }
        let shared: Arc<OnceLock<Arc<Shared>>> = Arc::default();
        let state = shared.clone();
        let task = tokio::spawn(async move {
            loop {
                let Ok((sock, _)) = listener.accept().await else {
                    continue;
                };
                tokio::spawn(answer(sock, state.clone()));
            }
        });
        Ok(Endpoint {
            addr: bound,
            shared,
            _task: crate::stream::AbortOnDrop(task),
        })
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Serves `shared` from now on.
    pub fn attach(&self, shared: Arc<Shared>) {
        let _ = self.shared.set(shared);
    }
}

/// Reads one request (head only, 4 KiB, 2 s at most) and writes the response.
async fn answer(mut sock: tokio::net::TcpStream, state: Arc<OnceLock<Arc<Shared>>>) {
    let mut buf = vec![0u8; 4096];
    let mut n = 0;
    let read = async {
        while n < buf.len() {
            match sock.read(&mut buf[n..]).await {
                Ok(0) | Err(_) => break,
                Ok(k) => n += k,
            }
            if buf[..n].windows(4).any(|w| w == b"\r\n\r\n") {
                break;
            }
        }
    };
    if tokio::time::timeout(Duration::from_secs(2), read)
        .await
        .is_err()
    {
        return;
    }
    let req = String::from_utf8_lossy(&buf[..n]);
    let (status, ctype, body) = respond(req.lines().next().unwrap_or(""), state.get());
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    let _ = sock.write_all(head.as_bytes()).await;
    let _ = sock.write_all(body.as_bytes()).await;
    let _ = sock.shutdown().await;
}

/// Status, content type and body for the request line `first` (`GET /path HTTP/1.1`).
fn respond(first: &str, shared: Option<&Arc<Shared>>) -> (&'static str, &'static str, String) {
    const STARTING: &str = "starting: the zenoh session and streams are not up yet\n";
    let mut words = first.split_whitespace();
    let (method, target) = (words.next().unwrap_or(""), words.next().unwrap_or(""));
    let path = target.split('?').next().unwrap_or("");
    if method != "GET" {
        return ("405 Method Not Allowed", TEXT, "only GET\n".into());
    }
    match (path, shared) {
        ("/healthz", _) => ("200 OK", TEXT, "ok\n".into()),
        ("/readyz" | "/metrics", None) => ("503 Service Unavailable", TEXT, STARTING.into()),
        ("/readyz", Some(sh)) => match sh.not_ready() {
            None => ("200 OK", TEXT, "ready\n".into()),
            Some(why) => ("503 Service Unavailable", TEXT, format!("{why}\n")),
        },
        ("/metrics", Some(sh)) => (
            "200 OK",
            "text/plain; version=0.0.4",
            sh.snapshot().prometheus(),
        ),
        _ => (
            "404 Not Found",
            TEXT,
            "try GET /metrics, /healthz or /readyz\n".into(),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::StreamConfig;
    use crate::health::Liveness;
    use std::sync::atomic::Ordering;

    fn shared() -> Arc<Shared> {
        let cfg = StreamConfig::native("front", "a", "b");
        Arc::new(Shared {
            node: "n".into(),
            zid: "z".into(),
            started: std::time::Instant::now(),
            serving: Default::default(),
            streams: vec![super::super::StreamEntry {
                keys: ("a".into(), "b".into()),
                stats: Default::default(),
                queue: Arc::new(crate::queue::LatestQueue::new(1)),
                live: Arc::new(Liveness::default()),
                stall: Duration::from_millis(1),
                cfg,
            }],
        })
    }

    fn status(first: &str, sh: Option<&Arc<Shared>>) -> &'static str {
        respond(first, sh).0
    }

    #[test]
    fn health_is_always_ok_and_readiness_follows_the_streams() {
        let get = |p: &str| format!("GET {p} HTTP/1.1");
        assert_eq!(status(&get("/healthz"), None), "200 OK");
        assert!(status(&get("/readyz"), None).starts_with("503"));
        assert!(status(&get("/metrics"), None).starts_with("503"));
        let sh = shared();
        let s = Some(&sh);
        assert!(
            status(&get("/readyz"), s).starts_with("503"),
            "not serving yet"
        );
        sh.serving.store(true, Ordering::SeqCst);
        assert_eq!(status(&get("/readyz?verbose"), s), "200 OK");
        assert_eq!(status(&get("/healthz"), s), "200 OK");
        let (st, ctype, body) = respond(&get("/metrics"), s);
        assert_eq!((st, ctype), ("200 OK", "text/plain; version=0.0.4"));
        assert!(body.contains("gpcd_ready{node=\"n\"} 1"), "{body}");
        // A worker holding one frame past its stall limit makes the daemon unready.
        let live = &sh.streams[0].live;
        live.take_frame();
        std::thread::sleep(Duration::from_millis(5));
        let (st, _, why) = respond(&get("/readyz"), s);
        assert!(st.starts_with("503") && why.contains("front") && why.contains("stalled"));
        live.release_frame();
        assert_eq!(status(&get("/readyz"), s), "200 OK");
        live.mark_exited();
        assert!(status(&get("/readyz"), s).starts_with("503"));
        assert!(status(&get("/nope"), s).starts_with("404"));
        assert!(status("POST /readyz HTTP/1.1", s).starts_with("405"));
        assert!(status("", s).starts_with("405"));
    }
}
