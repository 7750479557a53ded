//! What keeps a run from littering the machine when its broker dies, however it dies.
//!
//! - [`OutLock`]: an exclusive `flock` on the output directory itself, held for the whole
//!   run, so a second run into a busy `--out` is refused (exit 2) instead of overwriting it.
//! - [`Sentinel`]: a small process (the hidden `mlcd sentinel`, re-executed from the broker's
//!   own binary) started right after the run's namespace is created, before any node. It
//!   shares the broker's two locks (the namespace lock and the output lock: the same open
//!   file descriptions, so they stay held while either process lives) and reads one end of a
//!   Unix socket pair whose other end only the broker holds (close-on-exec: no node inherits
//!   it). The broker writes `pid N` for every node process it starts and `done` when it has
//!   finished and cleaned up. When the socket reaches end-of-file without `done` the broker
//!   is gone — SIGKILL, a crash, the OOM killer — and the sentinel:
//!   1. SIGKILLs the node processes it was told about that are still running (they got
//!      SIGTERM from `PR_SET_PDEATHSIG` already) and waits until they are gone;
//!   2. removes the namespace with iceoryx2's dead-node cleanup and then every file of the
//!      run ([`super::namespace::remove_dead`]: /dev/shm, the run root, config, spec, lock);
//!   3. removes the `*.tmp` partial files of the output directory and writes a
//!      `summary.json` that says the run is incomplete and why;
//!   4. exits, which releases both locks.
//!
//! An `mlcd host` daemon starts one for each part of a run it hosts ([`Sentinel::start_host`],
//! `mlcd sentinel --host NAME`, issue 15): it shares the daemon's flock on the part's
//! namespace and does steps 1, 2 and 4 when the daemon dies, so a SIGKILLed daemon leaves
//! nothing of the run in its machine's /dev/shm (the nodes' logs stay in the part's
//! directory; the broker writes the run's summary, naming the lost host).
//!
//! The sentinel runs in its own process group (a Ctrl-C meant for the broker does not reach
//! it) and blocks SIGINT/SIGHUP; it has no iceoryx2 node of its own.

use super::namespace::{self, Namespace};
use crate::output::summary::{IncompleteRuntime, IncompleteSummary};
use mlcd_common::naming::RunNamespace;
use nix::fcntl::{fcntl, FcntlArg, FdFlag};
use nix::sys::signal::{kill, sigprocmask, SigSet, SigmaskHow, Signal};
use nix::sys::socket::{send, MsgFlags};
use nix::unistd::{setpgid, Pid};
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::os::fd::{AsFd, AsRawFd, OwnedFd, RawFd};
use std::os::unix::net::UnixStream;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The name of the file the sentinel writes when it cleaned up after a dead broker.
pub const SUMMARY: &str = "summary.json";

fn flock_nb(fd: RawFd) -> bool {
    // libc, not nix: nix 0.30's only non-deprecated flock is the `Flock` guard, which
    // unlocks on drop — that would release the lock the sentinel shares (same open file
    // description); std's `File::try_lock` needs Rust 1.89 (the workspace's MSRV is 1.87).
    // SAFETY: flock on a valid, open file descriptor.
    unsafe { libc::flock(fd, libc::LOCK_EX | libc::LOCK_NB) == 0 }
}

/// Why a run's output directory cannot be locked. Each names the directory (`--out`).
#[derive(Debug, thiserror::Error)]
pub enum OutLockError {
    /// The directory cannot be opened.
    #[error("--out {}: unable to open the directory: {source}", dir.display())]
    Open {
        /// The directory.
        dir: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Another run holds its lock.
    #[error(
        "--out {}: another mlcd run is writing into this directory; wait for it to end or choose another --out",
        dir.display()
    )]
    Busy {
        /// The directory.
        dir: PathBuf,
    },
}

/// Why the run's sentinel cannot be started ("unable to X since Y").
#[derive(Debug, thiserror::Error)]
pub enum SentinelError {
    /// The running executable cannot be found.
    #[error("unable to find the mlcd executable: {0}")]
    Exe(std::io::Error),
    /// The socket pair cannot be created.
    #[error("unable to create the sentinel's socket: {0}")]
    Socket(std::io::Error),
    /// Its log file cannot be created.
    #[error("unable to create {}: {source}", log.display())]
    Log {
        /// The log file.
        log: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The lock descriptors cannot be duplicated.
    #[error("unable to share the run's locks with the sentinel: {0}")]
    Locks(std::io::Error),
    /// The process cannot be started.
    #[error("unable to start the sentinel: {0}")]
    Spawn(std::io::Error),
}

/// The lock on a run's output directory (see the module doc).
pub struct OutLock {
    dir: File,
}

impl OutLock {
    /// Locks `out` (a directory that exists). Err: a message naming the directory, when
    /// another run holds it or it cannot be opened.
    pub fn take(out: &Path) -> Result<Self, OutLockError> {
        let dir = File::open(out).map_err(|source| OutLockError::Open { dir: out.to_path_buf(), source })?;
        if !flock_nb(dir.as_raw_fd()) {
            return Err(OutLockError::Busy { dir: out.to_path_buf() });
        }
        Ok(Self { dir })
    }

    /// A duplicate of the lock's descriptor (the same open file description, so the same
    /// lock; close-on-exec like every descriptor std opens).
    fn dup(&self) -> std::io::Result<OwnedFd> {
        self.dir.as_fd().try_clone_to_owned()
    }
}

/// The broker's side of the sentinel.
pub struct Sentinel {
    child: Child,
    sock: File,
    log: PathBuf,
}

/// A Unix stream socket pair, both ends close-on-exec (std's `UnixStream::pair`).
fn socket_pair() -> std::io::Result<(OwnedFd, OwnedFd)> {
    let (a, b) = UnixStream::pair()?;
    Ok((a.into(), b.into()))
}

impl Sentinel {
    /// Starts `mlcd sentinel` for the run of `nsp` writing into `out` (locked by `lock`).
    /// Its stderr goes to `<out>/logs/sentinel.log`. `None` (with a warning) when the running
    /// binary is not `mlcd` (a test harness linking the library): nothing to re-execute.
    pub fn start(nsp: &Namespace, lock: &OutLock, out: &Path, mode: &str) -> Result<Option<Self>, SentinelError> {
        let keep = [nsp.lock_dup().map_err(SentinelError::Locks)?, lock.dup().map_err(SentinelError::Locks)?];
        let args = ["--run-id", nsp.ns.run_id.as_str(), "--mode", mode];
        Self::spawn(&args, out, keep.into())
    }

    /// Starts `mlcd sentinel --host NAME` for a host daemon's part of a run (issue 15,
    /// `mlcd host`): `ns` is the part's namespace (`<run>s<site>`), `lock` the daemon's flock
    /// on it, `out` the part's directory (its `logs/` are kept). If the daemon dies — SIGKILL,
    /// the OOM killer — the sentinel kills the part's nodes and removes the namespace and
    /// every file of it from the host's /dev/shm, as it does after a dead broker, but writes
    /// no summary (the broker writes it, naming the lost host).
    pub fn start_host(ns: &RunNamespace, lock: &File, out: &Path, host: &str) -> Result<Option<Self>, SentinelError> {
        let keep = [lock.as_fd().try_clone_to_owned().map_err(SentinelError::Locks)?];
        let args = ["--run-id", ns.run_id.as_str(), "--mode", "process", "--host", host];
        Self::spawn(&args, out, keep.into())
    }

    fn spawn(args: &[&str], out: &Path, keep: Vec<OwnedFd>) -> Result<Option<Self>, SentinelError> {
        let exe = std::env::current_exe().map_err(SentinelError::Exe)?;
        if !exe.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("mlcd")) {
            eprintln!("mlcd: warning: {} is not mlcd: no sentinel for this run", exe.display());
            return Ok(None);
        }
        let (ours, theirs) = socket_pair().map_err(SentinelError::Socket)?;
        let log = out.join("logs").join("sentinel.log");
        let err = File::create(&log).map_err(|source| SentinelError::Log { log: log.clone(), source })?;
        // `keep`: duplicates of the lock descriptors, made inheritable in the child only (so
        // no node started meanwhile inherits them); the parent's copies close with `cmd`.
        let mut cmd = Command::new(&exe);
        cmd.arg("sentinel")
            .args(args)
            .arg("--out")
            .arg(out)
            .stdin(Stdio::from(theirs))
            .stdout(Stdio::null())
            .stderr(err);
        // SAFETY: `pre_exec` is unsafe because the closure runs between fork and exec; it
        // only makes the async-signal-safe setpgid and fcntl syscalls (through nix) and
        // allocates nothing.
        unsafe {
            cmd.pre_exec(move || {
                // Its own process group: a Ctrl-C meant for the broker does not reach it.
                let _ = setpgid(Pid::from_raw(0), Pid::from_raw(0));
                for fd in &keep {
                    // The sentinel shares the run's locks: keep these across exec.
                    fcntl(fd, FcntlArg::F_SETFD(FdFlag::empty()))?;
                }
                Ok(())
            });
        }
        let child = cmd.spawn().map_err(SentinelError::Spawn)?;
        Ok(Some(Self { child, sock: File::from(ours), log }))
    }

    /// A handle the fleet tells node pids through (a duplicate of the broker's end).
    pub fn reporter(&self) -> Option<PidReporter> {
        self.sock.try_clone().ok().map(PidReporter)
    }

    /// The run's output is written (`summary.json` included): if the broker dies from here
    /// on, the sentinel cleans the namespace but leaves the output as it is.
    pub fn output_written(&self) {
        say(&self.sock, "written");
    }

    /// The run is over and cleaned up: the sentinel exits without touching anything.
    pub fn finish(self) {
        say(&self.sock, "done");
        let mut child = self.child;
        drop(self.sock);
        let _ = child.wait();
        if std::fs::metadata(&self.log).is_ok_and(|m| m.len() == 0) {
            let _ = std::fs::remove_file(&self.log);
        }
    }

    /// The sentinel's pid (tests).
    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

fn say(sock: &File, line: &str) {
    let buf = format!("{line}\n");
    // MSG_NOSIGNAL: a dead sentinel is an error (ignored: the run goes on without it), not a
    // SIGPIPE that would kill the broker.
    let _ = send(sock.as_raw_fd(), buf.as_bytes(), MsgFlags::MSG_NOSIGNAL);
}

/// Tells the sentinel the pid of every node process the fleet starts.
pub struct PidReporter(File);

impl PidReporter {
    /// A node process started (the sentinel kills it if the broker dies).
    pub fn node_started(&self, pid: u32) {
        say(&self.0, &format!("pid {pid}"));
    }
}

/// Whether `pid` is a running (not zombie) process.
fn running(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => {
            s.rsplit_once(')').and_then(|(_, r)| r.trim_start().chars().next()).is_some_and(|c| c != 'Z' && c != 'X')
        }
        Err(_) => false,
    }
}

/// Whether `pid` runs a node of run `run_id` (its command line names the run's spec file).
fn is_node_of(pid: u32, run_id: &str) -> bool {
    std::fs::read(format!("/proc/{pid}/cmdline")).map(|c| String::from_utf8_lossy(&c).contains(run_id)).unwrap_or(false)
}

/// Removes the `*.tmp` files of `dir` and of its subdirectories one level down.
fn remove_partial(dir: &Path) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else { return removed };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            if let Ok(sub) = std::fs::read_dir(&p) {
                for s in sub.flatten() {
                    if s.file_name().to_string_lossy().ends_with(".tmp") && std::fs::remove_file(s.path()).is_ok() {
                        removed.push(s.path());
                    }
                }
            }
        } else if e.file_name().to_string_lossy().ends_with(".tmp") && std::fs::remove_file(&p).is_ok() {
            removed.push(p);
        }
    }
    removed
}

/// `mlcd sentinel` (hidden): waits for the broker (or, with `host`, the `mlcd host` daemon
/// of that name) to finish or die; see the module doc. Returns the exit code: 0 when it
/// finished, 1 when the sentinel cleaned up after it.
pub fn run(run_id: &str, out: &Path, mode: &str, host: Option<&str>) -> i32 {
    // SIGINT and SIGHUP blocked (never delivered) rather than ignored: the same effect for
    // this single-threaded process, and a safe call (a disposition change is `unsafe` in nix).
    let mut ignored = SigSet::empty();
    ignored.add(Signal::SIGINT);
    ignored.add(Signal::SIGHUP);
    let _ = sigprocmask(SigmaskHow::SIG_BLOCK, Some(&ignored), None);
    let ppid = std::os::unix::process::parent_id();
    let mut pids = Vec::new();
    let mut done = false;
    let mut written = false;
    let stdin = std::io::stdin();
    for line in BufReader::new(stdin.lock()).lines() {
        let Ok(line) = line else { break };
        if line == "done" {
            done = true;
        } else if line == "written" {
            written = true;
        } else if let Some(p) = line.strip_prefix("pid ").and_then(|p| p.trim().parse::<u32>().ok()) {
            pids.push(p);
        }
    }
    if done {
        return 0;
    }
    let t0 = Instant::now();
    let who = match host {
        Some(h) => format!("the host daemon {h}"),
        None => "the broker".to_string(),
    };
    eprintln!("mlcd sentinel: {who} (pid {ppid}) of run {run_id} ended without finishing; cleaning up");
    // 1. The node processes: SIGTERM from PDEATHSIG is on its way; make it prompt.
    let nodes: Vec<u32> = pids.into_iter().filter(|&p| running(p) && is_node_of(p, run_id)).collect();
    for &p in &nodes {
        if let Ok(pid) = i32::try_from(p) {
            let _ = kill(Pid::from_raw(pid), Signal::SIGKILL); // checked above: a node of this run
        }
    }
    let deadline = Instant::now() + Duration::from_millis(1500);
    while nodes.iter().any(|&p| running(p)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    // 2. The namespace, with iceoryx2's dead-node cleanup.
    let ns = RunNamespace::from_id(&RunNamespace::base_dir(), run_id);
    let mut alive = namespace::remove_dead(&ns);
    while alive > 0 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
        alive = namespace::remove_dead(&ns);
    }
    if alive > 0 {
        eprintln!("mlcd sentinel: {alive} iceoryx2 nodes of run {run_id} are still alive; namespace kept");
    }
    // A host's part: the broker writes the run's output and names the lost host; the part's
    // logs stay where they are.
    if host.is_some() {
        eprintln!(
            "mlcd sentinel: cleaned {who}'s part {run_id} in {:.0} ms ({} node processes killed); its logs are in {}",
            t0.elapsed().as_secs_f64() * 1e3,
            nodes.len(),
            out.join("logs").display()
        );
        return 1;
    }
    // 3. The output directory: no partial file passes for a complete one.
    if written {
        eprintln!("mlcd sentinel: cleaned run {run_id}; its output was complete");
        return 1;
    }
    let removed = remove_partial(out);
    let summary = IncompleteSummary {
        mode: mode.to_string(),
        complete: false,
        runtime: IncompleteRuntime {
            run_id: run_id.to_string(),
            complete: false,
            interrupted: false,
            failure: format!(
                "the broker (pid {ppid}) died before the run ended; the sentinel removed its namespace and {} partial files",
                removed.len()
            ),
            broker_died: true,
            nodes_killed_by_sentinel: nodes.len(),
            iceoryx2_nodes_left_alive: alive,
        },
    };
    if let Err(e) = crate::output::write_json(out, SUMMARY, &summary) {
        eprintln!("mlcd sentinel: unable to write {}: {e}", out.join(SUMMARY).display());
    }
    eprintln!(
        "mlcd sentinel: cleaned run {run_id} in {:.0} ms ({} node processes killed, {} partial files removed)",
        t0.elapsed().as_secs_f64() * 1e3,
        nodes.len(),
        removed.len()
    );
    1
}
