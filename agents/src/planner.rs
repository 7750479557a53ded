//! The planner node: solves the QP each tick and publishes the α and s jets.
//!
//! lockstep: tick k is published once the broker has recorded tick k − window (flow
//! control, so that no subscriber queue can overflow and the run stays deterministic);
//! realtime: tick k is published at `start + k / rate` on the wall clock. The rules are the
//! pure [`PlannerStep`](crate::step::planner::PlannerStep); this is its iceoryx2 shell.

use crate::ipc::{self, events, Control, NodeError, Profile, StopFlag, Transport, WakeNotifier, Woke};
use crate::spec::{Clock, NodeKind, RunSpec, Topology};
use crate::step::choice;
use crate::step::planner::PlannerStep;
use iceoryx2::prelude::*;
use mlcd_common::formation::Formation;
use mlcd_common::jet::Jet1;
use mlcd_common::naming::topics;
use mlcd_common::naming::RunNamespace;
use mlcd_common::planner::Planner;
use mlcd_common::wire::{control, monotonic_ns, AckMsg, PlanMsg, MAX_PRIMARY};
use serde::{Deserialize, Serialize};

/// What a restarted planner resumes from, written by the broker (which recorded every plan
/// message) before it respawns the planner: the last tick published, its α jets and QP output.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Resume {
    /// The last tick the dead planner published.
    pub last: u64,
    /// Its α jets x(t_last).
    pub alpha: Vec<Jet1>,
    /// Its QP output u_last.
    pub alpha_qp: Vec<f64>,
    /// The run's clock start (`CLOCK_MONOTONIC` ns), for realtime pacing.
    pub start_ns: u64,
    /// The last tick recorded (lockstep flow control).
    pub acked: Option<u64>,
}

impl Resume {
    /// The resume file of a run.
    pub fn file(ns: &RunNamespace) -> std::path::PathBuf {
        ns.base.join(format!("{}.planner-resume.json", ns.run_id))
    }
    /// Writes it.
    pub fn write(&self, path: &std::path::Path) -> std::io::Result<()> {
        std::fs::write(path, serde_json::to_string(self).map_err(std::io::Error::other)?)
    }
    /// Reads it.
    pub fn read(path: &std::path::Path) -> std::io::Result<Self> {
        let t = std::fs::read_to_string(path)?;
        serde_json::from_str(&t).map_err(std::io::Error::other)
    }
}
use std::time::Duration;

/// The planner's wakees (dense index) and their wake-up notifiers.
type Wakees<S> = Vec<(usize, WakeNotifier<S>)>;

/// Runs the planner until the broker stops the run (or a termination request arrives).
pub fn run<S: Transport>(spec: &RunSpec, stop: &StopFlag) -> Result<Profile, NodeError> {
    let kind = NodeKind::Planner;
    let me = kind.node_name();
    let setup = |what: String| NodeError::Setup { node: me.clone(), what };
    let f = Formation::new(&spec.scenario).map_err(|e| setup(e.to_string()))?;
    if f.n_pl() > MAX_PRIMARY {
        return Err(setup(format!("{} primary leaders, the wire carries at most {MAX_PRIMARY}", f.n_pl())));
    }
    let planner = Planner::new(&spec.scenario, &f).map_err(|e| setup(e.to_string()))?;
    let mut step =
        PlannerStep::new(planner, spec.clock == Clock::Lockstep, spec.window, spec.batch, spec.ticks, spec.period_ns());
    let node = ipc::create_node::<S>(spec, kind, stop)?;

    let plan = node
        .service_builder(&topics::plan())
        .publish_subscribe::<PlanMsg>()
        .open()
        .map_err(ipc::ipc_err(&me, "open the plan service"))?;
    let publisher = plan.publisher_builder().create().map_err(ipc::ipc_err(&me, "publish the plan"))?;
    // The probe is notified first: its latency is the floor, not inflated by our fan-out.
    let probe_notify = if spec.probe && !spec.poll { Some(ipc::notifier(&node, &topics::probe(0))?) } else { None };
    // Whom to wake: the live primary leaders and, after faults, the orphans (Topology::live).
    let mut dead = vec![false; f.len()];
    // Thread mode: their doorbells ([`ipc::wake_notifier`]).
    let mut notify: Vec<(usize, WakeNotifier<S>)> = Vec::new();
    let rewire = |dead: &[bool], old: Wakees<S>| -> Result<Wakees<S>, NodeError> {
        if spec.poll {
            return Ok(Vec::new());
        }
        let mut old = old;
        let mut out = Vec::new();
        for &w in &Topology::for_policy(&f, dead, spec.policy).planner_wakees {
            match old.iter().position(|(d, _)| *d == w) {
                Some(k) => out.push(old.swap_remove(k)),
                None => out.push((w, ipc::wake_notifier(&node, spec, &topics::agent_wake(f.ids[w]))?)),
            }
        }
        Ok(out)
    };
    notify = rewire(&dead, std::mem::take(&mut notify))?;
    let acks = node
        .service_builder(&topics::ack())
        .publish_subscribe::<AckMsg>()
        .open()
        .map_err(ipc::ipc_err(&me, "open the ack service"))?;
    let ack_sub = acks.subscriber_builder().create().map_err(ipc::ipc_err(&me, "subscribe to acks"))?;
    let wake = ipc::listener(&node, &topics::planner_wake())?;
    let (mut ctl, ctl_listener) = Control::open(&node, mlcd_common::wire::node_code(None, false))?;
    let ws = ipc::wait_set(&me, ipc::signal_mode(stop))?;
    let _guards = ipc::attach_wakers(&me, &ws, &wake, ctl_listener.as_ref(), None)?;
    ipc::announce_ready(&node)?;

    let mut prof = Profile { node: me.clone(), ..Profile::default() };
    let cpu0 = ipc::thread_cpu_ns();
    // A restarted planner resumes where the dead one stopped (see `Resume`).
    let resume = if stop.rejoin() {
        Some(Resume::read(&Resume::file(&spec.namespace)).map_err(|e| setup(e.to_string()))?)
    } else {
        None
    };
    // issue 14.4: a realtime planner logs its one timing choice, the tick a replacement
    // resumes at (`planner.N.bin`, N ≥ 1); a replay makes the recorded restarts.
    let (mut log, script) = crate::choices::setup(spec, &me, 0)?;
    if let Some(incarnations) = script {
        let (sc, f) = (spec.scenario.clone(), f.clone());
        step.replay(choice::resumes(&incarnations), Box::new(move || Planner::new(&sc, &f)));
    }
    let mut batches = Batches::default();
    let end = loop {
        // How long may we sleep? realtime: until the next tick is due.
        let timeout = step.sleep_ns(monotonic_ns(), ctl.started).map(Duration::from_nanos);
        if timeout != Some(Duration::ZERO)
            && ipc::wait_watching(&node, &ws, spec.poll, timeout, stop, &mut prof, |_| false)?.0 == Woke::Terminate
        {
            break "terminated";
        }
        wake.try_wait(|_| {}).map_err(ipc::ipc_err(&me, "drain my listener"))?;
        let was_started = ctl.started;
        ctl.poll(ctl_listener.as_ref(), &me)?;
        if ctl.stop {
            break if step.done() { "done" } else { "stopped" };
        }
        // Fault notices are applied (and answered) before `START` too: the broker starts the
        // clock of a run with a kill at t = 0 only once every live node has applied its
        // notice (docs/faults.md, "Kills at t = 0"), and rewiring here makes tick 0's ring
        // reach the new wakees (a bypassing orphan of a dead primary leader).
        let mut rewired = false;
        let noticed = !ctl.notices.is_empty();
        for n in std::mem::take(&mut ctl.notices) {
            if let Some(&d) = f.index.get(&n.target) {
                let now_dead = n.kind == control::AGENT_DEAD;
                if (n.kind == control::AGENT_DEAD || n.kind == control::AGENT_ALIVE) && dead[d] != now_dead {
                    dead[d] = now_dead;
                    rewired = true;
                }
            }
        }
        if rewired {
            notify = rewire(&dead, std::mem::take(&mut notify))?;
        }
        if noticed {
            ctl.confirm(&me)?;
        }
        if !ctl.started {
            continue;
        }
        if !was_started {
            step.start(monotonic_ns(), resume.as_ref()).map_err(|e| setup(e.to_string()))?;
            if let (Some(l), Some(r)) = (log.as_mut(), resume.as_ref()) {
                l.notice(step.next, choice::RESUMED, 0, Some(r.last));
            }
        }
        while let Some(a) = ack_sub.receive().map_err(ipc::ipc_err(&me, "receive acks"))? {
            step.on_ack(a.payload().tick);
        }
        let t0 = monotonic_ns();
        let mut published = 0u64;
        while step.may_publish(monotonic_ns()) {
            let mut msg = step.tick().map_err(|e| NodeError::Setup { node: me.clone(), what: e.to_string() })?;
            msg.origin_ns = monotonic_ns();
            publisher.send_copy(msg).map_err(ipc::ipc_err(&me, "publish the plan"))?;
            if let Some(n) = &probe_notify {
                let _ = n.notify_with_custom_event_id(EventId::new(events::DATA));
            }
            published += 1;
            if step.one_per_wake() {
                break; // one tick per due time
            }
        }
        // One ring per primary leader for the whole batch, after its last tick: a leader
        // woken here finds every tick of it and composes them in one wake-up (issue 13).
        if published > 0 {
            for (_, n) in &notify {
                // A primary leader that just died cannot be woken: not the planner's failure.
                let _ = n.ring(events::DATA);
            }
            batches.add(published, step.done());
        }
        prof.ticks += published;
        prof.compute_ns += monotonic_ns() - t0;
    };
    prof.cpu_ns = ipc::thread_cpu_ns() - cpu0;
    prof.end = end.into();
    prof.extra = batches.json();
    Ok(prof)
}

/// The planner's batches (rings of the primary leaders), reported in its profile's `extra`:
/// how many, and the smallest one that did not end the run — at least the run's batch when
/// every ack arrives (`runtime.lockstep_batch`), whatever the scheduling.
#[derive(Default)]
struct Batches {
    count: u64,
    min_inner: Option<u64>,
    max: u64,
}

impl Batches {
    fn add(&mut self, ticks: u64, last: bool) {
        self.count += 1;
        self.max = self.max.max(ticks);
        if !last {
            self.min_inner = Some(self.min_inner.map_or(ticks, |m| m.min(ticks)));
        }
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({ "batches": self.count, "min_batch": self.min_inner, "max_batch": self.max })
    }
}
