//! The in-run transport probe (`mlcd run --probe`): one extra node that subscribes to the
//! planner's topic exactly like a primary leader and is notified by the planner with them,
//! but does no work: its one-way latency (planner publish → probe awake with the sample) is
//! the raw iceoryx2 hop at the same rate, under the same load, in the same run — the floor
//! the swarm's per-hop latency is compared with.

use crate::ipc::{self, Control, NodeError, Profile, StopFlag, Svc, Woke};
use crate::spec::{NodeKind, RunSpec};
use iceoryx2::prelude::*;
use mlcd_common::naming::topics;
use mlcd_common::wire::{monotonic_ns, PlanMsg};

/// Runs the probe until the broker stops the run; its profile's `extra.raw_hop_ns` holds one
/// one-way latency per planner tick.
pub fn run(spec: &RunSpec, stop: &StopFlag) -> Result<Profile, NodeError> {
    let kind = NodeKind::Probe;
    let me = kind.node_name();
    let node = ipc::create_node(spec, kind)?;
    let plan = node
        .service_builder(&topics::plan())
        .publish_subscribe::<PlanMsg>()
        .open()
        .map_err(ipc::ipc_err(&me, "open the plan service"))?;
    let pname = PortName::new(&me).map_err(ipc::ipc_err(&me, "name the port"))?;
    let sub = plan
        .subscriber_builder()
        .buffer_size(spec.limits.buffer)
        .name(&pname)
        .create()
        .map_err(ipc::ipc_err(&me, "subscribe to the plan"))?;
    let wake = ipc::listener(&node, &topics::probe(0))?;
    let (mut ctl, ctl_listener) = Control::open(&node, u32::MAX)?;
    let ws = WaitSetBuilder::new().create::<Svc>().map_err(ipc::ipc_err(&me, "create the WaitSet"))?;
    let _g1 = ws.attach_notification(&wake).map_err(ipc::ipc_err(&me, "attach my listener"))?;
    let _g2 = ws.attach_notification(&ctl_listener).map_err(ipc::ipc_err(&me, "attach the control listener"))?;
    let _g3 = ws.attach_interval(ipc::SAFETY_INTERVAL).map_err(ipc::ipc_err(&me, "attach the safety interval"))?;
    ipc::announce_ready(&node)?;
    let mut prof = Profile { node: me.clone(), ..Profile::default() };
    let cpu0 = ipc::thread_cpu_ns();
    let mut hops: Vec<u64> = Vec::with_capacity(spec.ticks as usize);
    let end = loop {
        if ipc::wait_once(&node, &ws, spec.poll, None, stop, &mut prof)? == Woke::Terminate {
            break "terminated";
        }
        let now = monotonic_ns();
        wake.try_wait(|_| {}).map_err(ipc::ipc_err(&me, "drain my listener"))?;
        while let Some(s) = sub.receive().map_err(ipc::ipc_err(&me, "receive the plan"))? {
            hops.push(now.saturating_sub(s.payload().origin_ns));
            prof.ticks += 1;
        }
        ctl.poll(&ctl_listener, &me)?;
        if ctl.stop {
            break "done";
        }
    };
    prof.cpu_ns = ipc::thread_cpu_ns() - cpu0;
    prof.end = end.into();
    prof.extra = serde_json::json!({ "raw_hop_ns": hops });
    Ok(prof)
}
