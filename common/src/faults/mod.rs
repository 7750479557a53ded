//! Faults: what is injected (the [`schedule`]) and what the team does about it (the
//! [`policy`] a follower applies to a dead leader).
//!
//! Pure functions and small state machines, no IPC: the distributed nodes call them when
//! their liveness checks report a death, and the tests call them directly.

pub mod bypass;
pub mod failsafe;
pub mod policy;
pub mod reference;
pub mod schedule;

pub use bypass::BypassPlan;
pub use failsafe::{blend, glide_weight, Failsafe, FailsafeError, FailsafeMode, FailsafeParseError, LandProfile};
pub use policy::{reweight, reweighted_p_min, safe_reweight, FaultPolicy, FaultPolicyParseError, HoldExtrapolator};
pub use reference::Reference;
pub use schedule::{
    check_in_run, check_stops, schedule, tick_of, FaultCheckError, Kill, KillSpec, KillSpecError, KillTarget,
    SplitMix64, StopSpec, StopSpecError,
};

use crate::scenario::{Scenario, ScenarioError};

/// Checks a scenario's `[faults]`: a known policy and failsafe, parseable kill and stop
/// specs naming agents of this scenario, a positive chaos rate. Messages name the field.
pub fn validate(sc: &Scenario) -> Result<(), ScenarioError> {
    let fc = &sc.faults;
    if let Some(p) = &fc.policy {
        FaultPolicy::parse(p).map_err(|e| sc.invalid(format!("field `faults.policy`: {e}")))?;
    }
    Failsafe::of(sc).map_err(|e| sc.invalid(e.to_string()))?;
    for k in &fc.kill {
        let spec = KillSpec::parse(k).map_err(|e| sc.invalid(format!("field `faults.kill`: {e}")))?;
        if let KillTarget::Agent(id) = spec.target {
            if !sc.agents.iter().any(|a| a.id == id) {
                return Err(sc.invalid(format!("field `faults.kill`: `{k}`: agent {id} is not in the scenario")));
            }
        }
    }
    for k in &fc.stop {
        let spec = StopSpec::parse(k).map_err(|e| sc.invalid(format!("field `faults.stop`: {e}")))?;
        if !sc.agents.iter().any(|a| a.id == spec.agent) {
            return Err(sc.invalid(format!("field `faults.stop`: `{k}`: agent {} is not in the scenario", spec.agent)));
        }
    }
    if let Some(r) = fc.chaos_rate {
        if !(r.is_finite() && r > 0.0) {
            return Err(
                sc.invalid(format!("field `faults.chaos_rate` must be a positive number of kills per second, got {r}"))
            );
        }
    }
    Ok(())
}
