//! The in-run transport probe (`mlcd run --probe`): one extra node that subscribes to the
//! planner's topic exactly like a primary leader and is notified by the planner with them,
//! but does no work: its one-way latency (planner publish → probe awake with the sample) is
//! the raw iceoryx2 hop at the same rate, under the same load, in the same run — the floor
//! the swarm's per-hop latency is compared with.

use crate::ipc::{self, Control, NodeError, Profile, StopFlag, Transport, Woke};
use crate::spec::{NodeKind, RunSpec};
use mlcd_common::naming::topics;
use mlcd_common::wire::{monotonic_ns, PlanMsg};

/// Runs the probe until the broker stops the run; its profile's `extra.raw_hop_ns` holds one
/// one-way latency per planner tick.
pub fn run<S: Transport>(spec: &RunSpec, stop: &StopFlag) -> Result<Profile, NodeError> {
    let kind = NodeKind::Probe;
    let me = kind.node_name();
    let node = ipc::create_node::<S>(spec, kind, stop)?;
    let sub = ipc::subscriber::<S, PlanMsg>(&node, &topics::plan(), spec.limits.buffer)?;
    let wake = ipc::listener(&node, &topics::probe(0))?;
    let (mut ctl, ctl_listener) = Control::open(&node, u32::MAX)?;
    let ws = ipc::wait_set(&me, ipc::signal_mode(stop))?;
    let _guards = ipc::attach_wakers(&me, &ws, &wake, ctl_listener.as_ref(), None)?;
    ipc::announce_ready(&node)?;
    let mut prof = Profile { node: me.clone(), ..Profile::default() };
    let cpu0 = ipc::thread_cpu_ns();
    let mut hops: Vec<u64> = Vec::with_capacity(spec.ticks as usize);
    let end = loop {
        if ipc::wait_watching(&node, &ws, spec.poll, None, stop, &mut prof, |_| false)?.0 == Woke::Terminate {
            break "terminated";
        }
        let now = monotonic_ns();
        wake.try_wait(|_| {}).map_err(ipc::ipc_err(&me, "drain my listener"))?;
        while let Some(s) = sub.receive().map_err(ipc::ipc_err(&me, "receive the plan"))? {
            hops.push(now.saturating_sub(s.payload().origin_ns));
            prof.ticks += 1;
        }
        ctl.poll(ctl_listener.as_ref(), &me)?;
        if ctl.stop {
            break "done";
        }
    };
    prof.cpu_ns = ipc::thread_cpu_ns() - cpu0;
    prof.end = end.into();
    prof.extra = serde_json::json!({ "raw_hop_ns": hops });
    Ok(prof)
}
