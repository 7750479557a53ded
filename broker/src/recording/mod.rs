//! Every run is a recording (issue 14): `run.mcap` for Foxglove, and the same channels live
//! over the Foxglove WebSocket protocol.
//!
//! The run's own thread (the `mlcd sim` loop, the broker of `mlcd run`) only copies each
//! logged tick into a [`frame::Frame`] and hands it to a bounded queue
//! ([`QUEUE_CAPACITY`] items); a recorder thread encodes the JSON messages
//! ([`frame`], [`scene`]), writes them to the MCAP file ([`mcap`]) and to live clients
//! ([`live`]). Lossless runs (`mlcd sim`, lockstep) wait for room in the queue, so the file
//! holds every frame; realtime runs never wait: a frame that finds the queue full is dropped
//! and counted (`summary.json`: `runtime.recording.queue_dropped`).
//!
//! The channel list, schemas and rates are in `docs/recording.md` and [`channels`].
//!
//! Layering: this module knows the run's data types and the supervisor's fault records; it
//! knows nothing of iceoryx2.

pub mod channels;
pub mod frame;
pub mod live;
pub mod mcap;
pub mod scene;
pub mod swarm;

use crate::error::CliError;
use crate::output::summary::{FaultRecord, FaultTarget, LiveSummary, RecordingSummary};
use crate::output::RecordError;
use channels::{Channels, Topic};
use crossbeam::channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use frame::{Frame, Level, LogLine, TickLatency, VehicleState};
use mlcd_common::formation::Formation;
use mlcd_common::planner::PlanTick;
use mlcd_common::scenario::Scenario;
use mlcd_common::telemetry::TickRecord;
use serde_json::Value;
use std::net::SocketAddr;
use std::path::Path;
use std::thread::JoinHandle;
use std::time::Duration;

/// The rate of [`RecordingOptions::off`] (unused while off); `--mcap-hz` defaults to `--log-hz`.
pub const DEFAULT_HZ: f64 = 2.0;
/// Items (frames and log lines) the queue to the recorder thread holds.
pub const QUEUE_CAPACITY: usize = 64;
/// Controller-fault log lines per run (a diverging vehicle faults every tick).
pub const MAX_CONTROLLER_LOGS: u64 = 1000;

/// What a run records (`--no-mcap`, `--mcap-hz`, `--live`).
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingOptions {
    /// Write `run.mcap`.
    pub mcap: bool,
    /// Frames per simulated second.
    pub hz: f64,
    /// Serve the channels live on this address.
    pub live: Option<SocketAddr>,
    /// Wait for room in the queue instead of dropping (deterministic runs).
    pub lossless: bool,
}

impl RecordingOptions {
    /// Records nothing (benchmarks).
    pub fn off() -> Self {
        Self { mcap: false, hz: DEFAULT_HZ, live: None, lossless: true }
    }
}

enum Item {
    Frame(Box<Frame>),
    Log(Topic, LogLine),
    Finish,
}

/// What the recorder thread did.
struct WorkerStats {
    messages: u64,
    bytes: Option<u64>,
    live: Option<live::LiveStats>,
}

struct Worker {
    channels: Channels,
    scene: scene::SceneBuilder,
    f: Formation,
    lambda: Vec<f64>,
    sigma: Vec<f64>,
    mcap: Option<mcap::McapSink>,
    live: Option<live::LiveServer>,
    buf: String,
    last_log: [u64; 2],
    messages: u64,
}

impl Worker {
    fn run(mut self, rx: Receiver<Item>) -> Result<WorkerStats, RecordError> {
        loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(Item::Frame(fr)) => self.frame(&fr)?,
                Ok(Item::Log(topic, l)) => self.log(topic, &l)?,
                Ok(Item::Finish) => {
                    let bytes = match self.mcap.take() {
                        Some(m) => Some(m.finish()?),
                        None => None,
                    };
                    let live = self.live.take().map(live::LiveServer::stop);
                    return Ok(WorkerStats { messages: self.messages, bytes, live });
                }
                Err(RecvTimeoutError::Timeout) => {
                    if let Some(l) = self.live.as_mut() {
                        l.poll();
                    }
                }
                Err(RecvTimeoutError::Disconnected) => {
                    // The run was abandoned: the sink's Drop removes run.mcap.tmp.
                    return Err(RecordError {
                        path: mcap::FILE.into(),
                        source: std::io::Error::other("the recording was abandoned before the run finished"),
                    });
                }
            }
        }
    }

    /// Writes `self.buf` on channel `topic`.
    fn emit(&mut self, topic: Topic, log_ns: u64) -> Result<(), RecordError> {
        let ch = self.channels.index(topic);
        if let Some(m) = self.mcap.as_mut() {
            m.write(ch, log_ns, self.buf.as_bytes())?;
        }
        if let Some(l) = self.live.as_mut() {
            l.publish(ch, log_ns, self.buf.as_bytes());
        }
        self.messages += 1;
        self.buf.clear();
        Ok(())
    }

    fn frame(&mut self, fr: &Frame) -> Result<(), RecordError> {
        if let Some(l) = self.live.as_mut() {
            l.poll();
        }
        let ns = frame::ns(fr.t);
        self.buf.clear();
        self.scene.build(&mut self.buf, ns, fr);
        self.emit(Topic::Scene, ns)?;
        frame::tracking(&mut self.buf, fr);
        self.emit(Topic::Tracking, ns)?;
        frame::alpha(&mut self.buf, fr);
        self.emit(Topic::Alpha, ns)?;
        // σ_min(Q_j) of the smoothed α (eq. 29), the quantity the planner keeps ≥ λ_j.
        if fr.alpha.len() == self.f.n_pl() {
            mlcd_common::safety::triangle_sigmas_into(&self.f, &fr.alpha, &mut self.sigma);
        }
        frame::triangles(&mut self.buf, fr.t, &self.sigma, &self.lambda);
        self.emit(Topic::Triangles, ns)?;
        frame::planner(&mut self.buf, fr);
        self.emit(Topic::Planner, ns)?;
        if let Some(l) = &fr.latency {
            frame::latency(&mut self.buf, fr.t, l);
            self.emit(Topic::Latency, ns)?;
        }
        // The team in three messages (an array per agent), not three per agent.
        frame::poses(&mut self.buf, ns, &fr.vehicles, |v| v.pos);
        self.emit(Topic::Poses, ns)?;
        frame::poses(&mut self.buf, ns, &fr.vehicles, |v| v.des);
        self.emit(Topic::Desired, ns)?;
        frame::agent_states(&mut self.buf, fr.t, &self.f.ids, &fr.vehicles, &fr.states);
        self.emit(Topic::States, ns)?;
        Ok(())
    }

    fn log(&mut self, topic: Topic, l: &LogLine) -> Result<(), RecordError> {
        let slot = usize::from(topic == Topic::Detections);
        let ns = frame::ns(l.t).max(self.last_log[slot]);
        self.last_log[slot] = ns;
        self.buf.clear();
        frame::log(&mut self.buf, l);
        self.emit(topic, ns)
    }
}

/// The recording of one run: the producer side of the queue, and the per-run state the frames
/// need (vehicle states, the tick's latency).
pub struct Recording {
    tx: Option<Sender<Item>>,
    thread: Option<JoinHandle<Result<WorkerStats, RecordError>>>,
    lossless: bool,
    every: u64,
    hz: f64,
    mcap: bool,
    live_addr: Option<SocketAddr>,
    ids: Vec<u32>,
    frames: u64,
    logs: u64,
    queue_dropped: u64,
    states: Vec<VehicleState>,
    faulted: Vec<bool>,
    controller_logs: u64,
    latency: Option<TickLatency>,
    planner_held: bool,
    tracker: swarm::FaultTracker,
}

impl Recording {
    /// Starts the recorder thread for a run of `sc`/`f` writing into `dir`; `None` when
    /// `opts` records nothing. Errors: the address of `--live` cannot be listened on (bad
    /// input), or `run.mcap` cannot be created.
    pub fn start(dir: &Path, sc: &Scenario, f: &Formation, opts: &RecordingOptions) -> Result<Option<Self>, CliError> {
        if !opts.mcap && opts.live.is_none() {
            return Ok(None);
        }
        let channels = Channels::new();
        let live = match opts.live {
            Some(a) => Some(live::LiveServer::bind(a, &channels).map_err(|e| CliError::bad(anyhow::anyhow!("{e}")))?),
            None => None,
        };
        let live_addr = live.as_ref().map(live::LiveServer::addr);
        let every = (sc.planner.rate_hz / opts.hz).round().max(1.0) as u64;
        let mcap = if opts.mcap {
            let meta = [
                ("scenario", sc.scenario.name.clone()),
                ("agents", f.len().to_string()),
                ("rate_hz", sc.planner.rate_hz.to_string()),
                ("frame_every_ticks", every.to_string()),
                ("epsilon", sc.safety.epsilon.to_string()),
                ("a_max", sc.safety.a_max.to_string()),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
            Some(mcap::McapSink::create(dir, &channels, meta).map_err(CliError::failed)?)
        } else {
            None
        };
        let worker = Worker {
            scene: scene::SceneBuilder::new(sc, f),
            f: f.clone(),
            lambda: mlcd_common::safety::lambdas(sc, f),
            sigma: vec![0.0; f.triangles.len()],
            channels,
            mcap,
            live,
            buf: String::with_capacity(1 << 16),
            last_log: [0; 2],
            messages: 0,
        };
        let (tx, rx) = bounded(QUEUE_CAPACITY);
        let thread = std::thread::Builder::new()
            .name("mlcd-recorder".into())
            .spawn(move || worker.run(rx))
            .map_err(|e| CliError::failed(anyhow::anyhow!("unable to start the recorder thread: {e}")))?;
        if let Some(a) = live_addr {
            eprintln!("mlcd: live view on ws://{a} (Foxglove: Open connection → Foxglove WebSocket)");
        }
        Ok(Some(Self {
            tx: Some(tx),
            thread: Some(thread),
            lossless: opts.lossless,
            every,
            hz: opts.hz,
            mcap: opts.mcap,
            live_addr,
            ids: f.ids.clone(),
            frames: 0,
            logs: 0,
            queue_dropped: 0,
            states: vec![VehicleState::Flying; f.len()],
            faulted: vec![false; f.len()],
            controller_logs: 0,
            latency: None,
            planner_held: false,
            tracker: swarm::FaultTracker::default(),
        }))
    }

    fn send(&mut self, item: Item) -> bool {
        let Some(tx) = self.tx.as_ref() else { return false };
        let ok = if self.lossless {
            tx.send(item).is_ok()
        } else {
            match tx.try_send(item) {
                Ok(()) => true,
                Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => false,
            }
        };
        if !ok {
            self.queue_dropped += 1;
        }
        ok
    }

    /// Logs `line` on `/log` now.
    pub fn log(&mut self, line: LogLine) {
        if self.send(Item::Log(Topic::Log, line)) {
            self.logs += 1;
        }
    }

    /// Swarm runs, before [`Recording::tick`]: the fault records, the vehicles' states and
    /// this tick's latency (see [`swarm::tick_latency`]).
    pub fn swarm(
        &mut self,
        f: &Formation,
        sup: &crate::launch::supervise::Supervisor,
        t: f64,
        tick: u64,
        (origin, received): (u64, u64),
        pubs: &[(u64, u64)],
    ) {
        let mut logs = Vec::new();
        self.planner_held = self.tracker.update(f, sup, t, &mut logs, &mut self.states);
        for l in logs {
            self.log(l);
        }
        self.latency =
            if tick.is_multiple_of(self.every) { swarm::tick_latency(f, tick, origin, received, pubs) } else { None };
    }

    /// Records planner tick `plan` and the vehicles at t_k: controller faults as log lines
    /// (each time a vehicle starts faulting), and a frame every `every` ticks.
    pub fn tick(&mut self, plan: &PlanTick, rec: &TickRecord) {
        for (i, v) in rec.vehicles.iter().enumerate().take(self.faulted.len()) {
            let now = v.faults > 0;
            if now && !self.faulted[i] && self.controller_logs <= MAX_CONTROLLER_LOGS {
                self.controller_logs += 1;
                let message = if self.controller_logs > MAX_CONTROLLER_LOGS {
                    format!("controller faults: more than {MAX_CONTROLLER_LOGS}, the rest are not logged")
                } else {
                    format!("controller fault: agent {} ({} faulted steps in tick {})", self.ids[i], v.faults, rec.k)
                };
                self.log(LogLine { t: rec.t, level: Level::Error, name: "physics".into(), message });
            }
            self.faulted[i] = now;
        }
        if !rec.k.is_multiple_of(self.every) {
            return;
        }
        let mut states = self.states.clone();
        for (s, &fl) in states.iter_mut().zip(&self.faulted) {
            if fl && *s == VehicleState::Flying {
                *s = VehicleState::Faulted;
            }
        }
        let fr = Frame {
            k: rec.k,
            t: rec.t,
            alpha_raw: plan.alpha_qp.clone(),
            alpha: plan.alpha.iter().map(|a| a[0]).collect(),
            s: plan.s.pos(),
            solve_us: plan.solve_us,
            planner_status: if self.planner_held { "held" } else { "solved" },
            vehicles: rec.vehicles.clone(),
            states,
            err_max: rec.err_max,
            err_mean: rec.err_mean,
            min_distance: rec.min_distance,
            latency: self.latency.take(),
        };
        if self.send(Item::Frame(Box::new(fr))) {
            self.frames += 1;
        }
    }

    /// Finishes the recording: the nodes' detections of each fault (from `head.faults`, known
    /// only now) on `/faults/detections` in time order, then the file's summary. Returns
    /// `runtime.recording` of `summary.json`.
    pub fn finish(mut self, faults: &[FaultRecord]) -> Result<RecordingSummary, RecordError> {
        // The run is over: nothing is left to slow down, so the last lines wait for room.
        let lossless = std::mem::replace(&mut self.lossless, true);
        let mut det = Vec::new();
        for fault in faults {
            let target = match &fault.target {
                FaultTarget::Agent(id) => format!("agent {id}"),
                FaultTarget::Node(s) => s.clone(),
            };
            for d in &fault.detected_at {
                // `how` as JSON text (a quoted string, or null), as the log lines always said.
                let how = d.how.as_deref().map_or(Value::Null, Value::from).to_string();
                let message =
                    format!("{} acted on the death of {target} {:.2} ms after the kill ({how})", d.node, d.latency_ms);
                det.push(LogLine { t: d.at, level: Level::Warning, name: d.node.clone(), message });
            }
        }
        det.sort_by(|a, b| a.t.total_cmp(&b.t));
        let detections = det.len() as u64;
        for l in det {
            self.send(Item::Log(Topic::Detections, l));
        }
        // The finish marker always waits: it must reach the thread.
        let finished = self.tx.take().is_some_and(|tx| tx.send(Item::Finish).is_ok());
        let stats = match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r?,
            Some(Err(_)) => {
                return Err(RecordError {
                    path: mcap::FILE.into(),
                    source: std::io::Error::other("the recorder thread panicked"),
                })
            }
            None => return Err(RecordError { path: mcap::FILE.into(), source: std::io::Error::other("no recorder") }),
        };
        debug_assert!(finished);
        Ok(RecordingSummary {
            mcap: self.mcap.then(|| mcap::FILE.to_string()),
            mcap_bytes: stats.bytes,
            hz: self.hz,
            frame_every_ticks: self.every,
            frames: self.frames,
            log_lines: self.logs,
            detection_lines: detections,
            messages: stats.messages,
            lossless,
            queue_capacity: QUEUE_CAPACITY as u64,
            queue_dropped: self.queue_dropped,
            live: match (self.live_addr, stats.live) {
                (Some(a), Some(l)) => {
                    Some(LiveSummary { addr: a.to_string(), clients: l.clients, sent: l.sent, dropped: l.dropped })
                }
                _ => None,
            },
        })
    }
}

impl Drop for Recording {
    fn drop(&mut self) {
        // Abandoned (an error ended the run): closing the queue stops the thread, which
        // removes run.mcap.tmp.
        drop(self.tx.take());
        if let Some(h) = self.thread.take() {
            let _ = h.join();
        }
    }
}
