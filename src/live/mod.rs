//! The live view: what the recorder writes into the bag, streamed as it is written to Foxglove (or
//! Lichtblick, or any client of the Foxglove WebSocket protocol, [`protocol`]) with the server's
//! clock on simulated time.
//!
//! A viewer can never slow the episode: [`LiveServer::log`] only puts a frame into each
//! subscribed viewer's outbox and returns. Each viewer has one thread that writes its outbox to
//! its socket; an outbox holds at most [`Limits::messages`] frames and [`Limits::bytes`] bytes, and
//! when a viewer reads slower than the episode runs the oldest frames are dropped (the view stays
//! current), counted, and the viewer is told by a `status` warning. The counts are in
//! [`LiveStats`].
//!
//! Why not the Foxglove SDK's server (crate `foxglove` 0.30): it drops a slow client's messages in
//! the same way, but the count stays inside it (the result of its lossy send is ignored), and the
//! recorder must say what each viewer lost. The protocol subset is small ([`protocol`]);
//! `tungstenite` does the WebSocket.

use std::net::SocketAddr;

pub mod protocol;
#[cfg(feature = "live")]
mod server;
#[cfg(feature = "live")]
pub use server::{LiveServer, CLOSE_GRACE, PAGE};

/// Without the `live` feature there is no server: starting one says so, and the type has no
/// values, so the recorder's code is the same in both builds.
#[cfg(not(feature = "live"))]
pub enum LiveServer {}

#[cfg(not(feature = "live"))]
impl LiveServer {
    pub fn start(
        _addr: SocketAddr,
        _channels: Vec<protocol::Channel>,
        _limits: Limits,
        _page: bool,
        _log: impl Fn(&str) + Send + Sync + 'static,
    ) -> anyhow::Result<Self> {
        anyhow::bail!(
            "this build has no live view: build with `--features live` (launch_scripts/demo.sh does)"
        )
    }
    pub fn local_addr(&self) -> SocketAddr {
        match *self {}
    }
    pub fn new_episode(&self, _session: &str) {
        match *self {}
    }
    pub fn log(&self, _channel: u32, _log_time_ns: u64, _payload: &[u8]) {
        match *self {}
    }
    pub fn stats(&self) -> LiveStats {
        match *self {}
    }
    pub fn close(self) -> LiveStats {
        match self {}
    }
}

/// Where the live view listens and how much it holds per viewer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LiveOptions {
    pub addr: SocketAddr,
    pub limits: Limits,
    /// Listen beyond loopback although the nodes run DDS Security (the live view has no
    /// authentication or encryption of its own).
    pub allow_remote: bool,
    /// Also serve the live page to a browser at `http://ADDR:PORT/`.
    pub page: bool,
}

/// The default port (Foxglove's own default for a WebSocket connection).
pub const DEFAULT_PORT: u16 = 8765;

/// Parses `--live`: `PORT` (on loopback), `HOST:PORT`, or `[V6]:PORT`.
pub fn parse_addr(s: &str) -> Result<SocketAddr, String> {
    if let Ok(port) = s.parse::<u16>() {
        return Ok(SocketAddr::from(([127, 0, 0, 1], port)));
    }
    s.parse::<SocketAddr>().map_err(|_| {
        format!("`{s}` is not PORT or ADDR:PORT (e.g. {DEFAULT_PORT}, 127.0.0.1:{DEFAULT_PORT}, 0.0.0.0:{DEFAULT_PORT})")
    })
}

impl LiveOptions {
    /// Refuses a bind beyond loopback for nodes that run DDS Security (`secure`) unless allowed:
    /// the episode's data would otherwise leave the host unencrypted and to anyone.
    pub fn check(&self, secure: bool) -> Result<(), String> {
        if secure && !self.addr.ip().is_loopback() && !self.allow_remote {
            return Err(format!(
                "--live {} would stream the episode unencrypted beyond this host while its nodes run DDS Security: bind a loopback address (127.0.0.1:{}), or pass --live-allow-remote",
                self.addr,
                self.addr.port()
            ));
        }
        Ok(())
    }
}

/// Every channel a recorder writes, as the live view advertises it (the bag's channel ids).
pub fn recording_channels() -> Vec<protocol::Channel> {
    crate::protocol::topics::bag_topics()
        .enumerate()
        .map(|(i, t)| protocol::Channel::of(i as u32, t))
        .collect()
}

/// How much one viewer's outbox holds before the oldest frames are dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    pub messages: usize,
    pub bytes: usize,
}

impl Default for Limits {
    /// 4,096 frames or 64 MiB: a few seconds of a fast episode, minutes of a paced one.
    fn default() -> Self {
        Limits {
            messages: 4_096,
            bytes: 64 << 20,
        }
    }
}

/// Totals over every viewer so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LiveStats {
    /// Viewers that connected (completed the WebSocket handshake).
    pub viewers: u64,
    /// Frames written to viewers' sockets.
    pub sent: u64,
    /// Frames dropped from full outboxes (slow viewers).
    pub dropped: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_port_alone_is_loopback_and_bad_addresses_are_explained() {
        assert_eq!(parse_addr("8765").unwrap().to_string(), "127.0.0.1:8765");
        assert_eq!(
            parse_addr("0.0.0.0:9000").unwrap().to_string(),
            "0.0.0.0:9000"
        );
        assert_eq!(parse_addr("[::1]:9000").unwrap().to_string(), "[::1]:9000");
        for bad in ["", "localhost", "host:port", "70000", "1.2.3.4"] {
            assert!(parse_addr(bad).unwrap_err().contains("PORT"), "{bad}");
        }
    }

    #[test]
    fn a_secure_service_streams_beyond_loopback_only_when_told() {
        let at = |a: &str, allow_remote| LiveOptions {
            addr: parse_addr(a).unwrap(),
            limits: Limits::default(),
            allow_remote,
            page: false,
        };
        assert!(at("127.0.0.1:1", false).check(true).is_ok());
        assert!(at("[::1]:1", false).check(true).is_ok());
        assert!(
            at("0.0.0.0:1", false).check(false).is_ok(),
            "no security: told is told"
        );
        assert!(at("0.0.0.0:1", false)
            .check(true)
            .unwrap_err()
            .contains("--live-allow-remote"));
        assert!(at("0.0.0.0:1", true).check(true).is_ok());
    }

    #[test]
    fn the_live_channels_are_the_bags_in_its_order() {
        let c = recording_channels();
        let recorded = crate::protocol::topics::RECORDED.len();
        assert_eq!(c.len(), recorded + 2);
        assert_eq!(c[recorded].topic, "/ride/map");
        assert_eq!(c[recorded + 1].topic, "/ride/stats");
        assert!(c.iter().enumerate().all(|(i, c)| c.id == i as u32));
    }
}
