//! One module per subcommand.

pub mod bench;
pub mod bench_faults;
#[cfg(feature = "hosts")]
pub mod bench_latency_hosts;
pub mod bench_scale;
pub mod bench_sim;
#[cfg(feature = "hosts")]
pub mod bench_zenoh;
pub mod check;
pub mod generate;
pub mod node;
pub mod plan;
pub mod replay;
pub mod report;
pub mod run;
pub mod schema;
pub mod sim;

use crate::cli::{ConstraintsArg, ObjectiveArg, RunArgs, ScenarioArgs};
use crate::error::CliError;
use mlcd_common::formation::Formation;
use mlcd_common::load;
use mlcd_common::scenario::{ConstraintMode, Objective, Scenario};

/// Loads the scenario named on the command line (or the embedded one) and applies the
/// command-line overrides; every problem is a [`CliError::BadInput`] naming the file.
pub fn load_scenario(args: &ScenarioArgs, duration: Option<f64>) -> Result<(Scenario, Formation), CliError> {
    let (mut sc, _) = load::load(args.scenario.as_deref())?;
    if let Some(o) = args.objective {
        sc.planner.objective = match o {
            ObjectiveArg::Paper => Objective::Paper,
            ObjectiveArg::Centroid => Objective::Centroid,
        };
    }
    if let Some(c) = args.constraints {
        sc.planner.constraints = match c {
            ConstraintsArg::Paper => ConstraintMode::Paper,
            ConstraintsArg::Certified => ConstraintMode::Certified,
        };
    }
    if let Some(d) = duration {
        if !d.is_finite() || d <= 0.0 {
            return Err(CliError::bad(anyhow::anyhow!("--duration must be a positive number of seconds, got {d}")));
        }
        sc.scenario.duration = d;
    }
    // Re-validate after overrides, so an override can never smuggle in a bad value.
    load::validate(&sc)?;
    let f = Formation::new(&sc)?;
    Ok((sc, f))
}

/// Loads the scenario of a run-type command.
pub fn load_run(args: &RunArgs) -> Result<(Scenario, Formation), CliError> {
    load_scenario(&args.scenario, args.duration)
}

/// Creates the output directory (bad input if impossible).
pub fn create_out_dir(out: &std::path::Path) -> Result<(), CliError> {
    std::fs::create_dir_all(out)
        .map_err(|e| CliError::bad(anyhow::anyhow!("unable to create the output directory {}: {e}", out.display())))
}

/// The agent plotted in `agent-<id>`: the one asked for (which must exist), else 67 as in the
/// paper, else the last agent of the last layer.
pub fn figure_agent(asked: Option<u32>, f: &Formation, sc: &Scenario) -> Result<u32, CliError> {
    match asked {
        Some(id) if f.index.contains_key(&id) => Ok(id),
        Some(id) => Err(CliError::bad(anyhow::anyhow!("--agent {id}: no such agent in {}", sc.origin))),
        None if f.index.contains_key(&67) => Ok(67),
        None => Ok(f.ids.last().copied().unwrap_or(0)),
    }
}

/// Puts the broker under SCHED_FIFO at the base `priority`, when asked (the nodes it starts
/// inherit it, then each takes its own, [`mlcd_agents::sched::enter`]).
pub fn set_rt_priority(priority: Option<u8>) -> Result<(), CliError> {
    let Some(p) = priority else { return Ok(()) };
    if let Err(e) = mlcd_agents::sched::set_fifo(u32::from(p)) {
        return Err(CliError::bad(anyhow::anyhow!(
            "--rt-priority {p}: unable to switch to SCHED_FIFO: {e}\n  (hint: it needs root or CAP_SYS_NICE)"
        )));
    }
    Ok(())
}
