//! `mlcd replay` (issue 14.4): a realtime run re-executed in lockstep from its recorded
//! choices writes the same CSVs byte for byte, faults included. Real processes (or
//! threads), real iceoryx2, a real SIGKILL (the kill switch in thread mode) and a real
//! SIGSTOP (a paused thread) to shape the realtime run.

use mlcd_tests::swarm::{self, run_id, shm_files};
use mlcd_tests::{code, json, stderr, tempdir};
use std::path::Path;
use std::time::Duration;

const GUARD: Duration = Duration::from_secs(300);

/// The files replay reproduces byte for byte (docs/recording.md, "Replay").
const COMPARED: [&str; 4] = ["alpha.csv", "plan.csv", "tracking.csv", "agents.csv"];

fn file(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

fn hex13() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/hex13.toml").display().to_string()
}

/// Primary leader 1 (leader of followers 8 and 13) killed at 2 s; primary leader 3 (of 9
/// and 10) stopped at 1.5 s for 1.5 s: its followers and physics extrapolate it, the hang
/// detector declares it dead and back, the bypass policy rewires around both.
const FAULTS: [&str; 4] = ["--kill", "1@2", "--stop", "3@1.5+1.5"];

fn realtime(ipc: &Path, out: &Path, mode: &str, extra: &[&str]) {
    let sc = hex13();
    let mut args = vec!["run", &sc, "--duration", "5", "--clock", "realtime", "--mode", mode, "--no-figures", "--out"];
    args.push(out.to_str().unwrap());
    args.extend_from_slice(extra);
    let o = swarm::run_guarded(ipc, &args, GUARD);
    assert_eq!(code(&o), 0, "mlcd run {args:?}:\n{}", stderr(&o));
}

fn replay(ipc: &Path, from: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["replay", from.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    swarm::run_guarded(ipc, &args, GUARD)
}

/// The stderr of a replay and the errors its nodes logged (to say why it failed).
fn why(o: &std::process::Output, out: &Path) -> String {
    let mut s = stderr(o);
    for e in std::fs::read_dir(out.join("logs")).into_iter().flatten().flatten() {
        let text = std::fs::read_to_string(e.path()).unwrap_or_default();
        for l in text.lines().filter(|l| l.contains("ERROR") || l.contains("error")) {
            s.push_str(&format!("\n{}: {l}", e.file_name().to_string_lossy()));
        }
    }
    s
}

/// Under `--policy restart`: follower 8 killed at 1 s and primary leader 1 at 1.5 s, each
/// replaced by a second incarnation that joins the run in progress; the planner killed at
/// 2 s, its replacement resuming at the tick due when it started (the primary leaders and
/// the record hold α meanwhile). 3 s are left for the restarts on a loaded machine.
const RESTARTS: [&str; 8] = ["--policy", "restart", "--kill", "8@1", "--kill", "1@1.5", "--kill", "planner@2"];

/// The planner replacement's record `replay/planner.1.bin`: (last, at) — it resumed at tick
/// `at` from the dead planner's plan of tick `last` (agents/src/step/choice.rs: a notice
/// record of kind `RESUMED` after the 16-byte header).
fn planner_resume(dir: &Path) -> (u64, u64) {
    let b = file(dir, "replay/planner.1.bin");
    let u32_at = |o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]) as u64;
    assert!(b.len() >= 16 + 24 && &b[..8] == b"MLCDCHO1", "a choices file with one record: {} bytes", b.len());
    assert_eq!((b[20], u32_at(24)), (1, 0x4d4c_5200), "a notice of kind RESUMED");
    (u32_at(32) - 1, u32_at(16) - 1)
}

fn replays_byte_for_byte(mode: &str) {
    replays(mode, &FAULTS, |s, _| {
        assert!(s["runtime"]["stale_inputs"].as_u64().unwrap_or(0) > 0, "the stop made inputs late: {s:#}");
        let kinds: Vec<&str> =
            s["faults"].as_array().into_iter().flatten().filter_map(|r| r["kind"].as_str()).collect();
        assert!(kinds.contains(&"kill") && kinds.contains(&"stop"), "{kinds:?}");
    });
}

fn restarts_replay_byte_for_byte(mode: &str) {
    replays(mode, &RESTARTS, |s, rt| {
        let faults = s["faults"].as_array().cloned().unwrap_or_default();
        assert_eq!(faults.len(), 3, "{faults:#?}");
        for r in &faults {
            assert_eq!(r["kind"], "kill", "{r:#}");
            assert!(r["recovered_at"].as_f64().is_some(), "the replacement took over: {r:#}");
        }
        for name in ["agent-8.1.bin", "agent-1.1.bin", "planner.1.bin"] {
            assert!(rt.join("replay").join(name).exists(), "the replacement logs its own choices: {name}");
        }
        assert!(!rt.join("replay/agent-2.1.bin").exists(), "only restarted nodes have a second incarnation");
        let (last, at) = planner_resume(rt);
        let killed = faults[2]["injected_tick"].as_u64().unwrap_or(0);
        assert!(last + 1 >= killed && at > last, "the planner died at tick {killed}: resumed at {at} from {last}");
    });
}

/// A realtime run of hex13 for 5 s with `faults`, checked by `check` (its summary, its
/// directory), replayed in its own mode and in the other one: the compared CSVs are equal
/// byte for byte; the same faults under the lockstep clock give other bytes.
fn replays(mode: &str, faults: &[&str], check: impl Fn(&serde_json::Value, &Path)) {
    let ipc = tempdir();
    let (rt, rp, ls) = (tempdir(), tempdir(), tempdir());
    realtime(ipc.path(), rt.path(), mode, faults);
    check(&json(rt.path(), "summary.json"), rt.path());
    let o = replay(ipc.path(), rt.path(), rp.path(), &[]);
    assert_eq!(code(&o), 0, "mlcd replay:\n{}", why(&o, rp.path()));
    assert_eq!(json(rp.path(), "summary.json")["clock"], "lockstep", "the replay runs under the lockstep clock");
    for name in COMPARED {
        assert!(file(rt.path(), name) == file(rp.path(), name), "{mode}: {name} differs from the realtime run's");
    }
    // --mode replays the same record in the other mode, to the same bytes.
    let (other, rp2) = (if mode == "process" { "thread" } else { "process" }, tempdir());
    let o = replay(ipc.path(), rt.path(), rp2.path(), &["--mode", other]);
    assert_eq!(code(&o), 0, "mlcd replay --mode {other}:\n{}", why(&o, rp2.path()));
    for name in COMPARED {
        assert!(file(rt.path(), name) == file(rp2.path(), name), "{mode} → {other}: {name} differs");
    }
    // The same faults under the lockstep clock do not give these bytes: the replay made the
    // realtime run's choices.
    let sc = hex13();
    let mut args = vec!["run", &sc, "--duration", "5", "--mode", mode];
    args.extend(faults);
    args.extend(["--no-figures", "--out", ls.path().to_str().unwrap()]);
    let o = swarm::run_guarded(ipc.path(), &args, GUARD);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(
        file(ls.path(), "agents.csv") != file(rt.path(), "agents.csv"),
        "the realtime run was not shaped by timing"
    );
    assert_eq!(swarm::entries(ipc.path()), Vec::<String>::new(), "namespace files left");
    for dir in [rt.path(), rp.path(), rp2.path()] {
        let id = run_id(dir);
        assert_eq!(shm_files(&id), Vec::<std::path::PathBuf>::new(), "shared memory of {id} left");
        swarm::assert_no_orphans(&id);
    }
}

#[test]
fn a_realtime_process_run_with_a_kill_and_a_stop_replays_byte_for_byte() {
    replays_byte_for_byte("process");
}

#[test]
fn a_realtime_thread_run_with_a_kill_and_a_stop_replays_byte_for_byte() {
    replays_byte_for_byte("thread");
}

#[test]
fn a_realtime_process_run_with_restarted_agents_and_a_planner_kill_replays_byte_for_byte() {
    restarts_replay_byte_for_byte("process");
}

#[test]
fn a_realtime_thread_run_with_restarted_agents_and_a_planner_kill_replays_byte_for_byte() {
    restarts_replay_byte_for_byte("thread");
}

#[test]
fn what_is_not_a_recorded_realtime_run_is_refused_with_exit_2() {
    let ipc = tempdir();
    let (sim, lock, none, out) = (tempdir(), tempdir(), tempdir(), tempdir());
    let o = mlcd_tests::run(&["sim", "--duration", "1", "--out", sim.path().to_str().unwrap(), "--no-figures"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let cases: [(&Path, &str); 3] =
        [(none.path(), "not a run directory"), (sim.path(), "not a swarm run"), (lock.path(), "lockstep run")];
    let sc = hex13();
    let mut args = vec!["run", &sc, "--duration", "1", "--mode", "thread"];
    args.extend(["--no-figures", "--out", lock.path().to_str().unwrap()]);
    let o = swarm::run_guarded(ipc.path(), &args, GUARD);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    for (dir, why) in cases {
        let o = replay(ipc.path(), dir, out.path(), &[]);
        assert_eq!(code(&o), 2, "{}: {}", dir.display(), stderr(&o));
        assert!(stderr(&o).contains(why), "{}: expected `{why}` in: {}", dir.display(), stderr(&o));
        assert!(stderr(&o).contains(&dir.display().to_string()), "names the directory: {}", stderr(&o));
    }
    // A realtime run whose choices were removed is not a recorded run.
    let rt = tempdir();
    realtime(ipc.path(), rt.path(), "thread", &[]);
    std::fs::remove_file(rt.path().join("replay/physics.0.bin")).expect("remove");
    let o = replay(ipc.path(), rt.path(), out.path(), &[]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("not recorded for replay"), "{}", stderr(&o));
    let o = replay(ipc.path(), rt.path(), rt.path(), &[]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("must not overwrite"), "{}", stderr(&o));
    // Physics' death ends the world (the run fails): nothing after it to replay, refused.
    let ph = tempdir();
    let sc = hex13();
    let args = ["run", &sc, "--duration", "3", "--clock", "realtime", "--mode", "thread", "--no-figures", "--kill"];
    let mut args = args.to_vec();
    args.extend(["physics@1", "--out", ph.path().to_str().unwrap()]);
    let o = swarm::run_guarded(ipc.path(), &args, GUARD);
    assert_eq!(code(&o), 1, "a physics kill fails the run: {}", stderr(&o));
    let o = replay(ipc.path(), ph.path(), out.path(), &[]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("fault of physics (kill)"), "{}", stderr(&o));
    assert!(stderr(&o).contains("ends the world"), "{}", stderr(&o));
    // A restarted planner's replacement that did not record where it resumed: refused.
    let rs = tempdir();
    realtime(ipc.path(), rs.path(), "thread", &["--kill", "planner@1"]);
    std::fs::write(rs.path().join("replay/planner.1.bin"), &file(rs.path(), "replay/planner.1.bin")[..16])
        .expect("cut the record");
    let o = replay(ipc.path(), rs.path(), out.path(), &[]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("ran 2 times but 0 of its replacements"), "{}", stderr(&o));
}

#[test]
fn a_realtime_run_with_agents_dead_before_their_first_jet_replays_byte_for_byte() {
    // issue 15 (hostedge): `--kill N@0` goes before the clock starts, so primary leader 1 and
    // follower 8 die before they published anything; physics ghosts their vehicles from their
    // reference jets (no sample to ghost from), and the replay queues the same seeds where
    // the record takes its samples from.
    let ipc = tempdir();
    let (rt, rp) = (tempdir(), tempdir());
    realtime(ipc.path(), rt.path(), "process", &["--kill", "1@0", "--kill", "8@0"]);
    let s = json(rt.path(), "summary.json");
    let ticks: Vec<_> = s["faults"].as_array().expect("faults").iter().map(|f| f["injected_tick"].clone()).collect();
    assert_eq!(ticks, vec![serde_json::json!(0), serde_json::json!(0)], "{}", s["faults"]);
    let o = replay(ipc.path(), rt.path(), rp.path(), &[]);
    assert_eq!(code(&o), 0, "mlcd replay:\n{}", why(&o, rp.path()));
    for name in COMPARED {
        assert!(file(rt.path(), name) == file(rp.path(), name), "{name} differs from the realtime run's");
    }
    assert_eq!(swarm::entries(ipc.path()), Vec::<String>::new(), "namespace files left");
}
