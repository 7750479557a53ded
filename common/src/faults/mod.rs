//! Faults: what is injected (the [`schedule`]) and what the team does about it (the
//! [`policy`] a follower applies to a dead leader).
//!
//! Pure functions and small state machines, no IPC: the distributed nodes call them when
//! their liveness checks report a death, and the tests call them directly.

pub mod bypass;
pub mod failsafe;
pub mod policy;
pub mod schedule;

pub use bypass::BypassPlan;
pub use failsafe::{blend, glide_weight, Failsafe, FailsafeMode, LandProfile};
pub use policy::{reweight, reweighted_p_min, safe_reweight, FaultPolicy, HoldExtrapolator};
pub use schedule::{check_in_run, check_stops, schedule, tick_of, Kill, KillSpec, KillTarget, SplitMix64, StopSpec};
