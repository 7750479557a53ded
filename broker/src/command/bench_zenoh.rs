//! `mlcd bench zenoh`: the raw zenoh round trip over a given link (issue 15), the floor the
//! cross-host hop of the swarm is compared with.
//!
//! Two processes, usually on two hosts: the **pong** side subscribes to `KEY/ping` and puts
//! every sample it receives back, unchanged, on `KEY/pong`; the **ping** side puts a sample of
//! `--size` bytes on `KEY/ping`, waits for the same sequence number on `KEY/pong` and records
//! the round trip `t_answer − t_sent` (one clock: the ping's `Instant`), one ping in flight at
//! a time. A ping not answered within `--timeout-ms` is *lost* (its late answer, if any, is
//! counted as `late` and not timed), so a cut link shows as lost pings and an outage, and the
//! ping goes on until `--count` pings were sent: the report says whether answers came back
//! after the last loss (the link recovered).
//!
//! Payload: bytes 0‥8 the sequence number (little endian), byte 8 the kind (0 ping, 1 end),
//! zero padding up to `--size`. The ping ends by sending an *end* sample; the pong prints how
//! many it echoed for that ping and goes on serving the next ping (until it is killed), or with
//! `--once` exits 0.
//!
//! The session is a zenoh peer that talks only to the given endpoints: multicast scouting and
//! gossip are off, so nothing is discovered and no traffic goes anywhere else. Samples are
//! *express* (not batched) and reliable (zenoh over TCP).
//!
//! Prints a table; `--json FILE` also writes [`BenchZenohReport`] (`mlcd schema bench-zenoh`).

use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use crate::output::bench::BenchZenohReport;
use anyhow::anyhow;
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Header of a payload: the sequence number (8 bytes) and the kind (1 byte).
const HEADER: usize = 9;
/// The largest `--size` accepted (bytes).
const MAX_SIZE: usize = 1 << 20;
const KIND_PING: u8 = 0;
const KIND_END: u8 = 1;

/// `mlcd bench zenoh`.
#[derive(Debug, Args)]
pub struct BenchZenohArgs {
    /// Connect to this zenoh endpoint, e.g. `tcp/10.231.1.1:7447`.
    #[arg(long, value_name = "ENDPOINT", required_unless_present = "listen")]
    pub connect: Option<String>,
    /// Listen on this zenoh endpoint, e.g. `tcp/0.0.0.0:7447`.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Option<String>,
    /// `pong` echoes, `ping` measures (default: `pong` with `--listen` alone, else `ping`).
    #[arg(long, value_enum)]
    pub role: Option<Role>,
    /// Pings measured (after `--warmup` unmeasured ones).
    #[arg(long, default_value_t = 1000)]
    pub count: u32,
    /// Unmeasured pings sent first, once the pong answers.
    #[arg(long, default_value_t = 20)]
    pub warmup: u32,
    /// Payload bytes per sample (9 … 1048576).
    #[arg(long, value_name = "B", default_value_t = 64)]
    pub size: usize,
    /// Pause between the start of two pings (ms; 0: back to back).
    #[arg(long, value_name = "MS", default_value_t = 0.0)]
    pub interval_ms: f64,
    /// A ping not answered within this time is lost (ms).
    #[arg(long, value_name = "MS", default_value_t = 1000)]
    pub timeout_ms: u64,
    /// How long the ping waits for the pong to answer at all before giving up (s).
    #[arg(long, value_name = "S", default_value_t = 20.0)]
    pub wait_s: f64,
    /// Key expression prefix (`KEY/ping`, `KEY/pong`): lets several pairs share a network.
    #[arg(long, value_name = "KEY", default_value = "mlcd/bench/zenoh")]
    pub key: String,
    /// Pong: exit 0 when the first ping ends (default: serve pings until killed).
    #[arg(long)]
    pub once: bool,
    /// Also write the ping's report as JSON to FILE (`mlcd schema bench-zenoh`).
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// The side of the ping–pong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Role {
    /// Sends pings and measures the round trip.
    Ping,
    /// Echoes every ping.
    Pong,
}

fn bad(msg: String) -> CliError {
    CliError::bad(anyhow!(msg))
}

fn zfail(what: &str) -> impl FnOnce(zenoh::Error) -> CliError + '_ {
    move |e| CliError::failed(anyhow!("zenoh: {what}: {e}"))
}

/// Checks the flags; the role they ask for.
fn validate(a: &BenchZenohArgs) -> Result<Role, CliError> {
    let role = a.role.unwrap_or(if a.connect.is_none() { Role::Pong } else { Role::Ping });
    for (flag, ep) in [("--connect", &a.connect), ("--listen", &a.listen)] {
        if let Some(ep) = ep {
            check_endpoint(flag, ep)?;
        }
    }
    if a.size < HEADER || a.size > MAX_SIZE {
        return Err(bad(format!("--size {}: must be between {HEADER} and {MAX_SIZE} bytes", a.size)));
    }
    if role == Role::Ping && a.count == 0 {
        return Err(bad("--count must be at least 1".into()));
    }
    if !a.interval_ms.is_finite() || a.interval_ms < 0.0 || a.interval_ms > 60_000.0 {
        return Err(bad(format!("--interval-ms {}: must be between 0 and 60000", a.interval_ms)));
    }
    if a.timeout_ms == 0 || a.timeout_ms > 600_000 {
        return Err(bad(format!("--timeout-ms {}: must be between 1 and 600000", a.timeout_ms)));
    }
    if !a.wait_s.is_finite() || a.wait_s <= 0.0 || a.wait_s > 3600.0 {
        return Err(bad(format!("--wait-s {}: must be a positive number of seconds up to 3600", a.wait_s)));
    }
    if zenoh::key_expr::KeyExpr::try_from(format!("{}/ping", a.key)).is_err() || a.key.contains(['*', '$', '#', '?']) {
        return Err(bad(format!("--key {:?}: not a plain zenoh key expression (e.g. mlcd/bench/zenoh)", a.key)));
    }
    Ok(role)
}

/// An endpoint in zenoh's `PROTOCOL/ADDRESS` syntax, of a transport this build has.
fn check_endpoint(flag: &str, ep: &str) -> Result<(), CliError> {
    let parsed: Result<zenoh::config::EndPoint, _> = ep.parse();
    match parsed {
        Err(e) => Err(bad(format!("{flag} {ep:?}: not a zenoh endpoint (e.g. tcp/127.0.0.1:7447): {e}"))),
        Ok(p) if p.protocol().as_str() != "tcp" => {
            Err(bad(format!("{flag} {ep:?}: only tcp/ endpoints are built in (e.g. tcp/127.0.0.1:7447)")))
        }
        Ok(_) => Ok(()),
    }
}

/// The zenoh configuration: a peer that listens and connects only where told, no multicast
/// scouting, no gossip.
fn config(a: &BenchZenohArgs) -> Result<zenoh::Config, CliError> {
    let mut c = zenoh::Config::default();
    let list = |ep: &Option<String>| serde_json::to_string(&ep.iter().collect::<Vec<_>>()).unwrap_or_default();
    let set = |c: &mut zenoh::Config, key: &str, value: &str| {
        c.insert_json5(key, value).map_err(|e| CliError::failed(anyhow!("zenoh configuration {key} = {value}: {e}")))
    };
    set(&mut c, "mode", "\"peer\"")?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    set(&mut c, "listen/endpoints", &list(&a.listen))?;
    set(&mut c, "connect/endpoints", &list(&a.connect))?;
    // A peer keeps retrying an endpoint that is not up yet (the pong may start later).
    set(&mut c, "connect/exit_on_failure", "false")?;
    set(&mut c, "listen/exit_on_failure", "true")?;
    Ok(c)
}

/// Runs `mlcd bench zenoh`.
pub fn run(a: &BenchZenohArgs) -> CmdResult {
    let role = validate(a)?;
    let session = zenoh::open(config(a)?).wait().map_err(|e| {
        let ep = a.listen.as_deref().or(a.connect.as_deref()).unwrap_or("");
        CliError::failed(anyhow!("zenoh: unable to open a session on {ep}: {e}"))
    })?;
    let result = match role {
        Role::Pong => pong(a, &session),
        Role::Ping => ping(a, &session),
    };
    let _ = session.close().wait();
    result
}

fn pong(a: &BenchZenohArgs, session: &zenoh::Session) -> CmdResult {
    let tx = session
        .declare_publisher(format!("{}/pong", a.key))
        .express(true)
        .wait()
        .map_err(zfail("declare the pong publisher"))?;
    let rx =
        session.declare_subscriber(format!("{}/ping", a.key)).wait().map_err(zfail("declare the ping subscriber"))?;
    println!(
        "mlcd bench zenoh: pong on {} (listen {}, connect {})",
        a.key,
        a.listen.as_deref().unwrap_or("-"),
        a.connect.as_deref().unwrap_or("-")
    );
    let mut echoed = 0u64;
    loop {
        let s = rx.recv().map_err(zfail("receive a ping"))?;
        let bytes = s.payload().to_bytes();
        if bytes.len() >= HEADER && bytes[8] == KIND_END {
            println!("  echoed {echoed} pings; the ping ended");
            if a.once {
                return Ok(exit_codes::SUCCESS);
            }
            echoed = 0;
            continue;
        }
        tx.put(bytes.into_owned()).wait().map_err(zfail("put a pong"))?;
        echoed += 1;
    }
}

fn payload(seq: u64, kind: u8, size: usize) -> Vec<u8> {
    let mut p = vec![0u8; size];
    p[..8].copy_from_slice(&seq.to_le_bytes());
    p[8] = kind;
    p
}

fn seq_of(bytes: &[u8]) -> Option<u64> {
    let head: [u8; 8] = bytes.get(..8)?.try_into().ok()?;
    Some(u64::from_le_bytes(head))
}

/// What one ping became.
enum Outcome {
    /// Answered after this many nanoseconds.
    Answered(u64),
    Lost,
}

struct Pinger<'a> {
    tx: zenoh::pubsub::Publisher<'a>,
    rx: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    size: usize,
    next_seq: u64,
    /// Answers to pings already given up on.
    late: u64,
}

impl Pinger<'_> {
    /// Sends one ping and waits up to `timeout` for its answer.
    fn ping(&mut self, timeout: Duration) -> Result<Outcome, CliError> {
        let seq = self.next_seq;
        self.next_seq += 1;
        let sent = Instant::now();
        self.tx.put(payload(seq, KIND_PING, self.size)).wait().map_err(zfail("put a ping"))?;
        let deadline = sent + timeout;
        loop {
            let Some(s) = self.rx.recv_deadline(deadline).map_err(zfail("receive a pong"))? else {
                return Ok(Outcome::Lost);
            };
            match seq_of(&s.payload().to_bytes()) {
                Some(got) if got == seq => {
                    let ns = u64::try_from(sent.elapsed().as_nanos()).unwrap_or(u64::MAX);
                    return Ok(Outcome::Answered(ns.max(1)));
                }
                _ => self.late += 1,
            }
        }
    }
}

fn ping(a: &BenchZenohArgs, session: &zenoh::Session) -> CmdResult {
    let tx = session
        .declare_publisher(format!("{}/ping", a.key))
        .express(true)
        .wait()
        .map_err(zfail("declare the ping publisher"))?;
    let rx =
        session.declare_subscriber(format!("{}/pong", a.key)).wait().map_err(zfail("declare the pong subscriber"))?;
    let mut p = Pinger { tx, rx, size: a.size, next_seq: 0, late: 0 };
    let link = match (&a.connect, &a.listen) {
        (Some(c), _) => format!("connect {c}"),
        (None, Some(l)) => format!("listen {l}"),
        (None, None) => String::new(),
    };
    println!(
        "mlcd bench zenoh: ping on {} ({link}), {} pings of {} B, interval {} ms, timeout {} ms",
        a.key, a.count, a.size, a.interval_ms, a.timeout_ms
    );
    // Wait for the pong: one ping every 200 ms until one is answered.
    let t0 = Instant::now();
    loop {
        if let Outcome::Answered(_) = p.ping(Duration::from_millis(200))? {
            break;
        }
        if t0.elapsed().as_secs_f64() > a.wait_s {
            return Err(CliError::failed(anyhow!(
                "no pong answered on {} within {} s ({link}): is `mlcd bench zenoh --role pong` running there?",
                a.key,
                a.wait_s
            )));
        }
    }
    let connect_s = t0.elapsed().as_secs_f64();
    let timeout = Duration::from_millis(a.timeout_ms);
    for _ in 0..a.warmup {
        p.ping(timeout)?;
    }
    // (A line of its own: a test waits for it before it cuts the link.)
    println!("  the pong answered after {connect_s:.3} s; measuring");
    let interval = Duration::from_secs_f64(a.interval_ms / 1000.0);
    let mut hist = crate::latency::ns_histogram();
    let (mut lost, mut answered, mut answered_after_loss) = (0u64, 0u64, 0u64);
    let (mut last_answer, mut longest_gap) = (Instant::now(), Duration::ZERO);
    let start = Instant::now();
    for i in 0..a.count {
        let due = start + interval * i;
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        match p.ping(timeout)? {
            Outcome::Answered(ns) => {
                let _ = hist.record(ns);
                answered += 1;
                answered_after_loss += 1;
                longest_gap = longest_gap.max(last_answer.elapsed());
                last_answer = Instant::now();
            }
            Outcome::Lost => {
                lost += 1;
                answered_after_loss = 0;
            }
        }
    }
    longest_gap = longest_gap.max(last_answer.elapsed());
    let wall_s = start.elapsed().as_secs_f64();
    // Tell the pong to end (best effort: it may already be gone).
    let _ = p.tx.put(payload(p.next_seq, KIND_END, a.size)).wait();
    let rtt = crate::latency::us_stats(&hist);
    let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}"));
    println!(
        "  {:>8} {:>8} {:>8} {:>10} {:>10} {:>10} {:>10}",
        "sent", "answered", "lost", "p50 µs", "p99 µs", "max µs", "mean µs"
    );
    println!(
        "  {:>8} {:>8} {:>8} {:>10} {:>10} {:>10} {:>10}",
        a.count,
        answered,
        lost,
        f(rtt.p50),
        f(rtt.p99),
        f(rtt.max),
        f(rtt.mean)
    );
    println!(
        "  late answers {}, longest time without an answer {:.3} s, answered after the last loss {}",
        p.late,
        longest_gap.as_secs_f64(),
        if lost == 0 { "-".to_string() } else { answered_after_loss.to_string() }
    );
    let report = BenchZenohReport {
        key: a.key.clone(),
        connect: a.connect.clone(),
        listen: a.listen.clone(),
        size_b: a.size as u64,
        interval_ms: a.interval_ms,
        timeout_ms: a.timeout_ms,
        sent: u64::from(a.count),
        answered,
        lost,
        late: p.late,
        answered_after_last_loss: answered_after_loss,
        longest_gap_s: longest_gap.as_secs_f64(),
        connect_s,
        wall_s,
        round_trip_us: rtt,
    };
    if let Some(path) = &a.json {
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| bad(format!("--json {}: not a file name", path.display())))?;
        crate::output::write_json(&dir, name, &report).map_err(CliError::failed)?;
    }
    Ok(if answered == 0 { exit_codes::RUN_FAILED } else { exit_codes::SUCCESS })
}

/// The key prefix under which the `mlcd host` daemon `name` answers raw pings on its own
/// session (issue 15, `mlcd bench latency --hosts`): `KEY/ping` is echoed on `KEY/pong`, so a
/// broker measures the raw zenoh round trip to that host over the link the run uses.
pub fn host_key(name: &str) -> String {
    format!("mlcd/host/{name}/zenoh")
}

/// Echoes every sample of `KEY/ping` on `KEY/pong` (express) from zenoh's receive task, for
/// as long as the returned subscriber lives: the daemon's always-on pong.
pub fn serve_pong(session: &zenoh::Session, key: &str) -> zenoh::Result<zenoh::pubsub::Subscriber<()>> {
    let tx = session.declare_publisher(format!("{key}/pong")).express(true).wait()?;
    session
        .declare_subscriber(format!("{key}/ping"))
        .callback(move |s| {
            let _ = tx.put(s.payload().clone()).wait();
        })
        .wait()
}

/// One ping in flight at a time to the pong on `key` (the daemon's, [`serve_pong`]): for the
/// pings `mlcd bench latency --hosts` sends while the swarm runs.
pub struct HostPinger<'a>(Pinger<'a>);

impl<'a> HostPinger<'a> {
    /// Declares the ping publisher and the pong subscriber on `session`; waits up to `wait`
    /// for a first answer.
    pub fn new(session: &'a zenoh::Session, key: &str, wait: Duration) -> Result<Self, CliError> {
        let tx = session
            .declare_publisher(format!("{key}/ping"))
            .express(true)
            .wait()
            .map_err(zfail("declare the ping publisher"))?;
        let rx =
            session.declare_subscriber(format!("{key}/pong")).wait().map_err(zfail("declare the pong subscriber"))?;
        let mut p = Pinger { tx, rx, size: 64, next_seq: 0, late: 0 };
        let t0 = Instant::now();
        while !matches!(p.ping(Duration::from_millis(200))?, Outcome::Answered(_)) {
            if t0.elapsed() > wait {
                return Err(CliError::failed(anyhow!("no pong answered on {key} within {wait:?}")));
            }
        }
        Ok(Self(p))
    }

    /// One round trip (ns), `None` if not answered within `timeout`.
    pub fn once(&mut self, timeout: Duration) -> Result<Option<u64>, CliError> {
        Ok(match self.0.ping(timeout)? {
            Outcome::Answered(ns) => Some(ns),
            Outcome::Lost => None,
        })
    }
}

/// The raw zenoh round trips to a pong on `key` through `session`: waits up to `wait` for a
/// first answer, sends `warmup` unmeasured pings, then measures `count`, one in flight
/// (64-byte samples, each lost after `timeout`). `(round trips, lost)`.
pub fn round_trips(
    session: &zenoh::Session,
    key: &str,
    count: u32,
    warmup: u32,
    timeout: Duration,
    wait: Duration,
) -> Result<(crate::output::summary::LatencyUs, u64), CliError> {
    let tx = session
        .declare_publisher(format!("{key}/ping"))
        .express(true)
        .wait()
        .map_err(zfail("declare the ping publisher"))?;
    let rx = session.declare_subscriber(format!("{key}/pong")).wait().map_err(zfail("declare the pong subscriber"))?;
    let mut p = Pinger { tx, rx, size: 64, next_seq: 0, late: 0 };
    let t0 = Instant::now();
    while !matches!(p.ping(Duration::from_millis(200))?, Outcome::Answered(_)) {
        if t0.elapsed() > wait {
            return Err(CliError::failed(anyhow!("no pong answered on {key} within {wait:?}")));
        }
    }
    for _ in 0..warmup {
        p.ping(timeout)?;
    }
    let (mut hist, mut lost) = (crate::latency::ns_histogram(), 0u64);
    for _ in 0..count {
        match p.ping(timeout)? {
            Outcome::Answered(ns) => {
                let _ = hist.record(ns);
            }
            Outcome::Lost => lost += 1,
        }
    }
    Ok((crate::latency::us_stats(&hist), lost))
}
