//! `mlcd report DIR [--agent ID]`: re-render every figure of a run directory from its files.
//!
//! Prints each file written, then a note per figure skipped (an absent file or column).
//! Exit 0 when it rendered; 2 when the directory is missing, unreadable or holds no run file,
//! or a file in it is malformed (the message names the file and line); 1 when writing a
//! figure failed.

use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use crate::figures::{self, FigureError};
use crate::output::summary::FormationSummary;

/// Runs `mlcd report`.
pub fn run(args: &crate::cli::ReportArgs) -> CmdResult {
    let agent = args.agent.unwrap_or_else(|| default_agent(&args.dir));
    let r = figures::render_dir(&args.dir, agent).map_err(classify)?;
    for p in &r.written {
        println!("wrote {}", p.display());
    }
    for s in &r.skipped {
        println!("skipped {}: {}", s.figure, s.reason);
    }
    if r.written.is_empty() {
        return Err(CliError::bad(anyhow::anyhow!(
            "{} holds none of alpha.csv, plan.csv, tracking.csv, agents.csv, summary.json: no figure to draw \
             (hint: give the --out directory of `mlcd plan`, `mlcd sim` or `mlcd run`)",
            args.dir.display()
        )));
    }
    Ok(exit_codes::SUCCESS)
}

/// 67 as in the paper when the run has it, else the run's last agent (from `summary.json`'s
/// `formation`; a file without one, such as the sentinel's summary of a run whose broker died,
/// gives 67).
fn default_agent(dir: &std::path::Path) -> u32 {
    #[derive(serde::Deserialize)]
    struct WithFormation {
        formation: FormationSummary,
    }
    let ids: Vec<u32> = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<WithFormation>(&t).ok())
        .map(|s| s.formation.agents.iter().map(|a| a.id).collect())
        .unwrap_or_default();
    if ids.is_empty() || ids.contains(&67) {
        67
    } else {
        ids.last().copied().unwrap_or(67)
    }
}

fn classify(e: FigureError) -> CliError {
    let bad = e.is_bad_input();
    let e = anyhow::Error::new(e);
    if bad {
        CliError::bad(e)
    } else {
        CliError::failed(e)
    }
}
