//! The error type every command returns; `main` maps it to an exit code.

use crate::exit_codes;

/// A command's failure, classified by who has to act.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// The user's input is wrong (exit 2).
    #[error("{0:#}")]
    BadInput(anyhow::Error),
    /// The run failed (exit 1).
    #[error("{0:#}")]
    RunFailed(anyhow::Error),
}

impl CliError {
    /// The exit code for this error.
    pub fn exit_code(&self) -> i32 {
        match self {
            CliError::BadInput(_) => exit_codes::BAD_INPUT,
            CliError::RunFailed(_) => exit_codes::RUN_FAILED,
        }
    }
    /// Bad input with a message.
    pub fn bad(e: impl Into<anyhow::Error>) -> Self {
        CliError::BadInput(e.into())
    }
    /// A failed run with a message.
    pub fn failed(e: impl Into<anyhow::Error>) -> Self {
        CliError::RunFailed(e.into())
    }
}

impl From<mlcd_common::scenario::ScenarioError> for CliError {
    fn from(e: mlcd_common::scenario::ScenarioError) -> Self {
        CliError::BadInput(e.into())
    }
}

/// What a command returns: `Ok(code)` for a completed command (0 or 1), `Err` otherwise.
pub type CmdResult = Result<i32, CliError>;
