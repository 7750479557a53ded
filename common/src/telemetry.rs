//! Telemetry: what the vehicles report each planner tick.
//!
//! [`TickRecord`] is produced by [`crate::engine::World::advance`] — in `mlcd sim` directly, in
//! the distributed swarm by the physics node, which publishes it to the broker. The recorder
//! turns it into `tracking.csv`, `agents.csv` and the summary, the same code in both modes.

use serde::Serialize;

/// One vehicle at the start of a tick.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
#[repr(C)]
pub struct VehicleSample {
    /// Desired position p_i(t_k) (m).
    pub des: [f64; 3],
    /// Actual position r_i(t_k) (m).
    pub pos: [f64; 3],
    /// Tracking error ‖r_i − p_i‖ (m), the δ of paper eq. 28.
    pub err: f64,
    /// Rotor speeds ω_1…ω_4 (rad/s).
    pub rotors: [f64; 4],
    /// Thrust p (N).
    pub thrust: f64,
    /// Controller faults during the previous tick's steps (0 = none).
    pub faults: u32,
    /// Explicit padding so the type has no implicit padding bytes on the wire.
    pub _pad: u32,
}

/// Every vehicle at the start of planner tick `k`, plus the tick's aggregates.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct TickRecord {
    /// Planner tick.
    pub k: u64,
    /// t_k = k / rate (s).
    pub t: f64,
    /// One per agent, in the formation's dense order.
    pub vehicles: Vec<VehicleSample>,
    /// Largest tracking error over the team (m).
    pub err_max: f64,
    /// Mean tracking error over the team (m).
    pub err_mean: f64,
    /// Smallest distance between two actual vehicle positions (m).
    pub min_distance: f64,
    /// Pair (dense indices) at `min_distance`.
    pub min_pair: (u32, u32),
}
