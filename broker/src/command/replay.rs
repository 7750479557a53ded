//! `mlcd replay DIR --out DIR2` (issue 14.4): re-executes a realtime run in lockstep, every
//! node making the choice it recorded, and writes the same CSVs byte for byte.
//!
//! A realtime run records (see `docs/recording.md`, "Replay"):
//! - `DIR/replay/run.json`: the effective run spec (scenario after overrides, policy,
//!   ticks), the mode and the log rate;
//! - `DIR/replay/<node>.<n>.bin`: every decision of every node ([`mlcd_agents::choices`]):
//!   agents and physics per tick the samples they used (and the notices they applied), the
//!   broker (`broker.0.bin`) the ticks it recorded.
//!
//! The replay is an ordinary lockstep swarm run (the same nodes, processes or threads) with
//! `RunSpec::replay` set: each node composes from exactly the recorded samples, waiting
//! until they arrive; the broker records exactly the recorded ticks. The lockstep window is
//! widened past the largest lead physics took in the realtime run (a newer sample than the
//! tick it stepped), so the recorded dependencies can always be met.

use super::run::{run_swarm, FaultPlan, RunOptions};
use crate::cli::{ModeArg, ReplayArgs};
use crate::error::{CliError, CmdResult};
use crate::launch::nodes::Mode;
use crate::output::summary::{FaultTarget, Summary};
use anyhow::anyhow;
use mlcd_agents::choices::{self, ChoiceLog};
use mlcd_agents::step::choice::Event;
use mlcd_agents::{Clock, RunSpec};
use mlcd_common::formation::Formation;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// What a replay needs from the realtime run.
#[derive(Debug, Clone)]
pub struct ReplayPlan {
    /// The realtime run's directory.
    pub from: PathBuf,
    /// The lockstep window of the replay.
    pub window: u64,
    /// The subscriber buffer the replay needs (samples). A primary leader holding α publishes
    /// its held ticks without waiting for a plan, up to `hold` ticks past the plan it holds
    /// from, and that plan itself may be `window` ahead of the last tick the broker recorded
    /// (acked): a leader's newest jet can be `window + hold` ticks ahead of what its slowest
    /// consumer has taken, so every queue must hold that many (a loaded machine lost samples
    /// with only `window + 1`).
    pub buffer: usize,
    /// The ticks the realtime broker recorded.
    pub recorded: BTreeSet<u64>,
    /// The planner's restarts `(last, at)`: the dead planner's last plan was of tick `last`,
    /// its replacement published from tick `at` on; the record held α in between.
    pub gaps: Vec<(u64, u64)>,
}

/// `replay/run.json`: what `mlcd replay` needs of a realtime run besides the nodes' choices.
/// Written by [`BrokerChoices::start`] and read by [`load`], the same type both ways.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayRun {
    /// The effective run spec (the scenario after overrides, policy, ticks).
    pub spec: RunSpec,
    /// `process` or `thread`.
    pub mode: String,
    /// The log rate of the run's CSVs (Hz).
    pub log_hz: f64,
}

/// The broker's own choices: which ticks it records.
pub enum BrokerChoices {
    /// lockstep: every tick.
    Off,
    /// realtime: log the ticks recorded.
    Record(ChoiceLog),
    /// replay: record only these.
    Replay(BTreeSet<u64>),
}

impl BrokerChoices {
    /// Before any node starts: a run's choice logs are its own (an old run's in the same
    /// `--out` are removed).
    pub fn prepare(out: &Path) -> Result<(), CliError> {
        let d = choices::dir(out);
        match std::fs::remove_dir_all(&d) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                Err(CliError::bad(anyhow!("unable to clear {}: {e}", d.display())))
            }
            _ => Ok(()),
        }
    }

    /// For a run of `spec` started with `opts`: a realtime run also writes `replay/run.json`.
    pub fn start(spec: &RunSpec, opts: &RunOptions) -> Result<Self, CliError> {
        if let Some(p) = &opts.replay {
            return Ok(Self::Replay(p.recorded.clone()));
        }
        if spec.clock != Clock::Realtime {
            return Ok(Self::Off);
        }
        let fail = |e: std::io::Error| CliError::failed(anyhow!("unable to record the run's choices: {e}"));
        let log = ChoiceLog::create(&spec.out, "broker", spec.ticks, 0, 0).map_err(fail)?;
        let run = ReplayRun { spec: spec.clone(), mode: opts.mode.name().to_string(), log_hz: opts.log_hz };
        let text = serde_json::to_string(&run).map_err(|e| CliError::failed(anyhow!("{e}")))?;
        crate::record::write_atomic(&choices::dir(&spec.out), "run.json", &text).map_err(CliError::failed)?;
        Ok(Self::Record(log))
    }

    /// Whether tick `tick` is recorded (realtime: logs that it is).
    pub fn keep(&mut self, tick: u64) -> bool {
        match self {
            Self::Off => true,
            Self::Record(log) => {
                log.tick(tick, false, &[]);
                true
            }
            Self::Replay(set) => set.contains(&tick),
        }
    }
}

/// Runs `mlcd replay`.
pub fn run(args: &ReplayArgs) -> CmdResult {
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    };
    if same(&args.dir, &args.out) {
        return Err(CliError::bad(anyhow!(
            "--out {}: the replay must not overwrite the run it replays",
            args.out.display()
        )));
    }
    let (spec, mode, log_hz, plan) = load(&args.dir)?;
    let mode = match args.mode {
        Some(ModeArg::Process) => Mode::Process,
        Some(ModeArg::Thread) => Mode::Thread,
        None => mode,
    };
    let mut sc = spec.scenario.clone();
    sc.runtime.subscriber_buffer = sc.runtime.subscriber_buffer.max(plan.buffer);
    let f = Formation::new(&sc)
        .map_err(|e| CliError::bad(anyhow!("{}: the recorded scenario: {e}", args.dir.display())))?;
    let opts = RunOptions {
        mode,
        clock: Clock::Lockstep,
        poll: false,
        out: args.out.clone(),
        log_hz,
        progress: true,
        probe: false,
        rt: None,
        faults: FaultPlan { policy: spec.policy, kills: Vec::new(), stops: Vec::new() },
        recording: crate::recording::RecordingOptions::off(),
        replay: Some(plan),
        hosts: None,
    };
    let outcome = run_swarm(&sc, &f, &opts)?;
    println!(
        "mlcd: replayed {} of {} ticks of {} ({} mode) into {}",
        outcome.ticks,
        outcome.planned,
        args.dir.display(),
        mode.name(),
        args.out.display()
    );
    Ok(if outcome.interrupted { crate::exit_codes::RUN_FAILED } else { crate::exit_codes::SUCCESS })
}

/// Reads what the realtime run in `dir` recorded; refuses (exit 2) a directory that is not
/// a run, a run that was not realtime or not recorded, and a record it cannot replay.
fn load(dir: &Path) -> Result<(RunSpec, Mode, f64, ReplayPlan), CliError> {
    let bad = |what: String| CliError::bad(anyhow!("{}: {what}", dir.display()));
    let summary = std::fs::read_to_string(dir.join("summary.json"))
        .map_err(|e| bad(format!("not a run directory (summary.json: {e})")))?;
    let summary: Summary =
        serde_json::from_str(&summary).map_err(|e| bad(format!("summary.json is not a run summary: {e}")))?;
    match summary.swarm.as_ref().map(|s| s.clock.as_str()) {
        Some("realtime") => {}
        Some(c) => {
            return Err(bad(format!("a {c} run: only realtime runs are replayed (rerun a lockstep run instead)")))
        }
        None => return Err(bad("not a swarm run (summary.json has no clock: `mlcd sim` output?)".into())),
    }
    let run_file = choices::dir(dir).join("run.json");
    let text = std::fs::read_to_string(&run_file)
        .map_err(|e| bad(format!("the run was not recorded for replay ({}: {e})", run_file.display())))?;
    let run: ReplayRun = serde_json::from_str(&text).map_err(|e| bad(format!("{}: {e}", run_file.display())))?;
    let spec = run.spec;
    let mode = match run.mode.as_str() {
        "process" => Mode::Process,
        "thread" => Mode::Thread,
        m => return Err(bad(format!("{}: field `mode`: expected process or thread, got {m:?}", run_file.display()))),
    };
    let log_hz = Some(run.log_hz)
        .filter(|h| h.is_finite() && *h > 0.0)
        .ok_or_else(|| bad(format!("{}: field `log_hz`: expected a positive number", run_file.display())))?;
    // Stops, hangs, agent kills and restarts, and the planner's kills are replayed: the
    // nodes' choices carry the lateness, the notices, where each killed incarnation stopped
    // and where its replacement (agent or planner) took over. Not physics: its death ends
    // the world (the run fails, exit 1), there is nothing after it to replay.
    if let Some((node, kind)) = summary.faults.iter().find_map(|r| match &r.target {
        FaultTarget::Node(n) if n != "planner" => Some((n, &r.kind)),
        _ => None,
    }) {
        return Err(bad(format!(
            "the run has a fault of {node} ({kind}): {}",
            if node == "physics" {
                "physics' death ends the world (the run failed there), it is not replayed"
            } else {
                "a measurement node's faults are not replayed"
            }
        )));
    }
    let planner = choices::read(dir, "planner").map_err(bad)?;
    if planner.is_empty() {
        return Err(bad("the run was not recorded for replay (no replay/planner.0.bin)".into()));
    }
    let gaps = mlcd_agents::step::choice::resumes(&planner);
    if gaps.len() + 1 != planner.len() {
        return Err(bad(format!(
            "the planner ran {} times but {} of its replacements recorded where they resumed",
            planner.len(),
            gaps.len()
        )));
    }
    let broker = one(dir, "broker")?;
    let recorded: BTreeSet<u64> =
        broker.iter().filter_map(|e| if let Event::Tick(c) = e { Some(c.tick) } else { None }).collect();
    // The replay's window: past the largest lead physics took (a sample newer than its tick).
    let physics = one(dir, "physics")?;
    let lead = physics
        .iter()
        .filter_map(|e| if let Event::Tick(c) = e { c.lags.iter().map(|l| -(l.lag as i64)).max() } else { None })
        .max()
        .unwrap_or(0)
        .max(0) as u64;
    // Held ticks of a primary leader run ahead of the plan they hold from, beyond the
    // planner's window: the subscriber buffers must hold them too.
    let mut hold = 0u64;
    for id in &spec.scenario.agents {
        for log in choices::read(dir, &format!("agent-{}", id.id)).map_err(bad)? {
            for e in &log {
                if let Event::Tick(c) = e {
                    if c.hold {
                        hold = hold.max(c.tick - c.sample(mlcd_agents::step::choice::PLAN_INPUT));
                    }
                }
            }
        }
    }
    let window = super::run::LOCKSTEP_WINDOW.max(lead + 2) + hold;
    let buffer = (window + hold + 2) as usize;
    Ok((spec, mode, log_hz, ReplayPlan { from: dir.to_path_buf(), window, buffer, recorded, gaps }))
}

/// The single incarnation of `node`'s choices.
fn one(dir: &Path, node: &str) -> Result<Vec<Event>, CliError> {
    let bad = |what: String| CliError::bad(anyhow!("{}: {what}", dir.display()));
    let mut logs = choices::read(dir, node).map_err(bad)?;
    match logs.len() {
        0 => Err(bad(format!("the run was not recorded for replay (no replay/{node}.0.bin)"))),
        1 => Ok(logs.pop().unwrap_or_default()),
        n => Err(bad(format!("{node} ran {n} times: it is never restarted"))),
    }
}
