//! `mlcd sim`.

use crate::error::{CliError, CmdResult};

/// Runs `mlcd sim`.
pub fn run(_args: &crate::cli::SimArgs) -> CmdResult {
    Err(CliError::failed(anyhow::anyhow!("mlcd sim is not implemented yet")))
}
