//! `mlcd node` (hidden): runs one node of a swarm as an OS process. The broker re-executes
//! its own binary with this subcommand, so there is one binary and the process and thread
//! modes run the same `mlcd_agents::run_node`.
//!
//! The process returns from `main` normally (never `process::exit` while iceoryx2 objects
//! live): every port and the node are dropped and their files removed.

use crate::cli::{NodeArgs, NodeKindArg};
use crate::error::{CliError, CmdResult};
use mlcd_agents::{run_node, NodeKind, RunSpec, StopFlag};

/// Runs `mlcd node`.
pub fn run(args: &NodeArgs) -> CmdResult {
    let spec = RunSpec::read(&args.spec).map_err(CliError::bad)?;
    let kind = match args.kind {
        NodeKindArg::Planner => NodeKind::Planner,
        NodeKindArg::Physics => NodeKind::Physics,
        NodeKindArg::Agent { id } => NodeKind::Agent(id),
        NodeKindArg::InRunProbe => NodeKind::Probe,
        NodeKindArg::Probe { role } => return super::bench::probe_node(&spec, role),
    };
    let prof =
        run_node(&spec, kind, &StopFlag::new().rejoining(std::env::var_os(mlcd_agents::spec::REJOIN_ENV).is_some()))
            .map_err(CliError::failed)?;
    let path =
        args.profile.clone().unwrap_or_else(|| spec.out.join("profile").join(format!("{}.json", kind.node_name())));
    if let Ok(text) = serde_json::to_string(&prof) {
        let _ = std::fs::write(path, text);
    }
    Ok(crate::exit_codes::SUCCESS)
}
