//! `mlcd run` under interruption and crashes: Ctrl-C stops every node and keeps what was
//! gathered; a SIGKILLed broker leaves no orphan and its sentinel removes its files (when the
//! sentinel dies too, the next run cleans them through iceoryx2's dead-node cleanup:
//! tests/tests/harness_cleanup.rs). Real processes, real signals.

use mlcd_tests::swarm::{self, alive, entries, shm_files, wait_until};
use mlcd_tests::{code, json, rt, stderr, tempdir};
use std::path::Path;
use std::time::Duration;

const GUARD: Duration = Duration::from_secs(300);

fn start_long_run(ipc: &Path, out: &Path, mode: &str, extra: &[&str]) -> std::process::Child {
    // Realtime, 60 s: long enough that the signal always lands mid-run.
    let mut args =
        vec!["run", "--mode", mode, "--clock", "realtime", "--duration", "60", "--out", out.to_str().unwrap()];
    args.extend(["--no-figures"]);
    args.extend_from_slice(extra);
    swarm::spawn(ipc, &args)
}

fn node_pids(out: &Path) -> Vec<u32> {
    json(out, "services.json")["pids"].as_array().unwrap().iter().map(|p| p["pid"].as_u64().unwrap() as u32).collect()
}

#[test]
fn sigint_stops_every_node_process_writes_what_was_gathered_and_exits_1() {
    sigint_stops_every_node_writes_what_was_gathered_and_exits_1("process");
}

#[test]
fn sigint_stops_every_node_thread_writes_what_was_gathered_and_exits_1() {
    sigint_stops_every_node_writes_what_was_gathered_and_exits_1("thread");
}

/// iceoryx2 keeps one "last signal" per process, and the first wait that looks at it consumes
/// it. The kernel hands a process-directed SIGINT to any thread; here it goes to node thread
/// `agent-8` on purpose. Before the nodes sharing the broker's process left signals to the
/// broker (`ipc::signal_mode`), that thread's WaitSet took the Ctrl-C, agent 8 ended on its
/// own and the broker flew on to the end (exit 0): CI saw it once in 70 tries.
#[test]
fn sigint_landing_on_a_node_thread_still_stops_the_whole_run() {
    sigint_run("thread", |broker| {
        let tid = thread_named(broker, "agent-8").expect("node thread agent-8 in the broker");
        // SAFETY: tgkill with a live tid of our child; it only queues a signal.
        let r = unsafe { libc::syscall(libc::SYS_tgkill, broker as libc::pid_t, tid as libc::pid_t, libc::SIGINT) };
        assert_eq!(r, 0, "tgkill");
    });
}

/// The tid of the thread of `pid` whose name (`comm`) is `name`.
fn thread_named(pid: u32, name: &str) -> Option<u32> {
    std::fs::read_dir(format!("/proc/{pid}/task")).ok()?.flatten().find_map(|t| {
        let comm = std::fs::read_to_string(t.path().join("comm")).ok()?;
        (comm.trim() == name).then(|| t.file_name().to_str()?.parse().ok())?
    })
}

fn sigint_stops_every_node_writes_what_was_gathered_and_exits_1(mode: &str) {
    sigint_run(mode, |broker| swarm::signal(broker, libc::SIGINT));
}

fn sigint_run(mode: &str, interrupt: impl FnOnce(u32)) {
    let ipc = tempdir();
    let out = tempdir();
    let child = start_long_run(ipc.path(), out.path(), mode, &[]);
    wait_until(GUARD, "every node ready", || out.path().join("services.json").exists());
    let pids = node_pids(out.path());
    std::thread::sleep(Duration::from_millis(500));
    interrupt(child.id());
    let o = child.wait_with_output().unwrap();
    assert_eq!(code(&o), 1, "an interrupted run exits 1:\n{}", stderr(&o));
    assert!(stderr(&o).contains("interrupted"), "{}", stderr(&o));
    let s = json(out.path(), "summary.json");
    assert_eq!(s["runtime"]["interrupted"], true);
    assert_eq!(s["runtime"]["complete"], false);
    assert!(s["ticks"].as_u64().unwrap() < 600);
    let lines = std::fs::read_to_string(out.path().join("tracking.csv")).unwrap().lines().count() as u64;
    assert_eq!(lines, s["ticks"].as_u64().unwrap() + 1, "every gathered tick is in tracking.csv");
    for pid in pids {
        assert!(!alive(pid), "node {pid} survived the interrupted run");
    }
    let id = swarm::run_id(out.path());
    assert_eq!(entries(ipc.path()), Vec::<String>::new());
    assert!(shm_files(&id).is_empty(), "{:?}", shm_files(&id));
}

/// A process's parent (`PPid:` of `/proc/<pid>/status`).
fn parent_of(pid: u32) -> Option<u32> {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()?
        .lines()
        .find_map(|l| l.strip_prefix("PPid:").and_then(|p| p.trim().parse().ok()))
}

/// The run's launcher (process mode): its pid from services.json, and a check that it is the
/// broker's child and every node process its child (issue 13: nodes are forked, not exec'd).
fn launcher_of(out: &Path, broker: u32, pids: &[u32]) -> u32 {
    let services = json(out, "services.json");
    let launcher = services["launcher_pid"].as_u64().expect("process mode names its launcher") as u32;
    assert_eq!(parent_of(launcher), Some(broker), "the launcher is the broker's child");
    let strays: Vec<(u32, Option<u32>)> =
        pids.iter().map(|&p| (p, parent_of(p))).filter(|&(_, pp)| pp != Some(launcher)).collect();
    assert_eq!(strays, Vec::new(), "node processes whose parent is not the launcher {launcher}");
    launcher
}

fn sigkilled_broker_leaves_no_orphan_and_the_next_run_cleans_up(mode: &str, extra: &[&str]) {
    let ipc = tempdir();
    let out = tempdir();
    let mut child = start_long_run(ipc.path(), out.path(), mode, extra);
    wait_until(GUARD, "every node ready", || out.path().join("services.json").exists());
    let mut pids = node_pids(out.path());
    if mode == "process" {
        pids.push(launcher_of(out.path(), child.id(), &pids));
    } else {
        assert!(json(out.path(), "services.json").get("launcher_pid").is_none(), "thread mode has no launcher");
    }
    let id = swarm::run_id(out.path());
    swarm::signal(child.id(), libc::SIGKILL);
    let _ = child.wait();
    // Children die with the broker (PR_SET_PDEATHSIG, broker → launcher → node, and the
    // run's sentinel); nobody is left running, the launcher included.
    wait_until(GUARD, "every node process to die with the broker", || pids.iter().all(|&p| !alive(p)));
    // The sentinel removed the killed run's namespace (tests/tests/harness_cleanup.rs checks
    // the 2 s bound) ...
    wait_until(Duration::from_secs(10), "the sentinel's cleanup", || {
        entries(ipc.path()).is_empty() && shm_files(&id).is_empty()
    });
    // ... so the next run has nothing left to clean.
    let next = swarm::assert_next_run_cleans(ipc.path(), &[]);
    assert!(shm_files(&id).is_empty(), "shared memory of the killed run left: {:?}", shm_files(&id));
    assert!(shm_files(&swarm::run_id(next.path())).is_empty());
}

#[test]
fn sigkilled_broker_in_process_mode_leaves_no_orphan_and_the_next_run_cleans_up() {
    sigkilled_broker_leaves_no_orphan_and_the_next_run_cleans_up("process", &[]);
}

#[test]
fn sigkilled_broker_of_a_busy_polling_run_leaves_no_orphan() {
    // Spinning nodes never block in iceoryx2's WaitSet, so they must look for the SIGTERM
    // that PR_SET_PDEATHSIG sends them themselves — and under SCHED_FIFO yield, or two
    // spinners starve the other 67 (which then never start, let alone stop).
    sigkilled_broker_leaves_no_orphan_and_the_next_run_cleans_up("process", &["--poll"]);
    if rt::fifo_allowed() {
        sigkilled_broker_leaves_no_orphan_and_the_next_run_cleans_up("process", &["--poll", "--rt-priority", "10"]);
    } else {
        // Denied here: the --rt-priority run must be refused up front, leaving nothing.
        let ipc = tempdir();
        let out = tempdir();
        let o = swarm::command(ipc.path(), &["run", "--out", out.path().to_str().unwrap(), "--no-figures"])
            .args(["--mode", "process", "--poll", "--rt-priority", "10"])
            .output()
            .expect("mlcd runs");
        rt::assert_refused(&o, 10);
        assert!(!out.path().join("summary.json").exists(), "a refused run writes no summary");
        assert_eq!(entries(ipc.path()), Vec::<String>::new(), "a refused run creates no namespace");
    }
}

#[test]
fn sigkilled_broker_in_thread_mode_leaves_nothing_after_the_next_run() {
    sigkilled_broker_leaves_no_orphan_and_the_next_run_cleans_up("thread", &[]);
}

/// The launcher SIGKILLed mid-run takes every node with it (their guard follows it); the
/// broker sees the nodes gone, ends the run with exit 1 naming the launcher, and cleans the
/// namespace: no process and nothing in /dev/shm is left.
#[test]
fn a_sigkilled_launcher_ends_the_run_with_exit_1_and_leaves_nothing() {
    let ipc = tempdir();
    let out = tempdir();
    let child = start_long_run(ipc.path(), out.path(), "process", &[]);
    wait_until(GUARD, "every node ready", || out.path().join("services.json").exists());
    let pids = node_pids(out.path());
    let launcher = launcher_of(out.path(), child.id(), &pids);
    let id = swarm::run_id(out.path());
    swarm::signal(launcher, libc::SIGKILL);
    let o = child.wait_with_output().expect("the broker ends");
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert!(stderr(&o).contains("launcher"), "the failure names the launcher: {}", stderr(&o));
    wait_until(Duration::from_secs(10), "every node process to end", || pids.iter().all(|&p| !alive(p)));
    assert_eq!(entries(ipc.path()), Vec::<String>::new(), "the namespace is removed");
    assert!(shm_files(&id).is_empty(), "{:?}", shm_files(&id));
}

/// The link targets of a process's descriptors 3 and up (`/proc/<pid>/fd`).
fn fd_targets(pid: u32) -> Vec<String> {
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/fd")) else { return Vec::new() };
    dir.flatten()
        .filter(|e| e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()).is_some_and(|n| n > 2))
        .filter_map(|e| std::fs::read_link(e.path()).ok())
        .map(|t| t.display().to_string())
        .collect()
}

/// issue 13: iceoryx2 opens its sockets and files without `O_CLOEXEC`; the broker marks every
/// descriptor close-on-exec before it execs the launcher (which forks every node, holding none
/// of them), so no node holds one of the broker's
/// sockets, pipes or its output-directory lock (an inherited descriptor is the same socket
/// or pipe inode in both processes; the nodes' own ones are distinct).
#[test]
fn node_processes_inherit_no_descriptor_of_the_broker() {
    let ipc = tempdir();
    let out = tempdir();
    let child = start_long_run(ipc.path(), out.path(), "process", &[]);
    wait_until(GUARD, "every node ready", || out.path().join("services.json").exists());
    let broker = child.id();
    // The sockets and the output directory (its lock) the broker holds are in no node.
    let mine: Vec<String> = fd_targets(broker)
        .into_iter()
        .filter(|t| t.starts_with("socket:") || t.starts_with("pipe:") || t == &out.path().display().to_string())
        .collect();
    let pids = node_pids(out.path());
    let shared: Vec<(u32, String)> = pids
        .iter()
        .flat_map(|&p| fd_targets(p).into_iter().filter(|t| mine.contains(t)).map(move |t| (p, t)))
        .collect();
    swarm::signal(broker, libc::SIGINT);
    let o = child.wait_with_output().unwrap();
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert!(!pids.is_empty());
    assert!(!mine.is_empty(), "the broker holds its event sockets and its lock: {mine:?}");
    assert_eq!(shared, Vec::new(), "descriptors the nodes share with the broker");
}

/// issue 13: a node whose broker is already gone when it arms PR_SET_PDEATHSIG (its parent
/// is not the pid the broker passed) does not start; a malformed pid is bad input.
#[test]
fn a_node_whose_broker_is_gone_does_not_start() {
    let out = tempdir();
    let spec = out.path().join("no-spec.json"); // never read: the guard comes first
    let node = |pid: &str| {
        std::process::Command::new(mlcd_tests::mlcd())
            .args(["node", "--spec", spec.to_str().unwrap(), "agent", "1"])
            .env("MLCD_BROKER_PID", pid)
            .output()
            .unwrap()
    };
    // pid 1 is never this test's own pid, the node's parent.
    let o = node("1");
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert!(stderr(&o).contains("the broker (pid 1) that started this node is gone"), "{}", stderr(&o));
    let o = node("x1");
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("MLCD_BROKER_PID"), "{}", stderr(&o));
    // With its real parent's pid the guard passes and the node goes on to read its spec.
    let o = node(&std::process::id().to_string());
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("no-spec.json"), "{}", stderr(&o));
}
