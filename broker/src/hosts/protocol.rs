//! What the broker and the `mlcd host` daemons say to each other over zenoh (docs/hosts.md).
//!
//! Key expressions (`<name>` a host's name, `<run>` the run id):
//! - `mlcd/host/<name>` — the daemon's liveliness token;
//! - `mlcd/host/<name>/hello` — queryable: [`Hello`] in, [`HelloReply`] out (the handshake);
//! - `mlcd/host/<name>/spawn` — queryable: [`SpawnRequest`] in, [`SpawnReply`] out;
//! - `mlcd/run/<run>/broker` — the broker's liveliness token while the run lives;
//! - `mlcd/run/<run>/report/<name>` — the host's [`Report`]s (ready, exits, deaths, done);
//! - `mlcd/run/<run>/command/<name>` — the broker's [`Command`]s to the host (fault injection
//!   on its nodes, restarts, the end of the run);
//! - `mlcd/<run>/to/<site>/…` — the gateways' samples ([`mlcd_agents::gateway`]).
//!
//! Every session has multicast scouting and gossip off and talks only to the endpoints it is
//! given.

use anyhow::anyhow;
use mlcd_agents::gateway::Sites;
use mlcd_agents::{NodeKind, RunSpec};

/// The protocol version: a host and a broker of different versions refuse each other.
/// Raised whenever a message changes: 1 the first (hello, spawn, `Ready`/`Exited`/`Failed`/
/// `Done` reports); 2 added the `Died` report and the broker's [`Command`]s (faults across
/// hosts), which a daemon of protocol 1 neither sends nor obeys.
pub const PROTOCOL: u32 = 2;

/// Environment variable that makes a daemon claim another protocol version (tests).
pub const PROTOCOL_ENV: &str = "MLCD_HOST_PROTOCOL";

/// The protocol this process speaks ([`PROTOCOL`] unless [`PROTOCOL_ENV`] says otherwise).
pub fn protocol() -> u32 {
    std::env::var(PROTOCOL_ENV).ok().and_then(|v| v.parse().ok()).unwrap_or(PROTOCOL)
}

/// The mlcd version of this build.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// The daemon's liveliness token.
pub fn host_token(name: &str) -> String {
    format!("mlcd/host/{name}")
}
/// The handshake queryable.
pub fn hello_key(name: &str) -> String {
    format!("mlcd/host/{name}/hello")
}
/// The spawn queryable.
pub fn spawn_key(name: &str) -> String {
    format!("mlcd/host/{name}/spawn")
}
/// The broker's liveliness token of a run.
pub fn broker_token(run_id: &str) -> String {
    format!("mlcd/run/{run_id}/broker")
}
/// A host's reports of a run.
pub fn report_key(run_id: &str, host: &str) -> String {
    format!("mlcd/run/{run_id}/report/{host}")
}

/// The broker's commands to a host during a run.
pub fn command_key(run_id: &str, host: &str) -> String {
    format!("mlcd/run/{run_id}/command/{host}")
}

/// Broker → host, on [`command_key`]: what to do to one of its nodes, or the end of the run.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Command {
    /// SIGKILL the node (`--kill`, `--chaos`, the lockstep hang watchdog).
    Kill(NodeKind),
    /// SIGSTOP the node (`--stop`).
    Stop(NodeKind),
    /// SIGCONT the node (the end of a `--stop`).
    Cont(NodeKind),
    /// Start the node again with REJOIN set (restart policy, the planner), after its dead
    /// predecessor was cleaned on the host; for the planner, the text of its resume file
    /// (`mlcd_agents::planner::Resume`, which the broker wrote from the plans it recorded).
    Respawn(NodeKind, Option<String>),
    /// The broker sent STOP: the host's part ends once its nodes have (a part whose nodes
    /// all died waits for this instead of ending at once, so a restart can still come).
    End,
}

/// Broker → host: who am I.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Hello {
    /// The broker's protocol.
    pub protocol: u32,
    /// The broker's mlcd version.
    pub version: String,
}

/// Host → broker: who I am.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct HelloReply {
    /// The host's name.
    pub name: String,
    /// Its protocol.
    pub protocol: u32,
    /// Its mlcd version.
    pub version: String,
}

/// Broker → host: start your part of a run.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SpawnRequest {
    /// The broker's protocol (checked again).
    pub protocol: u32,
    /// The run spec as the broker made it (scenario included: no shared file system); the
    /// host replaces the namespace base and the output directory with its own.
    pub spec: RunSpec,
    /// Where every node runs.
    pub sites: Sites,
    /// This host's site.
    pub site: usize,
    /// Every host's endpoint, by site (index 0, the broker's, is empty).
    pub endpoints: Vec<String>,
}

/// Host → broker: the spawn's outcome.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub enum SpawnReply {
    /// Namespace, services, barrier and gateway are up; the nodes are starting.
    Started {
        /// The nodes started.
        nodes: Vec<String>,
        /// Where their files go on the host.
        out: String,
    },
    /// Refused or failed.
    Refused(String),
}

/// Host → broker, on [`report_key`].
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub enum Report {
    /// This many of the host's nodes have opened every port.
    Ready(usize),
    /// A node died by a signal (SIGKILL from a `Command::Kill`, or a crash): a fault the run
    /// survives per its policy. Sent once the host has confirmed the death with iceoryx2 and
    /// removed the dead node's resources (a replacement can open the same ports), and after
    /// the `Ready` count without it.
    Died {
        /// The node.
        node: NodeKind,
        /// How (the signal).
        how: String,
        /// The host confirmed it dead with iceoryx2's `Node::list` (else: reaped only).
        listed: bool,
    },
    /// A node ended with an error before the run did (its name and how): the run fails.
    Exited {
        /// The node.
        node: String,
        /// How (exit status or signal).
        how: String,
    },
    /// The host's part could not start (after it answered the spawn request).
    Failed(String),
    /// The host's part is over and cleaned up: the profiles of its nodes (file name, JSON).
    Done {
        /// `profile/<node>.json` files.
        profiles: Vec<(String, String)>,
        /// Files left in the host's /dev/shm by the run (0 when clean).
        left: usize,
    },
}

/// A zenoh config for a session that listens on `listen` and connects to `connect`, and
/// nothing else: multicast scouting and gossip off.
pub fn config(listen: &[String], connect: &[String]) -> anyhow::Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "listen/endpoints", serde_json::to_string(listen)?)?;
    set(&mut c, "connect/endpoints", serde_json::to_string(connect)?)?;
    // Keep retrying a connect endpoint that is not up yet (the broker checks reachability
    // itself, with its own timeout).
    set(&mut c, "connect/exit_on_failure", "false".into())?;
    // The lease and keep-alive: a 2 s link cut survives, a long one is a lost host.
    super::link::configure(&mut c)?;
    Ok(c)
}
