//! Loading and validating a scenario: the top step of the crate's layers, the one place that
//! reads a file and runs every check, so that a scenario that loads is one that can run.
//!
//! In order (the first failure is reported, naming the file, then the field or agent):
//! 1. parse ([`Scenario::from_toml`]): TOML syntax, unknown fields, types;
//! 2. the numbers ([`Scenario::validate_numbers`]);
//! 3. the fault specs ([`crate::faults::validate`]);
//! 4. the leader graph ([`Scenario::validate_graph`]);
//! 5. the geometry ([`Formation::new`]): cells, degenerate triangles, references;
//! 6. the α bounds ([`check_bounds`]): the constraint set of the scenario's mode is not empty.

use crate::formation::Formation;
use crate::safety::AlphaBounds;
use crate::scenario::{ConstraintMode, Scenario, ScenarioError, HELIX67_NAME, HELIX67_TOML};
use std::path::Path;

/// Loads a scenario from `path` (or the embedded paper scenario when `None`), parses,
/// validates it and builds its formation, so a scenario that loads is one that can run.
pub fn load(path: Option<&Path>) -> Result<(Scenario, Formation), ScenarioError> {
    let sc = match path {
        None => Scenario::from_toml(HELIX67_TOML, HELIX67_NAME)?,
        Some(p) => {
            let file = p.display().to_string();
            let text = std::fs::read_to_string(p).map_err(|source| ScenarioError::Io { file: file.clone(), source })?;
            Scenario::from_toml(&text, &file)?
        }
    };
    validate(&sc)?;
    let f = Formation::new(&sc)?;
    check_bounds(&sc, &f)?;
    Ok((sc, f))
}

/// Every check of a parsed scenario that needs no formation: the numbers, the fault specs,
/// the leader graph (steps 2–4 of the module docs).
pub fn validate(sc: &Scenario) -> Result<(), ScenarioError> {
    sc.validate_numbers()?;
    crate::faults::validate(sc)?;
    sc.validate_graph()
}

/// The bound-feasibility check [`load`] runs: the α constraints of the scenario's
/// constraint mode must be non-empty (per leader, per triangle, and jointly, the last by
/// solving the planner's QP once at t = 0, [`crate::planner::qp::feasible_point`]).
///
/// The pair rows of certified mode are not built here (they cost an all-pairs pass): the
/// planner builds them ([`AlphaBounds::new`]) and `mlcd check` reports them.
pub fn check_bounds(sc: &Scenario, f: &Formation) -> Result<(), ScenarioError> {
    let b = AlphaBounds::per_cell(sc, f, sc.planner.constraints).map_err(|e| sc.invalid(format!("α bounds: {e}")))?;
    if b.mode == ConstraintMode::Certified {
        crate::planner::qp::feasible_point(f, &b).map_err(|e| sc.invalid(format!("α bounds: {e}")))?;
    }
    Ok(())
}
