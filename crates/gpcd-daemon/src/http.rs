//! A minimal loopback HTTP endpoint serving the Prometheus text exposition on `GET /metrics`.

use super::Shared;
use gpcd_core::error::{Error, Result};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Binds `addr` and serves until the returned task is aborted.
pub(super) async fn serve_metrics(
    addr: &str,
    shared: Arc<Shared>,
) -> Result<(SocketAddr, tokio::task::JoinHandle<()>)> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| Error::invalid("metrics.prometheus_listen", format!("{addr}: {e}")))?;
    let bound = listener.local_addr().map_err(Error::IoPlain)?;
    if !bound.ip().is_loopback() {
        tracing::warn!(%bound, "metrics endpoint is reachable from outside this host");
    }
    let task = tokio::spawn(async move {
        loop {
            let Ok((mut sock, _)) = listener.accept().await else {
                continue;
            };
            let sh = shared.clone();
            tokio::spawn(async move {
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
                let first = req.lines().next().unwrap_or("");
                let (status, ctype, body) = if first.starts_with("GET /metrics") {
                    (
                        "200 OK",
                        "text/plain; version=0.0.4",
                        sh.snapshot().prometheus(),
                    )
                } else {
                    ("404 Not Found", "text/plain", "try GET /metrics\n".into())
                };
                let head = format!(
                    "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                    body.len()
                );
                let _ = sock.write_all(head.as_bytes()).await;
                let _ = sock.write_all(body.as_bytes()).await;
                let _ = sock.shutdown().await;
            });
        }
    });
    Ok((bound, task))
}
