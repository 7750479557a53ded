//! Shared helpers for the end-to-end tests: find (or build) the real `mlcd` binary and run it.

pub mod daemons;
pub mod netns;
pub mod relay;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `mlcd` binary of this build: `target/<profile>/mlcd`, next to the test executable's
/// `deps/` directory. `cargo test --workspace` builds it (the broker package is under test);
/// when it is missing (`cargo test -p mlcd-tests` on a fresh tree) it is built here, once.
/// (It is not rebuilt unconditionally: a plain `cargo build` resolves features without the
/// dev-dependencies and would relink a different binary on every test run.)
pub fn mlcd() -> PathBuf {
    static BUILT: std::sync::Once = std::sync::Once::new();
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test> → target/<profile>
    let profile_dir = exe.parent().and_then(Path::parent).map(Path::to_path_buf).unwrap_or_default();
    let bin = profile_dir.join("mlcd");
    BUILT.call_once(|| {
        if bin.exists() {
            return;
        }
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
        cmd.args(["build", "-p", "mlcd-broker", "--bin", "mlcd"]);
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("cargo must be runnable to build the mlcd binary");
        assert!(status.success(), "building the mlcd binary failed");
    });
    bin
}

/// Runs `mlcd ARGS…` to completion.
pub fn run(args: &[&str]) -> Output {
    Command::new(mlcd()).args(args).output().expect("the mlcd binary must start")
}

/// Exit code of an output (−1 when killed by a signal).
pub fn code(o: &Output) -> i32 {
    o.status.code().unwrap_or(-1)
}

/// Standard error as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Standard output as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The four CSVs of every run, the outputs compared byte for byte with a reference.
pub const CSVS: [&str; 4] = ["agents.csv", "alpha.csv", "plan.csv", "tracking.csv"];

/// Every CSV ([`CSVS`]) of `out` equals `reference`'s, byte for byte, and none is empty;
/// `what` names the run in the message.
pub fn assert_same_csvs(reference: &Path, out: &Path, what: &str) {
    for c in CSVS {
        let x = std::fs::read(reference.join(c)).unwrap_or_else(|e| panic!("{}: {e}", reference.join(c).display()));
        assert!(!x.is_empty(), "{c} of the reference is empty");
        let y = std::fs::read(out.join(c)).unwrap_or_else(|e| panic!("{}: {e}", out.join(c).display()));
        assert!(x == y, "{what}: {c} differs from the reference");
    }
}

/// A fresh temporary directory, removed when dropped.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new().prefix("mlcd-test-").tempdir().expect("a temporary directory")
}

/// Reads and parses `dir/name` as JSON.
pub fn json(dir: &Path, name: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

/// A summary without its timing fields (wall time, real-time factor, solve and latency times,
/// mode and process facts): what must be equal between two runs of the same scenario.
pub fn without_timing(mut v: serde_json::Value) -> serde_json::Value {
    const TIMING: &[&str] = &[
        "wall_s",
        "rtf",
        "solve_us",
        "latency_us",
        "mode",
        "clock",
        "processes",
        "threads",
        "startup_s",
        "nodes",
        "runtime",
    ];
    fn strip(v: &mut serde_json::Value) {
        if let serde_json::Value::Object(m) = v {
            for k in TIMING {
                m.remove(*k);
            }
            for (_, x) in m.iter_mut() {
                strip(x);
            }
        }
    }
    strip(&mut v);
    v
}

/// `agents.csv` of run directory `out`, its rows by agent id (the header dropped; the agent
/// id is the second column).
pub fn agent_rows(out: &Path) -> std::collections::BTreeMap<u32, Vec<String>> {
    let text = std::fs::read_to_string(out.join("agents.csv"))
        .unwrap_or_else(|e| panic!("{}: {e}", out.join("agents.csv").display()));
    let mut m: std::collections::BTreeMap<u32, Vec<String>> = std::collections::BTreeMap::new();
    for line in text.lines().skip(1) {
        let id: u32 = line.split(',').nth(1).and_then(|x| x.parse().ok()).expect("agent column");
        m.entry(id).or_default().push(line.to_string());
    }
    m
}

/// Swarm-test helpers: isolated iceoryx2 namespaces, processes, leftovers.
pub mod swarm {
    use std::path::{Path, PathBuf};
    use std::process::{Child, Command, Stdio};
    use std::time::{Duration, Instant};

    /// `mlcd ARGS…` with its run namespaces under `ipc_dir` (so a test sees only its own runs).
    pub fn command(ipc_dir: &Path, args: &[&str]) -> Command {
        let mut c = Command::new(super::mlcd());
        c.args(args).env("MLCD_IPC_DIR", ipc_dir);
        c
    }

    /// The run after a killed one: a short thread-mode `mlcd run` with namespaces under
    /// `ipc_dir` must succeed, report exactly `cleaned` as the stale runs it removed, and leave
    /// no namespace file behind. Returns its output directory.
    pub fn assert_next_run_cleans(ipc_dir: &Path, cleaned: &[String]) -> tempfile::TempDir {
        let next = super::tempdir();
        let dir = next.path().to_str().expect("a UTF-8 temporary directory");
        let o = command(ipc_dir, &["run", "--mode", "thread", "--duration", "1", "--no-figures", "--out", dir])
            .output()
            .expect("run mlcd");
        assert_eq!(super::code(&o), 0, "{}", super::stderr(&o));
        let s = super::json(next.path(), "summary.json");
        assert_eq!(s["runtime"]["cleaned_stale_runs"], serde_json::json!(cleaned));
        assert_eq!(entries(ipc_dir), Vec::<String>::new(), "namespace files left");
        next
    }

    /// Starts `mlcd ARGS…` in the background (stdout/stderr captured).
    pub fn spawn(ipc_dir: &Path, args: &[&str]) -> Child {
        command(ipc_dir, args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("the mlcd binary must start")
    }

    /// Runs `mlcd ARGS…` (namespaces under `ipc_dir`) to its end, stdout/stderr captured,
    /// under a deadlock guard: kills it and panics after `guard` (not a timing assertion:
    /// choose it generously).
    pub fn run_guarded(ipc_dir: &Path, args: &[&str], guard: Duration) -> std::process::Output {
        let mut child = spawn(ipc_dir, args);
        let t0 = Instant::now();
        while child.try_wait().expect("waitable").is_none() {
            if t0.elapsed() > guard {
                let _ = child.kill();
                panic!("deadlock guard: mlcd {args:?} did not end within {guard:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        child.wait_with_output().expect("output")
    }

    /// No node process of run `run_id` is alive (their command lines name the run's spec file).
    pub fn assert_no_orphans(run_id: &str) {
        let mut left = Vec::new();
        for e in std::fs::read_dir("/proc").expect("/proc is readable").flatten() {
            let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
            if cmdline(pid).iter().any(|a| a.contains(run_id)) && alive(pid) {
                left.push(pid);
            }
        }
        assert!(left.is_empty(), "node processes of run {run_id} survived: {left:?}");
    }

    /// Polls `cond` every 20 ms until it holds; panics after `guard` (a deadlock guard, not a
    /// timing assertion: choose it generously).
    pub fn wait_until(guard: Duration, what: &str, mut cond: impl FnMut() -> bool) {
        let t0 = Instant::now();
        while !cond() {
            assert!(t0.elapsed() < guard, "gave up after {guard:?} waiting for {what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Whether `pid` is a running (not zombie) process.
    pub fn alive(pid: u32) -> bool {
        match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
            Ok(stat) => {
                // "pid (comm) S …": the state follows the last ')'.
                let state = stat.rsplit_once(')').map(|(_, r)| r.trim_start().chars().next()).unwrap_or(None);
                !matches!(state, Some('Z') | Some('X') | None)
            }
            Err(_) => false,
        }
    }

    /// Pids of the live processes whose parent is `ppid`.
    pub fn children_of(ppid: u32) -> Vec<u32> {
        let mut out = Vec::new();
        let Ok(rd) = std::fs::read_dir("/proc") else { return out };
        for e in rd.flatten() {
            let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
            let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
            let Some((_, rest)) = stat.rsplit_once(')') else { continue };
            let f: Vec<&str> = rest.split_whitespace().collect();
            if f.len() > 1 && f[1].parse::<u32>().ok() == Some(ppid) && f[0] != "Z" {
                out.push(pid);
            }
        }
        out.sort();
        out
    }

    /// Every live process below `pid`: its children, theirs, and so on. Process mode's node
    /// processes are the children of the run's launcher, itself a child of the broker (or of
    /// an `mlcd host` daemon).
    pub fn descendants_of(pid: u32) -> Vec<u32> {
        let mut out = Vec::new();
        let mut todo = vec![pid];
        while let Some(p) = todo.pop() {
            let kids = children_of(p);
            todo.extend(&kids);
            out.extend(kids);
        }
        out.sort();
        out
    }

    /// The command line of `pid`, split at NULs.
    pub fn cmdline(pid: u32) -> Vec<String> {
        std::fs::read(format!("/proc/{pid}/cmdline"))
            .map(|b| {
                b.split(|&c| c == 0).filter(|s| !s.is_empty()).map(|s| String::from_utf8_lossy(s).into()).collect()
            })
            .unwrap_or_default()
    }

    /// Files in /dev/shm that belong to run `run_id`.
    pub fn shm_files(run_id: &str) -> Vec<PathBuf> {
        let prefix = format!("mlcd_{run_id}_");
        std::fs::read_dir("/dev/shm")
            .map(|rd| {
                rd.flatten()
                    .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                    .map(|e| e.path())
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Entries left in a namespace base directory.
    pub fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .map(|rd| rd.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
            .unwrap_or_default();
        v.sort();
        v
    }

    /// The run id of a run directory (from services.json, written once every node is ready).
    pub fn run_id(out: &Path) -> String {
        super::json(out, "services.json")["run_id"].as_str().unwrap_or_default().to_string()
    }

    /// Sends `sig` to `pid`.
    pub fn signal(pid: u32, sig: i32) {
        // SAFETY: kill(2) with a pid this test started.
        unsafe { libc::kill(pid as libc::pid_t, sig) };
    }
}

/// SCHED_FIFO in tests: whether this machine grants it, and what mlcd must do either way —
/// run at the priorities asked for when it is granted, refuse clearly (exit 2, naming the
/// flag, the reason and the capability it needs) when it is not. A test never passes
/// silently because SCHED_FIFO is denied.
pub mod rt {
    use std::process::Output;

    /// Whether this process may use SCHED_FIFO (tried on a throw-away thread, the way every
    /// mlcd node tries it: `sched_setscheduler(0, SCHED_FIFO, 1)`).
    pub fn fifo_allowed() -> bool {
        std::thread::spawn(|| {
            let p = libc::sched_param { sched_priority: 1 };
            // SAFETY: plain syscall on the calling (throw-away) thread with a valid parameter.
            unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0 }
        })
        .join()
        .unwrap_or(false)
    }

    /// Asserts that `o` is mlcd refusing `--rt-priority PRIORITY` because SCHED_FIFO is denied:
    /// exit 2 and one clear message, not a panic, not a run.
    pub fn assert_refused(o: &Output, priority: u8) {
        let err = super::stderr(o);
        assert_eq!(super::code(o), 2, "SCHED_FIFO denied: mlcd must refuse with exit 2, got: {err}");
        let want = format!("--rt-priority {priority}: unable to switch to SCHED_FIFO");
        assert!(err.contains(&want), "the refusal must name the flag and what failed: {err}");
        assert!(err.contains("CAP_SYS_NICE"), "the refusal must say what it needs: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}
