//! `mlcd bench latency` (stub until implemented below).

use crate::cli::BenchCommand;
use crate::error::{CliError, CmdResult};
use mlcd_agents::RunSpec;

/// Runs `mlcd bench …`.
pub fn run(cmd: &BenchCommand) -> CmdResult {
    match cmd {
        BenchCommand::Latency(_) => Err(CliError::failed(anyhow::anyhow!("not yet"))),
    }
}

/// The probe node (raw hop).
pub fn probe_node(_spec: &RunSpec, _role: u32) -> CmdResult {
    Err(CliError::failed(anyhow::anyhow!("not yet")))
}
