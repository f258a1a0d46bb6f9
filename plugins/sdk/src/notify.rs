//! systemd's readiness and watchdog protocol (`sd_notify(3)`): a datagram to `$NOTIFY_SOCKET`.
//! `READY=1` once the daemon (or router) serves, `WATCHDOG=1` at half of `$WATCHDOG_USEC`,
//! `STOPPING=1` on shutdown. Outside systemd (no socket) every call does nothing.

use std::os::unix::net::UnixDatagram;
use std::time::{Duration, Instant};

/// A connection to systemd's notification socket.
pub struct Notifier {
    socket: Option<(UnixDatagram, std::os::unix::net::SocketAddr)>,
    watchdog: Option<Duration>,
    last_ping: Option<Instant>,
}

impl Notifier {
    /// From the environment systemd gives a `Type=notify` service.
    pub fn from_env() -> Self {
        Self::new(std::env::var("NOTIFY_SOCKET").ok(), std::env::var("WATCHDOG_USEC").ok())
    }

    /// From the values of `NOTIFY_SOCKET` (a path, or `@name` for the abstract namespace) and
    /// `WATCHDOG_USEC`.
    pub fn new(socket: Option<String>, watchdog_usec: Option<String>) -> Self {
        let socket = socket.filter(|s| !s.is_empty()).and_then(|s| {
            use std::os::linux::net::SocketAddrExt;
            let addr = match s.strip_prefix('@') {
                Some(name) => std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()),
                None => std::os::unix::net::SocketAddr::from_pathname(&s),
            };
            match (UnixDatagram::unbound(), addr) {
                (Ok(d), Ok(a)) => Some((d, a)),
                (Err(e), _) | (_, Err(e)) => {
                    tracing::warn!(socket = %s, error = %e, "NOTIFY_SOCKET unusable; systemd is not told");
                    None
                }
            }
        });
        let watchdog = watchdog_usec
            .and_then(|u| u.parse::<u64>().ok())
            .filter(|u| *u > 0)
            .map(|u| Duration::from_micros(u / 2));
        Self { socket, watchdog, last_ping: None }
    }

    fn send(&self, msg: &str) {
        if let Some((d, a)) = &self.socket
            && let Err(e) = d.send_to_addr(msg.as_bytes(), a)
        {
            tracing::warn!(error = %e, "sd_notify {msg:?} failed");
        }
    }

    /// The service is up.
    pub fn ready(&self) {
        self.send("READY=1");
    }

    /// The service is shutting down.
    pub fn stopping(&self) {
        self.send("STOPPING=1");
    }

    /// Call from the main loop: pings the watchdog when half its period has passed.
    pub fn alive(&mut self) {
        let Some(every) = self.watchdog else { return };
        if self.last_ping.is_none_or(|t| t.elapsed() >= every) {
            self.last_ping = Some(Instant::now());
            self.send("WATCHDOG=1");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ready_watchdog_and_stopping_reach_the_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify.sock");
        let server = UnixDatagram::bind(&path).unwrap();
        server.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut n = Notifier::new(Some(path.display().to_string()), Some("200000".into()));
        let recv = || {
            let mut buf = [0u8; 64];
            let k = server.recv(&mut buf).unwrap();
            String::from_utf8_lossy(&buf[..k]).to_string()
        };
        n.ready();
        assert_eq!(recv(), "READY=1");
        n.alive();
        assert_eq!(recv(), "WATCHDOG=1");
        n.alive(); // within half the period: nothing
        std::thread::sleep(Duration::from_millis(110));
        n.alive();
        assert_eq!(recv(), "WATCHDOG=1");
        n.stopping();
        assert_eq!(recv(), "STOPPING=1");
        // outside systemd: nothing, and no error
        let mut none = Notifier::new(None, None);
        none.ready();
        none.alive();
    }
}
