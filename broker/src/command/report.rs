//! `mlcd report`.

use crate::error::{CliError, CmdResult};

/// Runs `mlcd report`.
pub fn run(_args: &crate::cli::ReportArgs) -> CmdResult {
    Err(CliError::failed(anyhow::anyhow!("mlcd report is not implemented yet")))
}
