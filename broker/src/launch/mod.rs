//! Launching a run: its namespace ([`namespace`]), its services ([`services`]), its nodes as
//! processes (forked by the run's [`launcher`]) or threads ([`nodes`]), their supervision ([`supervise`]: kills, stops, deaths,
//! restarts, the watchdog) and its [`sentinel`] (the output-directory lock, and the cleanup
//! after a broker that died).
//!
//! How supervision works (details in [`supervise`] and `docs/faults.md`):
//! - the run loop reaps ended nodes every [`supervise::POLL`] (2 ms; [`nodes::Fleet::poll`]:
//!   waitpid / thread join) and [`supervise::Supervisor::check`] handles them, so a dead node
//!   never deadlocks a lockstep tick;
//! - [`nodes::Fleet::kill`] is a real SIGKILL in process mode (a kill switch in thread mode);
//! - a death is confirmed with iceoryx2's `Node::list` (`NodeState::Dead`), listed only while
//!   a death awaits confirmation and at most every [`supervise::LIST_EVERY`] (it costs
//!   ≈ 12 ms for 68 nodes), and the dead node's resources are freed with iceoryx2's own
//!   `try_remove_stale_resources`; [`namespace::Namespace::remove`] and
//!   [`namespace::clean_stale`] clean a whole run the same way;
//! - every agent's wake-up event is created with `notifier_dead_event` =
//!   `mlcd_agents::ipc::events::NOTIFIER_DEAD`: once the broker has cleaned a dead leader, its
//!   followers' listeners are told;
//! - the survivors learn of a death from one control message (`AGENT_DEAD` /
//!   `PLANNER_DEAD`, `mlcd_common::wire::control`, read as `mlcd_agents::ipc::Notice`); in
//!   lockstep the broker holds its acks until every node has applied it ([`notice`]);
//! - in realtime every input listener has a WaitSet deadline (`runtime.deadline_periods`), and
//!   a late leader's last jet is extrapolated (`wire::flags::STALE_INPUT`).

pub mod launcher;
pub mod namespace;
pub mod nodes;
pub mod notice;
pub mod sentinel;
pub mod services;
pub mod supervise;
