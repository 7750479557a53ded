//! The team survives faults (issue 9) and lockstep fault runs are exact (issue 10.1), with
//! real SIGKILL (process mode) and the kill switch (thread mode), on the paper scenario over
//! 200 s (the formation passes the points where agents died):
//!
//! - default policy `bypass` and failsafe `land`: 0 collisions;
//! - every live agent's rows of agents.csv (desired position, position, error, rotors,
//!   thrust — written at every tick, `--log-hz 10`) equal the fault-free run's: the followers
//!   of a dead leader recompute its jet exactly, so nothing downstream changes;
//! - the dead agent's vehicle lands (its last row is at the ground, below the formation);
//! - every death is detected and recorded at the tick its kill names;
//! - nothing is left in /dev/shm or the namespace directory, no node process survives;
//! - two identical fault runs give byte-identical CSVs (process and thread mode alike).
//!
//! The bit-for-bit identity of the composition itself is proven without processes by
//! `mlcd_common::faults::bypass` unit tests.

use mlcd_tests::swarm::{self, entries, shm_files};
use mlcd_tests::{agent_rows as rows, code, json, stderr, tempdir};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;
use std::time::Duration;

const GUARD: Duration = Duration::from_secs(300);
const DURATION: &str = "200";

fn run(ipc: &Path, out: &Path, duration: &str, extra: &[&str]) -> (Output, Value) {
    let mut args =
        vec!["run", "--duration", duration, "--log-hz", "10", "--out", out.to_str().unwrap(), "--no-figures"];
    args.extend_from_slice(extra);
    let o = swarm::run_guarded(ipc, &args, GUARD);
    let s = json(out, "summary.json");
    (o, s)
}

/// The fault-free run, once per test binary.
fn baseline() -> &'static (BTreeMap<u32, Vec<String>>, Value) {
    static BASE: OnceLock<(BTreeMap<u32, Vec<String>>, Value)> = OnceLock::new();
    BASE.get_or_init(|| {
        let (ipc, out) = (tempdir(), tempdir());
        let (o, s) = run(ipc.path(), out.path(), DURATION, &[]);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
        (rows(out.path()), s)
    })
}

/// Runs the kills and checks every invariant of the module docs; returns the dead agents.
fn survives(mode: &str, kills: &[&str]) -> BTreeSet<u32> {
    let (base_rows, base) = baseline();
    let (ipc, out) = (tempdir(), tempdir());
    let mut args = vec!["--mode", mode];
    for k in kills {
        args.extend(["--kill", k]);
    }
    if kills.iter().any(|k| k.starts_with("random")) {
        args.extend(["--seed", "7"]);
    }
    let (o, s) = run(ipc.path(), out.path(), DURATION, &args);
    assert_eq!(code(&o), 0, "the run must survive its faults:\n{}", stderr(&o));
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    assert_eq!(s["runtime"]["fault_policy"], "bypass");
    assert_eq!(s["ticks"], base["ticks"]);
    assert_eq!(s["collisions"], 0, "collision after {kills:?}: min distance {}", s["min_distance"]);
    let faults = s["faults"].as_array().expect("faults");
    let dead: BTreeSet<u32> = faults.iter().map(|f| f["target"].as_u64().expect("an agent") as u32).collect();
    assert!(!dead.is_empty());
    for f in faults {
        assert_eq!(f["kind"], "kill");
        assert_eq!(f["policy"], "bypass");
        // Exact: the kill at t = 10 s takes effect at tick 100 (10 Hz).
        assert_eq!(f["injected_tick"], 100, "{f:#}");
        assert!(f["broker"]["detected_latency_ms"].as_f64().unwrap() > 0.0, "{f:#}");
        let det = f["detected_at"].as_array().unwrap();
        assert!(det.iter().any(|d| d["node"] == "physics"), "physics must act on every death: {f:#}");
        for d in det {
            assert_eq!(d["tick"], 100, "every node switches at the notice's tick: {d}");
        }
    }
    // Live agents: the very rows of the fault-free run.
    let now = rows(out.path());
    assert_eq!(now.len(), base_rows.len());
    for (id, r) in &now {
        if dead.contains(id) {
            // The wreck landed: below every live vehicle at the end.
            let z = |line: &str| line.split(',').nth(8).and_then(|x| x.parse::<f64>().ok()).unwrap();
            let last = z(r.last().unwrap());
            let lowest_live = now.iter().filter(|(i, _)| !dead.contains(i)).map(|(_, v)| z(v.last().unwrap()));
            assert!(lowest_live.into_iter().all(|zl| last < zl), "agent {id} did not land (z = {last})");
            continue;
        }
        assert_eq!(r.len(), base_rows[id].len());
        for (a, b) in r.iter().zip(&base_rows[id]) {
            assert_eq!(a, b, "live agent {id} differs from the fault-free run after {kills:?}");
        }
    }
    let id = swarm::run_id(out.path());
    assert!(!id.is_empty());
    assert_eq!(entries(ipc.path()), Vec::<String>::new(), "namespace files left");
    assert_eq!(shm_files(&id), Vec::<PathBuf>::new(), "shared memory of run {id} left in /dev/shm");
    swarm::assert_no_orphans(&id);
    dead
}

#[test]
fn a_dead_boundary_leader_is_bypassed_exactly() {
    assert_eq!(survives("process", &["1@10"]), [1].into());
}

#[test]
fn the_dead_core_leader_is_bypassed_exactly_in_thread_mode() {
    assert_eq!(survives("thread", &["7@10"]), [7].into());
}

#[test]
fn a_dead_interior_leader_is_bypassed_exactly() {
    assert_eq!(survives("process", &["9@10"]), [9].into());
}

#[test]
fn a_dead_follower_lands_and_nobody_hits_it() {
    assert_eq!(survives("thread", &["40@10"]), [40].into());
}

#[test]
fn a_leader_and_its_own_leader_dead_together_stack() {
    // Interior leader 9 sits on primary leader 2: its followers compose from the plan.
    assert_eq!(survives("process", &["9@10", "2@10"]), [2, 9].into());
}

#[test]
fn three_random_agents_killed_together_are_survived() {
    assert_eq!(survives("thread", &["random:3@10"]).len(), 3);
}

/// The paper scenario with the ground 7 m below its centre: a wreck lands within seconds.
const LOW_GROUND_Z: f64 = -7.0;

fn low_ground_scenario(dir: &Path) -> PathBuf {
    let sc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/helix67.toml");
    let text = std::fs::read_to_string(&sc).unwrap();
    assert!(!text.contains("\n[faults]\n"), "helix67 has no [faults] table to amend");
    // [faults] must come before the [[agents]] array of tables.
    let text = text.replacen("\n[[agents]]\n", &format!("\n[faults]\nground_z = {LOW_GROUND_Z:.1}\n\n[[agents]]\n"), 1);
    let path = dir.join("helix67-low-ground.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Agent 40 (killed at 5 s) lands at ≈ 22 s of the 30 s run: after touchdown its vehicle is
/// parked (issue 9 §2) — on the ground, rotors and thrust 0, not moving — and the run is still
/// byte-identical between identical runs and between process and thread mode.
#[test]
fn identical_lockstep_fault_runs_give_identical_bytes_in_both_modes() {
    let files = ["agents.csv", "tracking.csv", "plan.csv", "alpha.csv"];
    let mut seen: Option<Vec<Vec<u8>>> = None;
    let mut summaries = Vec::new();
    let dir = tempdir();
    let scenario = low_ground_scenario(dir.path());
    for mode in ["process", "process", "thread", "thread"] {
        let (ipc, out) = (tempdir(), tempdir());
        let args = [
            scenario.to_str().unwrap(),
            "--mode",
            mode,
            "--kill",
            "40@5",
            "--kill",
            "9@8",
            "--kill",
            "2@12.05",
            "--policy",
            "hold",
        ];
        let (o, s) = run(ipc.path(), out.path(), "30", &args);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
        assert_eq!(s["runtime"]["failsafe"]["ground_z"], LOW_GROUND_Z, "{}", s["runtime"]);
        assert_parked(&rows(out.path())[&40]);
        let bytes: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(out.path().join(f)).expect("csv")).collect();
        match &seen {
            None => seen = Some(bytes),
            Some(b) => {
                for (i, f) in files.iter().enumerate() {
                    assert!(b[i] == bytes[i], "{f} differs between identical runs ({mode} mode)");
                }
            }
        }
        let pick = |s: &Value| {
            let f: Vec<Value> = s["faults"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| serde_json::json!([f["target"], f["injected_tick"], f["downstream"], f["min_distance"]]))
                .collect();
            serde_json::json!([s["collisions"], s["min_distance"], s["tracking_error"], f])
        };
        summaries.push(pick(&s));
    }
    assert!(summaries.windows(2).all(|w| w[0] == w[1]), "{summaries:#?}");
}

#[test]
fn a_bad_failsafe_is_bad_input_and_hover_is_warned() {
    let (ipc, out) = (tempdir(), tempdir());
    let o = swarm::command(ipc.path(), &["run", "--failsafe", "crash", "--out", out.path().to_str().unwrap()])
        .output()
        .expect("mlcd starts");
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("--failsafe") && stderr(&o).contains("land or hover"), "{}", stderr(&o));
    let o = mlcd_tests::run(&["check", "--json"]);
    assert!(!stderr(&o).contains("hover"), "no warning for the default land: {}", stderr(&o));
    let dir = tempdir();
    let sc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/hex13.toml");
    let text = std::fs::read_to_string(&sc).unwrap() + "\n";
    let hover = dir.path().join("hover.toml");
    let text = if text.contains("\n[faults]\n") {
        text.replace("\n[faults]\n", "\n[faults]\nfailsafe = \"hover\"\n")
    } else {
        // [faults] must come before the [[agents]] array of tables.
        text.replacen("\n[[agents]]\n", "\n[faults]\nfailsafe = \"hover\"\n\n[[agents]]\n", 1)
    };
    std::fs::write(&hover, text).unwrap();
    let o = mlcd_tests::run(&["check", hover.to_str().unwrap()]);
    assert!(stderr(&o).contains("warning") && stderr(&o).contains("hover"), "{}", stderr(&o));
}

/// Agent 40's agents.csv rows: flying with its rotors turning until it touches down at
/// `LOW_GROUND_Z` between 20 s and 25 s, then parked: the same position every row, z on the
/// ground, rotor speeds and thrust exactly 0.
fn assert_parked(rows: &[String]) {
    let cols = |line: &str| -> Vec<f64> { line.split(',').map(|x| x.parse().unwrap()).collect() };
    let all: Vec<Vec<f64>> = rows.iter().map(|r| cols(r)).collect();
    // t, agent, layer, des_x, des_y, des_z, x, y, z, error, w1..w4, thrust
    let first = all.iter().position(|c| c[14] == 0.0).expect("agent 40 never touched down");
    let t_down = all[first][0];
    assert!((20.0..25.0).contains(&t_down), "touchdown at {t_down} s");
    assert!(all[..first].iter().all(|c| c[10..14].iter().all(|&w| w > 100.0) && c[14] > 1.0), "rotors turn in flight");
    let at = &all[first][6..9];
    assert_eq!(at[2], LOW_GROUND_Z, "parked on the ground");
    for c in &all[first..] {
        assert_eq!(&c[6..9], at, "a parked vehicle does not move (t = {})", c[0]);
        assert!(c[10..15].iter().all(|&w| w == 0.0), "rotors and thrust 0 after touchdown: {c:?}");
    }
    assert!(all.len() - first >= 40, "parked for at least 4 s of the run");
}
