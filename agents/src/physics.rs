//! The physics node: hosts every vehicle (plant + onboard controller), steps them with the
//! agents' desired jets and publishes their states and tracking errors.
//!
//! lockstep: tick k is stepped once every agent's jet of tick k is in, with exactly those
//! jets, through the same `World::advance` as the reference simulation. realtime: tick k is
//! stepped when every jet of tick k is in or the deadline after the first one passed; a late
//! agent's newest jet is extrapolated to t_k (its vehicle keeps flying its last command).
//! The rules are [`PhysicsStep`]'s; this module is its iceoryx2 shell.

use crate::agent::Sub;
use crate::ipc::{self, events, Control, NodeError, Profile, StopFlag, Transport, Woke};
use crate::spec::{NodeKind, RunSpec};
use crate::step::choice::Event;
pub use crate::step::physics::{PhysicsParams, PhysicsStep, Wreck, REJOIN_SPEED};
use iceoryx2::prelude::*;
use mlcd_common::formation::Formation;
use mlcd_common::naming::topics;
use mlcd_common::wire::{monotonic_ns, JetMsg, TelemetryHeader, VehicleWire};
use std::time::Duration;

/// Runs physics until the broker stops the run (or a termination request arrives).
///
/// The thin iceoryx2 shell of [`PhysicsStep`] (issue 9): it drains the agents' jet ports into
/// the step, hands it the broker's fault notices, and publishes the telemetry of every tick
/// the step returns. Every decision — which sample of each agent's jet a tick uses per clock,
/// the failsafe of dead vehicles, parking, the telemetry — is the step's
/// ([`crate::step::physics`]). A realtime run records each decision in the node's choice log
/// ([`crate::choices`]); a replay makes the recorded ones.
pub fn run<S: Transport>(spec: &RunSpec, stop: &StopFlag) -> Result<Profile, NodeError> {
    let kind = NodeKind::Physics;
    let me = kind.node_name();
    let setup = |what: String| NodeError::Setup { node: me.clone(), what };
    let f = Formation::new(&spec.scenario).map_err(|e| setup(e.to_string()))?;
    let n = f.len();
    let node = ipc::create_node::<S>(spec, kind, stop)?;

    let mut inputs: Vec<Sub<S, JetMsg>> = Vec::with_capacity(n);
    for &id in &f.ids {
        inputs.push(ipc::subscriber(&node, &topics::desired(id), spec.limits.buffer)?);
    }
    if stop.rejoin() {
        return Err(setup("physics cannot rejoin a run: its death ends the world".into()));
    }
    let mut step = PhysicsStep::new(&spec.scenario, f.clone(), me.clone(), PhysicsParams::of(spec))?;
    let tel = node
        .service_builder(&topics::telemetry())
        .publish_subscribe::<[VehicleWire]>()
        .user_header::<TelemetryHeader>()
        .open()
        .map_err(ipc::ipc_err(&me, "open the telemetry service"))?;
    let publisher =
        tel.publisher_builder().initial_max_slice_len(n).create().map_err(ipc::ipc_err(&me, "publish telemetry"))?;
    let to_broker = ipc::notifier(&node, &topics::broker_wake())?;
    // Thread mode: this thread listens to its doorbell ([`ipc::wake_listener`]) and waits on
    // it alone, without a WaitSet ([`ipc::wait_listener`]; the input deadline is then its
    // timeout, as for thread mode's agents). Process mode: the WaitSet as ever.
    let wake = ipc::wake_listener(&node, spec, &topics::physics_wake())?;
    let (mut ctl, ctl_listener) = Control::open(&node, mlcd_common::wire::node_code(None, true))?;
    let deadline = Duration::from_nanos(spec.deadline_ns());
    let ws = match &wake {
        ipc::WakeListener::Ice(_) => Some(ipc::wait_set::<S>(&me, ipc::signal_mode(stop))?),
        ipc::WakeListener::Bell(_) => None,
    };
    // No control listener (thread mode): every wake-up may bring control, polled at once.
    let guards = match &ws {
        Some(ws) => Some(ipc::attach_wakers(
            &me,
            ws,
            wake.iceoryx(&me)?,
            ctl_listener.as_ref(),
            (!step.lockstep()).then_some(deadline),
        )?),
        None => None,
    };
    let lockstep = step.lockstep();
    let bell_timeout = |t: Option<Duration>| if lockstep { t } else { Some(t.map_or(deadline, |t| t.min(deadline))) };
    ipc::announce_ready(&node)?;
    // Realtime: record every decision; replay: make the recorded ones (issue 14.4).
    let (mut log, script) = crate::choices::setup(spec, &me, n)?;
    if let Some(mut incarnations) = script {
        // Physics is never restarted (its death ends the world): one incarnation.
        if incarnations.len() != 1 {
            return Err(NodeError::Setup {
                node: me.clone(),
                what: format!("replay: {} incarnations of physics recorded, a run has one", incarnations.len()),
            });
        }
        step.replay(incarnations.pop().unwrap_or_default());
    }

    let mut prof = Profile { node: me.clone(), ..Profile::default() };
    let cpu0 = ipc::thread_cpu_ns();
    let mut wakeups_this_tick = 0u32;
    let mut clock = monotonic_ns;
    let end = loop {
        let degraded = step.degraded();
        let timeout = if degraded || step.replaying() { Some(crate::agent::DEGRADED_WAIT) } else { None };
        let (woke, control) = match (&ws, &guards) {
            (Some(ws), Some(g)) => {
                ipc::wait_watching(&node, ws, spec.poll, timeout, stop, &mut prof, |id| g.watched(id))?
            }
            _ => ipc::wait_listener(&node, &wake, spec.poll, bell_timeout(timeout), stop, &mut prof)?,
        };
        if woke == Woke::Terminate {
            break "terminated";
        }
        wakeups_this_tick += 1;
        let control = wake.drain(&me)? || control;
        // Control only when its listener or the safety interval fired (or every spin when
        // polling): it costs a syscall, and the hot path wakes once per tick.
        if control || spec.poll || degraded {
            ctl.poll(ctl_listener.as_ref(), &me)?;
        }
        if ctl.stop {
            break if step.next() >= spec.ticks { "done" } else { "stopped" };
        }
        if !ctl.notices.is_empty() {
            let notices = std::mem::take(&mut ctl.notices);
            for e in step.on_notices(notices.iter().map(|n| (n.kind, n.target))) {
                if let (Some(l), Event::Notice { at, kind, target, sample }) = (log.as_mut(), e) {
                    l.notice(at, kind, target, sample);
                }
            }
            ctl.confirm(&me)?;
        }
        let t0 = monotonic_ns();
        for (d, sub) in inputs.iter().enumerate() {
            while let Some(s) =
                sub.receive().map_err(ipc::ipc_err(&me, format_args!("receive from agent {}", f.ids[d])))?
            {
                let m = *s.payload();
                drop(s);
                step.push_jet(d, m)?;
            }
        }
        while let Some(tick) = step.step(&mut clock)? {
            let header = TelemetryHeader { wakeups: wakeups_this_tick, ..tick.header };
            let mut sample = publisher.loan_slice_uninit(n).map_err(ipc::ipc_err(&me, "loan a telemetry sample"))?;
            *sample.user_header_mut() = header;
            let sample = sample.write_from_fn(|i| tick.vehicles[i]);
            sample.send().map_err(ipc::ipc_err(&me, "publish telemetry"))?;
            to_broker
                .notify_with_custom_event_id(EventId::new(events::DATA))
                .map_err(ipc::ipc_err(&me, "notify the broker"))?;
            if let Some(l) = log.as_mut() {
                l.tick(header.tick, false, tick.lags);
            }
            wakeups_this_tick = 0;
        }
        prof.compute_ns += monotonic_ns() - t0;
    };
    prof.ticks = step.ticks;
    prof.stale = step.stale;
    prof.skipped = step.skipped();
    if let Some(w) = step.world() {
        // The world's controller-fault events, exactly as `mlcd sim` reports them.
        let events: Vec<serde_json::Value> = w
            .fault_events
            .iter()
            .map(|e| serde_json::json!({"tick": e.k, "agent": e.agent, "fault": e.fault.to_string()}))
            .collect();
        prof.extra = serde_json::json!({ "controller_fault_events": events, "controller_fault_count": w.fault_count });
    }
    prof.extra["faults_seen"] = step.seen.json();
    prof.extra["choices_overflow"] = log.as_ref().map_or(0, |l| l.overflow).into();
    prof.extra["doorbell"] = wake.stats_json();
    prof.cpu_ns = ipc::thread_cpu_ns() - cpu0;
    prof.end = end.into();
    Ok(prof)
}
