//! The benchmark reports: `bench-latency.json` ([`BenchLatencyReport`]), `bench-sim.json`
//! ([`BenchSimReport`]), `bench-faults.json` ([`BenchFaultsReport`]) and
//! `bench-faults-sweep.json` ([`BenchFaultsSweepReport`]) and `bench-scale.json`
//! ([`BenchScaleReport`]).

use super::summary::{LatencyUs, NodeProfile, RtSummary, RunLatency};
use mlcd_common::stats::Quantiles;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `bench-latency.json` (`mlcd bench latency`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BenchLatencyReport {
    /// Scenario name.
    pub scenario: String,
    /// Number of agents.
    pub agents: usize,
    /// Number of layers.
    pub layers: u32,
    /// Planner rate of every run (Hz).
    pub rate_hz: f64,
    /// Seconds of each swarm run.
    pub duration_s: f64,
    /// SCHED_FIFO, if on.
    pub rt: Option<RtSummary>,
    /// The raw iceoryx2 hop, event-driven (and polling).
    pub raw_hop: Vec<RawHop>,
    /// The swarm runs: process/thread × event/poll.
    pub swarm: Vec<SwarmLatency>,
    /// CPUs of the machine.
    pub cpus: usize,
}

/// The raw iceoryx2 hop between two processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RawHop {
    /// Publish → the echo received (µs).
    pub one_way_us: LatencyUs,
    /// Publish → the answer received (µs).
    pub round_trip_us: LatencyUs,
    /// Ping rate (Hz).
    pub rate_hz: f64,
    /// Busy-polling.
    pub poll: bool,
}

/// One swarm run of the latency bench.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SwarmLatency {
    /// `process-event`, `thread-poll`, …
    pub label: String,
    /// Per layer (keys `"1"`, …): hop p50 / the same run's raw hop p50 (target ≤ 2;
    /// `null` when either is missing).
    pub hop_p50_over_raw_p50: BTreeMap<String, Option<f64>>,
    /// `process` / `thread`.
    pub mode: String,
    /// Busy-polling.
    pub poll: bool,
    /// The run's latency.
    pub latency_us: RunLatency,
    /// Agent inputs extrapolated because late.
    pub stale_inputs: u64,
    /// Where the time went.
    pub profile: BTreeMap<String, NodeProfile>,
    /// Ticks recorded.
    pub ticks: u64,
}

/// `bench-sim.json` (`mlcd bench sim`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BenchSimReport {
    /// Scenario name.
    pub scenario: String,
    /// Number of agents.
    pub agents: usize,
    /// Simulated seconds per run.
    pub duration_s: f64,
    /// Wall time of every run (s), in run order.
    pub wall_s: Vec<f64>,
    /// Wall time statistics over the runs (nearest rank, [`mlcd_common::stats`]).
    pub wall: Quantiles,
    /// Fastest run (s).
    pub min_s: f64,
    /// Real-time factor of the median run.
    pub rtf_median: f64,
}

/// Statistics of a sample, or only `count: 0` when it is empty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum Sample {
    /// count, mean, p50, p90, p99, max (nearest rank).
    Stats(Quantiles),
    /// No sample.
    Empty {
        /// 0.
        count: usize,
    },
}

impl Sample {
    /// The statistics of `v` (NaNs dropped).
    pub fn of(v: impl IntoIterator<Item = f64>) -> Self {
        Quantiles::of(v).map_or(Sample::Empty { count: 0 }, Sample::Stats)
    }
    /// The statistics, if there were samples.
    pub fn stats(&self) -> Option<&Quantiles> {
        match self {
            Sample::Stats(q) => Some(q),
            Sample::Empty { .. } => None,
        }
    }
    /// Number of samples.
    pub fn count(&self) -> usize {
        match self {
            Sample::Stats(q) => q.count,
            Sample::Empty { count } => *count,
        }
    }
}

/// `bench-faults.json` (`mlcd bench faults`): detection latency of agent deaths.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BenchFaultsReport {
    /// Scenario name.
    pub scenario: String,
    /// `process` / `thread`.
    pub mode: String,
    /// Number of agents.
    pub agents: usize,
    /// Planner rate (Hz).
    pub rate_hz: f64,
    /// Seconds of the run.
    pub duration_s: f64,
    /// The injected kills recorded (the latency samples below are theirs).
    pub kills: usize,
    /// Other faults the run saw besides them, kind → count (e.g. `hang`: the supervisor found
    /// an agent that missed its deadline twice over, which a heavily loaded machine can cause).
    #[serde(default)]
    pub other_faults: std::collections::BTreeMap<String, usize>,
    /// Injected kills no node acted on.
    pub undetected: usize,
    /// Kill → each affected node acted (ms).
    pub detection_latency_ms: Sample,
    /// Kill → the first affected node acted (ms).
    pub first_follower_latency_ms: Sample,
    /// Kill → the broker confirmed the death (ms).
    pub broker_detection_ms: Sample,
    /// Kill → the restarted agent rejoined (ms).
    pub rejoin_ms: Sample,
    /// Colliding pairs of the run.
    pub collisions: usize,
    /// The run recorded every tick without failure.
    pub complete: bool,
    /// CPUs of the machine.
    pub cpus: usize,
}

/// `bench-faults-sweep.json` (`mlcd bench faults --sweep`): one run per case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BenchFaultsSweepReport {
    /// Scenario name.
    pub scenario: String,
    /// Seconds of each run.
    pub duration_s: f64,
    /// `process` / `thread`.
    pub mode: String,
    /// `lockstep` / `realtime`.
    pub clock: String,
    /// The fault policy.
    pub policy: String,
    /// Every case, in order.
    pub cases: Vec<SweepCase>,
    /// Runs that exited 0.
    pub exit_0: usize,
    /// Runs without a collision.
    pub collision_free: usize,
    /// CPUs of the machine.
    pub cpus: usize,
}

/// One case of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SweepCase {
    /// The case (`12`, `random:3@10 seed 4`, …).
    pub case: String,
    /// The killed agent's role (`-` for random and chaos cases).
    pub role: String,
    /// What the run did.
    pub result: SweepResult,
}

/// What one sweep run did, from its exit code and `summary.json` (`null`s when it wrote none).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
pub struct SweepResult {
    /// Exit code of `mlcd run` (−1: killed by a signal or not started).
    pub exit: i32,
    /// Colliding pairs.
    pub collisions: Option<usize>,
    /// Smallest distance between two vehicles (m).
    pub min_distance: Option<f64>,
    /// Largest tracking error of the agents no fault killed (m).
    pub max_err_live: Option<f64>,
    /// Agent ids the faults targeted.
    pub killed: Vec<u32>,
    /// Wall time of the run (s).
    pub wall_s: f64,
}

/// One measured part of a row: its numbers, or why it has none.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Part {
    /// The run's exit code (None: not run).
    pub exit: Option<i32>,
    /// Why there are no numbers (limits, a failed run).
    pub skipped: Option<String>,
    /// Wall time of the ticks (s, the summary's `wall_s`).
    pub wall_s: Option<f64>,
    /// Wall time of the whole command (s): start-up, ticks, teardown, outputs.
    pub command_s: Option<f64>,
}

/// One team size.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Row {
    /// N.
    pub agents: usize,
    /// Layers of the generated team.
    pub layers: u32,
    /// Load average (1 min) before and after this size's runs (`null`: unreadable).
    #[serde(default, with = "super::real::reals")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub loadavg: Vec<f64>,
    /// `mlcd sim` (the reference both modes' lockstep CSVs are compared with).
    pub sim: Part,
    /// `mlcd run --mode process` (one process per node); absent when `--modes` leaves it out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub process: Option<ModeRow>,
    /// `mlcd run --mode thread` (every node a thread of one process); absent when `--modes`
    /// leaves it out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thread: Option<ModeRow>,
}

/// One team size in one mode: a lockstep run and a realtime run. A size the limits check
/// (`limits.rs`) refuses in this mode has both parts `skipped` with its message.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ModeRow {
    /// `mlcd run`, lockstep.
    pub lockstep: Part,
    /// Lockstep: launch → every node ready (s, the summary's `runtime.startup_s`).
    pub startup_s: Option<f64>,
    /// Process mode: command start → first node process seen (s): the broker's own set-up
    /// (namespace, services, barrier, recorder) before it launches anything.
    pub before_launch_s: Option<f64>,
    /// Process mode: command start → every node process alive (s).
    pub all_spawned_s: Option<f64>,
    /// The lockstep CSVs equal the sim's byte for byte.
    pub csv_identical: Option<bool>,
    /// Lockstep: the agents' wake-ups per agent tick (`runtime.profile`, all layers).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lockstep_wakeups_per_agent_tick: Option<f64>,
    /// Lockstep: of those, the timer wake-ups (control listener, safety interval).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lockstep_timer_wakeups_per_agent_tick: Option<f64>,
    /// Lockstep: the agents' CPU per agent tick (µs, all layers).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lockstep_agent_cpu_us_per_tick: Option<f64>,
    /// Lockstep: the planner's batch (`runtime.lockstep_batch`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lockstep_batch: Option<u64>,
    /// Lockstep, process mode: descriptors per agent node process (median over them, max
    /// over time; `null` in thread mode, whose nodes share the one process's).
    pub fds_per_node: Option<u64>,
    /// Lockstep: the most descriptors of any process of the run (thread mode: the one
    /// process), sampled from /proc.
    pub fds_max: Option<u64>,
    /// Lockstep, process mode: RSS per agent node process (MiB, median; `null` in thread
    /// mode).
    pub rss_mib_per_node: Option<f64>,
    /// Lockstep: the largest RSS of any process (MiB; thread mode: the one process), sampled
    /// from /proc.
    pub rss_mib_max: Option<f64>,
    /// `mlcd run --clock realtime`.
    pub realtime: Part,
    /// Realtime: launch → every node ready (s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime_startup_s: Option<f64>,
    /// End-to-end latency p50 (ms).
    pub e2e_p50_ms: Option<f64>,
    /// End-to-end latency p99 (ms).
    pub e2e_p99_ms: Option<f64>,
    /// End-to-end latency samples behind the quantiles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub e2e_samples: Option<u64>,
    /// Stale inputs at physics.
    pub stale_inputs: Option<u64>,
    /// Realtime: CPU of every node per tick (ms: Σ `runtime.profile.*.cpu_s` /
    /// `runtime.ticks_planned`; 100 ms per tick is one core at 10 Hz).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime_cpu_ms_per_tick: Option<f64>,
    /// Realtime: the agents' CPU per agent tick (µs, all layers).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime_agent_cpu_us_per_tick: Option<f64>,
    /// Realtime, thread mode: the one process's most descriptors (sampled; process mode's
    /// realtime run is not sampled, a /proc pass over its nodes would load the measurement).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime_fds_max: Option<u64>,
    /// Realtime, thread mode: the one process's largest RSS (MiB, sampled).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime_rss_mib_max: Option<f64>,
}

/// `bench-scale.json` (`mlcd bench scale`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BenchScaleReport {
    /// Simulated seconds of sim and lockstep.
    pub duration_s: f64,
    /// Seconds of the realtime run.
    pub realtime_duration_s: f64,
    /// The modes measured (`process`, `thread`), in order.
    pub modes: Vec<String>,
    /// The realtime runs' SCHED_FIFO base priority (`--rt-priority`; `null`: the normal
    /// scheduler).
    #[serde(default)]
    pub rt_priority: Option<u8>,
    /// Load average (1 min) at the start and at the end of the last `mlcd bench scale`
    /// (`--append`: each row has its own; `null`: unreadable).
    #[serde(with = "super::real::reals")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub loadavg: Vec<f64>,
    /// CPUs of the machine.
    pub cpus: usize,
    /// One per size, by ascending N (`--append` adds to the rows of earlier runs).
    pub rows: Vec<Row>,
}

/// The ping side's report of `mlcd bench zenoh --json FILE` (issue 15): the raw zenoh round
/// trip over one link, one ping in flight at a time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BenchZenohReport {
    /// Key expression prefix (`KEY/ping`, `KEY/pong`).
    pub key: String,
    /// Endpoint the ping connected to.
    pub connect: Option<String>,
    /// Endpoint the ping listened on.
    pub listen: Option<String>,
    /// Payload bytes per sample.
    pub size_b: u64,
    /// Pause between the start of two pings (ms).
    pub interval_ms: f64,
    /// A ping not answered within this time is lost (ms).
    pub timeout_ms: u64,
    /// Pings measured.
    #[schemars(range(min = 1))]
    pub sent: u64,
    /// Pings answered in time.
    pub answered: u64,
    /// Pings not answered in time.
    pub lost: u64,
    /// Answers that came after their ping was given up on.
    pub late: u64,
    /// Pings answered after the last lost one (all of them when none was lost): more than 0
    /// after a cut means the link recovered.
    pub answered_after_last_loss: u64,
    /// Longest time without an answer during the measurement (s).
    pub longest_gap_s: f64,
    /// Time until the pong first answered (s).
    pub connect_s: f64,
    /// Wall time of the measurement (s).
    pub wall_s: f64,
    /// Ping put → its answer received (µs), answered pings only.
    pub round_trip_us: LatencyUs,
}

/// `bench-latency-hosts.json` (`mlcd bench latency --hosts FILE`, issue 15): for one realtime
/// run across hosts, the cross-host hop next to the local hop, and the raw zenoh round trip to
/// every host right after it, over the same links.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BenchLatencyHostsReport {
    /// Scenario name.
    pub scenario: String,
    /// Number of agents.
    pub agents: usize,
    /// Planner rate of the run (Hz).
    pub rate_hz: f64,
    /// Seconds of the run.
    pub duration_s: f64,
    /// The hosts file.
    pub hosts_file: String,
    /// `auto`, `layer` or `ranges`.
    pub placement: String,
    /// Leader → follower edges that crossed hosts.
    pub crossing_edges: usize,
    /// Hops whose input was published on another host: the leader's jet (or the plan)
    /// published on host a → the follower's jet published on host b (µs, one way).
    pub cross_host_hop: LatencyUs,
    /// Hops whose input was published on the follower's own host (µs).
    pub local_hop: LatencyUs,
    /// Planner publish → physics had every jet (µs).
    pub end_to_end: LatencyUs,
    /// The in-run probe's raw iceoryx2 hop on the planner's host (µs, one way).
    pub raw_iceoryx2_hop: Option<LatencyUs>,
    /// The raw zenoh round trip from the broker to each host, measured right after the run
    /// (a quiet swarm: the transport's floor).
    pub raw_zenoh: Vec<ZenohLink>,
    /// The raw zenoh one-way hop the target compares with: round-trip p50 / 2 to the hosts
    /// that receive crossing edges (the smallest of them; µs).
    pub raw_zenoh_one_way_p50_us: Option<f64>,
    /// cross_host_hop p50 / raw_zenoh_one_way_p50_us (the quiet floor, after the run).
    pub cross_p50_over_raw_zenoh_one_way_p50: Option<f64>,
    /// The raw zenoh round trip from the broker to each host *while the swarm ran*, evenly
    /// spread (one ping every 5 ms, round robin over the hosts, outside the ticks' burst
    /// spans since session 9; kept from the clock's start to its end), through the same
    /// daemon sessions the gateways receive on.
    pub raw_zenoh_during_run: Vec<ZenohLink>,
    /// Round-trip p50 / 2 of `raw_zenoh_during_run` to the hosts that receive crossing edges
    /// (the smallest of them; µs).
    pub raw_zenoh_during_run_one_way_p50_us: Option<f64>,
    /// cross_host_hop p50 / raw_zenoh_during_run_one_way_p50_us: the hop against the evenly
    /// spread raw zenoh hop of the same run over the same links (session 8's target ratio).
    pub cross_p50_over_raw_zenoh_during_run_one_way_p50: Option<f64>,
    /// The raw zenoh round trip from the broker to each host in the ticks' *bursts* (issue
    /// 15, session 9): pings back to back for the first `burst_span_us` of every tick, from
    /// the moment its plan is due (predicted from the last plan the broker drained), so they
    /// cross the links while the tick's jets do.
    pub raw_zenoh_burst: Vec<ZenohLink>,
    /// Round-trip p50 / 2 of `raw_zenoh_burst` to the hosts that receive crossing edges (the
    /// smallest of them; µs).
    pub raw_zenoh_burst_one_way_p50_us: Option<f64>,
    /// cross_host_hop p50 / raw_zenoh_burst_one_way_p50_us: the target (≤ 3) since
    /// session 9 (`ratio_uses`).
    pub cross_p50_over_raw_zenoh_burst_one_way_p50: Option<f64>,
    /// How long after each tick's due time the burst-timed pings went (µs).
    pub burst_span_us: f64,
    /// Which raw zenoh hop the target's ratio is against.
    pub ratio_uses: RatioUses,
    /// cross_host_hop p50 − local_hop p50 (µs): what crossing a host costs a hop.
    pub crossing_cost_p50_us: Option<f64>,
    /// Agent inputs extrapolated because late.
    pub stale_inputs: u64,
    /// Ticks recorded.
    pub ticks: u64,
    /// What the one-way times mean (one clock or several).
    pub clock: String,
    /// CPUs of the machine.
    pub cpus: usize,
}

/// Which raw zenoh one-way hop `mlcd bench latency --hosts` holds the cross-host hop against
/// for the issue's ≤ 3× target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum RatioUses {
    /// `raw_zenoh_burst`: the pings timed to the ticks' bursts.
    Burst,
    /// `raw_zenoh_during_run`: the evenly spread pings.
    Spread,
    /// `raw_zenoh`: the quiet pings after the run.
    After,
}

/// The raw zenoh round trip from the broker to one host (`mlcd bench zenoh`'s ping against the
/// daemon's always-on pong).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ZenohLink {
    /// The host's name.
    pub host: String,
    /// Its endpoint.
    pub endpoint: String,
    /// Round trips (µs).
    pub round_trip_us: LatencyUs,
    /// Pings not answered in time.
    pub lost: u64,
}
