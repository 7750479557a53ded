//! Scenario files: the TOML schema, parsing and field validation (the bottom layer of the
//! crate: no formation, no bounds, no faults).
//!
//! A scenario is the whole experiment as data: the agents and their leader weights β (the
//! topology *is* the scenario), the desired trajectory `s(t)`, the safety parameters, the
//! planner, the vehicles, the runtime and the fault schedule. Every field is documented in
//! `scenarios/README.md`. Unknown fields are rejected.
//!
//! [`Scenario::from_toml`] only parses; [`Scenario::validate`] checks the numbers and the
//! leader graph. The fault specs are checked by [`crate::faults::validate`], the geometry
//! by [`crate::formation::Formation::new`] and the α bounds by [`crate::load::check_bounds`]:
//! [`crate::load::load`] does all of it and is what the commands call.

use crate::quad::VehicleConfig;
use crate::trajectory::Trajectory;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// The paper's scenario (N = 67, helix, α ∈ [0.6, 5.0]), embedded in every binary.
pub const HELIX67_TOML: &str = include_str!("../../scenarios/helix67.toml");
/// The name under which the embedded scenario is reported.
pub const HELIX67_NAME: &str = "helix67.toml (embedded)";

/// Everything that can be wrong with a scenario. Each message names the file, then the
/// field or agent, then what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{file}: unable to read the scenario: {source}")]
    Io {
        /// The file.
        file: String,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML is malformed or a field is unknown / of the wrong type.
    #[error("{file}: {message}")]
    Parse {
        /// The file.
        file: String,
        /// toml's message, which names the field and line.
        message: String,
    },
    /// A value or the leader graph is invalid.
    #[error("{file}: {what}")]
    Invalid {
        /// The file.
        file: String,
        /// Names the field or agent and what is wrong with it.
        what: String,
    },
}

/// `[scenario]`: name and duration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Meta {
    /// Short name, used in reports.
    pub name: String,
    /// One line for humans.
    #[serde(default)]
    pub description: String,
    /// Simulated duration T (s).
    pub duration: f64,
}

/// `[safety]`: the collision-avoidance and containment parameters of paper §4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Safety {
    /// δ: bound on every vehicle's tracking error (m), paper Assumption 3.
    pub delta: f64,
    /// ε: radius of the ball enclosing one vehicle (m), paper Assumption 2.
    pub epsilon: f64,
    /// a_max: radius of the containment ball (m), paper §4.2.
    pub a_max: f64,
    /// Explicit lower bound on every boundary α. Default: the paper's
    /// `α_min = max_j 2(δ+ε)/p_min,j` (eq. 30).
    #[serde(default)]
    pub alpha_min: Option<f64>,
    /// Explicit upper bound on every boundary α. Default: the paper's
    /// `α_max = (a_max − 2(δ+ε))/a_0` (eq. 31) with `a_0 = max_l ‖a_l0‖`.
    #[serde(default)]
    pub alpha_max: Option<f64>,
}

/// Which objective the planner minimises (see `docs/math.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// The QP exactly as printed (eqs. 18–25); it minimises `‖Δα − s‖² + ζ‖X‖²`, i.e. it
    /// drives the nominal position toward 2·s(t).
    #[default]
    Paper,
    /// The self-consistent reading `‖p − s‖² + ζ‖α‖²` = `‖Δα‖² + ζ‖α‖²`: α is constant.
    Centroid,
}

/// Which constraints bound α.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub enum ConstraintMode {
    /// The paper's box `α_min ≤ α_l ≤ α_max` (eqs. 19a, 20–21).
    #[default]
    Paper,
    /// The box plus linear rows that really guarantee `σ_min(Q_j) ≥ λ_j` in every triangle
    /// and per-leader containment bounds.
    Certified,
}

impl Objective {
    /// The name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Objective::Paper => "paper",
            Objective::Centroid => "centroid",
        }
    }
}

impl ConstraintMode {
    /// The name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ConstraintMode::Paper => "paper",
            ConstraintMode::Certified => "certified",
        }
    }
}

/// `[planner]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerConfig {
    /// Planning rate (Hz): one QP per tick.
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// ζ > 0: the regulariser of eq. 24 (H = ζI + …).
    #[serde(default = "default_zeta")]
    pub zeta: f64,
    /// The objective.
    #[serde(default)]
    pub objective: Objective,
    /// The constraint mode.
    #[serde(default)]
    pub constraints: ConstraintMode,
    /// Bandwidth ω_f (rad/s) of the 5th-order critically damped prefilter that turns the
    /// QP's α into a C⁴ signal. Its 5th derivative jumps by ω_f⁵·Δα_QP at each tick, which is
    /// what the vehicles' Taylor extrapolation between ticks misses: on helix67 the tracking
    /// error scales as ω_f⁴ (0.5 → 21 µm, 1.0 → 0.22 mm, 2.0 → 3.5 mm); α lags by ≈ 5/ω_f s.
    #[serde(default = "default_bandwidth")]
    pub smoothing_bandwidth: f64,
}

fn default_rate() -> f64 {
    10.0
}
fn default_zeta() -> f64 {
    1e-3
}
fn default_bandwidth() -> f64 {
    1.0
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            rate_hz: default_rate(),
            zeta: default_zeta(),
            objective: Objective::default(),
            constraints: ConstraintMode::default(),
            smoothing_bandwidth: default_bandwidth(),
        }
    }
}

/// `[runtime]`: how the distributed swarm and the recorder run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    /// Rate (Hz) at which `agents.csv` is written.
    #[serde(default = "default_log_hz")]
    pub log_hz: f64,
    /// Samples each subscriber buffers (iceoryx2's default is 2).
    #[serde(default = "default_buffer")]
    pub subscriber_buffer: usize,
    /// Deadline on each input in realtime mode, in planner periods.
    #[serde(default = "default_deadline")]
    pub deadline_periods: f64,
    /// iceoryx2 service creation timeout (s) for start-up storms.
    #[serde(default = "default_creation_timeout")]
    pub creation_timeout_s: f64,
}

fn default_log_hz() -> f64 {
    0.5
}
fn default_buffer() -> usize {
    4
}
fn default_deadline() -> f64 {
    3.0
}
fn default_creation_timeout() -> f64 {
    10.0
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            log_hz: default_log_hz(),
            subscriber_buffer: default_buffer(),
            deadline_periods: default_deadline(),
            creation_timeout_s: default_creation_timeout(),
        }
    }
}

/// `[faults]`: what happens when a node dies, and a schedule of kills.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct FaultsConfig {
    /// `bypass` (default), `reweight`, `hold` or `restart`.
    #[serde(default)]
    pub policy: Option<String>,
    /// What a dead agent's vehicle does: `land` (default) or `hover` (issue 9).
    #[serde(default)]
    pub failsafe: Option<String>,
    /// `land`: cruise descent speed (m/s; default 0.5).
    #[serde(default)]
    pub land_speed: Option<f64>,
    /// `land`: the ground plane's height (m; default: min over the run of s_z(t) − a_max).
    #[serde(default)]
    pub ground_z: Option<f64>,
    /// Kill specs as on the command line: `AGENT@T`, `random:K@T`, `planner@T`.
    #[serde(default)]
    pub kill: Vec<String>,
    /// Mean kills per simulated second in chaos mode.
    #[serde(default)]
    pub chaos_rate: Option<f64>,
    /// Seed of the chaos schedule.
    #[serde(default)]
    pub seed: Option<u64>,
    /// Hangs as on the command line (`--stop`): `AGENT@T+D` stops the agent at simulated time
    /// T for D wall-clock seconds (SIGSTOP, then SIGCONT).
    #[serde(default)]
    pub stop: Vec<String>,
}

/// One `[[agents]]` entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentSpec {
    /// Unique id (the paper numbers agents 1…N).
    pub id: u32,
    /// Layer k: 1 for primary leaders, k ≥ 2 for an agent new in W_k.
    pub layer: u32,
    /// Reference (material) position a_i0 (m). Required for primary leaders; for others it
    /// is checked against `Σ β_ij a_j0` when given and derived when omitted.
    #[serde(default)]
    pub reference: Option<[f64; 3]>,
    /// Ids of the immediate leaders (in W_{k−1}); empty for primary leaders.
    #[serde(default)]
    pub leaders: Vec<u32>,
    /// β weights, one per leader, ≥ 0, summing to 1 (paper eqs. 2–3).
    #[serde(default)]
    pub weights: Vec<f64>,
    /// Marks the core leader (reference 0). Exactly one primary leader is the core.
    #[serde(default)]
    pub core: bool,
}

/// A whole scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// `[scenario]`.
    pub scenario: Meta,
    /// `[trajectory]`.
    #[serde(default)]
    pub trajectory: Trajectory,
    /// `[safety]`.
    pub safety: Safety,
    /// `[planner]`.
    #[serde(default)]
    pub planner: PlannerConfig,
    /// `[vehicle]`.
    #[serde(default)]
    pub vehicle: VehicleConfig,
    /// `[runtime]`.
    #[serde(default)]
    pub runtime: RuntimeConfig,
    /// `[faults]`.
    #[serde(default)]
    pub faults: FaultsConfig,
    /// `[[agents]]`.
    pub agents: Vec<AgentSpec>,
    /// Where it came from (not part of the file).
    #[serde(skip)]
    pub origin: String,
}

impl Scenario {
    /// Parses TOML text; `origin` names the file in messages.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let mut sc: Scenario = toml::from_str(text)
            .map_err(|e| ScenarioError::Parse { file: origin.to_string(), message: e.to_string() })?;
        sc.origin = origin.to_string();
        Ok(sc)
    }

    /// An [`ScenarioError::Invalid`] naming this scenario's file.
    pub fn invalid(&self, what: impl Into<String>) -> ScenarioError {
        ScenarioError::Invalid { file: self.origin.clone(), what: what.into() }
    }

    /// The number of simulation steps per planner tick, `round(1/(rate·h))`.
    pub fn steps_per_tick(&self) -> usize {
        (1.0 / (self.planner.rate_hz * self.vehicle.step)).round().max(1.0) as usize
    }

    /// Planner period (s).
    pub fn planner_period(&self) -> f64 {
        1.0 / self.planner.rate_hz
    }

    /// Number of planner ticks in the run: `ceil(T · rate)` (tick k covers `[k/rate, (k+1)/rate)`).
    pub fn ticks(&self) -> u64 {
        (self.scenario.duration * self.planner.rate_hz - 1e-9).ceil().max(1.0) as u64
    }

    /// Checks numbers and the leader graph: what the data alone can say. The fault specs
    /// (`[faults]`) are checked by [`crate::faults::validate`], the geometry (cells,
    /// degenerate triangles) by [`crate::formation::Formation::new`] and the α bounds by
    /// [`crate::load::check_bounds`]; [`crate::load::validate`] and [`crate::load::load`] run
    /// them all.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        self.validate_numbers()?;
        self.validate_graph()
    }

    /// Every number is finite and in range, `vehicle.step` divides the planner period.
    pub fn validate_numbers(&self) -> Result<(), ScenarioError> {
        let positive = |name: &str, v: f64| -> Result<(), ScenarioError> {
            if !v.is_finite() {
                Err(self.invalid(format!("field `{name}` is not a finite number ({v})")))
            } else if v <= 0.0 {
                Err(self.invalid(format!("field `{name}` must be > 0, got {v}")))
            } else {
                Ok(())
            }
        };
        positive("scenario.duration", self.scenario.duration)?;
        positive("planner.rate_hz", self.planner.rate_hz)?;
        positive("planner.zeta", self.planner.zeta)?;
        positive("planner.smoothing_bandwidth", self.planner.smoothing_bandwidth)?;
        positive("safety.epsilon", self.safety.epsilon)?;
        positive("safety.a_max", self.safety.a_max)?;
        positive("runtime.log_hz", self.runtime.log_hz)?;
        positive("runtime.deadline_periods", self.runtime.deadline_periods)?;
        positive("runtime.creation_timeout_s", self.runtime.creation_timeout_s)?;
        if !self.safety.delta.is_finite() || self.safety.delta < 0.0 {
            return Err(
                self.invalid(format!("field `safety.delta` must be a finite number ≥ 0, got {}", self.safety.delta))
            );
        }
        if self.runtime.subscriber_buffer == 0 {
            return Err(self.invalid("field `runtime.subscriber_buffer` must be ≥ 1"));
        }
        for (name, v) in [("safety.alpha_min", self.safety.alpha_min), ("safety.alpha_max", self.safety.alpha_max)] {
            if let Some(v) = v {
                positive(name, v)?;
            }
        }
        if let (Some(lo), Some(hi)) = (self.safety.alpha_min, self.safety.alpha_max) {
            if lo > hi {
                return Err(self.invalid(format!(
                    "field `safety.alpha_min` ({lo}) is greater than `safety.alpha_max` ({hi}): the α box is empty"
                )));
            }
        }
        for (name, v) in self.trajectory.parameters() {
            if !v.is_finite() {
                return Err(self.invalid(format!("field `{name}` is not a finite number ({v})")));
            }
        }
        self.vehicle.validate().map_err(|what| self.invalid(what))?;
        let period = self.planner_period();
        let steps = self.steps_per_tick() as f64;
        if (steps * self.vehicle.step - period).abs() > 1e-9 * period {
            return Err(self.invalid(format!(
                "field `vehicle.step` ({} s) must divide the planner period 1/planner.rate_hz ({period} s) into whole steps",
                self.vehicle.step
            )));
        }
        for a in &self.agents {
            if let Some(r) = a.reference {
                if r.iter().any(|x| !x.is_finite()) {
                    return Err(self.invalid(format!("agent {}: `reference` has a non-finite number {r:?}", a.id)));
                }
            }
            if let Some(w) = a.weights.iter().find(|w| !w.is_finite()) {
                return Err(self.invalid(format!("agent {}: `weights` has a non-finite number ({w})", a.id)));
            }
        }
        Ok(())
    }

    /// The leader graph: unique ids, convex β rows over existing leaders of the previous
    /// layers, no cycle, one core, no empty layer.
    pub fn validate_graph(&self) -> Result<(), ScenarioError> {
        if self.agents.is_empty() {
            return Err(self.invalid("no `[[agents]]`: a scenario needs primary leaders"));
        }
        let mut by_id: BTreeMap<u32, &AgentSpec> = BTreeMap::new();
        for a in &self.agents {
            if by_id.insert(a.id, a).is_some() {
                return Err(self.invalid(format!("agent {}: duplicate id", a.id)));
            }
        }
        for a in &self.agents {
            if a.layer == 0 {
                return Err(self.invalid(format!("agent {}: `layer` must be ≥ 1, got 0", a.id)));
            }
            if a.layer == 1 {
                if !a.leaders.is_empty() || !a.weights.is_empty() {
                    return Err(self.invalid(format!(
                        "agent {}: a primary leader (layer 1) takes α from the planner and must have no `leaders`/`weights`",
                        a.id
                    )));
                }
                if a.reference.is_none() {
                    return Err(self.invalid(format!("agent {}: a primary leader needs a `reference` position", a.id)));
                }
                continue;
            }
            if a.leaders.is_empty() {
                return Err(self.invalid(format!("agent {} (layer {}): has no leaders", a.id, a.layer)));
            }
            if a.leaders.len() != a.weights.len() {
                return Err(self.invalid(format!(
                    "agent {}: {} leaders but {} weights; give one weight per leader",
                    a.id,
                    a.leaders.len(),
                    a.weights.len()
                )));
            }
            let mut seen = BTreeSet::new();
            for (&l, &w) in a.leaders.iter().zip(&a.weights) {
                if !by_id.contains_key(&l) {
                    return Err(self.invalid(format!("agent {}: leader {l} is not an agent of this scenario", a.id)));
                }
                if !seen.insert(l) {
                    return Err(self.invalid(format!("agent {}: leader {l} is listed twice", a.id)));
                }
                if w < 0.0 {
                    return Err(self.invalid(format!("agent {}: weight {w} on leader {l} is negative (β ≥ 0)", a.id)));
                }
            }
            let sum: f64 = a.weights.iter().sum();
            if (sum - 1.0).abs() > 1e-9 {
                return Err(self
                    .invalid(format!("agent {}: weights sum to {sum}, not 1 (β rows are convex combinations)", a.id)));
            }
        }
        if let Some(cycle) = find_cycle(&by_id) {
            let path: Vec<String> = cycle.iter().map(|i| i.to_string()).collect();
            return Err(self.invalid(format!("leader cycle: {}", path.join(" → "))));
        }
        for a in &self.agents {
            for &l in &a.leaders {
                let ll = by_id[&l].layer;
                if ll >= a.layer {
                    return Err(self.invalid(format!(
                        "agent {} (layer {}): leader {l} is in layer {ll}, not in the previous layer W_{} (layer ≤ {})",
                        a.id,
                        a.layer,
                        a.layer - 1,
                        a.layer - 1
                    )));
                }
            }
        }
        let cores: Vec<u32> = self.agents.iter().filter(|a| a.core).map(|a| a.id).collect();
        if let Some(a) = self.agents.iter().find(|a| a.core && a.layer != 1) {
            return Err(self.invalid(format!("agent {}: only a primary leader (layer 1) can be the core", a.id)));
        }
        if cores.len() != 1 {
            return Err(self.invalid(format!(
                "exactly one primary leader must have `core = true`, found {} ({cores:?})",
                cores.len()
            )));
        }
        let max_layer = self.agents.iter().map(|a| a.layer).max().unwrap_or(1);
        for k in 1..=max_layer {
            if !self.agents.iter().any(|a| a.layer == k) {
                return Err(self.invalid(format!(
                    "layer {k} is empty but layer {max_layer} exists: layers must be 1, 2, … without gaps"
                )));
            }
        }
        Ok(())
    }
}

/// A cycle in the leader graph, as a closed path of ids, if there is one.
fn find_cycle(by_id: &BTreeMap<u32, &AgentSpec>) -> Option<Vec<u32>> {
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        New,
        Open,
        Done,
    }
    let mut mark: BTreeMap<u32, Mark> = by_id.keys().map(|&k| (k, Mark::New)).collect();
    for &start in by_id.keys() {
        if mark[&start] != Mark::New {
            continue;
        }
        // Iterative DFS: (node, next leader index).
        let mut stack: Vec<(u32, usize)> = vec![(start, 0)];
        mark.insert(start, Mark::Open);
        while let Some(&mut (node, ref mut next)) = stack.last_mut() {
            let leaders = &by_id[&node].leaders;
            if *next < leaders.len() {
                let l = leaders[*next];
                *next += 1;
                match mark.get(&l).copied() {
                    Some(Mark::New) => {
                        mark.insert(l, Mark::Open);
                        stack.push((l, 0));
                    }
                    Some(Mark::Open) => {
                        let pos = stack.iter().position(|&(n, _)| n == l).unwrap_or(0);
                        let mut cyc: Vec<u32> = stack[pos..].iter().map(|&(n, _)| n).collect();
                        cyc.push(l);
                        return Some(cyc);
                    }
                    _ => {}
                }
            } else {
                mark.insert(node, Mark::Done);
                stack.pop();
            }
        }
    }
    None
}
