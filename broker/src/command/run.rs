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
use crate::record::{write_atomic, RunRecorder};
use anyhow::anyhow;
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use mlcd_agents::ipc::{self, Profile, Svc, Woke};
use mlcd_agents::{Clock, RunSpec, StopFlag, Topology};
use mlcd_common::faults::{FaultPolicy, Kill, KillSpec, StopSpec};
use mlcd_common::formation::Formation;
use mlcd_common::naming::node_names;
use mlcd_common::planner::PlanTick;
use mlcd_common::scenario::Scenario;
use mlcd_common::telemetry::{TickRecord, VehicleSample};
use mlcd_common::wire::{control, monotonic_ns, AckMsg, ControlMsg, PlanMsg};
use serde_json::{json, Value};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Lockstep: ticks the planner may run ahead of the last recorded tick. Two keeps the
/// planner, the agents and physics busy in parallel on two cores; the subscriber buffers are
/// sized to hold it (`runtime.subscriber_buffer` is raised to `window + 1` if smaller).
pub const LOCKSTEP_WINDOW: u64 = 2;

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

impl FaultPlan {
    /// The scenario's `[faults]` merged with the command line (command line wins; kills and
    /// stops add up), resolved with the seed. Faults that cannot happen (after the run's last
    /// tick, twice the same target at the same tick, overlapping stops) are refused. Errors
    /// name the field or flag and the spec.
    #[allow(clippy::too_many_arguments)]
    pub fn resolve(
        sc: &Scenario,
        f: &Formation,
        kill: &[String],
        stop: &[String],
        policy: Option<&str>,
        chaos: Option<f64>,
        seed: Option<u64>,
    ) -> Result<Self, CliError> {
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
        faults: FaultPlan::resolve(&sc, &f, &args.kill, &args.stop, args.policy.as_deref(), args.chaos, args.seed)?,
        recording: args.record.recording(args.clock == ClockArg::Lockstep, log_hz)?, // issue 14
    };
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
    for w in outcome.summary.pointer("/runtime/warnings").and_then(Value::as_array).into_iter().flatten() {
        eprintln!("mlcd: warning: {}", w.as_str().unwrap_or_default());
    }
    let e2e = |q: &str| outcome.summary.pointer(&format!("/latency_us/end_to_end/{q}")).and_then(Value::as_f64);
    println!(
        "  swarm: {} clock, {} node processes; end-to-end latency p50 {:.0} µs, p99 {:.0} µs",
        opts.clock.name(),
        outcome.processes,
        e2e("p50").unwrap_or(f64::NAN),
        e2e("p99").unwrap_or(f64::NAN)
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
    pub summary: Value,
}

/// Per-tick latency statistics (ns histograms, reported in µs).
struct Latency {
    layers: Vec<Histogram<u64>>,
    hops: Vec<Histogram<u64>>,
    e2e: Histogram<u64>,
    wakeups: Histogram<u64>,
}

fn count_json(h: &Histogram<u64>) -> Value {
    if h.is_empty() {
        return json!({ "count": 0 });
    }
    json!({
        "p50": h.value_at_quantile(0.5),
        "p99": h.value_at_quantile(0.99),
        "max": h.max(),
        "mean": h.mean(),
        "count": h.len(),
    })
}

impl Latency {
    fn new(n_layers: u32) -> Self {
        Self {
            layers: (0..n_layers).map(|_| crate::latency::ns_histogram()).collect(),
            hops: (0..n_layers).map(|_| crate::latency::ns_histogram()).collect(),
            e2e: crate::latency::ns_histogram(),
            wakeups: crate::latency::ns_histogram(),
        }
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
            let input = if f.rows[i].leaders.is_empty() {
                origin
            } else {
                f.rows[i].leaders.iter().map(|&j| pubs[j].1).max().unwrap_or(origin)
            };
            let _ = self.hops[l].record(p.saturating_sub(input).max(1));
        }
        for (h, v) in self.layers.iter_mut().zip(layer_max) {
            let _ = h.record(v.max(1));
        }
        let _ = self.e2e.record(received.saturating_sub(origin).max(1));
        let _ = self.wakeups.record(u64::from(wakeups).max(1));
    }

    fn json(&self) -> Value {
        let layers: serde_json::Map<String, Value> =
            self.layers.iter().enumerate().map(|(l, h)| ((l + 1).to_string(), crate::latency::us_json(h))).collect();
        let hops: serde_json::Map<String, Value> =
            self.hops.iter().enumerate().map(|(l, h)| ((l + 1).to_string(), crate::latency::us_json(h))).collect();
        json!({ "layers": layers, "hop": hops, "end_to_end": crate::latency::us_json(&self.e2e) })
    }
}

/// Runs one swarm and writes its run directory. Used by `mlcd run` and `mlcd bench latency`.
pub fn run_swarm(sc: &Scenario, f: &Formation, opts: &RunOptions) -> Result<Outcome, CliError> {
    mlcd_common::load::check_bounds(sc, f)?;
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
    let limits = services::limits(sc, f, &topo, LOCKSTEP_WINDOW);
    let cfg = nsp.ns.config(&limits).map_err(CliError::failed)?;
    nsp.ns.write_config(&cfg).map_err(CliError::failed)?;
    let spec = RunSpec {
        scenario: sc.clone(),
        namespace: nsp.ns.clone(),
        limits,
        clock: opts.clock,
        poll: opts.poll,
        ticks: sc.ticks(),
        window: LOCKSTEP_WINDOW,
        out: out.clone(),
        policy: opts.faults.policy,
        probe: opts.probe,
        rt: opts.rt,
    };
    let spec_file = RunSpec::file(&nsp.ns);
    spec.write(&spec_file).map_err(CliError::failed)?;
    // The broker is a node of the run like any other: the run's config goes global first.
    nsp.ns.install_global().map_err(CliError::failed)?;

    let reporter = sentinel.as_ref().and_then(Sentinel::reporter);
    let result = fly(sc, f, &topo, &spec, &spec_file, opts, &cleaned, reporter);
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

#[allow(clippy::too_many_arguments)]
fn fly(
    sc: &Scenario,
    f: &Formation,
    topo: &Topology,
    spec: &RunSpec,
    spec_file: &Path,
    opts: &RunOptions,
    cleaned: &namespace::CleanReport,
    reporter: Option<PidReporter>,
) -> Result<Outcome, CliError> {
    let out = &opts.out;
    let node_name = NodeName::new(node_names::BROKER).map_err(|e| CliError::failed(anyhow!("{e:?}")))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&spec.namespace.config(&spec.limits).map_err(CliError::failed)?)
        .create::<Svc>()
        .map_err(|e| CliError::failed(anyhow!("unable to create the broker's iceoryx2 node: {e:?}")))?;
    let svc = Services::create(&node, spec, f, topo).map_err(CliError::failed)?;
    let _barrier = mlcd_agents::barrier::TickBarrier::create(&spec.namespace, f.len())
        .map_err(|e| CliError::failed(anyhow!("unable to create the tick barrier: {e}")))?;
    let ws = WaitSetBuilder::new().create::<Svc>().map_err(|e| CliError::failed(anyhow!("WaitSet: {e:?}")))?;
    let _g = ws.attach_notification(&svc.wake).map_err(|e| CliError::failed(anyhow!("WaitSet: {e:?}")))?;
    let _gi =
        ws.attach_interval(Duration::from_millis(100)).map_err(|e| CliError::failed(anyhow!("WaitSet: {e:?}")))?;
    // Fault injection on: reap children every few ms (detection latency), see `supervise`.
    let _gf = if opts.faults.kills.is_empty() && opts.faults.stops.is_empty() {
        None
    } else {
        Some(ws.attach_interval(supervise::POLL).map_err(|e| CliError::failed(anyhow!("WaitSet: {e:?}")))?)
    };

    let mut kinds = nodes::kinds(&f.ids);
    if opts.probe {
        kinds.push(mlcd_agents::NodeKind::Probe);
    }
    let recording = crate::recording::Recording::start(out, sc, f, &opts.recording)?; // issue 14: before any node starts
    let t_launch = Instant::now();
    let mut fleet =
        Fleet::start(opts.mode, spec, spec_file, &out.join("logs"), &kinds, reporter).map_err(CliError::failed)?;
    let expected = kinds.len();
    let mut sup =
        Supervisor::new(f, opts.faults.policy, opts.faults.kills.clone(), opts.faults.stops.clone(), expected);
    if spec.clock == Clock::Lockstep {
        sup.exact = Some(sc.planner.rate_hz); // kills take effect at exactly their tick
    }
    let mut applied = crate::launch::notice::Applied::default();
    let mut acked_sent: Option<u64> = None;
    let mut last_plan: Option<PlanMsg> = None;
    let mut held: Option<PlanMsg> = None;
    let start_ns;
    let mut last_reap = Instant::now();
    let mut unacked: Option<u64> = None;
    let never = StopFlag::new();
    let mut prof = Profile::default();
    let mut interrupted = false;
    let mut failure: Option<String> = None;

    // Wait until every node has opened every port.
    let ready_guard = Duration::from_secs_f64(60.0 + 0.5 * expected as f64);
    while svc.ready_nodes() < expected {
        if ipc::wait_once(&node, &ws, false, None, &never, &mut prof).map_err(CliError::failed)? == Woke::Terminate {
            interrupted = true;
            break;
        }
        let _ = svc.wake.try_wait(|_| {});
        if let Some(why) = fleet.poll() {
            failure = Some(format!("while starting: {why}"));
            break;
        }
        if t_launch.elapsed() > ready_guard {
            failure = Some(format!(
                "only {} of {expected} nodes opened their ports within {:.0} s",
                svc.ready_nodes(),
                ready_guard.as_secs_f64()
            ));
            break;
        }
    }
    let startup_s = t_launch.elapsed().as_secs_f64();
    let graph = svc.graph(f);
    let pids = fleet.pids();
    // OS processes that run nodes: N + 2 children in process mode, the broker in thread mode.
    let processes = if opts.mode == Mode::Process { pids.len() } else { 1 };
    let _ = write_atomic(
        out,
        "services.json",
        &serde_json::to_string_pretty(&json!({
            "run_id": spec.namespace.run_id,
            "mode": opts.mode.name(),
            "broker_pid": std::process::id(),
            "pids": kinds.iter().zip(pids.iter()).map(|(k, p)| json!({"node": k.node_name(), "pid": p})).collect::<Vec<_>>(),
            "graph": graph,
        }))
        .unwrap_or_default(),
    );

    let bounds = mlcd_common::safety::AlphaBounds::new(sc, f)
        .map_err(|e| CliError::bad(anyhow!("{}: α bounds: {e}", sc.origin)))?;
    let mut recorder = RunRecorder::create(out, sc, f, &bounds, opts.log_hz).map_err(CliError::failed)?;
    recorder.attach(recording); // issue 14
    let mut tick = PlanTick {
        k: 0,
        t: 0.0,
        alpha_qp: vec![0.0; f.n_pl()],
        alpha: vec![[0.0; mlcd_common::jet::JET_ORDERS]; f.n_pl()],
        s: mlcd_common::jet::Jet3::default(),
        solve_us: 0.0,
    };
    let mut lat = Latency::new(f.n_layers);
    let planned = spec.ticks;
    let mut recorded: u64 = 0;
    let mut plans: VecDeque<PlanMsg> = VecDeque::new();
    let mut rec = TickRecord { vehicles: vec![VehicleSample::default(); f.len()], ..TickRecord::default() };
    let mut pubs = vec![(0u64, 0u64); f.len()];
    let mut stale_total = 0u64;
    let mut dropped_telemetry = 0u64;
    let bar = if opts.progress && failure.is_none() && !interrupted {
        Some(super::plan::progress(planned, &format!("run ({}, {})", opts.mode.name(), opts.clock.name())))
    } else {
        None
    };
    let t_start = Instant::now();
    let mut last_poll = Instant::now();
    let lockstep = spec.clock == Clock::Lockstep;
    let hold_filter = mlcd_common::planner::Prefilter::new(sc.planner.smoothing_bandwidth, 1.0 / sc.planner.rate_hz);
    if failure.is_none() && !interrupted {
        start_ns = monotonic_ns();
        svc.send_control(ControlMsg { kind: control::START, target: 0, tick: 0, ns: start_ns, seq: 0 })
            .map_err(CliError::failed)?;
        // The watchdog ([`Supervisor::watchdog`]) looks at the time since the last tick.
        let mut last_progress = Instant::now();
        // Realtime hang detection: a jet at least two ticks old, published this long before
        // the freshest jet of the tick (twice the input deadline, at least 200 ms), belongs
        // to a hung agent: it missed its deadline twice over.
        let hang_lag = 2;
        let hang_age_ns = (2.0 * spec.deadline_ns() as f64).max(2e8) as u64;
        'run: while recorded < planned {
            if ipc::wait_once(&node, &ws, false, None, &never, &mut prof).map_err(CliError::failed)? == Woke::Terminate
            {
                interrupted = true;
                break;
            }
            let _ = svc.wake.try_wait(|_| {});
            while let Some(p) = svc.plan_sub.receive().map_err(|e| CliError::failed(anyhow!("receive plan: {e:?}")))? {
                plans.push_back(*p.payload());
                last_plan = Some(*p.payload());
            }
            if last_reap.elapsed() >= supervise::POLL {
                last_reap = Instant::now();
                if let Some(why) = fleet.poll() {
                    failure = Some(why);
                    break;
                }
                let acked = recorded.checked_sub(1);
                let t_rec = recorded as f64 / sc.planner.rate_hz;
                let cx = supervise::RunContext { f, spec, svc: &svc };
                let planner = supervise::PlannerState { last_plan: last_plan.as_ref(), acked, start_ns };
                sup.check(&cx, &mut fleet, supervise::Recorded { tick: recorded, t: t_rec }, planner)
                    .map_err(|e| CliError::failed(anyhow!("fault handling: {e}")))?;
                if sup.world_ended {
                    let killed = sup
                        .faults
                        .iter()
                        .find(|r| r.target == mlcd_agents::NodeKind::Physics && r.kind == "kill")
                        .map(|r| r.injected_at);
                    failure = Some(match killed {
                        Some(at) => format!("physics was killed at t = {at:.2} s: the world ended"),
                        None => format!("physics died at t = {t_rec:.2} s: the world ended"),
                    });
                    break;
                }
            }
            while let Some(s) =
                svc.telemetry_sub.receive().map_err(|e| CliError::failed(anyhow!("receive telemetry: {e:?}")))?
            {
                let h = *s.user_header();
                if h.tick != recorded {
                    if lockstep || h.tick < recorded {
                        failure = Some(format!("telemetry lost: expected tick {recorded}, received {}", h.tick));
                        break 'run;
                    }
                    dropped_telemetry += h.tick - recorded;
                }
                // The plan of this tick was published before its telemetry (causality), but it
                // may have arrived after the drain above: drain again before giving up.
                if !plans.iter().any(|p| p.tick == h.tick) {
                    while let Some(p) =
                        svc.plan_sub.receive().map_err(|e| CliError::failed(anyhow!("receive plan: {e:?}")))?
                    {
                        plans.push_back(*p.payload());
                        last_plan = Some(*p.payload());
                    }
                }
                while plans.front().is_some_and(|p| p.tick < h.tick) {
                    plans.pop_front();
                }
                let mut plan = plans.front().filter(|p| p.tick == h.tick).copied();
                if plan.is_none() && !lockstep && sup.planner_down {
                    // The planner is dead: the primary leaders hold α; so does the record.
                    if let Some(base) = held.or(last_plan).filter(|p| p.tick < h.tick) {
                        let mut hp = base;
                        while hp.tick < h.tick {
                            mlcd_agents::agent::hold_plan(
                                &mut hp,
                                &hold_filter,
                                &sc.trajectory,
                                1.0 / sc.planner.rate_hz,
                            );
                        }
                        held = Some(hp);
                        plan = Some(hp);
                    }
                } else if plan.is_some() {
                    held = None;
                }
                let Some(plan) = plan else {
                    if lockstep {
                        failure = Some(format!("no plan message for tick {} (plan samples lost)", h.tick));
                        break 'run;
                    }
                    // realtime under overload: the recorder fell behind the planner; the tick
                    // is counted as dropped, not recorded.
                    dropped_telemetry += 1;
                    recorded = h.tick + 1;
                    continue;
                };
                if plans.front().is_some_and(|p| p.tick == h.tick) {
                    plans.pop_front();
                }
                rec.k = h.tick;
                rec.t = h.t;
                rec.err_max = h.err_max;
                rec.err_mean = h.err_mean;
                rec.min_distance = h.min_distance;
                rec.min_pair = (h.reserved >> 16, h.reserved & 0xffff);
                for (i, v) in s.payload().iter().enumerate().take(f.len()) {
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
                drop(s);
                stale_total += u64::from(h.stale);
                tick.k = plan.tick;
                tick.t = plan.t;
                tick.alpha_qp.copy_from_slice(plan.alpha_qp());
                tick.alpha.copy_from_slice(plan.alpha());
                tick.s = plan.s();
                tick.solve_us = plan.solve_us;
                for (i, &d) in sup.dead.iter().enumerate() {
                    recorder.set_wrecked(i, d); // a dead agent's vehicle leaves the formation
                }
                recorder.swarm_tick(f, &sup, &h, &pubs); // issue 14: faults, states, latency
                recorder.record(&tick, &rec).map_err(CliError::failed)?;
                sup.on_tick(f, &rec, &pubs, plan.origin_ns);
                if !lockstep {
                    sup.watch_jets(f, &svc, &rec, &pubs, hang_lag, hang_age_ns)
                        .map_err(|e| CliError::failed(anyhow!("hang detection: {e}")))?;
                }
                let cx = supervise::RunContext { f, spec, svc: &svc };
                let at = supervise::Recorded { tick: h.tick, t: h.t };
                sup.inject(&cx, &mut fleet, at).map_err(|e| CliError::failed(anyhow!("fault injection: {e}")))?;
                sup.inject_stops(&cx, &mut fleet, at).map_err(|e| CliError::failed(anyhow!("fault injection: {e}")))?;
                if h.tick > 0 {
                    lat.add(f, h.tick, h.origin_ns, h.received_ns, &pubs, h.wakeups);
                }
                recorded = h.tick + 1;
                if lockstep {
                    unacked = Some(h.tick);
                }
                last_progress = Instant::now();
            }
            // lockstep: the clock pauses while a restarted node joins (acks are held back), so it
            // rejoins at the current tick.
            // Exact faults: acks are also held while a kill is due or a notice is not applied
            // everywhere (`launch::notice`).
            if let Some(k) = unacked.filter(|_| !sup.restarting()) {
                let bound = match crate::launch::notice::ack_bound(f, &sup, &mut applied, &svc, spec.window) {
                    Ok(b) => b,
                    Err(e) => {
                        failure = Some(e.to_string());
                        break;
                    }
                };
                if let Some(a) = bound.map(|b| k.min(b)).filter(|&a| acked_sent.is_none_or(|s| a > s)) {
                    if a == k {
                        unacked = None;
                    }
                    acked_sent = Some(a);
                    svc.ack_pub
                        .send_copy(AckMsg { tick: a, ns: monotonic_ns() })
                        .map_err(|e| CliError::failed(anyhow!("send ack: {e:?}")))?;
                    svc.planner_notify.notify().map_err(|e| CliError::failed(anyhow!("notify planner: {e:?}")))?;
                } else if bound.is_some_and(|b| b >= k) {
                    unacked = None;
                }
            }
            if let Some(b) = &bar {
                b.set_position(recorded);
            }
            if last_poll.elapsed() > Duration::from_millis(100) {
                last_poll = Instant::now();
                let t_rec = recorded as f64 / sc.planner.rate_hz;
                let last_plan_tick = last_plan.as_ref().map(|p| p.tick);
                let since = last_progress.elapsed();
                let cx = supervise::RunContext { f, spec, svc: &svc };
                let at = supervise::Recorded { tick: recorded, t: t_rec };
                match sup.watchdog(&cx, &mut fleet, lockstep, since, at, last_plan_tick) {
                    Ok(None) => {}
                    Ok(Some(why)) => {
                        failure = Some(why);
                        break;
                    }
                    Err(e) => return Err(CliError::failed(anyhow!("fault handling: {e}"))),
                }
            }
        }
    }
    // A scheduled physics kill ends the world, even when it lands on the last tick (the run
    // loop has nothing left to detect it in): such a run always fails (exit 1).
    if failure.is_none() && !interrupted {
        if let Some(r) = sup.faults.iter().find(|r| r.target == mlcd_agents::NodeKind::Physics) {
            failure = Some(format!("physics was killed at t = {:.2} s: the world ended", r.injected_at));
        }
    }
    let wall_s = t_start.elapsed().as_secs_f64();
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    // Stop every node and wait for them (control STOP; SIGTERM / SIGKILL only as fallback).
    let _ = svc.send_control(ControlMsg { kind: control::STOP, target: 0, tick: recorded, ns: monotonic_ns(), seq: 0 });
    if opts.mode == Mode::Thread && interrupted {
        fleet.stop_threads();
    }
    let t_stop = Instant::now();
    fleet.wait_all(Duration::from_secs(5));
    let shutdown_s = t_stop.elapsed().as_secs_f64();
    if failure.is_none() && !interrupted {
        if let Some(why) = fleet.poll() {
            failure = Some(why);
        }
    }

    let profiles = collect_profiles(out, &fleet);
    let fault_events = profiles
        .iter()
        .find(|p| p.node == node_names::PHYSICS)
        .and_then(|p| p.extra.get("controller_fault_events").cloned())
        .unwrap_or_else(|| json!([]));
    let duration = recorded as f64 / sc.planner.rate_hz;
    // The same head as `mlcd sim`, plus the swarm's own fields.
    let head = json!({
        "mode": opts.mode.name(),
        "scenario": sc.scenario.name,
        "agents": f.len(),
        "duration_s": duration,
        "ticks": recorded,
        "rate_hz": sc.planner.rate_hz,
        "vehicle_step_s": sc.vehicle.step,
        "objective": sc.planner.objective.name(),
        "constraints": sc.planner.constraints.name(),
        "wall_s": wall_s,
        "rtf": if wall_s > 0.0 { duration / wall_s } else { 0.0 },
        "controller_fault_events": fault_events,
        "faults": sup.json(f, &profiles, sc.planner.rate_hz),
        "clock": opts.clock.name(),
        "processes": processes,
        "latency_us": with_raw_hop(lat.json(), &profiles),
        "runtime": {
            "poll": opts.poll,
            "rt": opts.rt.map(|r| json!({ "base": r.base, "order": r.order.name() })),
            "fault_policy": opts.faults.policy.name(),
            "failsafe": mlcd_common::faults::Failsafe::of(sc).map(|fs| fs.json()).unwrap_or(Value::Null),
            "warnings": mlcd_common::faults::Failsafe::of(sc).ok().and_then(|fs| fs.warning()).into_iter().collect::<Vec<_>>(),
            "run_id": spec.namespace.run_id,
            "ticks_planned": planned,
            "complete": recorded == planned && failure.is_none() && !interrupted,
            "interrupted": interrupted,
            "failure": failure,
            "startup_s": startup_s,
            "shutdown_s": shutdown_s,
            "lockstep_window": spec.window,
            "physics_wakeups_per_tick": count_json(&lat.wakeups),
            "stale_inputs": stale_total,
            "telemetry_dropped": dropped_telemetry,
            "cleaned_stale_runs": cleaned.removed,
            "profile": profile_json(f, &profiles),
        },
    });
    let summary = recorder.finish(head).map_err(CliError::failed)?;
    if let Some(why) = failure {
        return Err(CliError::failed(anyhow!("the run failed after {recorded} of {planned} ticks: {why}")));
    }
    Ok(Outcome { ticks: recorded, planned, interrupted, wall_s, processes, summary })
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
fn profile_json(f: &Formation, profiles: &[Profile]) -> Value {
    type Group = (usize, Profile, std::collections::BTreeSet<Option<u32>>);
    let mut groups: std::collections::BTreeMap<String, Group> = Default::default();
    for p in profiles {
        let key = if let Some(id) = p.node.strip_prefix("agent-").and_then(|s| s.parse::<u32>().ok()) {
            let layer = f.index.get(&id).map(|&i| f.layer[i]).unwrap_or(0);
            format!("agents_layer_{layer}")
        } else {
            p.node.clone()
        };
        let e = groups.entry(key).or_default();
        e.0 += 1;
        e.1.wakeups += p.wakeups;
        e.1.ticks = e.1.ticks.max(p.ticks);
        e.1.wait_ns += p.wait_ns;
        e.1.compute_ns += p.compute_ns;
        e.1.cpu_ns += p.cpu_ns;
        e.1.stale += p.stale;
        e.1.skipped += p.skipped;
        e.2.insert(p.fifo_priority);
    }
    let m: serde_json::Map<String, Value> = groups
        .into_iter()
        .map(|(k, (n, p, prio))| {
            let ticks = p.ticks.max(1) as f64;
            (
                k,
                json!({
                    "nodes": n,
                    "ticks": p.ticks,
                    "wakeups": p.wakeups,
                    "wakeups_per_tick_per_node": p.wakeups as f64 / ticks / n as f64,
                    "cpu_s": p.cpu_ns as f64 * 1e-9,
                    "cpu_us_per_tick_per_node": p.cpu_ns as f64 * 1e-3 / ticks / n as f64,
                    "compute_us_per_tick_per_node": p.compute_ns as f64 * 1e-3 / ticks / n as f64,
                    "wait_s": p.wait_ns as f64 * 1e-9,
                    "stale": p.stale,
                    "skipped": p.skipped,
                    "fifo_priority": prio,
                }),
            )
        })
        .collect();
    Value::Object(m)
}

/// Adds the in-run probe's one-way latencies (if it ran) as `latency_us.raw_hop`.
fn with_raw_hop(mut latency: Value, profiles: &[Profile]) -> Value {
    let Some(ns) = profiles.iter().find(|p| p.node == "probe").and_then(|p| p.extra.get("raw_hop_ns")) else {
        return latency;
    };
    let mut h = crate::latency::ns_histogram();
    for v in ns.as_array().into_iter().flatten().filter_map(Value::as_u64) {
        let _ = h.record(v.max(1));
    }
    if let Value::Object(m) = &mut latency {
        m.insert("raw_hop".into(), crate::latency::us_json(&h));
    }
    latency
}
