//! Real-time scheduling of the swarm (`--rt-priority BASE [--rt-order flat|chain]`):
//! SCHED_FIFO priorities that every node takes itself, the same in a process and in a thread.
//!
//! `flat` (the default) runs every node at `BASE`. `chain` is the chain-aware assignment
//! below; measured on two cores it shortens the deepest layer's hop but lengthens the upper
//! layers' hops and the end-to-end latency (README, "Where the time goes").
//!
//! A tick is a feed-forward chain: planner → layer 1 → … → layer L → physics. Under one
//! common priority every runnable node queues in FIFO order, so a layer-3 follower that its
//! leader has just woken waits behind every sibling and every not-yet-finished node of the
//! layers above it (on two cores: ≈ half of 54 followers × 27 µs). Giving each stage of the
//! chain a higher priority than the stage that feeds it — the chain-aware priority
//! assignment used for ROS 2 processing chains — makes a woken node preempt the work that
//! has not reached it yet, so data already in flight drains first and a hop costs its own
//! wake-up plus the siblings woken before it, not the whole layer:
//!
//! | node | priority |
//! |---|---|
//! | broker, planner | `BASE` |
//! | agent of layer k, in-run probe (as layer 1) | `BASE + k` |
//! | physics (the chain's end) | `BASE + L + 1` |
//!
//! Total CPU per tick is unchanged; what changes is which node waits — and the leaders,
//! preempted by their own followers, now wait longer (measured on two cores: layer-3 hop
//! 2.1–2.5× the raw hop instead of 3.1–3.5×, layer-1/2 hops 3.2–6.7× instead of ≤ 1.9×,
//! end-to-end p50 up by 10–40 %; README). Every node blocks on its events once per tick, so
//! a higher priority cannot starve anything (busy-polling nodes yield on every spin).

use crate::spec::{NodeKind, RunSpec};
use serde::{Deserialize, Serialize};

/// The highest SCHED_FIFO priority Linux accepts.
pub const MAX_PRIORITY: u32 = 99;

/// Which nodes get which priority above the base.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RtOrder {
    /// Every node at `BASE`: woken nodes queue in FIFO order (breadth first).
    Flat,
    /// The table above (depth first).
    Chain,
}

impl RtOrder {
    /// The name used on the command line and in `summary.json`.
    pub fn name(self) -> &'static str {
        match self {
            RtOrder::Flat => "flat",
            RtOrder::Chain => "chain",
        }
    }
}

/// A run's real-time scheduling (`--rt-priority BASE --rt-order …`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RtSched {
    /// The base SCHED_FIFO priority (1–99).
    pub base: u8,
    /// Flat or along the chain.
    pub order: RtOrder,
}

/// How far above `BASE` the node `kind` of `spec`'s run is scheduled: 0 with
/// [`RtOrder::Flat`], the table above with [`RtOrder::Chain`].
pub fn rank(spec: &RunSpec, kind: NodeKind) -> u32 {
    let Some(RtSched { order: RtOrder::Chain, .. }) = spec.rt else { return 0 };
    let layers = spec.scenario.agents.iter().map(|a| a.layer).max().unwrap_or(1);
    match kind {
        NodeKind::Planner => 0,
        NodeKind::Probe => 1,
        NodeKind::Agent(id) => spec.scenario.agents.iter().find(|a| a.id == id).map_or(1, |a| a.layer),
        NodeKind::Physics => layers + 1,
    }
}

/// The highest priority a run uses: `base + layers + 1` along the chain, `base` when flat.
pub fn top_priority(rt: RtSched, layers: u32) -> u32 {
    match rt.order {
        RtOrder::Flat => u32::from(rt.base),
        RtOrder::Chain => u32::from(rt.base) + layers + 1,
    }
}

/// Puts the calling thread under SCHED_FIFO at `BASE + rank(kind)`, when the run asks for
/// real-time priorities. Both a node process's main thread and a thread-mode node
/// call this first thing, so the two modes are scheduled alike.
pub fn enter(spec: &RunSpec, kind: NodeKind) -> std::io::Result<Option<u32>> {
    let Some(rt) = spec.rt else { return Ok(None) };
    let p = (u32::from(rt.base) + rank(spec, kind)).min(MAX_PRIORITY);
    set_fifo(p)?;
    Ok(Some(p))
}

// libc, not nix or std: neither has sched_setscheduler / sched_getscheduler /
// sched_getparam (nix 0.30's `sched` module has affinity and yield only), so these three
// syscalls are the crate's remaining `unsafe` besides the barrier's atomic view.

/// SCHED_FIFO at `priority` for the calling thread.
pub fn set_fifo(priority: u32) -> std::io::Result<()> {
    let param = libc::sched_param { sched_priority: priority as i32 };
    // SAFETY: plain syscall on the calling thread (pid 0) with a valid, initialised parameter.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// The calling thread's SCHED_FIFO priority, or `None` under another policy.
pub fn current_fifo() -> Option<u32> {
    // SAFETY: plain syscalls on the calling thread with a valid out-parameter.
    let policy = unsafe { libc::sched_getscheduler(0) };
    if policy != libc::SCHED_FIFO {
        return None;
    }
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: as above.
    let rc = unsafe { libc::sched_getparam(0, &mut param) };
    (rc == 0).then_some(param.sched_priority as u32)
}
