//! `mlcd run`: the distributed swarm.
//!
//! 1. clean what crashed runs left (iceoryx2 dead-node cleanup, live runs untouched);
//! 2. create the run's namespace (per-run root path + prefix), its config and every service,
//!    sized from the scenario;
//! 3. start planner, physics and one node per agent (process mode: N + 2 OS processes);
//! 4. wait until every node has opened every port, record the service graph, start the clock;
//! 5. record every tick from what arrives over iceoryx2 (the planner's α/s and the physics
//!    telemetry) through the same recorder as `mlcd sim`, acknowledging each tick in lockstep;
//! 6. stop every node, write the run directory, remove the namespace.
//!
//! Ctrl-C (SIGINT/SIGTERM) stops every node, writes what was gathered and exits 1.

use crate::cli::{ClockArg, ModeArg, RunCmdArgs};
use crate::error::{CliError, CmdResult};
use crate::launch::namespace::{self, Namespace};
use crate::launch::nodes::{self, Fleet, Mode};
use crate::launch::sentinel::{OutLock, PidReporter, Sentinel};
use crate::launch::services::{self, Services};
use crate::launch::supervise::{self, Supervisor};
use crate::output::summary::{
    LatencyUs, NodePid, NodeProfile, RtSummary, RunLatency, ServicesFile, Summary, SwarmFacts, SwarmRuntime,
};
use crate::record::{RunFacts, RunRecorder};
use anyhow::anyhow;
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use mlcd_agents::ipc::{self, LocalSvc, Profile, Svc, Transport, Woke};
use mlcd_agents::{Clock, RunSpec, StopFlag, Topology};
use mlcd_common::faults::{FaultPolicy, Kill, KillSpec, StopSpec};
use mlcd_common::formation::Formation;
use mlcd_common::naming::node_names;
use mlcd_common::planner::PlanTick;
use mlcd_common::scenario::Scenario;
use mlcd_common::telemetry::{TickRecord, VehicleSample};
use mlcd_common::wire::{control, monotonic_ns, AckMsg, ControlMsg, PlanMsg};
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Lockstep: ticks the planner may run ahead of the last recorded tick. Two keeps the
/// planner, the agents and physics busy in parallel on two cores; the subscriber buffers are
/// sized to hold it (`runtime.subscriber_buffer` is raised to `window + 1` if smaller).
pub const LOCKSTEP_WINDOW: u64 = 2;

/// Lockstep across hosts with scripted faults (issue 15): a tick's round trip crosses zenoh
/// several times (leader → follower, physics → broker → planner), so the planner may run
/// further ahead and the sites keep working while samples travel. Without scripted faults
/// runs across hosts batch as on one host ([`LOCKSTEP_BATCH_WINDOW`], [`LOCKSTEP_BATCH`];
/// issue 15 session 8: the 2-host paper run 14.3 s → 9.3 s). The outputs do not depend on
/// the window.
pub const HOSTS_LOCKSTEP_WINDOW: u64 = 8;

/// Lockstep without scripted faults (issue 13, tick cost): the planner may run this far ahead.
/// A node that finds several ticks ready when it is scheduled composes and publishes them all
/// in one wake-up and rings each wakee once for them, so at 1 000 processes on two cores the
/// wake-ups (context switches, the dominant cost) per agent tick fall from ≈ 1.13 to ≈ 0.73
/// and the CPU per agent tick by about a third (docs/scale.md, "Lockstep and realtime tick cost").
/// The data flow is the same, so the bytes are: lockstep stays equal to `mlcd sim`.
pub const LOCKSTEP_BATCH_WINDOW: u64 = 16;

/// Lockstep without scripted faults (issue 13, tick cost): the planner's batch, half of
/// [`LOCKSTEP_BATCH_WINDOW`]. Once the window is full the planner waits until the broker has
/// recorded this many more ticks (the low-water mark), then publishes them all and rings each
/// primary leader once; every layer then finds the whole batch ready in one wake-up, so an
/// agent wakes about once per batch rather than once per tick, whatever the scheduler does
/// (`agent.rs` rings each wakee once per wake-up, the barrier counts the batch's ticks). Two
/// batches are in flight, so the upper layers work on one while physics and the broker
/// finish the other. The same ticks with the same contents go, so the bytes are the same.
pub const LOCKSTEP_BATCH: u64 = 8;

/// The planner's batch of a run of window `window`: [`LOCKSTEP_BATCH`] with
/// [`LOCKSTEP_BATCH_WINDOW`] (lockstep, no scripted fault, not a replay; on one host or
/// across hosts), else 1 (every tick as soon as it may go: the exact fault harness and the
/// hosts' fault window as before).
pub fn lockstep_batch(opts: &RunOptions, window: u64) -> u64 {
    let plain = opts.replay.is_none() && opts.clock == Clock::Lockstep;
    if plain && window == LOCKSTEP_BATCH_WINDOW {
        LOCKSTEP_BATCH
    } else {
        1
    }
}

/// The lockstep window of a run: [`LOCKSTEP_BATCH_WINDOW`] without scripted faults (on one
/// host or across hosts, not a replay); across hosts with scripted faults
/// [`HOSTS_LOCKSTEP_WINDOW`] (a kill at tick k ≥ the window is still exact); on one host with
/// scripted faults (`--kill`, `--stop`, `--chaos`: the exact fault harness holds the planner's
/// acks to put a kill at its tick, and kills before `window / rate` cannot be held)
/// [`LOCKSTEP_WINDOW`]. Realtime runs on one host keep [`LOCKSTEP_WINDOW`] (it only sizes
/// their buffers).
pub fn lockstep_window(opts: &RunOptions) -> u64 {
    let faults = !opts.faults.kills.is_empty() || !opts.faults.stops.is_empty();
    if opts.clock == Clock::Lockstep && !faults && opts.replay.is_none() {
        LOCKSTEP_BATCH_WINDOW
    } else if opts.hosts.is_some() {
        HOSTS_LOCKSTEP_WINDOW
    } else if opts.clock == Clock::Lockstep && !faults {
        LOCKSTEP_BATCH_WINDOW
    } else {
        LOCKSTEP_WINDOW
    }
}

/// Everything `run` needs, independent of clap (bench uses it too).
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// processes or threads.
    pub mode: Mode,
    /// lockstep or realtime.
    pub clock: Clock,
    /// Busy-poll.
    pub poll: bool,
    /// Output directory.
    pub out: PathBuf,
    /// agents.csv rate.
    pub log_hz: f64,
    /// Show a progress bar.
    pub progress: bool,
    /// Run the in-run transport probe.
    pub probe: bool,
    /// `--rt-priority BASE --rt-order …`: SCHED_FIFO for the nodes ([`mlcd_agents::sched`]).
    pub rt: Option<mlcd_agents::sched::RtSched>,
    /// The fault plan (issue 5).
    pub faults: FaultPlan,
    /// run.mcap and the live view (issue 14).
    pub recording: crate::recording::RecordingOptions,
    /// `mlcd replay` (issue 14.4): the realtime run whose recorded choices the nodes make.
    pub replay: Option<super::replay::ReplayPlan>,
    /// `--hosts FILE` (issue 15): the nodes run on these hosts ([`crate::hosts`]).
    pub hosts: Option<PathBuf>,
}

/// What faults a run injects and how its followers answer them.
#[derive(Debug, Clone, Default)]
pub struct FaultPlan {
    /// What followers do when a leader dies.
    pub policy: FaultPolicy,
    /// The resolved kill schedule, in time order.
    pub kills: Vec<Kill>,
    /// The hangs (`--stop`, `faults.stop`), in time order.
    pub stops: Vec<StopSpec>,
}

/// The fault flags of the command line (`--kill`, `--stop`, `--policy`, `--chaos`, `--seed`).
#[derive(Debug, Clone, Copy, Default)]
pub struct FaultFlags<'a> {
    /// `--kill` specs.
    pub kill: &'a [String],
    /// `--stop` specs.
    pub stop: &'a [String],
    /// `--policy`.
    pub policy: Option<&'a str>,
    /// `--chaos` (kills per second).
    pub chaos: Option<f64>,
    /// `--seed`.
    pub seed: Option<u64>,
}

impl FaultPlan {
    /// The scenario's `[faults]` merged with the command line (command line wins; kills and
    /// stops add up), resolved with the seed. Faults that cannot happen (after the run's last
    /// tick, twice the same target at the same tick, overlapping stops) are refused. Errors
    /// name the field or flag and the spec.
    pub fn resolve(sc: &Scenario, f: &Formation, asked: &FaultFlags) -> Result<Self, CliError> {
        let FaultFlags { kill, stop, policy, chaos, seed } = *asked;
        let fc = &sc.faults;
        let policy = match policy.or(fc.policy.as_deref()) {
            Some(p) => FaultPolicy::parse(p).map_err(|e| CliError::bad(anyhow!("--policy: {e}")))?,
            None => FaultPolicy::default(),
        };
        let mut specs = Vec::new();
        let mut written = Vec::new();
        for k in fc.kill.iter() {
            let s = KillSpec::parse(k).map_err(|e| CliError::bad(anyhow!("{}: faults.kill: {e}", sc.origin)))?;
            specs.push(s);
            written.push((format!("{}: faults.kill `{k}`", sc.origin), s));
        }
        for k in kill {
            let s = KillSpec::parse(k).map_err(|e| CliError::bad(anyhow!("--kill: {e}")))?;
            specs.push(s);
            written.push((format!("--kill {k}"), s));
        }
        let (ticks, rate_hz) = (sc.ticks(), sc.planner.rate_hz);
        let mut stop_specs = Vec::new();
        for k in fc.stop.iter() {
            let s = StopSpec::parse(k).map_err(|e| CliError::bad(anyhow!("{}: faults.stop: {e}", sc.origin)))?;
            stop_specs.push((format!("{}: faults.stop `{k}`", sc.origin), s));
        }
        for k in stop {
            let s = StopSpec::parse(k).map_err(|e| CliError::bad(anyhow!("--stop: {e}")))?;
            stop_specs.push((format!("--stop {k}"), s));
        }
        let stops = mlcd_common::faults::check_stops(&stop_specs, ticks, rate_hz, &f.ids)
            .map_err(|e| CliError::bad(anyhow!("{e}")))?;
        let rate = chaos.or(fc.chaos_rate);
        if let Some(r) = chaos {
            if !(r.is_finite() && r > 0.0) {
                return Err(CliError::bad(anyhow!("--chaos must be a positive number of kills per second, got {r}")));
            }
        }
        let seed = seed.or(fc.seed).unwrap_or(0);
        let mut kills = mlcd_common::faults::schedule(&specs, rate, seed, sc.scenario.duration, &f.ids)
            .map_err(|e| CliError::bad(anyhow!("faults: {e}")))?;
        // After the targets are known to exist: each kill must name a tick of the run.
        mlcd_common::faults::check_in_run(&written, ticks, rate_hz).map_err(|e| CliError::bad(anyhow!("{e}")))?;
        // Chaos draws over (0, duration); one after the last tick names no tick of the run:
        // not part of the schedule (the user's own specs were checked above).
        kills.retain(|k| mlcd_common::faults::tick_of(k.at, rate_hz) < ticks);
        Ok(Self { policy, kills, stops })
    }
}

/// Runs `mlcd run`.
pub fn run(args: &RunCmdArgs) -> CmdResult {
    super::set_rt_priority(args.rt.rt_priority)?;
    let (mut sc, f) = super::load_run(&args.run)?;
    if let Some(r) = args.rate {
        if !r.is_finite() || r <= 0.0 {
            return Err(CliError::bad(anyhow!("--rate must be a positive number of Hz, got {r}")));
        }
        sc.planner.rate_hz = r;
        sc.validate()?;
    }
    if let Some(fs) = &args.failsafe {
        mlcd_common::faults::FailsafeMode::parse(fs).map_err(|e| CliError::bad(anyhow!("--failsafe: {e}")))?;
        sc.faults.failsafe = Some(fs.clone());
    }
    let log_hz = args.record.log_hz(sc.runtime.log_hz)?;
    let opts = RunOptions {
        mode: match args.mode {
            ModeArg::Process => Mode::Process,
            ModeArg::Thread => Mode::Thread,
        },
        clock: match args.clock {
            ClockArg::Lockstep => Clock::Lockstep,
            ClockArg::Realtime => Clock::Realtime,
        },
        poll: args.poll,
        out: args.run.out.clone(),
        log_hz,
        progress: true,
        probe: args.probe,
        rt: args.rt.sched(),
        faults: FaultPlan::resolve(
            &sc,
            &f,
            &FaultFlags {
                kill: &args.kill,
                stop: &args.stop,
                policy: args.policy.as_deref(),
                chaos: args.chaos,
                seed: args.seed,
            },
        )?,
        recording: args.record.recording(args.clock == ClockArg::Lockstep, log_hz)?, // issue 14
        replay: None,
        hosts: args.hosts.clone(),
    };
    if args.hosts.is_some() && args.mode == ModeArg::Thread {
        return Err(CliError::bad(anyhow!("--hosts runs process-mode nodes: drop --mode thread")));
    }
    let agent = super::figure_agent(args.record.agent, &f, &sc)?;
    let outcome = run_swarm(&sc, &f, &opts)?;
    if !args.record.no_figures {
        let r = crate::figures::render_dir(&opts.out, agent).map_err(CliError::failed)?;
        for s in &r.skipped {
            eprintln!("mlcd: note: figure `{}` skipped: {}", s.figure, s.reason);
        }
    }
    if outcome.interrupted {
        eprintln!(
            "mlcd: run interrupted after {} of {} ticks; what was gathered is in {}",
            outcome.ticks,
            outcome.planned,
            opts.out.display()
        );
        return Ok(crate::exit_codes::RUN_FAILED);
    }
    super::sim::print_summary(&outcome.summary, &opts.out);
    for w in outcome.summary.runtime.as_ref().and_then(|r| r.swarm()).into_iter().flat_map(|r| &r.warnings) {
        eprintln!("mlcd: warning: {w}");
    }
    let e2e = outcome.summary.swarm.as_ref().map(|s| s.latency_us.end_to_end).unwrap_or_default();
    println!(
        "  swarm: {} clock, {} node processes; end-to-end latency p50 {:.0} µs, p99 {:.0} µs",
        opts.clock.name(),
        outcome.processes,
        e2e.p50.unwrap_or(f64::NAN),
        e2e.p99.unwrap_or(f64::NAN)
    );
    Ok(super::sim::verdict(&outcome.summary))
}

/// What a swarm run did.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Ticks recorded.
    pub ticks: u64,
    /// Ticks planned.
    pub planned: u64,
    /// Ctrl-C / SIGTERM.
    pub interrupted: bool,
    /// Wall time of the clock (start → last tick recorded), s.
    pub wall_s: f64,
    /// OS processes of the run (broker included).
    pub processes: usize,
    /// The summary written.
    pub summary: Summary,
}

/// Per-tick latency statistics (ns histograms, reported in µs).
struct Latency {
    layers: Vec<Histogram<u64>>,
    hops: Vec<Histogram<u64>>,
    e2e: Histogram<u64>,
    wakeups: Histogram<u64>,
    /// issue 15, across hosts: where each agent and the planner run, and the hops split by
    /// whether the input (the last leader jet, or the plan of a primary leader) crossed hosts.
    placed: Option<HopSites>,
}

/// issue 15: the hops of a run across hosts, split by where the hop's input was published.
struct HopSites {
    /// Dense agent → its site; the planner's site.
    agent: Vec<usize>,
    planner: usize,
    /// Input published on another host (`latency_us.cross_host_hop`).
    cross: Histogram<u64>,
    /// Input published on the follower's own host (`latency_us.local_hop`).
    local: Histogram<u64>,
}

impl Latency {
    fn new(n_layers: u32) -> Self {
        Self {
            layers: (0..n_layers).map(|_| crate::latency::ns_histogram()).collect(),
            hops: (0..n_layers).map(|_| crate::latency::ns_histogram()).collect(),
            e2e: crate::latency::ns_histogram(),
            wakeups: crate::latency::ns_histogram(),
            placed: None,
        }
    }

    /// issue 15: split the hops by host from now on (`sites`: dense agent → site, planner's site).
    fn place(&mut self, sites: Option<(Vec<usize>, usize)>) {
        self.placed = sites.map(|(agent, planner)| HopSites {
            agent,
            planner,
            cross: crate::latency::ns_histogram(),
            local: crate::latency::ns_histogram(),
        });
    }

    /// Planner publish → layer L's last agent published; per agent: its publish − its last
    /// input's publish (a hop); planner publish → physics had every jet.
    fn add(&mut self, f: &Formation, tick: u64, origin: u64, received: u64, pubs: &[(u64, u64)], wakeups: u32) {
        if origin == 0 {
            return;
        }
        let mut layer_max = vec![0u64; self.layers.len()];
        for i in 0..f.len() {
            let (jt, p) = pubs[i];
            if jt != tick {
                continue;
            }
            let l = (f.layer[i] - 1) as usize;
            layer_max[l] = layer_max[l].max(p.saturating_sub(origin));
            // The last input: the leader jet published last (its dense index), or the plan.
            let last = f.rows[i].leaders.iter().copied().max_by_key(|&j| pubs[j].1);
            let input = last.map_or(origin, |j| pubs[j].1);
            let hop = p.saturating_sub(input).max(1);
            let _ = self.hops[l].record(hop);
            if let Some(ps) = self.placed.as_mut() {
                let from = last.map_or(ps.planner, |j| ps.agent[j]);
                let h = if from == ps.agent[i] { &mut ps.local } else { &mut ps.cross };
                let _ = h.record(hop);
            }
        }
        for (h, v) in self.layers.iter_mut().zip(layer_max) {
            let _ = h.record(v.max(1));
        }
        let _ = self.e2e.record(received.saturating_sub(origin).max(1));
        let _ = self.wakeups.record(u64::from(wakeups).max(1));
    }

    fn summary(&self) -> RunLatency {
        let per_layer = |hs: &[Histogram<u64>]| {
            hs.iter().enumerate().map(|(l, h)| ((l + 1).to_string(), crate::latency::us_stats(h))).collect()
        };
        RunLatency {
            layers: per_layer(&self.layers),
            hop: per_layer(&self.hops),
            end_to_end: crate::latency::us_stats(&self.e2e),
            raw_hop: None,
            cross_host_hop: self.placed.as_ref().map(|p| crate::latency::us_stats(&p.cross)),
            local_hop: self.placed.as_ref().map(|p| crate::latency::us_stats(&p.local)),
        }
    }
}

/// Runs one swarm and writes its run directory. Used by `mlcd run` and `mlcd bench latency`.
pub fn run_swarm(sc: &Scenario, f: &Formation, opts: &RunOptions) -> Result<Outcome, CliError> {
    mlcd_common::load::check_bounds(sc, f)?;
    // Open files, processes, /dev/shm: refused here rather than failing half-way (issue 13).
    crate::limits::check(f.len(), opts.mode == Mode::Thread)?;
    if let Some(rt) = opts.rt {
        let top = mlcd_agents::sched::top_priority(rt, f.n_layers);
        if top > mlcd_agents::sched::MAX_PRIORITY {
            let base = rt.base;
            return Err(CliError::bad(anyhow!(
                "--rt-priority {base} --rt-order chain: physics would run at {base} + {} layers + 1 = {top}, \
                 above SCHED_FIFO's maximum {}; use at most {}",
                f.n_layers,
                mlcd_agents::sched::MAX_PRIORITY,
                mlcd_agents::sched::MAX_PRIORITY - f.n_layers - 1
            )));
        }
    }
    let out = &opts.out;
    for d in [out.clone(), out.join("logs"), out.join("profile")] {
        std::fs::create_dir_all(&d).map_err(|e| CliError::bad(anyhow!("unable to create {}: {e}", d.display())))?;
    }
    // One run per output directory: a second run into a busy --out is refused.
    let out_lock = OutLock::take(out).map_err(|e| CliError::bad(anyhow!("{e}")))?;
    super::replay::BrokerChoices::prepare(out)?; // issue 14.4
    let base = mlcd_common::naming::RunNamespace::base_dir();
    let cleaned = namespace::clean_stale(&base);
    let nsp = Namespace::create().map_err(CliError::failed)?;
    // Started before anything else of the run exists: if the broker dies from here on, the
    // sentinel removes what the run left ([`crate::launch::sentinel`]).
    let sentinel = match Sentinel::start(&nsp, &out_lock, out, opts.mode.name()) {
        Ok(s) => s,
        Err(e) => {
            let _ = nsp.remove();
            return Err(CliError::failed(anyhow!("{e}")));
        }
    };
    let topo = Topology::new(f);
    // replay (issue 14.4): a window past the realtime run's largest physics lead.
    let window = match &opts.replay {
        Some(r) => r.window,
        None => lockstep_window(opts),
    };
    let (limits, _) = configure(&nsp, sc, f, &topo, window)?;
    let spec = RunSpec {
        scenario: sc.clone(),
        namespace: nsp.ns.clone(),
        limits,
        clock: opts.clock,
        poll: opts.poll,
        ticks: sc.ticks(),
        window,
        batch: lockstep_batch(opts, window),
        out: out.clone(),
        policy: opts.faults.policy,
        probe: opts.probe,
        rt: opts.rt,
        replay: opts.replay.as_ref().map(|r| r.from.clone()),
    };
    let spec_file = RunSpec::file(&nsp.ns);
    spec.write(&spec_file).map_err(CliError::failed)?;
    // The broker is a node of the run like any other: the run's config goes global first.
    nsp.ns.install_global().map_err(CliError::failed)?;

    let reporter = sentinel.as_ref().and_then(Sentinel::reporter);
    let flight = Flight { sc, f, topo: &topo, spec: &spec, spec_file: &spec_file, opts, cleaned: &cleaned };
    let result = fly(&flight, reporter);
    if let Some(s) = &sentinel {
        s.output_written();
    }
    let alive = nsp.remove();
    if alive > 0 {
        eprintln!("mlcd: warning: {alive} iceoryx2 nodes of the run were still alive at the end; namespace kept");
    }
    if let Some(s) = sentinel {
        s.finish();
    }
    drop(out_lock);
    result
}

/// The fixed inputs of one swarm run, as [`run_swarm`] prepared them for [`fly`].
struct Flight<'a> {
    sc: &'a Scenario,
    f: &'a Formation,
    topo: &'a Topology,
    spec: &'a RunSpec,
    spec_file: &'a Path,
    opts: &'a RunOptions,
    cleaned: &'a namespace::CleanReport,
}

/// How the run is ending: interrupted (Ctrl-C / SIGTERM) and/or failed, and why.
#[derive(Debug, Default)]
struct Ending {
    interrupted: bool,
    failure: Option<String>,
}

impl Ending {
    /// Neither interrupted nor failed.
    fn going(&self) -> bool {
        self.failure.is_none() && !self.interrupted
    }
}

/// The broker's WaitSet: one wake-up at a time, the wake notification consumed.
struct Waiter<'a, S: Transport> {
    node: &'a Node<S>,
    ws: &'a WaitSet<S>,
    svc: &'a Services<S>,
    never: StopFlag,
    prof: Profile,
}

impl<S: Transport> Waiter<'_, S> {
    /// Waits for the next event; `true` when the broker was asked to terminate.
    fn wait(&mut self) -> Result<bool, CliError> {
        let woke = ipc::wait_watching(self.node, self.ws, false, None, &self.never, &mut self.prof, |_| false)
            .map_err(CliError::failed)?
            .0;
        if woke == Woke::Terminate {
            return Ok(true);
        }
        let _ = self.svc.wake.try_wait(|_| {});
        Ok(false)
    }
}

/// The run's nodes and what watches them.
struct Crew {
    fleet: Fleet,
    sup: Supervisor,
    /// `--hosts` (issue 15): the hosts that run the nodes.
    remote: Option<crate::hosts::hook::Remote>,
}

/// The plans received from the planner, matched to the telemetry of their tick; while the
/// planner is dead (realtime), the primary leaders hold α and so does the record.
struct PlanQueue {
    plans: VecDeque<PlanMsg>,
    last: Option<PlanMsg>,
    held: Option<PlanMsg>,
    hold_filter: mlcd_common::planner::Prefilter,
    /// issue 14.4, replay: the realtime run's planner restarts `(last, at)` — the record holds
    /// α from the plan of `last` over the ticks between — and those plans.
    gaps: Vec<(u64, u64)>,
    bases: Vec<PlanMsg>,
}

impl PlanQueue {
    fn new(sc: &Scenario, gaps: Vec<(u64, u64)>) -> Self {
        let hold_filter =
            mlcd_common::planner::Prefilter::new(sc.planner.smoothing_bandwidth, 1.0 / sc.planner.rate_hz);
        Self { plans: VecDeque::new(), last: None, held: None, hold_filter, gaps, bases: Vec::new() }
    }

    /// Replay: the plan the realtime record held α from at tick `k`, if `k` fell between a
    /// dead planner's last plan and its replacement's first.
    fn gap_base(&self, k: u64) -> Option<PlanMsg> {
        let &(last, _) = self.gaps.iter().find(|g| g.0 < k && k < g.1)?;
        self.bases.iter().find(|b| b.tick == last).copied()
    }

    /// Takes every plan message that arrived.
    fn drain<S: Transport>(&mut self, svc: &Services<S>) -> Result<(), CliError> {
        while let Some(p) = svc.plan_sub.receive().map_err(|e| CliError::failed(anyhow!("receive plan: {e:?}")))? {
            self.plans.push_back(*p.payload());
            self.last = Some(*p.payload());
            // issue 15 session 9: the phase `bench latency --hosts` times its burst pings to.
            #[cfg(feature = "hosts")]
            super::bench_latency_hosts::saw_plan(p.payload().tick, p.payload().origin_ns);
            if self.gaps.iter().any(|g| g.0 == p.payload().tick) {
                self.bases.push(*p.payload());
            }
        }
        Ok(())
    }

    /// The plan of tick `k` (removed from the queue with every older one), or the held plan
    /// replayed to `k` when the planner is down in realtime; `None` when there is neither.
    fn plan_for<S: Transport>(
        &mut self,
        k: u64,
        svc: &Services<S>,
        hold: Option<&Scenario>,
    ) -> Result<Option<PlanMsg>, CliError> {
        // The plan of this tick was published before its telemetry (causality), but it may
        // have arrived after the last drain: drain again before giving up.
        if !self.plans.iter().any(|p| p.tick == k) {
            self.drain(svc)?;
        }
        while self.plans.front().is_some_and(|p| p.tick < k) {
            self.plans.pop_front();
        }
        let mut plan = self.plans.front().filter(|p| p.tick == k).copied();
        if let (None, Some(sc)) = (plan, hold) {
            // The planner is dead: the primary leaders hold α; so does the record.
            let base = match self.gap_base(k) {
                Some(b) => self.held.filter(|h| h.tick >= b.tick).or(Some(b)),
                None => self.held.or(self.last),
            };
            if let Some(base) = base.filter(|p| p.tick < k) {
                let mut hp = base;
                while hp.tick < k {
                    mlcd_agents::agent::hold_plan(&mut hp, &self.hold_filter, &sc.trajectory, 1.0 / sc.planner.rate_hz);
                }
                self.held = Some(hp);
                plan = Some(hp);
            }
        } else if plan.is_some() {
            self.held = None;
        }
        if plan.is_some() && self.plans.front().is_some_and(|p| p.tick == k) {
            self.plans.pop_front();
        }
        Ok(plan)
    }
}

/// Lockstep acknowledgements: the newest recorded tick not yet acknowledged, held back while
/// a restarted node joins, a kill is due or a notice is not applied everywhere
/// ([`crate::launch::notice`]).
#[derive(Default)]
struct Acks {
    unacked: Option<u64>,
    sent: Option<u64>,
}

impl Acks {
    /// Acknowledges what may be; `Ok(Some(why))` when the notice protocol failed.
    fn send<S: Transport>(
        &mut self,
        f: &Formation,
        sup: &mut Supervisor,
        svc: &Services<S>,
        window: u64,
    ) -> Result<Option<String>, CliError> {
        let Some(k) = self.unacked.filter(|_| !sup.restarting()) else { return Ok(None) };
        let bound = match crate::launch::notice::ack_bound(f, sup, svc, window) {
            Ok(b) => b,
            Err(e) => return Ok(Some(e.to_string())),
        };
        if let Some(a) = bound.map(|b| k.min(b)).filter(|&a| self.sent.is_none_or(|s| a > s)) {
            if a == k {
                self.unacked = None;
            }
            self.sent = Some(a);
            svc.ack_pub
                .send_copy(AckMsg { tick: a, ns: monotonic_ns() })
                .map_err(|e| CliError::failed(anyhow!("send ack: {e:?}")))?;
            svc.planner_notify.notify().map_err(|e| CliError::failed(anyhow!("notify planner: {e:?}")))?;
        } else if bound.is_some_and(|b| b >= k) {
            self.unacked = None;
        }
        Ok(None)
    }
}

/// Copies a telemetry sample into the recorder's tick record and the agents' publish times;
/// `Err(why)` when its closest pair names a vehicle outside the slice.
fn copy_telemetry(
    h: &mlcd_common::wire::TelemetryHeader,
    vehicles: &[mlcd_common::wire::VehicleWire],
    rec: &mut TickRecord,
    pubs: &mut [(u64, u64)],
) -> Result<(), String> {
    let n = rec.vehicles.len().min(vehicles.len());
    if h.min_pair_a as usize >= n || h.min_pair_b as usize >= n {
        return Err(format!(
            "telemetry of tick {} names the closest pair ({}, {}) outside its {n} vehicles",
            h.tick, h.min_pair_a, h.min_pair_b
        ));
    }
    rec.k = h.tick;
    rec.t = h.t;
    rec.err_max = h.err_max;
    rec.err_mean = h.err_mean;
    rec.min_distance = h.min_distance;
    rec.min_pair = (h.min_pair_a, h.min_pair_b);
    for (i, v) in vehicles.iter().enumerate().take(rec.vehicles.len()) {
        rec.vehicles[i] = VehicleSample {
            des: v.des,
            pos: v.pos,
            err: v.err,
            rotors: v.rotors,
            thrust: v.thrust,
            faults: v.fault,
            _pad: 0,
        };
        pubs[i] = (v.jet_tick, v.published_ns);
    }
    Ok(())
}

/// Copies a plan message into the recorder's planner tick.
fn copy_plan(plan: &PlanMsg, tick: &mut PlanTick) {
    tick.k = plan.tick;
    tick.t = plan.t;
    tick.alpha_qp.copy_from_slice(plan.alpha_qp());
    tick.alpha.copy_from_slice(plan.alpha());
    tick.s = plan.s();
    tick.solve_us = plan.solve_us;
}

/// Waits until every node has opened every port (or the run is interrupted or a node died,
/// or the readiness guard passed). A node that dies before the clock started (a signal, or
/// its host lost) or a host whose part failed ends the start-up at once, named.
fn await_ready<S: Transport>(
    waiter: &mut Waiter<S>,
    fleet: &mut Fleet,
    remote: &Option<crate::hosts::hook::Remote>,
    expected: usize,
    t_launch: Instant,
) -> Result<Ending, CliError> {
    let ready_guard = Duration::from_secs_f64(60.0 + 0.5 * expected as f64);
    let mut end = Ending::default();
    while waiter.svc.ready_nodes() < expected {
        if waiter.wait()? {
            end.interrupted = true;
            break;
        }
        if let Some(why) = fleet.poll() {
            end.failure = Some(format!("while starting: {why}"));
            break;
        }
        // issue 15: a host's error or loss, or a remote node's death, reaches us as reports.
        if let Some(why) = crate::hosts::hook::failure(remote) {
            end.failure = Some(format!("while starting: {why}"));
            break;
        }
        let dead = fleet.take_deaths();
        if !dead.is_empty() {
            let names: Vec<String> = dead
                .iter()
                .map(|&(k, _)| match fleet.remote_death(k) {
                    Some(by) => format!("{} ({by})", crate::hosts::hook::where_runs(remote, k)),
                    None => k.node_name(),
                })
                .collect();
            let shown = names.iter().take(4).cloned().collect::<Vec<_>>().join(", ");
            let more = if names.len() > 4 { format!(" and {} more", names.len() - 4) } else { String::new() };
            end.failure = Some(format!("while starting: {shown}{more} died before the run's clock started"));
            break;
        }
        if t_launch.elapsed() > ready_guard {
            end.failure = Some(format!(
                "only {} of {expected} nodes opened their ports within {:.0} s",
                waiter.svc.ready_nodes(),
                ready_guard.as_secs_f64()
            ));
            break;
        }
    }
    Ok(end)
}

/// Writes `services.json`: the run's pids and service graph (a warning if it cannot).
fn write_services<S: Transport>(
    run: &Flight,
    svc: &Services<S>,
    kinds: &[mlcd_agents::NodeKind],
    pids: &[u32],
    launcher_pid: Option<u32>,
) {
    let services = ServicesFile {
        run_id: run.spec.namespace.run_id.clone(),
        mode: run.opts.mode.name().to_string(),
        broker_pid: std::process::id(),
        launcher_pid,
        pids: kinds.iter().zip(pids.iter()).map(|(k, &pid)| NodePid { node: k.node_name(), pid }).collect(),
        graph: svc.graph(run.f),
    };
    if let Err(e) = crate::output::write_json(&run.opts.out, "services.json", &services) {
        eprintln!("mlcd: warning: {e}: {}", e.source);
    }
}

/// Reaps dead children and lets the supervisor handle faults; `Some(why)` when the run must
/// end (a node failed, or physics is gone: the world ended).
fn check_crew<S: Transport>(
    run: &Flight,
    crew: &mut Crew,
    svc: &Services<S>,
    plans: &PlanQueue,
    start_ns: u64,
    recorded: u64,
) -> Result<Option<String>, CliError> {
    if let Some(why) = crew.fleet.poll() {
        return Ok(Some(why));
    }
    if let Some(why) = crate::hosts::hook::failure(&crew.remote) {
        return Ok(Some(why));
    }
    let acked = recorded.checked_sub(1);
    let t_rec = recorded as f64 / run.sc.planner.rate_hz;
    let cx = supervise::RunContext { f: run.f, spec: run.spec, svc };
    let planner = supervise::PlannerState { last_plan: plans.last.as_ref(), acked, start_ns };
    crew.sup
        .check(&cx, &mut crew.fleet, supervise::Recorded { tick: recorded, t: t_rec }, planner)
        .map_err(|e| CliError::failed(anyhow!("fault handling: {e}")))?;
    if !crew.sup.world_ended {
        return Ok(None);
    }
    let killed = crew
        .sup
        .faults
        .iter()
        .find(|r| r.target == mlcd_agents::NodeKind::Physics && r.kind == "kill")
        .map(|r| r.injected_at);
    Ok(Some(match killed {
        Some(at) => format!("physics was killed at t = {at:.2} s: the world ended"),
        None => format!("physics died at t = {t_rec:.2} s: the world ended"),
    }))
}

/// What the broker's run loop keeps from tick to tick.
struct Flow {
    lockstep: bool,
    recorded: u64,
    plans: PlanQueue,
    rec: TickRecord,
    tick: PlanTick,
    /// The planner's publish time of [`Flow::tick`].
    origin_ns: u64,
    pubs: Vec<(u64, u64)>,
    stale_total: u64,
    dropped_telemetry: u64,
    acks: Acks,
    lat: Latency,
    /// issue 14.4: the broker's choices (a realtime run records which ticks it recorded; a
    /// replay records exactly those).
    choices: super::replay::BrokerChoices,
}

/// What became of one telemetry sample.
enum Matched {
    /// Record it: its plan is in [`Flow::tick`] (and [`Flow::origin_ns`]).
    Plan,
    /// Realtime: skipped (counted as dropped).
    Dropped,
    /// The run fails: why.
    Lost(String),
}

impl Flow {
    fn new(run: &Flight, choices: super::replay::BrokerChoices) -> Self {
        let f = run.f;
        Self {
            choices,
            lockstep: run.spec.clock == Clock::Lockstep,
            recorded: 0,
            plans: PlanQueue::new(run.sc, run.opts.replay.as_ref().map(|r| r.gaps.clone()).unwrap_or_default()),
            rec: TickRecord { vehicles: vec![VehicleSample::default(); f.len()], ..TickRecord::default() },
            tick: PlanTick {
                k: 0,
                t: 0.0,
                alpha_qp: vec![0.0; f.n_pl()],
                alpha: vec![[0.0; mlcd_common::jet::JET_ORDERS]; f.n_pl()],
                s: mlcd_common::jet::Jet3::default(),
                solve_us: 0.0,
            },
            origin_ns: 0,
            pubs: vec![(0u64, 0u64); f.len()],
            stale_total: 0,
            dropped_telemetry: 0,
            acks: Acks::default(),
            lat: Latency::new(f.n_layers),
        }
    }

    /// Checks that telemetry of tick `k` is the one expected and finds its plan (copied into
    /// [`Flow::tick`]).
    fn match_plan<S: Transport>(
        &mut self,
        run: &Flight,
        k: u64,
        svc: &Services<S>,
        planner_down: bool,
    ) -> Result<Matched, CliError> {
        if k != self.recorded {
            if self.lockstep || k < self.recorded {
                return Ok(Matched::Lost(format!("telemetry lost: expected tick {}, received {k}", self.recorded)));
            }
            self.dropped_telemetry += k - self.recorded;
        }
        // A replay holds where the realtime record held (issue 14.4).
        let hold = ((!self.lockstep && planner_down) || self.plans.gap_base(k).is_some()).then_some(run.sc);
        match self.plans.plan_for(k, svc, hold)? {
            Some(p) => {
                copy_plan(&p, &mut self.tick);
                self.origin_ns = p.origin_ns;
                Ok(Matched::Plan)
            }
            None if self.lockstep => Ok(Matched::Lost(format!("no plan message for tick {k} (plan samples lost)"))),
            None => {
                // realtime under overload: the recorder fell behind the planner; the tick is
                // counted as dropped, not recorded.
                self.dropped_telemetry += 1;
                self.recorded = k + 1;
                Ok(Matched::Dropped)
            }
        }
    }
}

/// Flies the run on the iceoryx2 service variant of its mode: process mode's nodes are
/// processes and need inter-process services ([`Svc`]); thread mode's nodes and the broker
/// share one process, so its services are process-local ([`LocalSvc`]: no files, no shared
/// memory segments, nothing in /dev/shm).
fn fly(run: &Flight, reporter: Option<PidReporter>) -> Result<Outcome, CliError> {
    match run.opts.mode {
        Mode::Process => fly_on::<Svc>(run, reporter),
        Mode::Thread => fly_on::<LocalSvc>(run, reporter),
    }
}

fn fly_on<S: Transport>(run: &Flight, reporter: Option<PidReporter>) -> Result<Outcome, CliError> {
    let (sc, f, spec, opts) = (run.sc, run.f, run.spec, run.opts);
    let out = &opts.out;
    let node_name = NodeName::new(node_names::BROKER).map_err(|e| CliError::failed(anyhow!("{e:?}")))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&spec.namespace.config(&spec.limits).map_err(CliError::failed)?)
        .create::<S>()
        .map_err(|e| CliError::failed(anyhow!("unable to create the broker's iceoryx2 node: {e:?}")))?;
    let svc = Services::create(&node, spec, f, run.topo).map_err(CliError::failed)?;
    let _barrier = mlcd_agents::barrier::TickBarrier::create(&spec.namespace, f.len())
        .map_err(|e| CliError::failed(anyhow!("unable to create the tick barrier: {e}")))?;
    let ws = WaitSetBuilder::new().create::<S>().map_err(|e| CliError::failed(anyhow!("WaitSet: {e:?}")))?;
    let _g = ws.attach_notification(S::mux(&svc.wake)).map_err(|e| CliError::failed(anyhow!("WaitSet: {e:?}")))?;
    let _gi =
        ws.attach_interval(Duration::from_millis(100)).map_err(|e| CliError::failed(anyhow!("WaitSet: {e:?}")))?;
    // Fault injection on: reap children every few ms (detection latency), see `supervise`.
    let _gf = if opts.faults.kills.is_empty() && opts.faults.stops.is_empty() {
        None
    } else {
        Some(ws.attach_interval(supervise::POLL).map_err(|e| CliError::failed(anyhow!("WaitSet: {e:?}")))?)
    };
    let mut waiter = Waiter { node: &node, ws: &ws, svc: &svc, never: StopFlag::new(), prof: Profile::default() };

    let mut kinds = nodes::kinds(&f.ids);
    if opts.probe {
        kinds.push(mlcd_agents::NodeKind::Probe);
    }
    let recording = crate::recording::Recording::start(out, sc, f, &opts.recording)?; // issue 14: before any node starts
    let t_launch = Instant::now();
    // issue 15: with --hosts every node runs on a host; the hosts' readiness counts here.
    let remote = crate::hosts::hook::start(opts.hosts.as_deref(), f, spec)?;
    let local = if remote.is_some() { &[][..] } else { &kinds[..] };
    let mut fleet =
        Fleet::start(opts.mode, spec, run.spec_file, &out.join("logs"), local, reporter).map_err(CliError::failed)?;
    crate::hosts::hook::attach(&remote, &mut fleet);
    let expected = kinds.len();
    let sup = Supervisor::new(f, opts.faults.policy, opts.faults.kills.clone(), opts.faults.stops.clone(), expected);
    let mut crew = Crew { fleet, sup, remote };
    if spec.clock == Clock::Lockstep {
        crew.sup.exact = Some(sc.planner.rate_hz); // kills take effect at exactly their tick
    }

    let mut end = await_ready(&mut waiter, &mut crew.fleet, &crew.remote, expected, t_launch)?;
    let startup_s = t_launch.elapsed().as_secs_f64();
    let pids = crew.fleet.pids();
    // OS processes that run nodes: N + 2 children in process mode, the broker in thread mode.
    let processes = if opts.mode == Mode::Process { pids.len() } else { 1 } + crate::hosts::hook::nodes(&crew.remote);
    write_services(run, &svc, &kinds, &pids, crew.fleet.launcher_pid());

    let bounds = mlcd_common::safety::AlphaBounds::new(sc, f)
        .map_err(|e| CliError::bad(anyhow!("{}: α bounds: {e}", sc.origin)))?;
    let mut recorder = RunRecorder::create(out, sc, f, &bounds, opts.log_hz).map_err(CliError::failed)?;
    recorder.attach(recording); // issue 14
    let planned = spec.ticks;
    let choices = super::replay::BrokerChoices::start(spec, opts)?; // issue 14.4
    let mut flow = Flow::new(run, choices);
    flow.lat.place(crate::hosts::hook::hop_sites(&crew.remote)); // issue 15
    let bar = if opts.progress && end.going() {
        Some(super::plan::progress(planned, &format!("run ({}, {})", opts.mode.name(), opts.clock.name())))
    } else {
        None
    };
    let t_start = Instant::now();
    if end.going() {
        end = fly_ticks(run, &mut waiter, &mut crew, &mut flow, &mut recorder, bar.as_ref())?;
    }
    // A scheduled physics kill ends the world, even when it lands on the last tick (the run
    // loop has nothing left to detect it in): such a run always fails (exit 1).
    if end.going() {
        if let Some(r) = crew.sup.faults.iter().find(|r| r.target == mlcd_agents::NodeKind::Physics) {
            end.failure = Some(format!("physics was killed at t = {:.2} s: the world ended", r.injected_at));
        }
    }
    let wall_s = t_start.elapsed().as_secs_f64();
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let recorded = flow.recorded;
    // Stop every node and wait for them (control STOP; SIGTERM / SIGKILL only as fallback).
    let _ = svc.send_control(ControlMsg { kind: control::STOP, target: 0, tick: recorded, ns: monotonic_ns(), seq: 0 });
    if opts.mode == Mode::Thread && end.interrupted {
        crew.fleet.stop_threads();
    }
    let t_stop = Instant::now();
    crew.fleet.wait_all(Duration::from_secs(5));
    crate::hosts::hook::end(&crew.remote);
    for h in crate::hosts::hook::finish(&mut crew.remote, out) {
        eprintln!("mlcd: warning: host {h} did not report the end of its part");
    }
    let shutdown_s = t_stop.elapsed().as_secs_f64();
    if end.going() {
        if let Some(why) = crew.fleet.poll() {
            end.failure = Some(why);
        }
    }
    let times = Times { wall_s, startup_s, shutdown_s, processes };
    let head = run_facts(run, &crew, &flow, &end, &times)?;
    let summary = recorder.finish(head).map_err(CliError::failed)?;
    if let Some(why) = end.failure {
        return Err(CliError::failed(anyhow!("the run failed after {recorded} of {planned} ticks: {why}")));
    }
    Ok(Outcome { ticks: recorded, planned, interrupted: end.interrupted, wall_s, processes, summary })
}

/// The clock's run: start the nodes' clock, then record every tick that arrives (matching
/// plan and telemetry, acknowledging in lockstep, injecting faults, watching for stalls)
/// until every planned tick is recorded or the run ends early.
fn fly_ticks<S: Transport>(
    run: &Flight,
    waiter: &mut Waiter<S>,
    crew: &mut Crew,
    flow: &mut Flow,
    recorder: &mut RunRecorder,
    bar: Option<&indicatif::ProgressBar>,
) -> Result<Ending, CliError> {
    let (sc, f, spec) = (run.sc, run.f, run.spec);
    let svc = waiter.svc;
    let mut end = Ending::default();
    let planned = spec.ticks;
    // issue 15 (hostedge), session 9 (faultedge): kills of tick 0 go before the clock starts.
    let cx = supervise::RunContext { f, spec, svc };
    if crew
        .sup
        .inject_before_start(&cx, &mut crew.fleet)
        .map_err(|e| CliError::failed(anyhow!("fault injection: {e}")))?
    {
        // The clock starts once every live node has applied the notices (bypass0, session 10:
        // not once they were sent; `Supervisor::unsettled`, docs/faults.md "Kills at t = 0").
        let t0 = Instant::now();
        loop {
            if let Some(why) = check_crew(run, crew, svc, &flow.plans, monotonic_ns(), 0)? {
                end.failure = Some(why);
                return Ok(end);
            }
            let waiting = crew.sup.unsettled(&cx).map_err(|e| CliError::failed(anyhow!("a kill at tick 0: {e}")))?;
            let Some(what) = waiting else { break };
            if t0.elapsed() > Duration::from_secs(20) {
                end.failure = Some(format!("a kill at tick 0: still waiting for {what} after 20 s"));
                return Ok(end);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    crew.sup.start_clock(); // faultedge: from here on deaths are announced
    let start_ns = monotonic_ns();
    svc.send_control(ControlMsg { kind: control::START, target: 0, tick: 0, ns: start_ns, seq: 0 })
        .map_err(CliError::failed)?;
    // The first pass reaps at once (the nodes may have died while the clock started).
    let mut last_reap = Instant::now().checked_sub(supervise::POLL).unwrap_or_else(Instant::now);
    let mut last_poll = Instant::now();
    // The watchdog ([`Supervisor::watchdog`]) looks at the time since the last tick.
    let mut last_progress = Instant::now();
    // Realtime hang detection: a jet at least two ticks old, published this long before
    // the freshest jet of the tick (twice the input deadline, at least 200 ms), belongs
    // to a hung agent: it missed its deadline twice over.
    let hang_lag = 2;
    let hang_age_ns = (2.0 * spec.deadline_ns() as f64).max(2e8) as u64;
    'run: while flow.recorded < planned {
        if waiter.wait()? {
            end.interrupted = true;
            break;
        }
        flow.plans.drain(svc)?;
        if last_reap.elapsed() >= supervise::POLL {
            last_reap = Instant::now();
            if let Some(why) = check_crew(run, crew, svc, &flow.plans, start_ns, flow.recorded)? {
                end.failure = Some(why);
                break;
            }
        }
        while let Some(s) =
            svc.telemetry_sub.receive().map_err(|e| CliError::failed(anyhow!("receive telemetry: {e:?}")))?
        {
            let h = *s.user_header();
            match flow.match_plan(run, h.tick, svc, crew.sup.planner_down)? {
                Matched::Plan => {}
                Matched::Dropped => continue,
                Matched::Lost(why) => {
                    end.failure = Some(why);
                    break 'run;
                }
            }
            if let Err(why) = copy_telemetry(&h, s.payload(), &mut flow.rec, &mut flow.pubs) {
                end.failure = Some(why);
                break 'run;
            }
            drop(s);
            flow.stale_total += u64::from(h.stale);
            let sup = &mut crew.sup;
            for (i, &d) in sup.dead.iter().enumerate() {
                recorder.set_wrecked(i, d); // a dead agent's vehicle leaves the formation
            }
            recorder.swarm_tick(f, sup, &h, &flow.pubs); // issue 14: faults, states, latency
            if flow.choices.keep(h.tick) {
                // issue 14.4: a replay records exactly the ticks the realtime run recorded
                recorder.record(&flow.tick, &flow.rec).map_err(CliError::failed)?;
            }
            sup.on_tick(f, &flow.rec, &flow.pubs, flow.origin_ns);
            if !flow.lockstep {
                sup.watch_jets(f, svc, &flow.rec, &flow.pubs, hang_lag, hang_age_ns)
                    .map_err(|e| CliError::failed(anyhow!("hang detection: {e}")))?;
            }
            let cx = supervise::RunContext { f, spec, svc };
            let at = supervise::Recorded { tick: h.tick, t: h.t };
            sup.inject(&cx, &mut crew.fleet, at).map_err(|e| CliError::failed(anyhow!("fault injection: {e}")))?;
            sup.inject_stops(&cx, &mut crew.fleet, at)
                .map_err(|e| CliError::failed(anyhow!("fault injection: {e}")))?;
            if h.tick > 0 {
                flow.lat.add(f, h.tick, h.origin_ns, h.received_ns, &flow.pubs, h.wakeups);
            }
            flow.recorded = h.tick + 1;
            if flow.lockstep {
                flow.acks.unacked = Some(h.tick);
            }
            last_progress = Instant::now();
        }
        // lockstep: the clock pauses while a restarted node joins (acks are held back), so it
        // rejoins at the current tick.
        // Exact faults: acks are also held while a kill is due or a notice is not applied
        // everywhere (`launch::notice`).
        if let Some(why) = flow.acks.send(f, &mut crew.sup, svc, spec.window)? {
            end.failure = Some(why);
            break;
        }
        if let Some(b) = bar {
            b.set_position(flow.recorded);
        }
        // The stall guard.
        if last_poll.elapsed() > Duration::from_millis(100) {
            last_poll = Instant::now();
            let recorded = flow.recorded;
            let t_rec = recorded as f64 / sc.planner.rate_hz;
            let last_plan_tick = flow.plans.last.as_ref().map(|p| p.tick);
            let since = last_progress.elapsed();
            let Crew { fleet, sup, .. } = crew;
            let cx = supervise::RunContext { f, spec, svc };
            let at = supervise::Recorded { tick: recorded, t: t_rec };
            match sup.watchdog(&cx, fleet, flow.lockstep, since, at, last_plan_tick) {
                Ok(None) => {}
                Ok(Some(why)) => {
                    end.failure = Some(why);
                    break;
                }
                Err(e) => return Err(CliError::failed(anyhow!("fault handling: {e}"))),
            }
        }
    }
    Ok(end)
}

/// Wall-clock facts of a swarm run.
struct Times {
    wall_s: f64,
    startup_s: f64,
    shutdown_s: f64,
    processes: usize,
}

/// The swarm run's head of `summary.json`: the same fields as `mlcd sim`'s, plus the swarm's
/// own (clock, latency, faults, runtime).
fn run_facts(run: &Flight, crew: &Crew, flow: &Flow, end: &Ending, times: &Times) -> Result<RunFacts, CliError> {
    let (sc, f, spec, opts) = (run.sc, run.f, run.spec, run.opts);
    let profiles = collect_profiles(&opts.out, &crew.fleet);
    let controller_fault_events = match profiles
        .iter()
        .find(|p| p.node == node_names::PHYSICS)
        .and_then(|p| p.extra.get("controller_fault_events"))
    {
        Some(v) => serde_json::from_value(v.clone())
            .map_err(|e| CliError::failed(anyhow!("physics reported unreadable controller faults: {e}")))?,
        None => Vec::new(),
    };
    let faults = crew.sup.records(f, &profiles, sc.planner.rate_hz);
    let failsafe = mlcd_common::faults::Failsafe::of(sc);
    let failsafe_summary = match failsafe.as_ref().map(|fs| fs.json()) {
        Ok(v) if !v.is_null() => Some(
            serde_json::from_value(v).map_err(|e| CliError::failed(anyhow!("the failsafe is not of its type: {e}")))?,
        ),
        _ => None,
    };
    let mut latency_us = flow.lat.summary();
    latency_us.raw_hop = raw_hop(&profiles);
    let recorded = flow.recorded;
    Ok(RunFacts {
        mode: opts.mode.name().to_string(),
        ticks: recorded,
        wall_s: times.wall_s,
        controller_fault_events,
        faults,
        swarm: Some(SwarmFacts { clock: opts.clock.name().to_string(), processes: times.processes, latency_us }),
        runtime: Some(SwarmRuntime {
            poll: opts.poll,
            rt: opts.rt.map(|r| RtSummary { base: r.base, order: r.order.name().to_string() }),
            fault_policy: opts.faults.policy.name().to_string(),
            failsafe: failsafe_summary,
            warnings: failsafe.ok().and_then(|fs| fs.warning()).into_iter().collect(),
            run_id: spec.namespace.run_id.clone(),
            ticks_planned: spec.ticks,
            complete: recorded == spec.ticks && end.going(),
            interrupted: end.interrupted,
            failure: end.failure.clone(),
            startup_s: times.startup_s,
            shutdown_s: times.shutdown_s,
            lockstep_window: spec.window,
            lockstep_batch: spec.batch.max(1),
            physics_wakeups_per_tick: crate::latency::count_stats(&flow.lat.wakeups),
            stale_inputs: flow.stale_total,
            telemetry_dropped: flow.dropped_telemetry,
            cleaned_stale_runs: run.cleaned.removed.clone(),
            profile: profile_summary(f, &profiles),
            recording: None,
            hosts: crate::hosts::hook::summary(&crew.remote, f),
        }),
    })
}

fn collect_profiles(out: &Path, fleet: &Fleet) -> Vec<Profile> {
    let mut v = fleet.profiles.clone();
    if let Ok(rd) = std::fs::read_dir(out.join("profile")) {
        for e in rd.flatten() {
            if let Some(p) =
                std::fs::read_to_string(e.path()).ok().and_then(|t| serde_json::from_str::<Profile>(&t).ok())
            {
                v.push(p);
            }
            let _ = std::fs::remove_file(e.path());
        }
    }
    let _ = std::fs::remove_dir(out.join("profile"));
    v
}

/// Where the time went, summed over node kinds.
fn profile_summary(f: &Formation, profiles: &[Profile]) -> BTreeMap<String, NodeProfile> {
    /// One node kind's profiles, summed.
    #[derive(Default)]
    struct Group {
        nodes: usize,
        sum: Profile,
        fifo: std::collections::BTreeSet<Option<u32>>,
        timer_wakeups: u64,
        idle_wakeups: u64,
        /// Thread mode's doorbells: rings, parks, control polls.
        bell: Option<[u64; 3]>,
        /// MLCD_THREAD_AFFINITY=sectors: agents per CPU.
        pinned: BTreeMap<String, u64>,
    }
    let mut groups: BTreeMap<String, Group> = Default::default();
    for p in profiles {
        let key = if let Some(id) = p.node.strip_prefix("agent-").and_then(|s| s.parse::<u32>().ok()) {
            let layer = f.index.get(&id).map(|&i| f.layer[i]).unwrap_or(0);
            format!("agents_layer_{layer}")
        } else {
            p.node.clone()
        };
        let e = groups.entry(key).or_default();
        let extra = |key: &str| p.extra.get(key).and_then(serde_json::Value::as_u64).unwrap_or(0);
        e.nodes += 1;
        e.sum.wakeups += p.wakeups;
        e.sum.ticks = e.sum.ticks.max(p.ticks);
        e.sum.wait_ns += p.wait_ns;
        e.sum.compute_ns += p.compute_ns;
        e.sum.cpu_ns += p.cpu_ns;
        e.sum.stale += p.stale;
        e.sum.skipped += p.skipped;
        e.fifo.insert(p.fifo_priority);
        e.timer_wakeups += extra("timer_wakeups");
        e.idle_wakeups += extra("idle_wakeups");
        // Thread mode's doorbells (issue 13, session 9).
        if let Some(d) = p.extra.get("doorbell").filter(|d| d.is_object()) {
            let n = |k: &str| d.get(k).and_then(serde_json::Value::as_u64).unwrap_or(0);
            let b = e.bell.get_or_insert([0, 0, 0]);
            b[0] += n("rung");
            b[1] += n("parks");
            // Agents (session 10): the wake-ups that received control.
            b[2] += extra("control_polls");
        }
        // MLCD_THREAD_AFFINITY=sectors (session 10): the CPU each agent pinned itself to.
        if let Some(cpu) = p.extra.get("cpu_pinned").and_then(serde_json::Value::as_u64) {
            *e.pinned.entry(cpu.to_string()).or_default() += 1;
        }
        if p.node == "planner" {
            e.sum.extra = p.extra.clone();
        }
    }
    groups
        .into_iter()
        .map(|(k, g)| {
            let Group { nodes: n, sum: p, fifo: prio, timer_wakeups: timer, idle_wakeups: idle, bell, pinned } = g;
            let ticks = p.ticks.max(1) as f64;
            let per = |x: u64, unit: f64| x as f64 * unit / ticks / n as f64;
            let profile = NodeProfile {
                nodes: n,
                ticks: p.ticks,
                wakeups: p.wakeups,
                wakeups_per_tick_per_node: per(p.wakeups, 1.0),
                timer_wakeups: timer,
                idle_wakeups: idle,
                doorbell_rings: bell.map(|b| b[0]),
                doorbell_parks: bell.map(|b| b[1]),
                control_polls: bell.filter(|_| k.starts_with("agents_layer_")).map(|b| b[2]),
                batches: p.extra.get("batches").and_then(serde_json::Value::as_u64),
                min_batch: p.extra.get("min_batch").and_then(serde_json::Value::as_u64),
                cpu_s: p.cpu_ns as f64 * 1e-9,
                cpu_us_per_tick_per_node: per(p.cpu_ns, 1e-3),
                compute_us_per_tick_per_node: per(p.compute_ns, 1e-3),
                wait_s: p.wait_ns as f64 * 1e-9,
                stale: p.stale,
                skipped: p.skipped,
                fifo_priority: prio.into_iter().collect(),
                cpu_pinned: (!pinned.is_empty()).then_some(pinned),
            };
            (k, profile)
        })
        .collect()
}

/// The in-run probe's one-way latencies (if it ran), for `latency_us.raw_hop`.
fn raw_hop(profiles: &[Profile]) -> Option<LatencyUs> {
    let ns = profiles.iter().find(|p| p.node == "probe").and_then(|p| p.extra.get("raw_hop_ns"))?;
    let mut h = crate::latency::ns_histogram();
    for v in ns.as_array().into_iter().flatten().filter_map(serde_json::Value::as_u64) {
        let _ = h.record(v.max(1));
    }
    Some(crate::latency::us_stats(&h))
}

/// The service limits of a run of `sc` with a lockstep window of `window` ticks
/// ([`services::limits`]), written into the namespace's iceoryx2 config file that every node
/// reads. Returns the limits and the config.
pub(crate) fn configure(
    nsp: &Namespace,
    sc: &Scenario,
    f: &Formation,
    topo: &Topology,
    window: u64,
) -> Result<(mlcd_common::naming::ServiceLimits, iceoryx2::config::Config), CliError> {
    let limits = services::limits(sc, f, topo, window);
    let cfg = nsp.ns.config(&limits).map_err(CliError::failed)?;
    nsp.ns.write_config(&cfg).map_err(CliError::failed)?;
    Ok((limits, cfg))
}
