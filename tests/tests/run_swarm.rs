//! `mlcd run`: the distributed swarm with real processes and real iceoryx2.
//!
//! Every test runs in a namespace directory of its own (`MLCD_IPC_DIR`), so the leftover
//! checks see only its own runs. No test bounds wall time; waits are deadlock guards.

use mlcd_tests::swarm::{self, children_of, cmdline, entries, shm_files, wait_until};
use mlcd_tests::{code, json, rt, run, stderr, tempdir, without_timing};
use serde_json::Value;
use std::collections::BTreeSet;
use std::path::Path;
use std::time::Duration;

const GUARD: Duration = Duration::from_secs(300);

fn run_swarm(ipc: &Path, out: &Path, extra: &[&str]) -> Value {
    let mut args = vec!["run", "--out", out.to_str().unwrap(), "--no-figures"];
    args.extend_from_slice(extra);
    let o = swarm::command(ipc, &args).output().expect("mlcd runs");
    assert_eq!(code(&o), 0, "mlcd run {extra:?} failed:\n{}", stderr(&o));
    json(out, "summary.json")
}

fn file(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

fn assert_nothing_left(ipc: &Path, run_ids: &[&str]) {
    assert_eq!(entries(ipc), Vec::<String>::new(), "namespace files left in {}", ipc.display());
    for id in run_ids {
        assert!(!id.is_empty());
        assert_eq!(shm_files(id), Vec::<std::path::PathBuf>::new(), "shared memory of run {id} left in /dev/shm");
    }
}

#[test]
fn lockstep_process_and_thread_runs_equal_the_reference_simulation() {
    let ipc = tempdir();
    let (sim, pro, thr) = (tempdir(), tempdir(), tempdir());
    let o = run(&["sim", "--duration", "3", "--out", sim.path().to_str().unwrap(), "--no-figures"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s_pro = run_swarm(ipc.path(), pro.path(), &["--duration", "3", "--mode", "process"]);
    let s_thr = run_swarm(ipc.path(), thr.path(), &["--duration", "3", "--mode", "thread"]);
    assert_eq!(s_pro["mode"], "process");
    assert_eq!(s_thr["mode"], "thread");
    assert_eq!(s_pro["clock"], "lockstep");
    assert_eq!(s_pro["ticks"], 30);
    assert_eq!(s_pro["runtime"]["complete"], true);
    for name in ["alpha.csv", "plan.csv", "tracking.csv", "agents.csv"] {
        let reference = file(sim.path(), name);
        assert!(!reference.is_empty());
        assert!(file(pro.path(), name) == reference, "{name}: process mode differs from mlcd sim");
        assert!(file(thr.path(), name) == reference, "{name}: thread mode differs from mlcd sim");
    }
    let reference = without_timing(json(sim.path(), "summary.json"));
    assert_eq!(without_timing(s_pro.clone()), reference, "process-mode summary differs from mlcd sim");
    assert_eq!(without_timing(s_thr.clone()), reference, "thread-mode summary differs from mlcd sim");
    // Latency was measured for every tick but the first, per layer and end to end.
    for s in [&s_pro, &s_thr] {
        assert_eq!(s["latency_us"]["end_to_end"]["count"], 29);
        for layer in ["1", "2", "3"] {
            let l = &s["latency_us"]["layers"][layer];
            assert_eq!(l["count"], 29, "layer {layer}: {l}");
            assert!(l["p50"].as_f64().unwrap() > 0.0 && l["p50"].as_f64() <= l["max"].as_f64());
        }
        // Every node wakes once per tick (or less: lockstep may bring several ticks at once),
        // not once per input — interior leaders have three wakers, physics 54 (the barriers).
        for (group, p) in s["runtime"]["profile"].as_object().unwrap() {
            let w = p["wakeups_per_tick_per_node"].as_f64().unwrap();
            assert!(w <= 1.2, "{group} wakes {w} times per tick");
        }
    }
    let (a, b) = (swarm::run_id(pro.path()), swarm::run_id(thr.path()));
    assert_ne!(a, b);
    assert_nothing_left(ipc.path(), &[&a, &b]);
}

#[test]
fn process_mode_spawns_one_os_process_per_node_and_follower_inputs_are_only_its_leaders() {
    let (sc, f) = mlcd_common::load::load(None).unwrap();
    let n = f.len();
    let ipc = tempdir();
    let out = tempdir();
    // Realtime at 10 Hz keeps the swarm alive for 3 s after it is ready: time to look at it.
    let child = swarm::spawn(
        ipc.path(),
        &[
            "run",
            "--mode",
            "process",
            "--clock",
            "realtime",
            "--duration",
            "3",
            "--out",
            out.path().to_str().unwrap(),
            "--no-figures",
        ],
    );
    let broker = child.id();
    wait_until(GUARD, "services.json (every node ready)", || out.path().join("services.json").exists());
    let services = json(out.path(), "services.json");
    let claimed: BTreeSet<u32> =
        services["pids"].as_array().unwrap().iter().map(|p| p["pid"].as_u64().unwrap() as u32).collect();
    assert_eq!(claimed.len(), n + 2, "one process per agent plus planner and physics");
    // The kernel agrees: these are live children of the run's launcher, the broker's child
    // (issue 13), each named as `mlcd node …` would be.
    let launcher = services["launcher_pid"].as_u64().expect("the launcher's pid") as u32;
    assert!(children_of(broker).contains(&launcher), "the launcher {launcher} is not a child of the broker");
    let children: BTreeSet<u32> = children_of(launcher).into_iter().collect();
    assert!(
        claimed.is_subset(&children),
        "claimed pids that are not children of the launcher: {:?}",
        claimed.difference(&children)
    );
    let mut kinds = BTreeSet::new();
    for p in services["pids"].as_array().unwrap() {
        let pid = p["pid"].as_u64().unwrap() as u32;
        let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
        let name = p["node"].as_str().unwrap();
        assert_eq!(comm.trim_end(), &name[..name.len().min(15)], "the process of {name} is named after it");
        let cmd = cmdline(pid);
        let pos = cmd.iter().position(|a| a == "node").unwrap_or_else(|| panic!("{p}: not an mlcd node: {cmd:?}"));
        kinds.insert(cmd[pos + 3..].join(" "));
    }
    let mut expected: BTreeSet<String> = f.ids.iter().map(|id| format!("agent {id}")).collect();
    expected.insert("planner".into());
    expected.insert("physics".into());
    assert_eq!(kinds, expected);

    // The service graph as iceoryx2 reports it (subscriber ports are named after their node).
    let graph = &services["graph"]["desired"];
    for i in 0..n {
        let me = format!("agent-{}", f.ids[i]);
        let mut inputs = BTreeSet::new();
        for j in 0..n {
            let subs = graph[f.ids[j].to_string()]["subscribers"].as_array().unwrap();
            if subs.iter().any(|s| s == me.as_str()) {
                inputs.insert(f.ids[j]);
            }
        }
        let leaders: BTreeSet<u32> = f.rows[i].leaders.iter().map(|&j| f.ids[j]).collect();
        assert_eq!(inputs, leaders, "{me} subscribes to exactly its leaders");
    }
    for j in 0..n {
        let svc = &graph[f.ids[j].to_string()];
        assert_eq!(svc["publishers"], 1);
        assert!(svc["subscribers"].as_array().unwrap().iter().any(|s| s == "physics"), "physics reads every agent");
    }
    let plan_subs: BTreeSet<String> = services["graph"]["plan"]["subscribers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap().to_string())
        .collect();
    let mut expected: BTreeSet<String> = f.primary.iter().map(|&p| format!("agent-{}", f.ids[p])).collect();
    expected.insert("broker".into());
    assert_eq!(plan_subs, expected, "only primary leaders (and the recorder) read the planner");

    let o = child.wait_with_output().unwrap();
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = json(out.path(), "summary.json");
    assert_eq!(s["processes"], n + 2);
    assert_eq!(s["clock"], "realtime");
    assert_eq!(s["ticks"], (3.0 * sc.planner.rate_hz) as u64);
    for pid in &claimed {
        assert!(!swarm::alive(*pid), "node process {pid} outlived the run");
    }
    assert_nothing_left(ipc.path(), &[&swarm::run_id(out.path())]);
}

#[test]
fn two_concurrent_runs_do_not_interfere() {
    let ipc = tempdir();
    let (a, b) = (tempdir(), tempdir());
    let args = |d: &Path| -> Vec<String> {
        ["run", "--mode", "process", "--duration", "4", "--no-figures", "--out", d.to_str().unwrap()]
            .iter()
            .map(|s| s.to_string())
            .collect()
    };
    let (aa, ba) = (args(a.path()), args(b.path()));
    let ra: Vec<&str> = aa.iter().map(String::as_str).collect();
    let rb: Vec<&str> = ba.iter().map(String::as_str).collect();
    let ca = swarm::spawn(ipc.path(), &ra);
    let cb = swarm::spawn(ipc.path(), &rb);
    let (oa, ob) = (ca.wait_with_output().unwrap(), cb.wait_with_output().unwrap());
    assert_eq!(code(&oa), 0, "{}", stderr(&oa));
    assert_eq!(code(&ob), 0, "{}", stderr(&ob));
    for name in ["alpha.csv", "agents.csv", "tracking.csv"] {
        assert!(file(a.path(), name) == file(b.path(), name), "{name} differs between the two concurrent runs");
    }
    let (ia, ib) = (swarm::run_id(a.path()), swarm::run_id(b.path()));
    assert_ne!(ia, ib, "each run has a namespace of its own");
    assert_eq!(json(a.path(), "summary.json")["ticks"], 40);
    assert_nothing_left(ipc.path(), &[&ia, &ib]);
}

#[test]
fn realtime_thread_run_with_probe_reports_the_raw_hop_next_to_the_swarm_hops() {
    let ipc = tempdir();
    let out = tempdir();
    let s =
        run_swarm(ipc.path(), out.path(), &["--duration", "3", "--mode", "thread", "--clock", "realtime", "--probe"]);
    assert_eq!(s["clock"], "realtime");
    assert_eq!(s["processes"], 1, "thread mode runs every node inside the broker");
    assert_eq!(s["ticks"], 30);
    assert_eq!(s["runtime"]["complete"], true);
    let raw = &s["latency_us"]["raw_hop"];
    let n = raw["count"].as_u64().unwrap_or(0);
    assert!(n > 0 && n <= 30, "one probe sample per planner tick at most: {raw}");
    assert!(raw["p50"].as_f64().unwrap() > 0.0 && raw["p50"].as_f64() <= raw["max"].as_f64());
    for layer in ["1", "2", "3"] {
        assert!(s["latency_us"]["hop"][layer]["count"].as_u64().unwrap() > 0, "hop of layer {layer}");
    }
    // The probe is a node of the run like the others: it opened the plan topic.
    let plan_subs = json(out.path(), "services.json")["graph"]["plan"]["subscribers"].clone();
    assert!(plan_subs.as_array().unwrap().iter().any(|v| v == "probe"), "{plan_subs}");
    assert_nothing_left(ipc.path(), &[&swarm::run_id(out.path())]);
}

#[test]
fn rt_order_chain_runs_every_stage_at_its_own_fifo_priority() {
    let ipc = tempdir();
    let (chain, flat) = (tempdir(), tempdir());
    let args = |order: &'static str| ["--duration", "1", "--rt-priority", "10", "--rt-order", order];
    let probe = swarm::command(ipc.path(), &["run", "--out", chain.path().to_str().unwrap(), "--no-figures"])
        .args(args("chain"))
        .output()
        .expect("mlcd runs");
    if !rt::fifo_allowed() {
        // Denied on this machine (checked by the test itself, not inferred from mlcd): mlcd
        // must refuse clearly, before creating anything.
        rt::assert_refused(&probe, 10);
        assert!(!chain.path().join("summary.json").exists(), "a refused run writes no summary");
        assert_nothing_left(ipc.path(), &[]);
        return;
    }
    assert_eq!(code(&probe), 0, "SCHED_FIFO is allowed here, so mlcd must run: {}", stderr(&probe));
    let s = json(chain.path(), "summary.json");
    assert_eq!(s["runtime"]["rt"], serde_json::json!({ "base": 10, "order": "chain" }));
    let prio = |s: &Value, group: &str| s["runtime"]["profile"][group]["fifo_priority"].clone();
    // Each node set its own priority: planner 10, layer k 10 + k, physics 10 + 3 + 1.
    for (group, p) in
        [("planner", 10), ("agents_layer_1", 11), ("agents_layer_2", 12), ("agents_layer_3", 13), ("physics", 14)]
    {
        assert_eq!(prio(&s, group), serde_json::json!([p]), "{group}");
    }
    let s = run_swarm(ipc.path(), flat.path(), &args("flat"));
    for group in ["planner", "agents_layer_1", "agents_layer_3", "physics"] {
        assert_eq!(prio(&s, group), serde_json::json!([10]), "{group}");
    }
    // Scheduling changes no result.
    assert_eq!(file(chain.path(), "agents.csv"), file(flat.path(), "agents.csv"));
    assert_nothing_left(ipc.path(), &[]);
}

#[test]
fn rt_priority_without_the_right_to_sched_fifo_is_refused_naming_the_flag() {
    // Exercises the denied path on any machine: as root, run mlcd as `nobody` (no
    // CAP_SYS_NICE; RLIMIT_RTPRIO decides); otherwise as ourselves. Whatever that user may
    // do, mlcd must agree with it: run at the priority when SCHED_FIFO is granted, refuse
    // clearly when not.
    use std::os::unix::fs::PermissionsExt;
    use std::os::unix::process::CommandExt;
    let ipc = tempdir();
    let out = tempdir();
    for d in [ipc.path(), out.path()] {
        std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o777)).expect("chmod");
    }
    let root = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("Uid:")).map(|l| l.split_whitespace().nth(1) == Some("0")))
        .unwrap_or(false);
    // `nobody` must be able to reach the binary: the checkout may sit in a directory only
    // root can enter (a CI clone under a 0700 temporary directory), so run a copy of it.
    let bin = tempdir();
    let exe = if root {
        std::fs::set_permissions(bin.path(), std::fs::Permissions::from_mode(0o755)).expect("chmod");
        let exe = bin.path().join("mlcd");
        std::fs::copy(mlcd_tests::mlcd(), &exe).expect("copy the mlcd binary");
        std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        exe
    } else {
        mlcd_tests::mlcd()
    };
    let mut cmd = std::process::Command::new(exe);
    cmd.env("MLCD_IPC_DIR", ipc.path());
    cmd.args(["run", "--out", out.path().to_str().unwrap(), "--no-figures"]);
    cmd.args(["--duration", "0.5", "--mode", "thread", "--rt-priority", "10"]);
    let allowed = if root {
        const NOBODY: u32 = 65534;
        cmd.uid(NOBODY).gid(NOBODY);
        // What `nobody` may do: its RLIMIT_RTPRIO (inherited from us) must allow priority 10.
        let limit = std::fs::read_to_string("/proc/self/limits")
            .ok()
            .and_then(|s| {
                s.lines().find(|l| l.starts_with("Max realtime priority")).and_then(|l| {
                    l.split_whitespace()
                        .nth(3)
                        .map(|v| if v == "unlimited" { u64::MAX } else { v.parse().unwrap_or(0) })
                })
            })
            .unwrap_or(0);
        limit >= 10
    } else {
        rt::fifo_allowed()
    };
    let o = cmd.output().expect("mlcd runs");
    if allowed {
        assert_eq!(code(&o), 0, "SCHED_FIFO is allowed for this user, so mlcd must run: {}", stderr(&o));
        let s = json(out.path(), "summary.json");
        assert_eq!(s["runtime"]["rt"]["base"], 10);
    } else {
        rt::assert_refused(&o, 10);
        assert!(!out.path().join("summary.json").exists(), "a refused run writes no summary");
    }
    assert_nothing_left(ipc.path(), &[]);
}

#[test]
fn bench_latency_measures_the_raw_hop_and_every_swarm_configuration() {
    // `mlcd bench latency`: the raw iceoryx2 hop (event and polling) and realtime swarms in
    // process and thread mode, event-driven and polling. Sizes are measured, not asserted;
    // that every row is there and counted is.
    let ipc = tempdir();
    let out = tempdir();
    let sc = concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/hex13.toml");
    let o = swarm::command(
        ipc.path(),
        &["bench", "latency", sc, "--duration", "2", "--samples", "100", "--out", out.path().to_str().unwrap()],
    )
    .output()
    .expect("mlcd runs");
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let table = mlcd_tests::stdout(&o);
    assert!(table.contains("per-hop p50 / raw hop p50"), "{table}");
    let r = json(out.path(), "bench-latency.json");
    let layers = r["layers"].as_u64().unwrap();
    assert!(layers >= 2);
    let raw = r["raw_hop"].as_array().unwrap();
    assert_eq!(raw.len(), 2, "event-driven and polling");
    for h in raw {
        assert_eq!(h["one_way_us"]["count"], 100, "{h}");
    }
    let labels: BTreeSet<&str> = r["swarm"].as_array().unwrap().iter().map(|s| s["label"].as_str().unwrap()).collect();
    assert_eq!(labels, ["process-event", "process-poll", "thread-event", "thread-poll"].into());
    for s in r["swarm"].as_array().unwrap() {
        let lat = &s["latency_us"];
        // Realtime for 2 s: how many ticks arrive depends on the machine (15 polling threads on
        // 2 cores drop some); what must hold is that every configuration measured them.
        assert!(lat["end_to_end"]["count"].as_u64().unwrap() >= 20, "{}: {lat}", s["label"]);
        assert!(lat["raw_hop"]["count"].as_u64().unwrap() >= 20, "{}: the in-run probe ran", s["label"]);
        for l in 1..=layers {
            let ratio = s["hop_p50_over_raw_p50"][l.to_string()].as_f64();
            assert!(ratio.is_some_and(|x| x > 0.0), "{} layer {l}: {ratio:?}", s["label"]);
        }
    }
    assert_nothing_left(ipc.path(), &[]);
}
