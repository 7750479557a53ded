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

use crate::barrier::{Ring, TickBarrier};
use crate::fault::{Seen, SourceState};
use crate::ipc::{self, events, Control, Inbox, NodeError, Profile, StopFlag, Svc, Woke};
use crate::spec::{Clock, NodeKind, RunSpec, Topology};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use mlcd_common::faults::{safe_reweight, BypassPlan, FaultPolicy};
use mlcd_common::formation::Formation;
use mlcd_common::jet::Jet3;
use mlcd_common::naming::topics;
use mlcd_common::planner::Prefilter;
use mlcd_common::wire::{control, flags, monotonic_ns, node_code, AckMsg, JetMsg, PlanMsg};
use std::time::Duration;

/// The wake-up wiring of an agent under the current set of dead agents: whom it notifies
/// (and, for a wakee with several wakers, through its barrier ring: only the last waker of a
/// tick rings), whether it rings physics, how many leaves there are.
struct Wiring {
    /// (dense wakee, its notifier, how many wakers it has).
    notify: Vec<(usize, Notifier<Svc>, u64)>,
    physics: Option<Notifier<Svc>>,
    /// The run's barrier rings, opened when some wakee (or physics) needs them.
    barrier: Option<TickBarrier>,
    leaves: u64,
    orphan: bool,
}

impl Wiring {
    fn build(
        node: &Node<Svc>,
        spec: &RunSpec,
        f: &Formation,
        i: usize,
        dead: &[bool],
        old: Option<Wiring>,
    ) -> Result<Wiring, NodeError> {
        let me = node.name().as_str().to_string();
        let topo = Topology::for_policy(f, dead, spec.policy);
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
                    notify.push((w, ipc::notifier(node, &topics::agent_wake(f.ids[w]))?, wakers));
                }
            }
        }
        let physics = if topo.physics_wakers.contains(&i) {
            match old_physics.take() {
                Some(p) => Some(p),
                None => Some(ipc::notifier(node, &topics::physics_wake())?),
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
        let orphan = f.alpha_index[i].is_none() && topo.wakers[i].is_empty();
        Ok(Wiring { notify, physics, barrier, leaves, orphan })
    }
}

/// One leader input of a led agent: its inbox and its fault state.
struct Lead {
    inbox: Inbox<JetMsg>,
    dense: usize,
    state: SourceState,
}

/// Runs agent `id` until the broker stops the run (or a termination request arrives).
///
/// Faults (issue 5): the broker announces dead agents and the dead planner on the control
/// channel. A led agent then replaces a dead leader's missing ticks by the policy — `hold`
/// and `restart`: the leader's ghost ([`SourceState::ghost`]) with the row's β; `reweight`:
/// β renormalised over the live leaders ([`mlcd_common::faults::reweight`]) — and stops
/// waiting for it, so a lockstep tick never deadlocks on a dead leader. Wake-ups are rewired
/// ([`Topology::live`]). A realtime primary leader whose plan is a deadline late holds α:
/// it continues the prefilter with the last QP output, `x ← Φ x + Γ u_last`, and s(t_k)
/// from the trajectory, until a (restarted) planner publishes again.
pub fn run(spec: &RunSpec, id: u32, stop: &StopFlag) -> Result<Profile, NodeError> {
    let kind = NodeKind::Agent(id);
    let me = kind.node_name();
    let f = Formation::new(&spec.scenario).map_err(|e| NodeError::Setup { node: me.clone(), what: e.to_string() })?;
    let Some(&i) = f.index.get(&id) else {
        return Err(NodeError::Setup { node: me, what: format!("agent {id} is not in the scenario") });
    };
    let rejoin = stop.rejoin();
    let node = ipc::create_node(spec, kind)?;
    let buffer = spec.limits.buffer;
    let lockstep = spec.clock == Clock::Lockstep;
    let period_s = 1.0 / spec.scenario.planner.rate_hz;
    let omega = spec.scenario.planner.smoothing_bandwidth;

    let desired = node
        .service_builder(&topics::desired(id))
        .publish_subscribe::<JetMsg>()
        .open()
        .map_err(ipc::ipc_err(&me, "open my desired-jet service"))?;
    let publisher = desired.publisher_builder().create().map_err(ipc::ipc_err(&me, "publish my desired jet"))?;
    let primary = f.alpha_index[i].is_some();
    let mut plan_in: Option<Box<Inbox<PlanMsg>>> = if primary {
        let mut p = Box::new(Inbox::open(&node, &topics::plan(), "planner".into(), buffer)?);
        p.lenient = rejoin;
        Some(p)
    } else {
        None
    };
    let mut leads: Vec<Lead> = Vec::new();
    for &j in &f.rows[i].leaders {
        let lid = f.ids[j];
        let mut inbox = Inbox::open(&node, &topics::desired(lid), format!("agent {lid}"), buffer)?;
        inbox.lenient = rejoin;
        leads.push(Lead { inbox, dense: j, state: SourceState::default() });
    }
    let wake = ipc::listener(&node, &topics::agent_wake(id))?;
    let mut dead = vec![false; f.len()];
    let mut wiring = Wiring::build(&node, spec, &f, i, &dead, None)?;
    let (mut ctl, ctl_listener) = Control::open(&node, node_code(Some(id), false))?;
    let ws = WaitSetBuilder::new().create::<Svc>().map_err(ipc::ipc_err(&me, "create the WaitSet"))?;
    let deadline = Duration::from_nanos(spec.deadline_ns());
    let _g_in = if lockstep { ws.attach_notification(&wake) } else { ws.attach_deadline(&wake, deadline) }
        .map_err(ipc::ipc_err(&me, "attach my wake-up listener"))?;
    let _g_ctl = ws.attach_notification(&ctl_listener).map_err(ipc::ipc_err(&me, "attach the control listener"))?;
    let _g_safety =
        ws.attach_interval(ipc::SAFETY_INTERVAL).map_err(ipc::ipc_err(&me, "attach the safety interval"))?;
    ipc::announce_ready(&node)?;

    let mut step = AgentStep::new(&f, i);
    let bypass = spec.policy == FaultPolicy::Bypass;
    // bypass: what this agent reads and recomputes under the current dead set.
    let mut bp = BypassPlan::new(&f, i, &dead);
    let mut bscratch = vec![Jet3::default(); f.len()];
    let mut prof = Profile { node: me.clone(), ..Profile::default() };
    let mut seen = Seen::default();
    let cpu0 = ipc::thread_cpu_ns();
    let mut next: u64 = 0; // the next tick to publish
    let mut first_seen_ns: Option<u64> = None; // realtime: when an input of tick `next` (or later) arrived
    let mut planner_dead = false;
    let mut holding: Option<PlanMsg> = None; // realtime primary leader: the plan continued by hold
    let hold_filter = Prefilter::new(omega, period_s);
    let mut notify_errors = 0u64;
    let mut acks: Option<iceoryx2::port::subscriber::Subscriber<Svc, AckMsg, ()>> = None;
    let mut acked: Option<u64> = None;
    let mut rw: Option<Vec<f64>> = None; // reweighted β for the current dead set
    let mut blend_from: Option<u64> = None; // tick at which the reweight glide started
    let mut glide_from: Option<Vec<f64>> = None; // the row it glides from (None: the held row)
    let blend_s = REWEIGHT_GLIDE_BANDWIDTHS / omega;
    // Per-tick scratch (the hot path allocates nothing).
    let mut jets: Vec<Jet3> = Vec::with_capacity(leads.len());
    let mut live: Vec<bool> = Vec::with_capacity(leads.len());
    let end = loop {
        // Degraded lockstep (a source is dead): wake at least every few ms, so a wake-up lost
        // while the wiring changes costs milliseconds, never a stall. Realtime hold: one period.
        let timeout = if holding.is_some() {
            Some(Duration::from_nanos(spec.period_ns()))
        } else if lockstep && dead.iter().any(|&d| d) {
            Some(DEGRADED_WAIT)
        } else {
            None
        };
        let (woke, control) = ipc::wait_watching(&node, &ws, spec.poll, timeout, stop, &mut prof, |id| {
            id.has_event_from(&_g_ctl) || id.has_event_from(&_g_safety)
        })?;
        if woke == Woke::Terminate {
            break "terminated";
        }
        wake.try_wait(|_| {}).map_err(ipc::ipc_err(&me, "drain my wake-up listener"))?;
        // Control only when its listener or the safety interval fired (or every spin when
        // polling): it costs a syscall, and the hot path wakes once per tick.
        if control || spec.poll || timeout.is_some() {
            ctl.poll(&ctl_listener, &me)?;
        }
        if ctl.stop {
            break if next >= spec.ticks { "done" } else { "stopped" };
        }
        if !ctl.notices.is_empty() {
            let mut rewire = false;
            for n in std::mem::take(&mut ctl.notices) {
                match n.kind {
                    control::PLANNER_DEAD if primary => {
                        planner_dead = true;
                        seen.push(None, next, "control");
                    }
                    control::AGENT_DEAD | control::AGENT_ALIVE => {
                        let Some(&d) = f.index.get(&n.target) else { continue };
                        if d == i {
                            continue;
                        }
                        let now_dead = n.kind == control::AGENT_DEAD;
                        if dead[d] != now_dead {
                            dead[d] = now_dead;
                            rewire = true;
                        }
                        if bypass {
                            // Acted upon when it was one of this agent's sources.
                            if now_dead && bp.sources.contains(&d) {
                                seen.push(Some(n.target), next, "control");
                            }
                        } else if let Some(l) = leads.iter_mut().find(|l| l.dense == d) {
                            l.inbox.lenient = true;
                            if now_dead && !l.state.dead {
                                l.state.dead = true;
                                seen.push(Some(n.target), next, "control");
                            } else if !now_dead && l.state.dead {
                                l.state.dead = false;
                                l.state.rejoining = true;
                            }
                        }
                    }
                    _ => {}
                }
            }
            if rewire && bypass {
                // Open the new sources' subscriptions (from tick `next` on: in lockstep the
                // broker holds the clock, so none of them has published it yet), close those
                // no longer needed.
                let nb = BypassPlan::new(&f, i, &dead);
                if nb != bp {
                    leads.retain(|l| nb.sources.contains(&l.dense));
                    for &j in &nb.sources {
                        if !leads.iter().any(|l| l.dense == j) {
                            let lid = f.ids[j];
                            let mut inbox = Inbox::open(&node, &topics::desired(lid), format!("agent {lid}"), buffer)?;
                            inbox.lenient = true;
                            inbox.skip_to(next);
                            leads.push(Lead { inbox, dense: j, state: SourceState::default() });
                        }
                    }
                    if !primary && nb.plan && plan_in.is_none() {
                        let mut p = Box::new(Inbox::open(&node, &topics::plan(), "planner".into(), buffer)?);
                        p.lenient = true;
                        p.skip_to(next);
                        plan_in = Some(p);
                    } else if !primary && !nb.plan {
                        plan_in = None;
                    }
                    bp = nb;
                }
                wiring = Wiring::build(&node, spec, &f, i, &dead, Some(wiring))?;
            } else if rewire {
                let new_rw = if spec.policy == FaultPolicy::Reweight { safe_reweight(&f, i, &dead) } else { None };
                if new_rw != rw {
                    // Glide from the row flown so far (held or reweighted) into the new one:
                    // a second death in the same row never steps p_des (issue 9).
                    glide_from = rw.clone();
                    blend_from = Some(next);
                }
                rw = new_rw;
                wiring = Wiring::build(&node, spec, &f, i, &dead, Some(wiring))?;
                if wiring.orphan && lockstep && acks.is_none() {
                    // lockstep: pace by the broker's acks, as the planner does (window rule).
                    let svc = node
                        .service_builder(&topics::ack())
                        .publish_subscribe::<AckMsg>()
                        .open()
                        .map_err(ipc::ipc_err(&me, "open the ack service"))?;
                    acks = Some(svc.subscriber_builder().create().map_err(ipc::ipc_err(&me, "subscribe to acks"))?);
                    // Acks already sent are gone; what this agent published is at most a
                    // window ahead of the record, so count its last tick as recorded.
                    acked = next.checked_sub(1);
                }
                if wiring.orphan && !lockstep && plan_in.is_none() {
                    // No live leader left to pace this agent: follow the planner's ticks.
                    let mut p = Box::new(Inbox::open(&node, &topics::plan(), "planner".into(), buffer)?);
                    p.lenient = true;
                    plan_in = Some(p);
                }
            }
            ctl.confirm(&me)?;
        }
        let t0 = monotonic_ns();
        let out = Out { publisher: &publisher, wiring: &wiring, poll: spec.poll, me: &me, id };
        if primary {
            let Some(plan) = plan_in.as_mut() else { unreachable!("primary leaders subscribe to the plan") };
            plan.drain(&me, lockstep)?;
            if lockstep {
                while let Some(m) = plan.queue.pop_front() {
                    if m.tick < next {
                        continue; // a restarted planner repeating a tick already flown
                    }
                    let jet = step.from_plan(&f, &m);
                    notify_errors += out.publish(next, &m_header(&m), 0, &jet)?;
                    next = m.tick + 1;
                    prof.ticks += 1;
                }
            } else if let Some(m) = plan.newest.filter(|m| m.tick >= next) {
                holding = None;
                let jet = step.from_plan(&f, &m);
                notify_errors += out.publish(next, &m_header(&m), 0, &jet)?;
                next = m.tick + 1;
                prof.ticks += 1;
            } else if let Some(last) = plan.newest {
                // Realtime: the plan is late. Past the deadline (or once the planner is
                // announced dead), hold α: continue the prefilter with the last QP output.
                let due = last.origin_ns + (next - last.tick) * spec.period_ns();
                let late = monotonic_ns() >= due + spec.deadline_ns() - spec.period_ns().min(spec.deadline_ns());
                if (late || planner_dead) && next < spec.ticks {
                    if holding.is_none() {
                        seen.push(None, next, if planner_dead { "control" } else { "deadline" });
                        holding = Some(last);
                    }
                    while let Some(h) = holding.as_mut() {
                        let due = last.origin_ns + (h.tick + 1 - last.tick) * spec.period_ns();
                        if monotonic_ns() < due || h.tick + 1 >= spec.ticks {
                            break;
                        }
                        hold_plan(h, &hold_filter, &spec.scenario.trajectory, period_s);
                        let m = *h;
                        let jet = step.from_plan(&f, &m);
                        notify_errors += out.publish(next, &m_header(&m), flags::HOLD, &jet)?;
                        next = m.tick + 1;
                        prof.ticks += 1;
                        prof.stale += 1;
                    }
                }
            }
            prof.skipped = plan.skipped;
        } else if bypass {
            let period_ns = spec.period_ns();
            let deadline_ns = spec.deadline_ns();
            let io = BypassIo { f: &f, bp: &bp, out: &out, me: &me, period_s, period_ns, deadline_ns };
            let (published, failed) = if lockstep {
                io.lockstep(&mut leads, plan_in.as_deref_mut(), &mut bscratch, &mut next, spec.ticks)?
            } else {
                io.realtime(
                    &mut leads,
                    plan_in.as_deref_mut(),
                    &mut bscratch,
                    &mut next,
                    spec.ticks,
                    &mut first_seen_ns,
                )?
            };
            prof.ticks += published.0;
            prof.stale += published.1;
            notify_errors += failed;
            prof.skipped = leads.iter().map(|l| l.inbox.skipped).sum();
        } else if lockstep {
            for l in leads.iter_mut() {
                l.inbox.drain(&me, lockstep)?;
            }
            if let Some(a) = acks.as_ref() {
                while let Some(m) = a.receive().map_err(ipc::ipc_err(&me, "receive acks"))? {
                    acked = Some(m.payload().tick);
                }
            }
            if rejoin && prof.ticks == 0 {
                // A restarted agent joins at the newest tick all its leaders have in common.
                if let Some(k) = leads
                    .iter()
                    .map(|l| l.inbox.front_tick())
                    .collect::<Option<Vec<u64>>>()
                    .and_then(|v| v.into_iter().max())
                {
                    next = next.max(k);
                    for l in leads.iter_mut() {
                        l.inbox.skip_to(next);
                    }
                }
            }
            loop {
                for l in leads.iter_mut().filter(|l| l.state.ghosting()) {
                    l.inbox.skip_to(next);
                }
                let ready = leads
                    .iter()
                    .all(|l| l.inbox.front_tick() == Some(next) || (l.state.ghosting() && l.inbox.newest.is_some()));
                // An orphan (no live leader) is paced like the planner: by the broker's acks.
                let paced = !wiring.orphan || next < spec.window || acked.is_some_and(|a| a + spec.window >= next);
                if !ready || !paced || next >= spec.ticks {
                    break;
                }
                let mut h: Option<Header> = None;
                jets.clear();
                live.clear();
                for l in leads.iter_mut() {
                    if l.inbox.front_tick() == Some(next) {
                        let Some(m) = l.inbox.queue.pop_front() else { unreachable!("front checked") };
                        l.state.got_real();
                        h.get_or_insert(Header { tick: next, t: m.t, origin_ns: m.origin_ns });
                        jets.push(m.jet3());
                        live.push(true);
                    } else {
                        let g = l.state.ghost(l.inbox.newest.as_ref(), next, omega, period_s);
                        jets.push(g.unwrap_or_default());
                        live.push(false);
                    }
                }
                let h = h.unwrap_or(Header { tick: next, t: next as f64 * period_s, origin_ns: 0 });
                let glide = blend_from.map(|k0| (next.saturating_sub(k0) as f64 * period_s, blend_s));
                let (jet, flag) = compose_row(&mut step, &f, rw.as_deref(), glide_from.as_deref(), glide, &jets, &live);
                notify_errors += out.publish(next, &h, flag, &jet)?;
                next += 1;
                prof.ticks += 1;
            }
            // A live leader ahead of another means a sample went missing somewhere.
            if let Some(l) = leads
                .iter()
                .find(|l| !l.state.ghosting() && !l.inbox.lenient && l.inbox.front_tick().is_some_and(|k| k < next))
            {
                return Err(NodeError::SampleLost {
                    node: me.clone(),
                    from: l.inbox.from.clone(),
                    expected: next,
                    got: l.inbox.front_tick().unwrap_or(0),
                });
            }
        } else {
            // Realtime: act on the newest data; wait for every live leader of the newest
            // tick until the deadline, then extrapolate the late ones; dead ones are ghosts.
            for l in leads.iter_mut() {
                l.inbox.drain(&me, lockstep)?;
            }
            if let Some(p) = plan_in.as_mut() {
                p.drain(&me, false)?;
            }
            let target = leads
                .iter()
                .filter(|l| !l.state.ghosting() || l.inbox.newest.is_some_and(|m| m.tick >= next))
                .filter_map(|l| l.inbox.newest.map(|m| m.tick))
                .chain(plan_in.as_ref().and_then(|p| p.newest).filter(|_| wiring.orphan).map(|m| m.tick))
                .max();
            if let Some(target) = target.filter(|&k| k >= next && k < spec.ticks) {
                let now = monotonic_ns();
                let seen_ns = *first_seen_ns.get_or_insert(now);
                let complete =
                    leads.iter().all(|l| l.state.ghosting() || l.inbox.newest.is_some_and(|m| m.tick >= target));
                let all_present = leads.iter().all(|l| l.inbox.newest.is_some());
                if all_present && (complete || now.saturating_sub(seen_ns) >= spec.deadline_ns()) {
                    let mut flag = 0;
                    jets.clear();
                    live.clear();
                    let mut h: Option<Header> = None;
                    for l in leads.iter_mut() {
                        let Some(m) = l.inbox.newest else { unreachable!("all present") };
                        if m.tick >= target && (!l.state.ghosting() || m.tick == target) {
                            l.state.got_real();
                            h.get_or_insert(Header { tick: target, t: m.t, origin_ns: m.origin_ns });
                            jets.push(m.jet3());
                            live.push(true);
                        } else if l.state.ghosting() {
                            jets.push(l.state.ghost(Some(&m), target, omega, period_s).unwrap_or_default());
                            live.push(false);
                        } else {
                            flag = flags::STALE_INPUT;
                            jets.push(m.jet3().taylor(target as f64 * period_s - m.t));
                            live.push(true);
                        }
                    }
                    if flag != 0 {
                        prof.stale += 1;
                    }
                    let h = h.unwrap_or(Header { tick: target, t: target as f64 * period_s, origin_ns: 0 });
                    let glide = blend_from.map(|k0| (target.saturating_sub(k0) as f64 * period_s, blend_s));
                    let (jet, f2) =
                        compose_row(&mut step, &f, rw.as_deref(), glide_from.as_deref(), glide, &jets, &live);
                    notify_errors += out.publish(next, &h, flag | f2, &jet)?;
                    next = target + 1;
                    first_seen_ns = None;
                    prof.ticks += 1;
                }
            }
            prof.skipped = leads.iter().map(|l| l.inbox.skipped).sum();
        }
        prof.compute_ns += monotonic_ns() - t0;
    };
    prof.cpu_ns = ipc::thread_cpu_ns() - cpu0;
    prof.end = end.into();
    prof.extra = serde_json::json!({ "faults_seen": seen.json(), "notify_errors": notify_errors });
    Ok(prof)
}

/// The `bypass` composition of a led agent, per clock (see [`BypassPlan`]): the shell's
/// ports and the plan, nothing else.
struct BypassIo<'a> {
    f: &'a Formation,
    bp: &'a BypassPlan,
    out: &'a Out<'a>,
    me: &'a str,
    period_s: f64,
    period_ns: u64,
    deadline_ns: u64,
}

impl BypassIo<'_> {
    /// Lockstep: every tick whose inputs (every source's jet and, if needed, the plan) are in,
    /// composed exactly. Returns ((ticks, stale ticks), failed notifications).
    fn lockstep(
        &self,
        leads: &mut [Lead],
        mut plan: Option<&mut Inbox<PlanMsg>>,
        scratch: &mut [Jet3],
        next: &mut u64,
        ticks: u64,
    ) -> Result<((u64, u64), u64), NodeError> {
        for l in leads.iter_mut() {
            l.inbox.drain(self.me, true)?;
        }
        if let Some(p) = plan.as_deref_mut() {
            p.drain(self.me, true)?;
        }
        let (mut n, mut failed) = (0, 0);
        while *next < ticks {
            let k = *next;
            for l in leads.iter_mut().filter(|l| l.inbox.lenient) {
                l.inbox.skip_to(k);
            }
            if let Some(p) = plan.as_deref_mut() {
                p.skip_to(k);
            }
            let ready = leads.iter().all(|l| l.inbox.front_tick() == Some(k))
                && plan.as_deref().is_none_or(|p| p.front_tick() == Some(k));
            if !ready {
                // A live source ahead of another means a sample went missing somewhere.
                if let Some(l) = leads.iter().find(|l| !l.inbox.lenient && l.inbox.front_tick().is_some_and(|t| t < k))
                {
                    return Err(NodeError::SampleLost {
                        node: self.me.to_string(),
                        from: l.inbox.from.clone(),
                        expected: k,
                        got: l.inbox.front_tick().unwrap_or(0),
                    });
                }
                break;
            }
            let mut h: Option<Header> = None;
            for l in leads.iter_mut() {
                let Some(m) = l.inbox.queue.pop_front() else { unreachable!("front checked") };
                h.get_or_insert(Header { tick: k, t: m.t, origin_ns: m.origin_ns });
                scratch[l.dense] = m.jet3();
            }
            let pm = plan.as_deref_mut().and_then(|p| p.queue.pop_front());
            if let Some(m) = &pm {
                h.get_or_insert(m_header(m));
            }
            let s = pm.map(|m| m.s()).unwrap_or_default();
            let alpha: &[mlcd_common::jet::Jet1] = pm.as_ref().map(|m| m.alpha()).unwrap_or(&[]);
            let jet = self.bp.compose(self.f, alpha, &s, scratch);
            let h = h.unwrap_or(Header { tick: k, t: k as f64 * self.period_s, origin_ns: 0 });
            failed += self.out.publish(k, &h, 0, &jet)?;
            *next = k + 1;
            n += 1;
        }
        Ok(((n, 0), failed))
    }

    /// Realtime: the newest tick any source brought, once every source has it or the input
    /// deadline after the first arrival passed (late sources extrapolated to that tick).
    fn realtime(
        &self,
        leads: &mut [Lead],
        mut plan: Option<&mut Inbox<PlanMsg>>,
        scratch: &mut [Jet3],
        next: &mut u64,
        ticks: u64,
        first_seen_ns: &mut Option<u64>,
    ) -> Result<((u64, u64), u64), NodeError> {
        for l in leads.iter_mut() {
            l.inbox.drain(self.me, false)?;
        }
        if let Some(p) = plan.as_deref_mut() {
            p.drain(self.me, false)?;
        }
        let target = leads
            .iter()
            .filter_map(|l| l.inbox.newest.map(|m| m.tick))
            .chain(plan.as_deref().and_then(|p| p.newest).map(|m| m.tick))
            .max();
        let Some(target) = target.filter(|&k| k >= *next && k < ticks) else { return Ok(((0, 0), 0)) };
        let now = monotonic_ns();
        let seen_ns = *first_seen_ns.get_or_insert(now);
        let complete = leads.iter().all(|l| l.inbox.newest.is_some_and(|m| m.tick >= target))
            && plan.as_deref().is_none_or(|p| p.newest.is_some_and(|m| m.tick >= target));
        let all_present =
            leads.iter().all(|l| l.inbox.newest.is_some()) && plan.as_deref().is_none_or(|p| p.newest.is_some());
        let _ = self.period_ns;
        if !(all_present && (complete || now.saturating_sub(seen_ns) >= self.deadline_ns)) {
            return Ok(((0, 0), 0));
        }
        let t = target as f64 * self.period_s;
        let mut stale = false;
        let mut h: Option<Header> = None;
        for l in leads.iter() {
            let Some(m) = l.inbox.newest else { unreachable!("all present") };
            if m.tick == target {
                h.get_or_insert(Header { tick: target, t: m.t, origin_ns: m.origin_ns });
                scratch[l.dense] = m.jet3();
            } else {
                stale = true;
                scratch[l.dense] = m.jet3().taylor(t - m.t);
            }
        }
        let pm = plan.as_deref().and_then(|p| p.newest);
        let (alpha, s) = match pm {
            Some(m) if m.tick == target => (m.alpha().to_vec(), m.s()),
            Some(m) => {
                stale = true;
                let dt = t - m.t;
                (m.alpha().iter().map(|a| mlcd_common::jet::taylor1(a, dt)).collect(), m.s().taylor(dt))
            }
            None => (Vec::new(), Jet3::default()),
        };
        if let Some(m) = pm.filter(|m| m.tick == target) {
            h.get_or_insert(m_header(&m));
        }
        let jet = self.bp.compose(self.f, &alpha, &s, scratch);
        let h = h.unwrap_or(Header { tick: target, t, origin_ns: 0 });
        let failed = self.out.publish(*next, &h, if stale { flags::STALE_INPUT } else { 0 }, &jet)?;
        *next = target + 1;
        *first_seen_ns = None;
        Ok(((1, u64::from(stale)), failed))
    }
}

/// Lockstep wait bound while some source is dead (an orphan paced by acks also polls them at
/// this rate) (see [`run`]).
pub const DEGRADED_WAIT: Duration = Duration::from_millis(5);

/// Duration of the reweight glide in prefilter time constants: `T_b = 5/ω`.
pub const REWEIGHT_GLIDE_BANDWIDTHS: f64 = 5.0;

use crate::step::agent::compose_row;
pub use crate::step::agent::{hold_plan, AgentStep};
pub use mlcd_common::faults::glide_weight;

struct Header {
    tick: u64,
    t: f64,
    origin_ns: u64,
}

fn m_header(m: &PlanMsg) -> Header {
    Header { tick: m.tick, t: m.t, origin_ns: m.origin_ns }
}

struct Out<'a> {
    publisher: &'a iceoryx2::port::publisher::Publisher<Svc, JetMsg, ()>,
    wiring: &'a Wiring,
    poll: bool,
    me: &'a str,
    id: u32,
}

impl Out<'_> {
    /// Publishes a jet and rings whom it completes. Returns how many notifications failed
    /// (a follower that just died): counted, never fatal.
    fn publish(&self, from: u64, h: &Header, flags: u32, jet: &Jet3) -> Result<u64, NodeError> {
        let msg = JetMsg {
            tick: h.tick,
            t: h.t,
            origin_ns: h.origin_ns,
            publish_ns: monotonic_ns(),
            sender: self.id,
            flags,
            jet: jet.d,
        };
        self.publisher.send_copy(msg).map_err(ipc::ipc_err(self.me, "publish my desired jet"))?;
        let w = self.wiring;
        // Ring a wakee with several wakers only if this is the last of them for the tick.
        let last = |ring: Ring, expected: u64| match &w.barrier {
            Some(b) if expected > 1 => b.arrive_range(ring, from, h.tick, expected),
            _ => true,
        };
        let mut failed = 0;
        for (d, n, wakers) in &w.notify {
            if last(Ring::Agent(*d), *wakers) && n.notify_with_custom_event_id(EventId::new(events::DATA)).is_err() {
                failed += 1;
            }
        }
        if let Some(n) = &w.physics {
            if last(Ring::Physics, w.leaves)
                && !self.poll
                && n.notify_with_custom_event_id(EventId::new(events::DATA)).is_err()
            {
                failed += 1;
            }
        }
        Ok(failed)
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
