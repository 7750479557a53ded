//! `summary.json` ([`Summary`]) of `mlcd sim` and `mlcd run`, and `services.json`
//! ([`ServicesFile`]) of `mlcd run`.
//!
//! A summary is assembled from three parts that the same code fills in both commands:
//! the run's facts ([`Summary`]'s head fields, and for a swarm [`SwarmFacts`] and
//! [`SwarmRuntime`]), the vehicles' record ([`VehicleSummary`],
//! [`crate::record::VehicleRecorder`]) and the planner's record ([`PlanSummary`],
//! [`crate::plan_record::PlanRecorder`]). `mlcd sim` leaves the swarm fields out (and
//! `runtime` too, unless it recorded `run.mcap`).

use super::plan::PlanSummary;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Summary {
    /// `sim`, or the swarm's mode: `process` / `thread`.
    pub mode: String,
    /// Scenario name.
    pub scenario: String,
    /// Number of agents.
    pub agents: usize,
    /// Simulated time recorded (s): ticks / rate.
    pub duration_s: f64,
    /// Ticks recorded.
    pub ticks: u64,
    /// Planner rate (Hz).
    pub rate_hz: f64,
    /// Vehicle integration step h (s).
    pub vehicle_step_s: f64,
    /// The planner's objective (`paper` / `centroid`).
    pub objective: String,
    /// The α constraint mode (`paper` / `certified`).
    pub constraints: String,
    /// Wall time of the run (s; `mlcd run`: start of the clock → last tick recorded).
    pub wall_s: f64,
    /// Real-time factor: `duration_s / wall_s` (0 when no wall time passed).
    pub rtf: f64,
    /// The first controller faults of the vehicles (saturation, non-finite state), in detail.
    pub controller_fault_events: Vec<ControllerFaultEvent>,
    /// Every injected or observed node fault (`mlcd sim`: none).
    pub faults: Vec<FaultRecord>,
    /// What only a swarm run has (clock, processes, latency).
    #[serde(flatten)]
    pub swarm: Option<SwarmFacts>,
    /// How the run went (`mlcd run`), or only its recording (`mlcd sim` with `run.mcap` / the
    /// live view on; absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub runtime: Option<Runtime>,
    /// The vehicles' record.
    #[serde(flatten)]
    pub vehicles: VehicleSummary,
    /// λ_j per triangle: the lower bound on σ_min(Q_j) (eq. 29).
    pub lambda: Vec<f64>,
    /// The α box per α index (core: 0): the tightest simple bounds of the rows (eqs. 30–31).
    pub alpha_bounds: AlphaBox,
    /// δ, the tracking-error bound the safety margins assume (eq. 28) (m).
    pub delta: f64,
    /// Ticks where some triangle's σ_min < λ_j (1 − 1e-6).
    pub safety_violations: u64,
    /// The planner's record (= `plan.json`).
    pub plan: PlanSummary,
    /// The formation as the figures draw it.
    pub formation: FormationSummary,
}

/// `summary.json` of a run whose broker died (SIGKILL) before it ended, written by the
/// sentinel (`launch::sentinel`): the run is incomplete, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IncompleteSummary {
    /// The swarm's mode: `process` / `thread`.
    pub mode: String,
    /// Always `false`: the run did not end.
    pub complete: bool,
    /// What the sentinel found and did.
    pub runtime: IncompleteRuntime,
}

/// `runtime` of an [`IncompleteSummary`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IncompleteRuntime {
    /// The run's id (its namespace).
    pub run_id: String,
    /// Always `false`.
    pub complete: bool,
    /// Always `false`: nobody interrupted it, its broker died.
    pub interrupted: bool,
    /// Why the run is incomplete.
    pub failure: String,
    /// Always `true`.
    pub broker_died: bool,
    /// Node processes the sentinel killed.
    pub nodes_killed_by_sentinel: usize,
    /// iceoryx2 nodes of the run still alive when the sentinel gave up waiting.
    pub iceoryx2_nodes_left_alive: usize,
}

/// The facts only a swarm run (`mlcd run`) has.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SwarmFacts {
    /// `lockstep` or `realtime`.
    pub clock: String,
    /// OS processes that ran nodes (process mode: N + 2; thread mode: 1).
    pub processes: usize,
    /// Latency of the ticks (µs).
    pub latency_us: RunLatency,
}

/// `runtime` of a summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum Runtime {
    /// A swarm run's.
    Swarm(Box<SwarmRuntime>),
    /// A `mlcd sim` run's, with `run.mcap` / the live view on.
    Sim(SimRuntime),
}

impl Runtime {
    /// The swarm's, if this is a swarm run.
    pub fn swarm(&self) -> Option<&SwarmRuntime> {
        match self {
            Runtime::Swarm(r) => Some(r),
            Runtime::Sim(_) => None,
        }
    }
}

/// `runtime` of a `mlcd sim` summary: only the recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimRuntime {
    /// `run.mcap` / the live view.
    pub recording: RecordingSummary,
}

/// One controller fault of a vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ControllerFaultEvent {
    /// Tick during which it happened.
    pub tick: u64,
    /// Agent id.
    pub agent: u32,
    /// What happened.
    pub fault: String,
}

/// The vehicles' part of a summary ([`crate::record::VehicleRecorder`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct VehicleSummary {
    /// Tracking error ‖p − p_des‖ (m).
    pub tracking_error: TrackingError,
    /// Smallest distance between two vehicles over the run (m; `null` without a tick).
    #[serde(with = "super::real")]
    #[schemars(with = "Option<f64>")]
    pub min_distance: f64,
    /// The agent ids at it.
    pub min_distance_pair: [u32; 2],
    /// When (s).
    pub min_distance_t: f64,
    /// Two vehicles closer than this collide: 2ε (m).
    pub collision_distance: f64,
    /// Number of distinct colliding pairs.
    pub collisions: usize,
    /// The first 50 colliding pairs (agent ids).
    pub collision_pairs: Vec<[u32; 2]>,
    /// Vehicle-ticks outside the containment ball ‖p − s‖ ≤ a_max (dead agents' wrecks excepted).
    pub containment_violations: u64,
    /// Total thrust (N).
    pub thrust: Range,
    /// Rotor speeds (rad/s).
    pub rotor_speed: Range,
    /// Vehicle steps with a controller fault.
    pub controller_faults: u64,
    /// Ticks the vehicles were recorded.
    pub vehicle_ticks: u64,
}

/// Tracking-error statistics (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TrackingError {
    /// Largest over every vehicle and tick.
    pub max: f64,
    /// Nearest-rank 99th percentile over every vehicle-tick.
    #[serde(with = "super::real")]
    #[schemars(with = "Option<f64>")]
    pub p99: f64,
    /// Largest per agent id (keys: the ids as text).
    pub per_agent_max: BTreeMap<String, f64>,
}

/// The smallest and largest value seen (`null` both when none was).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Range {
    /// Smallest.
    #[serde(with = "super::real")]
    #[schemars(with = "Option<f64>")]
    pub min: f64,
    /// Largest.
    #[serde(with = "super::real")]
    #[schemars(with = "Option<f64>")]
    pub max: f64,
}

/// The α box per α index (α order, core last).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct AlphaBox {
    /// Lower bounds.
    pub min: Vec<f64>,
    /// Upper bounds.
    pub max: Vec<f64>,
}

/// The formation: agents with layer, reference and leaders; triangles as agent ids.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FormationSummary {
    /// Every agent, in dense order.
    pub agents: Vec<FormationAgent>,
    /// Each triangle of the primary leaders as `[core, l, m]` agent ids.
    pub triangles: Vec<[u32; 3]>,
}

/// One agent of the formation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FormationAgent {
    /// Agent id.
    pub id: u32,
    /// Layer (1 = primary leaders).
    pub layer: u32,
    /// Reference position (m).
    pub reference: [f64; 3],
    /// Leader ids (empty for primary leaders).
    pub leaders: Vec<u32>,
    /// Communication weights, one per leader (eq. 10).
    #[serde(default)]
    pub weights: Vec<f64>,
}

/// What attacked a node: an agent id or a node name (`planner`, `physics`, `probe`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum FaultTarget {
    /// An agent.
    Agent(u32),
    /// Another node, by name.
    Node(String),
}

/// One fault of a swarm run and how the team answered it (docs/faults.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FaultRecord {
    /// The node.
    pub target: FaultTarget,
    /// `kill`, `crash`, `stop` or `hang`.
    pub kind: String,
    /// Sim time of the recorded tick at injection (s).
    pub injected_at: f64,
    /// That tick.
    pub injected_tick: u64,
    /// How the team answered it.
    pub policy: String,
    /// The broker's own detection.
    pub broker: BrokerDetection,
    /// Every node that acted on the fault, first action each.
    pub detected_at: Vec<Detection>,
    /// Nearest-rank statistics of `detected_at[].latency_ms`.
    pub detection_latency_ms: DetectionStats,
    /// Sim time the team was whole again (s).
    pub recovered_at: Option<f64>,
    /// Kill → first tick recorded with the replacement's output (wall s).
    pub rejoin_s: Option<f64>,
    /// Kill → the replacement had opened every port (wall s).
    pub restart_ready_s: Option<f64>,
    /// Agent ids downstream of the fault (the target and its transitive followers).
    pub downstream: Vec<u32>,
    /// What became of the fault when it did not go the plain way.
    pub outcome: Option<String>,
    /// A stop: how long (wall s).
    pub stop_s: Option<f64>,
    /// A stop: kill → continued (wall s).
    pub resumed_latency_s: Option<f64>,
    /// The ticks this fault's figures cover.
    pub window: FaultWindow,
    /// Tracking error after the fault (m).
    pub tracking_error: FaultTracking,
    /// Smallest distance between two vehicles after the fault (m).
    pub min_distance: Option<f64>,
}

/// The broker's detection of a fault.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BrokerDetection {
    /// Kill → confirmed dead (ms).
    pub detected_latency_ms: Option<f64>,
    /// `iceoryx2` (`Node::list`), `kill switch` (thread mode), or empty.
    pub confirmed_by: String,
    /// Cost of the `Node::list` that confirmed it (ms).
    pub node_list_ms: Option<f64>,
    /// Cost of the dead node's cleanup (ms).
    pub cleanup_ms: f64,
    /// Kill → the control notice went out (ms).
    pub notice_latency_ms: Option<f64>,
}

/// One node's action on a fault.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Detection {
    /// The node.
    pub node: String,
    /// Sim time of the tick it acted in (s).
    pub at: f64,
    /// That tick.
    pub tick: u64,
    /// Kill → action (wall ms).
    pub latency_ms: f64,
    /// How it noticed.
    pub how: Option<String>,
}

/// p50 / p99 / max of a few samples (`null` when there are none).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct DetectionStats {
    /// Median.
    pub p50: Option<f64>,
    /// 99th percentile.
    pub p99: Option<f64>,
    /// Largest.
    pub max: Option<f64>,
    /// Number of samples.
    pub count: usize,
}

/// Ticks a fault's window covers: from its tick to the next effective fault's (`null`: the end).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FaultWindow {
    /// First tick.
    pub from_tick: u64,
    /// First tick after the window.
    pub until_tick: Option<u64>,
}

/// Tracking error after a fault (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FaultTracking {
    /// Over every vehicle.
    pub max: f64,
    /// Over the vehicles not downstream of the fault.
    pub max_not_downstream: f64,
}

/// A latency stream in µs ([`crate::latency::us_stats`]); only `count` when it is empty.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
pub struct LatencyUs {
    /// Median.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p50: Option<f64>,
    /// 90th percentile.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p90: Option<f64>,
    /// 99th percentile.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p99: Option<f64>,
    /// 99.9th percentile.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p999: Option<f64>,
    /// Largest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<f64>,
    /// Mean.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<f64>,
    /// Number of samples.
    pub count: u64,
}

/// A count per tick (wake-ups); only `count` when it is empty.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
pub struct CountStats {
    /// Median.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p50: Option<u64>,
    /// 99th percentile.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p99: Option<u64>,
    /// Largest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<u64>,
    /// Mean.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<f64>,
    /// Number of ticks.
    pub count: u64,
}

/// `latency_us` of a swarm run: per layer, per hop, end to end (µs).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
pub struct RunLatency {
    /// Per layer L (keys: `"1"`, `"2"`, …): planner publish → layer L's last agent published.
    pub layers: BTreeMap<String, LatencyUs>,
    /// Per layer L: an agent's publish − its last input's publish.
    pub hop: BTreeMap<String, LatencyUs>,
    /// Planner publish → physics had every jet.
    pub end_to_end: LatencyUs,
    /// The in-run probe's raw one-way iceoryx2 hop (`--probe`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub raw_hop: Option<LatencyUs>,
    /// issue 15, runs across hosts only: the hops whose input (the leader jet published last,
    /// or the plan for a primary leader) was published on another host — one-way, publish on
    /// host a → the follower's own publish on host b, both stamped with `CLOCK_MONOTONIC`
    /// (comparable only when the hosts share one clock: namespaces of one machine, or
    /// machines whose monotonic clocks are synchronised; see README "Across hosts").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cross_host_hop: Option<LatencyUs>,
    /// issue 15, runs across hosts only: the hops whose input was published on the
    /// follower's own host.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub local_hop: Option<LatencyUs>,
}

/// SCHED_FIFO of the nodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RtSummary {
    /// Base priority.
    pub base: u8,
    /// `flat` or `chain`.
    pub order: String,
}

/// The failsafe of the vehicles whose leaders are gone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FailsafeSummary {
    /// The mode.
    pub mode: String,
    /// Landing speed (m/s).
    pub land_speed: f64,
    /// Ground height (m).
    pub ground_z: f64,
}

/// `runtime.hosts` of a run across hosts (issue 15, docs/hosts.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HostsSummary {
    /// The hosts file.
    pub file: String,
    /// `auto`, `layer` or `ranges`.
    pub placement: String,
    /// Every host, in file order.
    pub hosts: Vec<HostSummary>,
    /// How many leader → follower edges crossed between hosts.
    pub crossing_edges: usize,
}

/// One host of a run across hosts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HostSummary {
    /// Its name.
    pub name: String,
    /// Its zenoh endpoint.
    pub endpoint: String,
    /// The nodes it ran (iceoryx2 node names).
    pub nodes: Vec<String>,
    /// The leader → follower edges from a leader here to a follower on another host:
    /// `[leader id, follower id]`.
    pub edges_out: Vec<[u32; 2]>,
    /// The host was lost during the run (issue 15: its daemon's liveliness token went away —
    /// the daemon killed, or its link down longer than the zenoh lease); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lost: Option<HostLoss>,
    /// Its link as the broker heard it: the daemon's heartbeats (every 100 ms) and the
    /// silences between them longer than 0.5 s (issue 15: a cut link, a stalled host;
    /// `broker/src/hosts/link.rs`); absent when the run never reached the hosts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub link: Option<LinkSummary>,
}

/// A host's link during a run, from its daemon's heartbeats.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LinkSummary {
    /// Heartbeats received.
    pub beats: u64,
    /// The longest silence between two heartbeats, or since the last one at the end (s).
    pub longest_silence_s: f64,
    /// Every silence longer than 0.5 s, in order.
    pub stalls: Vec<LinkStall>,
}

/// A silence of a host's link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LinkStall {
    /// When it began: wall-clock seconds from the spawn of the run on the hosts to the last
    /// heartbeat before it.
    pub after_s: f64,
    /// How long no heartbeat came (s).
    pub silent_s: f64,
    /// Heartbeats came again (false: silent until the end of the run, e.g. a lost host).
    pub resumed: bool,
}

/// A host lost during a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HostLoss {
    /// Wall-clock seconds from the spawn of the run on the hosts to the loss.
    pub after_s: f64,
    /// The nodes that were running there then (they died with it).
    pub nodes: Vec<String>,
}

/// `runtime` of a swarm run: how it went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SwarmRuntime {
    /// Busy-polling.
    pub poll: bool,
    /// SCHED_FIFO, if on.
    pub rt: Option<RtSummary>,
    /// What followers do when a leader dies.
    pub fault_policy: String,
    /// The failsafe, if the scenario has one.
    pub failsafe: Option<FailsafeSummary>,
    /// Warnings printed at the end of the run.
    pub warnings: Vec<String>,
    /// The run's id (its iceoryx2 namespace).
    pub run_id: String,
    /// Ticks the run was to record.
    pub ticks_planned: u64,
    /// Every planned tick recorded, no failure, no interruption.
    pub complete: bool,
    /// Ctrl-C / SIGTERM.
    pub interrupted: bool,
    /// Why the run failed.
    pub failure: Option<String>,
    /// Launch → every node opened its ports (s).
    pub startup_s: f64,
    /// Stop → every node ended (s).
    pub shutdown_s: f64,
    /// Ticks the planner may run ahead in lockstep.
    pub lockstep_window: u64,
    /// Lockstep: the planner's batch (it publishes once at least this many ticks may go;
    /// 1: every tick as soon as it may).
    #[serde(default = "one")]
    pub lockstep_batch: u64,
    /// Physics wake-ups per tick.
    pub physics_wakeups_per_tick: CountStats,
    /// Realtime: agent inputs extrapolated because late.
    pub stale_inputs: u64,
    /// Realtime: telemetry ticks the broker did not record.
    pub telemetry_dropped: u64,
    /// Namespaces of crashed runs removed before this one.
    pub cleaned_stale_runs: Vec<String>,
    /// Where the time went, per node kind (agents per layer).
    pub profile: BTreeMap<String, NodeProfile>,
    /// `run.mcap` / the live view, when on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recording: Option<RecordingSummary>,
    /// Across hosts (`mlcd run --hosts`, issue 15): where the nodes ran; absent on one host.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hosts: Option<HostsSummary>,
}

/// Where the time of one kind of node went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct NodeProfile {
    /// Nodes of this kind.
    pub nodes: usize,
    /// Ticks processed (the most of any node).
    pub ticks: u64,
    /// WaitSet wake-ups, summed.
    pub wakeups: u64,
    /// Wake-ups per tick and node.
    pub wakeups_per_tick_per_node: f64,
    /// Agents: the wake-ups on which the control listener or the safety interval fired
    /// (the others are input wake-ups: a leader's, the planner's or the barrier's ring).
    #[serde(default)]
    pub timer_wakeups: u64,
    /// Agents: the wake-ups that published nothing (before the start, after the end, timers,
    /// a realtime input deadline, inputs not yet complete).
    #[serde(default)]
    pub idle_wakeups: u64,
    /// Thread mode's agents and physics (issue 13, session 9): the wake-ups that found their
    /// doorbell rung (`mlcd_agents::bell`), summed; absent in process mode and across hosts,
    /// whose wake-ups are iceoryx2 events.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub doorbell_rings: Option<u64>,
    /// Thread mode: the times these nodes' threads parked on their doorbell, summed (a
    /// wait that found a ring pending does not park).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub doorbell_parks: Option<u64>,
    /// Thread mode's agents (issue 13, session 10): the wake-ups on which they received
    /// control, summed — only those whose rings held `events::CONTROL` or that timed out
    /// (`ipc::wait_listener`), not every wake-up.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_polls: Option<u64>,
    /// Planner: how many times it rang the primary leaders (once per batch of ticks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batches: Option<u64>,
    /// Planner: the smallest batch that did not end the run (lockstep: at least
    /// `runtime.lockstep_batch`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_batch: Option<u64>,
    /// CPU time, summed (s).
    pub cpu_s: f64,
    /// CPU time per tick and node (µs).
    pub cpu_us_per_tick_per_node: f64,
    /// Compute time per tick and node (µs).
    pub compute_us_per_tick_per_node: f64,
    /// Time blocked in the WaitSet, summed (s).
    pub wait_s: f64,
    /// Ticks published with a late input.
    pub stale: u64,
    /// Samples skipped.
    pub skipped: u64,
    /// The SCHED_FIFO priorities the nodes ran at (`null`: the default scheduler).
    pub fifo_priority: Vec<Option<u32>>,
    /// Thread mode under `MLCD_THREAD_AFFINITY=sectors` (issue 13, session 10): how many of
    /// these agents ran pinned to one CPU, per CPU index; absent when none was pinned.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_pinned: Option<BTreeMap<String, u64>>,
}

/// `runtime.recording`: what `run.mcap` and the live view recorded (`crate::recording`).
/// The recorder reports it as JSON; unknown fields are refused when it becomes this type, so a
/// field added to the recorder fails loudly until it is added here (it is never dropped).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RecordingSummary {
    /// The MCAP file's name, if written.
    pub mcap: Option<String>,
    /// Its size (bytes; `null` without an MCAP file, `--no-mcap`).
    pub mcap_bytes: Option<u64>,
    /// Frame rate (Hz).
    pub hz: f64,
    /// One frame every this many ticks.
    pub frame_every_ticks: u64,
    /// Frames recorded.
    pub frames: u64,
    /// Log lines recorded.
    pub log_lines: u64,
    /// Fault-detection lines recorded.
    pub detection_lines: u64,
    /// Messages written.
    pub messages: u64,
    /// Nothing was dropped.
    pub lossless: bool,
    /// Capacity of the recorder's queue.
    pub queue_capacity: u64,
    /// Items the queue dropped.
    pub queue_dropped: u64,
    /// The live view, if served.
    pub live: Option<LiveSummary>,
}

/// What the live view served.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LiveSummary {
    /// Listening address.
    pub addr: String,
    /// Clients that connected.
    pub clients: u64,
    /// Messages sent.
    pub sent: u64,
    /// Messages dropped (slow clients).
    pub dropped: u64,
}

/// `services.json` of `mlcd run`: the run's processes and iceoryx2 service graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ServicesFile {
    /// The run's id.
    pub run_id: String,
    /// `process` / `thread`.
    pub mode: String,
    /// The broker's pid.
    pub broker_pid: u32,
    /// Process mode: the pid of the run's launcher, the parent of every node process
    /// (`launch::launcher`); absent in thread mode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub launcher_pid: Option<u32>,
    /// Each node's pid.
    pub pids: Vec<NodePid>,
    /// The service graph (`crate::launch::services::Services::graph`).
    pub graph: serde_json::Value,
}

/// A node and the process that runs it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct NodePid {
    /// Node name.
    pub node: String,
    /// Its pid.
    pub pid: u32,
}

/// `runtime.lockstep_batch` of a summary written before it existed.
fn one() -> u64 {
    1
}
