//! `mlcd plan`.

use crate::error::{CliError, CmdResult};

/// Runs `mlcd plan`.
pub fn run(_args: &crate::cli::PlanArgs) -> CmdResult {
    Err(CliError::failed(anyhow::anyhow!("mlcd plan is not implemented yet")))
}
