//! The command line: one `enum Command`, one file per subcommand in `command/`.

use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// mlcd flies quadcopter teams in formation by multi-layer continuum deformation (MLCD).
///
/// Exit codes: 0 success; 1 the run itself failed (for example a safety violation was found,
/// or the scenario is not provably safe); 2 bad input.
#[derive(Debug, Parser)]
#[command(name = "mlcd", version, propagate_version = true)]
pub struct Cli {
    /// More detail in the nodes' logs (`DIR/logs/<node>.log`): sets `RUST_LOG=mlcd=debug`
    /// for the run unless `RUST_LOG` is set.
    #[arg(short, long, global = true)]
    pub verbose: bool,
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
    /// The distributed swarm: planner, physics and one node per agent, as OS processes or
    /// threads, over zero-copy iceoryx2; records the same files as `mlcd sim` plus latency.
    #[command(display_order = 4)]
    Run(RunCmdArgs),
    /// Re-render every figure of a run directory from its files.
    #[command(display_order = 5)]
    Report(ReportArgs),
    /// Re-execute a recorded realtime run in lockstep, every node making the choice it made,
    /// and write the same CSVs byte for byte (issue 14.4).
    #[command(display_order = 5)]
    Replay(ReplayArgs),
    /// Benchmarks that print numbers: `mlcd bench sim`, `mlcd bench latency`.
    #[command(display_order = 6, subcommand)]
    Bench(BenchCommand),
    /// Write a generated scenario: N agents in layers of bounded fan-out, spaced so that it
    /// passes `mlcd check --constraints certified`.
    #[command(display_order = 7)]
    Generate(GenerateArgs),
    /// Print the JSON Schema of an output file: summary, plan, services, bench-latency,
    /// bench-sim, bench-faults, bench-faults-sweep (issue 12), bench-zenoh, bench-latency-hosts (issue 15).
    #[command(display_order = 8)]
    Schema(crate::command::schema::SchemaArgs),
    /// The daemon of one machine of a swarm across hosts (issue 15): listens on a zenoh
    /// endpoint, starts the nodes a broker's `mlcd run --hosts FILE` places here.
    #[command(display_order = 9)]
    Host(HostArgs),
    /// Internal: run one node of a swarm (the broker re-executes itself with this).
    #[command(hide = true)]
    Node(NodeArgs),
    /// Internal: the run's launcher, which forks every node process of a run
    /// (`broker/src/launch/launcher.rs`).
    #[command(hide = true)]
    Launcher(LauncherArgs),
    /// Internal: the run's sentinel, which cleans up after a broker that died
    /// (`broker/src/launch/sentinel.rs`).
    #[command(hide = true)]
    Sentinel(SentinelArgs),
}

/// `mlcd host` (issue 15, docs/hosts.md).
#[derive(Debug, Args)]
pub struct HostArgs {
    /// The zenoh endpoint to listen on (default `tcp/0.0.0.0:7447`).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Option<String>,
    /// The host's name in hosts files (default: the hostname).
    #[arg(long, value_name = "NAME")]
    pub name: Option<String>,
}

/// `mlcd launcher` (hidden).
#[derive(Debug, Args)]
pub struct LauncherArgs {
    /// The run spec written by the broker.
    #[arg(long, value_name = "FILE")]
    pub spec: PathBuf,
    /// Where each node's stderr goes (`<DIR>/<node>.log`).
    #[arg(long, value_name = "DIR")]
    pub logs: PathBuf,
}

/// `mlcd sentinel` (hidden).
#[derive(Debug, Args)]
pub struct SentinelArgs {
    /// The run's namespace id.
    #[arg(long, value_name = "ID")]
    pub run_id: String,
    /// The run's output directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// process or thread (recorded in the summary it writes).
    #[arg(long, value_name = "MODE")]
    pub mode: String,
    /// The sentinel of an `mlcd host` daemon's part of a run (issue 15): it cleans the
    /// part's namespace after a dead daemon and writes no summary.
    #[arg(long, value_name = "NAME")]
    pub host: Option<String>,
}

/// `--mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    /// One OS process per node (N + 2 processes).
    Process,
    /// One thread per node inside the broker.
    Thread,
}

/// `--clock`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ClockArg {
    /// Deterministic, as fast as possible; results equal `mlcd sim`.
    Lockstep,
    /// Paced by the wall clock at the planner rate; nodes use the newest data.
    Realtime,
}

/// `mlcd run`.
#[derive(Debug, Args)]
pub struct RunCmdArgs {
    /// Scenario, duration, output.
    #[command(flatten)]
    pub run: RunArgs,
    /// Processes or threads.
    #[arg(long, value_enum, default_value = "process")]
    pub mode: ModeArg,
    /// lockstep (deterministic) or realtime (wall clock).
    #[arg(long, value_enum, default_value = "lockstep")]
    pub clock: ClockArg,
    /// Busy-poll instead of sleeping on iceoryx2 events (burns every core; for benchmarks).
    #[arg(long)]
    pub poll: bool,
    /// Real-time scheduling of the swarm.
    #[command(flatten)]
    pub rt: RtArgs,
    /// Override the planner rate (Hz), e.g. `--rate 100` for the realtime latency benchmark.
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// What the run records and plots.
    #[command(flatten)]
    pub record: RecordArgs,
    /// Fault injection: SIGKILL `AGENT@T`, `random:K@T`, `planner@T` or `physics@T` at
    /// simulated time T (repeatable; added to the scenario's `faults.kill`).
    #[arg(long = "kill", value_name = "TARGET@T")]
    pub kill: Vec<String>,
    /// Hang injection: stop agent AGENT at simulated time T for D wall-clock seconds
    /// (SIGSTOP, then SIGCONT; thread mode: its thread blocks), e.g. `9@5+20` (repeatable;
    /// added to the scenario's `faults.stop`).
    #[arg(long = "stop", value_name = "AGENT@T+D")]
    pub stop: Vec<String>,
    /// What followers do when a leader dies (overrides `faults.policy`; default bypass).
    #[arg(long, value_name = "bypass|reweight|hold|restart")]
    pub policy: Option<String>,
    /// What a dead agent's vehicle does (overrides `faults.failsafe`; default land).
    #[arg(long, value_name = "land|hover")]
    pub failsafe: Option<String>,
    /// Chaos mode: random agent kills at RATE per simulated second (Poisson; overrides
    /// `faults.chaos_rate`).
    #[arg(long, value_name = "RATE")]
    pub chaos: Option<f64>,
    /// Seed of `random:K` and chaos kills (overrides `faults.seed`; default 0).
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
    /// Also run a transport probe: one extra node woken by the planner with the primary
    /// leaders, doing no work; its one-way latency is reported as `latency_us.raw_hop`, the
    /// floor the per-hop latency is compared with (same rate, same load, same run).
    #[arg(long)]
    pub probe: bool,
    /// Across hosts (issue 15): run the nodes on the `mlcd host` daemons of this TOML file
    /// (`[[hosts]]` name + endpoint, `placement`; docs/hosts.md).
    #[arg(long, value_name = "FILE")]
    pub hosts: Option<PathBuf>,
}

/// `mlcd bench …`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Raw iceoryx2 hop vs the swarm's per-layer and end-to-end latency, process and thread
    /// mode, event-driven and polling, side by side; prints a table and writes JSON.
    Latency(BenchLatencyArgs),
    /// The single-process reference simulation (default: the full paper scenario): wall time
    /// and real-time factor over repeated runs.
    Sim(crate::command::bench_sim::BenchSimArgs),
    /// Fault detection latency in realtime mode: SIGKILL random agents during one run and
    /// measure how fast every affected node acts on it (p50/p99/max).
    Faults(crate::command::bench_faults::BenchFaultsArgs),
    /// How the runtime grows with the team size (issue 13): generated teams of each N, sim,
    /// and in process and thread mode lockstep wall time, start-up, descriptors and RSS,
    /// realtime latency and CPU per tick; prints a table, writes bench-scale.json and a
    /// log–log figure.
    Scale(crate::command::bench_scale::BenchScaleArgs),
    /// The raw zenoh round trip over a link (issue 15): `--role pong` echoes, `--role ping`
    /// measures p50/p99/max; prints a table, `--json FILE` writes the ping's report.
    #[cfg(feature = "hosts")]
    Zenoh(crate::command::bench_zenoh::BenchZenohArgs),
}

/// `--rt-priority` and `--rt-order`, shared by `mlcd run` and `mlcd bench latency`.
#[derive(Debug, Clone, Args)]
pub struct RtArgs {
    /// Run every node of the swarm under SCHED_FIFO at this base priority (1–99; needs root
    /// or CAP_SYS_NICE). On a shared machine this keeps other work from delaying the swarm:
    /// realtime end-to-end p99 ≈ 2 ms instead of 5–8 ms (README).
    #[arg(long, value_name = "PRIORITY", value_parser = clap::value_parser!(u8).range(1..=99))]
    pub rt_priority: Option<u8>,
    /// With --rt-priority: `flat` runs every node at the base priority (woken nodes queue in
    /// FIFO order: the best end-to-end latency); `chain` gives layer k base + k and physics
    /// base + layers + 1, so data in flight drains first (short deep-layer hops, longer
    /// upper-layer hops; README).
    #[arg(long, value_enum, default_value = "flat", requires = "rt_priority")]
    pub rt_order: RtOrderArg,
}

/// `--rt-order`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RtOrderArg {
    /// Every node at the base priority.
    Flat,
    /// Priority rising along the chain planner → layers → physics.
    Chain,
}

impl RtArgs {
    /// The scheduling the nodes are told.
    pub fn sched(&self) -> Option<mlcd_agents::sched::RtSched> {
        use mlcd_agents::sched::{RtOrder, RtSched};
        self.rt_priority.map(|base| RtSched {
            base,
            order: match self.rt_order {
                RtOrderArg::Flat => RtOrder::Flat,
                RtOrderArg::Chain => RtOrder::Chain,
            },
        })
    }
}

/// `mlcd bench latency`.
#[derive(Debug, Args)]
pub struct BenchLatencyArgs {
    /// The scenario.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Planner rate of the swarm runs (Hz).
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Real-time scheduling of the swarm.
    #[command(flatten)]
    pub rt: RtArgs,
    /// Simulated (= wall) seconds of each swarm run.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Messages of the raw hop measurement.
    #[arg(long, default_value_t = 2000)]
    pub samples: u64,
    /// Where to write bench-latency.json and the runs.
    #[arg(long, value_name = "DIR", default_value = "mlcd-bench")]
    pub out: PathBuf,
    /// Skip the polling variants (they keep both cores busy).
    #[arg(long)]
    pub no_poll: bool,
    /// Across hosts (issue 15): one realtime run on the `mlcd host` daemons of this hosts
    /// file with the probe; reports the cross-host hop, the local hop and the raw zenoh round
    /// trip to every host (`bench-latency-hosts.json`).
    #[arg(long, value_name = "FILE")]
    pub hosts: Option<PathBuf>,
}

/// `mlcd node` (hidden).
#[derive(Debug, Args)]
pub struct NodeArgs {
    /// The run spec written by the broker.
    #[arg(long, value_name = "FILE")]
    pub spec: PathBuf,
    /// Where to write this node's profile (JSON).
    #[arg(long, value_name = "FILE")]
    pub profile: Option<PathBuf>,
    /// Which node.
    #[command(subcommand)]
    pub kind: NodeKindArg,
}

/// The node kinds.
#[derive(Debug, Clone, Subcommand)]
pub enum NodeKindArg {
    /// The planner.
    Planner,
    /// Physics.
    Physics,
    /// One agent.
    Agent {
        /// Its id.
        id: u32,
    },
    /// The in-run transport probe (`mlcd run --probe`).
    InRunProbe,
    /// Raw hop probe: echo or measure one-hop latency (bench).
    Probe {
        /// 0 = the echoing side.
        role: u32,
    },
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

/// What `mlcd sim` and `mlcd run` record and plot.
#[derive(Debug, Clone, Args)]
pub struct RecordArgs {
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
    /// Do not write the Foxglove recording run.mcap (docs/recording.md).
    #[arg(long)]
    pub no_mcap: bool,
    /// Frames per simulated second of run.mcap and the live view: 3D scene, poses, numeric
    /// channels (default: the `--log-hz` rate; capped at the planner rate).
    #[arg(long, value_name = "HZ", allow_negative_numbers = true)]
    pub mcap_hz: Option<f64>,
    /// Serve the recording's channels live over the Foxglove WebSocket protocol on ADDR
    /// (`HOST:PORT` or `PORT`; default 127.0.0.1:8765). Meant for `--clock realtime`.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = crate::recording::live::DEFAULT_ADDR)]
    pub live: Option<String>,
}

impl RecordArgs {
    /// `--log-hz`, else the scenario's `runtime.log_hz`; a non-positive rate is bad input.
    pub fn log_hz(&self, scenario_default: f64) -> Result<f64, crate::error::CliError> {
        match self.log_hz {
            Some(h) if !(h.is_finite() && h > 0.0) => {
                Err(crate::error::CliError::bad(anyhow::anyhow!("--log-hz must be a positive rate in Hz, got {h}")))
            }
            Some(h) => Ok(h),
            None => Ok(scenario_default),
        }
    }

    /// `--no-mcap`, `--mcap-hz` (default `log_hz`, the resolved `--log-hz`), `--live` as
    /// recording options; `lossless` runs wait for the recorder instead of dropping frames.
    /// Bad rates and addresses name their flag.
    pub fn recording(
        &self,
        lossless: bool,
        log_hz: f64,
    ) -> Result<crate::recording::RecordingOptions, crate::error::CliError> {
        let bad = |m: String| crate::error::CliError::bad(anyhow::anyhow!(m));
        let hz = match self.mcap_hz {
            Some(h) if !(h.is_finite() && h > 0.0) => {
                return Err(bad(format!("--mcap-hz must be a positive rate in Hz, got {h}")))
            }
            Some(h) => h,
            None => log_hz,
        };
        let live = match self.live.as_deref() {
            None => None,
            Some(a) => {
                let text = if a.parse::<u16>().is_ok() { format!("127.0.0.1:{a}") } else { a.to_string() };
                Some(text.parse::<std::net::SocketAddr>().map_err(|e| {
                    bad(format!("--live {a}: not an address (expected HOST:PORT such as 127.0.0.1:8765, or PORT): {e}"))
                })?)
            }
        };
        Ok(crate::recording::RecordingOptions { mcap: !self.no_mcap, hz, live, lossless })
    }
}

/// `mlcd sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// Scenario, duration, output.
    #[command(flatten)]
    pub run: RunArgs,
    /// What the run records and plots.
    #[command(flatten)]
    pub record: RecordArgs,
    /// Vehicle worker threads (issue 13; default: the machine's cores, one per 128 vehicles at
    /// most). Any number gives the same bytes; 1 runs everything on the calling thread.
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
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

/// `mlcd replay` (issue 14.4).
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The directory of a realtime `mlcd run`.
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Where the replay writes its run directory.
    #[arg(long, value_name = "DIR2")]
    pub out: PathBuf,
    /// Run the nodes as processes or threads (default: as the original run did).
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
}

/// `--trajectory` of `mlcd generate`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GenTrajectoryArg {
    /// The paper's helix.
    Helix,
    /// A straight line at 0.5 m/s.
    Line,
    /// Holding station.
    Hover,
}

/// `mlcd generate`.
#[derive(Debug, Args)]
pub struct GenerateArgs {
    /// Number of agents N (≥ B + 1).
    #[arg(long, value_name = "N")]
    pub agents: usize,
    /// Number of layers P (default: as many as the fan-out needs).
    #[arg(long, value_name = "P")]
    pub layers: Option<u32>,
    /// Largest number of followers one agent leads, K.
    #[arg(long, value_name = "K", default_value_t = 8)]
    pub fanout: usize,
    /// Number of boundary leaders B around the core.
    #[arg(long, value_name = "B", default_value_t = 6)]
    pub boundary: usize,
    /// ε, vehicle radius (m).
    #[arg(long, value_name = "E", default_value_t = 0.3)]
    pub epsilon: f64,
    /// δ, tracking-error bound (m).
    #[arg(long, value_name = "D", default_value_t = 0.1)]
    pub delta: f64,
    /// The desired trajectory.
    #[arg(long, value_enum, default_value = "helix")]
    pub trajectory: GenTrajectoryArg,
    /// Where to write the scenario (TOML).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}
