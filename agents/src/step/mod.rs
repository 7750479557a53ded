//! Pure steps of the node loops (issue 9): the rules — input readiness, the choice of
//! samples, composition, fault policy, glides, failsafe — with no IPC, unit-tested without
//! processes. The node shells ([`crate::agent`], [`crate::physics`], [`crate::planner`])
//! move samples between iceoryx2 ports and these.
//!
//! Here: the agent's decisions per clock — readiness, samples, hold, notices, bypass
//! rewiring requests ([`agent_tick`]) — and its row composition, glides and held plan
//! ([`agent`]); an input stream without its port ([`feed`]); the decisions of a realtime run
//! as values and bytes, for replay ([`choice`]); replay's spare feeds, by source ([`spare`]); the physics failsafe of dead vehicles
//! ([`physics`]); the planner's pacing, resume and plan message ([`planner`]). The `bypass`
//! composition is `mlcd_common::faults::BypassPlan`.

pub mod agent;
pub mod agent_tick;
pub mod choice;
pub mod feed;
pub mod physics;
pub mod planner;
pub mod spare;
