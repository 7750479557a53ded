//! `mlcd plan`: the planner alone over the scenario's duration at its rate; writes
//! `alpha.csv`, `plan.csv` and `plan.json` (see [`crate::plan_record`]).
//!
//! Exit 0 when the run completed (safety violations are reported, not an error: the verdict
//! is `mlcd check`'s); 1 when a tick's QP failed; 2 for bad input.

use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use crate::plan_record::PlanRecorder;
use indicatif::{ProgressBar, ProgressStyle};
use mlcd_common::load;
use mlcd_common::planner::{PlanError, Planner};
use std::io::IsTerminal;

/// A progress bar on stderr when it is a terminal, hidden otherwise.
pub fn progress(len: u64, what: &str) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ticks ({eta})") {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(what.to_string());
    pb
}

/// Runs `mlcd plan`.
pub fn run(args: &crate::cli::PlanArgs) -> CmdResult {
    let (sc, f) = super::load_run(&args.run)?;
    load::check_bounds(&sc, &f)?;
    let mut planner = Planner::new(&sc, &f).map_err(|e| match e {
        PlanError::Bounds(_) => CliError::bad(anyhow::anyhow!("{}: {e}", sc.origin)),
        _ => CliError::failed(e),
    })?;
    let out = &args.run.out;
    // The output directory is the user's choice: failing to create it is bad input.
    let mut rec = PlanRecorder::create(out, &sc, &f, planner.bounds())
        .map_err(|e| CliError::bad(anyhow::Error::new(e).context(format!("--out {}", out.display()))))?;
    let ticks = sc.ticks();
    let pb = progress(ticks, "plan");
    for k in 0..ticks {
        let tick = planner.tick(k).map_err(CliError::failed)?;
        rec.record(tick).map_err(CliError::failed)?;
        if k % 64 == 0 {
            pb.set_position(k);
        }
    }
    pb.finish_and_clear();
    let stats = planner.solver_stats();
    rec.set_solver_stats(stats.clone());
    let s = rec.finish().map_err(CliError::failed)?;
    println!(
        "mlcd plan: {} ticks ({} s at {} Hz), objective {}, constraints {} → {}",
        s.ticks,
        sc.scenario.duration,
        s.rate_hz,
        s.objective,
        s.constraints,
        out.display()
    );
    println!("  solve time: p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs", s.solve_us.p50, s.solve_us.p99, s.solve_us.max);
    let fmt = |v: &[f64]| v.iter().map(|x| format!("{x:.4}")).collect::<Vec<_>>().join(", ");
    println!("  α min per leader: [{}]", fmt(&s.alpha_min));
    println!("  α max per leader: [{}]", fmt(&s.alpha_max));
    println!("  σ_min per triangle: [{}]", fmt(&s.sigma_min));
    println!("  λ per triangle:     [{}]", fmt(&s.lambda));
    println!(
        "  min distance of desired positions: {:.4} m (agents {} and {} at t = {} s)",
        s.min_distance.value, s.min_distance.agents[0], s.min_distance.agents[1], s.min_distance.t
    );
    println!(
        "  safety violations (σ_min < λ_j): {} of {} ticks ({:.1} %){}",
        s.safety_violations,
        s.ticks,
        100.0 * s.violation_fraction,
        s.first_violation_t.map(|t| format!(", first at t = {t} s")).unwrap_or_default()
    );
    println!(
        "  pairs closer than 2(δ+ε) = {} m (desired positions, every pair): {} of {} ticks",
        s.distance_bound, s.distance_violations, s.ticks
    );
    let status: Vec<String> = stats.solver_status.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!(
        "  strict planner: first solve {}; re-solved {}, fallback {}, flown unverified {}",
        status.join(", "),
        stats.resolved_ticks,
        stats.fallback_ticks,
        stats.unverified_ticks
    );
    Ok(exit_codes::SUCCESS)
}
