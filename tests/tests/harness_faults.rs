//! The exact fault harness (issue 10, items 2, 3, 6 and 7): every kill/restart interleaving
//! completes and is recorded, hangs are faults, faults that cannot happen are refused, each
//! fault's figures cover its own window. Real processes, real SIGKILL/SIGSTOP/SIGCONT.
//!
//! The only time limit is a generous deadlock guard; nothing here measures speed.

use mlcd_tests::swarm::{self, entries, shm_files};
use mlcd_tests::{code, json, stderr, tempdir};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::Duration;

const GUARD: Duration = Duration::from_secs(300);

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios").join(name)
}

/// `mlcd run ARGS… --out OUT --no-figures` in namespace directory `ipc`, under the deadlock
/// guard; returns the output and, when there is one, the summary.
fn run(ipc: &Path, out: &Path, args: &[&str]) -> (Output, Value) {
    let mut all = vec!["run", "--out", out.to_str().unwrap(), "--no-figures"];
    all.extend_from_slice(args);
    let o = swarm::run_guarded(ipc, &all, GUARD);
    let s = if out.join("summary.json").exists() { json(out, "summary.json") } else { Value::Null };
    (o, s)
}

fn faults(s: &Value) -> &Vec<Value> {
    s["faults"].as_array().expect("faults array")
}

fn assert_clean(ipc: &Path, out: &Path) {
    let id = swarm::run_id(out);
    assert!(!id.is_empty());
    assert_eq!(entries(ipc), Vec::<String>::new(), "namespace files left in {}", ipc.display());
    assert_eq!(shm_files(&id), Vec::<PathBuf>::new(), "shared memory of run {id} left in /dev/shm");
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        assert!(
            !(swarm::cmdline(pid).iter().any(|a| a.contains(&id)) && swarm::alive(pid)),
            "process {pid} of run {id} survived"
        );
    }
}

fn per_agent_max(s: &Value) -> Vec<(u32, f64)> {
    let m = s["tracking_error"]["per_agent_max"].as_object().expect("per_agent_max");
    let mut v: Vec<(u32, f64)> = m.iter().map(|(k, v)| (k.parse().unwrap(), v.as_f64().unwrap())).collect();
    v.sort_by_key(|x| x.0);
    v
}

// ---- item 2: no restart deadlock ----------------------------------------------------------

/// Two kills of one target 0.1 s apart: the second lands while the first's restart is under
/// way (its target dead, or its replacement starting without an iceoryx2 node yet). The run
/// completes, both kills are recorded and detected, and the target is back at the end.
fn second_kill_during_a_restart_completes(mode: &str, target: &str) {
    let ipc = tempdir();
    let out = tempdir();
    let k1 = format!("{target}@5");
    let k2 = format!("{target}@5.1");
    let (o, s) = run(
        ipc.path(),
        out.path(),
        &["--mode", mode, "--duration", "10", "--kill", &k1, "--kill", &k2, "--policy", "restart"],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    let f = faults(&s);
    assert_eq!(f.len(), 2, "both kills are recorded: {f:#?}");
    for r in f {
        assert_eq!(r["kind"], "kill");
        assert!(r["broker"]["detected_latency_ms"].as_f64().is_some(), "death not detected: {r:#}");
    }
    assert!(f[1]["recovered_at"].as_f64().is_some(), "the last replacement never came back: {:#}", f[1]);
    assert_clean(ipc.path(), out.path());
}

#[test]
fn a_second_agent_kill_during_its_restart_completes_process() {
    second_kill_during_a_restart_completes("process", "9");
}

#[test]
fn a_second_agent_kill_during_its_restart_completes_thread() {
    second_kill_during_a_restart_completes("thread", "9");
}

#[test]
fn a_second_planner_kill_during_its_restart_completes_process() {
    second_kill_during_a_restart_completes("process", "planner");
}

#[test]
fn a_second_planner_kill_during_its_restart_completes_thread() {
    second_kill_during_a_restart_completes("thread", "planner");
}

#[test]
fn seeded_chaos_with_restarts_completes_and_records_every_kill() {
    let ipc = tempdir();
    let out = tempdir();
    let args = ["--duration", "30", "--chaos", "0.5", "--seed", "5", "--policy", "restart"];
    let (o, s) = run(ipc.path(), out.path(), &args);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    let f = faults(&s);
    assert!(f.len() >= 10, "seed 5 at 0.5 kills/s draws a dozen kills: {}", f.len());
    for r in f {
        assert!(r["broker"]["detected_latency_ms"].as_f64().is_some(), "{r:#}");
    }
    assert_clean(ipc.path(), out.path());
}

// ---- item 3: hangs are faults ---------------------------------------------------------------

/// Lockstep: a stop longer than the watchdog's timeout is a hang: the stopped node is killed
/// (recorded as `hang`), the policy takes over and the run completes.
fn a_long_stop_in_lockstep_becomes_a_hang_kill(mode: &str) {
    let ipc = tempdir();
    let out = tempdir();
    let (o, s) =
        run(ipc.path(), out.path(), &["--mode", mode, "--duration", "10", "--stop", "9@5+60", "--policy", "hold"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    assert!(stderr(&o).contains("agent-9 is stopped; killed as hung"), "{}", stderr(&o));
    let f = faults(&s);
    assert_eq!(f.len(), 2, "{f:#?}");
    assert_eq!(f[0]["kind"], "stop");
    assert_eq!(f[0]["target"], 9);
    assert_eq!(f[0]["stop_s"], 60.0);
    assert!(f[0]["outcome"].as_str().unwrap().contains("watchdog killed it"), "{:#}", f[0]);
    assert_eq!(f[1]["kind"], "hang");
    assert_eq!(f[1]["target"], 9);
    // Exact: the stop is held to its tick (t = 5 s → tick 50) like a kill, so the node never
    // produced tick 50 and the hang takes effect there, in process and thread mode alike.
    assert_eq!((f[0]["injected_tick"].as_u64(), f[1]["injected_tick"].as_u64()), (Some(50), Some(50)), "{f:#?}");
    assert!(f[1]["broker"]["detected_latency_ms"].as_f64().is_some(), "{:#}", f[1]);
    assert!(!f[1]["detected_at"].as_array().unwrap().is_empty(), "nobody acted on the hang: {:#}", f[1]);
    assert_clean(ipc.path(), out.path());
}

#[test]
fn a_long_stop_in_lockstep_becomes_a_hang_kill_process() {
    a_long_stop_in_lockstep_becomes_a_hang_kill("process");
}

#[test]
fn a_long_stop_in_lockstep_becomes_a_hang_kill_thread() {
    a_long_stop_in_lockstep_becomes_a_hang_kill("thread");
}

/// Lockstep: a short stop only pauses the clock; the run's files are those of a run without
/// it (lockstep is deterministic), and the stop is recorded with its SIGCONT.
fn a_short_stop_in_lockstep_pauses_the_clock(mode: &str) {
    let ipc = tempdir();
    let (base_out, stop_out) = (tempdir(), tempdir());
    let (o, _) = run(ipc.path(), base_out.path(), &["--mode", mode, "--duration", "8"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let (o, s) = run(ipc.path(), stop_out.path(), &["--mode", mode, "--duration", "8", "--stop", "9@4+1.5"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let f = faults(&s);
    assert_eq!(f.len(), 1, "{f:#?}");
    assert_eq!(f[0]["kind"], "stop");
    assert!(f[0]["outcome"].is_null(), "{:#}", f[0]);
    assert!(f[0]["resumed_latency_s"].as_f64().unwrap() >= 1.5, "{:#}", f[0]);
    for file in ["tracking.csv", "alpha.csv"] {
        let a = std::fs::read(base_out.path().join(file)).unwrap();
        let b = std::fs::read(stop_out.path().join(file)).unwrap();
        assert!(a == b, "{file} differs after a 1.5 s stop in lockstep");
    }
    assert_clean(ipc.path(), stop_out.path());
}

#[test]
fn a_short_stop_in_lockstep_pauses_the_clock_process() {
    a_short_stop_in_lockstep_pauses_the_clock("process");
}

#[test]
fn a_short_stop_in_lockstep_pauses_the_clock_thread() {
    a_short_stop_in_lockstep_pauses_the_clock("thread");
}

/// Realtime, helix67: a 20 s SIGSTOP of interior leader 9. The broker declares it hung from
/// its jet ticks (the followers are told, as for a death), it rejoins after SIGCONT, and every
/// agent not downstream of it stays within its no-fault tracking error (realtime is not
/// deterministic: "within" is three times the fault-free run's worst error, or 1 mm).
#[test]
fn a_20_s_stop_of_an_interior_leader_in_realtime_is_a_hang_the_others_do_not_feel() {
    let ipc = tempdir();
    let (base_out, out) = (tempdir(), tempdir());
    let (o, base) = run(ipc.path(), base_out.path(), &["--clock", "realtime", "--duration", "35"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let (o, s) = run(ipc.path(), out.path(), &["--clock", "realtime", "--duration", "35", "--stop", "9@5+20"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    let f = faults(&s);
    assert_eq!(f.len(), 1, "{f:#?}");
    let r = &f[0];
    assert_eq!(r["kind"], "stop");
    assert_eq!(r["broker"]["confirmed_by"], "telemetry (jet tick)", "declared hung: {r:#}");
    assert!(r["broker"]["notice_latency_ms"].as_f64().is_some(), "{r:#}");
    assert!(r["resumed_latency_s"].as_f64().unwrap() >= 20.0, "{r:#}");
    let rec = r["recovered_at"].as_f64().expect("agent 9 rejoined after SIGCONT");
    assert!(rec > 5.0, "{r:#}");
    let downstream: Vec<u32> = r["downstream"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
    assert!(downstream.contains(&9) && downstream.contains(&23) && !downstream.contains(&2));
    let worst = per_agent_max(&base).iter().map(|x| x.1).fold(0.0, f64::max);
    let bound = (3.0 * worst).max(1e-3);
    for (id, e) in per_agent_max(&s) {
        if !downstream.contains(&id) {
            assert!(e <= bound, "agent {id}, not downstream of 9, reached {e} m (no-fault worst {worst} m)");
        }
    }
    assert_clean(ipc.path(), out.path());
}

#[test]
fn faults_stop_in_the_scenario_is_applied_and_checked() {
    let dir = tempdir();
    let text = std::fs::read_to_string(scenario("hex13.toml")).unwrap();
    let with = |stop: &str| {
        let p = dir.path().join("stop.toml");
        let t = if text.contains("[faults]") {
            text.replace("[faults]", &format!("[faults]\nstop = [\"{stop}\"]"))
        } else {
            format!("{text}\n[faults]\nstop = [\"{stop}\"]\n")
        };
        std::fs::write(&p, t).unwrap();
        p
    };
    let ipc = tempdir();
    let out = tempdir();
    let sc = with("8@2+1");
    let (o, s) = run(ipc.path(), out.path(), &[sc.to_str().unwrap(), "--duration", "4", "--agent", "8"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(faults(&s).len(), 1);
    assert_eq!(s["faults"][0]["kind"], "stop");
    assert_eq!(s["faults"][0]["target"], 8);
    for (bad, says) in [("99@2+1", "agent 99"), ("8@2", "AGENT@SECONDS+SECONDS"), ("8@2+0", "> 0")] {
        let sc = with(bad);
        let o = swarm::command(ipc.path(), &["run", sc.to_str().unwrap(), "--out", out.path().to_str().unwrap()])
            .output()
            .unwrap();
        assert_eq!(code(&o), 2, "{bad}: {}", stderr(&o));
        assert!(stderr(&o).contains("faults.stop") && stderr(&o).contains(says), "{bad}: {}", stderr(&o));
    }
}

// ---- item 6: faults that cannot happen are refused --------------------------------------------

#[test]
fn faults_that_cannot_happen_are_refused_naming_the_spec() {
    let ipc = tempdir();
    let out = tempdir();
    let o_ = out.path().to_str().unwrap();
    for (args, says) in [
        (vec!["--kill", "9@30"], "--kill 9@30: 30 s is at or after the end of the run"),
        (vec!["--kill", "9@1000"], "--kill 9@1000: 1000 s is at or after the end of the run"),
        (vec!["--kill", "physics@29.95"], "--kill physics@29.95"),
        (vec!["--kill", "9@5", "--kill", "9@5.0"], "--kill 9@5.0: --kill 9@5 already kills 9 at that tick"),
        (vec!["--stop", "9@31+1"], "--stop 9@31+1"),
        (vec!["--stop", "9@5+10", "--stop", "9@10+1"], "overlaps --stop 9@5+10"),
        (vec!["--stop", "99@5+1"], "agent 99"),
    ] {
        let mut a = vec!["run", "--duration", "30", "--out", o_];
        a.extend_from_slice(&args);
        let o = swarm::command(ipc.path(), &a).output().unwrap();
        assert_eq!(code(&o), 2, "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(says), "{args:?}: {}", stderr(&o));
        assert!(!out.path().join("summary.json").exists(), "a refused run writes nothing");
    }
    assert_eq!(entries(ipc.path()), Vec::<String>::new());
}

#[test]
fn a_physics_kill_on_the_last_tick_still_ends_the_run_with_exit_1() {
    let ipc = tempdir();
    let out = tempdir();
    let (o, s) = run(ipc.path(), out.path(), &["--duration", "3", "--kill", "physics@2.9"]);
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert!(stderr(&o).contains("physics was killed at t = 2.90 s"), "{}", stderr(&o));
    assert_eq!(s["runtime"]["complete"], false);
    assert_eq!(s["faults"][0]["target"], "physics");
    assert_clean(ipc.path(), out.path());
}

#[test]
fn a_kill_of_an_agent_already_dead_is_recorded_without_effect() {
    // 9 dies at 3 s for good (hold); the second kill at 4 s finds it dead: recorded, no effect.
    let ipc = tempdir();
    let out = tempdir();
    let (o, s) =
        run(ipc.path(), out.path(), &["--duration", "6", "--kill", "9@3", "--kill", "9@4", "--policy", "hold"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let f = faults(&s);
    assert_eq!(f.len(), 2, "{f:#?}");
    assert!(f[0]["outcome"].is_null(), "{:#}", f[0]);
    assert!(f[1]["outcome"].as_str().unwrap().starts_with("no effect: the target was already dead"), "{:#}", f[1]);
    // A kill without effect does not cut the window of the kill before it.
    assert!(f[0]["window"]["until_tick"].is_null(), "{:#}", f[0]);
    assert_clean(ipc.path(), out.path());
}

// ---- item 7: per-fault figures ----------------------------------------------------------------

#[test]
fn each_faults_figures_cover_its_own_window() {
    // Follower 40 dies at 3 s (nobody follows it); then interior leader 9 at 6 s, held: its
    // nine followers drift. 40's figures stop at 9's kill, so they never see that drift.
    let ipc = tempdir();
    let out = tempdir();
    let args = ["--duration", "12", "--kill", "40@3", "--kill", "9@6", "--policy", "hold"];
    let (o, s) = run(ipc.path(), out.path(), &args);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let f = faults(&s);
    assert_eq!(f.len(), 2, "{f:#?}");
    assert_eq!(f[0]["window"]["from_tick"], 30);
    assert_eq!(f[0]["window"]["until_tick"], f[1]["injected_tick"]);
    assert!(f[1]["window"]["until_tick"].is_null());
    // Recompute 40's "not downstream" maximum from tracking.csv's per-tick maxima of the window.
    let text = std::fs::read_to_string(out.path().join("tracking.csv")).unwrap();
    let head: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let (t_col, e_col) = (
        head.iter().position(|c| *c == "t").expect("t column"),
        head.iter().position(|c| *c == "err_max").expect("err_max column"),
    );
    let rate = s["rate_hz"].as_f64().unwrap();
    let (from, until) = (f[0]["window"]["from_tick"].as_u64().unwrap(), f[0]["window"]["until_tick"].as_u64().unwrap());
    let mut window_max = 0.0f64;
    for l in text.lines().skip(1) {
        let c: Vec<&str> = l.split(',').collect();
        let k = (c[t_col].parse::<f64>().unwrap() * rate).round() as u64;
        if k >= from && k < until {
            window_max = window_max.max(c[e_col].parse().unwrap());
        }
    }
    let own = f[0]["tracking_error"]["max"].as_f64().unwrap();
    assert!(own <= window_max * (1.0 + 1e-9) + 1e-12, "fault 0's max {own} exceeds its window's {window_max}");
    let later = f[1]["tracking_error"]["max"].as_f64().unwrap();
    assert!(
        f[0]["tracking_error"]["max_not_downstream"].as_f64().unwrap() < later,
        "40's figures must not include 9's drift: {:#} vs {later}",
        f[0]["tracking_error"]
    );
    assert_clean(ipc.path(), out.path());
}
