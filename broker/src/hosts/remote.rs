//! The broker's side of a run across hosts: handshake, spawn, readiness, reports, the end.
//!
//! Readiness: the broker counts the nodes that opened every port as the subscribers of its
//! control service ([`Services::ready_nodes`]). Remote nodes subscribe on their own host, so
//! a thread here stands in for them: when the hosts report `n` nodes ready in all, it holds
//! `n − 1` extra control subscribers (the gateway's own forwarding subscriber is the n-th)
//! and rings the broker, so the broker's start-up wait needs no change.

use super::file::HostsFile;
use super::protocol::Command;
use super::protocol::{self, Hello, HelloReply, Report, SpawnReply, SpawnRequest};
use crate::error::CliError;
use crate::launch::nodes::{RemoteNodes, RemoteOrder};
use anyhow::anyhow;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use mlcd_agents::gateway::{Gateway, GatewaySpec, Sites};
use mlcd_agents::ipc::{self, events, Svc};
use mlcd_agents::NodeKind;
use mlcd_agents::RunSpec;
use mlcd_common::naming::topics;
use mlcd_common::wire::ControlMsg;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// How long a host may take to answer the handshake.
pub const HELLO_TIMEOUT: Duration = Duration::from_secs(10);

/// How long a host may take to answer the spawn request (it starts its part first).
const SPAWN_TIMEOUT: Duration = Duration::from_secs(150);

/// How long the broker's gateway waits for the hosts' subscribers after every host replied
/// `Started` (they exist by then: a host replies once it is subscribed).
const BROKER_MATCH_TIMEOUT: Duration = Duration::from_secs(5);

/// What the hosts told the broker so far.
#[derive(Debug, Default)]
pub struct Reports {
    /// Per host (site − 1): nodes ready.
    pub ready: Vec<usize>,
    /// Node deaths the hosts reported: (host, node, how).
    pub exits: Vec<(String, String, String)>,
    /// Per host: its profiles once it is done.
    pub done: Vec<Option<Vec<(String, String)>>>,
    /// Hosts whose liveliness token went away.
    pub lost: Vec<String>,
    /// Per host: when it was lost (since the spawn) and the nodes alive there then.
    pub losses: Vec<Option<(f64, Vec<NodeKind>)>>,
    /// Node deaths by a signal (faults) not yet taken by the fleet, with what confirmed them.
    pub died: Vec<(NodeKind, &'static str)>,
    /// Per host: its nodes (and replacements) as the broker last knew them alive.
    pub alive: Vec<Vec<NodeKind>>,
}

/// The fleet's way to the nodes on the hosts ([`RemoteNodes`]): orders go out on each host's
/// command key, deaths come in through the hosts thread.
pub struct Orders {
    session: zenoh::Session,
    run_id: String,
    names: Vec<String>,
    site_of: Vec<(NodeKind, usize)>,
    reports: Arc<Mutex<Reports>>,
    namespace: mlcd_common::naming::RunNamespace,
}

impl Orders {
    fn host(&self, kind: NodeKind) -> Option<usize> {
        self.site_of.iter().find(|s| s.0 == kind).map(|s| s.1 - 1)
    }

    /// Sends `c` to host `k` (reliable, in order).
    fn send(&self, k: usize, c: &Command) -> Result<(), String> {
        let b = serde_json::to_vec(c).map_err(|e| e.to_string())?;
        self.session
            .put(protocol::command_key(&self.run_id, &self.names[k]), b)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| format!("host {}: {e}", self.names[k]))
    }
}

impl RemoteNodes for Orders {
    fn order(&mut self, kind: NodeKind, order: RemoteOrder) -> Result<(), String> {
        let Some(k) = self.host(kind) else { return Err(format!("{} runs on no host", kind.node_name())) };
        let mut r = self.reports.lock().unwrap_or_else(|e| e.into_inner());
        if r.lost.contains(&self.names[k]) {
            return Err(format!("its host {} is gone", self.names[k]));
        }
        if order == RemoteOrder::Respawn {
            r.alive[k].push(kind);
        }
        drop(r);
        self.send(
            k,
            &match order {
                RemoteOrder::Kill => Command::Kill(kind),
                RemoteOrder::Stop => Command::Stop(kind),
                RemoteOrder::Cont => Command::Cont(kind),
                RemoteOrder::Respawn => Command::Respawn(
                    kind,
                    match kind {
                        // The resume file the supervisor has just written here.
                        NodeKind::Planner => Some(
                            std::fs::read_to_string(mlcd_agents::planner::Resume::file(&self.namespace))
                                .map_err(|e| format!("the planner's resume file: {e}"))?,
                        ),
                        _ => None,
                    },
                ),
            },
        )
    }

    fn deaths(&mut self) -> Vec<(NodeKind, &'static str)> {
        std::mem::take(&mut self.reports.lock().unwrap_or_else(|e| e.into_inner()).died)
    }
}

/// A connected set of hosts.
pub struct Remote {
    /// The hosts file.
    pub file: HostsFile,
    /// Where every node runs.
    pub sites: Sites,
    session: zenoh::Session,
    /// What the hosts reported.
    pub reports: Arc<Mutex<Reports>>,
    token: Option<zenoh::liveliness::LivelinessToken>,
    gateway: Option<Gateway>,
    stop: Arc<AtomicBool>,
    watcher: Option<std::thread::JoinHandle<()>>,
    /// The nodes each host started.
    pub nodes: Vec<Vec<String>>,
    /// Every node's kind and site.
    site_of: Vec<(NodeKind, usize)>,
    run_id: String,
    namespace: Option<mlcd_common::naming::RunNamespace>,
    /// The hosts' heartbeats: link silences (issue 15, [`super::link`]).
    link: Option<super::link::LinkWatch>,
}

impl Remote {
    /// Connects to every host of the file and checks its protocol; an unreachable host or one
    /// of another protocol is bad input (exit 2) naming the file, the host and the versions.
    pub fn connect(file: HostsFile, sites: Sites) -> Result<Self, CliError> {
        let endpoints: Vec<String> = file.hosts.iter().map(|h| h.endpoint.clone()).collect();
        let cfg = protocol::config(&[], &endpoints).map_err(CliError::bad)?;
        let session = zenoh::open(cfg).wait().map_err(|e| CliError::bad(anyhow!("{}: {e}", file.path.display())))?;
        let hello = serde_json::to_vec(&Hello { protocol: protocol::protocol(), version: protocol::VERSION.into() })
            .map_err(CliError::failed)?;
        for (k, h) in file.hosts.iter().enumerate() {
            let t0 = Instant::now();
            let reply: HelloReply = loop {
                let replies = session
                    .get(protocol::hello_key(&h.name))
                    .payload(hello.clone())
                    .timeout(Duration::from_secs(2))
                    .wait()
                    .map_err(|e| CliError::failed(anyhow!("query host {}: {e}", h.name)))?;
                let got = replies.recv_timeout(Duration::from_secs(2)).ok().flatten().and_then(|r| {
                    r.result().ok().and_then(|s| serde_json::from_slice::<HelloReply>(&s.payload().to_bytes()).ok())
                });
                if let Some(r) = got {
                    break r;
                }
                if t0.elapsed() > HELLO_TIMEOUT {
                    return Err(CliError::bad(anyhow!(
                        "{}: hosts[{k}]: host `{}` at {} did not answer within {:.0} s (is `mlcd host --name {} --listen {}` running there, and the port open?)",
                        file.path.display(),
                        h.name,
                        h.endpoint,
                        HELLO_TIMEOUT.as_secs_f64(),
                        h.name,
                        h.endpoint
                    )));
                }
                std::thread::sleep(Duration::from_millis(50));
            };
            if reply.protocol != protocol::protocol() {
                return Err(CliError::bad(anyhow!(
                    "{}: hosts[{k}]: host `{}` at {} runs mlcd {} (protocol {}), this broker mlcd {} (protocol {}): install the same mlcd on every host",
                    file.path.display(),
                    h.name,
                    h.endpoint,
                    reply.version,
                    reply.protocol,
                    protocol::VERSION,
                    protocol::protocol()
                )));
            }
        }
        let n = file.hosts.len();
        let reports = Reports {
            ready: vec![0; n],
            done: vec![None; n],
            losses: vec![None; n],
            alive: vec![Vec::new(); n],
            ..Reports::default()
        };
        Ok(Self {
            file,
            sites,
            session,
            reports: Arc::new(Mutex::new(reports)),
            token: None,
            gateway: None,
            stop: Arc::new(AtomicBool::new(false)),
            watcher: None,
            nodes: vec![Vec::new(); n],
            site_of: Vec::new(),
            run_id: String::new(),
            namespace: None,
            link: None,
        })
    }

    /// The fleet's handle on the hosts' nodes (after [`Remote::spawn`]).
    pub fn orders(&self) -> Orders {
        Orders {
            session: self.session.clone(),
            run_id: self.run_id.clone(),
            names: self.file.hosts.iter().map(|h| h.name.clone()).collect(),
            site_of: self.site_of.clone(),
            reports: self.reports.clone(),
            namespace: self
                .namespace
                .clone()
                .unwrap_or_else(|| mlcd_common::naming::RunNamespace::from_id(std::path::Path::new("."), &self.run_id)),
        }
    }

    /// The name of the host that runs `kind`.
    pub fn host_name(&self, kind: NodeKind) -> Option<&str> {
        let s = self.site_of.iter().find(|s| s.0 == kind)?.1;
        self.file.hosts.get(s.checked_sub(1)?).map(|h| h.name.as_str())
    }

    /// Every node the hosts run.
    pub fn kinds(&self) -> Vec<NodeKind> {
        self.site_of.iter().map(|s| s.0).collect()
    }

    /// Tells every host that ran nodes that the run is over (after the broker's STOP): a part
    /// whose nodes all died ends then.
    pub fn end(&self) {
        let o = self.orders();
        for k in self.sites.node_sites().into_iter().filter(|&s| s > 0) {
            let _ = o.send(k - 1, &Command::End);
        }
    }

    /// Starts the run on every host that has nodes and the broker's own gateway; returns once
    /// every host answered (the nodes are then starting; readiness comes as reports).
    pub fn spawn(&mut self, spec: &RunSpec) -> Result<(), CliError> {
        let run_id = spec.namespace.run_id.clone();
        self.run_id = run_id.clone();
        self.namespace = Some(spec.namespace.clone());
        let f = mlcd_common::formation::Formation::new(&spec.scenario).map_err(|e| CliError::bad(anyhow!("{e}")))?;
        self.site_of = vec![(NodeKind::Planner, self.sites.planner), (NodeKind::Physics, self.sites.physics)];
        self.site_of.extend(f.ids.iter().zip(&self.sites.agent).map(|(&id, &s)| (NodeKind::Agent(id), s)));
        {
            let mut r = self.reports.lock().unwrap_or_else(|e| e.into_inner());
            for &(kind, s) in &self.site_of {
                r.alive[s - 1].push(kind);
            }
        }
        self.token = Some(
            self.session
                .liveliness()
                .declare_token(protocol::broker_token(&run_id))
                .wait()
                .map_err(|e| CliError::failed(anyhow!("declare the broker's liveliness token: {e}")))?,
        );
        self.start_watcher(spec)?;
        let names: Vec<String> = self.file.hosts.iter().map(|h| h.name.clone()).collect();
        self.link = Some(super::link::LinkWatch::start(&self.session, &names).map_err(CliError::failed)?);
        let mut endpoints = vec![String::new()];
        endpoints.extend(self.file.hosts.iter().map(|h| h.endpoint.clone()));
        let used = self.sites.node_sites();
        let mut pending = Vec::new();
        for (k, h) in self.file.hosts.iter().enumerate() {
            if !used.contains(&(k + 1)) {
                continue;
            }
            let req = SpawnRequest {
                protocol: protocol::protocol(),
                spec: spec.clone(),
                sites: self.sites.clone(),
                site: k + 1,
                endpoints: endpoints.clone(),
            };
            let body = serde_json::to_vec(&req).map_err(CliError::failed)?;
            let replies = self
                .session
                .get(protocol::spawn_key(&h.name))
                .payload(body)
                .timeout(SPAWN_TIMEOUT)
                .wait()
                .map_err(|e| CliError::failed(anyhow!("spawn on host {}: {e}", h.name)))?;
            pending.push((k, replies));
        }
        for (k, replies) in pending {
            let name = &self.file.hosts[k].name;
            // Polled, so that a host lost before it answered ends the start-up at once.
            let t0 = Instant::now();
            let reply = loop {
                match replies.recv_timeout(Duration::from_millis(100)) {
                    Ok(Some(r)) => break Some(r),
                    Err(_) => break None,
                    Ok(None) if t0.elapsed() > SPAWN_TIMEOUT => break None,
                    Ok(None) => {
                        if self.reports.lock().unwrap_or_else(|e| e.into_inner()).lost.contains(name) {
                            return Err(CliError::failed(anyhow!(
                                "host {name} is gone (its liveliness token went away) while the run was starting, before it answered the spawn request"
                            )));
                        }
                    }
                }
            };
            let r = reply.and_then(|r| {
                r.result().ok().and_then(|s| serde_json::from_slice::<SpawnReply>(&s.payload().to_bytes()).ok())
            });
            match r {
                Some(SpawnReply::Started { nodes, .. }) => self.nodes[k] = nodes,
                Some(SpawnReply::Refused(why)) => {
                    return Err(CliError::failed(anyhow!("host {name} refused the run: {why}")))
                }
                None => {
                    // A host killed before its reply closes the query before its token goes:
                    // wait a moment for the liveliness verdict, to name the loss.
                    let t1 = Instant::now();
                    while t1.elapsed() < Duration::from_secs(2) {
                        if self.reports.lock().unwrap_or_else(|e| e.into_inner()).lost.contains(name) {
                            return Err(CliError::failed(anyhow!(
                                "host {name} is gone (its liveliness token went away) while the run was starting, before it answered the spawn request"
                            )));
                        }
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    return Err(CliError::failed(anyhow!("host {name} did not answer the spawn request")));
                }
            }
        }
        // Our gateway now: the hosts' gateways wait for its subscriber, and it for theirs.
        // A host replies `Started` only once its subscriber exists, so ours match at once
        // unless that host's part failed meanwhile (its `Failed` report then says why).
        let outbound = vec![self.session.clone(); self.sites.names.len()];
        let gateway = Gateway::start(GatewaySpec {
            spec: spec.clone(),
            run_id: spec.namespace.run_id.clone(),
            sites: self.sites.clone(),
            me: mlcd_agents::gateway::BROKER_SITE,
            inbound: self.session.clone(),
            outbound,
            match_timeout: BROKER_MATCH_TIMEOUT,
            on_subscribed: None,
            abort: None,
        });
        match gateway {
            Ok(g) => self.gateway = Some(g),
            Err(e) => {
                let lost = self.reports.lock().unwrap_or_else(|e| e.into_inner()).lost.first().cloned();
                let why = self.failure().or_else(|| {
                    lost.map(|h| {
                        format!("host {h} is gone (its liveliness token went away) while the run was starting")
                    })
                });
                return Err(CliError::failed(anyhow!("{}", why.unwrap_or_else(|| e.to_string()))));
            }
        }
        Ok(())
    }

    fn start_watcher(&mut self, spec: &RunSpec) -> Result<(), CliError> {
        let run_id = spec.namespace.run_id.clone();
        let reports_sub = self
            .session
            .declare_subscriber(format!("mlcd/run/{run_id}/report/*"))
            .wait()
            .map_err(|e| CliError::failed(anyhow!("subscribe to the hosts' reports: {e}")))?;
        let alive = self
            .session
            .liveliness()
            .declare_subscriber("mlcd/host/*")
            .history(true)
            .wait()
            .map_err(|e| CliError::failed(anyhow!("watch the hosts' liveliness: {e}")))?;
        let names: Vec<String> = self.file.hosts.iter().map(|h| h.name.clone()).collect();
        let reports = self.reports.clone();
        let t_spawn = Instant::now();
        let stop = self.stop.clone();
        let spec = spec.clone();
        let h = std::thread::Builder::new()
            .name("hosts".into())
            .spawn(move || {
                let node = match hosts_node(&spec) {
                    Ok(n) => n,
                    Err(e) => {
                        eprintln!("mlcd: hosts: {e}");
                        return;
                    }
                };
                let wake = ipc::notifier(&node, &topics::broker_wake()).ok();
                let mut proxies: Vec<Subscriber<Svc, ControlMsg, ()>> = Vec::new();
                while !stop.load(Ordering::SeqCst) {
                    while let Ok(Some(s)) = alive.try_recv() {
                        if s.kind() == zenoh::sample::SampleKind::Delete {
                            let host = s.key_expr().as_str().trim_start_matches("mlcd/host/").to_string();
                            if let Some(k) = names.iter().position(|n| *n == host) {
                                let mut r = reports.lock().unwrap_or_else(|e| e.into_inner());
                                // Every node it ran died with it (PR_SET_PDEATHSIG, or cut off).
                                let gone = std::mem::take(&mut r.alive[k]);
                                if !gone.is_empty() {
                                    eprintln!(
                                        "mlcd: host {host} is gone (its liveliness token went away): {} lost with it",
                                        gone.iter().map(|g| g.node_name()).collect::<Vec<_>>().join(", ")
                                    );
                                }
                                r.died.extend(gone.iter().map(|&g| (g, "host lost (liveliness)")));
                                r.losses[k] = Some((t_spawn.elapsed().as_secs_f64(), gone));
                                r.lost.push(host);
                            }
                        }
                    }
                    let s = match reports_sub.recv_timeout(Duration::from_millis(50)) {
                        Ok(Some(s)) => s,
                        Ok(None) => continue,
                        Err(_) => break,
                    };
                    let host = s.key_expr().as_str().rsplit('/').next().unwrap_or_default().to_string();
                    let Some(k) = names.iter().position(|n| *n == host) else { continue };
                    let Ok(rep) = serde_json::from_slice::<Report>(&s.payload().to_bytes()) else { continue };
                    let mut r = reports.lock().unwrap_or_else(|e| e.into_inner());
                    match rep {
                        Report::Ready(n) => {
                            r.ready[k] = n;
                            let want = r.ready.iter().sum::<usize>().saturating_sub(1);
                            while proxies.len() < want {
                                match ipc::subscriber::<Svc, ControlMsg>(&node, &topics::control(), 1) {
                                    Ok(p) => proxies.push(p),
                                    Err(e) => {
                                        eprintln!("mlcd: hosts: {e}");
                                        break;
                                    }
                                }
                            }
                            proxies.truncate(want);
                            if let Some(w) = &wake {
                                let _ = w.notify_with_custom_event_id(EventId::new(events::READY));
                            }
                        }
                        Report::Died { node, how: _, listed } => {
                            if let Some(p) = r.alive[k].iter().position(|&a| a == node) {
                                r.alive[k].remove(p);
                                let by = if listed { "iceoryx2 on its host" } else { "waitpid on its host" };
                                r.died.push((node, by));
                            }
                        }
                        Report::Exited { node, how } => r.exits.push((host, node, how)),
                        Report::Failed(why) => {
                            eprintln!("mlcd: {why}");
                            r.exits.push((host, "(start-up)".into(), why));
                        }
                        Report::Done { profiles, left } => {
                            if left > 0 {
                                eprintln!("mlcd: warning: host {host} kept its namespace: {left} nodes still alive");
                            }
                            r.done[k] = Some(profiles);
                        }
                    }
                }
                drop(proxies);
            })
            .map_err(|e| CliError::failed(anyhow!("start the hosts thread: {e}")))?;
        self.watcher = Some(h);
        Ok(())
    }

    /// Waits (at most `guard`) until every host that ran nodes reported its part done, and
    /// writes their profiles into `out/profile/`. Returns the hosts that did not.
    pub fn finish(&mut self, out: &Path, guard: Duration) -> Vec<String> {
        let used = self.sites.node_sites();
        let t0 = Instant::now();
        loop {
            let r = self.reports.lock().unwrap_or_else(|e| e.into_inner());
            let missing: Vec<String> = (0..self.file.hosts.len())
                .filter(|&k| {
                    used.contains(&(k + 1)) && r.done[k].is_none() && !r.lost.contains(&self.file.hosts[k].name)
                })
                .map(|k| self.file.hosts[k].name.clone())
                .collect();
            if missing.is_empty() || t0.elapsed() > guard {
                for p in r.done.iter().flatten().flatten() {
                    let _ = std::fs::write(out.join("profile").join(&p.0), &p.1);
                }
                return missing;
            }
            drop(r);
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// `runtime.hosts` of `summary.json`.
    pub fn summary(&self, f: &mlcd_common::formation::Formation) -> crate::output::summary::HostsSummary {
        use crate::output::summary::{HostSummary, HostsSummary};
        let edges = super::file::crossing_edges(f, &self.sites);
        let hosts = self
            .file
            .hosts
            .iter()
            .enumerate()
            .map(|(k, h)| HostSummary {
                name: h.name.clone(),
                endpoint: h.endpoint.clone(),
                nodes: self.nodes[k].clone(),
                edges_out: edges
                    .iter()
                    .filter(|(l, _)| self.sites.agent[f.index[l]] == k + 1)
                    .map(|&(l, fo)| [l, fo])
                    .collect(),
                lost: self.reports.lock().unwrap_or_else(|e| e.into_inner()).losses[k].as_ref().map(|(at, nodes)| {
                    crate::output::summary::HostLoss {
                        after_s: *at,
                        nodes: nodes.iter().map(|n| n.node_name()).collect(),
                    }
                }),
                link: self.link.as_ref().and_then(|l| l.summary(k)),
            })
            .collect();
        HostsSummary {
            file: self.file.path.display().to_string(),
            placement: self.file.placement.name().to_string(),
            hosts,
            crossing_edges: edges.len(),
        }
    }

    /// What ends the run: the first node a host reported ended with an error (not a death by a
    /// signal: that is a fault the supervisor handles), or the loss of physics' host.
    pub fn failure(&self) -> Option<String> {
        let r = self.reports.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((h, n, how)) = r.exits.first() {
            if n == "(start-up)" {
                let how = how.strip_prefix(&format!("host {h}: ")).unwrap_or(how);
                return Some(format!("the part of host {h} could not start: {how}"));
            }
            return Some(format!("node {n} on host {h} {how}"));
        }
        // A lost host's nodes are faults like local deaths (the fleet takes them); physics
        // there ends the world, named here with its host.
        let physics = self.sites.physics;
        r.lost
            .iter()
            .find(|h| self.file.hosts.get(physics - 1).is_some_and(|p| p.name == **h))
            .map(|h| format!("host {h} is gone (its liveliness token went away) with physics: the world ended"))
    }
}

/// The iceoryx2 node of the hosts thread (named `hosts`). It shares the broker's process, so
/// it leaves SIGINT/SIGTERM to the broker's waiter ([`mlcd_agents::ipc::signal_mode`]).
fn hosts_node(spec: &RunSpec) -> Result<Node<Svc>, String> {
    let cfg = spec.namespace.config(&spec.limits).map_err(|e| e.to_string())?;
    let name = NodeName::new("hosts").map_err(|e| format!("{e:?}"))?;
    NodeBuilder::new()
        .name(&name)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| format!("{e:?}"))
}

impl Drop for Remote {
    fn drop(&mut self) {
        if let Some(mut g) = self.gateway.take() {
            let _ = g.stop();
        }
        self.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.watcher.take() {
            let _ = h.join();
        }
        self.token = None;
    }
}
