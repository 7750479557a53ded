//! # mlcd-broker: the `mlcd` command
//!
//! The user's entry point: read a scenario, check it, plan it, simulate it in one process,
//! launch it as a distributed swarm, inject faults, record, and render the figures.
//!
//! Layering rule: this crate sits on top; it uses `mlcd-agents` and `mlcd-common`, and
//! nothing uses it. `main.rs` only parses arguments and maps errors to exit codes.
#![allow(confusable_idents, mixed_script_confusables, uncommon_codepoints)]

pub mod cli;
pub mod command;
pub mod error;
pub mod exit_codes;
pub mod figures;
pub mod hosts;
pub mod latency;
pub mod launch;
pub mod limits;
pub mod output;
pub mod plan_record;
pub mod record;
pub mod recording;
