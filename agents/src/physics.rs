//! The physics node: hosts every vehicle (plant + onboard controller), steps them with the
//! agents' desired jets and publishes their states and tracking errors.
//!
//! lockstep: tick k is stepped once every agent's jet of tick k is in, with exactly those
//! jets, through the same [`World::advance`] as the reference simulation. realtime: tick k is
//! stepped when every jet of tick k is in or the deadline after the first one passed; a late
//! agent's newest jet is extrapolated to t_k (its vehicle keeps flying its last command).

use crate::fault::{Seen, SourceState};
use crate::ipc::{self, events, Control, Inbox, NodeError, Profile, StopFlag, Svc, Woke};
use crate::spec::{Clock, NodeKind, RunSpec};
use crate::step::choice::{Event, Lag};
pub use crate::step::physics::{Wreck, REJOIN_SPEED};
use iceoryx2::prelude::*;
use mlcd_common::engine::World;
use mlcd_common::faults::{Failsafe, FailsafeMode, FaultPolicy};
use mlcd_common::formation::Formation;
use mlcd_common::jet::Jet3;
use mlcd_common::naming::topics;
use mlcd_common::wire::{control, monotonic_ns, JetMsg, TelemetryHeader, VehicleWire};
use std::time::Duration;

/// Runs physics until the broker stops the run (or a termination request arrives).
pub fn run(spec: &RunSpec, stop: &StopFlag) -> Result<Profile, NodeError> {
    let kind = NodeKind::Physics;
    let me = kind.node_name();
    let setup = |what: String| NodeError::Setup { node: me.clone(), what };
    let f = Formation::new(&spec.scenario).map_err(|e| setup(e.to_string()))?;
    let n = f.len();
    let node = ipc::create_node(spec, kind)?;
    let lockstep = spec.clock == Clock::Lockstep;

    let mut inputs: Vec<Inbox<JetMsg>> = Vec::with_capacity(n);
    for &id in &f.ids {
        inputs.push(Inbox::open(&node, &topics::desired(id), format!("agent {id}"), spec.limits.buffer)?);
    }
    if stop.rejoin() {
        return Err(setup("physics cannot rejoin a run: its death ends the world".into()));
    }
    // Faults (issues 5, 9): a dead agent's vehicle flies its failsafe ([`Wreck`]) and stays
    // in the collision checks; a restarted agent's stream is used again from the first tick
    // it publishes, entered by a C⁴ glide from the held state.
    let mut states: Vec<SourceState> = vec![SourceState::default(); n];
    let failsafe = Failsafe::of(&spec.scenario).map_err(|e| setup(e.to_string()))?;
    let land = failsafe.mode == FailsafeMode::Land && spec.policy != FaultPolicy::Restart;
    let mut wreck =
        Wreck::new(n, failsafe, spec.scenario.planner.smoothing_bandwidth, 1.0 / spec.scenario.planner.rate_hz);
    let mut seen = Seen::default();
    let period_s = 1.0 / spec.scenario.planner.rate_hz;
    let omega = spec.scenario.planner.smoothing_bandwidth;
    let tel = node
        .service_builder(&topics::telemetry())
        .publish_subscribe::<[VehicleWire]>()
        .user_header::<TelemetryHeader>()
        .open()
        .map_err(ipc::ipc_err(&me, "open the telemetry service"))?;
    let publisher =
        tel.publisher_builder().initial_max_slice_len(n).create().map_err(ipc::ipc_err(&me, "publish telemetry"))?;
    let to_broker = ipc::notifier(&node, &topics::broker_wake())?;
    let wake = ipc::listener(&node, &topics::physics_wake())?;
    let (mut ctl, ctl_listener) = Control::open(&node, mlcd_common::wire::node_code(None, true))?;
    let ws = WaitSetBuilder::new().create::<Svc>().map_err(ipc::ipc_err(&me, "create the WaitSet"))?;
    let deadline = Duration::from_nanos(spec.deadline_ns());
    let _g1 = if lockstep { ws.attach_notification(&wake) } else { ws.attach_deadline(&wake, deadline) }
        .map_err(ipc::ipc_err(&me, "attach my listener"))?;
    let _g2 = ws.attach_notification(&ctl_listener).map_err(ipc::ipc_err(&me, "attach the control listener"))?;
    let _g3 = ws.attach_interval(ipc::SAFETY_INTERVAL).map_err(ipc::ipc_err(&me, "attach the safety interval"))?;
    ipc::announce_ready(&node)?;
    // Realtime: record every decision; replay: make the recorded ones (issue 14.4).
    let (mut log, script) = crate::choices::setup(spec, &me, n)?;
    let mut script: Option<std::collections::VecDeque<Event>> = script.map(Into::into);
    if script.is_some() {
        // Realtime streams have gaps: keep every message until its recorded use.
        for b in inputs.iter_mut() {
            b.lenient = true;
        }
    }
    let mut lags: Vec<Lag> = Vec::new();

    let mut world: Option<World> = None;
    let mut desired = vec![Jet3::default(); n];
    let mut used = vec![(0u64, 0u64); n]; // (jet tick, publish ns) per vehicle
    let mut prof = Profile { node: me.clone(), ..Profile::default() };
    let cpu0 = ipc::thread_cpu_ns();
    let mut next: u64 = 0;
    let mut wakeups_this_tick = 0u32;
    let mut first_seen_ns: Option<u64> = None;
    let end = loop {
        let degraded = lockstep && states.iter().any(|s| s.ghosting());
        let timeout = if degraded || script.is_some() { Some(crate::agent::DEGRADED_WAIT) } else { None };
        let (woke, control) = ipc::wait_watching(&node, &ws, spec.poll, timeout, stop, &mut prof, |id| {
            id.has_event_from(&_g2) || id.has_event_from(&_g3)
        })?;
        if woke == Woke::Terminate {
            break "terminated";
        }
        wakeups_this_tick += 1;
        wake.try_wait(|_| {}).map_err(ipc::ipc_err(&me, "drain my listener"))?;
        // Control only when its listener or the safety interval fired (or every spin when
        // polling): it costs a syscall, and the hot path wakes once per tick.
        if control || spec.poll || degraded {
            ctl.poll(&ctl_listener, &me)?;
        }
        if ctl.stop {
            break if next >= spec.ticks { "done" } else { "stopped" };
        }
        let noticed = !ctl.notices.is_empty();
        for notice in std::mem::take(&mut ctl.notices) {
            if script.is_some() {
                continue; // replay: the recorded notices apply where they applied
            }
            let d = f.index.get(&notice.target).copied();
            let sample = d.and_then(|d| inputs[d].newest.map(|m| m.tick));
            if let Some(l) = log.as_mut() {
                l.notice(next, notice.kind, notice.target, sample);
            }
            let z = d.and_then(|d| inputs[d].newest.map(|m| m.jet3().pos()[2]));
            apply_notice(
                &f,
                (notice.kind, notice.target, z),
                next,
                land,
                &mut states,
                &mut inputs,
                &mut wreck,
                &mut seen,
            );
        }
        if noticed {
            ctl.confirm(&me)?;
        }
        let t0 = monotonic_ns();
        for inbox in inputs.iter_mut() {
            inbox.drain(&me, lockstep)?;
        }
        loop {
            if next >= spec.ticks {
                break;
            }
            let mut stale = 0u32;
            let (origin_ns, t_k);
            // Replay: the recorded notices due now, then the samples the tick used.
            let mut chosen: Option<Vec<Option<JetMsg>>> = None;
            if let Some(sc) = script.as_mut() {
                match sc.front().cloned() {
                    None => break,
                    Some(Event::Notice { kind, target, sample, .. }) => {
                        let d = f.index.get(&target).copied();
                        let z = match (d, sample) {
                            (Some(d), Some(k)) => match take_at(&mut inputs[d], k) {
                                Some(m) => Some(m.jet3().pos()[2]),
                                None => break, // not arrived yet
                            },
                            _ => None,
                        };
                        apply_notice(
                            &f,
                            (kind, target, z),
                            next,
                            land,
                            &mut states,
                            &mut inputs,
                            &mut wreck,
                            &mut seen,
                        );
                        sc.pop_front();
                        continue;
                    }
                    Some(Event::Tick(c)) => {
                        if c.tick != next {
                            return Err(setup(format!("replay: the record steps tick {} where {next} is due", c.tick)));
                        }
                        let picked: Vec<Option<JetMsg>> =
                            inputs.iter_mut().enumerate().map(|(i, b)| take_at(b, c.sample(i as u16))).collect();
                        if let Some(i) = picked.iter().position(Option::is_none) {
                            // A recorded sample has not arrived yet, or it was lost.
                            let (b, k) = (&inputs[i], c.sample(i as u16));
                            if b.newest.is_some_and(|m| m.tick > k) && !b.queue.iter().any(|m| m.tick == k) {
                                return Err(NodeError::SampleLost {
                                    node: me.clone(),
                                    from: b.from.clone(),
                                    expected: k,
                                    got: k + 1,
                                });
                            }
                            break;
                        }
                        sc.pop_front();
                        chosen = Some(picked);
                    }
                }
            }
            if lockstep && chosen.is_none() {
                for (b, st) in inputs.iter_mut().zip(&states) {
                    if st.ghosting() {
                        b.skip_to(next);
                    }
                }
                let ready = |b: &Inbox<JetMsg>, st: &SourceState| {
                    b.front_tick() == Some(next) || (st.ghosting() && b.newest.is_some())
                };
                if !inputs.iter().zip(&states).all(|(b, st)| ready(b, st)) {
                    if let Some(b) = inputs
                        .iter()
                        .zip(&states)
                        .find(|(b, st)| !st.ghosting() && !b.lenient && b.front_tick().is_some_and(|k| k < next))
                        .map(|(b, _)| b)
                    {
                        return Err(NodeError::SampleLost {
                            node: me.clone(),
                            from: b.from.clone(),
                            expected: next,
                            got: b.front_tick().unwrap_or(0),
                        });
                    }
                    break;
                }
                let mut o = 0;
                let mut t = next as f64 * period_s;
                for (i, b) in inputs.iter_mut().enumerate() {
                    if b.front_tick() == Some(next) {
                        let Some(m) = b.queue.pop_front() else { unreachable!("checked above") };
                        if states[i].rejoining {
                            wreck.rejoin(i, next, &desired[i]);
                        }
                        states[i].got_real();
                        desired[i] = wreck.glide(i, next, m.jet3());
                        used[i] = (m.tick, m.publish_ns);
                        o = m.origin_ns;
                        t = m.t;
                    } else {
                        let Some(g) = states[i].ghost(b.newest.as_ref(), next, omega, period_s) else {
                            unreachable!("ready checked a sample exists")
                        };
                        desired[i] = wreck.fly(i, next, g);
                        stale += 1;
                    }
                }
                origin_ns = o;
                t_k = t;
            } else {
                // realtime: newest data; all of tick `next`, or the deadline passed (replay:
                // the recorded samples).
                let replayed = chosen.is_some();
                let newest: Vec<Option<JetMsg>> = chosen.unwrap_or_else(|| inputs.iter().map(|b| b.newest).collect());
                let Some(lead) = newest
                    .iter()
                    .zip(&states)
                    .filter(|(_, st)| !st.ghosting())
                    .filter_map(|(m, _)| m.filter(|m| m.tick >= next))
                    .min_by_key(|m| m.tick)
                else {
                    break;
                };
                let now = monotonic_ns();
                let seen = *first_seen_ns.get_or_insert(now);
                let complete =
                    newest.iter().zip(&states).all(|(m, st)| st.ghosting() || m.is_some_and(|m| m.tick >= next));
                let all_present = newest.iter().all(|m| m.is_some());
                // Vehicles start on the trajectory of tick 0: wait for all of it.
                let late_ok = next > 0 && all_present && now.saturating_sub(seen) >= spec.deadline_ns();
                if !(complete || late_ok || replayed) {
                    break;
                }
                let t = next as f64 / spec.scenario.planner.rate_hz;
                lags.clear();
                for (i, m) in newest.iter().enumerate() {
                    let Some(m) = m else { unreachable!("all present") };
                    if m.tick != next {
                        lags.push(Lag { input: i as u16, lag: (next as i64 - m.tick as i64) as i32 });
                    }
                    if m.tick == next {
                        if states[i].rejoining {
                            wreck.rejoin(i, next, &desired[i]);
                        }
                        states[i].got_real();
                        desired[i] = wreck.glide(i, next, m.jet3());
                    } else if states[i].ghosting() {
                        let g = states[i].ghost(Some(m), next, omega, period_s).unwrap_or(desired[i]);
                        desired[i] = wreck.fly(i, next, g);
                        stale += 1;
                    } else {
                        desired[i] = m.jet3().taylor(t - m.t);
                        stale += 1;
                    }
                    used[i] = (m.tick, m.publish_ns);
                }
                origin_ns = if lead.tick == next { lead.origin_ns } else { 0 };
                t_k = t;
                first_seen_ns = None;
            }
            let received_ns = monotonic_ns();
            if world.is_none() {
                world = Some(World::new(&spec.scenario, &f, &desired).map_err(|e| setup(e.to_string()))?);
            }
            let Some(w) = world.as_mut() else { unreachable!("just created") };
            // A landed wreck is parked on the ground, rotors stopped (issue 9 §2).
            if land {
                for i in 0..n {
                    if wreck.landed(i, next) {
                        w.park(i, wreck.ground_z());
                    }
                }
            }
            let rec = w.advance(next, &desired).map_err(|e| setup(e.to_string()))?;
            let header = TelemetryHeader {
                tick: next,
                t: t_k,
                origin_ns,
                received_ns,
                done_ns: monotonic_ns(),
                err_max: rec.err_max,
                err_mean: rec.err_mean,
                min_distance: rec.min_distance,
                n: n as u32,
                wakeups: wakeups_this_tick,
                stale,
                min_pair_a: rec.min_pair.0,
                min_pair_b: rec.min_pair.1,
                pad: 0,
            };
            let mut sample = publisher.loan_slice_uninit(n).map_err(ipc::ipc_err(&me, "loan a telemetry sample"))?;
            *sample.user_header_mut() = header;
            let sample = sample.write_from_fn(|i| {
                let v = &rec.vehicles[i];
                VehicleWire {
                    des: v.des,
                    pos: v.pos,
                    err: v.err,
                    rotors: v.rotors,
                    thrust: v.thrust,
                    published_ns: used[i].1,
                    jet_tick: used[i].0,
                    fault: v.faults,
                    agent: f.ids[i],
                }
            });
            sample.send().map_err(ipc::ipc_err(&me, "publish telemetry"))?;
            to_broker
                .notify_with_custom_event_id(EventId::new(events::DATA))
                .map_err(ipc::ipc_err(&me, "notify the broker"))?;
            if let Some(l) = log.as_mut() {
                l.tick(next, false, &lags);
            }
            prof.ticks += 1;
            prof.stale += u64::from(stale);
            wakeups_this_tick = 0;
            next += 1;
        }
        prof.compute_ns += monotonic_ns() - t0;
    };
    prof.skipped = inputs.iter().map(|b| b.skipped).sum();
    if let Some(w) = &world {
        // The world's controller-fault events, exactly as `mlcd sim` reports them.
        let events: Vec<serde_json::Value> = w
            .fault_events
            .iter()
            .map(|e| serde_json::json!({"tick": e.k, "agent": e.agent, "fault": e.fault.to_string()}))
            .collect();
        prof.extra = serde_json::json!({ "controller_fault_events": events, "controller_fault_count": w.fault_count });
    }
    prof.extra["faults_seen"] = seen.json();
    prof.extra["choices_overflow"] = log.as_ref().map_or(0, |l| l.overflow).into();
    prof.cpu_ns = ipc::thread_cpu_ns() - cpu0;
    prof.end = end.into();
    Ok(prof)
}

/// Applies a fault notice `(kind, target, z)` at tick `next`: a dead agent's vehicle flies its
/// failsafe from its newest jet (at height `z`), a restarted one glides back.
#[allow(clippy::too_many_arguments)]
fn apply_notice(
    f: &Formation,
    (kind, target, z): (u32, u32, Option<f64>),
    next: u64,
    land: bool,
    states: &mut [SourceState],
    inputs: &mut [Inbox<JetMsg>],
    wreck: &mut Wreck,
    seen: &mut Seen,
) {
    let Some(&d) = f.index.get(&target) else { return };
    match kind {
        control::AGENT_DEAD if !states[d].dead => {
            states[d].dead = true;
            inputs[d].lenient = true;
            seen.push(Some(target), next, "control");
            if land {
                // From the tick the notice names on (lockstep: `next`), descend.
                wreck.land(d, next, z);
            }
        }
        control::AGENT_ALIVE if states[d].dead => {
            states[d].dead = false;
            states[d].rejoining = true;
            wreck.clear(d);
        }
        _ => {}
    }
}

/// Replay: the queued message of tick `k`, dropping older ones; `None` until it arrives.
fn take_at(b: &mut Inbox<JetMsg>, k: u64) -> Option<JetMsg> {
    b.skip_to(k);
    b.queue.front().filter(|m| m.tick == k).copied()
}
