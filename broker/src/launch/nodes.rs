//! Starting the nodes of a run as OS processes or as threads of the broker, and
//! supervising them.
//!
//! Process mode: every node process is forked by the run's [`Launcher`] (`launch::launcher`,
//! issue 13), one small process the broker starts first, which reads the spec once and forks
//! a child per node that runs `mlcd node`'s code at once: no node pays an `execve`, the
//! dynamic loader or a parse of the spec. The orphan guard is `PR_SET_PDEATHSIG = SIGTERM`
//! in two links (broker → launcher → node), each checked against its parent's pid; the
//! sentinel is told every pid. No descriptor of the broker reaches a node: every one is
//! close-on-exec when the launcher is started ([`close_on_exec_all`]: iceoryx2 opens its
//! files and sockets without `O_CLOEXEC`), and the launcher's own pipes are closed in each
//! child (checked by `tests/tests/run_cleanup.rs`'s descriptor test).

use super::launcher::{node_log, Forked, Launcher};
use mlcd_agents::ipc::{KillState, KillSwitch};
use mlcd_agents::{run_node, NodeKind, Profile, RunSpec, StopFlag};
use nix::sys::signal::Signal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;

/// How the nodes run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// One OS process per node.
    Process,
    /// One thread per node, inside the broker.
    Thread,
}

impl Mode {
    /// The name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Process => "process",
            Mode::Thread => "thread",
        }
    }
}

/// Why nodes could not be started.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// `current_exe` failed.
    #[error("unable to find the mlcd executable to re-execute: {0}")]
    Exe(std::io::Error),
    /// Spawning failed.
    #[error("unable to start node {node}: {source}")]
    Spawn {
        /// The node.
        node: String,
        /// Why.
        source: std::io::Error,
    },
    /// A node on another host could not be restarted (issue 15).
    #[error("unable to restart node {node}: {why}")]
    Remote {
        /// The node.
        node: String,
        /// Why (its host is gone, …).
        why: String,
    },
}

/// What the fleet asks of a node that runs on another host (issue 15).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RemoteOrder {
    /// SIGKILL.
    Kill,
    /// SIGSTOP.
    Stop,
    /// SIGCONT.
    Cont,
    /// Start it again with REJOIN (its predecessor is dead and cleaned on its host).
    Respawn,
}

/// The nodes of a run that run on `mlcd host` daemons (issue 15, `hosts::remote`): the fleet
/// hands them the fault injector's orders and learns their deaths from their hosts.
pub trait RemoteNodes: Send {
    /// Sends `order` for `kind` to its host; an error when the host cannot take it (gone).
    fn order(&mut self, kind: NodeKind, order: RemoteOrder) -> Result<(), String>;
    /// The deaths by a signal the hosts reported since the last call (a node killed, crashed,
    /// or lost with its host), each with what confirmed it.
    fn deaths(&mut self) -> Vec<(NodeKind, &'static str)>;
}

/// A node of the fleet that runs on another host, as the broker knows it.
struct FarNode {
    kind: NodeKind,
    alive: bool,
    killed: bool,
    stopped: bool,
}

enum Handle {
    Process(Forked),
    /// The thread and its kill switch (thread mode's SIGKILL).
    Thread(Option<JoinHandle<Result<Profile, mlcd_agents::NodeError>>>, Arc<KillSwitch>),
}

/// One started node.
pub struct Started {
    /// What it runs.
    pub kind: NodeKind,
    handle: Handle,
    /// Its log file (process mode).
    pub log: Option<PathBuf>,
    /// How it ended, once it has.
    pub exit: Option<Result<(), String>>,
    /// The fault injector killed it.
    pub killed: bool,
}

impl Started {
    /// SIGKILL (process mode) or the kill switch (thread mode).
    fn hit(&mut self) {
        match &mut self.handle {
            // SIGKILL; an error only when it has already been reaped (then it is dead anyway).
            Handle::Process(f) => f.signal(Signal::SIGKILL),
            Handle::Thread(_, switch) => switch.request(),
        }
        self.killed = true;
    }

    /// A killed thread stopped at its crash point: let it drop what it abandoned, join it.
    fn release_if_crashed(&mut self) {
        let Handle::Thread(h, switch) = &mut self.handle else { return };
        if !self.killed || switch.state() != KillState::Crashed {
            return;
        }
        switch.release();
        if let Some(h) = h.take() {
            let _ = h.join(); // returns NodeError::Killed: the fault, already recorded
        }
    }
}

/// Marks every descriptor of the broker from 3 up close-on-exec, so no spawned node inherits
/// one. iceoryx2 opens its service, node and port-tag files and its event sockets without
/// `O_CLOEXEC`: without this each node held every such descriptor the broker had open when
/// it was spawned (hundreds at 250 agents, thousands at 1000). The broker itself never
/// passes a descriptor to a node (the sentinel, started before any node, gets its two lock
/// descriptors in its own `pre_exec`). One `close_range(3, ~0, CLOSE_RANGE_CLOEXEC)` call
/// (Linux ≥ 5.11; through libc: nix 0.30 has no `close_range`); on older kernels a walk of
/// `/proc/self/fd`.
fn close_on_exec_all() {
    // SAFETY: close_range with CLOSE_RANGE_CLOEXEC closes nothing; it only sets the
    // close-on-exec flag of open descriptors of this process.
    let r = unsafe { libc::syscall(libc::SYS_close_range, 3u32, u32::MAX, libc::CLOSE_RANGE_CLOEXEC) };
    if r == 0 {
        return;
    }
    let Ok(dir) = std::fs::read_dir("/proc/self/fd") else { return };
    let fds: Vec<i32> = dir.flatten().filter_map(|e| e.file_name().to_str().and_then(|n| n.parse().ok())).collect();
    for fd in fds.into_iter().filter(|&fd| fd > 2) {
        // SAFETY: the descriptor is only borrowed for the fcntl; one closed meanwhile (the
        // directory's own) fails with EBADF, which is ignored.
        let bfd = unsafe { std::os::fd::BorrowedFd::borrow_raw(fd) };
        let _ = nix::fcntl::fcntl(bfd, nix::fcntl::FcntlArg::F_SETFD(nix::fcntl::FdFlag::FD_CLOEXEC));
    }
}

/// Process mode: the run's [`Launcher`], the directory of the nodes' logs (the one it was
/// started with), and the sentinel to tell every pid.
struct ProcessSpawner {
    launcher: Launcher,
    logs: PathBuf,
    reporter: Option<super::sentinel::PidReporter>,
}

impl ProcessSpawner {
    /// Starts the nodes of `kinds` (each with whether it rejoins), in that order; on a
    /// failure the nodes started already are killed and reaped (they would wait for a run
    /// that never comes) and the first error is returned.
    fn spawn(&mut self, kinds: &[(NodeKind, bool)]) -> Result<Vec<Started>, LaunchError> {
        let mut nodes = Vec::with_capacity(kinds.len());
        let mut first_err = None;
        for (r, &(kind, rejoin)) in self.launcher.spawn_all(kinds).into_iter().zip(kinds) {
            match r {
                Ok(f) => {
                    if let Some(rep) = &self.reporter {
                        rep.node_started(f.id());
                    }
                    let log = Some(node_log(&self.logs, kind, rejoin));
                    nodes.push(Started { kind, handle: Handle::Process(f), log, exit: None, killed: false });
                }
                Err(e) => {
                    first_err.get_or_insert(e);
                }
            }
        }
        match first_err {
            None => Ok(nodes),
            Some(e) => {
                for n in &mut nodes {
                    n.hit();
                    if let Handle::Process(f) = &n.handle {
                        f.wait_for(std::time::Duration::from_secs(5));
                    }
                }
                Err(e)
            }
        }
    }
}

/// Every node of a run.
pub struct Fleet {
    /// The nodes, planner and physics first.
    pub nodes: Vec<Started>,
    stop: StopFlag,
    /// Profiles returned by thread-mode nodes.
    pub profiles: Vec<Profile>,
    mode: Mode,
    /// The run's spec, one copy shared by every node thread (thread mode; issue 13: a copy
    /// per thread held N scenarios of N agents each).
    spec: Arc<RunSpec>,
    /// Process mode: the launcher that forks the node processes.
    procs: Option<ProcessSpawner>,
    deaths: Vec<(NodeKind, bool)>,
    deferred: Vec<NodeKind>,
    /// Issue 15: the nodes on other hosts and how to reach them.
    remote: Option<Box<dyn RemoteNodes>>,
    far: Vec<FarNode>,
    /// What confirmed each remote death, until the supervisor asks ([`Fleet::remote_death`]).
    far_confirmed: Vec<(NodeKind, &'static str)>,
}

/// The node list of a run: planner, physics, then every agent in dense order.
pub fn kinds(ids: &[u32]) -> Vec<NodeKind> {
    let mut v = vec![NodeKind::Planner, NodeKind::Physics];
    v.extend(ids.iter().map(|&id| NodeKind::Agent(id)));
    v
}

/// The `mlcd node` arguments of a kind.
pub fn node_args(kind: NodeKind) -> Vec<String> {
    match kind {
        NodeKind::Planner => vec!["planner".into()],
        NodeKind::Physics => vec!["physics".into()],
        NodeKind::Agent(id) => vec!["agent".into(), id.to_string()],
        NodeKind::Probe => vec!["in-run-probe".into()],
    }
}

impl Fleet {
    /// Starts every node. Process mode: the run's launcher first (`exe launcher --spec FILE
    /// --logs DIR`), which forks one process per node with stderr to `<logs>/<node>.log`.
    pub fn start(
        mode: Mode,
        spec: &RunSpec,
        spec_file: &Path,
        logs: &Path,
        kinds: &[NodeKind],
        reporter: Option<super::sentinel::PidReporter>,
    ) -> Result<Self, LaunchError> {
        // The launcher inherits what the broker holds when it starts, and every node what
        // the launcher holds: close-on-exec everything first. (A run whose nodes are all on
        // other hosts starts none.)
        let procs = match mode {
            Mode::Process if !kinds.is_empty() => {
                close_on_exec_all();
                let exe = std::env::current_exe().map_err(LaunchError::Exe)?;
                let launcher = Launcher::start(&exe, spec_file, logs, std::process::id())?;
                if let Some(r) = &reporter {
                    r.node_started(launcher.pid());
                }
                Some(ProcessSpawner { launcher, logs: logs.to_path_buf(), reporter })
            }
            _ => None,
        };
        let mut fleet = Self {
            nodes: Vec::new(),
            stop: StopFlag::new(),
            profiles: Vec::new(),
            deaths: Vec::new(),
            deferred: Vec::new(),
            remote: None,
            far: Vec::new(),
            far_confirmed: Vec::new(),
            mode,
            spec: Arc::new(spec.clone()),
            procs,
        };
        match &mut fleet.procs {
            Some(p) => {
                let all: Vec<(NodeKind, bool)> = kinds.iter().map(|&k| (k, false)).collect();
                fleet.nodes = p.spawn(&all)?;
            }
            None if mode == Mode::Thread => {
                for &kind in kinds {
                    let started = fleet.spawn(kind, false)?;
                    fleet.nodes.push(started);
                }
            }
            None => {}
        }
        Ok(fleet)
    }

    fn spawn(&mut self, kind: NodeKind, rejoin: bool) -> Result<Started, LaunchError> {
        if self.mode == Mode::Process {
            let Some(p) = &mut self.procs else {
                return Err(LaunchError::Spawn {
                    node: kind.node_name(),
                    source: std::io::Error::other("no launcher: this run started no node process here"),
                });
            };
            let mut v = p.spawn(&[(kind, rejoin)])?;
            return v.pop().ok_or_else(|| LaunchError::Spawn {
                node: kind.node_name(),
                source: std::io::Error::other("the launcher answered nothing"),
            });
        }
        let name = kind.node_name();
        let spec = self.spec.clone();
        let switch = Arc::new(KillSwitch::default());
        let stop = self.stop.for_thread(switch.clone(), rejoin);
        let h = std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || run_node::<mlcd_agents::ipc::LocalSvc>(&spec, kind, &stop))
            .map_err(|source| LaunchError::Spawn { node: name.clone(), source })?;
        Ok(Started { kind, handle: Handle::Thread(Some(h), switch), log: None, exit: None, killed: false })
    }

    /// How the nodes run.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Fault injection: SIGKILL to the node's OS process (process mode); in thread mode its
    /// kill switch, so the thread stops abruptly at its next wake-up (which the supervisor
    /// rings) and abandons its iceoryx2 node ([`KillSwitch`]).
    ///
    /// A kill of a node that is dead already (killed and not yet replaced) is *deferred*: it
    /// hits the next replacement the moment [`Fleet::respawn`] starts it — before it has an
    /// iceoryx2 node, the hardest interleaving for the supervisor — or, when no replacement
    /// comes, the supervisor records it as a kill of a dead target
    /// ([`Fleet::cancel_deferred`]). Returns false only when no node of `kind` was ever started.
    pub fn kill(&mut self, kind: NodeKind) -> bool {
        let Some(n) = self.nodes.iter_mut().find(|n| n.kind == kind && n.exit.is_none() && !n.killed) else {
            if let Some(r) = self.far.iter_mut().rev().find(|r| r.kind == kind && r.alive && !r.killed) {
                if let Some(remote) = &mut self.remote {
                    if let Err(e) = remote.order(kind, RemoteOrder::Kill) {
                        eprintln!("mlcd: kill {}: {e}", kind.node_name());
                    }
                }
                r.killed = true;
                return true;
            }
            if self.nodes.iter().any(|n| n.kind == kind) || self.far.iter().any(|r| r.kind == kind) {
                self.deferred.push(kind);
                return true;
            }
            return false;
        };
        n.hit();
        true
    }

    /// Kills deferred for `kind` and not carried out (no replacement came): forgets them and
    /// returns how many there were.
    pub fn cancel_deferred(&mut self, kind: NodeKind) -> usize {
        let before = self.deferred.len();
        self.deferred.retain(|&k| k != kind);
        before - self.deferred.len()
    }

    /// Kinds with a deferred kill.
    pub fn deferred(&self) -> &[NodeKind] {
        &self.deferred
    }

    /// Hang injection: SIGSTOP to the node's process (process mode), or its thread blocks at
    /// its next wake-up until `until` (thread mode; the supervisor rings it). False when the
    /// node is not running.
    pub fn stop(&mut self, kind: NodeKind, until: std::time::Instant) -> bool {
        let Some(n) = self.nodes.iter_mut().find(|n| n.kind == kind && n.exit.is_none() && !n.killed) else {
            let Some(r) = self.far.iter_mut().rev().find(|r| r.kind == kind && r.alive && !r.killed) else {
                return false;
            };
            let Some(remote) = &mut self.remote else { return false };
            if remote.order(kind, RemoteOrder::Stop).is_err() {
                return false;
            }
            r.stopped = true;
            return true;
        };
        match &n.handle {
            Handle::Process(f) => f.signal(Signal::SIGSTOP),
            Handle::Thread(_, switch) => switch.pause(until),
        }
        true
    }

    /// The end of a hang: SIGCONT (process mode), or the thread's pause is lifted.
    pub fn cont(&mut self, kind: NodeKind) {
        for r in self.far.iter_mut().filter(|r| r.kind == kind && r.stopped) {
            r.stopped = false;
            if let (true, Some(remote)) = (r.alive, &mut self.remote) {
                let _ = remote.order(kind, RemoteOrder::Cont);
            }
        }
        for n in self.nodes.iter_mut().filter(|n| n.kind == kind && n.exit.is_none()) {
            match &n.handle {
                Handle::Process(f) => f.signal(Signal::SIGCONT),
                Handle::Thread(_, switch) => switch.resume(),
            }
        }
    }

    /// Nodes that are stopped now: process state `T` in `/proc/<pid>/stat` (an injected stop
    /// or anyone's SIGSTOP), or a paused thread.
    pub fn stopped(&self) -> Vec<NodeKind> {
        let far = self.far.iter().filter(|r| r.alive && !r.killed && r.stopped).map(|r| r.kind);
        self.nodes
            .iter()
            .filter(|n| n.exit.is_none() && !n.killed)
            .filter(|n| match &n.handle {
                Handle::Process(c) => std::fs::read_to_string(format!("/proc/{}/stat", c.id()))
                    .ok()
                    .and_then(|s| s.rsplit_once(')').and_then(|(_, r)| r.trim_start().chars().next()))
                    .is_some_and(|c| c == 'T' || c == 't'),
                Handle::Thread(_, switch) => switch.paused(),
            })
            .map(|n| n.kind)
            .chain(far)
            .collect()
    }

    /// Thread mode, the cleanup of a dead node: lets the killed thread of `kind` drop the
    /// iceoryx2 node and ports it abandoned, and joins it. (Process mode cleans with
    /// iceoryx2's `try_remove_stale_resources` instead; nothing to do here.)
    pub fn release(&mut self, kind: NodeKind) {
        self.nodes.iter_mut().filter(|n| n.kind == kind).for_each(Started::release_if_crashed);
    }

    /// Releases every killed thread not yet cleaned (end of a run).
    fn release_all(&mut self) {
        self.nodes.iter_mut().for_each(Started::release_if_crashed);
    }

    /// Restart policy: starts `kind` again (the same `mlcd node …` command, with
    /// [`mlcd_agents::spec::REJOIN_ENV`] set when `rejoin`; not before the clock started)
    /// after its dead predecessor was cleaned. A node on another host always rejoins.
    /// A kill deferred for `kind` ([`Fleet::kill`]) hits the replacement at once; returns
    /// whether one did.
    pub fn respawn(&mut self, kind: NodeKind, rejoin: bool) -> Result<bool, LaunchError> {
        if self.is_remote(kind) {
            return self.respawn_far(kind);
        }
        let mut started = self.spawn(kind, rejoin)?;
        let hit = match self.deferred.iter().position(|&k| k == kind) {
            Some(i) => {
                self.deferred.remove(i);
                started.hit();
                true
            }
            None => false,
        };
        self.nodes.push(started);
        Ok(hit)
    }

    /// Issue 15: the nodes of `kinds` run on other hosts, reached through `remote`.
    pub fn attach_remote(&mut self, remote: Box<dyn RemoteNodes>, kinds: &[NodeKind]) {
        self.far = kinds.iter().map(|&kind| FarNode { kind, alive: true, killed: false, stopped: false }).collect();
        self.remote = Some(remote);
    }

    /// Whether `kind` runs on another host.
    pub fn is_remote(&self, kind: NodeKind) -> bool {
        self.far.iter().any(|r| r.kind == kind)
    }

    /// What confirmed the last remote death of `kind` (its host's iceoryx2 listing, its
    /// reaping, or the host's loss); `None` when it is not a remote death.
    pub fn remote_death(&self, kind: NodeKind) -> Option<&'static str> {
        self.far_confirmed.iter().rev().find(|c| c.0 == kind).map(|c| c.1)
    }

    fn respawn_far(&mut self, kind: NodeKind) -> Result<bool, LaunchError> {
        let node = kind.node_name();
        let Some(remote) = &mut self.remote else {
            return Err(LaunchError::Remote { node, why: "no host".into() });
        };
        remote.order(kind, RemoteOrder::Respawn).map_err(|why| LaunchError::Remote { node, why })?;
        let mut r = FarNode { kind, alive: true, killed: false, stopped: false };
        let hit = match self.deferred.iter().position(|&k| k == kind) {
            Some(i) => {
                self.deferred.remove(i);
                let _ = remote.order(kind, RemoteOrder::Kill);
                r.killed = true;
                true
            }
            None => false,
        };
        self.far.push(r);
        Ok(hit)
    }

    /// Remote deaths reported by their hosts: recorded like reaped children.
    fn poll_far(&mut self) {
        let Some(remote) = &mut self.remote else { return };
        for (kind, by) in remote.deaths() {
            if let Some(r) = self.far.iter_mut().rev().find(|r| r.kind == kind && r.alive) {
                r.alive = false;
                r.stopped = false;
                self.deaths.push((kind, r.killed));
                self.far_confirmed.push((kind, by));
            }
        }
    }

    /// Nodes that ended by a signal (SIGKILL by the fault injector, or a crash) since the
    /// last call: (kind, whether the injector killed it). Collected by [`Fleet::poll`].
    pub fn take_deaths(&mut self) -> Vec<(NodeKind, bool)> {
        std::mem::take(&mut self.deaths)
    }

    /// OS process ids of the children (empty in thread mode).
    pub fn pids(&self) -> Vec<u32> {
        self.nodes
            .iter()
            .filter_map(|n| match &n.handle {
                Handle::Process(c) => Some(c.id()),
                Handle::Thread(..) => None,
            })
            .collect()
    }

    /// The pid of the launcher that forks the node processes (process mode, once started).
    pub fn launcher_pid(&self) -> Option<u32> {
        self.procs.as_ref().map(|p| p.launcher.pid())
    }

    /// Collects the nodes that have ended; returns the first failure among them (a node that
    /// ended with an error, or was killed, before being asked to stop).
    pub fn poll(&mut self) -> Option<String> {
        self.poll_far();
        let mut failure = None;
        for n in &mut self.nodes {
            if n.exit.is_some() {
                continue;
            }
            let ended: Option<Result<(), String>> = match &mut n.handle {
                Handle::Process(c) => match c.try_wait() {
                    Ok(Some(st)) if st.success() => Some(Ok(())),
                    Ok(Some(st)) if std::os::unix::process::ExitStatusExt::signal(&st).is_some() => {
                        // Killed by a signal: a fault the run survives, not a failure of the run.
                        self.deaths.push((n.kind, n.killed));
                        n.exit = Some(Err(format!("killed ({st})")));
                        continue;
                    }
                    Ok(Some(st)) => Some(Err(format!("exited with {st}"))),
                    Ok(None) => None,
                    Err(e) => Some(Err(format!("cannot be waited for: {e}"))),
                },
                Handle::Thread(_, switch) if switch.state() == KillState::Crashed => {
                    // Stopped at its crash point: dead, its node abandoned until released.
                    self.deaths.push((n.kind, n.killed));
                    n.exit = Some(Err("killed (thread stopped at its crash point)".into()));
                    continue;
                }
                Handle::Thread(h, _) => {
                    if h.as_ref().is_some_and(|h| h.is_finished()) {
                        let Some(h) = h.take() else { unreachable!("checked") };
                        Some(match h.join() {
                            Ok(Ok(p)) => {
                                self.profiles.push(p);
                                Ok(())
                            }
                            Ok(Err(e)) => Err(e.to_string()),
                            Err(_) => Err("panicked".into()),
                        })
                    } else {
                        None
                    }
                }
            };
            if let Some(r) = ended {
                if let Err(why) = &r {
                    if failure.is_none() {
                        let hint =
                            n.log.as_ref().map(|l| format!(" (its stderr is in {})", l.display())).unwrap_or_default();
                        failure = Some(format!("node {} {why}{hint}", n.kind.node_name()));
                    }
                }
                n.exit = Some(r);
            }
        }
        failure
    }

    /// Number of nodes still running.
    pub fn running(&self) -> usize {
        self.nodes.iter().filter(|n| n.exit.is_none()).count()
    }

    /// Thread mode: sets the stop flag every node checks at each wake-up.
    pub fn stop_threads(&self) {
        self.stop.set();
    }

    /// Process mode: sends `sig` to every child still running.
    pub fn signal(&self, sig: Signal) {
        for n in &self.nodes {
            if let (Handle::Process(f), None) = (&n.handle, &n.exit) {
                f.signal(sig);
            }
        }
    }

    /// Waits until every node has ended: control STOP was already sent; after `grace` the
    /// stragglers get SIGTERM (and the thread stop flag), after `2·grace` SIGKILL.
    pub fn wait_all(&mut self, grace: std::time::Duration) {
        // A stopped node cannot act on STOP (nor on SIGTERM): continue every one first.
        self.signal(Signal::SIGCONT);
        for n in &self.nodes {
            if let Handle::Thread(_, switch) = &n.handle {
                switch.resume();
            }
        }
        let t0 = std::time::Instant::now();
        let mut termed = false;
        let mut killed = false;
        while self.running() > 0 {
            self.poll();
            if !termed && t0.elapsed() > grace {
                self.stop_threads();
                self.signal(Signal::SIGTERM);
                termed = true;
            }
            if !killed && t0.elapsed() > 2 * grace {
                self.signal(Signal::SIGKILL);
                killed = true;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        self.release_all();
    }
}
