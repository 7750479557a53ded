//! The links between the broker and the `mlcd host` daemons (issue 15, docs/hosts.md
//! "Liveness and link cuts"): zenoh's lease and keep-alive, set here for every session of
//! the hosts protocol, and the daemons' heartbeat by which the broker records how long each
//! host's link was silent.
//!
//! zenoh closes a link when nothing came over it for a *lease*; its peers then see the
//! other side's liveliness tokens go, which the broker takes as a lost host. Both sides send
//! a keep-alive every `lease / keep_alive` when they have nothing else to send. The lease is
//! chosen so that a short cut survives: after `ip link set … down` for `c` seconds, TCP
//! retransmits the first lost segment with exponential back-off from its RTO (≥ 200 ms on
//! Linux): at `RTO·(2^k − 1)`, i.e. 0.2, 0.6, 1.4, 3.0, 6.2 s after the cut, so the link
//! speaks again at the latest at the first of those after `c`. For a 2 s cut that bounds the
//! silence by 3.0 s (4.5 s if the RTO was 300 ms under load) — below [`LEASE_MS`] = 6 s, so
//! the run stalls and resumes with nothing lost. Measured in the netns harness (a veth down
//! for 2.0 s, load 15–98): 2.13–2.14 s of silence, the link speaking again ≈ 0.1 s after it
//! came up. A cut longer than the lease is a lost host (measured: 6.0 s after the cut).

use anyhow::anyhow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// zenoh's link lease (ms): a link silent this long is closed (`transport/link/tx/lease`;
/// zenoh's default is 10 000).
pub const LEASE_MS: u64 = 6_000;
/// Keep-alives per lease (`transport/link/tx/keep_alive`): one every 1.5 s on an idle link.
pub const KEEP_ALIVES_PER_LEASE: usize = 4;
/// How long opening a link may take (`transport/unicast/open_timeout`, zenoh's default
/// 10 000 ms): also how long closing a session waits for a connect to a host whose link is
/// down.
pub const OPEN_TIMEOUT_MS: u64 = 3_000;
/// How often a daemon beats.
pub const BEAT: Duration = Duration::from_millis(100);
/// A silence longer than this between two beats of a host is a stall in `summary.json`
/// (five beats missed: more than a loaded machine's scheduling hiccup).
pub const STALL: Duration = Duration::from_millis(500);

/// Sets the lease, the keep-alive and the open timeout on a zenoh config (every session of
/// the protocol).
pub fn configure(c: &mut zenoh::Config) -> anyhow::Result<()> {
    let settings = [
        ("transport/link/tx/lease", LEASE_MS.to_string()),
        ("transport/link/tx/keep_alive", KEEP_ALIVES_PER_LEASE.to_string()),
        ("transport/unicast/open_timeout", OPEN_TIMEOUT_MS.to_string()),
    ];
    for (k, v) in settings {
        c.insert_json5(k, &v).map_err(|e| anyhow!("zenoh config {k} = {v}: {e}"))?;
    }
    if let Some(extra) = std::env::var_os(CONFIG_ENV) {
        let extra = extra.to_string_lossy();
        for (k, v) in parse_overrides(&extra)? {
            c.insert_json5(k, v).map_err(|e| anyhow!("{CONFIG_ENV}: zenoh config {k} = {v}: {e}"))?;
        }
    }
    Ok(())
}

/// The environment variable with extra zenoh settings for every session of the hosts
/// protocol, applied after mlcd's own: `KEY=JSON5` pairs separated by `;`, e.g.
/// `transport/link/tx/queue/batching/time_limit=1` (zenoh's config keys; for tuning a real
/// network and for measuring alternatives, docs/hosts-latency.md).
pub const CONFIG_ENV: &str = "MLCD_ZENOH_CONFIG";

/// `KEY=JSON5;KEY=JSON5` → the pairs (empty items skipped); a clear error naming the item
/// without `=`.
pub fn parse_overrides(s: &str) -> anyhow::Result<Vec<(&str, &str)>> {
    s.split(';')
        .map(str::trim)
        .filter(|i| !i.is_empty())
        .map(|i| {
            i.split_once('=')
                .map(|(k, v)| (k.trim(), v.trim()))
                .filter(|(k, _)| !k.is_empty())
                .ok_or_else(|| anyhow!("{CONFIG_ENV}: {i:?} is not KEY=JSON5 (e.g. transport/link/tx/threads=1)"))
        })
        .collect()
}

/// The key a daemon beats on.
pub fn beat_key(host: &str) -> String {
    format!("mlcd/host/{host}/beat")
}

/// A daemon's heartbeat: a put on [`beat_key`] every [`BEAT`] (a counter, dropped rather
/// than queued when the link is congested), from a thread of its own until dropped.
pub struct Beat {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Beat {
    /// Starts beating for host `name` on `session`.
    pub fn start(session: &zenoh::Session, name: &str) -> anyhow::Result<Self> {
        let publisher = session
            .declare_publisher(beat_key(name))
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow!("declare the heartbeat publisher: {e}"))?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("beat".into())
            .spawn(move || {
                let mut n: u64 = 0;
                while !flag.load(Ordering::SeqCst) {
                    let _ = publisher.put(n.to_le_bytes().to_vec()).wait();
                    n += 1;
                    std::thread::sleep(BEAT);
                }
            })
            .map_err(|e| anyhow!("start the heartbeat thread: {e}"))?;
        Ok(Self { stop, thread: Some(thread) })
    }
}

impl Drop for Beat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// What the broker heard of one host's beats.
#[derive(Debug, Default, Clone)]
struct Heard {
    last: Option<Instant>,
    beats: u64,
    longest: Duration,
    stalls: Vec<(Duration, Duration)>,
}

/// The broker's side: records, per host, the silences between consecutive beats.
pub struct LinkWatch {
    t0: Instant,
    heard: Arc<Mutex<Vec<Heard>>>,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl LinkWatch {
    /// Listens to the beats of `hosts` (names, in file order) on `session`.
    pub fn start(session: &zenoh::Session, hosts: &[String]) -> anyhow::Result<Self> {
        let t0 = Instant::now();
        let heard = Arc::new(Mutex::new(vec![Heard::default(); hosts.len()]));
        let mut subs = Vec::new();
        for (k, h) in hosts.iter().enumerate() {
            let heard = heard.clone();
            let sub = session
                .declare_subscriber(beat_key(h))
                .callback(move |_| {
                    let now = Instant::now();
                    let mut g = heard.lock().unwrap_or_else(|e| e.into_inner());
                    let me = &mut g[k];
                    if let Some(last) = me.last {
                        let gap = now.saturating_duration_since(last);
                        me.longest = me.longest.max(gap);
                        if gap > STALL {
                            me.stalls.push((last.saturating_duration_since(t0), gap));
                        }
                    }
                    me.last = Some(now);
                    me.beats += 1;
                })
                .wait()
                .map_err(|e| anyhow!("subscribe to host {h}'s heartbeat: {e}"))?;
            subs.push(sub);
        }
        Ok(Self { t0, heard, _subs: subs })
    }

    /// `runtime.hosts.hosts[k].link` of host `k` (file order).
    pub fn summary(&self, k: usize) -> Option<crate::output::summary::LinkSummary> {
        let g = self.heard.lock().unwrap_or_else(|e| e.into_inner());
        let h = g.get(k)?;
        // A silence still going on at the end (a lost host) counts too.
        let open = h.last.map(|l| l.elapsed()).filter(|d| *d > STALL);
        let mut stalls: Vec<crate::output::summary::LinkStall> = h
            .stalls
            .iter()
            .map(|&(at, gap)| crate::output::summary::LinkStall {
                after_s: round_ms(at),
                silent_s: round_ms(gap),
                resumed: true,
            })
            .collect();
        if let (Some(gap), Some(l)) = (open, h.last) {
            stalls.push(crate::output::summary::LinkStall {
                after_s: round_ms(l.saturating_duration_since(self.t0)),
                silent_s: round_ms(gap),
                resumed: false,
            });
        }
        Some(crate::output::summary::LinkSummary {
            beats: h.beats,
            longest_silence_s: round_ms(h.longest.max(open.unwrap_or_default())),
            stalls,
        })
    }
}

fn round_ms(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e3).round() / 1e3
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenoh_overrides_parse_and_a_malformed_item_is_named() {
        let v =
            parse_overrides(" transport/link/tx/threads=1 ; ;transport/link/tx/queue/batching/time_limit = 0").unwrap();
        assert_eq!(v, [("transport/link/tx/threads", "1"), ("transport/link/tx/queue/batching/time_limit", "0")]);
        let e = parse_overrides("transport/link/tx/threads=1;oops").unwrap_err().to_string();
        assert!(e.contains(CONFIG_ENV) && e.contains("\"oops\""), "{e}");
        assert!(parse_overrides("=1").is_err());
        // And zenoh takes a parsed pair (a real key, a real value).
        let mut c = zenoh::Config::default();
        for (k, v) in parse_overrides("transport/link/tx/queue/batching/time_limit=0").unwrap() {
            c.insert_json5(k, v).unwrap();
        }
        assert!(c.insert_json5("transport/link/tx/no_such_key", "0").is_err());
    }
}
