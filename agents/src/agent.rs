//! The agent node: one per scenario agent — primary leader, interior leader or follower,
//! decided by the scenario.
//!
//! A primary leader l subscribes to the planner's α/s topic and computes its jet by paper
//! eq. 4, `p_l = α_l a_l0 + s` (with derivatives to snap). Every other agent i subscribes to
//! exactly the leaders j with nonzero β_ij in its row and computes eq. 2,
//! `p_i = Σ_j β_ij p_j`, order by order. Both go through [`Formation::agent_jet`], the same
//! floating-point operations as the single-process reference, so a lockstep run reproduces
//! it bit for bit. The agent publishes its jet on its own service and notifies only the
//! agents (and physics) whose inputs its publication completes (see [`Topology`](crate::spec::Topology)).

use crate::barrier::{Ring, TickBarrier};
use crate::ipc::{self, events, Control, NodeError, Profile, StopFlag, Transport, WakeNotifier, Woke};
use crate::spec::{Clock, NodeKind, RunSpec};
use crate::step::agent_tick::{AgentParams, Emitted, Request};
use iceoryx2::prelude::*;
use mlcd_common::faults::FaultPolicy;
use mlcd_common::formation::Formation;
use mlcd_common::naming::topics;
use mlcd_common::wire::{monotonic_ns, node_code, AckMsg, JetMsg, PlanMsg};
use std::time::Duration;

/// The wake-up wiring of an agent under the current set of dead agents: whom it notifies
/// (and, for a wakee with several wakers, through its barrier ring: only the last waker of a
/// tick rings), whether it rings physics, how many leaves there are.
struct Wiring<S: Transport> {
    /// (dense wakee, its notifier, how many wakers it has). Thread mode: the wakees'
    /// doorbells ([`ipc::wake_notifier`]).
    notify: Vec<(usize, WakeNotifier<S>, u64)>,
    physics: Option<WakeNotifier<S>>,
    /// The run's barrier rings, opened when some wakee (or physics) needs them.
    barrier: Option<TickBarrier>,
    leaves: u64,
}

impl<S: Transport> Wiring<S> {
    fn build(
        node: &Node<S>,
        spec: &RunSpec,
        f: &Formation,
        i: usize,
        dead: &[bool],
        old: Option<Wiring<S>>,
    ) -> Result<Wiring<S>, NodeError> {
        let me = node.name().as_str().to_string();
        let topo = crate::shared::topology(f, dead, spec.policy);
        let (mut keep, mut old_physics, mut barrier) = match old {
            Some(w) => (w.notify, w.physics, w.barrier),
            None => (Vec::new(), None, None),
        };
        let mut notify = Vec::new();
        if !spec.poll {
            for &w in &topo.wakees[i] {
                let wakers = topo.wakers[w].len() as u64;
                if let Some(k) = keep.iter().position(|(d, _, _)| *d == w) {
                    let (_, n, _) = keep.swap_remove(k);
                    notify.push((w, n, wakers));
                } else {
                    notify.push((w, ipc::wake_notifier(node, spec, &topics::agent_wake(f.ids[w]))?, wakers));
                }
            }
        }
        let physics = if topo.physics_wakers.contains(&i) {
            match old_physics.take() {
                Some(p) => Some(p),
                None => Some(ipc::wake_notifier(node, spec, &topics::physics_wake())?),
            }
        } else {
            None
        };
        let leaves = topo.physics_wakers.len() as u64;
        let needs_barrier = (physics.is_some() && leaves > 1) || notify.iter().any(|(_, _, k)| *k > 1);
        if needs_barrier && barrier.is_none() {
            barrier = Some(
                TickBarrier::open(&spec.namespace)
                    .map_err(|e| NodeError::Setup { node: me.clone(), what: format!("open the tick barrier: {e}") })?,
            );
        }
        Ok(Wiring { notify, physics, barrier, leaves })
    }
}

/// An input port of the agent ([`ipc::subscriber`]).
pub(crate) type Sub<S, T> = iceoryx2::port::subscriber::Subscriber<S, T, ()>;

/// The agent's input ports, as the step asked for them.
struct Ports<S: Transport> {
    leads: Vec<(usize, Sub<S, JetMsg>)>,
    plan: Option<Sub<S, PlanMsg>>,
    acks: Option<Sub<S, AckMsg>>,
}

impl<S: Transport> Ports<S> {
    /// Receives everything available into the step.
    fn drain(&self, step: &mut AgentStep, me: &str) -> Result<(), NodeError> {
        for (d, sub) in &self.leads {
            while let Some(s) = sub.receive().map_err(ipc::ipc_err(me, "receive a leader's jet"))? {
                let m = *s.payload();
                drop(s);
                step.push_jet(*d, m)?;
            }
        }
        if let Some(sub) = &self.plan {
            while let Some(s) = sub.receive().map_err(ipc::ipc_err(me, "receive the plan"))? {
                let m = *s.payload();
                drop(s);
                step.push_plan(m)?;
            }
        }
        if let Some(sub) = &self.acks {
            while let Some(s) = sub.receive().map_err(ipc::ipc_err(me, "receive acks"))? {
                step.push_ack(s.payload().tick);
            }
        }
        Ok(())
    }
}

/// Runs agent `id` until the broker stops the run (or a termination request arrives).
///
/// The thin iceoryx2 shell of [`AgentStep`] (issue 9): it drains its ports into the step,
/// hands it the broker's fault notices, opens and closes the subscriptions the step asks for,
/// rewires its wake-ups, and publishes what the step returns. Every decision — per-clock
/// input readiness, the samples used, hold and extrapolation, the fault policies — is the
/// step's ([`crate::step::agent_tick`]). A realtime run records each decision in the
/// node's choice log ([`crate::choices`]); a replay makes the recorded ones.
pub fn run<S: Transport>(spec: &RunSpec, id: u32, stop: &StopFlag) -> Result<Profile, NodeError> {
    let kind = NodeKind::Agent(id);
    let me = kind.node_name();
    // Shared with the other nodes of the process (thread mode: one formation, not N; issue 13).
    let f = crate::shared::formation(&spec.scenario)
        .map_err(|e| NodeError::Setup { node: me.clone(), what: e.to_string() })?;
    let Some(&i) = f.index.get(&id) else {
        return Err(NodeError::Setup { node: me, what: format!("agent {id} is not in the scenario") });
    };
    let rejoin = stop.rejoin();
    let node = ipc::create_node::<S>(spec, kind, stop)?;
    // Thread mode, opt-in: this thread on its sector's CPU (issue 13, session 10).
    let pinned = (S::SHARED_PROCESS && crate::affinity::requested()).then(|| crate::affinity::pin_agent(&f, i));
    let buffer = spec.limits.buffer;
    let lockstep = spec.clock == Clock::Lockstep;

    let desired = node
        .service_builder(&topics::desired(id))
        .publish_subscribe::<JetMsg>()
        .open()
        .map_err(ipc::ipc_err(&me, "open my desired-jet service"))?;
    let publisher = desired.publisher_builder().create().map_err(ipc::ipc_err(&me, "publish my desired jet"))?;
    let mut step = AgentStep::new(&spec.scenario, f.clone(), i, me.clone(), AgentParams::of(spec, rejoin));
    let inputs = if spec.policy == FaultPolicy::Bypass { f.len() + 1 } else { f.rows[i].leaders.len() + 1 };
    let (mut log, script) = crate::choices::setup(spec, &me, inputs)?;
    if let Some(incarnations) = script {
        step.replay(&spec.scenario, incarnations);
    }
    let (leads, plan) = step.sources();
    let mut ports = Ports { leads: Vec::new(), plan: None, acks: None };
    if plan {
        ports.plan = Some(ipc::subscriber(&node, &topics::plan(), buffer)?);
    }
    for j in leads {
        ports.leads.push((j, ipc::subscriber(&node, &topics::desired(f.ids[j]), buffer)?));
    }
    // Thread mode: this thread becomes its doorbell's listener (a restarted incarnation
    // re-registers here).
    let wake = ipc::wake_listener(&node, spec, &topics::agent_wake(id))?;
    let mut wiring = Wiring::build(&node, spec, &f, i, step.dead(), None)?;
    let (mut ctl, ctl_listener) = Control::open(&node, node_code(Some(id), false))?;
    // Thread mode (no control listener: control rings `wake`) waits on `wake` alone, without
    // a WaitSet ([`ipc::wait_listener`]); realtime's input deadline is then its timeout.
    // Realtime process mode waits on its two listeners' descriptors with one ppoll, no
    // WaitSet and no safety interval either ([`ipc::wait_descriptors`]; issue 13, session 8).
    let direct = !lockstep && !spec.poll && ctl_listener.is_some();
    let ws = if ctl_listener.is_some() && !direct { Some(ipc::wait_set(&me, ipc::signal_mode(stop))?) } else { None };
    let deadline = Duration::from_nanos(spec.deadline_ns());
    let guards = match &ws {
        Some(ws) => Some(ipc::attach_wakers(
            &me,
            ws,
            wake.iceoryx(&me)?,
            ctl_listener.as_ref(),
            (!lockstep).then_some(deadline),
        )?),
        None => None,
    };
    let listener_timeout =
        |t: Option<Duration>| if lockstep { t } else { Some(t.map_or(deadline, |t| t.min(deadline))) };
    let direct_timeout = |t: Option<Duration>| t.map_or(deadline, |t| t.min(deadline)).min(ipc::SAFETY_INTERVAL);
    ipc::announce_ready(&node)?;

    let mut prof = Profile { node: me.clone(), ..Profile::default() };
    let cpu0 = ipc::thread_cpu_ns();
    let mut notify_errors = 0u64;
    // Wake-ups on which control or the safety interval fired (not an input's ring).
    let mut timer_wakeups = 0u64;
    // Wake-ups that published nothing (waiting for the start, a realtime input deadline,
    // inputs not yet complete, the timers).
    let mut idle_wakeups = 0u64;
    // Wake-ups on which control was received (thread mode: a CONTROL ring or a timeout).
    let mut control_polls = 0u64;
    let mut emitted = Emitted::default();
    let mut requests: Vec<Request> = Vec::new();
    let mut connected = false;
    let end = loop {
        let timeout = step.timeout();
        let (woke, control) = match (&ws, &guards) {
            (Some(ws), Some(g)) => {
                ipc::wait_watching(&node, ws, spec.poll, timeout, stop, &mut prof, |id| g.watched(id))?
            }
            _ => match &ctl_listener {
                Some(ctl_l) if direct => {
                    ipc::wait_descriptors(&node, wake.iceoryx(&me)?, ctl_l, direct_timeout(timeout), &mut prof)?
                }
                _ => ipc::wait_listener(&node, &wake, spec.poll, listener_timeout(timeout), stop, &mut prof)?,
            },
        };
        if woke == Woke::Terminate {
            break "terminated";
        }
        timer_wakeups += u64::from(control && (ws.is_some() || direct));
        // Thread mode: a control ring that came after the wait's is among the drained ones.
        let control = wake.drain(&me)? || control;
        // Control only when its listener or the safety interval fired (or every spin when
        // polling): it costs a syscall, and the hot path wakes once per tick.
        if control || spec.poll || timeout.is_some() {
            control_polls += 1;
            ctl.poll(ctl_listener.as_ref(), &me)?;
        }
        // Realtime process mode: connect the ports when the clock starts, a period before
        // tick 0 (`REALTIME_LEAD_PERIODS`), not on tick 0's first publish and rings (the drain
        // below connects the subscribers). Not in thread mode: there a notifier's connection
        // is a descriptor of the one process, and a waker that is never the last of its
        // wakee's wakers (the barrier) never needs one.
        if !lockstep && !S::SHARED_PROCESS && ctl.started && !connected {
            connected = true;
            connect(&publisher, &wiring);
        }
        if ctl.stop {
            break if step.next() >= spec.ticks { "done" } else { "stopped" };
        }
        if !ctl.notices.is_empty() {
            let notices = std::mem::take(&mut ctl.notices);
            if let Some(l) = log.as_mut() {
                for n in &notices {
                    l.notice(step.next(), n.kind, n.target, None);
                }
            }
            let req = step.on_notices(notices.iter().map(|n| (n.kind, n.target)));
            wiring = apply(&node, spec, &f, i, &step, &mut ports, &req, wiring)?;
            ctl.confirm(&me)?;
        }
        let t0 = monotonic_ns();
        ports.drain(&mut step, &me)?;
        emitted.clear();
        requests.clear();
        step.advance(t0, &mut emitted, &mut requests)?;
        if !requests.is_empty() {
            wiring = apply(&node, spec, &f, i, &step, &mut ports, &requests, wiring)?;
        }
        let out = Out { publisher: &publisher, wiring: &wiring, poll: spec.poll, me: &me, id };
        for e in &emitted.emits {
            out.send(&e.msg)?;
            if let Some(l) = log.as_mut() {
                l.tick(e.msg.tick, e.hold, emitted.lags(e));
            }
        }
        // One ring per wakee for everything this wake-up published (a lockstep agent that
        // found several ticks ready, a realtime one that skipped): the wakee drains it all.
        if let (Some(first), Some(last)) = (emitted.emits.first(), emitted.emits.last()) {
            notify_errors += out.ring(first.from.min(last.msg.tick), last.msg.tick);
        } else {
            idle_wakeups += 1;
        }
        prof.compute_ns += monotonic_ns() - t0;
    };
    prof.ticks = step.published;
    prof.stale = step.stale;
    prof.skipped = step.skipped();
    prof.cpu_ns = ipc::thread_cpu_ns() - cpu0;
    prof.end = end.into();
    let overflow = log.as_ref().map_or(0, |l| l.overflow);
    prof.extra = serde_json::json!({
        "faults_seen": step.seen.json(),
        "notify_errors": notify_errors,
        "timer_wakeups": timer_wakeups,
        "idle_wakeups": idle_wakeups,
        "control_polls": control_polls,
        "choices_overflow": overflow,
        "doorbell": wake.stats_json(),
        "cpu_pinned": pinned.flatten(),
    });
    Ok(prof)
}

/// Connects the publisher to its subscribers and the notifiers to their listeners now
/// (iceoryx2 otherwise does it on the first send and notify after a peer appeared: opening
/// and mapping every connection inside tick 0, at 1 000 processes more than a period;
/// issue 13, session 8). A connection that fails here is tried again on the next send or
/// notify, as without this call, so the error is not kept.
fn connect<S: Transport>(publisher: &iceoryx2::port::publisher::Publisher<S, JetMsg, ()>, wiring: &Wiring<S>) {
    use iceoryx2::port::update_connections::UpdateConnections;
    let _ = publisher.update_connections();
    for (_, n, _) in &wiring.notify {
        n.update_connections();
    }
    if let Some(n) = &wiring.physics {
        n.update_connections();
    }
}

/// Opens and closes the ports the step asked for, and rewires the wake-ups.
#[allow(clippy::too_many_arguments)]
fn apply<S: Transport>(
    node: &Node<S>,
    spec: &RunSpec,
    f: &Formation,
    i: usize,
    step: &AgentStep,
    ports: &mut Ports<S>,
    req: &[Request],
    mut wiring: Wiring<S>,
) -> Result<Wiring<S>, NodeError> {
    let buffer = spec.limits.buffer;
    let me = node.name().as_str().to_string();
    // A replay subscribed to every source it will read at the start, and closes none.
    let keep = step.replaying();
    for r in req {
        match *r {
            Request::CloseLeader(_) | Request::ClosePlan if keep => {}
            Request::CloseLeader(d) => ports.leads.retain(|(j, _)| *j != d),
            Request::OpenLeader(d) if ports.leads.iter().any(|(j, _)| *j == d) => {}
            Request::OpenLeader(d) => ports.leads.push((d, ipc::subscriber(node, &topics::desired(f.ids[d]), buffer)?)),
            Request::OpenPlan if ports.plan.is_some() => {}
            Request::OpenPlan => ports.plan = Some(ipc::subscriber(node, &topics::plan(), buffer)?),
            Request::ClosePlan => ports.plan = None,
            Request::OpenAcks => {
                let svc = node
                    .service_builder(&topics::ack())
                    .publish_subscribe::<AckMsg>()
                    .open()
                    .map_err(ipc::ipc_err(&me, "open the ack service"))?;
                ports.acks = Some(svc.subscriber_builder().create().map_err(ipc::ipc_err(&me, "subscribe to acks"))?);
            }
            Request::Rewire => wiring = Wiring::build(node, spec, f, i, step.dead(), Some(wiring))?,
        }
    }
    Ok(wiring)
}

pub use crate::step::agent::hold_plan;
pub use crate::step::agent_tick::{AgentStep, DEGRADED_WAIT, REWEIGHT_GLIDE_BANDWIDTHS};
pub use mlcd_common::faults::glide_weight;

struct Out<'a, S: Transport> {
    publisher: &'a iceoryx2::port::publisher::Publisher<S, JetMsg, ()>,
    wiring: &'a Wiring<S>,
    poll: bool,
    me: &'a str,
    id: u32,
}

impl<S: Transport> Out<'_, S> {
    /// Publishes a jet (stamped with its send time and this agent's id).
    fn send(&self, m: &JetMsg) -> Result<(), NodeError> {
        let msg = JetMsg { publish_ns: monotonic_ns(), sender: self.id, ..*m };
        self.publisher.send_copy(msg).map_err(ipc::ipc_err(self.me, "publish my desired jet"))?;
        Ok(())
    }

    /// Rings whom the ticks `from..=to` just published complete: a wakee with several wakers
    /// only if this agent is the last of them for one of those ticks (the barrier ring),
    /// once whatever the number of ticks. Returns how many notifications failed (a follower
    /// that just died): counted, never fatal.
    fn ring(&self, from: u64, to: u64) -> u64 {
        let w = self.wiring;
        let last = |ring: Ring, expected: u64| match &w.barrier {
            Some(b) if expected > 1 => b.arrive_range(ring, from, to, expected),
            _ => true,
        };
        let mut failed = 0;
        for (d, n, wakers) in &w.notify {
            if last(Ring::Agent(*d), *wakers) && n.ring(events::DATA).is_err() {
                failed += 1;
            }
        }
        if let Some(n) = &w.physics {
            if last(Ring::Physics, w.leaves) && !self.poll && n.ring(events::DATA).is_err() {
                failed += 1;
            }
        }
        failed
    }
}

#[cfg(test)]
mod tests {
    use super::glide_weight;

    #[test]
    fn the_reweight_glide_is_c4_and_its_derivatives_are_consistent() {
        let dur = 5.0;
        assert_eq!(glide_weight(0.0, dur), [0.0; 5]);
        assert_eq!(glide_weight(dur, dur), [1.0, 0.0, 0.0, 0.0, 0.0]);
        // Every derivative vanishes at both ends (to the precision of the polynomial).
        let end = glide_weight(dur * (1.0 - 1e-9), dur);
        assert!((end[0] - 1.0).abs() < 1e-9 && end[1..].iter().all(|d| d.abs() < 1e-6), "{end:?}");
        // Each derivative is the finite difference of the one below it.
        let h = 1e-5;
        for t in [0.7, 2.5, 4.1] {
            let (a, b) = (glide_weight(t - h, dur), glide_weight(t + h, dur));
            let m = glide_weight(t, dur);
            for k in 0..4 {
                let fd = (b[k] - a[k]) / (2.0 * h);
                assert!(
                    (fd - m[k + 1]).abs() < 1e-5 * (1.0 + m[k + 1].abs()),
                    "t {t}, order {k}: {fd} vs {}",
                    m[k + 1]
                );
            }
        }
        assert!((glide_weight(2.5, dur)[0] - 0.5).abs() < 1e-12, "symmetric about the midpoint");
    }
}
