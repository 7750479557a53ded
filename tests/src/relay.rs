//! A delaying TCP relay (issue 15): the link delay between test hosts on kernels without the
//! `netem` qdisc.
//!
//! [`Relay::start`] listens on `listen` (e.g. the test bridge's 10.231.N.1, reachable from
//! every [`crate::netns::TestHost`], or 127.0.0.1); for each accepted connection it connects to
//! `target` and forwards both directions. Each chunk read from one side is delivered to the
//! other after `delay + jitter_i`, where `jitter_i` is uniform in `[−jitter, +jitter]`, drawn
//! from a SplitMix64 stream seeded by `(seed, connection, direction)` — the same seed gives the
//! same sequence of delays. Order is kept per direction: a chunk's due time is
//! `max(t_read + delay + jitter_i, due of the previous chunk)`, so a small jitter never
//! reorders bytes (TCP would not either); the price is that, under a dense stream, a chunk can
//! wait a little longer than its own draw.
//!
//! One reader and one writer thread per direction, sleeping until the next due time (no
//! spinning). [`Relay::stats`] counts connections, chunks and bytes per direction and the
//! smallest and largest delay actually applied, and checks the order. Dropping the relay
//! closes the listener and every connection.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The delay of a [`Relay`]: each chunk waits `delay ± jitter` (uniform, seeded).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Delay {
    /// Mean delay per chunk and direction.
    pub delay: Duration,
    /// Half-width of the uniform jitter (must not exceed `delay`).
    pub jitter: Duration,
    /// Seed of the jitter.
    pub seed: u64,
}

impl Delay {
    /// `delay ± jitter`, seed 0.
    pub fn new(delay: Duration, jitter: Duration) -> Self {
        Self { delay, jitter: jitter.min(delay), seed: 0 }
    }
}

/// What a relay did, per direction: index 0 is client → target, 1 is target → client.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RelayStats {
    /// Connections accepted.
    pub connections: u64,
    /// Chunks delivered (counted as their write starts).
    pub chunks: [u64; 2],
    /// Bytes delivered (likewise).
    pub bytes: [u64; 2],
    /// Smallest delay applied to a chunk (read → written), over both directions.
    pub min_applied: Option<Duration>,
    /// Largest delay applied to a chunk.
    pub max_applied: Option<Duration>,
    /// Chunks written before one read earlier in the same direction (must stay 0).
    pub out_of_order: u64,
}

/// The seedable generator of the jitter: the fault schedules' SplitMix64 (mlcd-common), so
/// the relay's delays are drawn exactly as `random:` kill specs are.
pub use mlcd_common::faults::SplitMix64;

impl Delay {
    /// The delay of the next chunk from `rng`: `delay + (2u − 1)·jitter`, u uniform in [0, 1).
    pub fn draw(&self, rng: &mut SplitMix64) -> Duration {
        let j = self.jitter.as_secs_f64() * (2.0 * rng.next_f64() - 1.0);
        Duration::from_secs_f64((self.delay.as_secs_f64() + j).max(0.0))
    }
}

struct Shared {
    stop: AtomicBool,
    stats: Mutex<RelayStats>,
    /// Every stream of every connection, to shut down on drop.
    streams: Mutex<Vec<TcpStream>>,
}

/// A running delaying relay; stops when dropped.
pub struct Relay {
    addr: SocketAddr,
    shared: Arc<Shared>,
    acceptor: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Relay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Relay").field("addr", &self.addr).finish()
    }
}

impl Relay {
    /// Listens on `listen` (port 0: any free port) and relays every connection to `target`
    /// with `delay`.
    pub fn start(listen: SocketAddr, target: SocketAddr, delay: Delay) -> std::io::Result<Relay> {
        let listener = TcpListener::bind(listen)?;
        let addr = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            stats: Mutex::new(RelayStats::default()),
            streams: Mutex::new(Vec::new()),
        });
        let sh = shared.clone();
        let acceptor = std::thread::Builder::new().name("relay-accept".into()).spawn(move || {
            let mut conn = 0u64;
            while !sh.stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((client, _)) => {
                        let _ = client.set_nonblocking(false);
                        if let Ok(server) = TcpStream::connect_timeout(&target, Duration::from_secs(5)) {
                            relay_pair(&sh, client, server, delay, conn);
                            conn += 1;
                        }
                    }
                    // Nothing pending: look again in 10 ms (the relay is idle, not spinning).
                    Err(_) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
        })?;
        Ok(Relay { addr, shared, acceptor: Some(acceptor) })
    }

    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `tcp/ADDR:PORT`: the zenoh endpoint to connect to instead of the target.
    pub fn endpoint(&self) -> String {
        format!("tcp/{}", self.addr)
    }

    /// What it did so far.
    pub fn stats(&self) -> RelayStats {
        *self.shared.stats.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for s in self.shared.streams.lock().unwrap_or_else(|p| p.into_inner()).iter() {
            let _ = s.shutdown(Shutdown::Both);
        }
        if let Some(a) = self.acceptor.take() {
            let _ = a.join();
        }
    }
}

fn relay_pair(sh: &Arc<Shared>, client: TcpStream, server: TcpStream, delay: Delay, conn: u64) {
    let _ = client.set_nodelay(true);
    let _ = server.set_nodelay(true);
    let (Ok(c2), Ok(s2)) = (client.try_clone(), server.try_clone()) else { return };
    {
        let mut streams = sh.streams.lock().unwrap_or_else(|p| p.into_inner());
        for s in [&client, &server] {
            if let Ok(c) = s.try_clone() {
                streams.push(c);
            }
        }
    }
    sh.stats.lock().unwrap_or_else(|p| p.into_inner()).connections += 1;
    // Direction 0: client → server; 1: server → client.
    direction(sh, client, s2, delay, conn, 0);
    direction(sh, server, c2, delay, conn, 1);
}

/// A chunk on its way: its bytes, when it was read, when it is due, its number.
struct Chunk {
    bytes: Vec<u8>,
    read_at: Instant,
    due: Instant,
    seq: u64,
}

fn direction(sh: &Arc<Shared>, mut from: TcpStream, mut to: TcpStream, delay: Delay, conn: u64, dir: usize) {
    let (tx, rx) = mpsc::channel::<Chunk>();
    let mut rng = SplitMix64::new(delay.seed ^ conn.wrapping_mul(0x9E37_79B9) ^ (dir as u64).wrapping_mul(0x85EB_CA6B));
    let reader = move || {
        let mut buf = vec![0u8; 64 * 1024];
        let mut last_due: Option<Instant> = None;
        let mut seq = 0u64;
        loop {
            match from.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    let read_at = Instant::now();
                    let mut due = read_at + delay.draw(&mut rng);
                    if let Some(prev) = last_due {
                        due = due.max(prev);
                    }
                    last_due = Some(due);
                    if tx.send(Chunk { bytes: buf[..n].to_vec(), read_at, due, seq }).is_err() {
                        break;
                    }
                    seq += 1;
                }
            }
        }
        // Dropping `tx` ends the writer once it has delivered what is pending.
    };
    let sh = sh.clone();
    let writer = move || {
        let mut next = 0u64;
        while let Ok(c) = rx.recv() {
            std::thread::sleep(c.due.saturating_duration_since(Instant::now()));
            // Counted before it is written, so that a reader who got the bytes sees them counted.
            {
                let applied = c.read_at.elapsed();
                let mut st = sh.stats.lock().unwrap_or_else(|p| p.into_inner());
                st.chunks[dir] += 1;
                st.bytes[dir] += c.bytes.len() as u64;
                st.min_applied = Some(st.min_applied.map_or(applied, |m| m.min(applied)));
                st.max_applied = Some(st.max_applied.map_or(applied, |m| m.max(applied)));
                if c.seq != next {
                    st.out_of_order += 1;
                }
                next = c.seq + 1;
            }
            if to.write_all(&c.bytes).is_err() {
                break;
            }
        }
        // The source closed: pass the end on (half close), so the other side sees EOF.
        let _ = to.shutdown(Shutdown::Write);
    };
    let _ = std::thread::Builder::new().name(format!("relay-r{conn}.{dir}")).spawn(reader);
    let _ = std::thread::Builder::new().name(format!("relay-w{conn}.{dir}")).spawn(writer);
}
