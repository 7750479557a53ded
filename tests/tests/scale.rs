//! Large teams (issue 13): the generated 250-agent team in process mode (252 node processes),
//! and the limits checked before a run starts.
//!
//! - lockstep, process mode: CSVs and summary byte-identical to `mlcd sim`; the planner rang
//!   the primary leaders once per batch of ≥ 8 ticks and the agents woke for their inputs
//!   under 0.5 times per tick (counts from `runtime.profile`, issue 13's tick cost);
//! - a dead leader of the 250-agent team (real SIGKILL, policy bypass): 0 collisions, every
//!   live agent's agents.csv rows identical to the fault-free run's (`mlcd sim`, which the
//!   lockstep run equals), the death detected at its tick, nothing left behind;
//! - a run that does not fit the open-file limit (`ulimit -n` lowered in a shell) exits 2
//!   before launching anything, naming RLIMIT_NOFILE, the need and `ulimit -n …`.
//!
//! Durations are short (a few simulated seconds) to keep these cheap on 2 cores; waits are
//! deadlock guards, never timing assertions.

use mlcd_tests::swarm::{self, entries, shm_files};
use mlcd_tests::{agent_rows as rows, code, json, run, stderr, tempdir, without_timing};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

const GUARD: Duration = Duration::from_secs(600);

fn gen250() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/gen250.toml").to_str().unwrap().to_string()
}

fn file(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

/// `mlcd sim gen250 --duration D --log-hz 10` (the fault-free reference).
fn sim(out: &Path, duration: &str) {
    let sc = gen250();
    let o = run(&outputs(vec!["sim", &sc], duration, out));
    assert_eq!(code(&o), 0, "{}", stderr(&o));
}

/// `cmd` followed by what the reference and the runs share: the duration, 10 Hz logs into
/// `out`, no figures, no MCAP.
fn outputs<'a>(mut cmd: Vec<&'a str>, duration: &'a str, out: &'a Path) -> Vec<&'a str> {
    let out = out.to_str().expect("a UTF-8 temporary directory");
    cmd.extend_from_slice(&["--duration", duration, "--log-hz", "10", "--out", out, "--no-figures", "--no-mcap"]);
    cmd
}

fn run250(ipc: &Path, out: &Path, duration: &str, extra: &[&str]) -> Value {
    let sc = gen250();
    let mut args = outputs(vec!["run", &sc, "--mode", "process"], duration, out);
    args.extend_from_slice(extra);
    let o = swarm::run_guarded(ipc, &args, GUARD);
    assert_eq!(code(&o), 0, "mlcd run gen250 {extra:?} failed:\n{}", stderr(&o));
    json(out, "summary.json")
}

fn assert_nothing_left(ipc: &Path, out: &Path) {
    let id = swarm::run_id(out);
    assert!(!id.is_empty());
    assert_eq!(entries(ipc), Vec::<String>::new(), "namespace files left");
    assert_eq!(shm_files(&id), Vec::<PathBuf>::new(), "shared memory of run {id} left in /dev/shm");
    swarm::assert_no_orphans(&id);
}

/// The planner's batches (issue 13, tick cost), from counts, not times: it rang the primary
/// leaders once per batch of at least `runtime.lockstep_batch` ticks (16 at once, then 8 or
/// more, the last one whatever is left), and the agents of every layer woke for their inputs
/// (rings, not the control listener or the safety interval) well under once per tick.
fn assert_batched(s: &Value) {
    let rt = &s["runtime"];
    assert_eq!(rt["lockstep_batch"], 8);
    let ticks = s["ticks"].as_u64().unwrap();
    let planner = &rt["profile"]["planner"];
    let batches = planner["batches"].as_u64().unwrap();
    assert!(planner["min_batch"].as_u64().unwrap() >= 8, "{planner}");
    assert!(batches <= 1 + (ticks - 16).div_ceil(8), "{batches} batches for {ticks} ticks: {planner}");
    let mut layers = 0;
    for (name, p) in rt["profile"].as_object().unwrap() {
        if !name.starts_with("agents_layer_") {
            continue;
        }
        layers += 1;
        let (n, t) = (p["nodes"].as_u64().unwrap(), p["ticks"].as_u64().unwrap());
        assert_eq!(t, ticks, "{name}: {p}");
        let input = p["wakeups"].as_u64().unwrap() - p["timer_wakeups"].as_u64().unwrap();
        let per_tick = input as f64 / (n * t) as f64;
        assert!(per_tick < 0.5, "{name}: {per_tick} input wake-ups per agent tick (batch 8): {p}");
    }
    assert!(layers >= 4, "{}", rt["profile"]);
}

#[test]
fn the_250_agent_team_in_process_mode_equals_the_reference_simulation() {
    let (ipc, reference, out) = (tempdir(), tempdir(), tempdir());
    sim(reference.path(), "3");
    let s = run250(ipc.path(), out.path(), "3", &[]);
    assert_eq!(s["agents"], 250);
    assert_eq!(s["mode"], "process");
    assert_eq!(s["clock"], "lockstep");
    assert_eq!(s["ticks"], 30);
    assert_eq!(s["runtime"]["complete"], true);
    assert_eq!(s["processes"], 252, "planner + physics + 250 agent processes");
    // No scripted fault: the planner may run 16 ticks ahead and the agents batch the ticks
    // they find ready (issue 13, tick cost); the bytes are still the simulation's.
    assert_eq!(s["runtime"]["lockstep_window"], 16);
    assert_batched(&s);
    for name in ["alpha.csv", "plan.csv", "tracking.csv", "agents.csv"] {
        let want = file(reference.path(), name);
        assert!(!want.is_empty());
        assert!(file(out.path(), name) == want, "{name}: the 250-agent process run differs from mlcd sim");
    }
    assert_eq!(without_timing(s), without_timing(json(reference.path(), "summary.json")));
    assert_nothing_left(ipc.path(), out.path());
}

#[test]
fn a_dead_leader_of_the_250_agent_team_is_bypassed_exactly() {
    // Agent 10 is an interior leader of layer 2 (gen250.toml): its followers compose its jet.
    let (ipc, reference, out) = (tempdir(), tempdir(), tempdir());
    sim(reference.path(), "10");
    let s = run250(ipc.path(), out.path(), "10", &["--kill", "10@2"]);
    assert_eq!(s["runtime"]["fault_policy"], "bypass");
    assert_eq!(s["runtime"]["lockstep_window"], 2, "a scripted kill keeps the exact harness's window");
    assert_eq!(s["runtime"]["lockstep_batch"], 1, "and publishes every tick as soon as it may");
    assert_eq!(s["collisions"], 0, "min distance {}", s["min_distance"]);
    let faults = s["faults"].as_array().expect("faults");
    assert_eq!(faults.len(), 1, "{faults:#?}");
    let f = &faults[0];
    assert_eq!((f["target"].as_u64(), f["kind"].as_str()), (Some(10), Some("kill")), "{f:#}");
    assert_eq!(f["injected_tick"], 20, "{f:#}");
    assert!(!f["downstream"].as_array().expect("downstream").is_empty(), "agent 10 leads someone: {f:#}");
    for d in f["detected_at"].as_array().expect("detections") {
        assert_eq!(d["tick"], 20, "every node switches at the kill's tick: {d}");
    }
    let (now, base) = (rows(out.path()), rows(reference.path()));
    assert_eq!(now.len(), 250);
    for (id, r) in &now {
        if *id == 10 {
            assert_ne!(r, &base[id], "the dead agent's vehicle leaves its slot");
            continue;
        }
        assert_eq!(r, &base[id], "live agent {id} differs from the fault-free run");
    }
    assert_nothing_left(ipc.path(), out.path());
}

/// `sh -c 'ulimit -n LIMIT; exec mlcd ARGS…'`: the limit is lowered for mlcd alone.
fn under_ulimit(ipc: &Path, limit: u32, args: &[&str]) -> std::process::Output {
    Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -n {limit} && exec \"$0\" \"$@\""))
        .arg(mlcd_tests::mlcd())
        .args(args)
        .env("MLCD_IPC_DIR", ipc)
        .output()
        .expect("sh runs")
}

#[test]
fn a_run_beyond_the_open_file_limit_exits_2_before_launching() {
    let (ipc, dir) = (tempdir(), tempdir());
    let out = dir.path().join("out");
    let sc = gen250();
    // Process mode: physics and the broker need ≈ 2000 descriptors for 250 agents.
    let o = under_ulimit(ipc.path(), 256, &["run", &sc, "--duration", "1", "--out", out.to_str().unwrap()]);
    let e = stderr(&o);
    assert_eq!(code(&o), 2, "{e}");
    assert!(e.contains("RLIMIT_NOFILE") && e.contains("256") && e.contains("ulimit -n 2048"), "{e}");
    assert!(e.contains("250 agents in process mode"), "{e}");
    assert!(!e.contains("panicked") && !e.contains("PerProcessFileHandleLimitReached"), "{e}");
    assert!(!out.exists(), "nothing written for a refused run");
    assert_eq!(entries(ipc.path()), Vec::<String>::new(), "nothing launched");
    // Thread mode: the one process needs ≈ 200 descriptors whatever N (in-process doorbells,
    // session 9), so 128 is refused ...
    let o = under_ulimit(
        ipc.path(),
        128,
        &["run", &sc, "--mode", "thread", "--duration", "1", "--out", out.to_str().unwrap()],
    );
    let e = stderr(&o);
    assert_eq!(code(&o), 2, "{e}");
    assert!(e.contains("thread mode") && e.contains("ulimit -n 1024") && e.contains("--mode process"), "{e}");
    assert!(!out.exists());
    // ... and the same 250 agents fly under 512, where process mode needs ≈ 2 000 (before the
    // doorbells thread mode needed ≈ 1 000 too).
    let o = under_ulimit(
        ipc.path(),
        512,
        &["run", &sc, "--mode", "thread", "--duration", "1", "--no-figures", "--out", out.to_str().unwrap()],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_nothing_left(ipc.path(), &out);
    std::fs::remove_dir_all(&out).expect("remove the thread run's output");
    // A small team fits the same lowered limit and flies.
    let hex13 = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/hex13.toml");
    let o = under_ulimit(
        ipc.path(),
        1024,
        &["run", hex13.to_str().unwrap(), "--duration", "2", "--out", out.to_str().unwrap(), "--no-figures"],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_nothing_left(ipc.path(), &out);
}

#[test]
fn bench_scale_writes_its_table_json_and_figure_and_rejects_bad_sizes() {
    let out = tempdir();
    let o = run(&["bench", "scale", "--agents", "5", "--out", out.path().to_str().unwrap()]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("--agents"), "{}", stderr(&o));
    let o =
        run(&["bench", "scale", "--agents", "13", "--modes", "process,fibre", "--out", out.path().to_str().unwrap()]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("--modes") && stderr(&o).contains("fibre"), "{}", stderr(&o));
    // Both modes by default (session 9: thread mode's rows were measured by hand before).
    let o = run(&[
        "bench",
        "scale",
        "--agents",
        "20,40",
        "--duration",
        "2",
        "--realtime-duration",
        "2",
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let r = json(out.path(), "bench-scale.json");
    assert_eq!(r["modes"], serde_json::json!(["process", "thread"]));
    let rows = r["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 2);
    for (row, n) in rows.iter().zip([20, 40]) {
        assert_eq!(row["agents"], n);
        assert!(row["sim"]["wall_s"].as_f64().unwrap() > 0.0, "{row:#}");
        for mode in ["process", "thread"] {
            let m = &row[mode];
            assert_eq!(m["lockstep"]["exit"], 0, "{mode}: {m:#}");
            assert_eq!(m["csv_identical"], true, "{mode}: {m:#}");
            assert!(m["lockstep"]["wall_s"].as_f64().unwrap() > 0.0, "{mode}: {m:#}");
            assert!(m["startup_s"].as_f64().unwrap() > 0.0, "{mode}: {m:#}");
            // The lockstep run's tick cost from its profile (issue 13): batched, counted.
            assert_eq!(m["lockstep_batch"], 8, "{mode}: {m:#}");
            let wakeups = m["lockstep_wakeups_per_agent_tick"].as_f64().unwrap();
            let timers = m["lockstep_timer_wakeups_per_agent_tick"].as_f64().unwrap();
            assert!(wakeups > 0.0 && (0.0..=wakeups).contains(&timers), "{mode}: {m:#}");
            assert!(m["lockstep_agent_cpu_us_per_tick"].as_f64().unwrap() > 0.0, "{mode}: {m:#}");
            assert!(m["fds_max"].as_u64().unwrap() >= 3, "{mode}: {m:#}");
            assert!(m["rss_mib_max"].as_f64().unwrap() > 1.0, "{mode}: {m:#}");
            // Realtime: 2 s at the scenario's rate, every tick's end-to-end sample counted.
            assert_eq!(m["realtime"]["exit"], 0, "{mode}: {m:#}");
            assert!(m["e2e_samples"].as_u64().unwrap() > 0, "{mode}: {m:#}");
            let (p50, p99) = (m["e2e_p50_ms"].as_f64().unwrap(), m["e2e_p99_ms"].as_f64().unwrap());
            assert!(0.0 < p50 && p50 <= p99, "{mode}: {m:#}");
            assert!(m["stale_inputs"].as_u64().is_some(), "{mode}: {m:#}");
            assert!(m["realtime_cpu_ms_per_tick"].as_f64().unwrap() > 0.0, "{mode}: {m:#}");
            assert!(m["realtime_agent_cpu_us_per_tick"].as_f64().unwrap() > 0.0, "{mode}: {m:#}");
        }
        let (p, t) = (&row["process"], &row["thread"]);
        // A node inherits no descriptor of the broker (issue 13): what it holds is its own.
        assert!(p["fds_per_node"].as_u64().unwrap() >= 3, "{p:#}");
        assert!(p["rss_mib_per_node"].as_f64().unwrap() > 1.0, "{p:#}");
        assert!(p["before_launch_s"].as_f64().is_some() && p.get("realtime_fds_max").is_none(), "{p:#}");
        // Thread mode: one process holds every node's ports, but its wake-ups are in-process
        // doorbells (session 9), so its descriptors stay under `limits.rs`'s constant 200
        // whatever N; its nodes have no descriptors or RSS of their own.
        // (The 2 s realtime run is sampled throughout; a lockstep run this small is over in
        // a few samples.)
        let fds = t["realtime_fds_max"].as_u64().unwrap();
        assert!(fds > 3 && fds < 200, "{row:#}");
        assert!(t["fds_per_node"].is_null() && t["rss_mib_per_node"].is_null(), "{t:#}");
        assert!(t["realtime_rss_mib_max"].as_f64().unwrap() > 1.0, "{t:#}");
    }
    let svg = std::fs::read_to_string(out.path().join("bench-scale.svg")).expect("bench-scale.svg");
    assert!(svg.contains("<svg") && svg.contains("descriptors, largest process, thread"), "{svg}");
    assert!(svg.contains("lockstep run wall (s), process"), "{svg}");
    let table = mlcd_tests::stdout(&o);
    assert!(table.contains("fd/node") && table.contains("wake-ups per agent tick"), "{table}");
    let mode_of = |l: &str| l.split_whitespace().nth(2).map(str::to_string);
    assert_eq!(table.lines().filter(|l| mode_of(l).as_deref() == Some("thread")).count(), 2, "{table}");
    assert_eq!(table.lines().filter(|l| mode_of(l).as_deref() == Some("process")).count(), 2, "{table}");
    // One mode only: the other is absent from every row.
    let one = out.path().join("one");
    let o = run(&[
        "bench",
        "scale",
        "--agents",
        "13",
        "--modes",
        "thread",
        "--duration",
        "1",
        "--realtime-duration",
        "0",
        "--out",
        one.to_str().unwrap(),
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let r = json(&one, "bench-scale.json");
    let row = &r["rows"][0];
    assert!(row.get("process").is_none() && row["thread"]["csv_identical"] == true, "{row:#}");
    assert!(row["thread"]["realtime"]["exit"].is_null(), "{row:#}");
    assert_eq!(row["loadavg"].as_array().map(Vec::len), Some(2), "{row:#}");
    // --append: one size per run (one per hold of the machine lock), the rows add up.
    let more = |n: &str, d: &str| {
        let a = ["bench", "scale", "--agents", n, "--modes", "thread", "--duration", d, "--realtime-duration", "0"];
        run(&[&a[..], &["--append", "--out", one.to_str().unwrap()]].concat())
    };
    let o = more("14", "1");
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let r = json(&one, "bench-scale.json");
    let sizes: Vec<u64> = r["rows"].as_array().unwrap().iter().map(|r| r["agents"].as_u64().unwrap()).collect();
    assert_eq!(sizes, [13, 14], "{r:#}");
    assert!(mlcd_tests::stdout(&o).contains("every row of"), "{}", mlcd_tests::stdout(&o));
    let o = more("15", "2");
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("--duration 1") && stderr(&o).contains("bench-scale.json"), "{}", stderr(&o));
}

/// The default namespace root (no `MLCD_IPC_DIR`) is on tmpfs (issue 13: iceoryx2 `fsync`s
/// every file it creates there), every node process is started (by the broker's spawner
/// threads) and lives through the run, and the run leaves nothing in `/dev/shm/mlcd-ipc`.
#[test]
fn without_mlcd_ipc_dir_the_namespace_lives_on_tmpfs_and_is_removed() {
    let dir = tempdir();
    let out = dir.path().join("out");
    let hex13 = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/hex13.toml");
    let args = [
        "run",
        hex13.to_str().unwrap(),
        "--clock",
        "realtime",
        "--duration",
        "3",
        "--no-figures",
        "--no-mcap",
        "--out",
        out.to_str().unwrap(),
    ];
    let child = swarm::command(dir.path(), &args)
        .env_remove("MLCD_IPC_DIR")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("mlcd starts");
    let mut specs = Vec::new();
    swarm::wait_until(Duration::from_secs(120), "the run's 15 node processes", || {
        let kids: Vec<Vec<String>> = swarm::descendants_of(child.id())
            .into_iter()
            .map(swarm::cmdline)
            .filter(|c| c.iter().any(|a| a == "node"))
            .collect();
        specs = kids.iter().filter_map(|c| c.iter().position(|a| a == "--spec").map(|i| c[i + 1].clone())).collect();
        specs.len() == 15
    });
    assert!(specs.iter().all(|s| s.starts_with("/dev/shm/mlcd-ipc/")), "node specs not on tmpfs: {specs:?}");
    let o = child.wait_with_output().expect("mlcd ends");
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = json(&out, "summary.json");
    assert_eq!(s["runtime"]["complete"], true);
    assert_eq!(s["processes"], 15, "planner + physics + 13 agent processes");
    let id = swarm::run_id(&out);
    assert!(!id.is_empty());
    let left: Vec<String> =
        entries(Path::new("/dev/shm/mlcd-ipc")).into_iter().filter(|e| e.starts_with(&id)).collect();
    assert_eq!(left, Vec::<String>::new(), "namespace files of run {id} left in /dev/shm/mlcd-ipc");
    assert_eq!(shm_files(&id), Vec::<PathBuf>::new(), "shared memory of run {id} left in /dev/shm");
    swarm::assert_no_orphans(&id);
}
