//! The live view: the recording's channels served over the Foxglove WebSocket protocol
//! (subprotocol `foxglove.websocket.v1`), so Foxglove's "Open connection" shows the swarm
//! while it flies.
//!
//! Protocol (server side, the subset a viewer needs):
//! - on connect the server sends `serverInfo` and one `advertise` listing every channel
//!   (id = channel index + 1, `encoding: "json"`, `schemaEncoding: "jsonschema"`);
//! - the client sends `subscribe` `{subscriptions: [{id, channelId}]}` and `unsubscribe`
//!   `{subscriptionIds: [...]}`;
//! - each message goes out as a binary frame: opcode `0x01`, subscription id (u32 LE),
//!   log time in ns (u64 LE), the JSON payload.
//!
//! Nothing here can block the swarm: an accept thread does the handshakes; the recorder thread
//! writes to non-blocking sockets whose pending output is bounded
//! ([`MAX_PENDING_BYTES`] per client); a message that does not fit is dropped and counted.

use super::channels::Channels;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

/// Where `--live` listens when no address is given.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";
/// The Foxglove WebSocket subprotocol.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Output a slow client may have pending before its messages are dropped.
pub const MAX_PENDING_BYTES: usize = 8 << 20;
/// How often the accept thread looks for new connections.
const ACCEPT_POLL: Duration = Duration::from_millis(50);

struct Client {
    ws: WebSocket<TcpStream>,
    /// channel id → subscription id.
    subs: BTreeMap<u32, u32>,
    alive: bool,
}

/// What the live server did (`summary.json`: `runtime.recording.live`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LiveStats {
    /// Clients that completed the handshake.
    pub clients: u64,
    /// Messages handed to a client's socket.
    pub sent: u64,
    /// Messages dropped because a client's pending output was full.
    pub dropped: u64,
}

/// A listening Foxglove WebSocket server.
pub struct LiveServer {
    addr: SocketAddr,
    clients: Arc<Mutex<Vec<Client>>>,
    stop: Arc<AtomicBool>,
    accepted: Arc<AtomicU64>,
    accept: Option<JoinHandle<()>>,
    stats: LiveStats,
}

fn advertise(channels: &Channels) -> String {
    let list: Vec<Value> = channels
        .list()
        .iter()
        .enumerate()
        .map(|(i, c)| {
            json!({
                "id": i + 1,
                "topic": c.topic,
                "encoding": "json",
                "schemaName": c.schema_name,
                "schema": c.schema,
                "schemaEncoding": "jsonschema",
            })
        })
        .collect();
    json!({ "op": "advertise", "channels": list }).to_string()
}

fn server_info() -> String {
    json!({
        "op": "serverInfo",
        "name": "mlcd",
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": {},
        "sessionId": format!("mlcd-{}", std::process::id()),
    })
    .to_string()
}

/// Handshake (blocking, with timeouts) and greeting of one connection.
fn greet(stream: TcpStream, hello: &[String]) -> Option<Client> {
    stream.set_nonblocking(false).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    stream.set_write_timeout(Some(Duration::from_secs(5))).ok()?;
    let _ = stream.set_nodelay(true);
    let callback = |req: &tungstenite::handshake::server::Request,
                    mut resp: tungstenite::handshake::server::Response| {
        let offered = req
            .headers()
            .get_all("Sec-WebSocket-Protocol")
            .iter()
            .filter_map(|h| h.to_str().ok())
            .any(|h| h.split(',').any(|p| p.trim() == SUBPROTOCOL));
        if offered {
            if let Ok(v) = SUBPROTOCOL.parse() {
                resp.headers_mut().insert("Sec-WebSocket-Protocol", v);
            }
        }
        Ok(resp)
    };
    let config = WebSocketConfig::default().max_write_buffer_size(MAX_PENDING_BYTES);
    let mut ws = tungstenite::accept_hdr_with_config(stream, callback, Some(config)).ok()?;
    for m in hello {
        ws.send(Message::text(m.clone())).ok()?;
    }
    ws.get_ref().set_nonblocking(true).ok()?;
    Some(Client { ws, subs: BTreeMap::new(), alive: true })
}

/// Why the live view cannot listen. Each names the address (`--live`).
#[derive(Debug, thiserror::Error)]
pub enum LiveBindError {
    /// The address cannot be bound.
    #[error("--live {addr}: unable to listen: {source}")]
    Listen {
        /// The address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
    /// The accept thread cannot be started.
    #[error("--live {addr}: unable to start the accept thread: {source}")]
    Thread {
        /// The address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
    /// The bound socket cannot be set up.
    #[error("--live {addr}: {source}")]
    Socket {
        /// The address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
}

impl LiveServer {
    /// Listens on `addr` and starts accepting clients of `channels`. The error names the address.
    pub fn bind(addr: SocketAddr, channels: &Channels) -> Result<Self, LiveBindError> {
        let listener = TcpListener::bind(addr).map_err(|source| LiveBindError::Listen { addr, source })?;
        let addr = listener.local_addr().map_err(|source| LiveBindError::Socket { addr, source })?;
        listener.set_nonblocking(true).map_err(|source| LiveBindError::Socket { addr, source })?;
        let clients: Arc<Mutex<Vec<Client>>> = Arc::default();
        let stop = Arc::new(AtomicBool::new(false));
        let accepted = Arc::new(AtomicU64::new(0));
        let hello = vec![server_info(), advertise(channels)];
        let (c, s, n) = (clients.clone(), stop.clone(), accepted.clone());
        let accept = std::thread::Builder::new()
            .name("mlcd-live-accept".into())
            .spawn(move || {
                while !s.load(Ordering::Relaxed) {
                    match listener.accept() {
                        Ok((stream, _peer)) => {
                            if let Some(client) = greet(stream, &hello) {
                                n.fetch_add(1, Ordering::Relaxed);
                                if let Ok(mut v) = c.lock() {
                                    v.push(client);
                                }
                            }
                        }
                        Err(_) => std::thread::sleep(ACCEPT_POLL),
                    }
                }
            })
            .map_err(|source| LiveBindError::Thread { addr, source })?;
        Ok(Self { addr, clients, stop, accepted, accept: Some(accept), stats: LiveStats::default() })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Reads what clients sent (subscriptions), pushes pending output, forgets closed clients.
    pub fn poll(&mut self) {
        let Ok(mut clients) = self.clients.lock() else { return };
        for c in clients.iter_mut() {
            loop {
                match c.ws.read() {
                    Ok(Message::Text(t)) => handle(c, t.as_str()),
                    Ok(Message::Close(_)) => {
                        c.alive = false;
                        break;
                    }
                    Ok(_) => {}
                    Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                    Err(_) => {
                        c.alive = false;
                        break;
                    }
                }
            }
            match c.ws.flush() {
                Ok(()) => {}
                Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(_) => c.alive = false,
            }
        }
        clients.retain(|c| c.alive);
    }

    /// Sends one message of channel index `ch` to every client subscribed to it.
    pub fn publish(&mut self, ch: usize, log_ns: u64, data: &[u8]) {
        let Ok(mut clients) = self.clients.lock() else { return };
        let channel = (ch + 1) as u32;
        for c in clients.iter_mut().filter(|c| c.alive) {
            let Some(&sub) = c.subs.get(&channel) else { continue };
            let mut frame = Vec::with_capacity(13 + data.len());
            frame.push(0x01);
            frame.extend_from_slice(&sub.to_le_bytes());
            frame.extend_from_slice(&log_ns.to_le_bytes());
            frame.extend_from_slice(data);
            match c.ws.write(Message::binary(frame)) {
                Ok(()) => self.stats.sent += 1,
                Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => self.stats.sent += 1,
                Err(tungstenite::Error::WriteBufferFull(_)) => self.stats.dropped += 1,
                Err(_) => c.alive = false,
            }
        }
    }

    /// Stops accepting, closes every client and returns what was done.
    pub fn stop(mut self) -> LiveStats {
        self.poll();
        self.shutdown();
        self.stats.clients = self.accepted.load(Ordering::Relaxed);
        self.stats.clone()
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
        if let Ok(mut clients) = self.clients.lock() {
            for c in clients.iter_mut() {
                let _ = c.ws.get_ref().set_nonblocking(false);
                let _ = c.ws.close(None);
                let _ = c.ws.flush();
            }
            clients.clear();
        }
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// A client's `subscribe` / `unsubscribe`; anything else is ignored.
fn handle(c: &mut Client, text: &str) {
    let Ok(v) = serde_json::from_str::<Value>(text) else { return };
    match v.get("op").and_then(Value::as_str) {
        Some("subscribe") => {
            for s in v.get("subscriptions").and_then(Value::as_array).into_iter().flatten() {
                let id = s.get("id").and_then(Value::as_u64);
                let ch = s.get("channelId").and_then(Value::as_u64);
                if let (Some(id), Some(ch)) = (id, ch) {
                    c.subs.insert(ch as u32, id as u32);
                }
            }
        }
        Some("unsubscribe") => {
            let ids: Vec<u32> = v
                .get("subscriptionIds")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
                .filter_map(Value::as_u64)
                .map(|x| x as u32)
                .collect();
            c.subs.retain(|_, s| !ids.contains(s));
        }
        _ => {}
    }
}
