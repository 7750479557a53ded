//! The exact fault harness (issue 10, items 4 and 5): a SIGKILLed broker leaves nothing —
//! its sentinel removes the run's namespace, kills what is left, removes the partial files
//! and marks the output incomplete within 2 s — and a second run into a busy `--out` is
//! refused. Real processes, real SIGKILL.

use mlcd_tests::swarm::{self, alive, children_of, cmdline, entries, shm_files, wait_until};
use mlcd_tests::{code, json, stderr, tempdir};
use std::path::Path;
use std::time::{Duration, Instant};

const GUARD: Duration = Duration::from_secs(300);

fn start(ipc: &Path, out: &Path, mode: &str, clock: &str) -> std::process::Child {
    // Long enough that the signal always lands mid-run (lockstep runs ≈ 10× faster than real time).
    let duration = if clock == "lockstep" { "600" } else { "60" };
    swarm::spawn(
        ipc,
        &[
            "run",
            "--mode",
            mode,
            "--clock",
            clock,
            "--duration",
            duration,
            "--no-figures",
            "--out",
            out.to_str().unwrap(),
        ],
    )
}

fn sentinel_of(broker: u32) -> u32 {
    let s: Vec<u32> =
        children_of(broker).into_iter().filter(|&p| cmdline(p).get(1).is_some_and(|a| a == "sentinel")).collect();
    assert_eq!(s.len(), 1, "one sentinel per run: {s:?}");
    s[0]
}

fn tmp_files(out: &Path) -> Vec<String> {
    let mut v = Vec::new();
    for d in [out.to_path_buf(), out.join("logs"), out.join("profile")] {
        for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.ends_with(".tmp") {
                v.push(n);
            }
        }
    }
    v
}

fn nothing_left(ipc: &Path, id: &str, pids: &[u32], sentinel: u32, out: &Path) -> bool {
    entries(ipc).is_empty()
        && shm_files(id).is_empty()
        && pids.iter().all(|&p| !alive(p))
        && !alive(sentinel)
        && tmp_files(out).is_empty()
        && out.join("summary.json").exists()
}

/// SIGKILL the broker mid-run; within 2 s nothing of the run remains and the output says it
/// is incomplete.
fn sigkilled_broker_leaves_nothing_within_2_s(mode: &str, clock: &str) {
    let ipc = tempdir();
    let out = tempdir();
    let mut child = start(ipc.path(), out.path(), mode, clock);
    wait_until(GUARD, "every node ready", || out.path().join("services.json").exists());
    let id = swarm::run_id(out.path());
    let pids: Vec<u32> = json(out.path(), "services.json")["pids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["pid"].as_u64().unwrap() as u32)
        .collect();
    let sentinel = sentinel_of(child.id());
    std::thread::sleep(Duration::from_millis(300));
    assert!(!shm_files(&id).is_empty(), "the run is live");
    assert!(!tmp_files(out.path()).is_empty(), "the run is writing its files");
    swarm::signal(child.id(), libc::SIGKILL);
    let killed = Instant::now();
    let _ = child.wait();
    while !nothing_left(ipc.path(), &id, &pids, sentinel, out.path()) && killed.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let took = killed.elapsed();
    assert_eq!(entries(ipc.path()), Vec::<String>::new(), "namespace files left after {took:?}");
    assert!(shm_files(&id).is_empty(), "{} shared-memory files left after {took:?}", shm_files(&id).len());
    assert!(pids.iter().all(|&p| !alive(p)), "node processes left after {took:?}");
    assert!(!alive(sentinel), "the sentinel is still running after {took:?}");
    assert_eq!(tmp_files(out.path()), Vec::<String>::new(), "partial files left after {took:?}");
    let s = json(out.path(), "summary.json");
    assert_eq!(s["complete"], false);
    assert_eq!(s["runtime"]["complete"], false);
    assert_eq!(s["runtime"]["broker_died"], true);
    assert!(s["runtime"]["failure"].as_str().unwrap().contains("died before the run ended"), "{s:#}");
    // The sentinel's summary is a typed file too: it validates against its schema (issue 12).
    let o = mlcd_tests::run(&["schema", "summary-incomplete"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let schema: serde_json::Value = serde_json::from_str(&mlcd_tests::stdout(&o)).expect("a JSON Schema");
    let v = jsonschema::validator_for(&schema).expect("a valid JSON Schema");
    let errors: Vec<String> = v.iter_errors(&s).map(|e| e.to_string()).collect();
    assert!(errors.is_empty(), "the sentinel's summary.json does not validate: {errors:?}");
    let log = std::fs::read_to_string(out.path().join("logs/sentinel.log")).unwrap();
    assert!(log.contains(&format!("cleaned run {id}")), "{log}");
}

#[test]
fn sigkilled_broker_leaves_nothing_within_2_s_lockstep_process() {
    sigkilled_broker_leaves_nothing_within_2_s("process", "lockstep");
}

#[test]
fn sigkilled_broker_leaves_nothing_within_2_s_realtime_process() {
    sigkilled_broker_leaves_nothing_within_2_s("process", "realtime");
}

#[test]
fn sigkilled_broker_leaves_nothing_within_2_s_thread() {
    sigkilled_broker_leaves_nothing_within_2_s("thread", "realtime");
}

#[test]
fn a_finished_run_stops_its_sentinel_and_keeps_no_sentinel_log() {
    let ipc = tempdir();
    let out = tempdir();
    let o =
        swarm::command(ipc.path(), &["run", "--duration", "2", "--no-figures", "--out", out.path().to_str().unwrap()])
            .output()
            .unwrap();
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(json(out.path(), "summary.json")["runtime"]["complete"], true);
    assert!(!out.path().join("logs/sentinel.log").exists());
    // No process of the run (the sentinel names the run id on its command line) is left.
    let id = swarm::run_id(out.path());
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        assert!(!(cmdline(pid).iter().any(|a| a.contains(&id)) && alive(pid)), "{pid} survived");
    }
}

#[test]
fn broker_and_sentinel_both_sigkilled_the_next_run_cleans_up() {
    let ipc = tempdir();
    let out = tempdir();
    let mut child = start(ipc.path(), out.path(), "process", "realtime");
    wait_until(GUARD, "every node ready", || out.path().join("services.json").exists());
    let id = swarm::run_id(out.path());
    let sentinel = sentinel_of(child.id());
    swarm::signal(sentinel, libc::SIGKILL);
    swarm::signal(child.id(), libc::SIGKILL);
    let _ = child.wait();
    wait_until(GUARD, "the sentinel to die", || !alive(sentinel));
    std::thread::sleep(Duration::from_millis(500));
    assert!(entries(ipc.path()).iter().any(|e| e.starts_with(&id)), "{:?}", entries(ipc.path()));
    swarm::assert_next_run_cleans(ipc.path(), std::slice::from_ref(&id));
    assert!(shm_files(&id).is_empty());
}

#[test]
fn a_second_run_into_a_busy_out_directory_is_refused() {
    let ipc = tempdir();
    let out = tempdir();
    let mut first = start(ipc.path(), out.path(), "thread", "realtime");
    wait_until(GUARD, "the first run to start", || out.path().join("services.json").exists());
    let o =
        swarm::command(ipc.path(), &["run", "--duration", "2", "--no-figures", "--out", out.path().to_str().unwrap()])
            .output()
            .unwrap();
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains(&format!("--out {}", out.path().display())) && e.contains("another mlcd run"), "{e}");
    // The first run was not disturbed: it is still running, its namespace is its own.
    assert!(first.try_wait().unwrap().is_none(), "the first run ended");
    assert_eq!(entries(ipc.path()).iter().filter(|e| e.ends_with(".lock")).count(), 1, "{:?}", entries(ipc.path()));
    swarm::signal(first.id(), libc::SIGINT);
    let o = first.wait_with_output().unwrap();
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    // Free again: a run into it now works.
    let o =
        swarm::command(ipc.path(), &["run", "--duration", "1", "--no-figures", "--out", out.path().to_str().unwrap()])
            .output()
            .unwrap();
    assert_eq!(code(&o), 0, "{}", stderr(&o));
}
