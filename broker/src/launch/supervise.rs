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

use super::nodes::{Fleet, Mode};
use super::services::Services;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use mlcd_agents::ipc::{Profile, Svc};
use mlcd_agents::planner::Resume;
use mlcd_agents::{NodeKind, RunSpec, Topology};
use mlcd_common::faults::{FaultPolicy, Kill};
use mlcd_common::formation::Formation;
use mlcd_common::telemetry::TickRecord;
use mlcd_common::wire::{control, monotonic_ns, ControlMsg, PlanMsg};
use serde_json::{json, Value};
use std::time::Duration;

/// How often the supervisor reaps children.
pub const POLL: Duration = Duration::from_millis(2);

/// One fault of a run.
#[derive(Debug, Clone)]
pub struct FaultRec {
    /// The node.
    pub target: NodeKind,
    /// "kill" (injected) or "crash" (died on its own by a signal).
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
    /// (the thread reported its crash, thread mode).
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
        }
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
    /// Deaths reaped but not yet confirmed by `Node::list` (index into `faults`).
    unconfirmed: Vec<usize>,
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
    /// The sequence number of the last fault notice sent.
    pub notice_seq: u64,
}

impl Supervisor {
    /// For a run of `expected` nodes.
    pub fn new(f: &Formation, policy: FaultPolicy, kills: Vec<Kill>, expected: usize) -> Self {
        let topo = Topology::new(f);
        Self {
            policy,
            kills,
            next_kill: 0,
            faults: Vec::new(),
            unconfirmed: Vec::new(),
            awaiting: Vec::new(),
            dead: vec![false; f.len()],
            expected,
            world_ended: false,
            planner_down: false,
            followers: topo.followers,
            exact: None,
            notice_seq: 0,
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

    /// Injects the kills due at sim time `t` (just recorded tick `tick`). Thread mode: the
    /// target's kill switch, and a wake-up so that it dies now ([`Services::wake`]).
    pub fn inject(
        &mut self,
        f: &Formation,
        fleet: &mut Fleet,
        svc: &Services,
        tick: u64,
        t: f64,
    ) -> Result<(), String> {
        // Exact (lockstep): a kill of effective tick k goes once tick k − 1 is recorded, the
        // acks having been held so that nothing of tick k exists yet (`notice::ack_bound`).
        let due = |at: f64| match self.exact {
            Some(rate) => super::notice::effective_tick(at, rate) <= tick + 1,
            None => at <= t + 1e-9,
        };
        while self.next_kill < self.kills.len() && due(self.kills[self.next_kill].at) {
            let k = self.kills[self.next_kill];
            let (tick, t) = match self.exact {
                Some(rate) => {
                    let k = super::notice::effective_tick(k.at, rate).max(tick + 1);
                    (k, k as f64 / rate)
                }
                None => (tick, t),
            };
            self.next_kill += 1;
            let target = match (k.agent, k.physics) {
                (Some(id), _) => NodeKind::Agent(id),
                (None, true) => NodeKind::Physics,
                (None, false) => NodeKind::Planner,
            };
            let kill_ns = monotonic_ns();
            if !fleet.kill(target) {
                continue; // already dead (chaos drew a dead agent): nothing to kill
            }
            if fleet.mode() == Mode::Thread {
                svc.wake(f, target).map_err(|e| e.to_string())?;
            }
            self.faults.push(FaultRec::new(target, "kill", tick, t, kill_ns, self.downstream(f, target)));
        }
        Ok(())
    }

    /// Reaps deaths, confirms them with `Node::list`, notifies, cleans, restarts; completes
    /// restarts whose replacement is ready. `tick`/`t`: the last recorded tick.
    #[allow(clippy::too_many_arguments)]
    pub fn check(
        &mut self,
        f: &Formation,
        spec: &RunSpec,
        fleet: &mut Fleet,
        svc: &Services,
        last_plan: Option<&PlanMsg>,
        acked: Option<u64>,
        start_ns: u64,
        tick: u64,
        t: f64,
    ) -> Result<(), String> {
        for (kind, killed) in fleet.take_deaths() {
            let idx = self.faults.iter().position(|r| r.target == kind && r.detected_ns.is_none() && killed);
            let idx = match idx {
                Some(i) => i,
                None => {
                    self.faults.push(FaultRec::new(kind, "crash", tick, t, monotonic_ns(), self.downstream(f, kind)));
                    self.faults.len() - 1
                }
            };
            self.unconfirmed.push(idx);
        }
        let mut still = Vec::new();
        for idx in std::mem::take(&mut self.unconfirmed) {
            let target = self.faults[idx].target;
            let name = target.node_name();
            let t0 = monotonic_ns();
            // Process mode: iceoryx2 must see the node dead (its liveness lock released by
            // the kernel). Thread mode: iceoryx2 reports every node of this process alive, so
            // the thread's kill switch, which reported the crash, is the confirmation.
            let view = if fleet.mode() == Mode::Thread {
                None
            } else {
                let cfg = spec.namespace.config(&spec.limits).map_err(|e| e.to_string())?;
                let mut view = None;
                let _ = Node::<Svc>::list(&cfg, |state| {
                    if let NodeState::Dead(v) = state {
                        if v.details().as_ref().is_some_and(|d| d.name().as_str() == name) {
                            view = Some(v);
                            return CallbackProgression::Stop;
                        }
                    }
                    CallbackProgression::Continue
                });
                if view.is_none() {
                    still.push(idx); // the kernel has not released its lock yet: look again
                    continue;
                }
                view
            };
            let t1 = monotonic_ns();
            let cleanup = move |fleet: &mut Fleet| match view {
                Some(v) => {
                    let _ = v.try_remove_stale_resources();
                }
                None => fleet.release(target),
            };
            let r = &mut self.faults[idx];
            r.detected_ns = Some(t1);
            r.node_list_ms = (t1 - t0) as f64 * 1e-6;
            r.confirmed_by = if fleet.mode() == Mode::Thread { "kill switch" } else { "iceoryx2" };
            if target == NodeKind::Physics {
                self.world_ended = true;
                cleanup(fleet);
                return Ok(());
            }
            if target == NodeKind::Probe {
                cleanup(fleet); // a measurement node: nobody depends on it
                continue;
            }
            let (kind, id) = match target {
                NodeKind::Agent(id) => (control::AGENT_DEAD, id),
                _ => (control::PLANNER_DEAD, 0),
            };
            self.notice_seq += 1;
            let seq = self.notice_seq;
            svc.send_control(ControlMsg { kind, target: id, tick, ns: t1, seq }).map_err(|e| e.to_string())?;
            r.notice_ns = Some(monotonic_ns());
            let t2 = monotonic_ns();
            cleanup(fleet);
            r.cleanup_ms = (monotonic_ns() - t2) as f64 * 1e-6;
            self.expected -= 1;
            let restart = target == NodeKind::Planner || self.policy == FaultPolicy::Restart;
            if let NodeKind::Agent(id) = target {
                if let Some(&d) = f.index.get(&id) {
                    self.dead[d] = true;
                }
            } else {
                self.planner_down = true;
                let Some(p) = last_plan else { return Err("the planner died before publishing a tick".into()) };
                let resume = Resume {
                    last: p.tick,
                    alpha: p.alpha().to_vec(),
                    alpha_qp: p.alpha_qp().to_vec(),
                    start_ns,
                    acked,
                };
                resume
                    .write(&Resume::file(&spec.namespace))
                    .map_err(|e| format!("write the planner resume file: {e}"))?;
            }
            if restart {
                fleet.respawn(target).map_err(|e| e.to_string())?;
                r.respawn_ns = Some(monotonic_ns());
                self.expected += 1;
                self.awaiting.push(idx);
            }
        }
        self.unconfirmed = still;
        if !self.awaiting.is_empty() && svc.ready_nodes() >= self.expected {
            // Every replacement has opened its ports: start it, tell everyone it is back, and
            // tell it who is still dead.
            let now = monotonic_ns();
            svc.send_control(ControlMsg { kind: control::START, target: 0, tick, ns: now, seq: 0 })
                .map_err(|e| e.to_string())?;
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
                    svc.send_control(ControlMsg { kind: control::AGENT_ALIVE, target: id, tick, ns: now, seq })
                        .map_err(|e| e.to_string())?;
                }
            }
            for (d, _) in self.dead.iter().enumerate().filter(|(_, x)| **x) {
                self.notice_seq += 1;
                let seq = self.notice_seq;
                svc.send_control(ControlMsg { kind: control::AGENT_DEAD, target: f.ids[d], tick, ns: now, seq })
                    .map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    }

    /// The effective tick of the next kill not yet injected (exact harness only).
    pub fn next_kill_tick(&self) -> Option<u64> {
        let rate = self.exact?;
        self.kills.get(self.next_kill).map(|k| super::notice::effective_tick(k.at, rate))
    }

    /// Whether a replacement is starting (lockstep holds its clock meanwhile).
    pub fn restarting(&self) -> bool {
        !self.awaiting.is_empty()
    }

    /// Whether a death is being handled (the broker then polls more often).
    pub fn busy(&self) -> bool {
        !self.unconfirmed.is_empty() || !self.awaiting.is_empty()
    }

    /// Per recorded tick: post-fault statistics and recovery of restarted nodes.
    /// `pubs[i]` = (jet tick, publish ns) of vehicle i's jet; `plan_origin_ns` of the tick.
    pub fn on_tick(&mut self, f: &Formation, rec: &TickRecord, pubs: &[(u64, u64)], plan_origin_ns: u64) {
        let now = monotonic_ns();
        for r in self.faults.iter_mut().filter(|r| rec.k >= r.tick) {
            for (i, v) in rec.vehicles.iter().enumerate().take(f.len()) {
                r.err_max = r.err_max.max(v.err);
                if !r.downstream[i] {
                    r.err_max_others = r.err_max_others.max(v.err);
                }
            }
            r.min_distance = r.min_distance.min(rec.min_distance);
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

    /// The `faults` array of `summary.json`: each fault with the detection by every node that
    /// acted on it (from the nodes' profiles: `extra.faults_seen`).
    pub fn json(&self, f: &Formation, profiles: &[Profile], rate_hz: f64) -> Value {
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
                    detected.push(json!({
                        "node": p.node,
                        "at": tick as f64 / rate_hz,
                        "tick": tick,
                        "latency_ms": ms,
                        "how": s.get("how").cloned().unwrap_or(Value::Null),
                    }));
                    break;
                }
            }
            lat.sort_by(f64::total_cmp);
            let q = |x: f64| lat.get(((lat.len() as f64 - 1.0) * x).round() as usize).copied();
            let ms = |a: Option<u64>| a.map(|a| a.saturating_sub(r.kill_ns) as f64 * 1e-6);
            let recovered_at = match r.recovered {
                Some((_, t, _)) => Some(t),
                None if r.respawn_ns.is_none() && !detected.is_empty() => {
                    detected.iter().filter_map(|d| d.get("at").and_then(Value::as_f64)).reduce(f64::max)
                }
                None => None,
            };
            let policy = match r.target {
                NodeKind::Planner => "restart (planner)",
                NodeKind::Physics => "none (the world ended)",
                NodeKind::Probe => "none (measurement probe)",
                NodeKind::Agent(_) => self.policy.name(),
            };
            out.push(json!({
                "target": match r.target { NodeKind::Agent(id) => json!(id), NodeKind::Planner => json!("planner"), NodeKind::Physics => json!("physics"), NodeKind::Probe => json!("probe") },
                "kind": r.kind,
                "injected_at": r.injected_at,
                "injected_tick": r.tick,
                "policy": policy,
                "broker": {
                    "detected_latency_ms": ms(r.detected_ns),
                    "confirmed_by": r.confirmed_by,
                    "node_list_ms": if r.confirmed_by == "iceoryx2" { json!(r.node_list_ms) } else { Value::Null },
                    "cleanup_ms": r.cleanup_ms,
                    "notice_latency_ms": ms(r.notice_ns),
                },
                "detected_at": detected,
                "detection_latency_ms": { "p50": q(0.5), "p99": q(0.99), "max": lat.last(), "count": lat.len() },
                "recovered_at": recovered_at,
                "rejoin_s": r.recovered.map(|(_, _, ns)| ns.saturating_sub(r.kill_ns) as f64 * 1e-9),
                "restart_ready_s": ms(r.ready_ns).map(|m| m * 1e-3),
                "downstream": f.ids.iter().zip(&r.downstream).filter(|(_, d)| **d).map(|(id, _)| *id).collect::<Vec<_>>(),
                "tracking_error": { "max": r.err_max, "max_not_downstream": r.err_max_others },
                "min_distance": if r.min_distance.is_finite() { json!(r.min_distance) } else { Value::Null },
            }));
        }
        Value::Array(out)
    }
}
