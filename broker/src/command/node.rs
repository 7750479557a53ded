//! `mlcd node` (hidden): runs one node of a swarm in this process. Run by hand, by `mlcd
//! bench`'s probes, and — through [`fly`], without an exec — by every node process the run's
//! launcher forks (`launch::launcher`), so there is one binary and the process and thread
//! modes run the same `mlcd_agents::run_node`.
//!
//! The process returns from `main` normally (never `process::exit` while iceoryx2 objects
//! live): every port and the node are dropped and their files removed.
//!
//! Orphan guard (issue 13): [`follow_parent`] arms `PR_SET_PDEATHSIG = SIGTERM`, then checks
//! that the parent is still the process that started this one. A parent that died between
//! the start and the `prctl` is no longer the parent (this process was re-parented): it exits
//! at once instead of running as an orphan. `mlcd node` and the launcher follow the broker
//! named by [`BROKER_PID_ENV`]; each forked node follows the launcher.

use crate::cli::{NodeArgs, NodeKindArg};
use crate::error::{CliError, CmdResult};
use anyhow::anyhow;
use mlcd_agents::{run_node, NodeKind, RunSpec, StopFlag};
use nix::sys::signal::Signal;

/// The environment variable through which the broker passes its pid to the nodes it starts.
pub const BROKER_PID_ENV: &str = "MLCD_BROKER_PID";

/// Arms `PR_SET_PDEATHSIG = SIGTERM` and checks that the parent is still the broker named by
/// [`BROKER_PID_ENV`]. Without the variable (a node started by hand, or a probe of `mlcd bench`)
/// there is no broker to follow and nothing is done.
pub(crate) fn follow_broker() -> Result<(), CliError> {
    let Some(v) = std::env::var_os(BROKER_PID_ENV) else { return Ok(()) };
    let broker: u32 = v
        .to_str()
        .and_then(|s| s.parse().ok())
        .filter(|&p| p > 0)
        .ok_or_else(|| CliError::bad(anyhow!("{BROKER_PID_ENV} = {v:?} is not a process id")))?;
    follow_parent(broker, "the broker").map_err(CliError::failed)
}

/// Arms `PR_SET_PDEATHSIG = SIGTERM` and checks that this process's parent is still `parent`
/// (`who` names it in the error): after the prctl, a parent that dies sends SIGTERM; one that
/// died before is no longer the parent.
pub(crate) fn follow_parent(parent: u32, who: &str) -> anyhow::Result<()> {
    nix::sys::prctl::set_pdeathsig(Signal::SIGTERM).map_err(|e| anyhow!("unable to set PR_SET_PDEATHSIG: {e}"))?;
    let now = nix::unistd::getppid().as_raw();
    if u32::try_from(now).ok() != Some(parent) {
        return Err(anyhow!(
            "{who} (pid {parent}) that started this node is gone (parent is now pid {now}); not starting"
        ));
    }
    Ok(())
}

/// Runs `mlcd node`.
pub fn run(args: &NodeArgs) -> CmdResult {
    follow_broker()?;
    let spec = RunSpec::read(&args.spec).map_err(CliError::bad)?;
    let kind = match args.kind {
        NodeKindArg::Planner => NodeKind::Planner,
        NodeKindArg::Physics => NodeKind::Physics,
        NodeKindArg::Agent { id } => NodeKind::Agent(id),
        NodeKindArg::InRunProbe => NodeKind::Probe,
        NodeKindArg::Probe { role } => return super::bench::probe_node(&spec, role),
    };
    fly(&spec, kind, std::env::var_os(mlcd_agents::spec::REJOIN_ENV).is_some(), args.profile.as_deref())
}

/// Flies node `kind` of the run `spec` in this process and writes its profile to `profile`
/// (default `<out>/profile/<node>.json`): the body of `mlcd node`, and of every node process
/// the run's launcher forks (`launch::launcher`).
pub(crate) fn fly(spec: &RunSpec, kind: NodeKind, rejoin: bool, profile: Option<&std::path::Path>) -> CmdResult {
    let prof =
        run_node::<mlcd_agents::ipc::Svc>(spec, kind, &StopFlag::new().rejoining(rejoin)).map_err(CliError::failed)?;
    let path = profile
        .map(std::path::Path::to_path_buf)
        .unwrap_or_else(|| spec.out.join("profile").join(format!("{}.json", kind.node_name())));
    if let Ok(text) = serde_json::to_string(&prof) {
        let _ = std::fs::write(path, text);
    }
    Ok(crate::exit_codes::SUCCESS)
}
