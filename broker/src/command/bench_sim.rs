//! `mlcd bench sim`: how long the single-process reference simulation takes.
//!
//! Runs `mlcd sim`'s [`super::sim::simulate`] on the scenario (default: the full paper
//! scenario, 67 vehicles for 1000 s) `--repeat` times into a temporary directory (figures
//! are not rendered: they are not part of the simulation) and prints the wall time and the
//! real-time factor of each run, their minimum and median, and writes them as JSON
//! ([`BenchSimReport`]).

use crate::cli::ScenarioArgs;
use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use crate::output::bench::BenchSimReport;
use clap::Args;
use mlcd_common::stats::Quantiles;
use std::path::PathBuf;

/// `mlcd bench sim`.
#[derive(Debug, Args)]
pub struct BenchSimArgs {
    /// The scenario.
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Simulated duration in seconds (overrides `scenario.duration`).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// How many runs.
    #[arg(long, default_value_t = 3)]
    pub repeat: u32,
    /// Vehicle worker threads (default: as `mlcd sim`; 1: one thread, to compare).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Where to write bench-sim.json (and the runs' files, in DIR/run-N).
    #[arg(long, value_name = "DIR", default_value = "mlcd-bench")]
    pub out: PathBuf,
}

/// User + system CPU time of this process, all threads (s); 0 when unreadable.
fn cpu_s() -> f64 {
    use nix::sys::resource::{getrusage, UsageWho};
    getrusage(UsageWho::RUSAGE_SELF).map_or(0.0, |u| {
        let s = |t: nix::sys::time::TimeVal| t.tv_sec() as f64 + t.tv_usec() as f64 * 1e-6;
        s(u.user_time()) + s(u.system_time())
    })
}

/// Runs `mlcd bench sim`.
pub fn run(args: &BenchSimArgs) -> CmdResult {
    if args.repeat == 0 {
        return Err(CliError::bad(anyhow::anyhow!("--repeat must be at least 1")));
    }
    let threads = super::sim::check_threads(args.threads)?;
    let (sc, f) = super::load_scenario(&args.scenario, args.duration)?;
    super::create_out_dir(&args.out)?;
    let mut walls = Vec::new();
    println!(
        "mlcd bench sim: {} ({} agents, {} s simulated, {} Hz planner, h = {} s), {} runs, {} vehicle threads",
        sc.scenario.name,
        f.len(),
        sc.scenario.duration,
        sc.planner.rate_hz,
        sc.vehicle.step,
        args.repeat,
        threads.map_or_else(|| "default".to_string(), |t| t.to_string())
    );
    for r in 0..args.repeat {
        let dir = args.out.join(format!("run-{r}"));
        super::create_out_dir(&dir)?;
        let off = crate::recording::RecordingOptions::off();
        let cpu0 = cpu_s();
        let s = super::sim::simulate_recorded(&sc, &f, &dir, sc.runtime.log_hz, &off, threads, false)?;
        let (wall, rtf) = (s.wall_s, s.rtf);
        // CPU of every thread of this process: what the wall time would be on idle cores
        // (÷ cores), whatever else the machine runs.
        let cpu = cpu_s() - cpu0;
        println!("  run {}: {wall:.3} s wall, RTF {rtf:.0}; {cpu:.3} s CPU (user + sys, all threads)", r + 1);
        walls.push(wall);
    }
    let wall = Quantiles::of(walls.iter().copied())
        .ok_or_else(|| CliError::failed(anyhow::anyhow!("no run reported a wall time")))?;
    let min = walls.iter().copied().fold(f64::INFINITY, f64::min);
    let duration = sc.ticks() as f64 / sc.planner.rate_hz;
    println!("  min {min:.3} s (RTF {:.0}), median {:.3} s (RTF {:.0})", duration / min, wall.p50, duration / wall.p50);
    let report = BenchSimReport {
        scenario: sc.scenario.name.clone(),
        agents: f.len(),
        duration_s: duration,
        wall_s: walls,
        wall,
        min_s: min,
        rtf_median: duration / wall.p50,
    };
    crate::output::write_json(&args.out, "bench-sim.json", &report).map_err(CliError::failed)?;
    Ok(exit_codes::SUCCESS)
}
