//! `mlcd bench faults`: detection latency of agent deaths in realtime mode.
//!
//! One realtime run (process mode, or `--mode thread`) with `--kills K` agents killed at
//! evenly spaced times
//! (random agents, seeded; the `restart` policy brings each back, so later kills find a full
//! team). Every node that acts on a death reports when it did; the latency from SIGKILL to
//! that moment, over every fault and every affected node, is summarised as p50/p99/max,
//! next to the broker's own detection (`waitpid` + iceoryx2 `Node::list`; thread mode: the
//! kill switch) and the restart times. Prints a table and writes `bench-faults.json`.

use crate::error::{CliError, CmdResult};
use crate::launch::nodes::Mode;
use crate::record::write_atomic;
use anyhow::anyhow;
use clap::Args;
use mlcd_agents::Clock;
use mlcd_common::faults::{FaultPolicy, KillSpec};
use serde_json::{json, Value};
use std::path::PathBuf;

/// `mlcd bench faults`.
#[derive(Debug, Args)]
pub struct BenchFaultsArgs {
    /// The scenario.
    #[command(flatten)]
    pub scenario: crate::cli::ScenarioArgs,
    /// Simulated (= wall) seconds of the run.
    #[arg(long, default_value_t = 20.0)]
    pub duration: f64,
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

fn quantiles(mut v: Vec<f64>) -> Value {
    if v.is_empty() {
        return json!({ "count": 0 });
    }
    v.sort_by(f64::total_cmp);
    let q = |x: f64| v[((v.len() as f64 - 1.0) * x).round() as usize];
    json!({ "p50": q(0.5), "p90": q(0.9), "p99": q(0.99), "max": v[v.len() - 1], "count": v.len() })
}

/// Runs the benchmark.
pub fn run(a: &BenchFaultsArgs) -> CmdResult {
    let (mut sc, f) = super::load_scenario(&a.scenario, Some(a.duration))?;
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
            at: a.duration * i as f64 / (a.kills + 1) as f64,
        })
        .collect();
    let kills = mlcd_common::faults::schedule(&specs, None, a.seed, a.duration, &f.ids)
        .map_err(|e| CliError::bad(anyhow!("faults: {e}")))?;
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
        faults: super::run::FaultPlan { policy: FaultPolicy::Restart, kills, stops: Vec::new() },
    };
    eprintln!(
        "mlcd bench faults: {} agents, {} mode, realtime at {} Hz for {} s, {} kills (restart policy)",
        f.len(),
        mode.name(),
        sc.planner.rate_hz,
        a.duration,
        a.kills
    );
    let o = super::run::run_swarm(&sc, &f, &opts)?;
    let faults = o.summary["faults"].as_array().cloned().unwrap_or_default();
    let num = |v: &Value, p: &str| v.pointer(p).and_then(Value::as_f64);
    let mut per_node = Vec::new();
    let mut first = Vec::new();
    let mut broker = Vec::new();
    let mut rejoin = Vec::new();
    let mut undetected = 0;
    for fr in &faults {
        let det = fr["detected_at"].as_array().cloned().unwrap_or_default();
        if det.is_empty() {
            undetected += 1;
        }
        let lat: Vec<f64> = det.iter().filter_map(|d| d["latency_ms"].as_f64()).collect();
        if let Some(m) = lat.iter().copied().reduce(f64::min) {
            first.push(m);
        }
        per_node.extend(lat);
        broker.extend(num(fr, "/broker/detected_latency_ms"));
        rejoin.extend(num(fr, "/rejoin_s").map(|s| s * 1e3));
    }
    let report = json!({
        "scenario": sc.scenario.name,
        "mode": mode.name(),
        "agents": f.len(),
        "rate_hz": sc.planner.rate_hz,
        "duration_s": a.duration,
        "kills": faults.len(),
        "undetected": undetected,
        "detection_latency_ms": quantiles(per_node),
        "first_follower_latency_ms": quantiles(first),
        "broker_detection_ms": quantiles(broker),
        "rejoin_ms": quantiles(rejoin),
        "collisions": o.summary["collisions"],
        "complete": o.summary["runtime"]["complete"],
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
    });
    write_atomic(&a.out, "bench-faults.json", &serde_json::to_string_pretty(&report).unwrap_or_default())
        .map_err(|e| CliError::failed(anyhow!("write bench-faults.json: {e}")))?;
    let row = |name: &str, v: &Value| {
        let g = |k: &str| v[k].as_f64().map(|x| format!("{x:8.2}")).unwrap_or_else(|| "       -".into());
        println!("  {name:<34} {} {} {} {} {:>6}", g("p50"), g("p90"), g("p99"), g("max"), v["count"]);
    };
    println!(
        "fault detection, {} kills, realtime {} Hz, {} agents, {} mode (ms from the kill)",
        faults.len(),
        sc.planner.rate_hz,
        f.len(),
        mode.name()
    );
    println!("  {:<34} {:>8} {:>8} {:>8} {:>8} {:>6}", "", "p50", "p90", "p99", "max", "n");
    row("every affected node acted", &report["detection_latency_ms"]);
    row("first affected node acted", &report["first_follower_latency_ms"]);
    let how = if mode == Mode::Thread { "broker confirmed (kill switch)" } else { "broker confirmed (Node::list)" };
    row(how, &report["broker_detection_ms"]);
    row("restarted agent rejoined", &report["rejoin_ms"]);
    println!("  undetected faults: {undetected}; collisions: {}", report["collisions"]);
    Ok(crate::exit_codes::SUCCESS)
}
