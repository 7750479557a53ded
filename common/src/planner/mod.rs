//! The MLCD planner: one QP per tick (paper eqs. 18–25, [`qp`]) and the C⁴ smoothing of its
//! output ([`smoothing`]).
//!
//! Tick k is at `t_k = k / rate_hz`. It solves the QP with `s = s(t_k)` (objective and
//! constraints from `[planner]`, bounds from [`crate::safety::AlphaBounds`]), reports the
//! prefilter state at `t_k` as the α jets the primary leaders use, then advances the prefilter
//! over `[t_k, t_{k+1})` with the new QP output held. The first tick initialises every filter at
//! rest on its QP solution. Everything is deterministic; only `solve_us` measures wall time.
//!
//! The core leader's α is pinned to 0 by `A_eq` (eq. 22) and its reference is 0, so its jet is
//! reported as exactly zero.

pub mod qp;
pub mod smoothing;

use crate::formation::Formation;
use crate::jet::{Jet1, Jet3, JET_ORDERS};
use crate::safety::{AlphaBounds, BoundsError};
use crate::scenario::Scenario;
use crate::trajectory::Trajectory;
pub use qp::{AlphaQp, QpError, QpStatus, VERIFY_TOL};
use serde::{Deserialize, Serialize};
pub use smoothing::Prefilter;
use std::collections::BTreeMap;
use std::time::Instant;

/// Why the planner cannot be built or a tick cannot be planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The α constraints of the scenario are empty.
    #[error("the α constraints are infeasible: {0}")]
    Bounds(String),
    /// The QP of a tick failed (infeasible, solver failure, non-finite result).
    #[error("planner tick {k} (t = {t} s) failed")]
    Qp {
        /// Tick.
        k: u64,
        /// Its time (s).
        t: f64,
        /// What clarabel said.
        #[source]
        error: QpError,
    },
    /// The QP could not be set up.
    #[error("unable to set up the planner QP")]
    Setup(#[source] QpError),
    /// Ticks must be consecutive after the first.
    #[error("planner ticks must be consecutive: expected tick {expected}, got {got}")]
    OutOfOrder {
        /// The tick that was due.
        expected: u64,
        /// The tick asked for.
        got: u64,
    },
}

impl From<BoundsError> for PlanError {
    fn from(e: BoundsError) -> Self {
        PlanError::Bounds(e.0)
    }
}

/// What one planner tick produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanTick {
    /// Tick number.
    pub k: u64,
    /// `t_k = k / rate_hz` (s).
    pub t: f64,
    /// The QP solution α at t_k (α order; core 0).
    pub alpha_qp: Vec<f64>,
    /// The smoothed α jet of each primary leader at t_k (α order; the core's is all zeros).
    pub alpha: Vec<Jet1>,
    /// `s(t_k)` with derivatives.
    pub s: Jet3,
    /// Wall time of the QP solve (µs); the only non-deterministic field.
    pub solve_us: f64,
}

/// How the α of a tick was obtained (the strict planner, issue 11 §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TickOutcome {
    /// The first solve's α satisfied every row within [`VERIFY_TOL`] (`Solved` or a verified
    /// `AlmostSolved`).
    Verified,
    /// The first solve failed or its α violated a row; the strict re-solve's α is verified.
    Resolved,
    /// Neither solve gave a verified α: the last verified α is flown again.
    Fallback,
}

/// Counts of the strict planner over a run (`plan.json`).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct SolverStats {
    /// Ticks per clarabel status of the first solve (`Solved`, `AlmostSolved`, or the failure).
    pub solver_status: BTreeMap<String, u64>,
    /// Ticks whose α came from the strict re-solve.
    pub resolved_ticks: u64,
    /// Ticks that flew the last verified α again.
    pub fallback_ticks: u64,
    /// Ticks whose flown α was not verified against its rows: 0 by construction.
    pub unverified_ticks: u64,
}

/// The planner: one clarabel solver set up once, one prefilter state per primary leader.
#[derive(Debug)]
pub struct Planner {
    qp: AlphaQp,
    bounds: AlphaBounds,
    filter: Prefilter,
    trajectory: Trajectory,
    rate_hz: f64,
    next_k: Option<u64>,
    core: usize,
    /// Prefilter state x(t_k) of each primary leader for the next tick.
    state: Vec<Jet1>,
    out: PlanTick,
    /// The last QP output that satisfied every row (valid when `has_verified`).
    last_verified: Vec<f64>,
    has_verified: bool,
    outcome: TickOutcome,
    /// First-solve statuses: `Solved`, `AlmostSolved`, others (counted without allocating
    /// on the usual paths).
    n_solved: u64,
    n_almost: u64,
    other_status: BTreeMap<String, u64>,
    resolved_ticks: u64,
    fallback_ticks: u64,
}

impl Planner {
    /// Builds the planner of a scenario: the α bounds of its constraint mode, the QP with its
    /// objective, the prefilter of bandwidth `planner.smoothing_bandwidth` at the planner period.
    pub fn new(sc: &Scenario, f: &Formation) -> Result<Planner, PlanError> {
        Self::with_bounds(sc, f, AlphaBounds::new(sc, f)?)
    }

    /// [`Planner::new`] with explicit α constraints instead of those of the scenario's mode
    /// (for tools and tests that impose their own rows; `bounds.rows` must have n_pl coefficients).
    pub fn with_bounds(sc: &Scenario, f: &Formation, bounds: AlphaBounds) -> Result<Planner, PlanError> {
        if let Some(r) = bounds.rows.iter().find(|r| r.coeffs.len() != f.n_pl()) {
            return Err(PlanError::Bounds(format!(
                "a row has {} coefficients, the formation has {} primary leaders",
                r.coeffs.len(),
                f.n_pl()
            )));
        }
        let qp = AlphaQp::new(f, sc.planner.zeta, sc.planner.objective, &bounds).map_err(PlanError::Setup)?;
        let n_pl = f.n_pl();
        Ok(Planner {
            qp,
            bounds,
            filter: Prefilter::new(sc.planner.smoothing_bandwidth, 1.0 / sc.planner.rate_hz),
            trajectory: sc.trajectory.clone(),
            rate_hz: sc.planner.rate_hz,
            next_k: None,
            core: n_pl - 1,
            state: vec![[0.0; JET_ORDERS]; n_pl],
            out: PlanTick {
                k: 0,
                t: 0.0,
                alpha_qp: vec![0.0; n_pl],
                alpha: vec![[0.0; JET_ORDERS]; n_pl],
                s: Jet3::default(),
                solve_us: 0.0,
            },
            last_verified: vec![0.0; n_pl],
            has_verified: false,
            outcome: TickOutcome::Verified,
            n_solved: 0,
            n_almost: 0,
            other_status: BTreeMap::new(),
            resolved_ticks: 0,
            fallback_ticks: 0,
        })
    }

    /// Solve the QP at t_k = k / rate_hz (s = trajectory.jet(t_k)), advance the prefilter;
    /// ticks are called k = 0, 1, 2 … (the first call may be any k: the filters start at rest
    /// on that tick's solution; later calls must be consecutive).
    pub fn tick(&mut self, k: u64) -> Result<&PlanTick, PlanError> {
        if let Some(expected) = self.next_k {
            if k != expected {
                return Err(PlanError::OutOfOrder { expected, got: k });
            }
        }
        let t = k as f64 / self.rate_hz;
        let s = self.trajectory.jet(t);
        let start = Instant::now();
        let outcome = self.solve_verified(s.pos()).map_err(|error| PlanError::Qp { k, t, error })?;
        let solve_us = start.elapsed().as_secs_f64() * 1e6;
        self.outcome = outcome;
        match outcome {
            TickOutcome::Verified => {}
            TickOutcome::Resolved => self.resolved_ticks += 1,
            TickOutcome::Fallback => self.fallback_ticks += 1,
        }
        if self.next_k.is_none() {
            for (x, &u) in self.state.iter_mut().zip(&self.out.alpha_qp) {
                *x = Prefilter::at_rest(u);
            }
        }
        // Report x(t_k), then carry x(t_{k+1}) = Φ x(t_k) + Γ u_k to the next tick.
        self.out.alpha.copy_from_slice(&self.state);
        for (l, (x, &u)) in self.state.iter_mut().zip(&self.out.alpha_qp).enumerate() {
            if l != self.core {
                self.filter.step(x, u);
            }
        }
        self.out.k = k;
        self.out.t = t;
        self.out.s = s;
        self.out.solve_us = solve_us;
        self.next_k = Some(k + 1);
        Ok(&self.out)
    }

    /// The strict solve of one tick into `out.alpha_qp`: the first solve's α is accepted
    /// only when it satisfies every row within [`VERIFY_TOL`]; otherwise the strict re-solve's,
    /// under the same test; otherwise the last verified α (the set does not change over a run,
    /// so it still satisfies every row). With no verified α yet, the error.
    fn solve_verified(&mut self, s: [f64; 3]) -> Result<TickOutcome, QpError> {
        let first = self.qp.solve(s, &mut self.out.alpha_qp);
        match &first {
            Ok(QpStatus::Solved) => self.n_solved += 1,
            Ok(QpStatus::AlmostSolved) => self.n_almost += 1,
            Err(e) => {
                let name = match e {
                    QpError::Infeasible { status } | QpError::Failed { status, .. } => status.clone(),
                    other => format!("{other:?}").split([' ', '(', '{']).next().unwrap_or("error").to_string(),
                };
                *self.other_status.entry(name).or_insert(0) += 1;
            }
        }
        self.out.alpha_qp[self.core] = 0.0;
        if first.is_ok() && self.qp.max_violation(&self.out.alpha_qp) <= VERIFY_TOL {
            self.last_verified.copy_from_slice(&self.out.alpha_qp);
            self.has_verified = true;
            return Ok(TickOutcome::Verified);
        }
        let second = self.qp.solve_strict(s, &mut self.out.alpha_qp);
        self.out.alpha_qp[self.core] = 0.0;
        let violation = self.qp.max_violation(&self.out.alpha_qp);
        if second.is_ok() && violation <= VERIFY_TOL {
            self.last_verified.copy_from_slice(&self.out.alpha_qp);
            self.has_verified = true;
            return Ok(TickOutcome::Resolved);
        }
        if self.has_verified {
            self.out.alpha_qp.copy_from_slice(&self.last_verified);
            return Ok(TickOutcome::Fallback);
        }
        // Nothing verified to fall back on: report what went wrong, first solve first.
        match (first, second) {
            (Err(e), _) => Err(e),
            (Ok(_), Err(e)) => Err(e),
            (Ok(_), Ok(st)) => Err(QpError::Unverified { status: st.name().to_string(), violation }),
        }
    }

    /// How the α of the last tick was obtained.
    pub fn last_outcome(&self) -> TickOutcome {
        self.outcome
    }

    /// The strict planner's counts so far.
    pub fn solver_stats(&self) -> SolverStats {
        let mut solver_status = self.other_status.clone();
        for (name, n) in [("Solved", self.n_solved), ("AlmostSolved", self.n_almost)] {
            if n > 0 {
                solver_status.insert(name.to_string(), n);
            }
        }
        SolverStats {
            solver_status,
            resolved_ticks: self.resolved_ticks,
            fallback_ticks: self.fallback_ticks,
            unverified_ticks: 0,
        }
    }

    /// Resumes a planner that replaces a dead one: the last tick the dead planner published
    /// was `last` with prefilter state `alpha` (the α jets x(t_last)) and QP output
    /// `alpha_qp` (u_last). The primary leaders held u_last meanwhile (see `faults`), so the
    /// prefilter is advanced with u_last up to `first`: x(t_{k+1}) = Φ x(t_k) + Γ u_last for
    /// k = last … first − 1. The next [`Planner::tick`] must be `first`; its α jet then
    /// continues exactly what the leaders flew (C⁴ in α, no jump), and only u changes.
    pub fn resume(&mut self, last: u64, alpha: &[Jet1], alpha_qp: &[f64], first: u64) -> Result<(), PlanError> {
        if alpha.len() != self.state.len() || alpha_qp.len() != self.state.len() || first <= last {
            return Err(PlanError::Bounds(format!(
                "resume: {} α jets and {} QP values for {} primary leaders, from tick {last} to {first}",
                alpha.len(),
                alpha_qp.len(),
                self.state.len()
            )));
        }
        self.state.copy_from_slice(alpha);
        for _ in last..first {
            for (l, (x, &u)) in self.state.iter_mut().zip(alpha_qp).enumerate() {
                if l != self.core {
                    self.filter.step(x, u);
                }
            }
        }
        self.next_k = Some(first);
        Ok(())
    }

    /// The active α constraints.
    pub fn bounds(&self) -> &AlphaBounds {
        &self.bounds
    }

    /// The prefilter.
    pub fn prefilter(&self) -> &Prefilter {
        &self.filter
    }

    /// The QP (for inspecting the last solve: X, duals, slacks).
    pub fn qp(&self) -> &AlphaQp {
        &self.qp
    }
}
