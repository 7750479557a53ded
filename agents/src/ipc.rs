//! The iceoryx2 plumbing every node shares: node creation inside the run's namespace, typed
//! inboxes that detect lost samples, the control channel, the wait loop and the profile.

use crate::spec::{NodeKind, RunSpec};
use crate::step::feed::Feed;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use mlcd_common::naming::topics;
use mlcd_common::wire::{control, monotonic_ns, AppliedMsg, ControlMsg, JetMsg, PlanMsg};
use std::fmt::Debug;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// The iceoryx2 service variant of process mode (one OS process per node) and of hosts:
/// inter-process shared memory, named in the run's namespace. The node code is generic over
/// the variant (`S: iceoryx2::service::Service`); this is its default.
pub type Svc = ipc::Service;

/// The iceoryx2 service variant of thread mode: every node is a thread of the broker's one
/// process, so its services are process-local (`iceoryx2::service::local::Service`: heap
/// storage, no files, nothing in /dev/shm) — still iceoryx2's zero-copy publish/subscribe
/// and events, through the same node code.
pub type LocalSvc = local::Service;

/// The variant of a host gateway's inbound ports (issue 15, hostfast): the very services of
/// [`Svc`] (same storage, shared memory and events, so it talks to every node's ports), with
/// thread-safe ports, so that zenoh's receive task can publish and ring from its subscriber
/// callback.
pub type SyncSvc = ipc_threadsafe::Service;

/// A listener as the WaitSet takes it (a descriptor it can multiplex).
pub trait Mux: SynchronousMultiplexing + Debug {}
impl<T: SynchronousMultiplexing + Debug> Mux for T {}

/// The iceoryx2 service variants the nodes run on ([`Svc`], [`LocalSvc`]): an iceoryx2
/// [`Service`] whose listeners a [`WaitSet`] can attach. (iceoryx2 states that bound on the
/// event implementation, which a generic caller could only repeat everywhere; this trait
/// names it once.)
pub trait Transport: Service {
    /// Whether every node of the run shares one process (thread mode). Then control reaches
    /// a node through its own wake-up event (id [`events::CONTROL`], rung by the broker)
    /// instead of a control listener of its own: a listener of the process-local variant is
    /// a socketpair (2 descriptors) and each notifier connected to it a duplicate (1 more),
    /// which at thousands of threads in one process is what the open-file limit counts.
    const SHARED_PROCESS: bool;
    /// The listener as the WaitSet attaches it.
    fn mux(l: &Listener<Self>) -> &dyn Mux;
}

impl Transport for Svc {
    const SHARED_PROCESS: bool = false;
    fn mux(l: &Listener<Self>) -> &dyn Mux {
        l
    }
}

impl Transport for SyncSvc {
    const SHARED_PROCESS: bool = false;
    fn mux(l: &Listener<Self>) -> &dyn Mux {
        l
    }
}

impl Transport for LocalSvc {
    const SHARED_PROCESS: bool = true;
    fn mux(l: &Listener<Self>) -> &dyn Mux {
        l
    }
}

/// Event ids used on the wake-up services.
pub mod events {
    /// New data: inputs of a tick (agents, physics), telemetry (broker), an ack (planner).
    pub const DATA: usize = 0;
    /// A node has opened every port (broker's wake service).
    pub const READY: usize = 1;
    /// A notifier's node died and was cleaned up (iceoryx2's `notifier_dead_event`).
    pub const NOTIFIER_DEAD: usize = 2;
    /// Control message.
    pub const CONTROL: usize = 3;
    /// The largest id above: thread mode's event services are created with it as their
    /// `event_id_max_value` (issue 13, session 8). A listener's every wake-up drains its
    /// service's counting bit set, one atomic swap per possible id: with iceoryx2's default
    /// (255) that is 256 swaps, ≈ 2.3 % of the CPU of a 5 000-agent realtime thread-mode run
    /// (`perf annotate`: half of [`wait_listener`]'s own time, where the drain is inlined);
    /// with 3, four.
    pub const MAX: usize = CONTROL;
}

/// Answers one node → broker connection of the `applied` service (fault notices applied)
/// holds in thread mode, with safe overflow: there every connection is one node's, and the
/// broker keeps only each node's newest `seq` (issue 13: 4 (N + 2) per connection was most of
/// thread mode's memory at 1 000 agents).
pub const APPLIED_BUFFER: usize = 4;

/// The `applied` service's subscriber buffer for a run of `n` agents on transport `S`; every
/// subscriber of the service (the broker, a host's gateway-out) asks for it and the service
/// allows no more (`broker/src/launch/services.rs`). Thread mode: [`APPLIED_BUFFER`]. Process
/// mode keeps 4 (N + 2): across hosts the broker's site gateway-in publishes every remote
/// node's answers through *one* connection, and a host's gateway-out receives its nodes' answers
/// between two zenoh deliveries, so one connection may carry the answers of all N + 2 nodes at
/// once (with 4, a lost host's notices lost the planner's answer and the run failed).
pub fn applied_buffer<S: Transport>(n: usize) -> usize {
    if S::SHARED_PROCESS {
        APPLIED_BUFFER
    } else {
        4 * (n + 2)
    }
}

/// Safety-net wake-up of every wait loop: even a thread whose signal went to another
/// thread sees a termination request within this time.
pub const SAFETY_INTERVAL: Duration = Duration::from_millis(500);

/// What can go wrong in a node. Messages name the node, the operation and why.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// An iceoryx2 operation failed.
    #[error("{node}: unable to {what}: {reason}")]
    Ipc {
        /// The node.
        node: String,
        /// The operation (names the service).
        what: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// Lockstep: a sample was lost (the tick numbers of an input are not consecutive).
    #[error(
        "{node}: lost samples from {from}: expected tick {expected}, received tick {got} \
         (subscriber buffer too small for the lockstep window?)"
    )]
    SampleLost {
        /// The node.
        node: String,
        /// The input.
        from: String,
        /// The tick that should have come.
        expected: u64,
        /// The tick that came.
        got: u64,
    },
    /// Thread mode: the fault injector killed this node ([`KillSwitch`]).
    #[error("{node}: killed by the fault injector")]
    Killed {
        /// The node.
        node: String,
    },
    /// The scenario or run spec is unusable.
    #[error("{node}: {what}")]
    Setup {
        /// The node.
        node: String,
        /// What.
        what: String,
    },
}

/// Maps an iceoryx2 error to [`NodeError::Ipc`]. The message is only formatted when there
/// is an error: this sits on every receive of the hot loop.
pub fn ipc_err<'a, E: Debug, D: std::fmt::Display + 'a>(node: &'a str, what: D) -> impl FnOnce(E) -> NodeError + 'a {
    move |e| NodeError::Ipc { node: node.to_string(), what: what.to_string(), reason: format!("{e:?}") }
}

/// What the broker can tell a node without iceoryx2: stop (thread mode; process mode uses
/// SIGTERM/SIGINT, which iceoryx2's wait calls report), rejoin a run in progress (restart
/// policy), and — thread mode's SIGKILL — die at once ([`KillSwitch`]).
#[derive(Debug, Clone, Default)]
pub struct StopFlag {
    stop: Arc<AtomicBool>,
    kill: Option<Arc<KillSwitch>>,
    rejoin: bool,
}

impl StopFlag {
    /// A flag that is not set.
    pub fn new() -> Self {
        Self::default()
    }
    /// Sets it.
    pub fn set(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }
    /// Whether it is set.
    pub fn is_set(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }
    /// The same stop flag for one thread-mode node, with a kill switch of its own.
    pub fn for_thread(&self, switch: Arc<KillSwitch>, rejoin: bool) -> Self {
        Self { stop: self.stop.clone(), kill: Some(switch), rejoin }
    }
    /// The same flag, marked as a node that rejoins a run in progress.
    pub fn rejoining(mut self, rejoin: bool) -> Self {
        self.rejoin = rejoin;
        self
    }
    /// Whether the node runs as a thread of the broker (it has a kill switch of its own).
    pub fn is_thread(&self) -> bool {
        self.kill.is_some()
    }
    /// Whether the node rejoins a run in progress (a restarted node: its first inputs are of
    /// some tick > 0). Process mode: [`crate::spec::REJOIN_ENV`] is set.
    pub fn rejoin(&self) -> bool {
        self.rejoin
    }
}

/// Thread mode's stand-in for SIGKILL (issue 5).
///
/// A thread cannot be killed from outside, so the fault injector *requests* the kill and the
/// node's thread stops abruptly at its next wake-up ([`wait_watching`] checks first thing,
/// before anything more is published): it reports itself crashed and blocks, holding its
/// iceoryx2 node and every port exactly as a dead process leaves them — publishers still
/// registered, samples no longer coming, notifications unread. It publishes nothing ever
/// again. iceoryx2 cannot tell that node dead (its liveness lock belongs to the broker's own
/// process, and `Node::list` reports every node of the caller's process alive), so the
/// broker confirms the death from this switch instead, and its cleanup of the dead node —
/// `try_remove_stale_resources` in process mode — is [`KillSwitch::release`]: the abandoned
/// thread is let go and drops its ports and node, after which nothing of it remains.
///
/// The same switch is thread mode's SIGSTOP/SIGCONT ([`KillSwitch::pause`]): the thread
/// blocks at its next wake-up for the time asked, exactly where a stopped process would sit.
#[derive(Debug, Default)]
pub struct KillSwitch {
    state: std::sync::Mutex<Switch>,
    changed: std::sync::Condvar,
}

#[derive(Debug, Default)]
struct Switch {
    state: KillState,
    /// Thread mode's SIGSTOP: the thread blocks at its next wake-up until then (or a kill).
    paused_until: Option<std::time::Instant>,
}

/// Where a thread node is in its life (see [`KillSwitch`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum KillState {
    /// Flying.
    #[default]
    Running,
    /// The injector asked it to die.
    Requested,
    /// It stopped at its crash point, abandoning its iceoryx2 node.
    Crashed,
    /// The broker cleaned up: the thread may drop what it abandoned and end.
    Released,
}

impl KillSwitch {
    fn lock(&self) -> std::sync::MutexGuard<'_, Switch> {
        // A poisoned lock only means another thread panicked holding it; the state is plain data.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
    /// The state now.
    pub fn state(&self) -> KillState {
        self.lock().state
    }
    /// Fault injection: kill the node at its next wake-up (a paused node at once).
    pub fn request(&self) {
        let mut s = self.lock();
        if s.state == KillState::Running {
            s.state = KillState::Requested;
        }
        self.changed.notify_all();
    }
    /// Cleanup of the dead node: its thread drops what it abandoned and ends.
    pub fn release(&self) {
        self.lock().state = KillState::Released;
        self.changed.notify_all();
    }
    /// Hang injection (thread mode's SIGSTOP … SIGCONT): the node's thread blocks at its next
    /// wake-up until `until` (the broker rings it so that this is now), publishing nothing;
    /// a kill meanwhile ends the pause at once.
    pub fn pause(&self, until: std::time::Instant) {
        self.lock().paused_until = Some(until);
        self.changed.notify_all();
    }
    /// Ends a pause early (end of a run: SIGCONT).
    pub fn resume(&self) {
        self.lock().paused_until = None;
        self.changed.notify_all();
    }
    /// Whether a pause is set and not over.
    pub fn paused(&self) -> bool {
        self.lock().paused_until.is_some_and(|u| std::time::Instant::now() < u)
    }
    /// The node's side: sits out a pause; when a kill was requested, reports crashed and
    /// blocks until released. Returns whether the node was killed (it must then return at once).
    fn crash_point(&self) -> bool {
        let mut s = self.lock();
        while let Some(until) = s.paused_until {
            let now = std::time::Instant::now();
            if now >= until || s.state != KillState::Running {
                s.paused_until = None;
                break;
            }
            s = self.changed.wait_timeout(s, until - now).unwrap_or_else(|e| e.into_inner()).0;
        }
        if s.state != KillState::Requested {
            return false;
        }
        s.state = KillState::Crashed;
        self.changed.notify_all();
        while s.state != KillState::Released {
            s = self.changed.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        true
    }
}

/// Where a node's time went.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Profile {
    /// The node.
    pub node: String,
    /// Returns from the WaitSet (wake-ups).
    pub wakeups: u64,
    /// Ticks processed.
    pub ticks: u64,
    /// Wall time spent blocked in the WaitSet (ns).
    pub wait_ns: u64,
    /// Wall time spent computing and publishing (ns).
    pub compute_ns: u64,
    /// CPU time of the node's thread (ns).
    pub cpu_ns: u64,
    /// Realtime: samples lost or skipped (newest data wins).
    pub skipped: u64,
    /// Realtime: ticks published with a late (extrapolated) input.
    pub stale: u64,
    /// How the node ended: "done", "stopped", "terminated".
    pub end: String,
    /// The SCHED_FIFO priority the node ran at (`None`: the default scheduler).
    #[serde(default)]
    pub fifo_priority: Option<u32>,
    /// Node-specific results (physics: the controller-fault events of its world).
    #[serde(default)]
    pub extra: serde_json::Value,
}

/// CPU time of the calling thread (ns).
pub fn thread_cpu_ns() -> u64 {
    use nix::time::{clock_gettime, ClockId};
    // CLOCK_THREAD_CPUTIME_ID exists on every Linux; 0 if it ever failed (a profile field).
    clock_gettime(ClockId::CLOCK_THREAD_CPUTIME_ID)
        .map(|ts| ts.tv_sec() as u64 * 1_000_000_000 + ts.tv_nsec() as u64)
        .unwrap_or(0)
}

/// Who answers SIGINT/SIGTERM for a node: the node itself when it is alone in its process,
/// nobody when it shares one.
///
/// iceoryx2 keeps one process-wide "last signal" that the first
/// `termination_requested()` call *consumes*: a WaitSet or node in
/// [`SignalHandlingMode::HandleTerminationRequests`] that runs beside the broker would swallow
/// the Ctrl-C meant for the broker (which then flies on to the end, exit 0). So a thread-mode
/// node, and a host's gateway, are [`SignalHandlingMode::Disabled`]: the process's owner (the
/// broker's waiter, the host daemon) takes the signal and stops them through their stop flag.
pub fn signal_mode(stop: &StopFlag) -> SignalHandlingMode {
    if stop.is_thread() {
        SignalHandlingMode::Disabled
    } else {
        SignalHandlingMode::HandleTerminationRequests
    }
}

/// Creates the node's iceoryx2 node inside the run's namespace. First it installs the run's
/// config as the process-global one (a no-op after the first node of a process), so that no
/// iceoryx2 fallback can ever touch the global namespace. Its signal handling follows
/// [`signal_mode`].
pub fn create_node<S: Transport>(spec: &RunSpec, kind: NodeKind, stop: &StopFlag) -> Result<RunNode<S>, NodeError> {
    create_named_node(spec, &kind.node_name(), signal_mode(stop)).map(|n| RunNode(std::mem::ManuallyDrop::new(n)))
}

/// A node's iceoryx2 node ([`create_node`]); used as a [`Node`] (`Deref`).
///
/// In thread mode ([`Transport::SHARED_PROCESS`]) it is *not* removed when the node's thread
/// ends: iceoryx2 0.10's process-local `remove_node` lists every static storage of the
/// process (every service's and node's) under the variant's global lock to find the node's
/// own, O(N) per node and O(N²) per run — at 5 000 agents ≈ 4 nodes a second, a 20-minute
/// end of a 3-second run (`perf record`, docs/scale.md). Its ports are dropped
/// as usual (their connections close, the broker sees them go); what stays is the node's
/// small record in the process's heap, freed when the process ends (the broker's, right
/// after the run). In process mode the node is dropped as ever.
pub struct RunNode<S: Transport>(std::mem::ManuallyDrop<Node<S>>);

impl<S: Transport> std::ops::Deref for RunNode<S> {
    type Target = Node<S>;
    fn deref(&self) -> &Node<S> {
        &self.0
    }
}

impl<S: Transport> Drop for RunNode<S> {
    fn drop(&mut self) {
        if !S::SHARED_PROCESS {
            // SAFETY: dropped once, here; the wrapper is never used after its drop.
            unsafe { std::mem::ManuallyDrop::drop(&mut self.0) }
        }
    }
}

/// [`create_node`] for a node of the run that is no [`NodeKind`] (a host's gateway nodes).
pub fn create_named_node<S: Transport>(
    spec: &RunSpec,
    name: &str,
    signals: SignalHandlingMode,
) -> Result<Node<S>, NodeError> {
    let setup = |what: String| NodeError::Setup { node: name.to_string(), what };
    spec.namespace.install_global().map_err(|e| setup(e.to_string()))?;
    let cfg = spec.namespace.config(&spec.limits).map_err(|e| setup(e.to_string()))?;
    let node_name = NodeName::new(name).map_err(ipc_err(name, "name the node"))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&cfg)
        .signal_handling_mode(signals)
        .create::<S>()
        .map_err(ipc_err(name, "create the iceoryx2 node"))
}

/// A message with a tick number.
pub trait Ticked: Copy + Debug + ZeroCopySend + 'static {
    /// The tick.
    fn tick(&self) -> u64;
}
impl Ticked for JetMsg {
    fn tick(&self) -> u64 {
        self.tick
    }
}
impl Ticked for PlanMsg {
    fn tick(&self) -> u64 {
        self.tick
    }
}

/// Opens the publish-subscribe service `service` (the broker created it; [`publisher`] and
/// [`subscriber`] add their port); returns it with this node's name.
fn open_pubsub<S: Transport, T: Debug + ZeroCopySend + 'static>(
    node: &Node<S>,
    service: &ServiceName,
) -> Result<(iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, T, ()>, String), NodeError> {
    let me = node.name().as_str().to_string();
    let port = node
        .service_builder(service)
        .publish_subscribe::<T>()
        .open()
        .map_err(ipc_err(&me, format_args!("open service {}", service.as_str())))?;
    Ok((port, me))
}

/// Publishes on `service` (opened, never created: the broker creates every service).
pub fn publisher<S: Transport, T: Debug + ZeroCopySend + 'static>(
    node: &Node<S>,
    service: &ServiceName,
) -> Result<Publisher<S, T, ()>, NodeError> {
    let (port, me) = open_pubsub::<S, T>(node, service)?;
    port.publisher_builder().create().map_err(ipc_err(&me, format_args!("publish on {}", service.as_str())))
}

/// Subscribes to `service` (opened, never created: the broker creates every service) with a
/// receive buffer of `buffer` samples; the port is named after the node.
pub fn subscriber<S: Transport, T: Debug + ZeroCopySend + 'static>(
    node: &Node<S>,
    service: &ServiceName,
    buffer: usize,
) -> Result<Subscriber<S, T, ()>, NodeError> {
    let (port, me) = open_pubsub::<S, T>(node, service)?;
    let pname = PortName::new(&me).map_err(ipc_err(&me, "name the port"))?;
    port.subscriber_builder()
        .buffer_size(buffer)
        .name(&pname)
        .create()
        .map_err(ipc_err(&me, format_args!("subscribe to {}", service.as_str())))
}

/// One subscribed input: the iceoryx2 subscriber and the [`Feed`] its messages go to (the
/// received queue, the newest message, the lost-sample rule). The feed's fields and methods
/// are reached through `Deref`.
pub struct Inbox<T: Ticked, S: Transport = Svc> {
    sub: Subscriber<S, T, ()>,
    feed: Feed<T>,
}

impl<T: Ticked, S: Transport> Inbox<T, S> {
    /// Subscribes to `service` (opened, never created: the broker creates every service).
    pub fn open(node: &Node<S>, service: &ServiceName, from: String, buffer: usize) -> Result<Self, NodeError> {
        Ok(Self { sub: subscriber(node, service, buffer)?, feed: Feed::new(from, false) })
    }

    /// Receives everything available into the feed ([`Feed::push`]). Lockstep (`strict`):
    /// every tick must follow the last one, or the samples in between were lost and this is
    /// an error; every message is queued. Realtime: gaps are counted and only the newest
    /// message matters. Returns how many messages were received.
    pub fn drain(&mut self, node: &str, strict: bool) -> Result<usize, NodeError> {
        self.feed.keep = strict;
        let mut n = 0;
        while let Some(sample) =
            self.sub.receive().map_err(ipc_err(node, format_args!("receive from {}", self.feed.from)))?
        {
            let m = *sample.payload();
            drop(sample);
            n += 1;
            self.feed.push(node, m, strict)?;
        }
        Ok(n)
    }
}

impl<T: Ticked, S: Transport> std::ops::Deref for Inbox<T, S> {
    type Target = Feed<T>;
    fn deref(&self) -> &Feed<T> {
        &self.feed
    }
}

impl<T: Ticked, S: Transport> std::ops::DerefMut for Inbox<T, S> {
    fn deref_mut(&mut self) -> &mut Feed<T> {
        &mut self.feed
    }
}

/// A fault notice from the broker (`AGENT_DEAD`, `AGENT_ALIVE`, `PLANNER_DEAD`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Notice {
    /// One of [`control`].
    pub kind: u32,
    /// The agent concerned.
    pub target: u32,
    /// The tick from which it applies (lockstep: no node has produced it yet).
    pub tick: u64,
    /// Its sequence number (answered by [`Control::confirm`]).
    pub seq: u64,
    /// When the broker sent it (`CLOCK_MONOTONIC` ns).
    pub ns: u64,
}

/// The broker → node control channel, and the node → broker answer to fault notices
/// (the exact fault harness, issue 10.1: see [`AppliedMsg`]).
pub struct Control<S: Transport = Svc> {
    sub: Subscriber<S, ControlMsg, ()>,
    applied: Publisher<S, AppliedMsg, ()>,
    code: u32,
    /// The highest notice `seq` received.
    pub seq: u64,
    /// Set when STOP arrived.
    pub stop: bool,
    /// Set when START arrived.
    pub started: bool,
    /// Fault notices in arrival order.
    pub notices: Vec<Notice>,
}

impl<S: Transport> Control<S> {
    /// Opens the control channel and the applied publisher of node `code`
    /// ([`mlcd_common::wire::node_code`]). Open it *last*: the broker counts control
    /// subscribers to know that a node has opened every port. Returns the channel and the
    /// listener the WaitSet attaches (woken for start, stop and faults) — none when the
    /// nodes share one process ([`Transport::SHARED_PROCESS`]): the broker then rings the
    /// node's own wake-up event, and the node polls control at every wake-up (a
    /// process-local receive, no system call).
    pub fn open(node: &Node<S>, code: u32) -> Result<(Self, Option<Listener<S>>), NodeError> {
        let me = node.name().as_str().to_string();
        let ap = node
            .service_builder(&topics::applied())
            .publish_subscribe::<AppliedMsg>()
            .open()
            .map_err(ipc_err(&me, "open the applied service"))?;
        let applied = ap.publisher_builder().create().map_err(ipc_err(&me, "publish applied notices"))?;
        let svc = topics::control();
        let listener = if S::SHARED_PROCESS {
            None
        } else {
            let ev = node.service_builder(&svc).event().open().map_err(ipc_err(&me, "open the control event"))?;
            Some(ev.listener_builder().create().map_err(ipc_err(&me, "listen to control"))?)
        };
        let ps = node
            .service_builder(&svc)
            .publish_subscribe::<ControlMsg>()
            .open()
            .map_err(ipc_err(&me, "open the control service"))?;
        let pname = PortName::new(&me).map_err(ipc_err(&me, "name the port"))?;
        let sub = ps.subscriber_builder().name(&pname).create().map_err(ipc_err(&me, "subscribe to control"))?;
        Ok((Self { sub, applied, code, seq: 0, stop: false, started: false, notices: Vec::new() }, listener))
    }

    /// Drains the listener (if the node has one) and the messages.
    pub fn poll(&mut self, listener: Option<&Listener<S>>, node: &str) -> Result<(), NodeError> {
        if let Some(l) = listener {
            l.try_wait(|_| {}).map_err(ipc_err(node, "drain the control listener"))?;
        }
        while let Some(s) = self.sub.receive().map_err(ipc_err(node, "receive control"))? {
            let m = *s.payload();
            match m.kind {
                control::START => self.started = true,
                control::STOP => self.stop = true,
                control::AGENT_DEAD | control::AGENT_ALIVE | control::PLANNER_DEAD => {
                    self.seq = self.seq.max(m.seq);
                    let what = match m.kind {
                        control::AGENT_DEAD => "agent dead",
                        control::AGENT_ALIVE => "agent back",
                        _ => "planner dead",
                    };
                    tracing::info!(tick = m.tick, seq = m.seq, target = m.target, "fault notice: {what}");
                    self.notices.push(Notice { kind: m.kind, target: m.target, tick: m.tick, seq: m.seq, ns: m.ns })
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Tells the broker that every notice up to [`seq`](Self::seq) is applied (new rules in
    /// force, subscriptions opened/closed). Call after acting on [`notices`](Self::notices).
    pub fn confirm(&self, node: &str) -> Result<(), NodeError> {
        let m = AppliedMsg { node: self.code, reserved: 0, seq: self.seq, ns: monotonic_ns() };
        tracing::debug!(seq = self.seq, "fault notices applied");
        self.applied.send_copy(m).map_err(ipc_err(node, "publish applied"))?;
        Ok(())
    }
}

/// Opens the event service `service` (the broker created it); returns it with this node's name.
fn open_event<S: Transport>(
    node: &Node<S>,
    service: &ServiceName,
) -> Result<(iceoryx2::service::port_factory::event::PortFactory<S>, String), NodeError> {
    let me = node.name().as_str().to_string();
    let ev = node
        .service_builder(service)
        .event()
        .open()
        .map_err(ipc_err(&me, format_args!("open event {}", service.as_str())))?;
    Ok((ev, me))
}

/// Opens a notifier on `service` (an event service the broker created).
pub fn notifier<S: Transport>(node: &Node<S>, service: &ServiceName) -> Result<Notifier<S>, NodeError> {
    let (ev, me) = open_event(node, service)?;
    ev.notifier_builder().create().map_err(ipc_err(&me, format_args!("notify {}", service.as_str())))
}

/// Opens the listener of `service` (an event service the broker created).
pub fn listener<S: Transport>(node: &Node<S>, service: &ServiceName) -> Result<Listener<S>, NodeError> {
    let (ev, me) = open_event(node, service)?;
    ev.listener_builder().create().map_err(ipc_err(&me, format_args!("listen to {}", service.as_str())))
}

/// The notifying end of a node-to-node wake-up (issue 13, session 9): iceoryx2's
/// [`Notifier`] in process mode and across hosts (unchanged), the service's in-process
/// [`Doorbell`](crate::bell::Doorbell) in thread mode ([`Transport::SHARED_PROCESS`]): a ring
/// is an atomic `or` and, if the listener is parked, one futex wake — no socket
/// ([`crate::bell`]).
pub enum WakeNotifier<S: Transport> {
    /// iceoryx2's event (process mode, hosts).
    Ice(Notifier<S>),
    /// Thread mode's doorbell.
    Bell(Arc<crate::bell::Doorbell>),
}

impl<S: Transport> WakeNotifier<S> {
    /// Rings event `id`. A doorbell never fails (a ring of a dead listener's bell is kept
    /// for its next incarnation); iceoryx2's notifier fails e.g. when its listener is gone.
    pub fn ring(&self, id: usize) -> Result<(), iceoryx2::port::notifier::NotifierNotifyError> {
        match self {
            Self::Ice(n) => n.notify_with_custom_event_id(EventId::new(id)).map(|_| ()),
            Self::Bell(b) => {
                b.ring(id);
                Ok(())
            }
        }
    }

    /// Connects an iceoryx2 notifier to its listener now (see `agent::connect`); a doorbell
    /// has no connection to make.
    pub fn update_connections(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        if let Self::Ice(n) = self {
            let _ = n.update_connections();
        }
    }
}

/// The listening end of a node's wake-up service ([`WakeNotifier`]): iceoryx2's
/// [`Listener`] in process mode and across hosts, the service's doorbell in thread mode.
pub enum WakeListener<S: Transport> {
    /// iceoryx2's event (process mode, hosts).
    Ice(Listener<S>),
    /// Thread mode's doorbell, listened to by the node's thread.
    Bell(crate::bell::BellListener),
}

impl<S: Transport> WakeListener<S> {
    /// The iceoryx2 listener (to attach to a WaitSet or poll its descriptor); an error
    /// naming `node` for a doorbell, which thread mode never attaches.
    pub fn iceoryx(&self, node: &str) -> Result<&Listener<S>, NodeError> {
        match self {
            Self::Ice(l) => Ok(l),
            Self::Bell(_) => Err(NodeError::Setup {
                node: node.to_string(),
                what: "a thread-mode doorbell cannot be attached to a WaitSet".into(),
            }),
        }
    }

    /// Consumes every pending notification without waiting; returns whether one of them was
    /// [`events::CONTROL`] (a control message is waiting: [`Control::poll`]).
    pub fn drain(&self, node: &str) -> Result<bool, NodeError> {
        match self {
            Self::Ice(l) => {
                let mut control = false;
                l.try_wait(|a| control |= a.id.as_value() == events::CONTROL)
                    .map_err(ipc_err(node, "drain my wake-up listener"))?;
                Ok(control)
            }
            Self::Bell(b) => Ok(rang_control(b.try_wait())),
        }
    }

    /// What the doorbell saw ([`crate::bell::BellStats`]), as a profile's `extra.doorbell`;
    /// `null` for an iceoryx2 listener.
    pub fn stats_json(&self) -> serde_json::Value {
        match self {
            Self::Ice(_) => serde_json::Value::Null,
            Self::Bell(b) => serde_json::to_value(b.stats()).unwrap_or_default(),
        }
    }
}

/// Whether a doorbell's drained set `bits` holds [`events::CONTROL`].
fn rang_control(bits: u32) -> bool {
    bits & (1 << events::CONTROL) != 0
}

fn open_bell(spec: &RunSpec, node: &str, service: &ServiceName) -> Result<Arc<crate::bell::Doorbell>, NodeError> {
    crate::bell::open(&spec.namespace.run_id, service.as_str())
        .map_err(|e| NodeError::Setup { node: node.to_string(), what: e.to_string() })
}

/// Opens the notifying end of the wake-up service `service` ([`WakeNotifier`]): a doorbell in
/// thread mode, an iceoryx2 notifier ([`notifier`]) otherwise.
pub fn wake_notifier<S: Transport>(
    node: &Node<S>,
    spec: &RunSpec,
    service: &ServiceName,
) -> Result<WakeNotifier<S>, NodeError> {
    if S::SHARED_PROCESS {
        Ok(WakeNotifier::Bell(open_bell(spec, node.name().as_str(), service)?))
    } else {
        Ok(WakeNotifier::Ice(notifier(node, service)?))
    }
}

/// Opens the listening end of the wake-up service `service` ([`WakeListener`]): in thread
/// mode the calling thread becomes its doorbell's listener, otherwise an iceoryx2 listener
/// ([`listener`]).
pub fn wake_listener<S: Transport>(
    node: &Node<S>,
    spec: &RunSpec,
    service: &ServiceName,
) -> Result<WakeListener<S>, NodeError> {
    if S::SHARED_PROCESS {
        Ok(WakeListener::Bell(open_bell(spec, node.name().as_str(), service)?.listen()))
    } else {
        Ok(WakeListener::Ice(listener(node, service)?))
    }
}

/// The attachments of a node's WaitSet made by [`attach_wakers`] (detached on drop).
pub struct Wakers<'w, 'a, S: Transport = Svc> {
    _wake: WaitSetGuard<'w, 'a, S>,
    ctl: Option<WaitSetGuard<'w, 'a, S>>,
    interval: WaitSetGuard<'w, 'static, S>,
}

impl<S: Transport> Wakers<'_, '_, S> {
    /// Whether attachment `id` is one [`wait_watching`] reports as watched: the control
    /// listener (every wake-up when the node has none: control then rings `wake`) or the
    /// safety interval — a wake-up on which control must be polled.
    pub fn watched(&self, id: &WaitSetAttachmentId<S>) -> bool {
        self.ctl.as_ref().is_none_or(|g| id.has_event_from(g)) || id.has_event_from(&self.interval)
    }
}

/// The WaitSet of a node that wakes on its own listener `wake` (new data; with `deadline`,
/// also when nothing arrived for that long: a realtime input deadline), the control listener
/// `ctl` (if it has one: [`Control::open`]) and the [`SAFETY_INTERVAL`]: attaches them; they
/// last as long as the returned guards.
pub fn attach_wakers<'w, 'a, S: Transport>(
    node: &str,
    ws: &'w WaitSet<S>,
    wake: &'a Listener<S>,
    ctl: Option<&'a Listener<S>>,
    deadline: Option<Duration>,
) -> Result<Wakers<'w, 'a, S>, NodeError> {
    Ok(Wakers {
        _wake: match deadline {
            Some(d) => ws.attach_deadline(S::mux(wake), d),
            None => ws.attach_notification(S::mux(wake)),
        }
        .map_err(ipc_err(node, "attach my wake-up listener"))?,
        ctl: ctl
            .map(|l| ws.attach_notification(S::mux(l)))
            .transpose()
            .map_err(ipc_err(node, "attach the control listener"))?,
        interval: ws.attach_interval(SAFETY_INTERVAL).map_err(ipc_err(node, "attach the safety interval"))?,
    })
}

/// A new WaitSet of node `node`, handling signals as `signals` says ([`signal_mode`]).
pub fn wait_set<S: Transport>(node: &str, signals: SignalHandlingMode) -> Result<WaitSet<S>, NodeError> {
    WaitSetBuilder::new().signal_handling_mode(signals).create::<S>().map_err(ipc_err(node, "create the WaitSet"))
}

/// Tells the broker this node has opened every port.
pub fn announce_ready<S: Transport>(node: &Node<S>) -> Result<(), NodeError> {
    let me = node.name().as_str().to_string();
    let n = notifier(node, &topics::broker_wake())?;
    n.notify_with_custom_event_id(EventId::new(events::READY)).map_err(ipc_err(&me, "announce readiness"))?;
    Ok(())
}

/// Why a wait ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Woke {
    /// Something may have arrived (or a deadline/interval fired): look.
    Look,
    /// SIGINT/SIGTERM (process mode) or the thread-mode stop flag.
    Terminate,
}

/// One wait of a node's loop: blocks on the WaitSet (or, with `poll`, only checks it), and
/// maps iceoryx2's termination request and the stop flag to [`Woke::Terminate`]. Also says
/// whether a `watched` attachment (the control listener, the safety interval) fired, so the
/// hot path polls control only when needed (`|_| false` when nothing is watched).
pub fn wait_watching<S: Transport>(
    node: &Node<S>,
    ws: &WaitSet<S>,
    poll: bool,
    timeout: Option<Duration>,
    stop: &StopFlag,
    prof: &mut Profile,
    watched: impl Fn(&WaitSetAttachmentId<S>) -> bool,
) -> Result<(Woke, bool), NodeError> {
    crash_point(node, stop)?;
    if stop.is_set() {
        return Ok((Woke::Terminate, true));
    }
    let t0 = mlcd_common::wire::monotonic_ns();
    let timeout = if poll { Duration::ZERO } else { timeout.unwrap_or(Duration::MAX) };
    let mut fired = false;
    let r = ws
        .wait_and_process_once_with_timeout(
            |id| {
                fired |= watched(&id);
                CallbackProgression::Continue
            },
            timeout,
        )
        .map_err(ipc_err(node.name().as_str(), "wait on the WaitSet"))?;
    prof.wait_ns += mlcd_common::wire::monotonic_ns() - t0;
    prof.wakeups += 1;
    crash_point(node, stop)?;
    if stop.is_set() {
        return Ok((Woke::Terminate, true));
    }
    if poll {
        // Busy-polling: the WaitSet returns at once without looking for termination requests,
        // so ask the node (a signal-flag check), and yield, so that spinning nodes of one
        // SCHED_FIFO priority take turns instead of two of them starving all the others.
        std::thread::yield_now();
        if node.wait(Duration::ZERO).is_err() {
            return Ok((Woke::Terminate, true));
        }
    }
    let woke = match r {
        WaitSetRunResult::TerminationRequest => Woke::Terminate,
        // EINTR: a termination signal, or an unrelated one. iceoryx2 tells which.
        WaitSetRunResult::Interrupt if node.wait(Duration::ZERO).is_err() => Woke::Terminate,
        _ => Woke::Look,
    };
    Ok((woke, fired))
}

/// [`wait_watching`] without a WaitSet, on the node's one listener `wake` (thread mode's
/// agents, [`Transport::SHARED_PROCESS`]: control arrives on the same listener, and a WaitSet
/// would cost an epoll descriptor per agent thread in the one process). Blocks until a
/// notification or `timeout`, at most [`SAFETY_INTERVAL`]; with `poll`, only checks. The
/// notifications are consumed. Reports whether control must be polled (below). An
/// interrupted wait is a wake-up like any other:
/// signals belong to the broker in thread mode ([`signal_mode`]).
///
/// Thread mode's listener is the node's doorbell ([`WakeListener::Bell`], [`crate::bell`]):
/// the wait is a `park_timeout` on the thread, and takes the rings. It reports "control
/// fired" only when the rings held [`events::CONTROL`] or none came (the timeout): the
/// broker publishes every control message before it rings [`events::CONTROL`] on every
/// node's bell (`Services::send_control`), so a wake-up without that id has no control
/// message to receive, and the agents' hot path skips the control subscriber's `receive`
/// (≈ 2–4 % of a 5 000-agent realtime run; issue 13, session 10). Every other listener
/// (iceoryx2's, and `poll`) reports it always.
pub fn wait_listener<S: Transport>(
    node: &Node<S>,
    wake: &WakeListener<S>,
    poll: bool,
    timeout: Option<Duration>,
    stop: &StopFlag,
    prof: &mut Profile,
) -> Result<(Woke, bool), NodeError> {
    crash_point(node, stop)?;
    if stop.is_set() {
        return Ok((Woke::Terminate, true));
    }
    let t0 = mlcd_common::wire::monotonic_ns();
    let timeout = timeout.unwrap_or(SAFETY_INTERVAL).min(SAFETY_INTERVAL);
    let control = match wake {
        WakeListener::Ice(_) | WakeListener::Bell(_) if poll => {
            std::thread::yield_now();
            wake.drain(node.name().as_str()).map(|_| true)
        }
        WakeListener::Ice(l) => match l.timed_wait(|_| {}, timeout) {
            Ok(_) | Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(true),
            Err(e) => Err(ipc_err(node.name().as_str(), "wait on my listener")(e)),
        },
        WakeListener::Bell(b) => {
            let bits = b.timed_wait(timeout);
            Ok(bits == 0 || rang_control(bits))
        }
    }?;
    prof.wait_ns += mlcd_common::wire::monotonic_ns() - t0;
    prof.wakeups += 1;
    crash_point(node, stop)?;
    if stop.is_set() {
        return Ok((Woke::Terminate, true));
    }
    Ok((Woke::Look, control))
}

/// How a realtime process-mode agent waits (issue 13, session 8): one `ppoll(2)` on the
/// descriptors of its wake-up listener `wake` and its control listener `ctl`, for at most
/// `timeout`, instead of a [`WaitSet`].
///
/// The profile of a 1 000-process realtime run (docs/scale.md, "Realtime at 1 000 processes") put
/// ≈ 15 % of an agent's CPU per wake-up in the WaitSet around its `epoll_wait`: a `fcntl`
/// per fired descriptor, the deadline queue's bookkeeping, a `Vec` allocated per wait, and
/// the 500 ms [`SAFETY_INTERVAL`]'s own wake-ups, 0.2 per agent tick at 10 Hz, none of which
/// published anything. A realtime agent needs neither: its input deadline is the timeout
/// (the caller caps it at [`SAFETY_INTERVAL`]), so it wakes at least that often, as the
/// WaitSet's deadline attachment made it. The termination flag that iceoryx2's signal handler
/// sets (SIGTERM/SIGINT, [`signal_mode`]) is read before and after every wait, so a signal
/// that arrives outside the `ppoll` is seen at the next wake-up (at most `timeout` later).
///
/// Returns whether to look (or terminate) and whether control must be polled: its
/// descriptor fired or the wait timed out. The notifications are left for the caller to
/// drain (`try_wait`), as after [`wait_watching`].
pub fn wait_descriptors<S: Transport>(
    node: &Node<S>,
    wake: &Listener<S>,
    ctl: &Listener<S>,
    timeout: Duration,
    prof: &mut Profile,
) -> Result<(Woke, bool), NodeError> {
    use iceoryx2_bb_posix::signal::SignalHandler;
    if SignalHandler::termination_requested() {
        return Ok((Woke::Terminate, true));
    }
    let t0 = mlcd_common::wire::monotonic_ns();
    // SAFETY: `native_handle` only reads the number; both listeners own their descriptors
    // for longer than this call.
    let fd = |l: &Listener<S>| unsafe { S::mux(l).file_descriptor().native_handle() };
    let mut fds = [
        libc::pollfd { fd: fd(wake), events: libc::POLLIN, revents: 0 },
        libc::pollfd { fd: fd(ctl), events: libc::POLLIN, revents: 0 },
    ];
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: `fds` is a valid array of two initialised `pollfd`s and `ts` a valid timespec,
    // both outliving the call; a null signal mask leaves the thread's mask as it is.
    let rc = unsafe { libc::ppoll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, &ts, std::ptr::null()) };
    prof.wait_ns += mlcd_common::wire::monotonic_ns() - t0;
    prof.wakeups += 1;
    if rc < 0 {
        let e = std::io::Error::last_os_error();
        if e.raw_os_error() != Some(libc::EINTR) {
            return Err(ipc_err(node.name().as_str(), "wait on my listeners (ppoll)")(e));
        }
    }
    if SignalHandler::termination_requested() {
        return Ok((Woke::Terminate, true));
    }
    Ok((Woke::Look, rc <= 0 || fds[1].revents != 0))
}

/// Thread mode: dies here if the fault injector asked for it ([`KillSwitch`]).
fn crash_point<S: Transport>(node: &Node<S>, stop: &StopFlag) -> Result<(), NodeError> {
    match &stop.kill {
        Some(k) if k.crash_point() => Err(NodeError::Killed { node: node.name().as_str().to_string() }),
        _ => Ok(()),
    }
}

pub use iceoryx2::waitset::WaitSetRunResult;

#[cfg(test)]
mod tests {
    use super::{KillState, KillSwitch};
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    #[test]
    fn a_paused_thread_blocks_at_its_crash_point_for_the_time_asked() {
        let k = Arc::new(KillSwitch::default());
        k.pause(Instant::now() + Duration::from_millis(300));
        assert!(k.paused());
        let t0 = Instant::now();
        let k2 = k.clone();
        let killed = std::thread::spawn(move || k2.crash_point()).join().unwrap();
        assert!(!killed);
        assert!(t0.elapsed() >= Duration::from_millis(300), "{:?}", t0.elapsed());
        assert!(!k.paused());
        assert_eq!(k.state(), KillState::Running);
    }

    #[test]
    fn a_kill_ends_a_pause_at_once_and_the_thread_crashes() {
        let k = Arc::new(KillSwitch::default());
        k.pause(Instant::now() + Duration::from_secs(3600));
        let k2 = k.clone();
        let h = std::thread::spawn(move || k2.crash_point());
        std::thread::sleep(Duration::from_millis(50));
        k.request();
        while k.state() != KillState::Crashed {
            std::thread::sleep(Duration::from_millis(5));
        }
        k.release();
        assert!(h.join().unwrap(), "the paused thread died at its crash point");
    }
}
