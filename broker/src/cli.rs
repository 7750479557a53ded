//! The command line: one `enum Command`, one file per subcommand in `command/`.

use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// mlcd flies quadcopter teams in formation by multi-layer continuum deformation (MLCD).
///
/// Exit codes: 0 success; 1 the run itself failed (for example a safety violation was found,
/// or the scenario is not provably safe); 2 bad input.
#[derive(Debug, Parser)]
#[command(name = "mlcd", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print the safety certificate of a scenario: per-triangle p_min, λ, θ, κ, the α bounds,
    /// and whether they provably keep agents apart and contained (exit 1 if not).
    #[command(display_order = 1)]
    Check(CheckArgs),
    /// Run the planner alone over the scenario and write alpha.csv, plan.csv, plan.json.
    #[command(display_order = 2)]
    Plan(PlanArgs),
    /// Single-process reference simulation: planner, formation and every vehicle in one
    /// process, deterministic; writes summary.json, CSVs and figures.
    #[command(display_order = 3)]
    Sim(SimArgs),
    /// Re-render every figure of a run directory from its files.
    #[command(display_order = 5)]
    Report(ReportArgs),
}

/// Arguments every command that reads a scenario takes.
#[derive(Debug, Clone, Args)]
pub struct ScenarioArgs {
    /// Scenario file (TOML). Default: the embedded paper scenario, helix67.toml.
    #[arg(value_name = "SCENARIO")]
    pub scenario: Option<PathBuf>,
    /// Override the planner objective: `paper` (as printed) or `centroid` (‖p − s‖²).
    #[arg(long, value_enum)]
    pub objective: Option<ObjectiveArg>,
    /// Override the constraint mode: `paper` (the α box) or `certified` (provably safe rows).
    #[arg(long, value_enum)]
    pub constraints: Option<ConstraintsArg>,
}

/// Arguments of commands that run the scenario over time.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// The scenario.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Simulated duration in seconds (overrides `scenario.duration`).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR", default_value = "mlcd-out")]
    pub out: PathBuf,
}

/// `--objective`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ObjectiveArg {
    /// The QP exactly as printed in the paper.
    Paper,
    /// The self-consistent objective ‖p − s‖² + ζ‖α‖².
    Centroid,
}

/// `--constraints`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ConstraintsArg {
    /// The paper's α box.
    Paper,
    /// The α box plus rows that guarantee σ_min(Q_j) ≥ λ_j, and per-leader containment.
    Certified,
}

/// `mlcd check`.
#[derive(Debug, Args)]
pub struct CheckArgs {
    /// The scenario.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Print the certificate as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// `mlcd plan`.
#[derive(Debug, Args)]
pub struct PlanArgs {
    /// Scenario, duration, output.
    #[command(flatten)]
    pub run: RunArgs,
}

/// `mlcd sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// Scenario, duration, output.
    #[command(flatten)]
    pub run: RunArgs,
    /// Rate (Hz) at which agents.csv is written (overrides `runtime.log_hz`).
    #[arg(long, value_name = "HZ")]
    pub log_hz: Option<f64>,
    /// The agent whose desired vs actual trajectory, rotors and thrust are plotted
    /// (default: 67 as in the paper, or the last agent when there is no 67).
    #[arg(long)]
    pub agent: Option<u32>,
    /// Skip rendering figures (they can be made later with `mlcd report`).
    #[arg(long)]
    pub no_figures: bool,
}

/// `mlcd report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// A run directory written by `mlcd sim`, `mlcd run` or `mlcd plan`.
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// The agent whose trajectory, rotors and thrust are plotted
    /// (default: 67 as in the paper, or the run's last agent when there is no 67).
    #[arg(long)]
    pub agent: Option<u32>,
}
