//! The gateway (issue 15): carries a run's samples between the iceoryx2 services of one
//! *site* (the broker's machine, or one `mlcd host`) and the other sites, over zenoh.
//!
//! Every site has the run's whole service set created (each in its own namespace, on its own
//! machine); a node runs on exactly one site. For every service edge whose publisher and
//! subscriber sit on different sites the publisher's gateway takes the samples out of the
//! local service and puts them, as the payload's raw bytes, on the key expression
//!
//! ```text
//! mlcd/<run id>/to/<destination site>/<topic>
//!     topic = bundle | ack | control | applied   (gateway-in also takes, on their own keys,
//!             desired/<agent id> | plan | telemetry)
//! ```
//!
//! (reliable, congestion control `Block`: lockstep never loses a sample). Jets, plans and
//! telemetry travel in a [`Bundle`]: everything one wake-up of the outbound side drained for
//! that destination, in one put. The destination's
//! gateway, from its zenoh subscriber's callback on zenoh's receive task (no thread of its
//! own), publishes them into its local service and then does exactly what the remote
//! publisher would have done for the local listeners ([`Topology`]): an agent's jet counts
//! the arrival on the barrier ring of each local wakee with several wakers and rings the
//! last, rings single-waker wakees directly, and counts a leaf's arrival on physics' ring; a
//! plan rings the local primary leaders; telemetry rings the broker; an ack rings the
//! planner; control rings every node. So agents keep reading only their immediate leaders
//! and never learn where those run, and the tick barrier works across sites: each site's
//! ring of a node counts the arrivals of local wakers and those its gateway forwards.
//!
//! The outbound side is woken by the wake-ups local publishers send to nodes that are not
//! here (the gateway is the listener of those services on this site). A ring of a remote
//! node whose wakers are partly here would never complete with the local arrivals alone, so
//! the gateway pre-counts the remote wakers' arrivals on it ([`prefill`]): the last local
//! waker then completes the ring and wakes the gateway.
//!
//! Order: zenoh keeps the order of one session's samples on a link; the outbound side
//! drains its subscribers against causal order (telemetry, the agents from the last dense
//! index down, the plan) and sends the batch in causal order (tick, then plan < agents in
//! dense order < telemetry), so a follower's wake-up never overtakes the leader samples it
//! needs. A sample from a remote *implied* leader (one that is an ancestor of another of the
//! follower's leaders, so it wakes nobody) also rings its local followers: its link may
//! be slower than the waker's, and a wake-up too many costs only a look.

use crate::barrier::{Ring, TickBarrier};
use crate::ipc::{self, events, ipc_err, NodeError, Svc, SyncSvc};
use crate::spec::{RunSpec, Topology};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use mlcd_common::faults::FaultPolicy;
use mlcd_common::formation::Formation;
use mlcd_common::naming::topics;
use mlcd_common::wire::{control, AckMsg, AppliedMsg, ControlMsg, JetMsg, PlanMsg, TelemetryHeader, VehicleWire};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

pub mod priority;

/// The broker's site: it holds only the broker's ports.
pub const BROKER_SITE: usize = 0;

/// Where every node of a run is: site 0 is the broker's, sites 1.. are the hosts in file order.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Sites {
    /// Site names: `broker`, then the host names.
    pub names: Vec<String>,
    /// Dense agent → its site.
    pub agent: Vec<usize>,
    /// The planner's site.
    pub planner: usize,
    /// Physics' site.
    pub physics: usize,
}

/// One kind of sample a gateway carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Topic {
    /// Dense agent i's desired jet.
    Desired(usize),
    /// The plan.
    Plan,
    /// Physics telemetry.
    Telemetry,
    /// Broker → planner acks.
    Ack,
    /// Broker → every node control.
    Control,
    /// Node → broker fault notices applied.
    Applied,
}

impl Sites {
    /// The site of the node that publishes `t`.
    pub fn publisher(&self, t: Topic) -> Option<usize> {
        match t {
            Topic::Desired(i) => self.agent.get(i).copied(),
            Topic::Plan => Some(self.planner),
            Topic::Telemetry => Some(self.physics),
            Topic::Ack | Topic::Control => Some(BROKER_SITE),
            // Every node publishes applied notices.
            Topic::Applied => None,
        }
    }

    /// The sites whose nodes subscribe to `t`.
    pub fn consumers(&self, f: &Formation, topo: &Topology, t: Topic) -> BTreeSet<usize> {
        let mut s = BTreeSet::new();
        match t {
            Topic::Desired(i) => {
                s.insert(self.physics);
                s.extend(topo.followers[i].iter().map(|&j| self.agent[j]));
            }
            Topic::Plan => {
                s.insert(BROKER_SITE);
                s.extend((0..f.len()).filter(|&j| f.alpha_index[j].is_some()).map(|j| self.agent[j]));
            }
            Topic::Telemetry | Topic::Applied => {
                s.insert(BROKER_SITE);
            }
            Topic::Ack => {
                s.insert(self.planner);
            }
            Topic::Control => {
                s.extend(self.node_sites());
            }
        }
        s
    }

    /// [`Sites::consumers`] plus, under the `bypass` policy, for an agent's jet the sites of
    /// all its descendants (issue 15, fault policies across hosts): a follower of a dead
    /// agent reads that agent's nearest live ancestors instead ([`Topology::bypass`]), so
    /// every descendant may come to read it (and the plan, when the dead one is a primary
    /// leader: every agent's site receives the plan); its site receives it from the start,
    /// since the routes are fixed when the gateways start.
    pub fn consumers_under(&self, f: &Formation, topo: &Topology, t: Topic, policy: FaultPolicy) -> BTreeSet<usize> {
        let mut s = self.consumers(f, topo, t);
        if policy != FaultPolicy::Bypass {
            return s;
        }
        if t == Topic::Plan {
            // The followers of a dead primary leader read the plan.
            s.extend(self.agent.iter().copied());
        }
        if let Topic::Desired(i) = t {
            let mut seen = vec![false; f.len()];
            let mut stack: Vec<usize> = topo.followers[i].clone();
            while let Some(j) = stack.pop() {
                if !std::mem::replace(&mut seen[j], true) {
                    s.insert(self.agent[j]);
                    stack.extend(&topo.followers[j]);
                }
            }
        }
        s
    }

    /// The sites that run at least one node.
    pub fn node_sites(&self) -> BTreeSet<usize> {
        let mut s: BTreeSet<usize> = self.agent.iter().copied().collect();
        s.insert(self.planner);
        s.insert(self.physics);
        s
    }

    /// The key suffix of `t` (agent ids, not dense indices, travel).
    pub fn topic_key(f: &Formation, t: Topic) -> String {
        match t {
            Topic::Desired(i) => format!("desired/{}", f.ids[i]),
            Topic::Plan => "plan".into(),
            Topic::Telemetry => "telemetry".into(),
            Topic::Ack => "ack".into(),
            Topic::Control => "control".into(),
            Topic::Applied => "applied".into(),
        }
    }

    /// The topic of a key suffix.
    pub fn parse_topic(f: &Formation, s: &str) -> Option<Topic> {
        Some(match s {
            "plan" => Topic::Plan,
            "telemetry" => Topic::Telemetry,
            "ack" => Topic::Ack,
            "control" => Topic::Control,
            "applied" => Topic::Applied,
            _ => Topic::Desired(*f.index.get(&s.strip_prefix("desired/")?.parse::<u32>().ok()?)?),
        })
    }
}

/// The key expression prefix of everything sent to site `site` of run `run_id`.
pub fn site_prefix(run_id: &str, site_name: &str) -> String {
    format!("mlcd/{run_id}/to/{site_name}")
}

/// The wire structs are `#[repr(C)]` of 8-byte and paired 4-byte fields (no padding,
/// asserted by their sizes below): every bit pattern is a valid value, so their bytes can
/// travel as they are.
pub trait Pod: Copy + 'static {}
impl Pod for JetMsg {}
impl Pod for PlanMsg {}
impl Pod for AckMsg {}
impl Pod for ControlMsg {}
impl Pod for AppliedMsg {}
impl Pod for TelemetryHeader {}
impl Pod for VehicleWire {}
const _: () = assert!(std::mem::size_of::<JetMsg>() == 8 * 4 + 4 * 2 + 8 * 3 * mlcd_common::jet::JET_ORDERS);
const _: () = assert!(std::mem::size_of::<AckMsg>() == 16);
const _: () = assert!(std::mem::size_of::<ControlMsg>() == 32);
const _: () = assert!(std::mem::size_of::<AppliedMsg>() == 24);
const _: () = assert!(std::mem::size_of::<VehicleWire>() == 120);
const _: () = assert!(std::mem::size_of::<TelemetryHeader>() == 88);

/// The bytes of a wire struct.
pub fn bytes_of<T: Pod>(v: &T) -> &[u8] {
    // SAFETY: `T` is one of the padding-free wire structs ([`Pod`]): all its bytes are
    // initialised; the slice borrows `v` for its lifetime.
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), std::mem::size_of::<T>()) }
}

/// A wire struct from exactly its bytes (`None` for a wrong length).
pub fn from_bytes<T: Pod>(b: &[u8]) -> Option<T> {
    if b.len() != std::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length is checked; every bit pattern is a valid `T` ([`Pod`]); the read
    // is unaligned-safe.
    Some(unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) })
}

/// The key suffix (`mlcd/<run id>/to/<site>/bundle`) of a [`Bundle`].
pub const BUNDLE_KEY: &str = "bundle";

/// One drain's samples for one destination site in one zenoh put (issue 15, hoplat): the
/// desired jets, plans and telemetry gateway-out took out of iceoryx2 in one wake-up, in the
/// causal order it sends them (module doc). One put instead of one per sample: in lockstep a
/// wake-up drains up to a batch of ticks (8 × 33 jets for the paper run across two hosts),
/// and each zenoh put and each receive callback has a fixed cost on both sides.
///
/// Per record: a tag byte ([`Record`]), the agent id (u32, little endian; 0 unless a jet),
/// the sample's length (u32 LE) and its bytes.
#[derive(Debug, Default)]
pub struct Bundle {
    buf: Vec<u8>,
}

/// What one record of a [`Bundle`] holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Record {
    tag: u8,
    id: u32,
}

impl Record {
    const DESIRED: u8 = 0;
    const PLAN: u8 = 1;
    const TELEMETRY: u8 = 2;
    /// Tag, id, length.
    const HEAD: usize = 9;

    /// The record of a bundled topic (`None`: a topic sent on its own key).
    pub fn of(f: &Formation, t: Topic) -> Option<Self> {
        match t {
            Topic::Desired(i) => Some(Record { tag: Self::DESIRED, id: *f.ids.get(i)? }),
            Topic::Plan => Some(Record { tag: Self::PLAN, id: 0 }),
            Topic::Telemetry => Some(Record { tag: Self::TELEMETRY, id: 0 }),
            Topic::Ack | Topic::Control | Topic::Applied => None,
        }
    }

    /// The topic of a record (`None`: an unknown tag or agent).
    pub fn topic(self, f: &Formation) -> Option<Topic> {
        match self.tag {
            Self::DESIRED => Some(Topic::Desired(*f.index.get(&self.id)?)),
            Self::PLAN => Some(Topic::Plan),
            Self::TELEMETRY => Some(Topic::Telemetry),
            _ => None,
        }
    }
}

impl Bundle {
    /// Above this many bytes a bundle is sent before the next record is added (below zenoh's
    /// 64 KiB batch, so a bundle is never fragmented unless one sample is that large).
    pub const FLUSH: usize = 48 * 1024;

    /// Adds a record.
    pub fn push(&mut self, r: Record, bytes: &[u8]) {
        self.buf.push(r.tag);
        self.buf.extend_from_slice(&r.id.to_le_bytes());
        self.buf.extend_from_slice(&u32::try_from(bytes.len()).unwrap_or(u32::MAX).to_le_bytes());
        self.buf.extend_from_slice(bytes);
    }

    /// Whether nothing is in it.
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// Its bytes so far.
    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// Takes its bytes, leaving it empty.
    pub fn take(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.buf)
    }

    /// The records of a bundle's bytes, in order; a malformed rest (a cut header or body)
    /// yields `None` once and ends.
    pub fn records(b: &[u8]) -> impl Iterator<Item = Option<(Record, &[u8])>> {
        let mut rest = Some(b);
        std::iter::from_fn(move || {
            let b = rest?;
            if b.is_empty() {
                rest = None;
                return None;
            }
            let parsed = (|| {
                let head = b.get(..Record::HEAD)?;
                let id = u32::from_le_bytes(head[1..5].try_into().ok()?);
                let len = u32::from_le_bytes(head[5..9].try_into().ok()?) as usize;
                let end = Record::HEAD.checked_add(len)?;
                Some((Record { tag: head[0], id }, b.get(Record::HEAD..end)?, &b[end..]))
            })();
            match parsed {
                Some((r, body, tail)) => {
                    rest = Some(tail);
                    Some(Some((r, body)))
                }
                None => {
                    rest = None;
                    Some(None)
                }
            }
        })
    }
}

/// The environment variable that makes gateway-out's zenoh publishers *express* (`1`): zenoh
/// then sends every sample as a message of its own at once, instead of adding it to the
/// link's current batch, which the transmit task sends when it runs (and, when the batch is
/// busy, after its batching back-off). Off by default: measured on this 2-core machine at
/// load 9–100, express did not shorten the realtime cross-host hop, and it made the 2-host
/// lockstep paper run ≈ 1.4× slower (a write and a receive per sample instead of per
/// batch; docs/hosts-latency.md).
pub const EXPRESS_ENV: &str = "MLCD_GATEWAY_EXPRESS";

fn express() -> bool {
    std::env::var_os(EXPRESS_ENV).is_some_and(|v| !v.is_empty() && v != "0")
}

/// The environment variable that turns on the gateway's crossing trace ([`Trace`]).
pub const TRACE_ENV: &str = "MLCD_GATEWAY_TRACE";

/// The stages of a crossing the gateway can stamp, each as `CLOCK_MONOTONIC` now minus the
/// leader's `publish_ns` (one machine's clock when the sites share one, as in the tests).
#[derive(Debug, Clone, Copy)]
enum Stage {
    /// gateway-out took the jet out of its iceoryx2 subscriber.
    OutDrained,
    /// gateway-out's zenoh `put` returned (the sample is in zenoh's transmit queue).
    OutPut,
    /// gateway-in has the sample from zenoh.
    InReceived,
    /// gateway-in published it into the local service and rang the local wake-ups.
    InRung,
}

const STAGES: [(Stage, &str); 4] = [
    (Stage::OutDrained, "out: drained from iceoryx2"),
    (Stage::OutPut, "out: zenoh put returned"),
    (Stage::InReceived, "in: received from zenoh"),
    (Stage::InRung, "in: published and rung"),
];

/// Where a crossing's time goes (issue 15, hostfast): with `MLCD_GATEWAY_TRACE=1` in a
/// gateway's environment (the `mlcd host` daemon's, or the broker's), each side stamps every
/// desired jet it carries at its [`Stage`]s, as microseconds since the leader published it,
/// and prints the p50/p99 of each stage to stderr when the gateway stops. The follower's own
/// wake-up and work after `InRung` is the rest of the cross-host hop. Off by default (one
/// `clock_gettime` per stage and sample when on).
struct Trace {
    stages: Option<Vec<Vec<u32>>>,
}

impl Trace {
    /// At most this many stamps per stage are kept.
    const CAP: usize = 1 << 20;

    fn from_env() -> Self {
        let on = std::env::var_os(TRACE_ENV).is_some_and(|v| !v.is_empty() && v != "0");
        Trace { stages: on.then(|| vec![Vec::new(); STAGES.len()]) }
    }

    fn stamp(&mut self, stage: Stage, publish_ns: u64) {
        if let Some(s) = &mut self.stages {
            let v = &mut s[stage as usize];
            if v.len() < Self::CAP {
                let us = mlcd_common::wire::monotonic_ns().saturating_sub(publish_ns) / 1000;
                v.push(u32::try_from(us).unwrap_or(u32::MAX));
            }
        }
    }

    fn print(&mut self, site: &str, side: &str) {
        let Some(s) = &mut self.stages else { return };
        let mut line =
            format!("mlcd gateway {site} {side}: crossing trace, µs since the leader's publish (p50/p99, n):");
        for (k, (_, name)) in STAGES.iter().enumerate() {
            let v = &mut s[k];
            if v.is_empty() {
                continue;
            }
            v.sort_unstable();
            let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
            line.push_str(&format!(" [{name}: {}/{} n={}]", q(0.5), q(0.99), v.len()));
        }
        eprintln!("{line}");
    }
}

/// What a gateway needs.
pub struct GatewaySpec {
    /// The run spec of this site (its own namespace).
    pub spec: RunSpec,
    /// The run's id in key expressions: the broker's (a host's namespace id differs).
    pub run_id: String,
    /// Where every node is.
    pub sites: Sites,
    /// This site.
    pub me: usize,
    /// The session samples for this site arrive on.
    pub inbound: zenoh::Session,
    /// Destination site → the session to put its samples on.
    pub outbound: Vec<zenoh::Session>,
    /// How long to wait for every destination's subscriber.
    pub match_timeout: Duration,
    /// Called once this site's inbound subscriber is declared (before the wait for the
    /// other sites' subscribers): a host answers the broker's spawn request there.
    pub on_subscribed: Option<Box<dyn FnOnce() + Send + Sync>>,
    /// Asked while waiting for the other sites' subscribers: `true` gives up at once (issue
    /// 15, hostedge: a host whose broker went away, or that is told to stop, during the
    /// start-up ends its part then instead of after `match_timeout`).
    pub abort: Option<Box<dyn Fn() -> bool + Send + Sync>>,
}

/// A running gateway: gateway-in (a zenoh subscriber whose callback carries every sample)
/// and the gateway-out thread, stopped on [`Gateway::stop`] or drop.
pub struct Gateway {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<Result<(), NodeError>>>,
    inbound: Option<InSide>,
    site: String,
    /// With `--rt-priority`: zenoh's threads under SCHED_FIFO until the gateway is dropped
    /// ([`priority::FifoGuard`]).
    _fifo: Option<priority::FifoGuard>,
}

/// Gives zenoh's runtime threads of this process the nice value `nice` ([`priority`]) and
/// says so in one line; `Some(nice)` when allowed (gateway-out then takes it too), `None`
/// (and a line saying why) when refused.
fn raise(site: &str, nice: i32) -> Option<i32> {
    match priority::zenoh_threads(nice) {
        Ok(n) => {
            eprintln!("mlcd gateway {site}: gateway-out and zenoh's {n} runtime threads at nice {nice}");
            Some(nice)
        }
        Err(e) => {
            eprintln!(
                "mlcd gateway {site}: the gateway's threads stay at the default priority: nice {nice} ({}) refused: {e}",
                priority::NICE_ENV
            );
            None
        }
    }
}

/// With `--rt-priority`: zenoh's runtime threads of this process under SCHED_FIFO at
/// `priority` ([`priority::FifoGuard`]), said in one line; `None` (and a line saying why)
/// when refused.
fn raise_fifo(site: &str, priority: u32) -> Option<priority::FifoGuard> {
    match priority::FifoGuard::zenoh_threads(priority) {
        Ok(g) => {
            eprintln!(
                "mlcd gateway {site}: gateway-out and zenoh's {} runtime threads under SCHED_FIFO at {priority}, above every node (--rt-priority)",
                g.len()
            );
            Some(g)
        }
        Err(e) => {
            eprintln!("mlcd gateway {site}: the gateway's threads stay at the default priority: SCHED_FIFO {priority} refused: {e}");
            None
        }
    }
}

fn zerr<E: std::fmt::Display>(what: impl std::fmt::Display) -> impl FnOnce(E) -> NodeError {
    let what = what.to_string();
    move |e| NodeError::Setup { node: "gateway".into(), what: format!("{what}: {e}") }
}

impl Gateway {
    /// Starts both directions and returns once every port is open and every zenoh
    /// publisher has its remote subscriber (so nothing sent from now on can be lost).
    ///
    /// gateway-in has no thread of its own: zenoh's receive task runs its subscriber
    /// callback, which publishes each sample into the local service and rings the local
    /// wake-ups right there (issue 15, hostfast: a channel hand-off to a thread cost a
    /// wake-up per crossing). Samples that arrive before its ports are open wait in order.
    pub fn start(mut g: GatewaySpec) -> Result<Self, NodeError> {
        let f = Formation::new(&g.spec.scenario).map_err(zerr("the scenario's formation"))?;
        let topo = Topology::new(&f);
        let on_subscribed = g.on_subscribed.take();
        let g = Arc::new(g);
        let f = Arc::new(f);
        let topo = Arc::new(topo);
        let stop = Arc::new(AtomicBool::new(false));
        let site = g.sites.names[g.me].clone();
        let key = format!("{}/**", site_prefix(&g.run_id, &site));
        let cx = InCtx {
            g: g.clone(),
            f: f.clone(),
            topo: topo.clone(),
            prefix: format!("{}/", site_prefix(&g.run_id, &site)),
        };
        let state = Arc::new(Mutex::new(InState {
            ports: None,
            early: Vec::new(),
            dead: vec![false; f.len()],
            live: None,
            failed: None,
            trace: Trace::from_env(),
        }));
        let cx = Arc::new(cx);
        let sub = {
            let (state, cx) = (state.clone(), cx.clone());
            g.inbound
                .declare_subscriber(key.clone())
                .callback(move |sample| lock(&state).on_sample(&cx, sample))
                .wait()
                .map_err(zerr(format_args!("subscribe to {key}")))?
        };
        if let Some(cb) = on_subscribed {
            cb();
        }
        // Session 9: the gateway's threads ahead of the agents, where the process may; with
        // --rt-priority (session 11), under SCHED_FIFO above every node instead.
        let nice = priority::wanted().map_err(|what| NodeError::Setup { node: "gateway".into(), what })?;
        let layers = f.layer.iter().copied().max().unwrap_or(1);
        let fifo = g.spec.rt.map(|rt| priority::fifo_priority(rt, layers));
        let (nice, guard) = match fifo {
            Some(p) => (None, raise_fifo(&site, p)),
            None => ((nice != 0).then(|| raise(&site, nice)), None),
        };
        let fifo = fifo.filter(|_| guard.is_some());
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), NodeError>>();
        let mut gw = Gateway {
            stop: stop.clone(),
            threads: Vec::new(),
            inbound: Some(InSide { sub, state }),
            site,
            _fifo: guard,
        };
        {
            let (g, f, topo, stop) = (g.clone(), f.clone(), topo.clone(), stop.clone());
            gw.threads.push(
                std::thread::Builder::new()
                    .name("gateway-out".into())
                    .spawn(move || {
                        // Allowed for zenoh's threads just now: allowed here.
                        if let Some(Some(n)) = nice {
                            let _ = priority::this_thread(n);
                        }
                        if let Some(p) = fifo {
                            let _ = priority::fifo(0, p);
                        }
                        outbound(&g, &f, &topo, &stop, ready_tx)
                    })
                    .map_err(zerr("start the outbound gateway thread"))?,
            );
        }
        let opened = match &gw.inbound {
            Some(i) => open_inbound(&g, &f, &topo).and_then(|ports| lock(&i.state).install(&cx, ports)),
            None => Ok(()),
        };
        if let Err(e) = opened {
            let _ = gw.stop();
            return Err(e);
        }
        let r = ready_rx
            .recv_timeout(g.match_timeout + Duration::from_secs(10))
            .unwrap_or_else(|_| Err(NodeError::Setup { node: "gateway".into(), what: "did not start".into() }));
        if let Err(e) = r {
            let _ = gw.stop();
            return Err(e);
        }
        Ok(gw)
    }

    /// Stops both sides; the first error either of them met.
    pub fn stop(&mut self) -> Result<(), NodeError> {
        self.stop.store(true, Ordering::SeqCst);
        let mut first = Ok(());
        if let Some(InSide { sub, state }) = self.inbound.take() {
            // No callback runs after the undeclaration; the ports close here, not on a
            // zenoh thread.
            let _ = sub.undeclare().wait();
            let mut st = lock(&state);
            st.trace.print(&self.site, "in");
            st.ports = None;
            if let Some(e) = st.failed.take() {
                first = Err(e);
            }
        }
        for t in self.threads.drain(..) {
            let r =
                t.join().unwrap_or_else(|_| Err(NodeError::Setup { node: "gateway".into(), what: "panicked".into() }));
            if first.is_ok() {
                first = r;
            }
        }
        first
    }
}

impl Drop for Gateway {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

/// The inbound ports of a site: a publisher per service fed from other sites, and the
/// notifiers of the local listeners. They are of the thread-safe variant [`SyncSvc`] (the
/// same inter-process services as every node's), since zenoh's receive task uses them.
struct Inbound {
    desired: Vec<Option<Publisher<SyncSvc, JetMsg, ()>>>,
    plan: Option<Publisher<SyncSvc, PlanMsg, ()>>,
    telemetry: Option<Publisher<SyncSvc, [VehicleWire], TelemetryHeader>>,
    ack: Option<Publisher<SyncSvc, AckMsg, ()>>,
    control: Option<(Publisher<SyncSvc, ControlMsg, ()>, Notifier<SyncSvc>)>,
    applied: Option<Publisher<SyncSvc, AppliedMsg, ()>>,
    agent_wake: Vec<Option<Notifier<SyncSvc>>>,
    physics_wake: Option<Notifier<SyncSvc>>,
    broker_wake: Option<Notifier<SyncSvc>>,
    planner_wake: Option<Notifier<SyncSvc>>,
    barrier: Option<TickBarrier>,
}

/// What gateway-in's zenoh subscriber callback owns (behind one mutex: two links may
/// deliver at once, on two of zenoh's receive threads).
struct InState {
    /// The node and its ports, once opened; samples that arrive before wait in `early`.
    ports: Option<(Node<SyncSvc>, Inbound)>,
    early: Vec<zenoh::sample::Sample>,
    /// The dead agents the control notices that crossed here announced, and the topology
    /// they leave (`None`: nobody is dead).
    dead: Vec<bool>,
    live: Option<Topology>,
    /// The first error; gateway-in carries nothing after it, [`Gateway::stop`] returns it.
    failed: Option<NodeError>,
    trace: Trace,
}

/// The immutable context of gateway-in.
struct InCtx {
    g: Arc<GatewaySpec>,
    f: Arc<Formation>,
    topo: Arc<Topology>,
    /// `mlcd/<run>/to/<me>/`.
    prefix: String,
}

/// gateway-in: its subscriber and the state its callback owns.
struct InSide {
    sub: zenoh::pubsub::Subscriber<()>,
    state: Arc<Mutex<InState>>,
}

fn lock(m: &Mutex<InState>) -> std::sync::MutexGuard<'_, InState> {
    // A panic inside the callback cannot leave the state half-updated in a way that matters
    // more than the panic itself (reported by the run); keep carrying.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl InState {
    /// zenoh's receive task calls this for every sample sent to this site.
    fn on_sample(&mut self, cx: &InCtx, sample: zenoh::sample::Sample) {
        if self.failed.is_some() {
            return;
        }
        if self.ports.is_none() {
            self.early.push(sample);
            return;
        }
        if let Err(e) = self.carry(cx, &sample) {
            self.failed = Some(e);
        }
    }

    /// Installs gateway-in's node and ports (opened without the lock, so zenoh's receive
    /// task never waits for that), then carries what arrived meanwhile.
    fn install(&mut self, cx: &InCtx, ports: (Node<SyncSvc>, Inbound)) -> Result<(), NodeError> {
        self.ports = Some(ports);
        for s in std::mem::take(&mut self.early) {
            self.carry(cx, &s)?;
        }
        Ok(())
    }

    /// Publishes one sample into its local service and rings what its remote publisher would
    /// have rung here (module doc).
    fn carry(&mut self, cx: &InCtx, sample: &zenoh::sample::Sample) -> Result<(), NodeError> {
        let key = sample.key_expr().as_str();
        let Some(suffix) = key.strip_prefix(&cx.prefix) else {
            tracing::warn!("gateway: unknown key {key}");
            return Ok(());
        };
        let bytes = sample.payload().to_bytes();
        if suffix == BUNDLE_KEY {
            let malformed =
                || NodeError::Setup { node: "gateway-in".into(), what: format!("malformed bundle on {key}") };
            for r in Bundle::records(&bytes) {
                let (topic, b) = r.and_then(|(t, b)| Some((t.topic(&cx.f)?, b))).ok_or_else(malformed)?;
                self.carry_one(cx, topic, b, key)?;
            }
            return Ok(());
        }
        let Some(topic) = Sites::parse_topic(&cx.f, suffix) else {
            tracing::warn!("gateway: unknown key {key}");
            return Ok(());
        };
        self.carry_one(cx, topic, &bytes, key)
    }

    /// [`InState::carry`] of one sample of `topic` (`key`: where it came, for messages).
    fn carry_one(&mut self, cx: &InCtx, topic: Topic, bytes: &[u8], key: &str) -> Result<(), NodeError> {
        let InState { ports, dead, live, trace, .. } = self;
        let Some((_, p)) = ports.as_ref() else { return Ok(()) };
        let (g, f) = (&*cx.g, &*cx.f);
        // The wake-ups follow the deaths (issue 15): the control notices that cross here
        // update the dead set and the topology, exactly as the local nodes do.
        let topo = live.as_ref().unwrap_or(&cx.topo);
        let bad = || NodeError::Setup { node: "gateway-in".into(), what: format!("malformed sample on {key}") };
        let data = EventId::new(events::DATA);
        let ring = |n: &Option<Notifier<SyncSvc>>| {
            if let Some(n) = n {
                // A node that just died cannot be woken: counted by its own supervisor, not here.
                let _ = n.notify_with_custom_event_id(data);
            }
        };
        match topic {
            Topic::Desired(i) => {
                let m: JetMsg = from_bytes(bytes).ok_or_else(bad)?;
                trace.stamp(Stage::InReceived, m.publish_ns);
                if let Some(publ) = &p.desired[i] {
                    publ.send_copy(m).map_err(ipc_err("gateway-in", format_args!("publish agent {}", f.ids[i])))?;
                }
                // What agent i would have done here: its local wakees, physics, and (see the
                // module doc) its local followers it does not wake.
                for &w in &topo.wakees[i] {
                    if g.sites.agent[w] != g.me {
                        continue;
                    }
                    let k = topo.wakers[w].len() as u64;
                    let last = match &p.barrier {
                        Some(b) if k > 1 => b.arrive(Ring::Agent(w), m.tick, k),
                        _ => true,
                    };
                    if last {
                        ring(&p.agent_wake[w]);
                    }
                }
                for &w in &topo.followers[i] {
                    if g.sites.agent[w] == g.me && !topo.wakees[i].contains(&w) {
                        ring(&p.agent_wake[w]);
                    }
                }
                if g.sites.physics == g.me && topo.physics_wakers.contains(&i) {
                    let leaves = topo.physics_wakers.len() as u64;
                    let last = match &p.barrier {
                        Some(b) if leaves > 1 => b.arrive(Ring::Physics, m.tick, leaves),
                        _ => true,
                    };
                    if last {
                        ring(&p.physics_wake);
                    }
                }
                trace.stamp(Stage::InRung, m.publish_ns);
            }
            Topic::Plan => {
                let m: PlanMsg = from_bytes(bytes).ok_or_else(bad)?;
                if let Some(publ) = &p.plan {
                    publ.send_copy(m).map_err(ipc_err("gateway-in", "publish the plan"))?;
                }
                for &w in &topo.planner_wakees {
                    if g.sites.agent[w] == g.me {
                        ring(&p.agent_wake[w]);
                    }
                }
            }
            Topic::Telemetry => {
                let hs = std::mem::size_of::<TelemetryHeader>();
                let vs = std::mem::size_of::<VehicleWire>();
                if bytes.len() < hs || !(bytes.len() - hs).is_multiple_of(vs) {
                    return Err(bad());
                }
                let h: TelemetryHeader = from_bytes(&bytes[..hs]).ok_or_else(bad)?;
                let n = (bytes.len() - hs) / vs;
                if let Some(publ) = &p.telemetry {
                    let mut s = publ.loan_slice_uninit(n).map_err(ipc_err("gateway-in", "loan telemetry"))?;
                    *s.user_header_mut() = h;
                    let body = &bytes[hs..];
                    let s = s.write_from_fn(|i| from_bytes(&body[i * vs..(i + 1) * vs]).unwrap_or_default());
                    s.send().map_err(ipc_err("gateway-in", "publish telemetry"))?;
                }
                ring(&p.broker_wake);
            }
            Topic::Ack => {
                let m: AckMsg = from_bytes(bytes).ok_or_else(bad)?;
                if let Some(publ) = &p.ack {
                    publ.send_copy(m).map_err(ipc_err("gateway-in", "publish an ack"))?;
                }
                ring(&p.planner_wake);
            }
            Topic::Control => {
                let m: ControlMsg = from_bytes(bytes).ok_or_else(bad)?;
                if m.kind == control::AGENT_DEAD || m.kind == control::AGENT_ALIVE {
                    if let Some(&d) = f.index.get(&m.target) {
                        if dead[d] != (m.kind == control::AGENT_DEAD) {
                            dead[d] = m.kind == control::AGENT_DEAD;
                            *live = Some(Topology::for_policy(f, dead, g.spec.policy));
                        }
                    }
                }
                if let Some((publ, n)) = &p.control {
                    publ.send_copy(m).map_err(ipc_err("gateway-in", "publish control"))?;
                    let _ = n.notify_with_custom_event_id(EventId::new(events::CONTROL));
                }
            }
            Topic::Applied => {
                let m: AppliedMsg = from_bytes(bytes).ok_or_else(bad)?;
                if let Some(publ) = &p.applied {
                    publ.send_copy(m).map_err(ipc_err("gateway-in", "publish an applied notice"))?;
                }
            }
        }
        Ok(())
    }
}

/// gateway-in's node and ports: a publisher for every service some remote site feeds here,
/// the notifiers of the local wake-ups, the barrier.
fn open_inbound(g: &GatewaySpec, f: &Formation, topo: &Topology) -> Result<(Node<SyncSvc>, Inbound), NodeError> {
    let node = ipc::create_named_node::<SyncSvc>(&g.spec, "gateway-in", SignalHandlingMode::Disabled)?;
    let s = &g.sites;
    let me = g.me;
    let remote_here = |t: Topic| {
        s.publisher(t).is_some_and(|p| p != me) && s.consumers_under(f, topo, t, g.spec.policy).contains(&me)
    };
    let mut desired = Vec::with_capacity(f.len());
    for i in 0..f.len() {
        desired.push(if remote_here(Topic::Desired(i)) {
            Some(ipc::publisher(&node, &topics::desired(f.ids[i]))?)
        } else {
            None
        });
    }
    let plan = if remote_here(Topic::Plan) { Some(ipc::publisher(&node, &topics::plan())?) } else { None };
    let telemetry = if remote_here(Topic::Telemetry) {
        let svc = node
            .service_builder(&topics::telemetry())
            .publish_subscribe::<[VehicleWire]>()
            .user_header::<TelemetryHeader>()
            .open()
            .map_err(ipc_err("gateway-in", "open the telemetry service"))?;
        Some(
            svc.publisher_builder()
                .initial_max_slice_len(f.len())
                .create()
                .map_err(ipc_err("gateway-in", "publish telemetry"))?,
        )
    } else {
        None
    };
    let ack = if remote_here(Topic::Ack) { Some(ipc::publisher(&node, &topics::ack())?) } else { None };
    let control = if me != BROKER_SITE {
        Some((ipc::publisher(&node, &topics::control())?, ipc::notifier(&node, &topics::control())?))
    } else {
        None
    };
    let applied = if me == BROKER_SITE { Some(ipc::publisher(&node, &topics::applied())?) } else { None };
    let mut agent_wake = Vec::with_capacity(f.len());
    for i in 0..f.len() {
        agent_wake.push(if s.agent[i] == me {
            Some(ipc::notifier(&node, &topics::agent_wake(f.ids[i]))?)
        } else {
            None
        });
    }
    let physics_wake = if s.physics == me { Some(ipc::notifier(&node, &topics::physics_wake())?) } else { None };
    let broker_wake = if me == BROKER_SITE { Some(ipc::notifier(&node, &topics::broker_wake())?) } else { None };
    let planner_wake = if s.planner == me { Some(ipc::notifier(&node, &topics::planner_wake())?) } else { None };
    let barrier = if me != BROKER_SITE {
        Some(TickBarrier::open(&g.spec.namespace).map_err(zerr("open the tick barrier"))?)
    } else {
        None
    };
    let ports = Inbound {
        desired,
        plan,
        telemetry,
        ack,
        control,
        applied,
        agent_wake,
        physics_wake,
        broker_wake,
        planner_wake,
        barrier,
    };
    Ok((node, ports))
}

/// Pre-counts, on this site's ring of every remote node, the arrivals of its wakers that are
/// not here, for ticks `from..to` (see the module doc).
pub fn prefill(b: &TickBarrier, sites: &Sites, topo: &Topology, me: usize, from: u64, to: u64) {
    let n = sites.agent.len();
    for w in 0..n {
        if sites.agent[w] == me {
            continue;
        }
        let k = topo.wakers[w].len();
        let local = topo.wakers[w].iter().filter(|&&l| sites.agent[l] == me).count();
        if k > 1 && local > 0 && local < k {
            for t in from..to {
                for _ in 0..(k - local) {
                    b.arrive(Ring::Agent(w), t, k as u64);
                }
            }
        }
    }
    if sites.physics != me {
        let leaves = topo.physics_wakers.len();
        let local = topo.physics_wakers.iter().filter(|&&l| sites.agent[l] == me).count();
        if leaves > 1 && local > 0 && local < leaves {
            for t in from..to {
                for _ in 0..(leaves - local) {
                    b.arrive(Ring::Physics, t, leaves as u64);
                }
            }
        }
    }
}

/// How far ahead of the newest forwarded tick the rings are pre-counted.
const PREFILL_AHEAD: u64 = (TickBarrier::SLOTS / 2) as u64;

enum Source {
    Jet(usize, Subscriber<Svc, JetMsg, ()>),
    Plan(Subscriber<Svc, PlanMsg, ()>),
    Telemetry(Subscriber<Svc, [VehicleWire], TelemetryHeader>),
    Ack(Subscriber<Svc, AckMsg, ()>),
    Control(Subscriber<Svc, ControlMsg, ()>),
    Applied(Subscriber<Svc, AppliedMsg, ()>),
}

/// Every topic sent from here, with its destination sites and, for a topic sent on its own
/// key (not bundled), a zenoh publisher per destination.
type Pubs = Vec<(Topic, Vec<usize>, Vec<zenoh::pubsub::Publisher<'static>>)>;

/// Per site: the publisher of its [`Bundle`]s and the bundle being filled (`None`: no
/// bundled topic goes there from here).
type Bundles = Vec<Option<(zenoh::pubsub::Publisher<'static>, Bundle)>>;

/// Every zenoh publisher of gateway-out by what it carries (a topic, or `bundle`), for the
/// wait for the destinations' subscribers.
fn pending_matches<'a>(
    pubs: &'a Pubs,
    bundles: &'a Bundles,
) -> Vec<(String, Vec<&'a zenoh::pubsub::Publisher<'static>>)> {
    let mut v: Vec<_> = pubs.iter().map(|(t, _, p)| (format!("{t:?}"), p.iter().collect())).collect();
    v.push((BUNDLE_KEY.to_string(), bundles.iter().flatten().map(|(p, _)| p).collect()));
    v
}

/// The outbound side's node, sources, wake-up listeners, publishers and barrier.
type OutPorts = (Node<Svc>, Vec<Source>, Vec<Listener<Svc>>, Pubs, Bundles, Option<TickBarrier>);

fn outbound(
    g: &GatewaySpec,
    f: &Formation,
    topo: &Topology,
    stop: &AtomicBool,
    ready: mpsc::Sender<Result<(), NodeError>>,
) -> Result<(), NodeError> {
    let me = g.me;
    let s = &g.sites;
    let setup = || -> Result<OutPorts, NodeError> {
        let node = ipc::create_named_node(&g.spec, "gateway-out", SignalHandlingMode::Disabled)?;
        let name = "gateway-out";
        let buf = g.spec.limits.buffer;
        let mut topics_out = Vec::new();
        for i in 0..f.len() {
            topics_out.push(Topic::Desired(i));
        }
        topics_out.extend([Topic::Plan, Topic::Telemetry, Topic::Ack, Topic::Control, Topic::Applied]);
        let mut sources = Vec::new();
        let mut pubs: Pubs = Vec::new();
        let mut bundles: Bundles = (0..s.names.len()).map(|_| None).collect();
        let express = express();
        for t in topics_out {
            let here = match s.publisher(t) {
                Some(p) => p == me,
                None => me != BROKER_SITE, // applied: every node site sends to the broker
            };
            if !here {
                continue;
            }
            let dests: Vec<usize> =
                s.consumers_under(f, topo, t, g.spec.policy).into_iter().filter(|&d| d != me).collect();
            if dests.is_empty() {
                continue;
            }
            let src = match t {
                Topic::Desired(i) => Source::Jet(i, ipc::subscriber(&node, &topics::desired(f.ids[i]), buf)?),
                Topic::Plan => Source::Plan(ipc::subscriber(&node, &topics::plan(), buf.max(64))?),
                Topic::Telemetry => {
                    let svc = node
                        .service_builder(&topics::telemetry())
                        .publish_subscribe::<[VehicleWire]>()
                        .user_header::<TelemetryHeader>()
                        .open()
                        .map_err(ipc_err(name, "open the telemetry service"))?;
                    let pn = PortName::new(name).map_err(ipc_err(name, "name the port"))?;
                    Source::Telemetry(
                        svc.subscriber_builder()
                            .buffer_size(buf.max(64))
                            .name(&pn)
                            .create()
                            .map_err(ipc_err(name, "subscribe to telemetry"))?,
                    )
                }
                Topic::Ack => Source::Ack(ipc::subscriber(&node, &topics::ack(), buf)?),
                Topic::Control => Source::Control(ipc::subscriber(&node, &topics::control(), buf)?),
                Topic::Applied => {
                    Source::Applied(ipc::subscriber(&node, &topics::applied(), ipc::applied_buffer::<Svc>(f.len()))?)
                }
            };
            sources.push(src);
            // One priority for every topic keeps the causal order of the link (module
            // doc). Express only on request ([`EXPRESS_ENV`]).
            let declare = |d: usize, suffix: &str| {
                let key = format!("{}/{suffix}", site_prefix(&g.run_id, &s.names[d]));
                g.outbound[d]
                    .declare_publisher(key.clone())
                    .congestion_control(CongestionControl::Block)
                    .express(express)
                    .wait()
                    .map_err(zerr(format_args!("declare the zenoh publisher {key}")))
            };
            let mut v = Vec::new();
            for &d in &dests {
                if Record::of(f, t).is_some() {
                    if bundles[d].is_none() {
                        bundles[d] = Some((declare(d, BUNDLE_KEY)?, Bundle::default()));
                    }
                } else {
                    v.push(declare(d, &Sites::topic_key(f, t))?);
                }
            }
            pubs.push((t, dests, v));
        }
        // Wake-ups of nodes that are not here: this gateway is their listener on this site.
        let mut listeners = Vec::new();
        for i in 0..f.len() {
            if s.agent[i] != me {
                listeners.push(ipc::listener(&node, &topics::agent_wake(f.ids[i]))?);
            }
        }
        if s.physics != me {
            listeners.push(ipc::listener(&node, &topics::physics_wake())?);
        }
        if me != BROKER_SITE {
            listeners.push(ipc::listener(&node, &topics::broker_wake())?);
        } else {
            listeners.push(ipc::listener(&node, &topics::control())?);
            if s.planner != me {
                listeners.push(ipc::listener(&node, &topics::planner_wake())?);
            }
        }
        let barrier = if me != BROKER_SITE {
            let b = TickBarrier::open(&g.spec.namespace).map_err(zerr("open the tick barrier"))?;
            prefill(&b, s, topo, me, 0, PREFILL_AHEAD);
            Some(b)
        } else {
            None
        };
        // Every destination's subscriber must be known before anything is sent.
        let deadline = Instant::now() + g.match_timeout;
        let singles = pubs;
        let pubs = pending_matches(&singles, &bundles);
        for (t, v) in &pubs {
            for p in v {
                loop {
                    let matched = p.matching_status().wait().map(|m| m.matching()).unwrap_or(false);
                    if matched {
                        break;
                    }
                    if g.abort.as_ref().is_some_and(|a| a()) {
                        return Err(NodeError::Setup {
                            node: name.into(),
                            what: "the start-up was aborted while waiting for the other sites' subscribers".into(),
                        });
                    }
                    if Instant::now() > deadline {
                        return Err(NodeError::Setup {
                            node: name.into(),
                            what: format!(
                                "no subscriber of {} ({t:?}) within {:.0} s: is that site connected?",
                                p.key_expr(),
                                g.match_timeout.as_secs_f64()
                            ),
                        });
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        }
        drop(pubs);
        Ok((node, sources, listeners, singles, bundles, barrier))
    };
    let (_node, sources, listeners, pubs, mut bundles, barrier) = match setup() {
        Ok(x) => x,
        Err(e) => {
            let msg = e.to_string();
            let _ = ready.send(Err(e));
            return Err(NodeError::Setup { node: "gateway-out".into(), what: msg });
        }
    };
    let ws = ipc::wait_set::<Svc>("gateway-out", SignalHandlingMode::Disabled)?;
    let mut guards = Vec::new();
    for l in &listeners {
        guards.push(ws.attach_notification(l).map_err(ipc_err("gateway-out", "attach a listener"))?);
    }
    // The listeners whose descriptor woke the wait: only those are drained.
    let mut fired: Vec<usize> = Vec::with_capacity(listeners.len());
    let _interval =
        ws.attach_interval(Duration::from_millis(50)).map_err(ipc_err("gateway-out", "attach the interval"))?;
    let _ = ready.send(Ok(()));
    drop(ready);
    // One copy out of iceoryx2 per sample, moved into zenoh for its last destination.
    let put = |t: Topic, bytes: Vec<u8>| -> Result<(), NodeError> {
        if let Some((_, _, v)) = pubs.iter().find(|(x, _, _)| *x == t) {
            if let Some((last, rest)) = v.split_last() {
                for p in rest {
                    p.put(bytes.clone()).wait().map_err(zerr(format_args!("put on {}", p.key_expr())))?;
                }
                last.put(bytes).wait().map_err(zerr(format_args!("put on {}", last.key_expr())))?;
            }
        }
        Ok(())
    };
    let n = f.len();
    let mut prefilled = PREFILL_AHEAD;
    let mut batch: Vec<(u64, usize, Topic, Vec<u8>)> = Vec::new();
    let mut jets: Vec<u64> = Vec::new();
    let mut trace = Trace::from_env();
    while !stop.load(Ordering::SeqCst) {
        fired.clear();
        let r = ws
            .wait_and_process_once_with_timeout(
                |id| {
                    fired.extend(guards.iter().enumerate().filter(|(_, g)| id.has_event_from(g)).map(|(k, _)| k));
                    CallbackProgression::Continue
                },
                Duration::from_millis(100),
            )
            .map_err(ipc_err("gateway-out", "wait"))?;
        if matches!(r, ipc::WaitSetRunResult::TerminationRequest | ipc::WaitSetRunResult::Interrupt) {
            // A signal woke the wait (EINTR): the broker or daemon handles it (the gateway's
            // WaitSet does not: [`ipc::signal_mode`]) and stops the gateway through its stop
            // flag. Do not spin meanwhile.
            std::thread::sleep(Duration::from_millis(5));
        }
        for &k in &fired {
            let _ = listeners[k].try_wait(|_| {});
        }
        // Drain against causal order, send in causal order (module doc).
        batch.clear();
        for src in sources.iter().rev() {
            match src {
                Source::Control(sub) => {
                    while let Some(x) = sub.receive().map_err(ipc_err("gateway-out", "receive control"))? {
                        put(Topic::Control, bytes_of(x.payload()).to_vec())?;
                    }
                }
                Source::Ack(sub) => {
                    while let Some(x) = sub.receive().map_err(ipc_err("gateway-out", "receive acks"))? {
                        put(Topic::Ack, bytes_of(x.payload()).to_vec())?;
                    }
                }
                Source::Applied(sub) => {
                    while let Some(x) = sub.receive().map_err(ipc_err("gateway-out", "receive applied"))? {
                        put(Topic::Applied, bytes_of(x.payload()).to_vec())?;
                    }
                }
                Source::Telemetry(sub) => {
                    while let Some(x) = sub.receive().map_err(ipc_err("gateway-out", "receive telemetry"))? {
                        let h = *x.user_header();
                        let mut b = bytes_of(&h).to_vec();
                        for v in x.payload() {
                            b.extend_from_slice(bytes_of(v));
                        }
                        batch.push((h.tick, n + 1, Topic::Telemetry, b));
                    }
                }
                Source::Jet(i, sub) => {
                    while let Some(x) = sub.receive().map_err(ipc_err("gateway-out", "receive a jet"))? {
                        let m = *x.payload();
                        trace.stamp(Stage::OutDrained, m.publish_ns);
                        batch.push((m.tick, 1 + i, Topic::Desired(*i), bytes_of(&m).to_vec()));
                    }
                }
                Source::Plan(sub) => {
                    while let Some(x) = sub.receive().map_err(ipc_err("gateway-out", "receive the plan"))? {
                        let m = *x.payload();
                        batch.push((m.tick, 0, Topic::Plan, bytes_of(&m).to_vec()));
                    }
                }
            }
        }
        batch.sort_by_key(|(tick, stage, _, _)| (*tick, *stage));
        // Into one bundle per destination, in that order; a full bundle goes at once.
        for (tick, _, t, b) in batch.drain(..) {
            if let Some(bar) = &barrier {
                if tick + PREFILL_AHEAD > prefilled {
                    prefill(bar, s, topo, me, prefilled, tick + PREFILL_AHEAD);
                    prefilled = tick + PREFILL_AHEAD;
                }
            }
            let (Some(r), Some((_, dests, _))) = (Record::of(f, t), pubs.iter().find(|(x, _, _)| *x == t)) else {
                continue;
            };
            if let Topic::Desired(_) = t {
                if let Some(m) = from_bytes::<JetMsg>(&b) {
                    jets.push(m.publish_ns);
                }
            }
            for &d in dests {
                if let Some((p, bundle)) = &mut bundles[d] {
                    if !bundle.is_empty() && bundle.len() + b.len() > Bundle::FLUSH {
                        p.put(bundle.take()).wait().map_err(zerr(format_args!("put on {}", p.key_expr())))?;
                    }
                    bundle.push(r, &b);
                }
            }
        }
        for (p, bundle) in bundles.iter_mut().flatten() {
            if !bundle.is_empty() {
                p.put(bundle.take()).wait().map_err(zerr(format_args!("put on {}", p.key_expr())))?;
            }
        }
        for ns in jets.drain(..) {
            trace.stamp(Stage::OutPut, ns);
        }
    }
    drop(guards);
    trace.print(&g.sites.names[g.me], "out");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_structs_round_trip_through_their_bytes() {
        let m = AckMsg { tick: 7, ns: 99 };
        let back: AckMsg = from_bytes(bytes_of(&m)).unwrap();
        assert_eq!((back.tick, back.ns), (7, 99));
        assert!(from_bytes::<AckMsg>(&[0u8; 15]).is_none());
    }

    #[test]
    fn a_bundle_gives_back_its_records_in_order_and_names_a_cut_one() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let mut b = Bundle::default();
        assert!(b.is_empty());
        let recs = [(Topic::Plan, vec![1u8, 2, 3]), (Topic::Desired(5), vec![9; 40]), (Topic::Telemetry, vec![])];
        for (t, bytes) in &recs {
            b.push(Record::of(&f, *t).unwrap(), bytes);
        }
        assert!(Record::of(&f, Topic::Control).is_none(), "control has a key of its own");
        let bytes = b.take();
        assert!(b.is_empty());
        let back: Vec<(Topic, Vec<u8>)> =
            Bundle::records(&bytes).map(|r| r.unwrap()).map(|(r, x)| (r.topic(&f).unwrap(), x.to_vec())).collect();
        assert_eq!(back, recs);
        // A cut body is malformed once, then the iteration ends.
        let cut: Vec<_> = Bundle::records(&bytes[..bytes.len() - 30]).collect();
        assert_eq!(cut.len(), 2);
        assert!(cut[0].is_some() && cut[1].is_none());
        // An unknown agent id has no topic.
        assert_eq!(Record { tag: Record::DESIRED, id: 99_999 }.topic(&f), None);
    }

    #[test]
    fn topic_keys_name_agent_ids_and_parse_back() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        for t in [Topic::Desired(5), Topic::Plan, Topic::Telemetry, Topic::Ack, Topic::Control, Topic::Applied] {
            assert_eq!(Sites::parse_topic(&f, &Sites::topic_key(&f, t)), Some(t));
        }
        assert_eq!(Sites::topic_key(&f, Topic::Desired(5)), format!("desired/{}", f.ids[5]));
        assert_eq!(Sites::parse_topic(&f, "desired/99999"), None);
    }

    #[test]
    fn prefill_completes_a_mixed_ring_with_the_local_arrivals() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let topo = Topology::new(&f);
        // An interior leader (three wakers) on site 2, one of its wakers on site 1 with it.
        let w = (0..f.len()).find(|&i| topo.wakers[i].len() == 3).unwrap();
        let mut agent = vec![2usize; f.len()];
        agent[topo.wakers[w][0]] = 1;
        let sites = Sites { names: vec!["broker".into(), "a".into(), "b".into()], agent, planner: 1, physics: 1 };
        let ns = mlcd_common::naming::RunNamespace::from_id(
            std::path::Path::new("/tmp"),
            &format!("gwtest{}", std::process::id()),
        );
        let b = TickBarrier::create(&ns, f.len()).unwrap();
        prefill(&b, &sites, &topo, 1, 0, 4);
        // Site 1's one local waker is the last arrival of every prefilled tick.
        for t in 0..4 {
            assert!(b.arrive(Ring::Agent(w), t, 3), "tick {t}");
        }
        assert!(!b.arrive(Ring::Agent(w), 4, 3), "tick 4 was not prefilled");
        drop(b);
        std::fs::remove_file(TickBarrier::path(&ns)).unwrap();
    }
}
