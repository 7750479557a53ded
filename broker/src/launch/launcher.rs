//! The run's launcher (issue 13, start-up): one small process that forks every node process
//! of a run, so that no node pays an `execve`.
//!
//! A node process used to be the `mlcd` binary re-executed (`posix_spawn` of `mlcd node …`):
//! each of them then closed the ≈ 5 000 descriptors of the broker it inherited, ran the
//! dynamic loader and its relocations, faulted the binary's pages in and parsed the run's
//! spec — ≈ 13 ms of CPU per node on these machines, most of a 1 000-process start-up
//! (docs/scale.md, "Session 11"). Now the broker starts one process, the hidden
//! `mlcd launcher --spec FILE --logs DIR`, which reads the spec once and, single-threaded,
//! `fork`s a child for each node the broker asks for; the child runs the node at once
//! (`command::node::fly`, the same code as `mlcd node`) on the launcher's already loaded,
//! relocated and parsed memory, shared copy-on-write.
//!
//! The protocol is lines of text on two pipes (the launcher's stdin and stdout):
//! - broker → launcher: `spawn SEQ REJOIN KIND…` (`REJOIN` is 0 or 1, `KIND…` the `mlcd node`
//!   arguments of [`super::nodes::node_args`]);
//! - launcher → broker: `started SEQ PID`, `failed SEQ WHY`, and, whenever a child ends,
//!   `exit PID STATUS` (the raw `waitpid` status).
//!
//! The nodes are the launcher's children, not the broker's: the launcher reaps them (SIGCHLD
//! through a `signalfd`) and reports every exit; the broker sends its signals (the fault
//! injector's SIGKILL, SIGSTOP/SIGCONT, SIGTERM at the end) straight to the pids. Orphan
//! guard, in two links: the launcher arms `PR_SET_PDEATHSIG = SIGTERM` on the broker's thread
//! that started it and checks its parent (`command::node::follow_broker`); each child arms it
//! on the launcher and checks that the launcher is still its parent. A broker that dies —
//! SIGKILL included — so takes the launcher with it, which takes every node; the sentinel,
//! told every pid, SIGKILLs what is left. Each child runs in its own process group with
//! stdin and stdout on `/dev/null` and stderr on `<logs>/<node>.log`, and holds no descriptor
//! of the launcher (its pipes and signalfd are closed in the child).

use super::nodes::{node_args, LaunchError};
use mlcd_agents::{NodeKind, RunSpec};
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::os::fd::{AsFd, AsRawFd};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{ChildStdin, Command, ExitStatus, Stdio};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// How long the broker waits for the launcher to answer an order before it gives up.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(60);

/// What the launcher answered to one `spawn`.
type Answer = (u64, Result<u32, String>);

/// The exits the launcher reported, by pid; `gone` once the launcher itself has ended (then
/// no exit will be reported any more).
#[derive(Default)]
struct Exits {
    by_pid: Mutex<(HashMap<u32, ExitStatus>, bool)>,
}

impl Exits {
    fn lock(&self) -> std::sync::MutexGuard<'_, (HashMap<u32, ExitStatus>, bool)> {
        // Poisoned only if the reader thread panicked while inserting: the map is intact.
        self.by_pid.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// One node process the launcher forked: its pid, and where its exit status arrives.
pub struct Forked {
    pid: u32,
    exits: Arc<Exits>,
    launcher: u32,
}

impl Forked {
    /// The node's pid.
    pub fn id(&self) -> u32 {
        self.pid
    }

    /// How it ended, once the launcher has reaped it; an error when the launcher ended
    /// first (it took the node with it: `PR_SET_PDEATHSIG`).
    pub fn try_wait(&self) -> std::io::Result<Option<ExitStatus>> {
        let g = self.exits.lock();
        match (g.0.get(&self.pid), g.1) {
            (Some(st), _) => Ok(Some(*st)),
            (None, true) => Err(std::io::Error::other(format!("its launcher (pid {}) ended first", self.launcher))),
            (None, false) => Ok(None),
        }
    }

    /// Sends `sig` unless the node is known to have ended. (Between the launcher's reaping
    /// and its report reaching the broker the pid is free; the kernel hands a pid out again
    /// only after going round the whole pid space, so a signal cannot reach a stranger in
    /// that instant in practice.)
    pub fn signal(&self, sig: nix::sys::signal::Signal) {
        if matches!(self.try_wait(), Ok(None)) {
            if let Ok(pid) = i32::try_from(self.pid) {
                let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), sig);
            }
        }
    }

    /// Waits up to `limit` for the launcher's report of the node's end.
    pub fn wait_for(&self, limit: Duration) {
        let t0 = std::time::Instant::now();
        while matches!(self.try_wait(), Ok(None)) && t0.elapsed() < limit {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

/// The broker's side of a run's launcher.
pub struct Launcher {
    orders: Option<ChildStdin>,
    answers: Receiver<Answer>,
    exits: Arc<Exits>,
    pid: u32,
    seq: u64,
    /// Started the launcher and reads its reports; alive as long as the launcher, whose
    /// `PR_SET_PDEATHSIG` follows this thread (the kernel's rule: the parent *thread*).
    thread: Option<JoinHandle<()>>,
    forked: Vec<u32>,
}

impl Launcher {
    /// Starts `exe launcher --spec SPEC --logs LOGS`, in its own process group, with
    /// `broker_pid` in `MLCD_BROKER_PID`. Every descriptor of the broker must be
    /// close-on-exec by now ([`super::nodes`]): the launcher's children inherit what it holds.
    pub fn start(exe: &Path, spec_file: &Path, logs: &Path, broker_pid: u32) -> Result<Self, LaunchError> {
        let spawn_err = |source| LaunchError::Spawn { node: "(launcher)".into(), source };
        let mut cmd = Command::new(exe);
        cmd.arg("launcher").arg("--spec").arg(spec_file).arg("--logs").arg(logs);
        cmd.env(crate::command::node::BROKER_PID_ENV, broker_pid.to_string()).process_group(0);
        cmd.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::inherit());
        let (up_tx, up_rx) = std::sync::mpsc::channel::<std::io::Result<(ChildStdin, u32)>>();
        let (answer_tx, answers) = std::sync::mpsc::channel();
        let exits = Arc::new(Exits::default());
        let exits_r = exits.clone();
        let thread = std::thread::Builder::new()
            .name("mlcd-launcher".into())
            .spawn(move || {
                let mut child = match cmd.spawn() {
                    Ok(c) => c,
                    Err(e) => {
                        let _ = up_tx.send(Err(e));
                        return;
                    }
                };
                let (Some(stdin), Some(stdout)) = (child.stdin.take(), child.stdout.take()) else {
                    let _ = up_tx.send(Err(std::io::Error::other("the launcher's pipes were not created")));
                    let _ = child.kill();
                    let _ = child.wait();
                    return;
                };
                if up_tx.send(Ok((stdin, child.id()))).is_err() {
                    let _ = child.kill();
                }
                read_reports(BufReader::new(stdout), &answer_tx, &exits_r);
                exits_r.lock().1 = true;
                let _ = child.wait();
            })
            .map_err(spawn_err)?;
        let (orders, pid) = match up_rx.recv() {
            Ok(Ok(up)) => up,
            Ok(Err(e)) => return Err(spawn_err(e)),
            Err(_) => return Err(spawn_err(std::io::Error::other("the launcher thread ended"))),
        };
        Ok(Self { orders: Some(orders), answers, exits, pid, seq: 0, thread: Some(thread), forked: Vec::new() })
    }

    /// The launcher's own pid (told to the sentinel).
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Sends one `spawn` order per node of `kinds` (all at once: the launcher forks them in
    /// order, their start-ups overlap), then collects the answers, in the order of `kinds`.
    pub fn spawn_all(&mut self, kinds: &[(NodeKind, bool)]) -> Vec<Result<Forked, LaunchError>> {
        let first = self.seq;
        let mut text = String::new();
        for &(kind, rejoin) in kinds {
            text.push_str(&format!("spawn {} {} {}\n", self.seq, u8::from(rejoin), node_args(kind).join(" ")));
            self.seq += 1;
        }
        let sent = match &mut self.orders {
            Some(o) => o.write_all(text.as_bytes()).and_then(|()| o.flush()),
            None => Err(std::io::Error::other("the launcher is closed")),
        };
        let err = |kind: NodeKind, why: String| LaunchError::Spawn {
            node: kind.node_name(),
            source: std::io::Error::other(format!("the launcher (pid {}): {why}", self.pid)),
        };
        if let Err(e) = sent {
            return kinds.iter().map(|&(k, _)| Err(err(k, format!("cannot take orders: {e}")))).collect();
        }
        let mut got: Vec<Option<Result<u32, String>>> = vec![None; kinds.len()];
        let mut missing = kinds.len();
        while missing > 0 {
            match self.answers.recv_timeout(ANSWER_TIMEOUT) {
                Ok((seq, r)) => {
                    let Some(slot) = seq.checked_sub(first).and_then(|i| usize::try_from(i).ok()) else { continue };
                    if let Some(s @ None) = got.get_mut(slot) {
                        *s = Some(r);
                        missing -= 1;
                    }
                }
                Err(_) => break,
            }
        }
        got.into_iter()
            .zip(kinds)
            .map(|(r, &(kind, _))| match r {
                Some(Ok(pid)) => {
                    self.forked.push(pid);
                    Ok(Forked { pid, exits: self.exits.clone(), launcher: self.pid })
                }
                Some(Err(why)) => Err(err(kind, why)),
                None => Err(err(kind, "no answer (it ended, or took longer than a minute)".into())),
            })
            .collect()
    }
}

impl Drop for Launcher {
    /// Closes the orders: the launcher exits once its last child has. When every node has
    /// been reported ended, waits for that (a few ms); otherwise leaves the thread to reap
    /// it later, as the broker's end would (the nodes then get SIGTERM from their guard).
    fn drop(&mut self) {
        self.orders = None;
        let all_ended = {
            let g = self.exits.lock();
            g.1 || self.forked.iter().all(|p| g.0.contains_key(p))
        };
        if let (true, Some(t)) = (all_ended, self.thread.take()) {
            let _ = t.join();
        }
    }
}

/// The broker's reader of the launcher's stdout, until it closes.
fn read_reports(out: impl BufRead, answers: &Sender<Answer>, exits: &Exits) {
    for line in out.lines() {
        let Ok(line) = line else { break };
        let mut w = line.splitn(3, ' ');
        let (what, a, b) = (w.next(), w.next().and_then(|s| s.parse::<u64>().ok()), w.next().unwrap_or(""));
        match (what, a) {
            (Some("started"), Some(seq)) => {
                let r = b.trim().parse::<u32>().map_err(|_| format!("answered an unreadable pid {b:?}"));
                let _ = answers.send((seq, r));
            }
            (Some("failed"), Some(seq)) => {
                let _ = answers.send((seq, Err(b.to_string())));
            }
            (Some("exit"), Some(pid)) => {
                if let (Ok(pid), Ok(raw)) = (u32::try_from(pid), b.trim().parse::<i32>()) {
                    exits.lock().0.insert(pid, ExitStatus::from_raw(raw));
                }
            }
            _ => eprintln!("mlcd: the launcher said something unexpected: {line:?}"),
        }
    }
}

/// The `mlcd node` arguments back into a kind (the inverse of [`node_args`]).
fn parse_kind(words: &[&str]) -> Option<NodeKind> {
    match words {
        ["planner"] => Some(NodeKind::Planner),
        ["physics"] => Some(NodeKind::Physics),
        ["in-run-probe"] => Some(NodeKind::Probe),
        ["agent", id] => id.parse().ok().map(NodeKind::Agent),
        _ => None,
    }
}

/// `mlcd launcher` (hidden): the launcher process itself.
///
/// Single-threaded by construction (nothing before it starts a thread; checked, since a
/// `fork` of a threaded process may copy a lock some other thread holds). It blocks SIGCHLD
/// and waits in `poll` on its orders and a signalfd: no periodic wake-up. It returns when
/// the broker has closed the orders and every child has been reaped.
pub fn serve(spec_file: &Path, logs: &Path) -> crate::error::CmdResult {
    use crate::error::CliError;
    use anyhow::anyhow;
    use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
    use nix::sys::signal::{SigSet, SigmaskHow, Signal};
    use nix::sys::signalfd::{SfdFlags, SignalFd};

    crate::command::node::follow_broker()?;
    let threads = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find_map(|l| l.strip_prefix("Threads:").and_then(|n| n.trim().parse::<u32>().ok())));
    if threads.is_some_and(|n| n != 1) {
        return Err(CliError::failed(anyhow!(
            "the launcher must be single-threaded to fork, it has {threads:?} threads"
        )));
    }
    let spec = RunSpec::read(spec_file).map_err(CliError::bad)?;
    // Held until the launcher ends: every child inherits it (`mlcd_agents::shared::warm`).
    let _warm = mlcd_agents::shared::warm(&spec.scenario, spec.policy).map_err(CliError::bad)?;
    let mut chld = SigSet::empty();
    chld.add(Signal::SIGCHLD);
    nix::sys::signal::sigprocmask(SigmaskHow::SIG_BLOCK, Some(&chld), None)
        .map_err(|e| CliError::failed(anyhow!("block SIGCHLD: {e}")))?;
    let sfd = SignalFd::with_flags(&chld, SfdFlags::SFD_NONBLOCK | SfdFlags::SFD_CLOEXEC)
        .map_err(|e| CliError::failed(anyhow!("signalfd: {e}")))?;
    let me = std::process::id();
    let exe = std::env::args().next().unwrap_or_else(|| "mlcd".into());
    let title = |kind: NodeKind| -> Vec<String> {
        let mut w = vec![exe.clone(), "node".into(), "--spec".into(), spec_file.display().to_string()];
        w.extend(node_args(kind));
        w
    };
    let stdin = std::io::stdin();
    let mut out = std::io::stdout();
    let mut buf: Vec<u8> = Vec::new();
    let mut open = true;
    let mut children = 0usize;
    let say = |out: &mut std::io::Stdout, line: String| {
        // A broker that stopped reading is gone; its guard ends this process soon.
        let _ = out.write_all(line.as_bytes()).and_then(|()| out.flush());
    };
    while open || children > 0 {
        let (orders_ready, chld_ready) = {
            let mut fds = vec![PollFd::new(sfd.as_fd(), PollFlags::POLLIN)];
            if open {
                fds.push(PollFd::new(stdin.as_fd(), PollFlags::POLLIN));
            }
            match poll(&mut fds, PollTimeout::NONE) {
                Ok(_) => {}
                Err(nix::errno::Errno::EINTR) => continue,
                Err(e) => return Err(CliError::failed(anyhow!("poll: {e}"))),
            }
            let ready = |f: &PollFd| f.revents().is_some_and(|r| !r.is_empty());
            (fds.get(1).is_some_and(ready), fds.first().is_some_and(ready))
        };
        if chld_ready {
            while let Ok(Some(_)) = sfd.read_signal() {}
            loop {
                let mut status = 0;
                // SAFETY: waitpid with a valid out-pointer; WNOHANG never blocks.
                let pid = unsafe { libc::waitpid(-1, &mut status, libc::WNOHANG) };
                if pid <= 0 {
                    break;
                }
                children = children.saturating_sub(1);
                say(&mut out, format!("exit {pid} {status}\n"));
            }
        }
        if orders_ready {
            let mut chunk = [0u8; 64 * 1024];
            // SAFETY: read into a local buffer of the stated length from stdin, which is open.
            let n = unsafe { libc::read(stdin.as_raw_fd(), chunk.as_mut_ptr().cast(), chunk.len()) };
            match n {
                0 => open = false,
                n if n < 0 => {
                    if std::io::Error::last_os_error().kind() != std::io::ErrorKind::Interrupted {
                        open = false;
                    }
                }
                n => buf.extend_from_slice(chunk.get(..n.unsigned_abs()).unwrap_or(&[])),
            }
            while let Some(end) = buf.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = buf.drain(..=end).collect();
                let line = String::from_utf8_lossy(&line);
                let words: Vec<&str> = line.split_whitespace().collect();
                let Some((seq, rejoin, kind)) = (match words.as_slice() {
                    ["spawn", seq, rejoin, kind @ ..] => {
                        seq.parse::<u64>().ok().zip(parse_kind(kind)).map(|(s, k)| (s, *rejoin == "1", k))
                    }
                    _ => None,
                }) else {
                    eprintln!("mlcd launcher: an order it cannot read: {line:?}");
                    continue;
                };
                match fork_node(&spec, logs, (kind, &title(kind)), rejoin, me, sfd.as_raw_fd()) {
                    Ok(pid) => {
                        children += 1;
                        say(&mut out, format!("started {seq} {pid}\n"));
                    }
                    Err(why) => say(&mut out, format!("failed {seq} {why}\n")),
                }
            }
        }
    }
    Ok(crate::exit_codes::SUCCESS)
}

/// Where node `kind`'s stderr goes: `<logs>/<node>.log`, `<node>.restarted.log` for a node
/// restarted to rejoin.
pub(super) fn node_log(logs: &Path, kind: NodeKind, rejoin: bool) -> PathBuf {
    logs.join(format!("{}{}.log", kind.node_name(), if rejoin { ".restarted" } else { "" }))
}

/// Forks the process of node `kind`: creates its log file, forks, and in the child sets up
/// its descriptors, process group, orphan guard and name (`title`: the command line
/// `mlcd node` would have) and flies the node; returns its pid.
fn fork_node(
    spec: &RunSpec,
    logs: &Path,
    (kind, title): (NodeKind, &[String]),
    rejoin: bool,
    me: u32,
    sfd: i32,
) -> Result<u32, String> {
    let log_path = node_log(logs, kind, rejoin);
    let log = File::create(&log_path).map_err(|e| format!("create {}: {e}", log_path.display()))?;
    let null = File::options().read(true).write(true).open("/dev/null").map_err(|e| format!("open /dev/null: {e}"))?;
    // Nothing buffered in stdout (every report is flushed), so the child cannot repeat one.
    // SAFETY: this process is single-threaded (checked in `serve`), so the child is a
    // complete copy; it never returns from this function.
    match unsafe { nix::unistd::fork() } {
        Ok(nix::unistd::ForkResult::Parent { child }) => u32::try_from(child.as_raw()).map_err(|e| e.to_string()),
        Ok(nix::unistd::ForkResult::Child) => {
            set_title(&kind.node_name(), title);
            let code = node_child(spec, kind, rejoin, me, sfd, &log, &null);
            // `_exit`, not `exit`: the launcher's atexit handlers and stdio buffers are not
            // this process's to run or flush.
            // SAFETY: ends this process; nothing runs after it.
            unsafe { libc::_exit(code) }
        }
        Err(e) => Err(format!("fork: {e}")),
    }
}

/// Names the forked child as `ps`, `top` and `/proc` show it: its `comm` becomes `name` (at
/// most 15 bytes kept), and its command line `words` — the `mlcd node --spec FILE KIND…` it
/// would have been exec'd with — written over the launcher's own argument strings, within
/// the bytes they span (`arg_start`–`arg_end`, fields 48–49 of `/proc/self/stat`), the rest
/// zeroed; cut short if it is longer, which the launcher's longer arguments (`launcher` and
/// `--logs DIR`) make unlikely. Best effort: a field it cannot read leaves the line as is.
fn set_title(name: &str, words: &[String]) {
    if let Ok(c) = std::ffi::CString::new(name) {
        let _ = nix::sys::prctl::set_name(&c);
    }
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return };
    let Some((_, rest)) = stat.rsplit_once(')') else { return };
    // `rest` starts at field 3 (state): fields 48 and 49 are its 46th and 47th words.
    let mut f = rest.split_whitespace().skip(45).map(|w| w.parse::<usize>().ok());
    let (Some(Some(start)), Some(Some(end))) = (f.next(), f.next()) else { return };
    let Some(len) = end.checked_sub(start).filter(|&l| l > 0) else { return };
    let mut bytes: Vec<u8> = words.join("\0").into_bytes();
    bytes.resize(len, 0);
    if let Some(last) = bytes.last_mut() {
        *last = 0; // the kernel shows the whole area while its last byte is a NUL
    }
    // SAFETY: [start, end) is this process's own argument area (the kernel's record of it),
    // mapped and writable on its stack; `bytes` is exactly its length. Only this child's
    // copy is changed (the launcher's pages are copy-on-write). std's saved `argv` pointers
    // still point into the area at NUL-terminated strings, and nothing reads them now.
    unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), start as *mut u8, len) };
}

/// The forked child: its descriptors, group and guard, then the node (`command::node::fly`).
fn node_child(spec: &RunSpec, kind: NodeKind, rejoin: bool, launcher: u32, sfd: i32, log: &File, null: &File) -> i32 {
    use nix::sys::signal::{SigSet, SigmaskHow, Signal};
    let mut chld = SigSet::empty();
    chld.add(Signal::SIGCHLD);
    let set_up = nix::sys::signal::sigprocmask(SigmaskHow::SIG_UNBLOCK, Some(&chld), None)
        .and_then(|()| nix::unistd::dup2_stdin(null))
        .and_then(|()| nix::unistd::dup2_stdout(null))
        .and_then(|()| nix::unistd::dup2_stderr(log))
        .and_then(|()| nix::unistd::setpgid(nix::unistd::Pid::from_raw(0), nix::unistd::Pid::from_raw(0)));
    // SAFETY: closes, in this child only, the launcher's signalfd and the two descriptors
    // just duplicated onto 0–2; the child never drops the `File`s that own the latter
    // (it ends in `_exit`), so nothing closes them twice.
    unsafe {
        libc::close(sfd);
        libc::close(log.as_raw_fd());
        libc::close(null.as_raw_fd());
    }
    if let Err(e) = set_up {
        eprintln!("mlcd: node {}: unable to set up its process: {e}", kind.node_name());
        return crate::exit_codes::RUN_FAILED;
    }
    if let Err(e) = crate::command::node::follow_parent(launcher, "the launcher") {
        eprintln!("mlcd: node {}: {e}", kind.node_name());
        return crate::exit_codes::RUN_FAILED;
    }
    match crate::command::node::fly(spec, kind, rejoin, None) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("mlcd: {e}");
            e.exit_code()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_reads_back_from_its_node_arguments() {
        for kind in [NodeKind::Planner, NodeKind::Physics, NodeKind::Probe, NodeKind::Agent(0), NodeKind::Agent(4711)] {
            let args = node_args(kind);
            let words: Vec<&str> = args.iter().map(String::as_str).collect();
            assert_eq!(parse_kind(&words), Some(kind), "{args:?}");
        }
        assert_eq!(parse_kind(&["agent", "x"]), None);
        assert_eq!(parse_kind(&["agent"]), None);
        assert_eq!(parse_kind(&["pilot"]), None);
    }

    #[test]
    fn reports_become_answers_and_exit_statuses() {
        let (tx, rx) = std::sync::mpsc::channel();
        let exits = Exits::default();
        let text = "started 0 4242\nfailed 1 fork: EAGAIN\nexit 4242 9\nexit 77 256\n";
        read_reports(text.as_bytes(), &tx, &exits);
        assert_eq!(rx.try_recv().ok(), Some((0, Ok(4242))));
        assert_eq!(rx.try_recv().ok(), Some((1, Err("fork: EAGAIN".to_string()))));
        let g = exits.lock();
        assert_eq!(g.0.get(&4242).and_then(|s| s.signal()), Some(9), "killed by SIGKILL");
        assert_eq!(g.0.get(&77).and_then(|s| s.code()), Some(1), "exited with 1");
    }
}
