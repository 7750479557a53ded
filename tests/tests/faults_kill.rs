//! Fault injection with real SIGKILL (issue 5): kill a follower, a primary leader, an
//! interior leader, the planner, several agents at once, physics, and a seeded chaos run —
//! for each policy, invariants rather than "it ran": the run completes, no collision, the
//! agents not downstream of a fault fly exactly as in a run without it, every fault was
//! detected and recorded, nothing is left in /dev/shm or the namespace directory, no node
//! process survives.
//!
//! Runs are lockstep (deterministic, so "not downstream" agents can be compared with a
//! fault-free run bit for bit) and short. The only time limit is a generous deadlock guard.

use mlcd_tests::swarm::{self, entries, shm_files};
use mlcd_tests::{code, json, stderr, tempdir};
use serde_json::Value;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::Duration;

const GUARD: Duration = Duration::from_secs(300);

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios").join(name)
}

/// Runs `mlcd run SCENARIO --duration D ARGS…` in its own namespace directory under a
/// deadlock guard; returns the output, the summary and the run id.
fn run(ipc: &Path, out: &Path, scenario_file: &str, duration: &str, extra: &[&str]) -> (Output, Value) {
    let sc = scenario(scenario_file);
    let mut args =
        vec!["run", sc.to_str().unwrap(), "--duration", duration, "--out", out.to_str().unwrap(), "--no-figures"];
    if scenario_file == "hex13.toml" {
        args.extend(["--agent", "8"]); // the plotted agent (the default, 67, is helix67's)
    }
    args.extend_from_slice(extra);
    let o = swarm::run_guarded(ipc, &args, GUARD);
    let s = json(out, "summary.json");
    (o, s)
}

fn per_agent_max(s: &Value) -> Vec<(u32, f64)> {
    let m = s["tracking_error"]["per_agent_max"].as_object().expect("per_agent_max");
    let mut v: Vec<(u32, f64)> = m.iter().map(|(k, v)| (k.parse().unwrap(), v.as_f64().unwrap())).collect();
    v.sort_by_key(|x| x.0);
    v
}

fn assert_clean(ipc: &Path, out: &Path) {
    let id = swarm::run_id(out);
    assert!(!id.is_empty());
    assert_eq!(entries(ipc), Vec::<String>::new(), "namespace files left in {}", ipc.display());
    assert_eq!(shm_files(&id), Vec::<PathBuf>::new(), "shared memory of run {id} left in /dev/shm");
    swarm::assert_no_orphans(&id);
}

/// The invariants of a survived fault run against the fault-free `base` run.
fn assert_survived(o: &Output, s: &Value, base: &Value, ipc: &Path, out: &Path, kills: usize, policy: &str) {
    assert_eq!(code(o), 0, "the run must survive its faults:\n{}", stderr(o));
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    assert_eq!(s["ticks"], base["ticks"]);
    assert_eq!(s["collisions"], 0, "collision after a fault: min distance {}", s["min_distance"]);
    let faults = s["faults"].as_array().expect("faults");
    assert_eq!(faults.len(), kills, "{faults:#?}");
    let mut downstream = BTreeSet::new();
    for f in faults {
        assert_eq!(f["kind"], "kill");
        assert!(f["injected_at"].as_f64().unwrap() >= 0.0); // 0: a kill before the clock started
        if f["target"].is_number() {
            assert_eq!(f["policy"], policy);
        }
        // iceoryx2 confirmed the death, the survivors were told, and each acted on it.
        assert!(f["broker"]["detected_latency_ms"].as_f64().unwrap() > 0.0, "{f:#}");
        let det = f["detected_at"].as_array().unwrap();
        assert!(!det.is_empty(), "nobody acted on fault {f:#}");
        for d in det {
            assert!(d["latency_ms"].as_f64().unwrap() > 0.0);
            assert!(d["at"].as_f64().unwrap() >= f["injected_at"].as_f64().unwrap());
        }
        assert!(f["recovered_at"].as_f64().is_some(), "no recovery recorded: {f:#}");
        assert!(f["min_distance"].as_f64().unwrap() > s["collision_distance"].as_f64().unwrap());
        downstream.extend(f["downstream"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32));
    }
    // Agents no fault reaches fly exactly as without faults (lockstep is deterministic).
    let (a, b) = (per_agent_max(s), per_agent_max(base));
    assert_eq!(a.len(), b.len());
    let mut compared = 0;
    for ((id, e), (_, e0)) in a.iter().zip(&b) {
        if !downstream.contains(id) {
            assert!((e - e0).abs() <= 1e-12 * e0.max(1.0), "agent {id} is not downstream of a fault: {e} vs {e0}");
            compared += 1;
        }
    }
    assert!(compared > 0 || downstream.len() == a.len());
    assert_clean(ipc, out);
}

fn baseline(ipc: &Path, file: &str, duration: &str) -> (tempfile::TempDir, Value) {
    let out = tempdir();
    let (o, s) = run(ipc, out.path(), file, duration, &[]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(s["faults"], Value::Array(vec![]));
    (out, s)
}

#[test]
fn killing_a_follower_or_a_primary_leader_is_survived_under_every_policy() {
    let ipc = tempdir();
    let (_b, base) = baseline(ipc.path(), "hex13.toml", "8");
    // 8 is a follower (leaf); 1 is a boundary primary leader (followers 8 and 13).
    for target in ["8", "1"] {
        for policy in ["reweight", "hold", "restart"] {
            let out = tempdir();
            let kill = format!("{target}@4");
            let (o, s) = run(ipc.path(), out.path(), "hex13.toml", "8", &["--kill", &kill, "--policy", policy]);
            assert_survived(&o, &s, &base, ipc.path(), out.path(), 1, policy);
            let f = &s["faults"][0];
            assert_eq!(f["target"].as_u64(), Some(target.parse().unwrap()));
            let nodes: BTreeSet<String> =
                f["detected_at"].as_array().unwrap().iter().map(|d| d["node"].as_str().unwrap().to_string()).collect();
            // Physics always acts on a dead agent (its vehicle keeps flying its ghost);
            // a leader's followers act on its death too.
            assert!(nodes.contains("physics"), "{nodes:?}");
            if target == "1" {
                assert!(nodes.contains("agent-8") && nodes.contains("agent-13"), "{nodes:?}");
            }
            if policy == "restart" {
                assert!(f["rejoin_s"].as_f64().unwrap() > 0.0, "{f:#}");
                // The restarted process really ran: its own log exists.
                assert!(out.path().join(format!("logs/agent-{target}.restarted.log")).exists());
            } else {
                assert_eq!(f["rejoin_s"], Value::Null);
            }
        }
    }
}

#[test]
fn a_leader_killed_at_t0_is_survived_under_hold_and_reweight() {
    // Found merging session 8's branches: a hold follower ghosts its leader from the leader's
    // last jet, so a leader killed before its first one left lockstep stuck at tick 0 (90 s
    // watchdog). Since session 9 it ghosts it from the leader's reference jet of tick 0
    // (docs/faults.md "Dead before its first jet"), and the kill goes before the clock.
    let ipc = tempdir();
    let (_b, base) = baseline(ipc.path(), "hex13.toml", "4");
    for policy in ["hold", "reweight"] {
        let out = tempdir();
        let (o, s) = run(ipc.path(), out.path(), "hex13.toml", "4", &["--kill", "1@0", "--policy", policy]);
        assert_survived(&o, &s, &base, ipc.path(), out.path(), 1, policy);
        assert_eq!(s["faults"][0]["target"].as_u64(), Some(1), "{}", s["faults"]);
    }
}

/// The lockstep CSVs of a run, by name.
fn csvs(out: &Path) -> Vec<(&'static str, Vec<u8>)> {
    ["agents.csv", "tracking.csv", "plan.csv", "alpha.csv"]
        .into_iter()
        .map(|n| (n, std::fs::read(out.join(n)).unwrap_or_else(|e| panic!("{n}: {e}"))))
        .collect()
}

/// Runs hex13 for 4 s with `args` twice; asserts both exit 0 without a collision, clean up,
/// and write byte-identical CSVs; returns the first summary and CSVs.
fn twice_the_same_bytes(ipc: &Path, args: &[&str]) -> (Value, Vec<(&'static str, Vec<u8>)>) {
    let mut runs = Vec::new();
    for _ in 0..2 {
        let out = tempdir();
        let (o, s) = run(ipc, out.path(), "hex13.toml", "4", args);
        assert_eq!(code(&o), 0, "{args:?}:\n{}", stderr(&o));
        assert_eq!(s["runtime"]["complete"], true, "{args:?}: {}", s["runtime"]);
        assert_eq!(s["collisions"], 0, "{args:?}: min distance {}", s["min_distance"]);
        assert_clean(ipc, out.path());
        runs.push((s, csvs(out.path())));
    }
    let (b, a) = (runs.pop().unwrap(), runs.pop().unwrap());
    for ((name, x), (_, y)) in a.1.iter().zip(&b.1) {
        assert!(x == y, "{args:?}: {name} differs between two runs of the same command");
    }
    let tick = |s: &Value| s["faults"][0]["injected_tick"].clone();
    assert_eq!(tick(&a.0), 0, "{args:?}: killed before the clock, at tick 0: {}", a.0["faults"]);
    assert_eq!(tick(&b.0), 0);
    a
}

#[test]
fn a_leader_killed_at_t0_is_tick_exact_under_bypass_hold_and_reweight() {
    // Session 9: the kill goes before the clock starts under every policy, so the same
    // command gives the same bytes. Primary leader 1 (followers 8 and 13): under hold and
    // reweight its followers ghost it from its reference jet of tick 0 (it never published);
    // under bypass they subscribe to the plan instead. Session 10 (bypass0): the clock starts
    // once every live node has *applied* the notice, not once it was sent; before, a bypassing
    // follower that opened its plan subscription after the planner's first ticks never
    // received tick 0 and the run stalled there (1 run in 10–100; docs/faults.md "Kills at
    // t = 0"). Bypass also in thread mode, whose bytes are process mode's.
    let ipc = tempdir();
    let mut bypass = None;
    for (policy, mode) in [("bypass", "process"), ("bypass", "thread"), ("hold", "process"), ("reweight", "process")] {
        let args = ["--kill", "1@0", "--policy", policy, "--mode", mode];
        let (s, got) = twice_the_same_bytes(ipc.path(), &args);
        let f = &s["faults"][0];
        assert_eq!((f["target"].as_u64(), f["injected_at"].as_f64()), (Some(1), Some(0.0)), "{f:#}");
        let nodes: BTreeSet<&str> =
            f["detected_at"].as_array().unwrap().iter().filter_map(|d| d["node"].as_str()).collect();
        for n in ["physics", "agent-8", "agent-13"] {
            assert!(nodes.contains(n), "{policy} {mode}: {n} acted on the death at tick 0: {nodes:?}");
        }
        assert!(f["detected_at"].as_array().unwrap().iter().all(|d| d["tick"] == 0), "{f:#}");
        if policy == "bypass" {
            match &bypass {
                None => bypass = Some(got),
                Some(first) => {
                    for ((name, x), (_, y)) in got.iter().zip(first) {
                        assert!(x == y, "bypass: {name} differs between thread and process mode");
                    }
                }
            }
        }
    }
}

#[test]
fn more_kills_at_t0_than_notices_in_flight_all_go_before_the_clock() {
    // Session 10 (bypass0): six agents killed at t = 0 send six notices before `START`, more
    // than the four the outbox lets go beyond what every node applied (`notice::in_flight`
    // of the default buffer of 9). The planner answered notices only after `START`, so the
    // fifth waited for ever and every such run failed ("a kill at tick 0 was not confirmed
    // within 20 s", exit 1). Now every node applies and answers before `START`.
    let ipc = tempdir();
    let kills = ["2@0", "3@0", "4@0", "5@0", "6@0", "8@0"];
    let mut args = Vec::new();
    for k in &kills {
        args.extend(["--kill", k]);
    }
    let (s, _) = twice_the_same_bytes(ipc.path(), &args);
    let faults = s["faults"].as_array().expect("faults");
    let ticks: Vec<(u64, u64)> =
        faults.iter().filter_map(|f| Some((f["target"].as_u64()?, f["injected_tick"].as_u64()?))).collect();
    assert_eq!(ticks, [(2, 0), (3, 0), (4, 0), (5, 0), (6, 0), (8, 0)], "{faults:#?}");
}

#[test]
fn a_restart_or_planner_kill_at_t0_is_tick_exact_and_changes_nothing() {
    // Session 9: a node killed before the clock and restarted (an agent under `restart`, the
    // planner under every policy) starts afresh before tick 0 and nobody is told: the run is
    // bit-identical to the fault-free one (before, 1 run in 4 differed).
    let ipc = tempdir();
    let b = tempdir();
    let (o, _) = run(ipc.path(), b.path(), "hex13.toml", "4", &[]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let base = csvs(b.path());
    for args in [&["--kill", "1@0", "--policy", "restart"][..], &["--kill", "planner@0"][..]] {
        let (s, got) = twice_the_same_bytes(ipc.path(), args);
        for ((name, x), (_, y)) in got.iter().zip(&base) {
            assert!(x == y, "{args:?}: {name} differs from the fault-free run");
        }
        let f = &s["faults"][0];
        assert!(f["restart_ready_s"].as_f64().is_some_and(|x| x > 0.0), "{args:?}: restarted: {f:#}");
        assert_eq!(f["recovered_at"].as_f64(), Some(0.0), "{args:?}: back for tick 0: {f:#}");
        assert!(f["outcome"].as_str().is_some_and(|o| o.contains("before the clock started")), "{f:#}");
    }
}

#[test]
fn a_realtime_leader_dead_before_its_first_jet_under_hold_neither_stalls_nor_flies_to_the_origin() {
    // Session 9: a hold follower of a leader that never published once had no sample to ghost
    // from (realtime: never all inputs present; the ghost code's fallback was a zero jet, an
    // agent flying to the origin, ≈ 10 m from hex13's formation). Now it ghosts the leader
    // from its reference jet: every tick is stepped and no one's desired position jumps.
    let ipc = tempdir();
    let out = tempdir();
    let args = ["--clock", "realtime", "--kill", "1@0", "--policy", "hold"];
    let (o, s) = run(ipc.path(), out.path(), "hex13.toml", "3", &args);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(s["collisions"], 0, "min distance {}", s["min_distance"]);
    let f = &s["faults"][0];
    assert_eq!(f["injected_tick"], 0, "{f:#}");
    let nodes: BTreeSet<&str> =
        f["detected_at"].as_array().unwrap().iter().filter_map(|d| d["node"].as_str()).collect();
    assert!(nodes.contains("agent-8") && nodes.contains("agent-13"), "the followers acted: {nodes:?}");
    let text = std::fs::read_to_string(out.path().join("tracking.csv")).unwrap();
    let errs: Vec<f64> = text.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect();
    assert!(errs.len() as u64 >= s["ticks"].as_u64().unwrap() * 9 / 10, "physics kept up: {} ticks", errs.len());
    let worst = errs.iter().cloned().fold(0.0, f64::max);
    assert!(worst < 0.5, "a desired position jumped (a zero jet is ≈ 10 m off): max tracking error {worst} m");
    assert_clean(ipc.path(), out.path());
}

#[test]
fn hold_keeps_a_dead_primary_leaders_followers_smooth() {
    // Hold continues the dead leader's jet through the prefilter: its followers' tracking
    // error stays at the fault-free level, while reweight moves them (a step in p_des).
    let ipc = tempdir();
    let (_b, base) = baseline(ipc.path(), "hex13.toml", "8");
    let e0 = base["tracking_error"]["max"].as_f64().unwrap();
    let out = tempdir();
    let (o, s) = run(ipc.path(), out.path(), "hex13.toml", "8", &["--kill", "1@4", "--policy", "hold"]);
    assert_survived(&o, &s, &base, ipc.path(), out.path(), 1, "hold");
    let e = s["faults"][0]["tracking_error"]["max"].as_f64().unwrap();
    assert!(e < 10.0 * e0.max(1e-3), "hold must not jerk the followers: {e} m vs {e0} m without the fault");
}

#[test]
fn a_killed_planner_is_restarted_and_lockstep_results_are_unchanged() {
    let ipc = tempdir();
    let (b, base) = baseline(ipc.path(), "hex13.toml", "8");
    let out = tempdir();
    let (o, s) = run(ipc.path(), out.path(), "hex13.toml", "8", &["--kill", "planner@4"]);
    assert_survived(&o, &s, &base, ipc.path(), out.path(), 1, "");
    let f = &s["faults"][0];
    assert_eq!(f["target"], "planner");
    assert!(f["rejoin_s"].as_f64().unwrap() > 0.0);
    // The primary leaders (1–7) acted on the planner's death.
    assert_eq!(f["detected_at"].as_array().unwrap().len(), 7, "{f:#}");
    // The replacement resumed the prefilter from the last α published: every result is
    // identical to the fault-free run.
    for name in ["alpha.csv", "agents.csv", "tracking.csv"] {
        let (x, y) = (std::fs::read(out.path().join(name)).unwrap(), std::fs::read(b.path().join(name)).unwrap());
        assert!(x == y, "{name} differs after a planner restart");
    }
}

#[test]
fn several_agents_killed_at_once_are_all_detected() {
    let ipc = tempdir();
    let (_b, base) = baseline(ipc.path(), "hex13.toml", "8");
    for policy in ["hold", "reweight"] {
        let out = tempdir();
        let (o, s) = run(
            ipc.path(),
            out.path(),
            "hex13.toml",
            "8",
            &["--kill", "random:3@4", "--seed", "5", "--policy", policy],
        );
        assert_survived(&o, &s, &base, ipc.path(), out.path(), 3, policy);
        let targets: BTreeSet<u64> =
            s["faults"].as_array().unwrap().iter().map(|f| f["target"].as_u64().unwrap()).collect();
        assert_eq!(targets.len(), 3, "three distinct agents");
    }
    // Core 7 and boundary leaders 1 and 2 at once, default policy (bypass): follower 8 (on
    // 7, 1, 2) is left without a live leader and composes everything from the plan.
    let out = tempdir();
    let (o, s) = run(ipc.path(), out.path(), "hex13.toml", "8", &["--kill", "7@4", "--kill", "1@4", "--kill", "2@4"]);
    assert_survived(&o, &s, &base, ipc.path(), out.path(), 3, "bypass");
}

#[test]
fn an_interior_leader_killed_by_the_kill_leader_scenario_is_survived() {
    // helix67's three layers: interior leader 9 leads followers 23–31 (scenarios/kill-leader.toml).
    let ipc = tempdir();
    // The baseline is the same file without its [faults] section.
    let text = std::fs::read_to_string(scenario("kill-leader.toml")).unwrap();
    let (a, b) = (text.find("\n[faults]\n").unwrap(), text.find("\n[[agents]]\n").unwrap());
    let dir = tempdir();
    let plain = dir.path().join("no-faults.toml");
    std::fs::write(&plain, format!("{}{}", &text[..a], &text[b..])).unwrap();
    let (_b, base) = baseline(ipc.path(), plain.to_str().unwrap(), "7");
    let out = tempdir();
    let (o, s) = run(ipc.path(), out.path(), "kill-leader.toml", "7", &[]);
    assert_survived(&o, &s, &base, ipc.path(), out.path(), 1, "hold");
    let f = &s["faults"][0];
    assert_eq!(f["target"], 9);
    assert_eq!(f["injected_at"], 5.0);
    let nodes: BTreeSet<String> =
        f["detected_at"].as_array().unwrap().iter().map(|d| d["node"].as_str().unwrap().to_string()).collect();
    let expected: BTreeSet<String> =
        (23..=31).map(|i| format!("agent-{i}")).chain(std::iter::once("physics".to_string())).collect();
    assert_eq!(nodes, expected, "exactly the dead leader's followers and physics act on it");
}

#[test]
fn a_seeded_chaos_run_survives_repeated_random_kills() {
    let ipc = tempdir();
    let (_b, base) = baseline(ipc.path(), "hex13.toml", "12");
    let out = tempdir();
    let (o, s) =
        run(ipc.path(), out.path(), "hex13.toml", "12", &["--chaos", "0.5", "--seed", "11", "--policy", "restart"]);
    let n = s["faults"].as_array().map(|v| v.len()).unwrap_or(0);
    assert!(n >= 2, "the seeded schedule kills repeatedly: {n} faults");
    assert_survived(&o, &s, &base, ipc.path(), out.path(), n, "restart");
    // The same seed draws the same schedule.
    let out2 = tempdir();
    let (o2, s2) =
        run(ipc.path(), out2.path(), "hex13.toml", "12", &["--chaos", "0.5", "--seed", "11", "--policy", "restart"]);
    assert_eq!(code(&o2), 0, "{}", stderr(&o2));
    let sched = |s: &Value| -> Vec<(Value, Value)> {
        s["faults"].as_array().unwrap().iter().map(|f| (f["target"].clone(), f["injected_at"].clone())).collect()
    };
    assert_eq!(sched(&s), sched(&s2));
}

#[test]
fn thread_mode_kills_are_survived_like_process_kills() {
    // Thread mode: the killed node's thread stops at its next wake-up and abandons its
    // iceoryx2 node until the broker's cleanup releases it (iceoryx2 cannot see a thread die:
    // the broker confirms it from the thread's kill switch). Same invariants as with SIGKILL;
    // the fault-free baseline is the process-mode run (lockstep results equal across modes).
    let ipc = tempdir();
    let (_b, base) = baseline(ipc.path(), "hex13.toml", "8");
    let cases: [(&[&str], &str, usize); 4] = [
        (&["--kill", "8@4", "--policy", "hold"], "hold", 1),
        (&["--kill", "1@4", "--policy", "reweight"], "reweight", 1),
        (&["--kill", "1@4", "--kill", "planner@5", "--policy", "restart"], "restart", 2),
        (&["--kill", "random:3@4", "--seed", "5", "--policy", "hold"], "hold", 3),
    ];
    for (args, policy, kills) in cases {
        let out = tempdir();
        let mut a = vec!["--mode", "thread"];
        a.extend_from_slice(args);
        let (o, s) = run(ipc.path(), out.path(), "hex13.toml", "8", &a);
        assert_eq!(s["mode"], "thread");
        assert_survived(&o, &s, &base, ipc.path(), out.path(), kills, policy);
        for f in s["faults"].as_array().unwrap() {
            assert_eq!(f["broker"]["confirmed_by"], "kill switch", "{f:#}");
            assert!(f["broker"]["cleanup_ms"].as_f64().unwrap() > 0.0, "the abandoned node was cleaned: {f:#}");
            if policy == "restart" {
                assert!(f["rejoin_s"].as_f64().unwrap() > 0.0, "restarted thread rejoined: {f:#}");
            }
        }
    }
}

#[test]
fn killing_physics_ends_the_world_cleanly_with_exit_1() {
    let ipc = tempdir();
    for mode in ["process", "thread"] {
        let out = tempdir();
        let (o, s) = run(ipc.path(), out.path(), "hex13.toml", "8", &["--kill", "physics@3", "--mode", mode]);
        assert_eq!(code(&o), 1, "{mode}: {}", stderr(&o));
        assert!(stderr(&o).contains("the world ended"), "{}", stderr(&o));
        assert_eq!(s["faults"][0]["target"], "physics");
        assert_eq!(s["runtime"]["complete"], false);
        assert!(s["ticks"].as_u64().unwrap() < 80);
        assert_clean(ipc.path(), out.path());
    }
}

#[test]
fn bad_fault_options_exit_2_naming_the_field() {
    let ipc = tempdir();
    let out = tempdir();
    for (args, needle) in [
        (vec!["--policy", "pray"], "--policy"),
        (vec!["--kill", "99@1"], "agent 99"),
        (vec!["--kill", "1"], "TARGET@SECONDS"),
        (vec!["--chaos", "0"], "--chaos"),
    ] {
        let sc = scenario("hex13.toml");
        let mut a =
            vec!["run", sc.to_str().unwrap(), "--duration", "1", "--agent", "8", "--out", out.path().to_str().unwrap()];
        a.extend(args.iter().copied());
        let o = swarm::command(ipc.path(), &a).output().unwrap();
        assert_eq!(code(&o), 2, "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{args:?}: {}", stderr(&o));
    }
    // The scenario's [faults] section is validated like any other field.
    let bad = tempdir();
    let text = std::fs::read_to_string(scenario("hex13.toml")).unwrap() + "\n[faults]\npolicy = \"pray\"\n";
    let p = bad.path().join("bad.toml");
    std::fs::write(&p, text).unwrap();
    let o = mlcd_tests::run(&["check", p.to_str().unwrap()]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("faults.policy"), "{}", stderr(&o));
}

#[test]
fn realtime_deaths_are_detected_and_benchmarked() {
    // `mlcd bench faults`: a realtime run with kills (SIGKILL, or the kill switch in thread
    // mode); every fault detected, the latency numbers written (their size is measured, not
    // asserted). The kills fall at duration·i/(kills+1): over 8 s at 2, 4 and 6 s, so the
    // last replacement has 2 s of realtime to start and rejoin (over 4 s, 1 s was too little
    // on a loaded 2-core machine: a process-mode rejoin was missed once).
    let ipc = tempdir();
    let sc = scenario("hex13.toml");
    for mode in ["process", "thread"] {
        let out = tempdir();
        let o = swarm::command(
            ipc.path(),
            &[
                "bench",
                "faults",
                sc.to_str().unwrap(),
                "--duration",
                "8",
                "--kills",
                "3",
                "--mode",
                mode,
                "--out",
                out.path().to_str().unwrap(),
            ],
        )
        .output()
        .unwrap();
        assert_eq!(code(&o), 0, "{mode}: {}", stderr(&o));
        assert!(mlcd_tests::stdout(&o).contains("every affected node acted"));
        let r = json(out.path(), "bench-faults.json");
        assert_eq!(r["mode"], mode);
        assert_eq!(r["kills"], 3);
        assert_eq!(r["undetected"], 0);
        assert_eq!(r["complete"], true);
        assert_eq!(r["collisions"], 0);
        assert!(r["detection_latency_ms"]["count"].as_u64().unwrap() >= 3);
        assert!(r["detection_latency_ms"]["p99"].as_f64().unwrap() > 0.0);
        assert_eq!(r["rejoin_ms"]["count"], 3, "{mode}: every killed agent was restarted and rejoined");
        assert_clean(ipc.path(), &out.path().join("run"));
    }
}
