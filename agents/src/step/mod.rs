//! Pure steps of the node loops (issue 9): the rules — composition, fault policy, glides,
//! failsafe — with no IPC, unit-tested without processes. The node shells
//! ([`crate::agent`], [`crate::physics`]) move samples between iceoryx2 ports and these.
//!
//! Status: the agent's row composition and the physics failsafe live here (the `bypass`
//! composition is `mlcd_common::faults::BypassPlan`); the planner's loop and the agents'
//! per-clock input handling are still in their shells.

pub mod agent;
pub mod physics;
