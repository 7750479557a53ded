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
//! The sentinel runs in its own process group (a Ctrl-C meant for the broker does not reach
//! it) and ignores SIGINT/SIGHUP; it has no iceoryx2 node of its own.

use super::namespace::{self, Namespace};
use mlcd_common::naming::RunNamespace;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The name of the file the sentinel writes when it cleaned up after a dead broker.
pub const SUMMARY: &str = "summary.json";

fn flock_nb(fd: RawFd) -> bool {
    // SAFETY: flock on a valid, open file descriptor.
    unsafe { libc::flock(fd, libc::LOCK_EX | libc::LOCK_NB) == 0 }
}

/// The lock on a run's output directory (see the module doc).
pub struct OutLock {
    dir: File,
}

impl OutLock {
    /// Locks `out` (a directory that exists). Err: a message naming the directory, when
    /// another run holds it or it cannot be opened.
    pub fn take(out: &Path) -> Result<Self, String> {
        let dir = File::open(out).map_err(|e| format!("--out {}: unable to open the directory: {e}", out.display()))?;
        if !flock_nb(dir.as_raw_fd()) {
            return Err(format!(
                "--out {}: another mlcd run is writing into this directory; wait for it to end or choose another --out",
                out.display()
            ));
        }
        Ok(Self { dir })
    }

    fn fd(&self) -> RawFd {
        self.dir.as_raw_fd()
    }
}

/// The broker's side of the sentinel.
pub struct Sentinel {
    child: Child,
    sock: File,
    log: PathBuf,
}

/// A Unix stream socket pair, both ends close-on-exec.
fn socket_pair() -> std::io::Result<(OwnedFd, OwnedFd)> {
    let mut fds = [0 as RawFd; 2];
    // SAFETY: socketpair writes two descriptors into the array on success.
    let r = unsafe { libc::socketpair(libc::AF_UNIX, libc::SOCK_STREAM | libc::SOCK_CLOEXEC, 0, fds.as_mut_ptr()) };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: both descriptors were just created and are owned by nobody else.
    Ok(unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) })
}

impl Sentinel {
    /// Starts `mlcd sentinel` for the run of `nsp` writing into `out` (locked by `lock`).
    /// Its stderr goes to `<out>/logs/sentinel.log`. `None` (with a warning) when the running
    /// binary is not `mlcd` (a test harness linking the library): nothing to re-execute.
    pub fn start(nsp: &Namespace, lock: &OutLock, out: &Path, mode: &str) -> Result<Option<Self>, String> {
        let exe = std::env::current_exe().map_err(|e| format!("unable to find the mlcd executable: {e}"))?;
        if !exe.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("mlcd")) {
            eprintln!("mlcd: warning: {} is not mlcd: no sentinel for this run", exe.display());
            return Ok(None);
        }
        let (ours, theirs) = socket_pair().map_err(|e| format!("unable to create the sentinel's socket: {e}"))?;
        let log = out.join("logs").join("sentinel.log");
        let err = File::create(&log).map_err(|e| format!("unable to create {}: {e}", log.display()))?;
        let keep = [nsp.lock_fd(), lock.fd()];
        let mut cmd = Command::new(&exe);
        cmd.arg("sentinel")
            .arg("--run-id")
            .arg(&nsp.ns.run_id)
            .arg("--out")
            .arg(out)
            .arg("--mode")
            .arg(mode)
            .stdin(Stdio::from(theirs))
            .stdout(Stdio::null())
            .stderr(err);
        // SAFETY: setpgid and fcntl are async-signal-safe.
        unsafe {
            cmd.pre_exec(move || {
                libc::setpgid(0, 0);
                for fd in keep {
                    // The sentinel shares the broker's locks: keep these two across exec.
                    if libc::fcntl(fd, libc::F_SETFD, 0) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                }
                Ok(())
            });
        }
        let child = cmd.spawn().map_err(|e| format!("unable to start the sentinel: {e}"))?;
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
    // SAFETY: send on an open socket of ours; MSG_NOSIGNAL: a dead sentinel is an error
    // (ignored: the run goes on without it), not a SIGPIPE that would kill the broker.
    unsafe {
        libc::send(sock.as_raw_fd(), buf.as_ptr().cast(), buf.len(), libc::MSG_NOSIGNAL);
    }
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

/// `mlcd sentinel` (hidden): waits for the broker to finish or die; see the module doc.
/// Returns the exit code: 0 when the broker finished, 1 when it cleaned up after it.
pub fn run(run_id: &str, out: &Path, mode: &str) -> i32 {
    // SAFETY: SIG_IGN is always a valid disposition.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_IGN);
        libc::signal(libc::SIGHUP, libc::SIG_IGN);
    }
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
    eprintln!("mlcd sentinel: the broker (pid {ppid}) of run {run_id} ended without finishing; cleaning up");
    // 1. The node processes: SIGTERM from PDEATHSIG is on its way; make it prompt.
    let nodes: Vec<u32> = pids.into_iter().filter(|&p| running(p) && is_node_of(p, run_id)).collect();
    for &p in &nodes {
        // SAFETY: kill with a pid checked just above to be a node of this run.
        unsafe { libc::kill(p as libc::pid_t, libc::SIGKILL) };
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
    // 3. The output directory: no partial file passes for a complete one.
    if written {
        eprintln!("mlcd sentinel: cleaned run {run_id}; its output was complete");
        return 1;
    }
    let removed = remove_partial(out);
    let summary = serde_json::json!({
        "mode": mode,
        "complete": false,
        "runtime": {
            "run_id": run_id,
            "complete": false,
            "interrupted": false,
            "failure": format!("the broker (pid {ppid}) died before the run ended; \
                                the sentinel removed its namespace and {} partial files", removed.len()),
            "broker_died": true,
            "nodes_killed_by_sentinel": nodes.len(),
            "iceoryx2_nodes_left_alive": alive,
        },
    });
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
