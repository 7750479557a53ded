//! `mlcd host`: the daemon of one machine (docs/hosts.md).
//!
//! It listens on its zenoh endpoint, holds the liveliness token `mlcd/host/<name>`, answers
//! the handshake and spawn requests. For each run it makes its own iceoryx2 namespace (the
//! run id with the site appended, so that daemons sharing one machine in tests never meet),
//! creates every service and the tick barrier, starts the gateway and its nodes with the
//! broker's own launch code (`mlcd node …`, children of the daemon), reports readiness and
//! node exits on `mlcd/run/<run>/report/<name>`, and when the nodes have ended — after the
//! broker's STOP, or at once when the broker's liveliness token goes — removes everything
//! of the run (nodes, /dev/shm, namespace) and reports `Done` with the nodes' profiles.
//! The nodes' logs stay on the host, in `<ipc base>/<run>s<site>.out/logs/`, when some node
//! failed (or the broker went away); after a clean run that directory is removed.

use super::protocol::{self, Command, Hello, HelloReply, Report, SpawnReply, SpawnRequest};
use crate::cli::HostArgs;
use crate::error::CliError;
use crate::error::CmdResult;
use crate::launch::nodes::{Fleet, Mode};
use crate::launch::sentinel::Sentinel;
use crate::launch::services::Services;
use anyhow::anyhow;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use mlcd_agents::gateway::{Gateway, GatewaySpec};
use mlcd_agents::ipc::Svc;
use mlcd_agents::{NodeKind, RunSpec, Topology};
use mlcd_common::formation::Formation;
use mlcd_common::naming::{RunNamespace, DEFAULT_BASE_DIR};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

static TERMINATE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    TERMINATE.store(true, Ordering::SeqCst);
}

/// SIGTERM / SIGINT end the daemon (its runs are stopped and cleaned first).
fn install_handlers() {
    // SAFETY: the handler only stores to an atomic (async-signal-safe).
    unsafe {
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).unwrap_or_else(|_| "host".into())
}

/// The default listen endpoint.
pub const DEFAULT_LISTEN: &str = "tcp/0.0.0.0:7447";

/// `mlcd host`.
pub fn run(args: &HostArgs) -> CmdResult {
    let name = args.name.clone().unwrap_or_else(hostname);
    if name.is_empty() || name == "broker" || !name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)) {
        return Err(CliError::bad(anyhow!("--name `{name}`: use letters, digits, - _ . (and not `broker`)")));
    }
    let listen = args.listen.clone().unwrap_or_else(|| DEFAULT_LISTEN.to_string());
    if !listen.starts_with("tcp/") {
        return Err(CliError::bad(anyhow!(
            "--listen `{listen}`: expected a zenoh TCP endpoint such as tcp/0.0.0.0:7447"
        )));
    }
    let cfg = protocol::config(std::slice::from_ref(&listen), &[]).map_err(CliError::bad)?;
    let session = zenoh::open(cfg).wait().map_err(|e| CliError::bad(anyhow!("--listen {listen}: {e}")))?;
    let _token = session
        .liveliness()
        .declare_token(protocol::host_token(&name))
        .wait()
        .map_err(|e| CliError::failed(anyhow!("declare the liveliness token: {e}")))?;
    let queries = session
        .declare_queryable(format!("mlcd/host/{name}/*"))
        .wait()
        .map_err(|e| CliError::failed(anyhow!("declare the queryable: {e}")))?;
    // issue 15 (hostperf): raw pings for `mlcd bench latency --hosts`, answered on this session.
    let _pong = crate::command::bench_zenoh::serve_pong(&session, &crate::command::bench_zenoh::host_key(&name))
        .map_err(|e| CliError::failed(anyhow!("declare the raw ping echo: {e}")))?;
    // The heartbeat the broker times this host's link by (runtime.hosts.hosts[k].link).
    let _beat = super::link::Beat::start(&session, &name).map_err(CliError::failed)?;
    install_handlers();
    // issue 15 session 9: a bad MLCD_GATEWAY_NICE is refused here, not at the first run.
    mlcd_agents::gateway::priority::wanted().map_err(|e| CliError::bad(anyhow!(e)))?;
    // What a killed daemon (or its nodes) left here: dead runs' namespaces and /dev/shm.
    let cleaned = crate::launch::namespace::clean_stale(&RunNamespace::base_dir());
    if !cleaned.removed.is_empty() {
        eprintln!("mlcd host {name}: removed what dead runs left: {}", cleaned.removed.join(", "));
    }
    println!("mlcd host {name}: listening on {listen} (protocol {}, mlcd {})", protocol::protocol(), protocol::VERSION);
    let hello_key = protocol::hello_key(&name);
    let spawn_key = protocol::spawn_key(&name);
    let mut runs: Vec<(Arc<AtomicBool>, std::thread::JoinHandle<()>)> = Vec::new();
    while !TERMINATE.load(Ordering::SeqCst) {
        // iceoryx2 installs its own handlers with the first node of a run: ours win again.
        install_handlers();
        runs.retain(|(_, h)| !h.is_finished());
        let q = match queries.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(q)) => q,
            Ok(None) => continue,
            Err(_) => break,
        };
        let key = q.key_expr().as_str().to_string();
        let body = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        let answer = if key == hello_key {
            let mine =
                HelloReply { name: name.clone(), protocol: protocol::protocol(), version: protocol::VERSION.into() };
            if let Ok(h) = serde_json::from_slice::<Hello>(&body) {
                eprintln!("mlcd host {name}: hello from a broker (protocol {}, mlcd {})", h.protocol, h.version);
            }
            serde_json::to_vec(&mine).unwrap_or_default()
        } else if key == spawn_key {
            let reply = match serde_json::from_slice::<SpawnRequest>(&body) {
                Err(e) => SpawnReply::Refused(format!("host {name}: malformed spawn request: {e}")),
                Ok(req) if req.protocol != protocol::protocol() => SpawnReply::Refused(format!(
                    "host {name} speaks protocol {}, the broker {}",
                    protocol::protocol(),
                    req.protocol
                )),
                Ok(req) => {
                    let stop = Arc::new(AtomicBool::new(false));
                    let (tx, rx) = std::sync::mpsc::channel();
                    let (s2, n2, st2) = (session.clone(), name.clone(), stop.clone());
                    match std::thread::Builder::new()
                        .name(format!("run-{}", req.spec.namespace.run_id))
                        .spawn(move || host_run(&s2, &n2, req, st2, tx))
                    {
                        Ok(h) => {
                            runs.push((stop, h));
                            rx.recv_timeout(Duration::from_secs(120)).unwrap_or_else(|_| {
                                SpawnReply::Refused(format!("host {name}: the run did not start within 120 s"))
                            })
                        }
                        Err(e) => SpawnReply::Refused(format!("host {name}: cannot start a run thread: {e}")),
                    }
                }
            };
            serde_json::to_vec(&reply).unwrap_or_default()
        } else {
            continue;
        };
        if let Err(e) = q.reply(q.key_expr().clone(), answer).wait() {
            eprintln!("mlcd host {name}: unable to answer {key}: {e}");
        }
    }
    for (stop, _) in &runs {
        stop.store(true, Ordering::SeqCst);
    }
    for (_, h) in runs {
        let _ = h.join();
    }
    eprintln!("mlcd host {name}: stopped");
    Ok(crate::exit_codes::SUCCESS)
}

/// A run's namespace lock on this host (the same protocol as the broker's: flock on
/// `<base>/<id>.lock`, so that another run's stale-namespace cleaner leaves it alone).
struct HostLock {
    _file: std::fs::File,
    path: PathBuf,
}

impl HostLock {
    fn take(ns: &RunNamespace) -> std::io::Result<Self> {
        let path = ns.lock_file();
        let tmp = path.with_extension("lock.tmp");
        let f = ns.in_base(|| std::fs::File::create(&tmp))?;
        // SAFETY: flock on a valid, open descriptor.
        if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            return Err(std::io::Error::other("another run holds this namespace"));
        }
        std::fs::rename(&tmp, &path)?;
        Ok(Self { _file: f, path })
    }
}

impl Drop for HostLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        // The default base on /dev/shm goes with the last run in it (rmdir of a non-empty
        // directory fails), as the broker's does.
        if let Some(base) = self.path.parent().filter(|b| *b == Path::new(DEFAULT_BASE_DIR)) {
            let _ = std::fs::remove_dir(base);
        }
    }
}

/// Everything a host run holds; dropped in order by [`host_run`].
struct Part {
    fleet: Fleet,
    gateway: Gateway,
    svc: Services,
    _node: Node<Svc>,
    _barrier: mlcd_agents::barrier::TickBarrier,
    _peers: Option<zenoh::Session>,
}

/// The part's directory on this host (`<ipc base>/<part id>.out`, with `logs/` and
/// `profile/`), made empty.
fn part_dir(ns: &RunNamespace) -> Result<PathBuf, String> {
    let out = ns.base.join(format!("{}.out", ns.run_id));
    let _ = std::fs::remove_dir_all(&out);
    for d in [out.clone(), out.join("logs"), out.join("profile")] {
        std::fs::create_dir_all(&d).map_err(|e| format!("unable to create {}: {e}", d.display()))?;
    }
    Ok(out)
}

/// Whether the part must give up (the broker went away, or the daemon stops).
type Abort = Arc<dyn Fn() -> bool + Send + Sync>;

#[allow(clippy::too_many_arguments)]
fn start_part(
    session: &zenoh::Session,
    req: &SpawnRequest,
    ns: &RunNamespace,
    out: &Path,
    sentinel: Option<&Sentinel>,
    abort: Abort,
    reply: std::sync::mpsc::Sender<SpawnReply>,
) -> Result<(Part, RunSpec), String> {
    let f = Formation::new(&req.spec.scenario).map_err(|e| e.to_string())?;
    let topo = Topology::new(&f);
    let mut spec = req.spec.clone();
    spec.namespace = ns.clone();
    spec.out = out.to_path_buf();
    let cfg = ns.config(&spec.limits).map_err(|e| e.to_string())?;
    ns.write_config(&cfg).map_err(|e| e.to_string())?;
    let spec_file = RunSpec::file(ns);
    spec.write(&spec_file).map_err(|e| e.to_string())?;
    let node_name = NodeName::new("host").map_err(|e| format!("{e:?}"))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&cfg)
        .create::<Svc>()
        .map_err(|e| format!("unable to create the host's iceoryx2 node: {e:?}"))?;
    let svc = Services::create(&node, &spec, &f, &topo).map_err(|e| e.to_string())?;
    let barrier = mlcd_agents::barrier::TickBarrier::create(ns, f.len())
        .map_err(|e| format!("unable to create the tick barrier: {e}"))?;
    // Other hosts: one more session that connects to their daemons (they listen).
    let others: Vec<String> = (1..req.endpoints.len())
        .filter(|&k| k != req.site && req.sites.node_sites().contains(&k))
        .map(|k| req.endpoints[k].clone())
        .collect();
    let peers = if others.is_empty() {
        None
    } else {
        let c = protocol::config(&[], &others).map_err(|e| e.to_string())?;
        Some(zenoh::open(c).wait().map_err(|e| format!("unable to connect to the other hosts: {e}"))?)
    };
    let outbound =
        (0..req.sites.names.len())
            .map(|k| {
                if k == 0 || k == req.site {
                    session.clone()
                } else {
                    peers.clone().unwrap_or_else(|| session.clone())
                }
            })
            .collect();
    let mut kinds = Vec::new();
    if req.sites.planner == req.site {
        kinds.push(NodeKind::Planner);
        // issue 15 (hostperf): the in-run probe sits with the planner that wakes it.
        if spec.probe {
            kinds.push(NodeKind::Probe);
        }
    }
    if req.sites.physics == req.site {
        kinds.push(NodeKind::Physics);
    }
    kinds.extend((0..f.len()).filter(|&i| req.sites.agent[i] == req.site).map(|i| NodeKind::Agent(f.ids[i])));
    let names = kinds.iter().map(|k| k.node_name()).collect();
    let started = SpawnReply::Started { nodes: names, out: spec.out.display().to_string() };
    // The broker hears back as soon as our subscriber exists; its gateway starts then.
    let gateway = Gateway::start(GatewaySpec {
        spec: spec.clone(),
        run_id: req.spec.namespace.run_id.clone(),
        sites: req.sites.clone(),
        me: req.site,
        inbound: session.clone(),
        outbound,
        match_timeout: Duration::from_secs(30),
        on_subscribed: Some(Box::new(move || {
            let _ = reply.send(started);
        })),
        // A failed start-up elsewhere ends the broker, whose token then goes: stop waiting
        // for the failed host's subscribers at once (issue 15, hostedge).
        abort: Some(Box::new(move || abort())),
    })
    .map_err(|e| e.to_string())?;
    // The sentinel (started before any file of the part) is told every node's pid.
    let reporter = sentinel.and_then(Sentinel::reporter);
    let fleet = Fleet::start(Mode::Process, &spec, &spec_file, &spec.out.join("logs"), &kinds, reporter)
        .map_err(|e| e.to_string())?;
    Ok((Part { fleet, gateway, svc, _node: node, _barrier: barrier, _peers: peers }, spec))
}

fn put_report(session: &zenoh::Session, key: &str, r: &Report) {
    if let Ok(b) = serde_json::to_vec(r) {
        let _ = session.put(key, b).congestion_control(zenoh::qos::CongestionControl::Block).wait();
    }
}

/// One run on this host: start, report, watch, clean up.
fn host_run(
    session: &zenoh::Session,
    name: &str,
    req: SpawnRequest,
    stop: Arc<AtomicBool>,
    reply: std::sync::mpsc::Sender<SpawnReply>,
) {
    let run_id = req.spec.namespace.run_id.clone();
    let ns = RunNamespace::from_id(&RunNamespace::base_dir(), &format!("{run_id}s{}", req.site));
    let report = protocol::report_key(&run_id, name);
    let lock = match HostLock::take(&ns) {
        Ok(l) => l,
        Err(e) => {
            let _ = reply.send(SpawnReply::Refused(format!("host {name}: namespace {}: {e}", ns.run_id)));
            return;
        }
    };
    // The broker's liveliness: its token going away ends this part at once, its start-up
    // included (the callback runs on zenoh's task, so a part blocked in its gateway's wait
    // for subscribers hears it too).
    let seen = Arc::new(AtomicBool::new(false));
    let gone = Arc::new(AtomicBool::new(false));
    let broker_alive = {
        let (seen, gone) = (seen.clone(), gone.clone());
        session
            .liveliness()
            .declare_subscriber(protocol::broker_token(&run_id))
            .history(true)
            .callback(move |s| match s.kind() {
                zenoh::sample::SampleKind::Put => seen.store(true, Ordering::SeqCst),
                zenoh::sample::SampleKind::Delete => gone.store(true, Ordering::SeqCst),
            })
            .wait()
    };
    if let Err(e) = &broker_alive {
        eprintln!("mlcd host {name}: run {run_id}: unable to watch the broker's liveliness: {e}");
    }
    let abort: Abort = {
        let (gone, stop) = (gone.clone(), stop.clone());
        Arc::new(move || gone.load(Ordering::SeqCst) || stop.load(Ordering::SeqCst))
    };
    let fail = |e: String, sentinel: Option<Sentinel>| {
        eprintln!("mlcd host {name}: run {run_id}: {e}");
        // Refused if the broker still waits for the answer, else reported.
        let _ = reply.send(SpawnReply::Refused(format!("host {name}: {e}")));
        put_report(session, &report, &Report::Failed(format!("host {name}: {e}")));
        crate::launch::namespace::remove_dead(&ns);
        let _ = std::fs::remove_file(ns.config_file());
        let _ = std::fs::remove_file(RunSpec::file(&ns));
        let _ = std::fs::remove_file(mlcd_agents::barrier::TickBarrier::path(&ns));
        if let Some(s) = sentinel {
            s.finish();
        }
    };
    // The sentinel before the part's first file in /dev/shm (issue 15, hostedge: started
    // after the gateway's wait for subscribers, a daemon killed during that wait left the
    // part's ≈ 259 files behind).
    let started = part_dir(&ns).and_then(|out| {
        let s = Sentinel::start_host(&ns, &lock._file, &out, name).map_err(|e| e.to_string())?;
        Ok((out, s))
    });
    let (out, sentinel) = match started {
        Ok(x) => x,
        Err(e) => {
            fail(e, None);
            drop(lock);
            return;
        }
    };
    let (mut part, spec) = match start_part(session, &req, &ns, &out, sentinel.as_ref(), abort, reply.clone()) {
        Ok(x) => x,
        Err(e) => {
            fail(e, sentinel);
            drop(lock);
            return;
        }
    };
    // The broker's commands: fault injection on our nodes, restarts, the end of the run.
    let commands = session.declare_subscriber(protocol::command_key(&run_id, name)).wait();
    if let Err(e) = &commands {
        eprintln!("mlcd host {name}: run {run_id}: unable to subscribe to the broker's commands: {e}");
    }
    let mut ready = 0;
    let t0 = Instant::now();
    let mut lost_broker = false;
    // A node died by a signal (a fault): the part then lives until the broker's `End`, so that
    // a restart can still come even when every node here is dead.
    let mut died = false;
    let mut ended = false;
    while part.fleet.running() > 0 || (died && !ended) {
        let _ = part.svc.wake.try_wait(|_| {});
        if let Ok(sub) = &commands {
            while let Ok(Some(s)) = sub.try_recv() {
                match serde_json::from_slice::<Command>(&s.payload().to_bytes()) {
                    Ok(c) => obey(&mut part.fleet, &spec, c, &mut ended, name),
                    Err(e) => eprintln!("mlcd host {name}: run {run_id}: malformed command: {e}"),
                }
            }
        }
        let before: Vec<bool> = part.fleet.nodes.iter().map(|n| n.exit.is_some()).collect();
        let failure = part.fleet.poll();
        let deaths = part.fleet.take_deaths();
        for (n, was) in part.fleet.nodes.iter().zip(before) {
            if !was && !deaths.iter().any(|d| d.0 == n.kind) {
                if let Some(Err(how)) = &n.exit {
                    put_report(session, &report, &Report::Exited { node: n.kind.node_name(), how: how.clone() });
                }
            }
        }
        if let Some(why) = failure {
            eprintln!("mlcd host {name}: {why}");
        }
        if !deaths.is_empty() {
            died = true;
            let listed = clean_dead(&spec, &deaths);
            // The ready count without the dead first, so the broker never counts a dead node
            // as ready when it waits for a replacement.
            ready = part.svc.ready_nodes();
            put_report(session, &report, &Report::Ready(ready));
            for (kind, _) in &deaths {
                let how = part
                    .fleet
                    .nodes
                    .iter()
                    .rev()
                    .find(|n| n.kind == *kind)
                    .and_then(|n| n.exit.clone())
                    .and_then(|e| e.err())
                    .unwrap_or_else(|| "killed".into());
                let listed = listed.contains(kind);
                put_report(session, &report, &Report::Died { node: *kind, how, listed });
            }
        }
        let now_ready = part.svc.ready_nodes();
        if now_ready != ready {
            ready = now_ready;
            put_report(session, &report, &Report::Ready(ready));
        }
        lost_broker |= gone.load(Ordering::SeqCst);
        // A broker that never showed its token within a while is gone too.
        if !seen.load(Ordering::SeqCst) && t0.elapsed() > Duration::from_secs(30) {
            lost_broker = true;
        }
        if lost_broker || stop.load(Ordering::SeqCst) {
            eprintln!("mlcd host {name}: the broker of run {run_id} is gone: stopping its nodes");
            part.fleet.signal(nix::sys::signal::Signal::SIGTERM);
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    drop(commands);
    part.fleet.wait_all(Duration::from_secs(3));
    let mut profiles = Vec::new();
    if let Ok(rd) = std::fs::read_dir(spec.out.join("profile")) {
        for e in rd.flatten() {
            if let (Some(n), Ok(t)) = (e.file_name().to_str().map(String::from), std::fs::read_to_string(e.path())) {
                profiles.push((n, t));
            }
        }
    }
    // The nodes' files: removed when every node ended cleanly, else kept for their logs.
    let clean = part.fleet.nodes.iter().all(|n| matches!(n.exit, Some(Ok(()))));
    if clean && !lost_broker {
        let _ = std::fs::remove_dir_all(&spec.out);
    } else {
        eprintln!("mlcd host {name}: run {run_id}: the nodes' logs are kept in {}", spec.out.display());
    }
    let Part { fleet, mut gateway, svc, _node, _barrier, _peers } = part;
    if let Err(e) = gateway.stop() {
        eprintln!("mlcd host {name}: gateway: {e}");
    }
    drop((fleet, gateway, svc, _node, _barrier));
    let left = crate::launch::namespace::remove_dead(&ns);
    let _ = std::fs::remove_file(ns.config_file());
    let _ = std::fs::remove_file(RunSpec::file(&ns));
    let _ = std::fs::remove_file(mlcd_agents::barrier::TickBarrier::path(&ns));
    let _ = std::fs::remove_file(mlcd_agents::planner::Resume::file(&ns));
    if let Some(s) = sentinel {
        s.finish();
    }
    drop(lock);
    if !lost_broker {
        put_report(session, &report, &Report::Done { profiles, left });
    }
    drop(_peers);
}

/// Carries out one of the broker's commands on this host's nodes.
fn obey(fleet: &mut Fleet, spec: &RunSpec, c: Command, ended: &mut bool, name: &str) {
    match c {
        Command::Kill(k) => {
            fleet.kill(k);
        }
        Command::Stop(k) => {
            // The broker times the stop and sends `Cont`; `until` only bounds thread mode.
            fleet.stop(k, Instant::now() + Duration::from_secs(3600));
        }
        Command::Cont(k) => fleet.cont(k),
        Command::Respawn(k, resume) => {
            if let Some(text) = resume {
                let path = mlcd_agents::planner::Resume::file(&spec.namespace);
                if let Err(e) = std::fs::write(&path, text) {
                    eprintln!("mlcd host {name}: unable to write {}: {e}", path.display());
                }
            }
            if let Err(e) = fleet.respawn(k, true) {
                // The broker's restart guard names the node that never became ready.
                eprintln!("mlcd host {name}: unable to restart {}: {e}", k.node_name());
            }
        }
        Command::End => *ended = true,
    }
}

/// Confirms dead nodes with iceoryx2 (`Node::list` on this host's namespace: the kernel
/// released their liveness locks) and removes their stale resources, so that a replacement
/// can open the same ports and nothing of them stays in /dev/shm. Looks for at most 200 ms;
/// returns the nodes iceoryx2 listed dead (one killed before it created its iceoryx2 node is
/// never listed).
fn clean_dead(spec: &RunSpec, deaths: &[(NodeKind, bool)]) -> Vec<NodeKind> {
    let Ok(cfg) = spec.namespace.config(&spec.limits) else { return Vec::new() };
    let mut listed = Vec::new();
    let t0 = Instant::now();
    while listed.len() < deaths.len() && t0.elapsed() < Duration::from_millis(200) {
        let _ = Node::<Svc>::list(&cfg, |state| {
            if let NodeState::Dead(v) = state {
                let n = v.details().as_ref().map(|d| d.name().as_str().to_string());
                if let Some(k) = deaths.iter().map(|d| d.0).find(|k| Some(k.node_name()) == n && !listed.contains(k)) {
                    let _ = v.try_remove_stale_resources();
                    listed.push(k);
                }
            }
            CallbackProgression::Continue
        });
        if listed.len() < deaths.len() {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    listed
}
