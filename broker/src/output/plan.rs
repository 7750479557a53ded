//! `plan.json`: what the planner did over a run ([`PlanSummary`]), written by
//! [`crate::plan_record::PlanRecorder`] for `mlcd plan`, `mlcd sim` and `mlcd run`, and
//! embedded as `summary.json`'s `plan`.

use mlcd_common::planner::SolverStats;
use mlcd_common::safety::AlphaBounds;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Percentiles of the solve times (µs).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SolveStats {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
    /// Mean.
    pub mean: f64,
}

/// The smallest pairwise distance of the desired positions over the run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct MinDistance {
    /// Distance (m); `null` for a run without a tick.
    #[serde(with = "crate::output::real")]
    #[schemars(with = "Option<f64>")]
    pub value: f64,
    /// When (s).
    pub t: f64,
    /// The agent ids.
    pub agents: [u32; 2],
}

/// `plan.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PlanSummary {
    /// Scenario name.
    pub scenario: String,
    /// The objective (`paper` / `centroid`).
    pub objective: String,
    /// The constraint mode (`paper` / `certified`).
    pub constraints: String,
    /// Planner rate (Hz).
    pub rate_hz: f64,
    /// Ticks recorded.
    pub ticks: u64,
    /// QP solve time (µs).
    pub solve_us: SolveStats,
    /// Ids of the primary leaders in α order (core last).
    pub leader_ids: Vec<u32>,
    /// Per leader: the smallest smoothed α over the run (`null` for a run without a tick).
    #[serde(with = "crate::output::real::reals")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub alpha_min: Vec<f64>,
    /// Per leader: the largest smoothed α over the run.
    #[serde(with = "crate::output::real::reals")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub alpha_max: Vec<f64>,
    /// Per triangle: the smallest σ_min over the run.
    #[serde(with = "crate::output::real::reals")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub sigma_min: Vec<f64>,
    /// Per triangle: λ_j.
    pub lambda: Vec<f64>,
    /// Smallest pairwise distance of desired positions.
    pub min_distance: MinDistance,
    /// Ticks where some triangle's σ_min < λ_j (1 − 1e-6).
    pub safety_violations: u64,
    /// `safety_violations / ticks`.
    pub violation_fraction: f64,
    /// Per triangle: ticks where its σ_min < λ_j.
    pub violations_per_triangle: Vec<u64>,
    /// Time of the first violating tick (s), if any.
    pub first_violation_t: Option<f64>,
    /// The pair bound 2(δ+ε) (m).
    #[serde(default)]
    pub distance_bound: f64,
    /// Ticks where some pair of desired positions (any two agents, within or across cells)
    /// is closer than 2(δ+ε) (1 − 1e-6).
    #[serde(default)]
    pub distance_violations: u64,
    /// The strict planner's counts (`mlcd plan`): first-solve status per tick, re-solved and
    /// fallback ticks, and ticks flown unverified (0 by construction).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub solver: Option<SolverStats>,
    /// The active α constraints.
    pub bounds: AlphaBounds,
}
