//! `mlcd check`.

use crate::error::{CliError, CmdResult};

/// Runs `mlcd check`.
pub fn run(_args: &crate::cli::CheckArgs) -> CmdResult {
    Err(CliError::failed(anyhow::anyhow!("mlcd check is not implemented yet")))
}
