//! # mlcd-common: the math and the wire
//!
//! Everything here is deterministic, process-free code shared by the node programs
//! (`mlcd-agents`) and the `mlcd` command (`mlcd-broker`):
//!
//! - [`scenario`]: the TOML schema, parsing and field validation;
//! - [`load`]: loading and validating a scenario (every check, in order): what commands call;
//! - [`formation`]: layers, β composition, triangle cells, Δ, `p = Δα + s`;
//! - [`trajectory`]: the desired trajectories `s(t)` with derivatives to snap;
//! - [`planner`]: the α QP (paper eqs. 18–25) on clarabel and the C⁴ smoothing of α;
//! - [`safety`]: α bounds, per-triangle σ_min, every pair's worst case, the distance monitor;
//! - [`certificate`]: the safety certificate of `mlcd check`;
//! - [`generate`]: generated scenarios of any size (`mlcd generate`);
//! - [`jet`]: position…snap jets, the unit of everything that flows to the vehicles;
//! - [`quad`]: the quadcopter plant and its feedback-linearizing controller;
//! - [`engine`]: the world of vehicles stepped over planner ticks (sim and physics node);
//! - [`telemetry`]: what the vehicles report each tick;
//! - [`spatial`]: the grid neighbour search (closest pair, pairs within a distance) in O(N);
//! - [`stats`]: the one percentile definition (nearest rank) of every output;
//! - `wire`: the `#[repr(C)]` iceoryx2 payloads; `naming`: service names and the per-run
//!   namespace — both behind the default `ipc` feature, so the math builds and tests without
//!   any IPC crate (`cargo test -p mlcd-common --no-default-features`).
//!
//! Layering rule: this crate depends on no other mlcd crate; nothing here spawns processes
//! or touches the file system except [`load::load`]. Inside it the modules depend one way,
//! bottom to top: jet, spatial, stats, telemetry, naming → trajectory, quad, wire → scenario
//! → formation → safety → planner → faults → load, certificate, engine, generate
//! (docs/architecture.md; `tests/layers.rs` checks it).
#![allow(confusable_idents, mixed_script_confusables, uncommon_codepoints)]
#![warn(missing_docs)]

pub mod certificate;
pub mod engine;
pub mod faults;
pub mod formation;
pub mod generate;
pub mod jet;
pub mod load;
#[cfg(feature = "ipc")]
pub mod naming;
pub mod planner;
pub mod pool;
pub mod quad;
pub mod safety;
pub mod scenario;
pub mod spatial;
pub mod stats;
pub mod telemetry;
pub mod trajectory;
#[cfg(feature = "ipc")]
pub mod wire;
