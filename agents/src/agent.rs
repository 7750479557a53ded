//! The agent node: one per scenario agent — primary leader, interior leader or follower,
//! decided by the scenario.
//!
//! A primary leader l subscribes to the planner's α/s topic and computes its jet by paper
//! eq. 4, `p_l = α_l a_l0 + s` (with derivatives to snap). Every other agent i subscribes to
//! exactly the leaders j with nonzero β_ij in its row and computes eq. 2,
//! `p_i = Σ_j β_ij p_j`, order by order. Both go through [`Formation::agent_jet`], the same
//! floating-point operations as the single-process reference, so a lockstep run reproduces
//! it bit for bit. The agent publishes its jet on its own service and notifies only the
//! agents (and physics) whose inputs its publication completes (see [`Topology`]).

use crate::barrier::TickBarrier;
use crate::ipc::{self, events, Control, Inbox, NodeError, Profile, StopFlag, Svc, Woke};
use crate::spec::{Clock, NodeKind, RunSpec, Topology};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use mlcd_common::formation::Formation;
use mlcd_common::jet::Jet3;
use mlcd_common::naming::topics;
use mlcd_common::wire::{flags, monotonic_ns, JetMsg, PlanMsg};
use std::time::Duration;

enum Inputs {
    Plan(Box<Inbox<PlanMsg>>),
    Leaders(Vec<Inbox<JetMsg>>),
}

/// The pure part of an agent: its jet of a tick from its inputs.
pub struct AgentStep {
    /// Dense index.
    pub i: usize,
    /// Scratch jets indexed by dense agent (only the leaders' entries are used).
    scratch: Vec<Jet3>,
}

impl AgentStep {
    /// For dense agent `i` of `f`.
    pub fn new(f: &Formation, i: usize) -> Self {
        Self { i, scratch: vec![Jet3::default(); f.len()] }
    }

    /// A primary leader's jet from the plan (eq. 4).
    pub fn from_plan(&self, f: &Formation, plan: &PlanMsg) -> Jet3 {
        let s = plan.s();
        f.agent_jet(self.i, plan.alpha(), &s, |_| &s)
    }

    /// A led agent's jet from its leaders' jets, given in row order (eq. 2).
    pub fn from_leaders(&mut self, f: &Formation, jets: impl Iterator<Item = Jet3>) -> Jet3 {
        for (&j, jet) in f.rows[self.i].leaders.iter().zip(jets) {
            self.scratch[j] = jet;
        }
        let scratch = &self.scratch;
        f.agent_jet(self.i, &[], &Jet3::default(), |j| &scratch[j])
    }
}

/// Runs agent `id` until the broker stops the run (or a termination request arrives).
pub fn run(spec: &RunSpec, id: u32, stop: &StopFlag) -> Result<Profile, NodeError> {
    let kind = NodeKind::Agent(id);
    let me = kind.node_name();
    let f = Formation::new(&spec.scenario).map_err(|e| NodeError::Setup { node: me.clone(), what: e.to_string() })?;
    let Some(&i) = f.index.get(&id) else {
        return Err(NodeError::Setup { node: me, what: format!("agent {id} is not in the scenario") });
    };
    let topo = Topology::new(&f);
    let node = ipc::create_node(spec, kind)?;
    let buffer = spec.limits.buffer;
    let lockstep = spec.clock == Clock::Lockstep;

    let desired = node
        .service_builder(&topics::desired(id))
        .publish_subscribe::<JetMsg>()
        .open()
        .map_err(ipc::ipc_err(&me, "open my desired-jet service"))?;
    let publisher = desired.publisher_builder().create().map_err(ipc::ipc_err(&me, "publish my desired jet"))?;
    let mut inputs = if f.alpha_index[i].is_some() {
        Inputs::Plan(Box::new(Inbox::open(&node, &topics::plan(), "planner".into(), buffer)?))
    } else {
        let mut v = Vec::new();
        for &j in &f.rows[i].leaders {
            let lid = f.ids[j];
            v.push(Inbox::open(&node, &topics::desired(lid), format!("agent {lid}"), buffer)?);
        }
        Inputs::Leaders(v)
    };
    let wake = ipc::listener(&node, &topics::agent_wake(id))?;
    let mut notify: Vec<Notifier<Svc>> = Vec::new();
    for &w in &topo.wakees[i] {
        notify.push(ipc::notifier(&node, &topics::agent_wake(f.ids[w]))?);
    }
    // A leaf rings physics only when it is the last leaf of the tick (see `barrier`).
    let leaves = topo.physics_wakers.len() as u64;
    let physics = if topo.physics_wakers.contains(&i) {
        let b = TickBarrier::open(&spec.namespace)
            .map_err(|e| NodeError::Setup { node: me.clone(), what: format!("open the tick barrier: {e}") })?;
        Some((ipc::notifier(&node, &topics::physics_wake())?, b))
    } else {
        None
    };
    if spec.poll {
        notify.clear(); // pollers look without being told; keep no notifier in the hot path
    }
    let (mut ctl, ctl_listener) = Control::open(&node)?;
    let ws = WaitSetBuilder::new().create::<Svc>().map_err(ipc::ipc_err(&me, "create the WaitSet"))?;
    let deadline = Duration::from_nanos(spec.deadline_ns());
    let _g_in = if lockstep { ws.attach_notification(&wake) } else { ws.attach_deadline(&wake, deadline) }
        .map_err(ipc::ipc_err(&me, "attach my wake-up listener"))?;
    let _g_ctl = ws.attach_notification(&ctl_listener).map_err(ipc::ipc_err(&me, "attach the control listener"))?;
    let _g_safety =
        ws.attach_interval(ipc::SAFETY_INTERVAL).map_err(ipc::ipc_err(&me, "attach the safety interval"))?;
    ipc::announce_ready(&node)?;

    let mut step = AgentStep::new(&f, i);
    let mut prof = Profile { node: me.clone(), ..Profile::default() };
    let cpu0 = ipc::thread_cpu_ns();
    let mut next: u64 = 0; // the next tick to publish
    let mut first_seen_ns: Option<u64> = None; // realtime: when an input of tick `next` (or later) arrived
    let end = loop {
        let (woke, control) = ipc::wait_watching(&node, &ws, spec.poll, None, stop, &mut prof, |id| {
            id.has_event_from(&_g_ctl) || id.has_event_from(&_g_safety)
        })?;
        if woke == Woke::Terminate {
            break "terminated";
        }
        wake.try_wait(|_| {}).map_err(ipc::ipc_err(&me, "drain my wake-up listener"))?;
        // Control only when its listener or the safety interval fired (or every spin when
        // polling): it costs a syscall, and the hot path wakes once per tick.
        if control || spec.poll {
            ctl.poll(&ctl_listener, &me)?;
        }
        if ctl.stop {
            break if next >= spec.ticks { "done" } else { "stopped" };
        }
        let t0 = monotonic_ns();
        match &mut inputs {
            Inputs::Plan(plan) => {
                plan.drain(&me, lockstep)?;
                if lockstep {
                    while let Some(m) = plan.queue.pop_front() {
                        let jet = step.from_plan(&f, &m);
                        publish(
                            &publisher,
                            &notify,
                            &physics,
                            next,
                            leaves,
                            spec.poll,
                            &me,
                            &m_header(&m),
                            id,
                            0,
                            &jet,
                        )?;
                        next = m.tick + 1;
                        prof.ticks += 1;
                    }
                } else if let Some(m) = plan.newest.filter(|m| m.tick >= next) {
                    let jet = step.from_plan(&f, &m);
                    publish(&publisher, &notify, &physics, next, leaves, spec.poll, &me, &m_header(&m), id, 0, &jet)?;
                    next = m.tick + 1;
                    prof.ticks += 1;
                }
                prof.skipped = plan.skipped;
            }
            Inputs::Leaders(leaders) => {
                for l in leaders.iter_mut() {
                    l.drain(&me, lockstep)?;
                }
                if lockstep {
                    while leaders.iter().all(|l| l.front_tick() == Some(next)) {
                        let msgs: Vec<JetMsg> = leaders.iter_mut().filter_map(|l| l.queue.pop_front()).collect();
                        let jet = step.from_leaders(&f, msgs.iter().map(|m| m.jet3()));
                        let h = Header { tick: next, t: msgs[0].t, origin_ns: msgs[0].origin_ns };
                        publish(&publisher, &notify, &physics, next, leaves, spec.poll, &me, &h, id, 0, &jet)?;
                        next += 1;
                        prof.ticks += 1;
                    }
                    // A leader ahead of another means a sample went missing somewhere.
                    if let Some(l) = leaders.iter().find(|l| l.front_tick().is_some_and(|k| k < next)) {
                        return Err(NodeError::SampleLost {
                            node: me.clone(),
                            from: l.from.clone(),
                            expected: next,
                            got: l.front_tick().unwrap_or(0),
                        });
                    }
                } else {
                    // Realtime: act on the newest data; wait for every leader of the newest
                    // tick until the deadline, then extrapolate the late ones.
                    let newest: Vec<Option<JetMsg>> = leaders.iter().map(|l| l.newest).collect();
                    let target = newest.iter().flatten().map(|m| m.tick).max();
                    if let Some(target) = target.filter(|&k| k >= next) {
                        let now = monotonic_ns();
                        let seen = *first_seen_ns.get_or_insert(now);
                        let complete = newest.iter().all(|m| m.is_some_and(|m| m.tick >= target));
                        let all_present = newest.iter().all(|m| m.is_some());
                        if all_present && (complete || now.saturating_sub(seen) >= spec.deadline_ns()) {
                            let lead = newest.iter().flatten().find(|m| m.tick == target).copied();
                            let Some(lead) = lead else { unreachable!("target is the tick of one input") };
                            let mut flag = 0;
                            let jets = newest.iter().flatten().map(|m| {
                                if m.tick == target {
                                    m.jet3()
                                } else {
                                    flag = flags::STALE_INPUT;
                                    m.jet3().taylor(lead.t - m.t)
                                }
                            });
                            let jets: Vec<Jet3> = jets.collect();
                            let jet = step.from_leaders(&f, jets.into_iter());
                            if flag != 0 {
                                prof.stale += 1;
                            }
                            let h = Header { tick: target, t: lead.t, origin_ns: lead.origin_ns };
                            publish(&publisher, &notify, &physics, next, leaves, spec.poll, &me, &h, id, flag, &jet)?;
                            next = target + 1;
                            first_seen_ns = None;
                            prof.ticks += 1;
                        }
                    }
                    prof.skipped = leaders.iter().map(|l| l.skipped).sum();
                }
            }
        }
        prof.compute_ns += monotonic_ns() - t0;
    };
    prof.cpu_ns = ipc::thread_cpu_ns() - cpu0;
    prof.end = end.into();
    Ok(prof)
}

struct Header {
    tick: u64,
    t: f64,
    origin_ns: u64,
}

fn m_header(m: &PlanMsg) -> Header {
    Header { tick: m.tick, t: m.t, origin_ns: m.origin_ns }
}

#[allow(clippy::too_many_arguments)]
fn publish(
    publisher: &iceoryx2::port::publisher::Publisher<Svc, JetMsg, ()>,
    notify: &[Notifier<Svc>],
    physics: &Option<(Notifier<Svc>, TickBarrier)>,
    from: u64,
    leaves: u64,
    poll: bool,
    me: &str,
    h: &Header,
    id: u32,
    flags: u32,
    jet: &Jet3,
) -> Result<(), NodeError> {
    let msg = JetMsg {
        tick: h.tick,
        t: h.t,
        origin_ns: h.origin_ns,
        publish_ns: monotonic_ns(),
        sender: id,
        flags,
        jet: jet.d,
    };
    publisher.send_copy(msg).map_err(ipc::ipc_err(me, "publish my desired jet"))?;
    for n in notify {
        n.notify_with_custom_event_id(EventId::new(events::DATA)).map_err(ipc::ipc_err(me, "notify a follower"))?;
    }
    if let Some((n, barrier)) = physics {
        if barrier.arrive_range(from, h.tick, leaves) && !poll {
            n.notify_with_custom_event_id(EventId::new(events::DATA)).map_err(ipc::ipc_err(me, "notify physics"))?;
        }
    }
    Ok(())
}
