//! Pure steps of the node loops (issue 9): the rules — composition, fault policy, glides,
//! failsafe — with no IPC, unit-tested without processes. The node shells
//! ([`crate::agent`], [`crate::physics`], [`crate::planner`]) move samples between iceoryx2 ports and these.
//!
//! Here: the agent's row composition, glides and held plan ([`agent`]), the physics failsafe
//! of dead vehicles ([`physics`]), the planner's pacing, resume and plan message
//! ([`planner`]); the `bypass` composition is `mlcd_common::faults::BypassPlan`. Still in the
//! agent shell: its per-clock input readiness (which inbox samples make a tick complete).

pub mod agent;
pub mod physics;
pub mod planner;
