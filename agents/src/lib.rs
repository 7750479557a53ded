//! # mlcd-agents: the swarm's node programs
//!
//! One `run` function per node kind — [`agent`] (primary leader, interior leader or
//! follower, decided by the scenario), [`planner`], [`physics`] — each runnable as an OS
//! process (the hidden `mlcd node …` subcommand) or as a thread, with its own iceoryx2 node
//! either way, so the two modes share every line that matters. [`run_node`] dispatches.
//!
//! Layering rule: this crate uses `mlcd-common` only; the broker uses it.
#![allow(confusable_idents, mixed_script_confusables, uncommon_codepoints)]
#![warn(missing_docs)]

pub mod affinity;
pub mod agent;
pub mod barrier;
pub mod bell;
pub mod choices;
pub mod fault;
#[cfg(feature = "hosts")]
pub mod gateway;
pub mod ipc;
pub mod log;
pub mod physics;
pub mod planner;
pub mod probe;
pub mod sched;
pub mod shared;
pub mod spec;
pub mod step;

pub use ipc::{NodeError, Profile, StopFlag};
pub use spec::{Clock, NodeKind, RunSpec, Topology};

/// Runs one node to its end: the same call in a process and in a thread, on the iceoryx2
/// service variant `S` ([`ipc::Svc`] in a process of its own, [`ipc::LocalSvc`] as a thread
/// of the broker).
///
/// With `spec.rt` set, the calling thread first takes its SCHED_FIFO priority
/// ([`sched::enter`]).
///
/// The node logs through `tracing` into its own subscriber ([`log::scoped`]): one file per
/// node in `DIR/logs/`, every line naming the node.
pub fn run_node<S: ipc::Transport>(spec: &RunSpec, kind: NodeKind, stop: &StopFlag) -> Result<Profile, NodeError> {
    log::scoped(&spec.out, &kind.node_name(), stop.is_thread(), || {
        tracing::info!(?kind, rejoin = stop.rejoin(), clock = spec.clock.name(), "node started");
        let r = run_node_inner::<S>(spec, kind, stop);
        match &r {
            Ok(p) => tracing::info!(ticks = p.ticks, end = %p.end, "node ended"),
            Err(e) => tracing::error!("node failed: {e}"),
        }
        r
    })
}

fn run_node_inner<S: ipc::Transport>(spec: &RunSpec, kind: NodeKind, stop: &StopFlag) -> Result<Profile, NodeError> {
    sched::enter(spec, kind).map_err(|e| NodeError::Setup {
        node: kind.node_name(),
        what: format!("take its SCHED_FIFO priority ({:?}, +{}): {e}", spec.rt, sched::rank(spec, kind)),
    })?;
    let mut prof = match kind {
        NodeKind::Planner => planner::run::<S>(spec, stop),
        NodeKind::Physics => physics::run::<S>(spec, stop),
        NodeKind::Agent(id) => agent::run::<S>(spec, id, stop),
        NodeKind::Probe => probe::run::<S>(spec, stop),
    }?;
    prof.fifo_priority = sched::current_fifo();
    Ok(prof)
}
