//! The WebSocket server of the live view (feature `live`): one thread accepts, one thread per
//! viewer writes its outbox to its socket and takes its requests (see [`super`]).
//!
//! Locks: the hub's state, then a viewer's outbox, never the other way round (a thread that
//! holds an outbox never waits for the hub).

use super::protocol::{self, Answer, Channel, Level, Subscriptions};
use super::{Limits, LiveStats};
use anyhow::{Context as _, Result};
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tungstenite::handshake::server::{Request, Response};
use tungstenite::{Message, WebSocket};

/// One frame waiting for a viewer.
enum Frame {
    Text(String),
    Binary(Vec<u8>),
    /// Message data of a subscription (kept apart so that an unsubscribe can forget it).
    Data {
        subscription: u32,
        bytes: Vec<u8>,
    },
}

impl Frame {
    fn data(subscription: u32, log_time_ns: u64, payload: &[u8]) -> Self {
        Frame::Data {
            subscription,
            bytes: protocol::message_data(subscription, log_time_ns, payload),
        }
    }

    fn len(&self) -> usize {
        match self {
            Frame::Text(t) => t.len(),
            Frame::Binary(b) | Frame::Data { bytes: b, .. } => b.len(),
        }
    }

    fn message(self) -> Message {
        match self {
            Frame::Text(t) => Message::text(t),
            Frame::Binary(b) | Frame::Data { bytes: b, .. } => Message::binary(b),
        }
    }
}

/// A viewer's queue and subscriptions, shared by the recorder's thread and the viewer's.
#[derive(Default)]
struct Outbox {
    frames: VecDeque<Frame>,
    bytes: usize,
    subscriptions: Subscriptions,
    sent: u64,
    dropped: u64,
    /// Drops the viewer has not been told of yet.
    untold: u64,
}

struct Viewer {
    outbox: Mutex<Outbox>,
    wake: Condvar,
}

impl Viewer {
    fn lock(&self) -> MutexGuard<'_, Outbox> {
        self.outbox.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Outbox {
    /// Queues `frame`, dropping the oldest frames to stay within `limits`.
    fn push(&mut self, frame: Frame, limits: Limits) {
        self.bytes += frame.len();
        self.frames.push_back(frame);
        while self.frames.len() > limits.messages.max(1)
            || (self.bytes > limits.bytes && self.frames.len() > 1)
        {
            let Some(old) = self.frames.pop_front() else {
                break;
            };
            self.bytes -= old.len();
            self.dropped += 1;
            self.untold += 1;
        }
    }

    fn pop(&mut self) -> Option<Frame> {
        let f = self.frames.pop_front()?;
        self.bytes -= f.len();
        Some(f)
    }

    /// Forgets the waiting frames of subscriptions that ended.
    fn forget(&mut self, subscriptions: &[u32]) {
        self.frames.retain(|f| {
            !matches!(f, Frame::Data { subscription, .. } if subscriptions.contains(subscription))
        });
        self.bytes = self.frames.iter().map(Frame::len).sum();
    }
}

/// The live page (`--live-page`): the map and the numbers in a browser, over this same server.
pub const PAGE: &str = include_str!("page.html");

/// What every thread of the server shares.
struct Hub {
    channels: Vec<Channel>,
    /// The ids of the latched channels (a late viewer gets their last message).
    latched_channels: Vec<u32>,
    /// Serve [`PAGE`] to a plain HTTP `GET /`.
    page: bool,
    limits: Limits,
    log: Box<dyn Fn(&str) + Send + Sync>,
    state: Mutex<HubState>,
    closing: AtomicBool,
}

#[derive(Default)]
struct HubState {
    viewers: Vec<Arc<Viewer>>,
    /// The last message of each latched channel: (log time, payload).
    latched: Vec<Option<(u64, Vec<u8>)>>,
    /// The server's clock (the latest log time streamed in this episode).
    time_ns: Option<u64>,
    /// Names this run of the server to viewers; a new episode gets a new one.
    session: String,
    /// Counts of viewers that left.
    gone: LiveStats,
    /// One per connection being served (viewers, page requests, handshakes under way).
    threads: Vec<JoinHandle<()>>,
}

impl Hub {
    fn lock(&self) -> MutexGuard<'_, HubState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// `serverInfo` then `advertise`, the first two frames every viewer needs.
    fn greeting(&self, session: &str) -> [Frame; 2] {
        [
            Frame::Text(protocol::server_info("ridematch recorder", session)),
            Frame::Text(protocol::advertise(&self.channels)),
        ]
    }
}

/// The WebSocket server of the live view (see the module doc).
pub struct LiveServer {
    hub: Arc<Hub>,
    local: SocketAddr,
    accept: Option<JoinHandle<()>>,
}

/// How often a viewer's thread looks at its socket for requests when it has nothing to send.
const POLL: Duration = Duration::from_millis(20);
/// Largest request a viewer may send.
const MAX_REQUEST_BYTES: usize = 1 << 20;
/// Largest plain HTTP request head read.
const MAX_HTTP_HEAD: u64 = 16 << 10;
/// Connections served at once (viewers, page requests, handshakes; each has a thread and a
/// viewer an outbox of up to [`Limits::bytes`]); more are answered 503.
pub const MAX_CONNECTIONS: usize = 16;
/// Longest a handshake or a page request may take (a client that connects and says nothing, or
/// says it slowly, is let go).
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);
/// A viewer is pinged this often; one silent for [`SILENCE_LIMIT`] (no pong, nothing) is let go.
const PING_EVERY: Duration = Duration::from_secs(10);
const SILENCE_LIMIT: Duration = Duration::from_secs(30);

impl LiveServer {
    /// Listens on `addr` and advertises `channels` to every viewer (and, with `page`, serves the
    /// live page to a browser's plain `GET /`); `log` gets a line for every viewer that comes and
    /// goes.
    pub fn start(
        addr: SocketAddr,
        channels: Vec<Channel>,
        limits: Limits,
        page: bool,
        log: impl Fn(&str) + Send + Sync + 'static,
    ) -> Result<Self> {
        let listener = TcpListener::bind(addr)
            .with_context(|| format!("the live view cannot listen on {addr}"))?;
        let local = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let latched = vec![
            None;
            channels
                .iter()
                .map(|c| c.id as usize + 1)
                .max()
                .unwrap_or(0)
        ];
        let latched_channels = channels
            .iter()
            .filter(|c| c.latched)
            .map(|c| c.id)
            .collect();
        let hub = Arc::new(Hub {
            latched_channels,
            channels,
            page,
            limits,
            log: Box::new(log),
            state: Mutex::new(HubState {
                latched,
                session: format!("ridematch-{}", std::process::id()),
                ..HubState::default()
            }),
            closing: AtomicBool::new(false),
        });
        let accept = {
            let hub = hub.clone();
            std::thread::Builder::new()
                .name("live-accept".into())
                .spawn(move || accept_viewers(&hub, &listener))?
        };
        Ok(LiveServer {
            hub,
            local,
            accept: Some(accept),
        })
    }

    /// Where it listens (the port chosen, for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// A new episode begins (its simulated time starts again from 0): the clock and the latched
    /// messages start over, and every viewer gets a new `serverInfo` (session `session`) and the
    /// channels again, so that it starts its timeline over; its subscriptions stay.
    pub fn new_episode(&self, session: &str) {
        let mut state = self.hub.lock();
        state.time_ns = None;
        state.latched.iter_mut().for_each(|l| *l = None);
        state.session = session.to_string();
        for v in &state.viewers {
            let mut out = v.lock();
            for f in self.hub.greeting(session) {
                out.push(f, self.hub.limits);
            }
            drop(out);
            v.wake.notify_one();
        }
    }

    /// Streams one message of channel `channel` at `log_time_ns` (simulated time) to every viewer
    /// subscribed to it; the server's clock follows the latest log time. Never blocks on a viewer.
    pub fn log(&self, channel: u32, log_time_ns: u64, payload: &[u8]) {
        let limits = self.hub.limits;
        let mut state = self.hub.lock();
        let tick = state.time_ns.is_none_or(|t| log_time_ns > t);
        if tick {
            state.time_ns = Some(log_time_ns);
        }
        if self.hub.latched_channels.contains(&channel) {
            if let Some(slot) = state.latched.get_mut(channel as usize) {
                *slot = Some((log_time_ns, payload.to_vec()));
            }
        }
        for v in &state.viewers {
            let mut out = v.lock();
            let mut woke = false;
            if tick {
                out.push(Frame::Binary(protocol::time(log_time_ns)), limits);
                woke = true;
            }
            if let Some(sub) = out.subscriptions.of_channel(channel) {
                out.push(Frame::data(sub, log_time_ns, payload), limits);
                woke = true;
            }
            drop(out);
            if woke {
                v.wake.notify_one();
            }
        }
    }

    /// Totals so far (viewers still connected included).
    pub fn stats(&self) -> LiveStats {
        let state = self.hub.lock();
        let mut s = state.gone;
        s.viewers += state.viewers.len() as u64;
        for v in &state.viewers {
            let out = v.lock();
            s.sent += out.sent;
            s.dropped += out.dropped;
        }
        s
    }

    /// Stops accepting, lets every viewer's outbox drain for up to [`CLOSE_GRACE`], closes every
    /// connection and returns the totals (what was still waiting counts as dropped).
    pub fn close(mut self) -> LiveStats {
        self.shut()
    }

    fn shut(&mut self) -> LiveStats {
        self.hub.closing.store(true, Ordering::SeqCst);
        if let Some(a) = self.accept.take() {
            let _ = a.join();
        }
        let threads = {
            let mut state = self.hub.lock();
            for v in &state.viewers {
                v.wake.notify_one();
            }
            std::mem::take(&mut state.threads)
        };
        // Every thread ends within CLOSE_GRACE (a viewer) or REQUEST_TIMEOUT (a request being
        // read); one that does not by then is left behind rather than waited for.
        let deadline = Instant::now() + CLOSE_GRACE.max(REQUEST_TIMEOUT) + Duration::from_secs(1);
        while threads.iter().any(|t| !t.is_finished()) && Instant::now() < deadline {
            std::thread::sleep(POLL);
        }
        for t in threads.into_iter().filter(|t| t.is_finished()) {
            let _ = t.join();
        }
        self.stats()
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        if self.accept.is_some() {
            self.shut();
        }
    }
}

/// Accepts connections until the server closes: one thread each.
fn accept_viewers(hub: &Arc<Hub>, listener: &TcpListener) {
    while !hub.closing.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, peer)) => {
                let busy = {
                    let mut state = hub.lock();
                    state.threads.retain(|t| !t.is_finished());
                    state.threads.len() >= MAX_CONNECTIONS
                };
                if busy {
                    refuse_busy(stream);
                    (hub.log)(&format!(
                        "live: refused {peer}: {MAX_CONNECTIONS} connections are served already"
                    ));
                    continue;
                }
                let viewer_hub = hub.clone();
                let spawned = std::thread::Builder::new()
                    .name("live-viewer".into())
                    .spawn(move || serve_connection(&viewer_hub, stream, peer));
                match spawned {
                    Ok(t) => hub.lock().threads.push(t),
                    Err(e) => (hub.log)(&format!("live: cannot serve {peer}: {e}")),
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(POLL),
            Err(e) => {
                (hub.log)(&format!("live: accept failed ({e}); still listening"));
                std::thread::sleep(POLL);
            }
        }
    }
}

/// Answers a connection beyond [`MAX_CONNECTIONS`] with 503: it reads what the client sent
/// first (briefly), so that closing does not reset the connection under the answer.
fn refuse_busy(mut stream: TcpStream) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
    let mut head = [0u8; 8192];
    let _ = stream.read(&mut head);
    let body =
        format!("ridematch's live view serves at most {MAX_CONNECTIONS} connections at once\n");
    let _ = write!(
        stream,
        "HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.shutdown(Shutdown::Write);
}

/// One connection: a viewer (WebSocket) or a page request (plain HTTP).
fn serve_connection(hub: &Arc<Hub>, stream: TcpStream, peer: SocketAddr) {
    match wants_websocket(&stream) {
        Ok(true) => {}
        Ok(false) => {
            if let Err(e) = answer_http(stream, hub.page) {
                (hub.log)(&format!("live: could not answer {peer}: {e:#}"));
            }
            return;
        }
        Err(e) => {
            (hub.log)(&format!("live: refused {peer}: {e:#}"));
            return;
        }
    }
    let session = hub.lock().session.clone();
    let mut ws = match handshake(stream, hub.greeting(&session)) {
        Ok(ws) => ws,
        Err(e) => {
            (hub.log)(&format!("live: refused {peer}: {e:#}"));
            return;
        }
    };
    let viewer = Arc::new(Viewer {
        outbox: Mutex::new(Outbox {
            // serverInfo and advertise went out in the handshake.
            sent: 2,
            ..Outbox::default()
        }),
        wake: Condvar::new(),
    });
    {
        let mut state = hub.lock();
        if let Some(t) = state.time_ns {
            viewer
                .lock()
                .push(Frame::Binary(protocol::time(t)), hub.limits);
        }
        state.viewers.push(viewer.clone());
    }
    (hub.log)(&format!("live: viewer {peer} connected"));
    let why = pump(hub, &viewer, &mut ws);
    let mut state = hub.lock();
    state.viewers.retain(|v| !Arc::ptr_eq(v, &viewer));
    let mut out = viewer.lock();
    // What never went out is lost to this viewer.
    out.dropped += out.frames.len() as u64;
    state.gone.viewers += 1;
    state.gone.sent += out.sent;
    state.gone.dropped += out.dropped;
    (hub.log)(&format!(
        "live: viewer {peer} left ({why}): {} messages sent, {} dropped",
        out.sent, out.dropped
    ));
}

/// Whether the request waiting on `stream` asks for a WebSocket (else it is plain HTTP): its
/// head is peeked at, not taken, so the handshake reads it whole.
fn wants_websocket(stream: &TcpStream) -> Result<bool> {
    stream.set_read_timeout(Some(REQUEST_TIMEOUT))?;
    let started = Instant::now();
    let mut buf = [0u8; 8192];
    loop {
        let n = stream.peek(&mut buf)?;
        anyhow::ensure!(n > 0, "it closed the connection before asking anything");
        let head = String::from_utf8_lossy(&buf[..n]).to_ascii_lowercase();
        if head.contains("\r\n\r\n") || n == buf.len() {
            return Ok(head
                .lines()
                .any(|l| l.starts_with("upgrade:") && l.contains("websocket")));
        }
        anyhow::ensure!(
            started.elapsed() < REQUEST_TIMEOUT,
            "no whole request within {REQUEST_TIMEOUT:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Answers a plain HTTP request: the live page for `GET /` when it is served, else a 404 that
/// says what this server is. Reads at most [`MAX_HTTP_HEAD`] bytes for at most
/// [`REQUEST_TIMEOUT`].
fn answer_http(mut stream: TcpStream, page: bool) -> Result<()> {
    use std::io::{BufRead, BufReader};
    let started = Instant::now();
    stream.set_write_timeout(Some(REQUEST_TIMEOUT))?;
    let mut reader = BufReader::new(stream.try_clone()?.take(MAX_HTTP_HEAD));
    let mut line = String::new();
    reader.read_line(&mut line)?;
    let target = line.split_whitespace().nth(1).unwrap_or("").to_string();
    // The rest of the head, so that closing does not reset the connection under the answer.
    let mut rest = String::new();
    while reader.read_line(&mut rest)? > 2 && started.elapsed() < REQUEST_TIMEOUT {
        rest.clear();
    }
    let (status, kind, body) = match (line.starts_with("GET "), target.as_str(), page) {
        (true, "/" | "/index.html", true) => {
            ("200 OK", "text/html; charset=utf-8", PAGE.to_string())
        }
        _ => (
            "404 Not Found",
            "text/plain; charset=utf-8",
            format!(
                "This is ridematch's live view, a Foxglove WebSocket server: connect Foxglove or Lichtblick to ws://<this address>/ (subprotocol {}).{}\n",
                protocol::SUBPROTOCOLS.join(" or "),
                if page { " The live page is at /." } else { " The recorder serves a page at / with --live-page." }
            ),
        ),
    };
    write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )?;
    stream.flush()?;
    let _ = stream.shutdown(Shutdown::Write);
    Ok(())
}

/// The WebSocket handshake, offering one of [`protocol::SUBPROTOCOLS`] (a client offering none
/// of them is refused with HTTP 400, as the Foxglove SDK does), then `greeting` (serverInfo and
/// advertise), written before anything else can be queued or dropped.
fn handshake(stream: TcpStream, greeting: [Frame; 2]) -> Result<WebSocket<TcpStream>> {
    stream.set_read_timeout(Some(REQUEST_TIMEOUT))?;
    stream.set_write_timeout(Some(REQUEST_TIMEOUT))?;
    stream.set_nodelay(true)?;
    let choose = |req: &Request, mut resp: Response| {
        let offered = req
            .headers()
            .get_all("Sec-WebSocket-Protocol")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .collect::<Vec<_>>()
            .join(",");
        match protocol::choose_subprotocol(&offered) {
            Some(p) => {
                resp.headers_mut().insert(
                    "Sec-WebSocket-Protocol",
                    tungstenite::http::HeaderValue::from_static(p),
                );
                Ok(resp)
            }
            None => {
                let mut refusal =
                    tungstenite::handshake::server::ErrorResponse::new(Some(format!(
                        "offer one of the subprotocols {}",
                        protocol::SUBPROTOCOLS.join(", ")
                    )));
                *refusal.status_mut() = tungstenite::http::StatusCode::BAD_REQUEST;
                Err(refusal)
            }
        }
    };
    // A viewer's requests are a few hundred bytes of JSON: 1 MiB is plenty, and bounds what one
    // can make the recorder hold.
    let config = tungstenite::protocol::WebSocketConfig::default()
        .max_message_size(Some(MAX_REQUEST_BYTES))
        .max_frame_size(Some(MAX_REQUEST_BYTES))
        .read_buffer_size(16 << 10);
    let mut ws = tungstenite::accept_hdr_with_config(stream, choose, Some(config))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for f in greeting {
        ws.write(f.message())?;
    }
    ws.flush()?;
    ws.get_ref().set_nonblocking(true)?;
    Ok(ws)
}

/// Whether a tungstenite error only says the socket would block.
fn would_block(e: &tungstenite::Error) -> bool {
    matches!(e, tungstenite::Error::Io(e) if e.kind() == ErrorKind::WouldBlock)
}

/// Takes one text request of the viewer: its subscriptions change, a latched channel's last
/// message is queued, a refusal is answered.
fn on_request(hub: &Hub, viewer: &Viewer, text: &str) {
    let state = hub.lock();
    let mut out = viewer.lock();
    for a in out.subscriptions.on_text(text, &hub.channels) {
        match a {
            Answer::Subscribed {
                channel,
                subscription,
            } => {
                let last = state.latched.get(channel as usize).and_then(Option::as_ref);
                if let Some((t, payload)) = last {
                    out.push(Frame::data(subscription, *t, payload), hub.limits);
                }
            }
            Answer::Unsubscribed(ids) => out.forget(&ids),
            Answer::Refused(why) => out.push(
                Frame::Text(protocol::status(Level::Warning, &why, "request")),
                hub.limits,
            ),
        }
    }
}

/// Moves frames from the viewer's outbox to its socket and takes its requests, until it leaves
/// or the server closes (then the outbox drains for a moment first); says why it ended.
fn pump(hub: &Hub, viewer: &Viewer, ws: &mut WebSocket<TcpStream>) -> String {
    // A frame handed to tungstenite that the socket did not take yet: nothing more is handed
    // over until it went out, so the outbox (bounded) is where a slow viewer's frames wait.
    let mut backed_up = false;
    let mut last_told: Option<Instant> = None;
    let mut closing_since: Option<Instant> = None;
    let (mut last_heard, mut last_ping) = (Instant::now(), Instant::now());
    loop {
        if hub.closing.load(Ordering::SeqCst) {
            let since = *closing_since.get_or_insert_with(Instant::now);
            let empty = viewer.lock().frames.is_empty() && !backed_up;
            if empty || since.elapsed() > CLOSE_GRACE {
                let _ = ws.close(None);
                let _ = ws.flush();
                return "the recorder stopped".into();
            }
        }
        if last_heard.elapsed() > SILENCE_LIMIT {
            return format!("silent for {} s", SILENCE_LIMIT.as_secs());
        }
        // Requests in.
        match ws.read() {
            Ok(Message::Text(text)) => {
                last_heard = Instant::now();
                on_request(hub, viewer, text.as_str());
            }
            Ok(Message::Close(_)) => {
                // Sends tungstenite's reply to the close.
                let _ = ws.flush();
                return "it closed the connection".into();
            }
            Ok(_) => last_heard = Instant::now(),
            Err(e) if would_block(&e) => {}
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return "connection closed".into()
            }
            Err(e) => return format!("{e}"),
        }
        // Frames out.
        let mut wrote = false;
        if backed_up {
            match ws.flush() {
                Ok(()) => backed_up = false,
                Err(e) if would_block(&e) => {}
                Err(e) => return format!("{e}"),
            }
        }
        if !backed_up && last_ping.elapsed() >= PING_EVERY {
            last_ping = Instant::now();
            match ws.write(Message::Ping(Vec::new().into())) {
                Ok(()) => wrote = true,
                Err(e) if would_block(&e) => backed_up = true,
                Err(e) => return format!("{e}"),
            }
        }
        while !backed_up {
            let frame = {
                let mut out = viewer.lock();
                let tell = out.untold > 0
                    && last_told.is_none_or(|t| t.elapsed() >= Duration::from_secs(1));
                if tell {
                    let msg = format!(
                        "{} messages dropped so far: this viewer reads slower than the episode runs (the oldest are dropped)",
                        out.dropped
                    );
                    out.untold = 0;
                    last_told = Some(Instant::now());
                    Some(Frame::Text(protocol::status(
                        Level::Warning,
                        &msg,
                        "dropped",
                    )))
                } else {
                    out.pop()
                }
            };
            let Some(frame) = frame else { break };
            match ws.write(frame.message()) {
                Ok(()) => {}
                // The frame is in tungstenite's buffer: it goes out with the next flush.
                Err(e) if would_block(&e) => backed_up = true,
                Err(e) => return format!("{e}"),
            }
            viewer.lock().sent += 1;
            wrote = true;
        }
        if wrote && !backed_up {
            match ws.flush() {
                Ok(()) => {}
                Err(e) if would_block(&e) => backed_up = true,
                Err(e) => return format!("{e}"),
            }
        }
        if !wrote {
            let out = viewer.lock();
            if out.frames.is_empty() || backed_up {
                let _ = viewer.wake.wait_timeout(out, POLL);
            }
        }
    }
}

/// How long a closing server lets a viewer's outbox drain.
pub const CLOSE_GRACE: Duration = Duration::from_secs(2);
#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::topics;

    fn server(limits: Limits) -> LiveServer {
        let channels = vec![
            Channel::of(0, &topics::EPISODE),
            Channel::of(8, &topics::MAP),
        ];
        LiveServer::start(
            "127.0.0.1:0".parse().unwrap(),
            channels,
            limits,
            true,
            |_| {},
        )
        .unwrap()
    }

    fn connect(s: &LiveServer, subprotocol: &str) -> tungstenite::Result<WebSocket<TcpStream>> {
        use tungstenite::client::IntoClientRequest;
        let mut req = format!("ws://{}/", s.local_addr())
            .into_client_request()
            .unwrap();
        req.headers_mut()
            .insert("Sec-WebSocket-Protocol", subprotocol.parse().unwrap());
        let stream = TcpStream::connect(s.local_addr()).unwrap();
        tungstenite::client(req, stream)
            .map(|(ws, _)| ws)
            .map_err(|e| match e {
                tungstenite::HandshakeError::Failure(e) => e,
                tungstenite::HandshakeError::Interrupted(_) => unreachable!("blocking"),
            })
    }

    /// Waits until the first viewer's subscription to `channel` is in place.
    fn subscribed(s: &LiveServer, channel: u32) {
        let deadline = Instant::now() + Duration::from_secs(5);
        while s.hub.lock().viewers[0]
            .lock()
            .subscriptions
            .of_channel(channel)
            .is_none()
        {
            assert!(Instant::now() < deadline, "never subscribed");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn json(ws: &mut WebSocket<TcpStream>) -> serde_json::Value {
        match ws.read().unwrap() {
            Message::Text(t) => serde_json::from_str(t.as_str()).unwrap(),
            m => panic!("expected text, got {m:?}"),
        }
    }

    fn binary(ws: &mut WebSocket<TcpStream>) -> Vec<u8> {
        match ws.read().unwrap() {
            Message::Binary(b) => b.to_vec(),
            m => panic!("expected binary, got {m:?}"),
        }
    }

    #[test]
    fn a_viewer_gets_info_channels_the_latched_episode_and_what_it_subscribed_on_sim_time() {
        let s = server(Limits::default());
        // Logged before anyone watches: the episode is latched, the map is not.
        s.log(0, 0, b"episode");
        s.log(8, 1_000_000_000, b"map 1");
        let mut ws = connect(&s, "foxglove.sdk.v1").unwrap();
        let info = json(&mut ws);
        assert_eq!(info["op"], "serverInfo");
        assert_eq!(info["capabilities"], serde_json::json!(["time"]));
        let ad = json(&mut ws);
        assert_eq!(ad["channels"].as_array().unwrap().len(), 2);
        assert_eq!(binary(&mut ws), protocol::time(1_000_000_000));
        ws.send(Message::text(
            r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":0},{"id":2,"channelId":8}]}"#,
        ))
        .unwrap();
        assert_eq!(binary(&mut ws), protocol::message_data(1, 0, b"episode"));
        // Wait until the subscription is in place, then log.
        subscribed(&s, 8);
        s.log(8, 2_000_000_000, b"map 2");
        assert_eq!(binary(&mut ws), protocol::time(2_000_000_000));
        assert_eq!(
            binary(&mut ws),
            protocol::message_data(2, 2_000_000_000, b"map 2")
        );
        // A request it does not offer: a warning, and the connection stays.
        ws.send(Message::text(
            r#"{"op":"getParameters","parameterNames":[]}"#,
        ))
        .unwrap();
        let warn = json(&mut ws);
        assert_eq!(
            (warn["op"].as_str(), warn["level"].as_u64()),
            (Some("status"), Some(1))
        );
        let stats = s.close();
        assert_eq!(stats.viewers, 1);
        assert_eq!(stats.dropped, 0);
        assert!(stats.sent >= 6, "{stats:?}");
    }

    #[test]
    fn a_client_without_a_foxglove_subprotocol_is_refused() {
        let s = server(Limits::default());
        match connect(&s, "chat") {
            Err(tungstenite::Error::Http(r)) => assert_eq!(r.status(), 400),
            other => panic!("expected HTTP 400, got {:?}", other.map(|_| ())),
        }
        assert!(connect(&s, "foxglove.websocket.v1").is_ok());
    }

    #[test]
    fn a_viewer_that_stops_reading_loses_the_oldest_frames_counted_and_never_blocks_the_log() {
        let s = server(Limits {
            messages: 64,
            bytes: 1 << 20,
        });
        let mut ws = connect(&s, "foxglove.sdk.v1").unwrap();
        json(&mut ws);
        json(&mut ws);
        ws.send(Message::text(
            r#"{"op":"subscribe","subscriptions":[{"id":2,"channelId":8}]}"#,
        ))
        .unwrap();
        subscribed(&s, 8);
        // 400 MB offered to a viewer that reads nothing: far beyond any socket buffer.
        let payload = vec![7u8; 1 << 20];
        let started = Instant::now();
        for t in 0..400u64 {
            s.log(8, t * 1_000_000_000, &payload);
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "logging must not wait for the viewer"
        );
        let stats = s.stats();
        assert!(stats.dropped > 300, "{stats:?}");
        // Reading again, it is told what it lost.
        let told = (0..1_000).find_map(|_| match ws.read().unwrap() {
            Message::Text(t) => {
                Some(serde_json::from_str::<serde_json::Value>(t.as_str()).unwrap())
            }
            _ => None,
        });
        let told = told.expect("a status about the drops");
        assert_eq!(
            (told["op"].as_str(), told["id"].as_str()),
            (Some("status"), Some("dropped"))
        );
        assert!(told["message"]
            .as_str()
            .unwrap()
            .contains("messages dropped"));
        drop(ws);
        let stats = s.close();
        assert!(stats.dropped + stats.sent >= 400, "{stats:?}");
    }

    #[test]
    fn a_browser_gets_the_page_at_the_root_and_a_404_that_says_what_this_is_elsewhere() {
        use std::io::{Read, Write};
        let s = server(Limits::default());
        let get = |path: &str| {
            let mut c = TcpStream::connect(s.local_addr()).unwrap();
            write!(c, "GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
            let mut answer = String::new();
            c.read_to_string(&mut answer).unwrap();
            answer
        };
        let root = get("/");
        assert!(root.starts_with("HTTP/1.1 200 OK"), "{root}");
        assert!(root.contains("foxglove.sdk.v1") && root.ends_with("</html>\n"));
        let other = get("/favicon.ico");
        assert!(other.starts_with("HTTP/1.1 404"), "{other}");
        assert!(other.contains("Foxglove WebSocket server"));
        // The WebSocket still works beside it.
        assert!(connect(&s, "foxglove.sdk.v1").is_ok());
    }

    #[test]
    fn viewers_beyond_the_limit_are_answered_busy_and_a_huge_request_ends_only_its_sender() {
        use std::io::Read;
        let s = server(Limits::default());
        let mut viewers: Vec<_> = (0..MAX_CONNECTIONS)
            .map(|_| connect(&s, "foxglove.sdk.v1").unwrap())
            .collect();
        let mut extra = TcpStream::connect(s.local_addr()).unwrap();
        let mut answer = String::new();
        extra.read_to_string(&mut answer).unwrap();
        assert!(answer.starts_with("HTTP/1.1 503"), "{answer}");
        // One viewer sends 2 MiB: it is disconnected, the others stay.
        let huge = Message::text("x".repeat(2 << 20));
        let _ = viewers[0].send(huge);
        let mut gone = false;
        for _ in 0..10 {
            match viewers[0].read() {
                Ok(Message::Close(_)) | Err(_) => {
                    gone = true;
                    break;
                }
                Ok(_) => {}
            }
        }
        assert!(gone, "the sender of a huge request stays connected");
        json(&mut viewers[1]);
        assert_eq!(json(&mut viewers[1])["op"], "advertise");
    }

    #[test]
    fn logging_while_viewers_subscribe_and_unsubscribe_never_deadlocks() {
        // The whole exchange runs on a thread of its own: a deadlock fails the test in 30 s
        // instead of hanging it.
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let s = Arc::new(server(Limits::default()));
            let mut viewers: Vec<_> = (0..3)
                .map(|_| connect(&s, "foxglove.sdk.v1").unwrap())
                .collect();
            let done = Arc::new(AtomicBool::new(false));
            let logger = {
                let (s, done) = (s.clone(), done.clone());
                std::thread::spawn(move || {
                    let mut t = 0;
                    while !done.load(Ordering::SeqCst) {
                        s.log(0, t, b"episode");
                        s.log(8, t, b"map");
                        t += 1;
                    }
                    t
                })
            };
            for round in 0..200u32 {
                for ws in &mut viewers {
                    let op = if round % 2 == 0 {
                        r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":0},{"id":2,"channelId":8}]}"#
                    } else {
                        r#"{"op":"unsubscribe","subscriptionIds":[1,2]}"#
                    };
                    ws.send(Message::text(op)).unwrap();
                }
                let _ = s.stats();
            }
            // The viewers' threads still move frames, and the logger still logs.
            while s.stats().sent < 100 {
                std::thread::sleep(Duration::from_millis(10));
            }
            done.store(true, Ordering::SeqCst);
            let logged = logger.join().unwrap();
            drop(viewers);
            tx.send(logged).unwrap();
        });
        let logged = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("deadlocked: logging, subscribing and counting did not finish within 30 s");
        assert!(logged > 0);
    }

    #[test]
    fn a_new_episode_starts_the_clock_over_and_greets_every_viewer_again() {
        let s = server(Limits::default());
        let mut ws = connect(&s, "foxglove.sdk.v1").unwrap();
        assert_eq!(
            json(&mut ws)["sessionId"]
                .as_str()
                .map(|id| id.starts_with("ridematch-")),
            Some(true)
        );
        json(&mut ws);
        s.log(8, 600_000_000_000, b"end of episode 1");
        assert_eq!(binary(&mut ws), protocol::time(600_000_000_000));
        s.new_episode("run-2");
        let info = json(&mut ws);
        assert_eq!(
            (info["op"].as_str(), info["sessionId"].as_str()),
            (Some("serverInfo"), Some("run-2"))
        );
        assert_eq!(json(&mut ws)["op"], "advertise");
        s.log(8, 0, b"start of episode 2");
        assert_eq!(binary(&mut ws), protocol::time(0), "the clock starts over");
        let stats = s.stats();
        assert_eq!(stats.viewers, 1, "a connected viewer counts");
    }
}
