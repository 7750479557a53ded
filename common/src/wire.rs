//! The wire: the `#[repr(C)]`, fixed-size iceoryx2 payloads of a run.
//!
//! Every type carries an explicit, versioned `type_name`, because opening an iceoryx2 service
//! compares type name, size and alignment exactly; a node built from another crate path (or
//! a later version of a message) then fails at start-up with a clear error instead of
//! misreading memory. Keep every payload of the swarm in this one module.
//!
//! Every message that flows from the planner toward the vehicles carries the tick number,
//! the sim time, the planner's publish time (`CLOCK_MONOTONIC` ns, comparable across
//! processes of one machine) and the sender, so per-hop and end-to-end latency are
//! measurable everywhere without extra traffic.
//!
//! Directions (see `docs/architecture.md`): planner → primary leaders and broker: [`PlanMsg`];
//! agent → its followers and physics: [`JetMsg`]; physics → broker: [`TelemetryHeader`] +
//! a slice of [`VehicleWire`]; broker → planner (lockstep flow control): [`AckMsg`];
//! broker → every node: [`ControlMsg`].

use iceoryx2::prelude::ZeroCopySend;

use crate::jet::{Jet1, Jet3, JET_ORDERS};

/// The largest number of primary leaders (α entries) a [`PlanMsg`] carries.
pub const MAX_PRIMARY: usize = 32;

/// Bits of [`JetMsg::flags`].
pub mod flags {
    /// At least one input of this jet was older than the tick (realtime: a late or missing
    /// leader; its last jet was extrapolated to the tick time).
    pub const STALE_INPUT: u32 = 1;
    /// The sender is holding its last input because its source is dead (issue 5 hook).
    pub const HOLD: u32 = 2;
}

/// Current `CLOCK_MONOTONIC` time in nanoseconds; comparable between processes of one host.
pub fn monotonic_ns() -> u64 {
    use nix::time::{clock_gettime, ClockId};
    // CLOCK_MONOTONIC always exists on Linux (clock_gettime cannot fail for it); 0 otherwise.
    clock_gettime(ClockId::CLOCK_MONOTONIC)
        .map(|ts| ts.tv_sec() as u64 * 1_000_000_000 + ts.tv_nsec() as u64)
        .unwrap_or(0)
}

/// One agent's desired jet for one tick (agent → its followers and physics).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("mlcd::JetMsg/v1")]
pub struct JetMsg {
    /// Planner tick k.
    pub tick: u64,
    /// Sim time t_k (s).
    pub t: f64,
    /// When the planner published tick k (`CLOCK_MONOTONIC` ns).
    pub origin_ns: u64,
    /// When this agent published this jet (`CLOCK_MONOTONIC` ns).
    pub publish_ns: u64,
    /// The sender's agent id.
    pub sender: u32,
    /// [`flags`] bits.
    pub flags: u32,
    /// Position … snap: `jet[k]` is the k-th time derivative (m/sᵏ).
    pub jet: [[f64; 3]; JET_ORDERS],
}

impl JetMsg {
    /// The jet as a [`Jet3`].
    pub fn jet3(&self) -> Jet3 {
        Jet3 { d: self.jet }
    }
}

/// The planner's output for one tick (planner → primary leaders and broker).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("mlcd::PlanMsg/v1")]
pub struct PlanMsg {
    /// Planner tick k.
    pub tick: u64,
    /// Sim time t_k (s).
    pub t: f64,
    /// When the planner published this message (`CLOCK_MONOTONIC` ns).
    pub origin_ns: u64,
    /// Number of primary leaders n_pl (≤ [`MAX_PRIMARY`]).
    pub n_pl: u32,
    /// [`flags`] bits.
    pub flags: u32,
    /// Wall time of the QP solve (µs).
    pub solve_us: f64,
    /// s(t_k) with derivatives to snap.
    pub s: [[f64; 3]; JET_ORDERS],
    /// The C⁴-smoothed α jets, the first `n_pl` entries valid.
    pub alpha: [Jet1; MAX_PRIMARY],
    /// The raw QP solution α, the first `n_pl` entries valid.
    pub alpha_qp: [f64; MAX_PRIMARY],
}

impl PlanMsg {
    /// The valid α jets.
    pub fn alpha(&self) -> &[Jet1] {
        &self.alpha[..(self.n_pl as usize).min(MAX_PRIMARY)]
    }
    /// The valid raw QP α.
    pub fn alpha_qp(&self) -> &[f64] {
        &self.alpha_qp[..(self.n_pl as usize).min(MAX_PRIMARY)]
    }
    /// s as a [`Jet3`].
    pub fn s(&self) -> Jet3 {
        Jet3 { d: self.s }
    }
}

/// Per-tick header of the physics telemetry (a slice of [`VehicleWire`], one per agent in
/// dense order, follows).
///
/// Layout (`#[repr(C)]`, 88 bytes, 8-aligned, no implicit padding): eight 8-byte fields, then
/// six `u32` (the last, [`TelemetryHeader::pad`], keeps the size a multiple of 8 and is zero).
/// The type name carries the layout's version: a node built with another layout is refused
/// by iceoryx2 when it opens the service instead of misreading the bytes.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mlcd::TelemetryHeader/v2")]
pub struct TelemetryHeader {
    /// Tick k whose state at t_k this reports.
    pub tick: u64,
    /// Sim time t_k (s).
    pub t: f64,
    /// The planner's publish time of tick k (`CLOCK_MONOTONIC` ns).
    pub origin_ns: u64,
    /// When physics had received every agent's jet of tick k (or gave up waiting).
    pub received_ns: u64,
    /// When physics finished integrating to t_{k+1}.
    pub done_ns: u64,
    /// Largest tracking error ‖p − p_des‖ (m).
    pub err_max: f64,
    /// Mean tracking error (m).
    pub err_mean: f64,
    /// Smallest distance between two vehicles (m).
    pub min_distance: f64,
    /// Number of vehicles in the slice.
    pub n: u32,
    /// Times physics woke up for this tick (a profile of the event fan-in).
    pub wakeups: u32,
    /// Number of agents whose jet was not of this tick (realtime: late; extrapolated).
    pub stale: u32,
    /// The closest pair of vehicles at t_k (the pair at [`TelemetryHeader::min_distance`]):
    /// dense index (0-based position in the telemetry slice, not the agent id) of the first,
    /// `min_pair_a < min_pair_b < n`. A reader must check both against the slice's length.
    pub min_pair_a: u32,
    /// Dense index of the second vehicle of the closest pair (see `min_pair_a`).
    pub min_pair_b: u32,
    /// Explicit padding to a multiple of 8 bytes; zero.
    pub pad: u32,
}

// The header crosses processes through shared memory: its size and alignment are part of the
// protocol (`/v2` in its type name).
const _: () = assert!(std::mem::size_of::<TelemetryHeader>() == 88);
const _: () = assert!(std::mem::align_of::<TelemetryHeader>() == 8);

/// One vehicle's state at t_k in the physics telemetry.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mlcd::VehicleWire/v1")]
pub struct VehicleWire {
    /// Desired position (m).
    pub des: [f64; 3],
    /// Actual position (m).
    pub pos: [f64; 3],
    /// Tracking error ‖pos − des‖ (m).
    pub err: f64,
    /// Rotor speeds (rad/s).
    pub rotors: [f64; 4],
    /// Total thrust (N).
    pub thrust: f64,
    /// When the agent published the jet used for this tick (`CLOCK_MONOTONIC` ns).
    pub published_ns: u64,
    /// The tick of the jet used (equals the header's tick unless it was late).
    pub jet_tick: u64,
    /// Controller fault bits.
    pub fault: u32,
    /// The agent id.
    pub agent: u32,
}

/// Broker → planner: tick k has been recorded (lockstep flow control).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mlcd::AckMsg/v1")]
pub struct AckMsg {
    /// The tick recorded.
    pub tick: u64,
    /// When (`CLOCK_MONOTONIC` ns).
    pub ns: u64,
}

/// What a [`ControlMsg`] asks for.
pub mod control {
    /// Start the clock (the planner publishes tick 0).
    pub const START: u32 = 1;
    /// Stop now and drop every iceoryx2 object cleanly.
    pub const STOP: u32 = 2;
    /// Agent `target` is dead (issue 5: followers apply the fault policy).
    pub const AGENT_DEAD: u32 = 3;
    /// Agent `target` is back (a restarted process): wake-up topology restored.
    pub const AGENT_ALIVE: u32 = 4;
    /// The planner is dead (primary leaders hold α until a new planner publishes).
    pub const PLANNER_DEAD: u32 = 5;
}

/// Broker → every node: start, stop, fault notices.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mlcd::ControlMsg/v2")]
pub struct ControlMsg {
    /// One of [`control`].
    pub kind: u32,
    /// The agent concerned (for fault notices).
    pub target: u32,
    /// Tick at which it applies.
    pub tick: u64,
    /// When the broker sent it (`CLOCK_MONOTONIC` ns).
    pub ns: u64,
    /// Sequence number of fault notices (1, 2, …; 0 for start/stop): answered by an
    /// [`AppliedMsg`] once applied.
    pub seq: u64,
}

/// Node → broker: "I have applied every fault notice up to `seq`" (the exact fault harness).
///
/// In lockstep a fault takes effect at exactly the tick its notice names
/// ([`ControlMsg::tick`]): the broker holds the clock so that no node has produced that tick,
/// sends the notice, and releases the clock only once every live node has answered with an
/// `AppliedMsg` whose `seq` is at least the notice's `seq` (so followers have opened any new
/// subscriptions before their new sources publish the tick).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mlcd::AppliedMsg/v1")]
pub struct AppliedMsg {
    /// [`node_code`] of the sender.
    pub node: u32,
    /// Reserved, zero (alignment).
    pub reserved: u32,
    /// The highest [`ControlMsg::seq`] the sender has applied.
    pub seq: u64,
    /// When (`CLOCK_MONOTONIC` ns).
    pub ns: u64,
}

/// The [`AppliedMsg::node`] code of a node: `0` the planner, `1` physics, `2 + id` agent `id`.
pub fn node_code(agent: Option<u32>, physics: bool) -> u32 {
    match (agent, physics) {
        (Some(id), _) => 2 + id,
        (None, true) => 1,
        (None, false) => 0,
    }
}

/// Raw transport probe: one timestamped message (used by `mlcd bench latency`).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mlcd::ProbeMsg/v1")]
pub struct ProbeMsg {
    /// Sequence number.
    pub seq: u64,
    /// When it was sent (`CLOCK_MONOTONIC` ns).
    pub sent_ns: u64,
    /// Padding to the size of a [`JetMsg`], so the probe moves the same bytes.
    pub pad: [u64; 18],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jet_message_is_the_documented_size() {
        // 4 × u64 + 2 × u32 + 15 × f64 = 32 + 8 + 120 bytes; the probe matches it.
        assert_eq!(std::mem::size_of::<JetMsg>(), 160);
        assert_eq!(std::mem::size_of::<ProbeMsg>(), std::mem::size_of::<JetMsg>());
    }

    #[test]
    fn monotonic_clock_moves_forward() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(b >= a && a > 0);
    }

    #[test]
    fn plan_message_exposes_only_the_valid_alpha_entries() {
        let mut m = PlanMsg {
            tick: 0,
            t: 0.0,
            origin_ns: 0,
            n_pl: 7,
            flags: 0,
            solve_us: 0.0,
            s: [[0.0; 3]; JET_ORDERS],
            alpha: [[0.0; JET_ORDERS]; MAX_PRIMARY],
            alpha_qp: [0.0; MAX_PRIMARY],
        };
        m.alpha[6][0] = 2.5;
        assert_eq!(m.alpha().len(), 7);
        assert_eq!(m.alpha()[6][0], 2.5);
        assert_eq!(m.alpha_qp().len(), 7);
    }
}
