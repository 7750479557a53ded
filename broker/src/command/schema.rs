//! `mlcd schema NAME`: print the JSON Schema of an output file (`summary`, `plan`, …) on
//! standard output ([`crate::output::schema`]).

use crate::error::{CliError, CmdResult};
use crate::output::schema::OutputFile;
use clap::Args;

/// `mlcd schema`.
#[derive(Debug, Args)]
pub struct SchemaArgs {
    /// Which file.
    #[arg(value_enum)]
    pub file: OutputFile,
}

/// Runs `mlcd schema`.
pub fn run(args: &SchemaArgs) -> CmdResult {
    let text = serde_json::to_string_pretty(&args.file.schema()).map_err(|e| {
        CliError::failed(anyhow::anyhow!("unable to print the schema of {} since {e}", args.file.file_name()))
    })?;
    println!("{text}");
    Ok(crate::exit_codes::SUCCESS)
}
