//! `mlcd bench faults`: detection latency of agent deaths in realtime mode.
//!
//! One realtime run (process mode, or `--mode thread`) with `--kills K` agents killed at
//! evenly spaced times
//! (random agents, seeded; the `restart` policy brings each back, so later kills find a full
//! team). Every node that acts on a death reports when it did; the latency from SIGKILL to
//! that moment, over every fault and every affected node, is summarised as p50/p99/max,
//! next to the broker's own detection (`waitpid` + iceoryx2 `Node::list`; thread mode: the
//! kill switch) and the restart times. Prints a table and writes `bench-faults.json`.
//!
//! `--sweep` (issue 9): instead, one `mlcd run` per case (lockstep by default), at most two
//! at a time (child processes): every agent killed in turn at t = 10 s, or with `--random K`
//! the seeds 1…`--seeds` of `random:K@10`, or with `--chaos R` the seeds 1…`--seeds` of chaos
//! at rate R. Prints a table — case, role, exit code, collisions, min distance, max tracking
//! error of the live agents — and writes `bench-faults-sweep.json`.

use crate::error::{CliError, CmdResult};
use crate::launch::nodes::Mode;
use crate::output::bench::{BenchFaultsReport, BenchFaultsSweepReport, Sample, SweepCase, SweepResult};
use crate::output::summary::{FaultTarget, Summary};
use anyhow::anyhow;
use clap::Args;
use mlcd_agents::Clock;
use mlcd_common::faults::{FaultPolicy, KillSpec};
use std::path::PathBuf;

/// `mlcd bench faults`.
#[derive(Debug, Args)]
pub struct BenchFaultsArgs {
    /// The scenario.
    #[command(flatten)]
    pub scenario: crate::cli::ScenarioArgs,
    /// Simulated (= wall) seconds of the run (default 20; `--sweep`: the scenario's).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Sweep: one run per case (see the module docs) instead of the latency bench.
    #[arg(long)]
    pub sweep: bool,
    /// The fault policy (sweep default: the scenario's, else bypass; latency bench default:
    /// restart, so that later kills find a full team).
    #[arg(long, value_name = "POLICY")]
    pub policy: Option<String>,
    /// Sweep: `random:K@10` over seeds instead of every agent in turn.
    #[arg(long, value_name = "K")]
    pub random: Option<u32>,
    /// Sweep: chaos at this many kills per second over seeds instead of every agent in turn.
    #[arg(long, value_name = "RATE")]
    pub chaos: Option<f64>,
    /// Sweep: how many seeds (1…N) for `--random` / `--chaos`.
    #[arg(long, default_value_t = 30)]
    pub seeds: u64,
    /// Sweep: lockstep (default) or realtime.
    #[arg(long, value_enum, default_value = "lockstep")]
    pub clock: crate::cli::ClockArg,
    /// Sweep: runs at once (1 or 2).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Number of kills, evenly spaced over the run.
    #[arg(long, default_value_t = 10)]
    pub kills: u32,
    /// Planner rate (Hz; default: the scenario's).
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Seed of the random targets.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Processes (SIGKILL) or threads (the kill switch: the thread stops at its next wake-up).
    #[arg(long, value_enum, default_value = "process")]
    pub mode: crate::cli::ModeArg,
    /// Where to write bench-faults.json and the run.
    #[arg(long, value_name = "DIR", default_value = "mlcd-bench-faults")]
    pub out: PathBuf,
}

/// Runs the benchmark.
pub fn run(a: &BenchFaultsArgs) -> CmdResult {
    if a.sweep {
        return sweep(a);
    }
    let duration = a.duration.unwrap_or(20.0);
    let (mut sc, f) = super::load_scenario(&a.scenario, Some(duration))?;
    if let Some(r) = a.rate {
        if !(r.is_finite() && r > 0.0) {
            return Err(CliError::bad(anyhow!("--rate must be a positive number of Hz, got {r}")));
        }
        sc.planner.rate_hz = r;
        if sc.vehicle.step * r > 1.0 {
            sc.vehicle.step = 1.0 / r;
        }
        sc.validate()?;
    }
    if a.kills == 0 {
        return Err(CliError::bad(anyhow!("--kills must be at least 1")));
    }
    super::create_out_dir(&a.out)?;
    let specs: Vec<KillSpec> = (1..=a.kills)
        .map(|i| KillSpec {
            target: mlcd_common::faults::KillTarget::Random(1),
            at: duration * i as f64 / (a.kills + 1) as f64,
        })
        .collect();
    let kills = mlcd_common::faults::schedule(&specs, None, a.seed, duration, &f.ids)
        .map_err(|e| CliError::bad(anyhow!("faults: {e}")))?;
    let policy = match &a.policy {
        Some(p) => FaultPolicy::parse(p).map_err(|e| CliError::bad(anyhow!("--policy: {e}")))?,
        None => FaultPolicy::Restart,
    };
    let mode = match a.mode {
        crate::cli::ModeArg::Process => Mode::Process,
        crate::cli::ModeArg::Thread => Mode::Thread,
    };
    let opts = super::run::RunOptions {
        mode,
        clock: Clock::Realtime,
        poll: false,
        out: a.out.join("run"),
        log_hz: sc.runtime.log_hz,
        progress: false,
        probe: false,
        rt: None,
        recording: crate::recording::RecordingOptions::off(),
        replay: None,
        hosts: None,
        faults: super::run::FaultPlan { policy, kills, stops: Vec::new() },
    };
    eprintln!(
        "mlcd bench faults: {} agents, {} mode, realtime at {} Hz for {} s, {} kills ({} policy)",
        f.len(),
        mode.name(),
        sc.planner.rate_hz,
        duration,
        a.kills,
        policy.name()
    );
    let o = super::run::run_swarm(&sc, &f, &opts)?;
    let faults = &o.summary.faults;
    let mut per_node = Vec::new();
    let mut first = Vec::new();
    let mut broker = Vec::new();
    let mut rejoin = Vec::new();
    let mut undetected = 0;
    let mut other_faults = std::collections::BTreeMap::<String, usize>::new();
    let mut kills = 0;
    for fr in faults {
        if fr.kind != "kill" {
            *other_faults.entry(fr.kind.clone()).or_default() += 1;
            continue;
        }
        kills += 1;
        if fr.detected_at.is_empty() {
            undetected += 1;
        }
        let lat: Vec<f64> = fr.detected_at.iter().map(|d| d.latency_ms).collect();
        if let Some(m) = lat.iter().copied().reduce(f64::min) {
            first.push(m);
        }
        per_node.extend(lat);
        broker.extend(fr.broker.detected_latency_ms);
        rejoin.extend(fr.rejoin_s.map(|s| s * 1e3));
    }
    let report = BenchFaultsReport {
        scenario: sc.scenario.name.clone(),
        mode: mode.name().to_string(),
        agents: f.len(),
        rate_hz: sc.planner.rate_hz,
        duration_s: duration,
        kills,
        other_faults,
        undetected,
        detection_latency_ms: Sample::of(per_node),
        first_follower_latency_ms: Sample::of(first),
        broker_detection_ms: Sample::of(broker),
        rejoin_ms: Sample::of(rejoin),
        collisions: o.summary.vehicles.collisions,
        complete: o.summary.runtime.as_ref().and_then(|r| r.swarm()).is_some_and(|r| r.complete),
        cpus: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
    };
    crate::output::write_json(&a.out, "bench-faults.json", &report)
        .map_err(|e| CliError::failed(anyhow!("write bench-faults.json: {e}")))?;
    let row = |name: &str, v: &Sample| {
        let g = |x: Option<f64>| x.map(|x| format!("{x:8.2}")).unwrap_or_else(|| "       -".into());
        let q = v.stats();
        println!(
            "  {name:<34} {} {} {} {} {:>6}",
            g(q.map(|q| q.p50)),
            g(q.map(|q| q.p90)),
            g(q.map(|q| q.p99)),
            g(q.map(|q| q.max)),
            v.count()
        );
    };
    println!(
        "fault detection, {} kills, realtime {} Hz, {} agents, {} mode (ms from the kill)",
        report.kills,
        sc.planner.rate_hz,
        f.len(),
        mode.name()
    );
    println!("  {:<34} {:>8} {:>8} {:>8} {:>8} {:>6}", "", "p50", "p90", "p99", "max", "n");
    row("every affected node acted", &report.detection_latency_ms);
    row("first affected node acted", &report.first_follower_latency_ms);
    let how = if mode == Mode::Thread { "broker confirmed (kill switch)" } else { "broker confirmed (Node::list)" };
    row(how, &report.broker_detection_ms);
    row("restarted agent rejoined", &report.rejoin_ms);
    println!("  undetected faults: {undetected}; collisions: {}", report.collisions);
    if !report.other_faults.is_empty() {
        let list: Vec<String> = report.other_faults.iter().map(|(k, n)| format!("{n} {k}")).collect();
        println!("  other faults the run saw (not in the rows above): {}", list.join(", "));
    }
    Ok(crate::exit_codes::SUCCESS)
}

/// One sweep case: what `mlcd run` gets and how the table names it.
struct Case {
    name: String,
    role: String,
    args: Vec<String>,
}

/// `mlcd bench faults --sweep`.
fn sweep(a: &BenchFaultsArgs) -> CmdResult {
    let (sc, f) = super::load_scenario(&a.scenario, a.duration)?;
    let duration = sc.scenario.duration;
    if let Some(p) = &a.policy {
        FaultPolicy::parse(p).map_err(|e| CliError::bad(anyhow!("--policy: {e}")))?;
    }
    if !(1..=2).contains(&a.jobs) {
        return Err(CliError::bad(anyhow!("--jobs must be 1 or 2 (the machine is shared), got {}", a.jobs)));
    }
    if duration <= 10.0 {
        return Err(CliError::bad(anyhow!("--duration must be above 10 s: the sweep kills at t = 10 s")));
    }
    if let Some(r) = a.chaos {
        if !(r.is_finite() && r > 0.0) {
            return Err(CliError::bad(anyhow!("--chaos must be a positive number of kills per second, got {r}")));
        }
    }
    super::create_out_dir(&a.out)?;
    let role = |i: usize| match (f.alpha_index[i], f.layer[i]) {
        (Some(l), _) if l + 1 == f.n_pl() => "core leader".to_string(),
        (Some(_), _) => "boundary leader".to_string(),
        (None, l) if l < f.n_layers => format!("interior leader (layer {l})"),
        (None, l) => format!("follower (layer {l})"),
    };
    let mut cases = Vec::new();
    if let Some(k) = a.random {
        for seed in 1..=a.seeds {
            let args = vec!["--kill".into(), format!("random:{k}@10"), "--seed".into(), seed.to_string()];
            cases.push(Case { name: format!("random:{k}@10 seed {seed}"), role: "-".into(), args });
        }
    } else if let Some(r) = a.chaos {
        for seed in 1..=a.seeds {
            let args = vec!["--chaos".into(), r.to_string(), "--seed".into(), seed.to_string()];
            cases.push(Case { name: format!("chaos {r} seed {seed}"), role: "-".into(), args });
        }
    } else {
        for (i, &id) in f.ids.iter().enumerate() {
            cases.push(Case { name: id.to_string(), role: role(i), args: vec!["--kill".into(), format!("{id}@10")] });
        }
    }
    let exe = std::env::current_exe().map_err(|e| CliError::failed(anyhow!("find the mlcd executable: {e}")))?;
    let mut common: Vec<String> = vec!["run".into()];
    if let Some(p) = &a.scenario.scenario {
        common.push(p.display().to_string());
    }
    common.extend(["--duration".into(), duration.to_string(), "--no-figures".into()]);
    let mode = if a.mode == crate::cli::ModeArg::Thread { "thread" } else { "process" };
    let clock = if a.clock == crate::cli::ClockArg::Realtime { "realtime" } else { "lockstep" };
    common.extend(["--mode".into(), mode.into(), "--clock".into(), clock.into()]);
    if let Some(p) = &a.policy {
        common.extend(["--policy".into(), p.clone()]);
    }
    let policy = a.policy.as_deref().or(sc.faults.policy.as_deref()).unwrap_or(FaultPolicy::default().name());
    eprintln!(
        "mlcd bench faults --sweep: {} runs of {duration} s ({mode}, {clock}), {} at a time, policy {policy}",
        cases.len(),
        a.jobs
    );
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(vec![SweepResult::default(); cases.len()]);
    std::thread::scope(|s| {
        for _ in 0..a.jobs {
            s.spawn(|| loop {
                let n = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                let Some(c) = cases.get(n) else { break };
                let dir = a.out.join(format!("case-{n:03}"));
                let _ = std::fs::remove_dir_all(&dir);
                let t0 = std::time::Instant::now();
                let status = std::process::Command::new(&exe)
                    .args(&common)
                    .args(&c.args)
                    .arg("--out")
                    .arg(&dir)
                    .stdout(std::process::Stdio::null())
                    .stderr(std::process::Stdio::null())
                    .status();
                let code = status.ok().and_then(|s| s.code()).unwrap_or(-1);
                let v = row_of(&dir, &f, code, t0.elapsed().as_secs_f64());
                eprintln!("  {:<24} exit {code}, collisions {}", c.name, show(v.collisions));
                if let Ok(mut r) = results.lock() {
                    r[n] = v;
                }
            });
        }
    });
    let results = results.into_inner().unwrap_or_default();
    println!(
        "{:<24} {:<26} {:>4} {:>10} {:>12} {:>16}",
        "case", "role", "exit", "collisions", "min dist (m)", "max err live (m)"
    );
    let (mut ok, mut clean) = (0, 0);
    for (c, r) in cases.iter().zip(&results) {
        let num = |x: Option<f64>, p: usize| x.map(|x| format!("{x:.p$}")).unwrap_or_else(|| "-".into());
        println!(
            "{:<24} {:<26} {:>4} {:>10} {:>12} {:>16}",
            c.name,
            c.role,
            r.exit,
            show(r.collisions),
            num(r.min_distance, 4),
            num(r.max_err_live, 6)
        );
        ok += usize::from(r.exit == 0);
        clean += usize::from(r.collisions == Some(0));
    }
    println!("{ok} of {} runs exit 0; {clean} of {} with 0 collisions", cases.len(), cases.len());
    let report = BenchFaultsSweepReport {
        scenario: sc.scenario.name.clone(),
        duration_s: duration,
        mode: mode.to_string(),
        clock: clock.to_string(),
        policy: policy.to_string(),
        cases: cases
            .iter()
            .zip(results)
            .map(|(c, r)| SweepCase { case: c.name.clone(), role: c.role.clone(), result: r })
            .collect(),
        exit_0: ok,
        collision_free: clean,
        cpus: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
    };
    crate::output::write_json(&a.out, "bench-faults-sweep.json", &report)
        .map_err(|e| CliError::failed(anyhow!("write bench-faults-sweep.json: {e}")))?;
    Ok(if ok == cases.len() && clean == cases.len() {
        crate::exit_codes::SUCCESS
    } else {
        crate::exit_codes::RUN_FAILED
    })
}

/// `null` or the number, as the JSON shows it.
fn show(x: Option<usize>) -> String {
    x.map_or_else(|| "null".into(), |x| x.to_string())
}

/// A sweep row from a run directory: exit code, collisions, min distance and the largest
/// tracking error of the agents no fault killed (`null`s when the run wrote no complete
/// `summary.json`).
fn row_of(dir: &std::path::Path, f: &mlcd_common::formation::Formation, code: i32, wall_s: f64) -> SweepResult {
    let s: Option<Summary> =
        std::fs::read_to_string(dir.join("summary.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
    let Some(s) = s else {
        return SweepResult { exit: code, wall_s, ..SweepResult::default() };
    };
    let dead: Vec<u32> = s
        .faults
        .iter()
        .filter_map(|x| match x.target {
            FaultTarget::Agent(id) => Some(id),
            FaultTarget::Node(_) => None,
        })
        .collect();
    let per = &s.vehicles.tracking_error.per_agent_max;
    let max_live = f
        .ids
        .iter()
        .filter(|id| !dead.contains(id))
        .filter_map(|id| per.get(&id.to_string()).copied())
        .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))));
    SweepResult {
        exit: code,
        collisions: Some(s.vehicles.collisions),
        min_distance: Some(s.vehicles.min_distance),
        max_err_live: max_live,
        killed: dead,
        wall_s,
    }
}
