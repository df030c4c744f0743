//! systemd's service notification protocol (sd_notify(3)) without libsystemd: newline-separated
//! `KEY=value` states (`READY=1`, `WATCHDOG=1`, `STOPPING=1`, `STATUS=…`) sent as one datagram
//! to the Unix socket named by `$NOTIFY_SOCKET` (a file path, or `@name` for a Linux abstract
//! socket). [`crate::run`] sends `READY=1` once the session, every subscriber and every worker
//! are up, `WATCHDOG=1` every half `$WATCHDOG_USEC` while every worker is alive
//! ([`crate::health`]), and `STOPPING=1` when a signal starts the drain.

use gpcd_core::error::{Error, Result};
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

/// A connection to the service manager's notification socket.
#[derive(Debug)]
pub struct Notifier {
    sock: UnixDatagram,
    addr: SocketAddr,
    watchdog: Option<Duration>,
}

/// The socket address `NOTIFY_SOCKET` names: an absolute path, or `@name` (abstract, Linux).
fn socket_addr(socket: &str) -> Result<SocketAddr> {
    let bad = |why: String| Error::invalid("NOTIFY_SOCKET", format!("{socket:?}: {why}"));
    if let Some(name) = socket.strip_prefix('@') {
        #[cfg(target_os = "linux")]
        {
            use std::os::linux::net::SocketAddrExt;
            return SocketAddr::from_abstract_name(name.as_bytes()).map_err(|e| bad(e.to_string()));
        }
        #[cfg(not(target_os = "linux"))]
        {
            let _ = name;
            return Err(bad("abstract sockets need Linux".into()));
        }
    }
    if !socket.starts_with('/') {
        return Err(bad("neither an absolute path nor @name".into()));
    }
    SocketAddr::from_pathname(socket).map_err(|e| bad(e.to_string()))
}

/// Half of `WATCHDOG_USEC` (µs), the ping interval sd_watchdog_enabled(3) recommends, when the
/// watchdog is on for this process (`WATCHDOG_PID`, if set, is `pid`).
fn watchdog_interval(usec: Option<&str>, wd_pid: Option<&str>, pid: u32) -> Option<Duration> {
    let usec: u64 = usec?.trim().parse().ok().filter(|&u| u > 0)?;
    if let Some(p) = wd_pid
        && p.trim().parse::<u32>().ok() != Some(pid)
    {
        return None;
    }
    Some(Duration::from_micros(usec / 2).max(Duration::from_millis(1)))
}

impl Notifier {
    /// From the environment of a `Type=notify` service: `NOTIFY_SOCKET`, `WATCHDOG_USEC` and
    /// `WATCHDOG_PID`. `Ok(None)` when `NOTIFY_SOCKET` is unset or empty (not under systemd);
    /// an error when it names no usable socket.
    pub fn from_env() -> Result<Option<Notifier>> {
        let Some(socket) = std::env::var_os("NOTIFY_SOCKET").filter(|s| !s.is_empty()) else {
            return Ok(None);
        };
        let socket = socket
            .into_string()
            .map_err(|s| Error::invalid("NOTIFY_SOCKET", format!("{s:?}: not UTF-8")))?;
        let var = |k| std::env::var(k).ok();
        let dog = watchdog_interval(
            var("WATCHDOG_USEC").as_deref(),
            var("WATCHDOG_PID").as_deref(),
            std::process::id(),
        );
        Notifier::connect(&socket, dog).map(Some)
    }

    /// A notifier for `socket` (a `NOTIFY_SOCKET` value) that pings the watchdog every
    /// `watchdog` (`None`: no watchdog).
    pub fn connect(socket: &str, watchdog: Option<Duration>) -> Result<Notifier> {
        let addr = socket_addr(socket)?;
        let sock = UnixDatagram::unbound().map_err(Error::IoPlain)?;
        // A service manager that stopped reading must not block the daemon.
        sock.set_nonblocking(true).map_err(Error::IoPlain)?;
        Ok(Notifier {
            sock,
            addr,
            watchdog,
        })
    }

    /// Sends `state` (newline-separated `KEY=value` lines) in one datagram.
    pub fn send(&self, state: &str) -> Result<()> {
        self.sock
            .send_to_addr(state.as_bytes(), &self.addr)
            .map(|_| ())
            .map_err(|e| Error::Other(format!("sd_notify {state:?}: {e}")))
    }

    /// [`Notifier::send`], logging a failure instead of returning it.
    pub fn send_or_warn(&self, state: &str) {
        if let Err(e) = self.send(state) {
            tracing::warn!("{e}");
        }
    }

    /// How often to send `WATCHDOG=1` (half of `WATCHDOG_USEC`), if the watchdog is on.
    pub fn watchdog_interval(&self) -> Option<Duration> {
        self.watchdog
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recv(sock: &UnixDatagram) -> String {
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut buf = [0u8; 256];
        let n = sock.recv(&mut buf).expect("a notification");
        String::from_utf8_lossy(&buf[..n]).into_owned()
    }

    #[test]
    fn sends_to_a_path_socket() {
        let dir = std::env::temp_dir().join(format!("gpcd-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let rx = UnixDatagram::bind(&path).unwrap();
        let n = Notifier::connect(path.to_str().unwrap(), None).unwrap();
        n.send("READY=1\nSTATUS=up").unwrap();
        assert_eq!(recv(&rx), "READY=1\nSTATUS=up");
        assert_eq!(n.watchdog_interval(), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn sends_to_an_abstract_socket() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("gpcd-notify-test-{}", std::process::id());
        let rx = UnixDatagram::bind_addr(&SocketAddr::from_abstract_name(name.as_bytes()).unwrap())
            .unwrap();
        let n = Notifier::connect(&format!("@{name}"), None).unwrap();
        n.send("WATCHDOG=1").unwrap();
        assert_eq!(recv(&rx), "WATCHDOG=1");
    }

    #[test]
    fn refuses_relative_names_and_fails_to_send_to_a_missing_socket() {
        let e = Notifier::connect("relative/notify.sock", None).unwrap_err();
        assert!(e.to_string().contains("NOTIFY_SOCKET"), "{e}");
        let n = Notifier::connect("/nonexistent/gpcd/notify.sock", None).unwrap();
        assert!(n.send("READY=1").is_err());
    }

    #[test]
    fn watchdog_interval_is_half_the_timeout_for_this_process_only() {
        let half = Some(Duration::from_millis(1500));
        assert_eq!(watchdog_interval(Some("3000000"), None, 7), half);
        assert_eq!(watchdog_interval(Some("3000000"), Some("7"), 7), half);
        assert_eq!(watchdog_interval(Some("3000000"), Some("8"), 7), None);
        assert_eq!(watchdog_interval(Some("0"), None, 7), None);
        assert_eq!(watchdog_interval(Some("soon"), None, 7), None);
        assert_eq!(watchdog_interval(None, None, 7), None);
    }
}
