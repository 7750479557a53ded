//! `mlcd bench latency --hosts FILE` (issue 15): the latency of a swarm across hosts next to
//! the transport's own floors, for one run.
//!
//! 1. One realtime run (process mode, event-driven, with the in-run probe on the planner's
//!    host) on the `mlcd host` daemons of the file. Each agent's hop is its jet's publish time
//!    minus the publish time of its last input (the leader jet published last, or the plan for
//!    a primary leader); the run splits the hops by whether that input was published on
//!    another host (`cross_host_hop`) or on the follower's own (`local_hop`). Both times are
//!    `CLOCK_MONOTONIC` stamps taken on different hosts: one-way latencies only when the hosts
//!    share one monotonic clock (namespaces of one machine, as in the tests) — on separate
//!    machines the difference also holds the offset between their clocks (README "Across
//!    hosts").
//! 2. Right after it, over the same links, the raw zenoh round trip from the broker to every
//!    host: `mlcd bench zenoh`'s ping against the pong each daemon always serves
//!    ([`super::bench_zenoh::host_key`]); its one-way hop is the round trip / 2 (one clock).
//!
//! 3. *While* the run goes on, over the same daemon sessions, the same ping to every host
//!    in turn ([`DuringRun`]), of two kinds sent by one thread (one ping in flight):
//!    - **burst-timed** (issue 15, session 9): back to back for the first [`BURST_SPAN`] of
//!      every tick, from the moment the tick's plan is due. The tick's due time is
//!      predicted from the last plan the broker drained ([`saw_plan`]: its tick and
//!      `origin_ns`; tick k + n is due `n` periods after tick k's publish), so these pings
//!      cross the links in the same burst as the tick's jets, on a machine as busy as
//!      the crossing finds it;
//!    - **evenly spread**: one every [`DURING_EVERY`] outside the bursts' spans, as session
//!      8 measured (at 20 Hz most fall between ticks, when the swarm is quiet).
//!
//!    Only the pings of the clock's period (after start-up, before shutdown) are kept.
//!
//! Prints a table and writes `bench-latency-hosts.json` (`mlcd schema bench-latency-hosts`).
//! The target: the cross-host hop p50 within 3× the raw zenoh one-way p50 of the same run,
//! against the **burst-timed** pings (`ratio_uses` in the JSON); the evenly spread pings
//! and the quiet floor (2.) are reported next to it.

use crate::cli::BenchLatencyArgs;
use crate::error::{CliError, CmdResult};
use crate::hosts::file::HostsFile;
use crate::launch::nodes::Mode;
use crate::output::bench::{BenchLatencyHostsReport, RatioUses, ZenohLink};
use crate::output::summary::LatencyUs;
use anyhow::anyhow;
use mlcd_agents::Clock;
use std::path::Path;
use std::time::Duration;
use zenoh::Wait;

/// What the one-way numbers mean.
const CLOCK_NOTE: &str = "one-way hops are differences of CLOCK_MONOTONIC stamps taken on two hosts: \
exact when the hosts share one machine's clock (network namespaces of one machine); across real \
machines they also hold the offset between the two monotonic clocks";

/// Runs `mlcd bench latency --hosts FILE`.
pub fn run(a: &BenchLatencyArgs, hosts: &Path) -> CmdResult {
    super::set_rt_priority(a.rt.rt_priority)?;
    let (mut sc, _) = super::load_scenario(&a.scenario, Some(a.duration))?;
    if !a.rate.is_finite() || a.rate <= 0.0 {
        return Err(CliError::bad(anyhow!("--rate must be a positive number of Hz, got {}", a.rate)));
    }
    if a.samples == 0 || a.samples > u64::from(u32::MAX) {
        return Err(CliError::bad(anyhow!("--samples must be 1 … {}, got {}", u32::MAX, a.samples)));
    }
    sc.planner.rate_hz = a.rate;
    if sc.vehicle.step * a.rate > 1.0 {
        sc.vehicle.step = 1.0 / a.rate;
    }
    sc.validate()?;
    let f = mlcd_common::formation::Formation::new(&sc)?;
    // The file is read (and refused) before anything runs; the run reads it again.
    let file = HostsFile::read(hosts)?;
    super::create_out_dir(&a.out)?;
    eprintln!(
        "mlcd bench: swarm across the hosts of {}, realtime at {} Hz for {} s",
        hosts.display(),
        a.rate,
        a.duration
    );
    let opts = super::run::RunOptions {
        mode: Mode::Process,
        clock: Clock::Realtime,
        poll: false,
        out: a.out.join("hosts-run"),
        log_hz: sc.runtime.log_hz,
        progress: false,
        recording: crate::recording::RecordingOptions::off(),
        replay: None,
        hosts: Some(hosts.to_path_buf()),
        faults: Default::default(),
        probe: true,
        rt: a.rt.sched(),
    };
    let during = DuringRun::start(&file, Duration::from_secs_f64(1.0 / a.rate))?;
    let o = super::run::run_swarm(&sc, &f, &opts);
    let during = during.finish();
    let o = o?;
    let (raw_during, raw_burst) = during?;
    let (Some(swarm), Some(rt)) = (o.summary.swarm.as_ref(), o.summary.runtime.as_ref().and_then(|r| r.swarm())) else {
        return Err(CliError::failed(anyhow!("the run across hosts wrote no latency")));
    };
    let lat = &swarm.latency_us;
    let (Some(cross), Some(local)) = (lat.cross_host_hop, lat.local_hop) else {
        return Err(CliError::failed(anyhow!("the run across hosts split no hop by host")));
    };
    let summary_hosts = rt.hosts.as_ref();
    eprintln!("mlcd bench: raw zenoh round trips to every host ({} pings each)", a.samples);
    let raw = raw_zenoh(&file, a.samples as u32)?;
    // The links the crossing edges use end at the followers' hosts.
    let receiving: std::collections::BTreeSet<String> = summary_hosts
        .map(|h| {
            let followers: std::collections::BTreeSet<String> =
                h.hosts.iter().flat_map(|x| x.edges_out.iter().map(|e| format!("agent-{}", e[1]))).collect();
            h.hosts.iter().filter(|x| x.nodes.iter().any(|n| followers.contains(n))).map(|x| x.name.clone()).collect()
        })
        .unwrap_or_default();
    let clock = (rt.startup_s, rt.startup_s + o.summary.wall_s);
    let links_of = |pings: Pings| -> Vec<ZenohLink> {
        file.hosts.iter().zip(pings).map(|(h, pings)| in_clock(h, &pings, clock)).collect()
    };
    let raw_during = links_of(raw_during);
    let raw_burst = links_of(raw_burst);
    let one_way_of = |links: &[ZenohLink]| {
        links
            .iter()
            .filter(|l| receiving.contains(&l.host))
            .filter_map(|l| l.round_trip_us.p50)
            .map(|p| p / 2.0)
            .min_by(f64::total_cmp)
    };
    let one_way = one_way_of(&raw);
    let one_way_during = one_way_of(&raw_during);
    let one_way_burst = one_way_of(&raw_burst);
    let over = |z: Option<f64>| match (cross.p50, z) {
        (Some(c), Some(z)) if z > 0.0 => Some(c / z),
        _ => None,
    };
    let ratio = over(one_way);
    let ratio_during = over(one_way_during);
    let ratio_burst = over(one_way_burst);
    let report = BenchLatencyHostsReport {
        scenario: sc.scenario.name.clone(),
        agents: f.len(),
        rate_hz: a.rate,
        duration_s: a.duration,
        hosts_file: hosts.display().to_string(),
        placement: summary_hosts.map(|h| h.placement.clone()).unwrap_or_default(),
        crossing_edges: summary_hosts.map_or(0, |h| h.crossing_edges),
        crossing_cost_p50_us: cross.p50.zip(local.p50).map(|(c, l)| c - l),
        cross_host_hop: cross,
        local_hop: local,
        end_to_end: lat.end_to_end,
        raw_iceoryx2_hop: lat.raw_hop,
        raw_zenoh: raw,
        raw_zenoh_one_way_p50_us: one_way,
        cross_p50_over_raw_zenoh_one_way_p50: ratio,
        raw_zenoh_during_run: raw_during,
        raw_zenoh_during_run_one_way_p50_us: one_way_during,
        cross_p50_over_raw_zenoh_during_run_one_way_p50: ratio_during,
        raw_zenoh_burst: raw_burst,
        raw_zenoh_burst_one_way_p50_us: one_way_burst,
        cross_p50_over_raw_zenoh_burst_one_way_p50: ratio_burst,
        burst_span_us: BURST_SPAN.as_secs_f64() * 1e6,
        ratio_uses: RatioUses::Burst,
        stale_inputs: rt.stale_inputs,
        ticks: o.ticks,
        clock: CLOCK_NOTE.into(),
        cpus: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
    };
    crate::output::write_json(&a.out, "bench-latency-hosts.json", &report)
        .map_err(|e| CliError::failed(anyhow!("write bench-latency-hosts.json: {e}")))?;
    print_table(&report);
    Ok(crate::exit_codes::SUCCESS)
}

/// Pings every host's daemon pong from one session connected to every endpoint of the file.
fn raw_zenoh(file: &HostsFile, count: u32) -> Result<Vec<ZenohLink>, CliError> {
    let endpoints: Vec<String> = file.hosts.iter().map(|h| h.endpoint.clone()).collect();
    let cfg = crate::hosts::protocol::config(&[], &endpoints).map_err(CliError::failed)?;
    let session = zenoh::open(cfg).wait().map_err(|e| CliError::failed(anyhow!("zenoh: open a session: {e}")))?;
    let mut links = Vec::new();
    for h in &file.hosts {
        let key = super::bench_zenoh::host_key(&h.name);
        let (rtt, lost) =
            super::bench_zenoh::round_trips(&session, &key, count, 20, Duration::from_secs(1), Duration::from_secs(10))
                .map_err(|e| {
                    CliError::failed(anyhow!("raw zenoh round trip to host {} ({}): {}", h.name, h.endpoint, e))
                })?;
        links.push(ZenohLink { host: h.name.clone(), endpoint: h.endpoint.clone(), round_trip_us: rtt, lost });
    }
    let _ = session.close().wait();
    Ok(links)
}

fn print_table(r: &BenchLatencyHostsReport) {
    let g = |x: Option<f64>| x.map_or_else(|| "-".into(), |x| format!("{x:.0}"));
    let row = |name: &str, l: &LatencyUs| {
        println!("  {name:<34} {:>9} {:>9} {:>9} {:>8}", g(l.p50), g(l.p99), g(l.max), l.count);
    };
    println!(
        "latency across hosts at {} Hz, {} agents, placement {} ({} crossing edges), {} ticks, {} stale inputs",
        r.rate_hz, r.agents, r.placement, r.crossing_edges, r.ticks, r.stale_inputs
    );
    println!("  {:<34} {:>9} {:>9} {:>9} {:>8}", "(µs)", "p50", "p99", "max", "count");
    row("cross-host hop (one way)", &r.cross_host_hop);
    row("local hop (one way)", &r.local_hop);
    if let Some(p) = &r.raw_iceoryx2_hop {
        row("raw iceoryx2 hop (probe, one way)", p);
    }
    for l in &r.raw_zenoh_burst {
        row(&format!("raw zenoh round trip → {} (burst)", l.host), &l.round_trip_us);
    }
    for l in &r.raw_zenoh_during_run {
        row(&format!("raw zenoh round trip → {} (spread)", l.host), &l.round_trip_us);
    }
    for l in &r.raw_zenoh {
        row(&format!("raw zenoh round trip → {} (after)", l.host), &l.round_trip_us);
    }
    row("end to end", &r.end_to_end);
    let x = |v: Option<f64>| v.map_or_else(|| "-".into(), |x| format!("{x:.2}"));
    println!(
        "  cross-host hop p50 / raw zenoh one-way p50 in the ticks' bursts ({} µs) = {} (target ≤ 3)",
        g(r.raw_zenoh_burst_one_way_p50_us),
        x(r.cross_p50_over_raw_zenoh_burst_one_way_p50),
    );
    println!(
        "  … evenly spread in the run ({} µs) = {}; after the run ({} µs) = {}",
        g(r.raw_zenoh_during_run_one_way_p50_us),
        x(r.cross_p50_over_raw_zenoh_during_run_one_way_p50),
        g(r.raw_zenoh_one_way_p50_us),
        x(r.cross_p50_over_raw_zenoh_one_way_p50),
    );
    println!("  crossing a host costs {} µs at p50 (cross-host hop p50 − local hop p50)", g(r.crossing_cost_p50_us));
    println!("  ({CLOCK_NOTE})");
}

/// How often the evenly spread pings go (one host per ping, round robin), outside the bursts.
const DURING_EVERY: Duration = Duration::from_millis(5);

/// How long after a tick's plan is due the burst-timed pings go back to back (one host per
/// ping, round robin): the first milliseconds of the tick, while its jets cross.
pub const BURST_SPAN: Duration = Duration::from_millis(3);

/// The last plan the broker drained, `(tick, origin_ns)`, for the burst-timed pings
/// ([`saw_plan`]). `None` until the first plan.
static LAST_PLAN: std::sync::Mutex<Option<(u64, u64)>> = std::sync::Mutex::new(None);

/// The broker drained the plan of `tick`, published at `origin_ns` (`CLOCK_MONOTONIC`): the
/// phase of the planner's clock that the burst-timed pings follow (module doc, 3.). Cheap
/// (one uncontended lock), called for every plan of every run.
pub fn saw_plan(tick: u64, origin_ns: u64) {
    if let Ok(mut last) = LAST_PLAN.lock() {
        if last.is_none_or(|(t, _)| tick >= t) {
            *last = Some((tick, origin_ns));
        }
    }
}

/// Where `now_ns` is in the planner's ticks, from the last plan `(tick, origin_ns)` and the
/// period: `Ok(burst_end)` inside the first `span` of a tick (tick k + n is due at
/// `origin_k + n · period`), else `Err(next_due)`.
fn burst_phase(last: (u64, u64), period_ns: u64, span_ns: u64, now_ns: u64) -> Result<u64, u64> {
    let (_, origin) = last;
    if now_ns < origin {
        return Err(origin);
    }
    let due = origin + (now_ns - origin) / period_ns * period_ns;
    if now_ns - due < span_ns {
        Ok(due + span_ns)
    } else {
        Err(due + period_ns)
    }
}

/// The pings of one host that fell inside the clock's period, as a link's statistics.
fn in_clock(h: &crate::hosts::file::HostEntry, pings: &[(f64, Option<u64>)], clock: (f64, f64)) -> ZenohLink {
    let mut hist = crate::latency::ns_histogram();
    let mut lost = 0;
    for &(at, ns) in pings {
        if at < clock.0 || at > clock.1 {
            continue;
        }
        match ns {
            Some(ns) => {
                let _ = hist.record(ns);
            }
            None => lost += 1,
        }
    }
    ZenohLink {
        host: h.name.clone(),
        endpoint: h.endpoint.clone(),
        round_trip_us: crate::latency::us_stats(&hist),
        lost,
    }
}

/// Per host, in file order: each ping's send time (s since [`DuringRun::start`]) and its
/// round trip (ns; `None`: lost).
type Pings = Vec<Vec<(f64, Option<u64>)>>;

/// The raw zenoh pings sent while the swarm runs (module doc, 3.): a thread of its own with a
/// session connected to every host of the file, pinging each daemon's pong in turn, burst-timed
/// at the start of every tick and evenly spread outside.
struct DuringRun {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<Result<(Pings, Pings), CliError>>,
}

impl DuringRun {
    /// Starts pinging (returns once every host answered once). `period` is the planner's.
    fn start(file: &HostsFile, period: Duration) -> Result<Self, CliError> {
        use std::sync::atomic::{AtomicBool, Ordering};
        let endpoints: Vec<String> = file.hosts.iter().map(|h| h.endpoint.clone()).collect();
        let keys: Vec<(String, String)> =
            file.hosts.iter().map(|h| (h.name.clone(), super::bench_zenoh::host_key(&h.name))).collect();
        let cfg = crate::hosts::protocol::config(&[], &endpoints).map_err(CliError::bad)?;
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let t0 = std::time::Instant::now();
        // A run before this one (same process) left its last plan: not this run's clock.
        if let Ok(mut last) = LAST_PLAN.lock() {
            *last = None;
        }
        let period_ns = u64::try_from(period.as_nanos()).unwrap_or(u64::MAX).max(1);
        let span_ns = u64::try_from(BURST_SPAN.as_nanos()).unwrap_or(0).min(period_ns / 2);
        let thread = std::thread::Builder::new()
            .name("raw-zenoh".into())
            .spawn(move || -> Result<(Pings, Pings), CliError> {
                let fail = |e: String| CliError::failed(anyhow!(e));
                let session = match zenoh::open(cfg).wait() {
                    Ok(s) => s,
                    Err(e) => {
                        let e = format!("zenoh: open a session: {e}");
                        let _ = ready_tx.send(Err(e.clone()));
                        return Err(fail(e));
                    }
                };
                let mut pingers = Vec::new();
                for (name, key) in &keys {
                    match super::bench_zenoh::HostPinger::new(&session, key, Duration::from_secs(10)) {
                        Ok(p) => pingers.push(p),
                        Err(e) => {
                            let e = format!("raw zenoh round trip to host {name}: {e}");
                            let _ = ready_tx.send(Err(e.clone()));
                            return Err(fail(e));
                        }
                    }
                }
                let _ = ready_tx.send(Ok(()));
                let n = pingers.len();
                let (mut spread, mut burst): (Pings, Pings) = (vec![Vec::new(); n], vec![Vec::new(); n]);
                let (mut next_spread, mut k_spread, mut k_burst) = (std::time::Instant::now(), 0usize, 0usize);
                let timeout = Duration::from_secs(1);
                while !flag.load(Ordering::SeqCst) {
                    let now_ns = mlcd_common::wire::monotonic_ns();
                    let last = LAST_PLAN.lock().ok().and_then(|l| *l);
                    let phase = last.map(|l| burst_phase(l, period_ns, span_ns, now_ns));
                    if let Some(Ok(_)) = phase {
                        let at = t0.elapsed().as_secs_f64();
                        let k = k_burst % n;
                        k_burst += 1;
                        burst[k].push((at, pingers[k].once(timeout)?));
                        continue;
                    }
                    // Outside a burst: the next spread ping, unless the next burst starts first.
                    let now = std::time::Instant::now();
                    let to_spread = next_spread.saturating_duration_since(now);
                    let to_burst = match phase {
                        Some(Err(due)) => Duration::from_nanos(due.saturating_sub(now_ns)),
                        _ => Duration::MAX,
                    };
                    // Wake at least every 20 ms to see the stop flag and the first plan.
                    let nap = to_spread.min(to_burst).min(Duration::from_millis(20));
                    std::thread::sleep(nap);
                    if nap == to_spread {
                        next_spread += DURING_EVERY;
                        let at = t0.elapsed().as_secs_f64();
                        let k = k_spread % n;
                        k_spread += 1;
                        spread[k].push((at, pingers[k].once(timeout)?));
                    }
                }
                drop(pingers);
                let _ = session.close().wait();
                Ok((spread, burst))
            })
            .map_err(|e| CliError::failed(anyhow!("start the raw zenoh pinger: {e}")))?;
        match ready_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(Ok(())) => Ok(Self { stop, thread }),
            Ok(Err(e)) => Err(CliError::failed(anyhow!(e))),
            Err(_) => Err(CliError::failed(anyhow!("the raw zenoh pinger did not start within 30 s"))),
        }
    }

    /// Stops pinging; every ping sent: `(evenly spread, burst-timed)`.
    fn finish(self) -> Result<(Pings, Pings), CliError> {
        self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
        self.thread.join().unwrap_or_else(|_| Err(CliError::failed(anyhow!("the raw zenoh pinger panicked"))))
    }
}

#[cfg(test)]
mod tests {
    use super::burst_phase;

    #[test]
    fn a_tick_s_burst_follows_the_last_plan_by_whole_periods() {
        let (period, span) = (50_000_000, 3_000_000);
        let last = (7, 1_000_000_000);
        // Right at the plan, inside its span, just past it, and three ticks later.
        assert_eq!(burst_phase(last, period, span, 1_000_000_000), Ok(1_003_000_000));
        assert_eq!(burst_phase(last, period, span, 1_002_999_999), Ok(1_003_000_000));
        assert_eq!(burst_phase(last, period, span, 1_003_000_000), Err(1_050_000_000));
        assert_eq!(burst_phase(last, period, span, 1_151_000_000), Ok(1_153_000_000));
        // Before the plan (a clock read older than the plan's stamp): wait for it.
        assert_eq!(burst_phase(last, period, span, 999_000_000), Err(1_000_000_000));
    }
}
