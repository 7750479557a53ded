//! Launching a run: its namespace ([`namespace`]), its services ([`services`]), its nodes as
//! processes or threads ([`nodes`]), their supervision ([`supervise`]: kills, stops, deaths,
//! restarts, the watchdog) and its [`sentinel`] (the output-directory lock, and the cleanup
//! after a broker that died).
//!
//! Supervision and the hooks fault handling (issue 5) builds on:
//! - [`nodes::Fleet::poll`] reaps ended nodes (waitpid / thread join) — the run loop calls it
//!   every 100 ms, so a dead node never deadlocks a lockstep tick: today the run stops with
//!   a message naming the node and its log;
//! - [`nodes::Fleet::kill`] is a real SIGKILL in process mode;
//! - [`namespace::node_states`] lists alive and dead iceoryx2 nodes (`Node::list`, from this one
//!   place only: it costs ≈ 12 ms for 68 nodes), and [`namespace::Namespace::remove`] /
//!   [`namespace::clean_stale`] clean dead nodes with iceoryx2's own dead-node cleanup;
//! - every agent's wake-up event is created with `notifier_dead_event` =
//!   `mlcd_agents::ipc::events::NOTIFIER_DEAD`: once the broker has cleaned a dead leader, its
//!   followers' listeners are told;
//! - the control channel carries `AGENT_DEAD` notices (`mlcd_agents::ipc::Control::dead`);
//! - in realtime every input listener has a WaitSet deadline (`runtime.deadline_periods`), and
//!   a late leader's last jet is extrapolated (`wire::flags::STALE_INPUT`).

pub mod namespace;
pub mod nodes;
pub mod notice;
pub mod sentinel;
pub mod services;
pub mod supervise;
