//! Supervision of a run's nodes (issue 5): inject the scheduled kills, detect deaths, tell the
//! survivors, clean up after the dead with iceoryx2's own dead-node cleanup, restart what the
//! policy restarts, and keep the record every fault gets in `summary.json`.
//!
//! # Detection design
//! One supervisor, not N watchers: the broker reaps its children (`waitpid`, a syscall per
//! child, polled every [`POLL`]) and confirms each death with iceoryx2's `Node::list`
//! (`NodeState::Dead`, the node's liveness lock released by the kernel). Listing costs
//! ≈ 12 ms for 68 nodes (`docs/iceoryx2.md`), so it runs only when a child died — O(1) work
//! per death instead of N agents polling an O(N) listing. The survivors learn it from one
//! control message (`AGENT_DEAD` / `PLANNER_DEAD`), which wakes every node once. Realtime
//! nodes also have their input deadline, which fires first for the dead node's followers.
//!
//! Then `try_remove_stale_resources` on the dead node's view frees its ports, so a
//! replacement can open the same services (restart policy; always for the planner).

use super::nodes::LaunchError;
use super::nodes::{Fleet, Mode};
use super::services::{ServiceError, Services};
use crate::output::summary::{
    BrokerDetection, Detection, DetectionStats, FaultRecord, FaultTarget, FaultTracking, FaultWindow,
};
use iceoryx2::node::{DeadNodeView, NodeView};
use iceoryx2::prelude::*;
use mlcd_agents::ipc::{Profile, Svc, Transport};
use mlcd_agents::planner::Resume;
use mlcd_agents::{NodeKind, RunSpec, Topology};
use mlcd_common::faults::StopSpec;
use mlcd_common::faults::{FaultPolicy, Kill};
use mlcd_common::formation::Formation;
use mlcd_common::naming::NamingError;
use mlcd_common::telemetry::TickRecord;
use mlcd_common::wire::{control, monotonic_ns, ControlMsg, PlanMsg};
use serde_json::Value;
use std::time::{Duration, Instant};

/// How often the supervisor reaps children.
pub const POLL: Duration = Duration::from_millis(2);

/// At most one `Node::list` this often while deaths await confirmation (it costs ≈ 12 ms:
/// listing on every 2 ms poll kept the broker at 100 % CPU).
pub const LIST_EVERY: Duration = Duration::from_millis(20);

/// A reaped node that iceoryx2 still does not list after this long never had an iceoryx2
/// node (it was killed while starting).
pub const NO_NODE_GRACE: Duration = Duration::from_millis(200);

/// Lockstep: no tick for this long (wall clock) with a stopped node → that node is hung.
pub const HANG_TIMEOUT: Duration = Duration::from_secs(5);

/// A replacement must open its ports, a death be confirmed, within this long.
pub const READY_TIMEOUT: Duration = Duration::from_secs(60);

/// No tick for this long and no hung node to blame: the run fails, saying what it waits for.
pub const STALL_TIMEOUT: Duration = Duration::from_secs(90);

/// Why handling a fault failed; the run then stops with this message (`fault handling: …`).
#[derive(Debug, thiserror::Error)]
pub enum FaultHandlingError {
    /// A control message or a thread-mode wake-up could not be sent.
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// A replacement could not be started.
    #[error(transparent)]
    Respawn(#[from] LaunchError),
    /// The run's iceoryx2 config could not be read to list its nodes.
    #[error(transparent)]
    Config(#[from] NamingError),
    /// The planner died before it published a tick: there is nothing to resume from.
    #[error("the planner died before publishing a tick")]
    NoPlan,
    /// The planner's resume file could not be written.
    #[error("write the planner resume file: {0}")]
    Resume(std::io::Error),
    /// The applied notices could not be read.
    #[error(transparent)]
    Notice(#[from] super::notice::NoticeError),
}

/// What the supervisor works with during a run: its formation, its spec, its services.
pub struct RunContext<'a, S: Transport = Svc> {
    /// The formation.
    pub f: &'a Formation,
    /// The run's spec (namespace, limits).
    pub spec: &'a RunSpec,
    /// The broker's ports.
    pub svc: &'a Services<S>,
}

/// The last tick the broker recorded and its simulated time `t = tick / rate`.
#[derive(Debug, Clone, Copy)]
pub struct Recorded {
    /// The tick.
    pub tick: u64,
    /// Its simulated time (s).
    pub t: f64,
}

/// What a replacement planner resumes from ([`Resume`]).
#[derive(Debug, Clone, Copy)]
pub struct PlannerState<'a> {
    /// The planner's last plan.
    pub last_plan: Option<&'a PlanMsg>,
    /// The last tick the broker acknowledged.
    pub acked: Option<u64>,
    /// The run's start (monotonic ns).
    pub start_ns: u64,
}

impl PlannerState<'_> {
    /// Writes the planner's resume file: its last tick, α and α_QP, so its replacement goes on
    /// where it stopped.
    fn write_resume(&self, spec: &RunSpec) -> Result<(), FaultHandlingError> {
        let Some(p) = self.last_plan else { return Err(FaultHandlingError::NoPlan) };
        let resume = Resume {
            last: p.tick,
            alpha: p.alpha().to_vec(),
            alpha_qp: p.alpha_qp().to_vec(),
            start_ns: self.start_ns,
            acked: self.acked,
        };
        resume.write(&Resume::file(&spec.namespace)).map_err(FaultHandlingError::Resume)
    }
}

/// The dead nodes one `Node::list` found, by name, and what listing cost (ms).
struct DeadList {
    views: Vec<(String, NodeState<Svc>)>,
    ms: f64,
}

/// A death confirmed: fault index, the dead node's iceoryx2 view to clean (none in thread
/// mode or when it never had a node), what confirmed it, and the listing's cost (ms).
struct Death {
    idx: usize,
    view: Option<DeadNodeView<Svc>>,
    confirmed_by: &'static str,
    list_ms: f64,
}

/// What handling a death left to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Handled {
    /// Go on with the next death.
    Done,
    /// Physics died: the run is over, nothing else is handled.
    WorldEnded,
}

/// One fault of a run.
#[derive(Debug, Clone)]
pub struct FaultRec {
    /// The node.
    pub target: NodeKind,
    /// "kill" (injected), "crash" (died on its own by a signal), "stop" (injected hang:
    /// SIGSTOP … SIGCONT) or "hang" (a node without progress: killed by the lockstep
    /// watchdog, or declared dead in realtime).
    pub kind: &'static str,
    /// Recorded tick at injection (the swarm runs up to the lockstep window ahead).
    pub tick: u64,
    /// Sim time of that tick.
    pub injected_at: f64,
    /// When SIGKILL was sent (or the death was noticed, for a crash).
    pub kill_ns: u64,
    /// When `Node::list` confirmed it dead.
    pub detected_ns: Option<u64>,
    /// Cost of that `Node::list` (ms).
    pub node_list_ms: f64,
    /// What confirmed the death: "iceoryx2" (`Node::list`, process mode) or "kill switch"
    /// (the thread reported its crash, thread mode); a node on another host (issue 15):
    /// "iceoryx2 on its host", "waitpid on its host" (killed before it had an iceoryx2 node)
    /// or "host lost" (its daemon's liveliness token went away).
    pub confirmed_by: &'static str,
    /// Cost of `try_remove_stale_resources` (ms).
    pub cleanup_ms: f64,
    /// When the control notice went out.
    pub notice_ns: Option<u64>,
    /// When a replacement was spawned.
    pub respawn_ns: Option<u64>,
    /// When the replacement had opened every port.
    pub ready_ns: Option<u64>,
    /// The last notice sent before the replacement started: it never saw those, so it need
    /// not answer them ([`super::notice`]).
    pub ready_seq: u64,
    /// First tick recorded with the replacement's output, and when.
    pub recovered: Option<(u64, f64, u64)>,
    /// Dense agents downstream of the fault (the target and its transitive followers).
    pub downstream: Vec<bool>,
    /// Post-fault max tracking error over every vehicle and over those not downstream.
    pub err_max: f64,
    /// See `err_max`.
    pub err_max_others: f64,
    /// Post-fault min distance between two vehicles.
    pub min_distance: f64,
    /// What became of the fault when it did not go the plain way (`None`: carried out,
    /// detected, handled). See docs/faults.md, "Harness guarantees".
    pub outcome: Option<String>,
    /// The fault had no effect (a kill of a target already dead for good): it does not end
    /// the window of the fault before it.
    pub no_effect: bool,
    /// A stop: how long (wall-clock s), and when it was continued (SIGCONT).
    pub stop_s: Option<f64>,
    /// See `stop_s`.
    pub resumed_ns: Option<u64>,
}

impl FaultRec {
    /// A fault of `target` at tick `tick` (sim time `t`), killed at `kill_ns`; nothing observed yet.
    fn new(target: NodeKind, kind: &'static str, tick: u64, t: f64, kill_ns: u64, downstream: Vec<bool>) -> Self {
        FaultRec {
            target,
            kind,
            tick,
            injected_at: t,
            kill_ns,
            detected_ns: None,
            node_list_ms: 0.0,
            confirmed_by: "",
            cleanup_ms: 0.0,
            notice_ns: None,
            respawn_ns: None,
            ready_ns: None,
            ready_seq: 0,
            recovered: None,
            downstream,
            err_max: 0.0,
            err_max_others: 0.0,
            min_distance: f64::INFINITY,
            outcome: None,
            no_effect: false,
            stop_s: None,
            resumed_ns: None,
        }
    }

    /// Whether a reaped death can be this fault's (an injected kill not yet detected).
    fn awaits_death(&self, kind: NodeKind) -> bool {
        self.target == kind && self.pending()
    }

    /// A death injected or reaped but not yet confirmed (a stop, or a kill that found its
    /// target already dead, never is: nothing will confirm them).
    pub fn pending(&self) -> bool {
        self.detected_ns.is_none() && !self.no_effect && self.kind != "stop"
    }
}

/// The supervisor of one run.
pub struct Supervisor {
    /// The policy of the run.
    pub policy: FaultPolicy,
    kills: Vec<Kill>,
    next_kill: usize,
    /// Every fault so far.
    pub faults: Vec<FaultRec>,
    /// Deaths reaped but not yet confirmed by `Node::list` (index into `faults`, when reaped).
    unconfirmed: Vec<(usize, Instant)>,
    /// When `Node::list` last ran (it costs ≈ 12 ms: at most every [`LIST_EVERY`]).
    last_list: Option<Instant>,
    /// The injected hangs, in time order, and the next one due.
    stops: Vec<StopSpec>,
    next_stop: usize,
    /// Stops in progress: (agent, wall-clock end, index into `faults`).
    stopped: Vec<(NodeKind, Instant, usize)>,
    /// Realtime: dense agents declared hung (index into `faults`), until they catch up.
    hung: Vec<Option<usize>>,
    /// Replacements not yet ready (index into `faults`).
    awaiting: Vec<usize>,
    /// Agents dead and not restarted (dense).
    pub dead: Vec<bool>,
    /// Nodes that should be connected now.
    pub expected: usize,
    /// Physics died: the world ended.
    pub world_ended: bool,
    /// The planner is dead and not yet replaced (realtime: the broker holds α like the leaders).
    pub planner_down: bool,
    followers: Vec<Vec<usize>>,
    /// The exact fault harness (issue 10.1, [`super::notice`]): in lockstep, the planner
    /// rate; a kill at T then takes effect at the first tick k with t_k ≥ T.
    pub exact: Option<f64>,
    /// The sequence number of the last fault notice issued (sent, or waiting in `outbox`).
    pub notice_seq: u64,
    /// What every node has applied, from the applied topic.
    pub applied: super::notice::Applied,
    /// Control messages issued and not yet sent: at most [`super::notice::in_flight`] notices
    /// go beyond the newest one every live node has applied ([`Supervisor::flush_notices`]).
    pub outbox: super::notice::Outbox,
    /// The clock has not started yet ([`Supervisor::inject_before_start`] until
    /// [`Supervisor::start_clock`]): a restarted node is started afresh, without notices.
    before_start: bool,
}

impl Supervisor {
    /// For a run of `expected` nodes.
    pub fn new(f: &Formation, policy: FaultPolicy, kills: Vec<Kill>, stops: Vec<StopSpec>, expected: usize) -> Self {
        let topo = Topology::new(f);
        Self {
            policy,
            kills,
            next_kill: 0,
            faults: Vec::new(),
            unconfirmed: Vec::new(),
            last_list: None,
            stops,
            next_stop: 0,
            stopped: Vec::new(),
            hung: vec![None; f.len()],
            awaiting: Vec::new(),
            dead: vec![false; f.len()],
            expected,
            world_ended: false,
            planner_down: false,
            followers: topo.followers,
            exact: None,
            notice_seq: 0,
            applied: super::notice::Applied::default(),
            outbox: super::notice::Outbox::default(),
            before_start: false,
        }
    }

    fn downstream(&self, f: &Formation, target: NodeKind) -> Vec<bool> {
        let mut d = vec![false; f.len()];
        match target {
            NodeKind::Agent(id) => {
                let Some(&i) = f.index.get(&id) else { return d };
                let mut stack = vec![i];
                while let Some(j) = stack.pop() {
                    if !d[j] {
                        d[j] = true;
                        stack.extend(&self.followers[j]);
                    }
                }
            }
            NodeKind::Planner | NodeKind::Physics => d.iter_mut().for_each(|x| *x = true),
            NodeKind::Probe => {}
        }
        d
    }

    /// Whether a fault (kill or stop) at sim time `at` is due now that tick `tick` (time `t`)
    /// is recorded, and the (tick, time) it is recorded at. Exact (lockstep): a fault of
    /// effective tick k goes once tick k − 1 is recorded, the acks having been held so that
    /// nothing of tick k exists yet (`notice::ack_bound`); otherwise at the first recorded
    /// tick at or after `at`.
    fn due(&self, at: f64, tick: u64, t: f64) -> Option<(u64, f64)> {
        match self.exact {
            Some(rate) => {
                let k = super::notice::effective_tick(at, rate);
                (k <= tick + 1).then(|| {
                    let k = k.max(tick + 1);
                    (k, k as f64 / rate)
                })
            }
            None => (at <= t + 1e-9).then_some((tick, t)),
        }
    }

    /// Kills at t = 0 (`--kill N@0`, `--kill planner@0`), carried out before the clock starts
    /// (issue 15, hostedge; every policy and the planner since session 9): the victim dies
    /// before it published anything, and the clock starts once the death is handled, so in
    /// lockstep the kill is tick-exact — the same bytes every run, on one host and across
    /// hosts; before, it landed somewhere in the first lockstep window, which the broker
    /// cannot hold back. What the death becomes depends on whether its node is restarted:
    ///
    /// - not restarted (an agent under `bypass`, `hold`, `reweight`): its notice
    ///   (`AGENT_DEAD` for tick 0) reaches every node before `START`. Physics ghosts its
    ///   vehicle from its reference jet (`mlcd_common::faults::Reference`), and so does a
    ///   `hold`/`reweight` follower its ghost (it has no last jet to start from);
    /// - restarted (the planner always, an agent under `restart`): the replacement is started
    ///   afresh — as at the run's start, no rejoin, no resume file — and the clock starts once
    ///   it is ready. No node is told (there is nothing to hold or resume: nothing was
    ///   published), so every output is bit-identical to the fault-free run. Announcing the
    ///   death and the rejoin instead made followers and physics race the replacement's
    ///   first jets against their ghosts (1 run in 4 differed). A node on another host keeps
    ///   the old rule (the first tick the broker can reach): its daemon restarts it as a
    ///   rejoining node.
    ///
    /// Physics at 0 keeps the old rule too: its death ends the world either way. Returns
    /// whether it killed anything: the caller then runs [`Supervisor::check`] until
    /// [`Supervisor::unsettled`] is `None` and calls [`Supervisor::start_clock`] before it
    /// starts the clock.
    pub fn inject_before_start<S: Transport>(
        &mut self,
        cx: &RunContext<S>,
        fleet: &mut Fleet,
    ) -> Result<bool, FaultHandlingError> {
        let mut any = false;
        let restart = self.policy == FaultPolicy::Restart;
        self.before_start = true;
        while let Some(k) = self.kills.get(self.next_kill).copied().filter(|k| k.at <= 0.0 && !k.physics) {
            let restarted = match k.agent {
                Some(id) => restart.then_some(NodeKind::Agent(id)),
                None => Some(NodeKind::Planner),
            };
            if restarted.is_some_and(|t| fleet.is_remote(t)) {
                break;
            }
            self.next_kill += 1;
            any |= self.kill_now(cx, fleet, k, 0, 0.0)?;
        }
        Ok(any)
    }

    /// The clock starts now: from here on a death is announced and a replacement rejoins.
    pub fn start_clock(&mut self) {
        self.before_start = false;
    }

    /// What the clock still waits for before it may start after
    /// [`Supervisor::inject_before_start`], or `None`: every injected death confirmed, its
    /// replacement (restart policy) ready, every notice sent *and applied* by every live node
    /// (planner, physics, every agent not dead; remote ones answer through the gateway).
    /// Applied means a node has switched to the notice's rule and opened its new
    /// subscriptions (a bypassing orphan of a dead primary leader: the plan), so tick 0,
    /// published after `START`, reaches them; the deaths and rejoins are then all at tick 0.
    /// Starting the clock once the notice was merely *sent* let a bypassing follower open its
    /// plan subscription after the planner's first ticks, 1 run in 10–100 (session 9's
    /// "known race"; iceoryx2 delivers nothing published before a subscriber connected).
    /// Errors when a live node has not answered within [`super::notice::APPLIED_TIMEOUT`].
    pub fn unsettled<S: Transport>(&mut self, cx: &RunContext<S>) -> Result<Option<String>, FaultHandlingError> {
        Ok(super::notice::unsettled(cx.f, self, cx.svc)?)
    }

    /// Kills `k`'s target now, recorded at tick `tick` (time `t`); false when it was dead already.
    fn kill_now<S: Transport>(
        &mut self,
        cx: &RunContext<S>,
        fleet: &mut Fleet,
        k: Kill,
        tick: u64,
        t: f64,
    ) -> Result<bool, FaultHandlingError> {
        let target = match (k.agent, k.physics) {
            (Some(id), _) => NodeKind::Agent(id),
            (None, true) => NodeKind::Physics,
            (None, false) => NodeKind::Planner,
        };
        let kill_ns = monotonic_ns();
        if !fleet.kill(target) {
            return Ok(false); // already dead (chaos drew a dead agent): nothing to kill
        }
        if fleet.mode() == Mode::Thread {
            cx.svc.wake(cx.f, target)?;
        }
        self.faults.push(FaultRec::new(target, "kill", tick, t, kill_ns, self.downstream(cx.f, target)));
        Ok(true)
    }

    /// Injects the kills due at sim time `t` (just recorded tick `tick`). Thread mode: the
    /// target's kill switch, and a wake-up so that it dies now ([`Services::wake`]).
    pub fn inject<S: Transport>(
        &mut self,
        cx: &RunContext<S>,
        fleet: &mut Fleet,
        at: Recorded,
    ) -> Result<(), FaultHandlingError> {
        let (tick, t) = (at.tick, at.t);
        while let Some((tick, t)) = self.kills.get(self.next_kill).and_then(|k| self.due(k.at, tick, t)) {
            let k = self.kills[self.next_kill];
            self.next_kill += 1;
            self.kill_now(cx, fleet, k, tick, t)?;
        }
        Ok(())
    }

    /// Reaps deaths, confirms them with `Node::list`, notifies, cleans, restarts; completes
    /// restarts whose replacement is ready. `at`: the last recorded tick.
    pub fn check<S: Transport>(
        &mut self,
        cx: &RunContext<S>,
        fleet: &mut Fleet,
        at: Recorded,
        planner: PlannerState,
    ) -> Result<(), FaultHandlingError> {
        self.flush_notices(cx)?;
        self.take_deaths(cx.f, fleet, at);
        self.end_stops(fleet);
        self.settle_deferred(fleet);
        let mut listing = self.list_dead(cx.spec, fleet)?;
        let mut still = Vec::new();
        for (idx, reaped) in std::mem::take(&mut self.unconfirmed) {
            let target = self.faults[idx].target;
            // Issue 15: a node on another host was confirmed dead (and cleaned) by its host.
            let remote = fleet.remote_death(target).map(|by| Death { idx, view: None, confirmed_by: by, list_ms: 0.0 });
            let Some(death) = remote.or_else(|| Self::confirm(idx, target, reaped, fleet.mode(), listing.as_mut()))
            else {
                still.push((idx, reaped));
                continue;
            };
            if self.handle_death(cx, fleet, at, &planner, death)? == Handled::WorldEnded {
                return Ok(());
            }
        }
        self.unconfirmed = still;
        self.complete_restarts(cx, at)
    }

    /// The deaths the fleet reaped since the last pass, each matched to the kill that awaits
    /// it or recorded as a crash, to be confirmed.
    fn take_deaths(&mut self, f: &Formation, fleet: &mut Fleet, at: Recorded) {
        for (kind, killed) in fleet.take_deaths() {
            let idx = self.faults.iter().position(|r| killed && r.awaits_death(kind));
            let idx = match idx {
                Some(i) => i,
                None => {
                    self.faults.push(FaultRec::new(
                        kind,
                        "crash",
                        at.tick,
                        at.t,
                        monotonic_ns(),
                        self.downstream(f, kind),
                    ));
                    self.faults.len() - 1
                }
            };
            self.unconfirmed.push((idx, Instant::now()));
            if let Some(k) = self.stopped.iter().position(|s| s.0 == kind) {
                self.stopped.remove(k); // a stopped node killed: its stop is over
            }
        }
    }

    /// Process mode: iceoryx2 must see the node dead (its liveness lock released by the
    /// kernel, which happens before the parent can reap it). One `Node::list` per pass, at
    /// most every [`LIST_EVERY`], and only while deaths await confirmation; `None` when this
    /// pass does not list. Thread mode never lists: iceoryx2 reports every node of this
    /// process alive, so the thread's kill switch, which reported the crash, is the
    /// confirmation.
    fn list_dead(&mut self, spec: &RunSpec, fleet: &Fleet) -> Result<Option<DeadList>, FaultHandlingError> {
        if fleet.mode() != Mode::Process
            || self.unconfirmed.is_empty()
            || self.last_list.is_some_and(|l| l.elapsed() < LIST_EVERY)
        {
            return Ok(None);
        }
        let t0 = monotonic_ns();
        let cfg = spec.namespace.config(&spec.limits)?;
        let mut views = Vec::new();
        let _ = Node::<Svc>::list(&cfg, |state| {
            if let NodeState::Dead(v) = &state {
                if let Some(d) = v.details().as_ref() {
                    views.push((d.name().as_str().to_string(), state));
                }
            }
            CallbackProgression::Continue
        });
        self.last_list = Some(Instant::now());
        Ok(Some(DeadList { views, ms: (monotonic_ns() - t0) as f64 * 1e-6 }))
    }

    /// Whether the death of fault `idx` (node `target`, reaped at `reaped`) is confirmed by
    /// this pass, and by what; `None` to look again on a later pass.
    fn confirm(
        idx: usize,
        target: NodeKind,
        reaped: Instant,
        mode: Mode,
        listing: Option<&mut DeadList>,
    ) -> Option<Death> {
        if mode == Mode::Thread {
            return Some(Death { idx, view: None, confirmed_by: "kill switch", list_ms: 0.0 });
        }
        let listing = listing?;
        let name = target.node_name();
        match listing.views.iter().position(|(n, _)| *n == name) {
            Some(i) => {
                let view = match listing.views.swap_remove(i).1 {
                    NodeState::Dead(v) => Some(v),
                    _ => None,
                };
                Some(Death { idx, view, confirmed_by: "iceoryx2", list_ms: listing.ms })
            }
            None if reaped.elapsed() < NO_NODE_GRACE => None, // not listed yet: look again
            // Reaped, and iceoryx2 lists no node of that name, dead or alive: the process was
            // killed before it created its iceoryx2 node (a kill during a restart). Nothing of
            // it to clean; go on with the death.
            None => {
                Some(Death { idx, view: None, confirmed_by: "waitpid (no iceoryx2 node yet)", list_ms: listing.ms })
            }
        }
    }

    /// A confirmed death: record it, tell the survivors (`AGENT_DEAD` / `PLANNER_DEAD`), clean
    /// up after it, and restart what the policy restarts (always the planner, from its resume
    /// file).
    fn handle_death<S: Transport>(
        &mut self,
        cx: &RunContext<S>,
        fleet: &mut Fleet,
        at: Recorded,
        planner: &PlannerState,
        death: Death,
    ) -> Result<Handled, FaultHandlingError> {
        let Death { idx, view, confirmed_by, list_ms } = death;
        let target = self.faults[idx].target;
        let t1 = monotonic_ns();
        let cleanup = move |fleet: &mut Fleet| match view {
            Some(v) => {
                let _ = v.try_remove_stale_resources();
            }
            None => fleet.release(target),
        };
        self.drop_replacements_of(target, idx);
        if let NodeKind::Agent(id) = target {
            if let Some(h) = cx.f.index.get(&id).and_then(|&d| self.hung.get_mut(d)) {
                *h = None;
            }
        }
        let r = &mut self.faults[idx];
        r.detected_ns = Some(t1);
        r.node_list_ms = list_ms;
        r.confirmed_by = confirmed_by;
        if target == NodeKind::Physics {
            self.world_ended = true;
            cleanup(fleet);
            return Ok(Handled::WorldEnded);
        }
        if target == NodeKind::Probe {
            cleanup(fleet); // a measurement node: nobody depends on it
            return Ok(Handled::Done);
        }
        let restart = target == NodeKind::Planner || self.policy == FaultPolicy::Restart;
        if restart && self.before_start {
            // Killed before the clock started, restarted before it starts: nothing was
            // published, nobody is told, the replacement starts afresh
            // ([`Supervisor::inject_before_start`]).
            r.outcome = Some("killed before the clock started: restarted afresh, nobody was told".into());
            let t2 = monotonic_ns();
            cleanup(fleet);
            r.cleanup_ms = (monotonic_ns() - t2) as f64 * 1e-6;
            self.expected -= 1;
            self.respawn(fleet, target, idx)?;
            return Ok(Handled::Done);
        }
        let (kind, id) = match target {
            NodeKind::Agent(id) => (control::AGENT_DEAD, id),
            _ => (control::PLANNER_DEAD, 0),
        };
        self.notice_seq += 1;
        let seq = self.notice_seq;
        self.outbox.push(Some(idx), ControlMsg { kind, target: id, tick: at.tick, ns: t1, seq });
        let t2 = monotonic_ns();
        cleanup(fleet);
        r.cleanup_ms = (monotonic_ns() - t2) as f64 * 1e-6;
        self.expected -= 1;
        if let NodeKind::Agent(id) = target {
            if let Some(&d) = cx.f.index.get(&id) {
                self.dead[d] = true;
            }
        } else {
            self.planner_down = true;
            planner.write_resume(cx.spec)?;
        }
        // The dead one no longer counts among those that must apply the notice.
        self.flush_notices(cx)?;
        if restart {
            self.respawn(fleet, target, idx)?;
        } else {
            self.settle_deferred(fleet);
        }
        Ok(Handled::Done)
    }

    /// A replacement of `target` that was not ready yet died with it: its restart is over,
    /// the restart of fault `idx` takes its place.
    fn drop_replacements_of(&mut self, target: NodeKind, idx: usize) {
        for a in std::mem::take(&mut self.awaiting) {
            if self.faults[a].target == target {
                self.faults[a].outcome =
                    Some(format!("its replacement was killed before it was ready (fault {idx} restarts it)"));
            } else {
                self.awaiting.push(a);
            }
        }
    }

    /// Starts the replacement of `target` (fault `idx`); a kill deferred on the dead target
    /// hits the replacement as it starts and is recorded so.
    fn respawn(&mut self, fleet: &mut Fleet, target: NodeKind, idx: usize) -> Result<(), FaultHandlingError> {
        // Before the clock: started afresh, as at the run's start (no rejoin).
        let hit = fleet.respawn(target, !self.before_start)?;
        self.faults[idx].respawn_ns = Some(monotonic_ns());
        self.expected += 1;
        self.awaiting.push(idx);
        if hit {
            // The deferred kill of a dead target: it hit this replacement as it started.
            let now = monotonic_ns();
            if let Some(q) =
                self.faults.iter_mut().enumerate().find(|(j, q)| *j != idx && q.awaits_death(target)).map(|x| x.1)
            {
                q.kill_ns = now;
                q.outcome =
                    Some("the target was dead when the kill was due: it hit the replacement as it started".into());
            }
        }
        Ok(())
    }

    /// Once every replacement has opened its ports: start it, tell everyone it is back
    /// (`AGENT_ALIVE`), and tell it who is still dead (`AGENT_DEAD`).
    fn complete_restarts<S: Transport>(&mut self, cx: &RunContext<S>, at: Recorded) -> Result<(), FaultHandlingError> {
        if self.awaiting.is_empty() || cx.svc.ready_nodes() < self.expected {
            return Ok(());
        }
        let (f, tick) = (cx.f, at.tick);
        let now = monotonic_ns();
        if self.before_start {
            // Started afresh before the clock: the run's own START starts them with the rest.
            for idx in std::mem::take(&mut self.awaiting) {
                self.faults[idx].ready_ns = Some(now);
                self.faults[idx].ready_seq = self.notice_seq;
            }
            return self.flush_notices(cx);
        }
        self.outbox.push(None, ControlMsg { kind: control::START, target: 0, tick, ns: now, seq: 0 });
        for idx in std::mem::take(&mut self.awaiting) {
            let r = &mut self.faults[idx];
            r.ready_ns = Some(now);
            r.ready_seq = self.notice_seq;
            if let NodeKind::Agent(id) = r.target {
                if let Some(&d) = f.index.get(&id) {
                    self.dead[d] = false;
                }
                self.notice_seq += 1;
                let seq = self.notice_seq;
                self.outbox.push(None, ControlMsg { kind: control::AGENT_ALIVE, target: id, tick, ns: now, seq });
            }
        }
        for d in (0..self.dead.len()).filter(|&d| self.dead[d]) {
            self.notice_seq += 1;
            let seq = self.notice_seq;
            self.outbox.push(None, ControlMsg { kind: control::AGENT_DEAD, target: f.ids[d], tick, ns: now, seq });
        }
        self.flush_notices(cx)
    }

    /// Sends the control messages of the outbox that may go now (module `notice`): a notice
    /// s once every live node has applied s − [`super::notice::in_flight`], so no node's
    /// control buffer (`limits.buffer` messages) overflows in a burst of deaths.
    pub fn flush_notices<S: Transport>(&mut self, cx: &RunContext<S>) -> Result<(), FaultHandlingError> {
        if self.outbox.is_empty() {
            return Ok(());
        }
        self.applied.drain(cx.svc)?;
        let applied = self.applied.applied_by_all(&super::notice::live_nodes(cx.f, self));
        let limit = super::notice::in_flight(cx.spec.limits.buffer);
        while let Some((fault, m)) = self.outbox.next(applied, limit) {
            cx.svc.send_control(m)?;
            if let Some(r) = fault.and_then(|i| self.faults.get_mut(i)) {
                r.notice_ns = Some(monotonic_ns());
            }
        }
        Ok(())
    }

    /// The effective tick of the next kill not yet injected (exact harness only).
    pub fn next_kill_tick(&self) -> Option<u64> {
        let rate = self.exact?;
        let kill = self.kills.get(self.next_kill).map(|k| super::notice::effective_tick(k.at, rate));
        // A stop is held to its tick the same way: the node is stopped before producing it.
        let stop = self.stops.get(self.next_stop).map(|st| super::notice::effective_tick(st.at, rate));
        match (kill, stop) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Whether a replacement is starting (lockstep holds its clock meanwhile).
    pub fn restarting(&self) -> bool {
        !self.awaiting.is_empty()
    }

    /// Whether a death is being handled: reaped and not yet confirmed, or its replacement not
    /// yet ready (the exact protocol then holds every ack, [`super::notice::ack_bound`]).
    pub fn busy(&self) -> bool {
        !self.unconfirmed.is_empty() || !self.awaiting.is_empty()
    }

    /// Kills deferred on targets that stay dead (no restart comes): recorded as kills of a
    /// dead target, with no effect.
    fn settle_deferred(&mut self, fleet: &mut Fleet) {
        let pending: Vec<NodeKind> = fleet.deferred().to_vec();
        for kind in pending {
            let dead_for_good = match kind {
                NodeKind::Agent(_) => {
                    self.policy != FaultPolicy::Restart
                        && self.faults.iter().any(|r| r.target == kind && r.detected_ns.is_some())
                        && !self.unconfirmed.iter().any(|(i, _)| self.faults[*i].target == kind)
                }
                NodeKind::Physics => self.world_ended,
                NodeKind::Planner | NodeKind::Probe => false,
            };
            if !dead_for_good {
                continue;
            }
            let n = fleet.cancel_deferred(kind);
            let mut left = n;
            for r in self.faults.iter_mut().filter(|r| r.awaits_death(kind)) {
                if left == 0 {
                    break;
                }
                left -= 1;
                r.no_effect = true;
                r.outcome = Some("no effect: the target was already dead (and is not restarted)".into());
            }
        }
    }

    /// Injects the stops (hangs) due at sim time `t` (just recorded tick `tick`): SIGSTOP, or
    /// in thread mode a pause of the node's thread, rung so that it starts now.
    pub fn inject_stops<S: Transport>(
        &mut self,
        cx: &RunContext<S>,
        fleet: &mut Fleet,
        at: Recorded,
    ) -> Result<(), FaultHandlingError> {
        let (f, svc, tick, t) = (cx.f, cx.svc, at.tick, at.t);
        // The node stops before producing the stop's tick, exactly as a kill (`due`).
        while let Some((tick, t)) = self.stops.get(self.next_stop).and_then(|st| self.due(st.at, tick, t)) {
            let st = self.stops[self.next_stop];
            self.next_stop += 1;
            let target = NodeKind::Agent(st.agent);
            let until = Instant::now() + Duration::from_secs_f64(st.for_s);
            let ns = monotonic_ns();
            let mut r = FaultRec::new(target, "stop", tick, t, ns, self.downstream(f, target));
            r.stop_s = Some(st.for_s);
            if !fleet.stop(target, until) {
                r.no_effect = true;
                r.outcome = Some("no effect: the target was not running".into());
                self.faults.push(r);
                continue;
            }
            if fleet.mode() == Mode::Thread {
                svc.wake(f, target)?;
            }
            self.faults.push(r);
            self.stopped.push((target, until, self.faults.len() - 1));
        }
        Ok(())
    }

    /// Continues (SIGCONT) the stops whose time is up.
    fn end_stops(&mut self, fleet: &mut Fleet) {
        let now = Instant::now();
        for (kind, until, idx) in std::mem::take(&mut self.stopped) {
            if now >= until {
                fleet.cont(kind);
                self.faults[idx].resumed_ns = Some(monotonic_ns());
            } else {
                self.stopped.push((kind, until, idx));
            }
        }
    }

    /// The watchdog, run every 100 ms with the wall-clock time since the last recorded tick.
    /// It never spins and never waits forever:
    /// - a replacement not ready within [`READY_TIMEOUT`] fails the run, naming it;
    /// - lockstep, no tick for [`HANG_TIMEOUT`]: every stopped node (process state `T`, or a
    ///   paused thread) is hung — it is killed and recorded as a `hang`, and the fault policy
    ///   takes over from there;
    /// - no tick for [`STALL_TIMEOUT`] otherwise: the run fails with what it waits for.
    ///
    /// Returns the failure, if any.
    pub fn watchdog<S: Transport>(
        &mut self,
        cx: &RunContext<S>,
        fleet: &mut Fleet,
        lockstep: bool,
        since: Duration,
        at: Recorded,
        last_plan: Option<u64>,
    ) -> Result<Option<String>, FaultHandlingError> {
        let (f, svc, tick, t) = (cx.f, cx.svc, at.tick, at.t);
        let now = monotonic_ns();
        for &a in &self.awaiting {
            let r = &self.faults[a];
            if let Some(sp) = r.respawn_ns.filter(|&sp| now.saturating_sub(sp) > READY_TIMEOUT.as_nanos() as u64) {
                return Ok(Some(format!(
                    "the replacement of {} has not opened its ports {:.0} s after it was started",
                    r.target.node_name(),
                    (now - sp) as f64 * 1e-9
                )));
            }
        }
        if let Some((i, _)) = self.unconfirmed.iter().find(|(_, at)| at.elapsed() > READY_TIMEOUT) {
            return Ok(Some(format!(
                "the death of {} was not confirmed within {} s",
                self.faults[*i].target.node_name(),
                READY_TIMEOUT.as_secs()
            )));
        }
        if lockstep && since >= HANG_TIMEOUT {
            let hung = fleet.stopped();
            for kind in hung {
                eprintln!(
                    "mlcd: no tick for {:.1} s, waiting for tick {tick}: {} is stopped; killed as hung",
                    since.as_secs_f64(),
                    kind.node_name()
                );
                let ns = monotonic_ns();
                if !fleet.kill(kind) {
                    continue;
                }
                if fleet.mode() == Mode::Thread {
                    svc.wake(f, kind)?;
                }
                let mut r = FaultRec::new(kind, "hang", tick, t, ns, self.downstream(f, kind));
                r.outcome = Some(format!("no progress for {:.1} s (lockstep watchdog): killed", since.as_secs_f64()));
                self.faults.push(r);
                let n = self.faults.len() - 1;
                for &(k, _, idx) in &self.stopped {
                    if k == kind {
                        self.faults[idx].outcome = Some(format!("hung: the watchdog killed it (fault {n})"));
                    }
                }
            }
        }
        if since >= STALL_TIMEOUT {
            let waiting = if self.restarting() {
                let names: Vec<String> = self.awaiting.iter().map(|&a| self.faults[a].target.node_name()).collect();
                format!("the restart of {}", names.join(", "))
            } else if last_plan.is_none_or(|p| p < tick) {
                format!("the planner (its last plan is of tick {last_plan:?})")
            } else {
                "physics or an agent (the planner published tick {tick}; no telemetry came)"
                    .replace("{tick}", &tick.to_string())
            };
            return Ok(Some(format!(
                "no tick recorded for {} s (stuck at tick {tick}, waiting for {waiting})",
                STALL_TIMEOUT.as_secs()
            )));
        }
        Ok(None)
    }

    /// Realtime: per recorded tick, the agents whose newest jet is `lag` ticks or more behind
    /// the record and `min_age_ns` older (wall clock, publish times) than the freshest jet of
    /// the tick are declared hung — the same `AGENT_DEAD` notice as a death,
    /// so their followers apply the fault policy and physics stops waiting for them — and a
    /// hung agent whose jets are current again (its tick within one of the record's) rejoins
    /// like a restarted one (`AGENT_ALIVE`; followers recognise its stale samples by tick).
    pub fn watch_jets<S: Transport>(
        &mut self,
        f: &Formation,
        svc: &Services<S>,
        rec: &TickRecord,
        pubs: &[(u64, u64)],
        lag: u64,
        min_age_ns: u64,
    ) -> Result<(), FaultHandlingError> {
        let now = monotonic_ns();
        let freshest = pubs.iter().map(|p| p.1).max().unwrap_or(0);
        // Not judged: deaths being handled, restarts under way, and replacements that have not
        // published a current jet yet (their restart's `recovered` is still open).
        let busy: Vec<NodeKind> = self
            .unconfirmed
            .iter()
            .map(|(i, _)| self.faults[*i].target)
            .chain(self.awaiting.iter().map(|&i| self.faults[i].target))
            .chain(self.faults.iter().filter(|r| r.respawn_ns.is_some() && r.recovered.is_none()).map(|r| r.target))
            .collect();
        for i in 0..f.len().min(pubs.len()) {
            let (jt, pns) = pubs[i];
            let kind = NodeKind::Agent(f.ids[i]);
            match self.hung[i] {
                None if !self.dead[i]
                    && rec.k >= jt + lag
                    && freshest.saturating_sub(pns) >= min_age_ns
                    && !busy.contains(&kind) =>
                {
                    let idx = match self.stopped.iter().find(|s| s.0 == kind) {
                        Some(&(_, _, idx)) => idx,
                        None => {
                            let mut r = FaultRec::new(kind, "hang", rec.k, rec.t, pns, self.downstream(f, kind));
                            r.kill_ns = pns;
                            self.faults.push(r);
                            self.faults.len() - 1
                        }
                    };
                    svc.send_control(ControlMsg {
                        kind: control::AGENT_DEAD,
                        target: f.ids[i],
                        tick: rec.k,
                        ns: now,
                        seq: 0,
                    })?;
                    let r = &mut self.faults[idx];
                    r.detected_ns = Some(now);
                    r.confirmed_by = "telemetry (jet tick)";
                    r.notice_ns = Some(monotonic_ns());
                    self.dead[i] = true;
                    self.hung[i] = Some(idx);
                }
                Some(idx) if jt + 1 >= rec.k => {
                    svc.send_control(ControlMsg {
                        kind: control::AGENT_ALIVE,
                        target: f.ids[i],
                        tick: rec.k,
                        ns: now,
                        seq: 0,
                    })?;
                    self.dead[i] = false;
                    self.hung[i] = None;
                    self.faults[idx].recovered = Some((rec.k, rec.t, now));
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Per recorded tick: post-fault statistics and recovery of restarted nodes.
    /// `pubs[i]` = (jet tick, publish ns) of vehicle i's jet; `plan_origin_ns` of the tick.
    pub fn on_tick(&mut self, f: &Formation, rec: &TickRecord, pubs: &[(u64, u64)], plan_origin_ns: u64) {
        let now = monotonic_ns();
        let ends: Vec<Option<u64>> = (0..self.faults.len()).map(|n| self.window_end(n)).collect();
        for (r, end) in self.faults.iter_mut().zip(ends).filter(|(r, _)| rec.k >= r.tick) {
            // Each fault's figures cover its own window: from its tick until the next fault
            // with an effect at a later tick (faults of one tick share their window).
            if end.is_none_or(|e| rec.k < e) {
                for (i, v) in rec.vehicles.iter().enumerate().take(f.len()) {
                    r.err_max = r.err_max.max(v.err);
                    if !r.downstream[i] {
                        r.err_max_others = r.err_max_others.max(v.err);
                    }
                }
                r.min_distance = r.min_distance.min(rec.min_distance);
            }
            let (Some(sp), None) = (r.respawn_ns, r.recovered) else { continue };
            let back = match r.target {
                NodeKind::Agent(id) => f.index.get(&id).is_some_and(|&i| pubs[i].0 == rec.k && pubs[i].1 >= sp),
                _ => plan_origin_ns >= sp,
            };
            if back {
                r.recovered = Some((rec.k, rec.t, now));
                if r.target == NodeKind::Planner {
                    self.planner_down = false;
                }
            }
        }
    }

    /// The first tick after fault `n`'s window: the tick of the next fault with an effect
    /// recorded at a later tick; `None` (to the end of the run) when there is none.
    fn window_end(&self, n: usize) -> Option<u64> {
        let start = self.faults[n].tick;
        self.faults[n + 1..].iter().filter(|q| !q.no_effect && q.tick > start).map(|q| q.tick).min()
    }

    /// The `faults` array of `summary.json`: each fault with the detection by every node that
    /// acted on it (from the nodes' profiles: `extra.faults_seen`).
    pub fn records(&self, f: &Formation, profiles: &[Profile], rate_hz: f64) -> Vec<FaultRecord> {
        let mut out = Vec::new();
        for (n, r) in self.faults.iter().enumerate() {
            let agent = match r.target {
                NodeKind::Agent(id) => Some(id),
                _ => None,
            };
            let until =
                self.faults.get(n + 1..).and_then(|rest| rest.iter().find(|q| q.target == r.target).map(|q| q.kill_ns));
            let mut detected = Vec::new();
            let mut lat = Vec::new();
            for p in profiles {
                let Some(seen) = p.extra.get("faults_seen").and_then(Value::as_array) else { continue };
                for s in seen {
                    let tgt = s.get("target").and_then(Value::as_u64).map(|v| v as u32);
                    let ns = s.get("ns").and_then(Value::as_u64).unwrap_or(0);
                    if tgt != agent || ns < r.kill_ns || until.is_some_and(|u| ns >= u) {
                        continue;
                    }
                    let tick = s.get("tick").and_then(Value::as_u64).unwrap_or(0);
                    let ms = (ns - r.kill_ns) as f64 * 1e-6;
                    lat.push(ms);
                    detected.push(Detection {
                        node: p.node.clone(),
                        at: tick as f64 / rate_hz,
                        tick,
                        latency_ms: ms,
                        how: s.get("how").and_then(Value::as_str).map(str::to_string),
                    });
                    break;
                }
            }
            lat.sort_by(f64::total_cmp);
            let q = |x: f64| mlcd_common::stats::quantile_sorted(&lat, x);
            let ms = |a: Option<u64>| a.map(|a| a.saturating_sub(r.kill_ns) as f64 * 1e-6);
            let recovered_at = match r.recovered {
                Some((_, t, _)) => Some(t),
                None if r.respawn_ns.is_none() && !detected.is_empty() => {
                    detected.iter().map(|d| d.at).reduce(f64::max)
                }
                None => None,
            };
            let policy = match r.target {
                NodeKind::Planner => "restart (planner)",
                NodeKind::Physics => "none (the world ended)",
                NodeKind::Probe => "none (measurement probe)",
                NodeKind::Agent(_) => self.policy.name(),
            };
            out.push(FaultRecord {
                target: match r.target {
                    NodeKind::Agent(id) => FaultTarget::Agent(id),
                    NodeKind::Planner => FaultTarget::Node("planner".into()),
                    NodeKind::Physics => FaultTarget::Node("physics".into()),
                    NodeKind::Probe => FaultTarget::Node("probe".into()),
                },
                kind: r.kind.to_string(),
                injected_at: r.injected_at,
                injected_tick: r.tick,
                policy: policy.to_string(),
                broker: BrokerDetection {
                    detected_latency_ms: ms(r.detected_ns),
                    confirmed_by: r.confirmed_by.to_string(),
                    node_list_ms: if r.confirmed_by == "iceoryx2" { Some(r.node_list_ms) } else { None },
                    cleanup_ms: r.cleanup_ms,
                    notice_latency_ms: ms(r.notice_ns),
                },
                detected_at: detected,
                detection_latency_ms: DetectionStats {
                    p50: q(0.5),
                    p99: q(0.99),
                    max: lat.last().copied(),
                    count: lat.len(),
                },
                recovered_at,
                rejoin_s: r.recovered.map(|(_, _, ns)| ns.saturating_sub(r.kill_ns) as f64 * 1e-9),
                restart_ready_s: ms(r.ready_ns).map(|m| m * 1e-3),
                downstream: f.ids.iter().zip(&r.downstream).filter(|(_, d)| **d).map(|(id, _)| *id).collect(),
                outcome: r.outcome.clone(),
                stop_s: r.stop_s,
                resumed_latency_s: ms(r.resumed_ns).map(|m| m * 1e-3),
                window: FaultWindow { from_tick: r.tick, until_tick: self.window_end(n) },
                tracking_error: FaultTracking { max: r.err_max, max_not_downstream: r.err_max_others },
                min_distance: r.min_distance.is_finite().then_some(r.min_distance),
            });
        }
        out
    }
}
