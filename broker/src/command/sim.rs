//! `mlcd sim`: the single-process reference simulation.
//!
//! Planner, formation and every vehicle in one process, deterministic. Per planner tick k:
//! `Planner::tick(k)` (QP + C⁴ prefilter) → every agent's desired jet with
//! `Formation::agent_jet` in layer order → `World::advance` (record at t_k, then every vehicle
//! follows its jet's Taylor extrapolation to t_{k+1}) → the recorder. The distributed swarm
//! runs exactly these functions in the same order, so its lockstep results equal these.

use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use crate::output::summary::{ControllerFaultEvent, Summary};
use crate::record::{RunFacts, RunRecorder};
use mlcd_common::engine::World;
use mlcd_common::formation::Formation;
use mlcd_common::jet::Jet3;
use mlcd_common::load;
use mlcd_common::planner::{PlanError, PlanTick, Planner};
use mlcd_common::scenario::Scenario;
use mlcd_common::telemetry::TickRecord;
use std::path::Path;
use std::time::Instant;

/// Ticks the loop may run ahead of the recorder thread.
const WRITER_QUEUE: usize = 2;

/// `dst = src`, reusing `dst`'s buffer.
fn copy_record(dst: &mut TickRecord, src: &TickRecord) {
    let TickRecord { k, t, vehicles, err_max, err_mean, min_distance, min_pair } = src;
    dst.vehicles.clear();
    dst.vehicles.extend_from_slice(vehicles);
    (dst.k, dst.t, dst.err_max, dst.err_mean, dst.min_distance, dst.min_pair) =
        (*k, *t, *err_max, *err_mean, *min_distance, *min_pair);
}

/// Runs `mlcd sim`.
pub fn run(args: &crate::cli::SimArgs) -> CmdResult {
    let (sc, f) = super::load_run(&args.run)?;
    let log_hz = args.record.log_hz(sc.runtime.log_hz)?;
    let agent = super::figure_agent(args.record.agent, &f, &sc)?;
    let out = &args.run.out;
    super::create_out_dir(out)?;
    let recording = args.record.recording(true, log_hz)?;
    let threads = check_threads(args.threads)?;
    let summary = simulate_recorded(&sc, &f, out, log_hz, &recording, threads, true)?;
    if !args.record.no_figures {
        let r = crate::figures::render_dir(out, agent).map_err(CliError::failed)?;
        for s in r.skipped.iter().filter(|s| s.figure != "latency") {
            eprintln!("mlcd: note: figure `{}` skipped: {}", s.figure, s.reason);
        }
    }
    print_summary(&summary, out);
    Ok(verdict(&summary))
}

/// `--threads N`: at least 1 (None: the default).
pub fn check_threads(threads: Option<usize>) -> Result<Option<usize>, CliError> {
    match threads {
        Some(0) => Err(CliError::bad(anyhow::anyhow!("--threads must be at least 1 (1: no worker threads)"))),
        t => Ok(t),
    }
}

/// Exit code of a finished run: 1 if vehicles collided, left containment or faulted.
pub fn verdict(summary: &Summary) -> i32 {
    let v = &summary.vehicles;
    if v.collisions > 0 || v.containment_violations > 0 || v.controller_faults > 0 {
        exit_codes::RUN_FAILED
    } else {
        exit_codes::SUCCESS
    }
}

/// One-screen summary of a run.
pub fn print_summary(s: &Summary, out: &Path) {
    let v = &s.vehicles;
    println!(
        "mlcd {}: {} agents, {} s simulated in {:.2} s wall (RTF {:.0}) → {}",
        s.mode,
        s.agents,
        s.duration_s,
        s.wall_s,
        s.rtf,
        out.display()
    );
    println!("  tracking error: max {:.3e} m, p99 {:.3e} m", v.tracking_error.max, v.tracking_error.p99);
    println!(
        "  min distance {:.4} m (collision below {:.3} m): {} colliding pairs, {} containment violations",
        v.min_distance, v.collision_distance, v.collisions, v.containment_violations
    );
    println!(
        "  thrust {:.4}–{:.4} N, rotor speed {:.2}–{:.2} rad/s, controller faults {}",
        v.thrust.min, v.thrust.max, v.rotor_speed.min, v.rotor_speed.max, v.controller_faults
    );
    println!("  planner: σ_min < λ in {} ticks; solve p50 {:.1} µs", s.safety_violations, s.plan.solve_us.p50);
}

/// Runs the whole scenario in this process and writes the run directory `out` (without
/// `run.mcap`). Returns the summary that was written to `summary.json`.
pub fn simulate(sc: &Scenario, f: &Formation, out: &Path, log_hz: f64, progress: bool) -> Result<Summary, CliError> {
    simulate_recorded(sc, f, out, log_hz, &crate::recording::RecordingOptions::off(), None, progress)
}

/// [`simulate`], also recording `run.mcap` / the live view as `recording` says, with
/// `threads` vehicle worker threads at most (None: [`World`]'s default; the bytes written do
/// not depend on it).
pub fn simulate_recorded(
    sc: &Scenario,
    f: &Formation,
    out: &Path,
    log_hz: f64,
    recording: &crate::recording::RecordingOptions,
    threads: Option<usize>,
    progress: bool,
) -> Result<Summary, CliError> {
    load::check_bounds(sc, f)?;
    let started = Instant::now();
    let mut planner = Planner::new(sc, f).map_err(|e| match e {
        PlanError::Bounds(_) => CliError::bad(anyhow::anyhow!("{}: {e}", sc.origin)),
        _ => CliError::failed(e),
    })?;
    let mut rec = RunRecorder::create(out, sc, f, planner.bounds(), log_hz).map_err(CliError::failed)?;
    rec.attach(crate::recording::Recording::start(out, sc, f, recording)?);
    let ticks = sc.ticks();
    let pb = if progress { super::plan::progress(ticks, "sim") } else { indicatif::ProgressBar::hidden() };
    let mut desired = vec![Jet3::default(); f.len()];
    let mut world: Option<World> = None;
    // The recorder (CSV formatting, the summary's accumulators, the MCAP frames) runs on a
    // thread of its own, one tick behind the vehicles: the loop hands it a copy of each
    // tick's plan and record (the record buffers come back to be reused, no allocation per
    // tick after the first few) and goes on with the next tick. It records the same ticks in
    // the same order as the loop did itself, so the files are the same bytes.
    let (to_writer, from_loop) = crossbeam::channel::bounded::<(PlanTick, TickRecord)>(WRITER_QUEUE);
    let (to_loop, spare) = crossbeam::channel::bounded::<TickRecord>(WRITER_QUEUE + 2);
    let (looped, rec) = std::thread::scope(|scope| {
        let writer = std::thread::Builder::new().name("mlcd-sim-writer".into()).spawn_scoped(scope, move || {
            for (plan, tick) in from_loop {
                rec.record(&plan, &tick)?;
                let _ = to_loop.try_send(tick);
            }
            Ok::<RunRecorder, crate::record::RecordError>(rec)
        });
        let writer = match writer {
            Ok(w) => w,
            Err(e) => return (Err(CliError::failed(e)), None),
        };
        let looped = (|| -> Result<(), CliError> {
            for k in 0..ticks {
                let tick = planner.tick(k).map_err(CliError::failed)?;
                f.desired_jets(&tick.alpha, &tick.s, &mut desired);
                let w = match world.as_mut() {
                    Some(w) => w,
                    None => {
                        let w = World::new(sc, f, &desired).map_err(CliError::failed)?;
                        world.insert(match threads {
                            Some(t) => w.with_threads(t).map_err(CliError::failed)?,
                            None => w,
                        })
                    }
                };
                let record = w.advance(k, &desired).map_err(CliError::failed)?;
                let mut copy = spare.try_recv().unwrap_or_default();
                copy_record(&mut copy, record);
                if to_writer.send((tick.clone(), copy)).is_err() {
                    // The writer stopped on an error: it is returned by the join below.
                    return Ok(());
                }
                if k % 100 == 0 {
                    pb.set_position(k);
                    let wall = started.elapsed().as_secs_f64();
                    if wall > 0.0 {
                        pb.set_message(format!("sim t = {:.0} s, RTF {:.0}", tick.t, tick.t / wall));
                    }
                }
            }
            Ok(())
        })();
        drop(to_writer);
        let rec = match writer.join() {
            Ok(r) => r.map_err(CliError::failed),
            Err(_) => Err(CliError::failed(anyhow::anyhow!("the recorder thread panicked"))),
        };
        (looped, Some(rec))
    });
    looped?;
    let rec = rec.ok_or_else(|| CliError::failed(anyhow::anyhow!("the recorder thread did not start")))??;
    pb.finish_and_clear();
    let wall_s = started.elapsed().as_secs_f64();
    let controller_fault_events = world
        .as_ref()
        .map(|w| {
            w.fault_events
                .iter()
                .map(|e| ControllerFaultEvent { tick: e.k, agent: e.agent, fault: e.fault.to_string() })
                .collect()
        })
        .unwrap_or_default();
    let head = RunFacts {
        mode: "sim".into(),
        ticks,
        wall_s,
        controller_fault_events,
        faults: Vec::new(),
        swarm: None,
        runtime: None,
    };
    rec.finish(head).map_err(CliError::failed)
}
