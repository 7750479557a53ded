//! Service names and the per-run iceoryx2 namespace.
//!
//! Services are named by role and agent id only (`mlcd/agent/42/desired`), never by where
//! a node runs, so carrying the same topics between hosts later is configuration. Every run
//! gets a namespace of its own: an iceoryx2 [`Config`] with a per-run root path *and* a
//! per-run file prefix, so two runs (or parallel tests) never see each other, and nothing
//! lands in iceoryx2's global namespace (`/tmp/iceoryx2`, `/dev/shm/iox2_…`).
//!
//! The config turns iceoryx2's per-node dead-node cleanup scans off (they are O(N²) at
//! start-up and shutdown; the broker cleans instead), raises the creation timeout for
//! start-up storms and raises the default service limits to what the scenario needs.

use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use std::path::{Path as StdPath, PathBuf};
use std::time::Duration;

/// Environment variable that overrides the base directory of all run namespaces.
pub const BASE_DIR_ENV: &str = "MLCD_IPC_DIR";
/// Default base directory of all run namespaces: on tmpfs (issue 13). iceoryx2 creates its
/// service, node and port-tag files under the root and `fsync`s each; on a disk filesystem
/// (ext4 `/tmp`) that cost 7–10 ms a file under load, i.e. most of a 1000-agent start-up. On
/// tmpfs `fsync` is free and nothing touches a disk. Counted in the /dev/shm check of
/// `broker/src/limits.rs`.
pub const DEFAULT_BASE_DIR: &str = "/dev/shm/mlcd-ipc";
/// Expired connections a subscriber keeps (iceoryx2's default 128): connections of a
/// publisher that went away while samples of it were still borrowed or unread. mlcd services
/// have at most `1 + SPARE` publishers and subscribers borrow at most 2 samples, so a few
/// suffice. iceoryx2 allocates (and the kernel zeroes) `buffer + max_publishers` connection
/// slots per subscriber at creation: with 128, physics's 1000 subscribers cost ≈ 0.5 MiB each
/// (≈ 500 MiB of page faults at start-up, issue 13).
pub const EXPIRED_CONNECTION_BUFFER: usize = 8;
/// Directory holding iceoryx2's shared-memory files.
pub const SHM_DIR: &str = "/dev/shm";

/// Why a namespace could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum NamingError {
    /// A name or path was rejected by iceoryx2 (too long or bad characters).
    #[error("iceoryx2 rejects the {what} `{value}`: {reason}")]
    Rejected {
        /// Which name.
        what: &'static str,
        /// The value.
        value: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// Writing or reading the run's config file failed.
    #[error("unable to {what} the run's iceoryx2 config {path}: {reason}")]
    ConfigFile {
        /// read / write / install.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// The limits every service of a run is created with (and the defaults of its config), sized
/// from the scenario's real fan-out by the broker.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ServiceLimits {
    /// Most subscribers of one pub/sub service.
    pub max_subscribers: usize,
    /// Most publishers of one pub/sub service.
    pub max_publishers: usize,
    /// Most nodes attached to one service.
    pub max_nodes: usize,
    /// Most listeners of one event service.
    pub max_listeners: usize,
    /// Most notifiers of one event service.
    pub max_notifiers: usize,
    /// Samples a subscriber buffers.
    pub buffer: usize,
    /// Service creation / open timeout (s).
    pub creation_timeout_s: f64,
}

/// One run's namespace: `<base>/<run_id>/` is iceoryx2's root path, `mlcd_<run_id>_` the
/// prefix of every file it creates; `<base>/<run_id>.toml` holds the config every node
/// installs and `<base>/<run_id>.lock` is held (flock) by the broker while the run lives.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RunNamespace {
    /// Short unique id of the run.
    pub run_id: String,
    /// Base directory of all namespaces.
    pub base: PathBuf,
}

impl RunNamespace {
    /// The base directory: `$MLCD_IPC_DIR` or [`DEFAULT_BASE_DIR`] (`/dev/shm/mlcd-ipc`).
    pub fn base_dir() -> PathBuf {
        std::env::var_os(BASE_DIR_ENV).map(PathBuf::from).unwrap_or_else(|| PathBuf::from(DEFAULT_BASE_DIR))
    }

    /// A fresh namespace under [`Self::base_dir`], unique by pid and time.
    pub fn new_unique() -> Self {
        let nanos =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let run_id = format!("r{}x{:x}", std::process::id(), (nanos as u64) & 0xff_ffff_ffff);
        Self { run_id, base: Self::base_dir() }
    }

    /// The namespace of an existing run id.
    pub fn from_id(base: &StdPath, run_id: &str) -> Self {
        Self { run_id: run_id.to_string(), base: base.to_path_buf() }
    }

    /// iceoryx2's root path for this run (with a trailing slash).
    pub fn root(&self) -> PathBuf {
        self.base.join(format!("{}/", self.run_id))
    }

    /// The prefix of every file of this run.
    pub fn prefix(&self) -> String {
        format!("mlcd_{}_", self.run_id)
    }

    /// The config file every node of the run installs.
    pub fn config_file(&self) -> PathBuf {
        self.base.join(format!("{}.toml", self.run_id))
    }

    /// The lock file the broker holds while the run lives.
    pub fn lock_file(&self) -> PathBuf {
        self.base.join(format!("{}.lock", self.run_id))
    }

    /// The run's iceoryx2 config.
    pub fn config(&self, limits: &ServiceLimits) -> Result<Config, NamingError> {
        let mut cfg = Config::default();
        let root = self.root().display().to_string();
        let path = Path::new(root.as_bytes()).map_err(|e| NamingError::Rejected {
            what: "root path",
            value: root.clone(),
            reason: format!("{e:?}"),
        })?;
        cfg.global.set_root_path(&path);
        let prefix = self.prefix();
        cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| NamingError::Rejected {
            what: "file prefix",
            value: prefix.clone(),
            reason: format!("{e:?}"),
        })?;
        cfg.global.node.cleanup_dead_nodes_on_creation = false;
        cfg.global.node.cleanup_dead_nodes_on_destruction = false;
        cfg.global.service.cleanup_dead_nodes_on_open = false;
        cfg.global.creation_timeout = Duration::from_secs_f64(limits.creation_timeout_s.max(0.1));
        let ps = &mut cfg.defaults.publish_subscribe;
        ps.max_subscribers = limits.max_subscribers;
        ps.max_publishers = limits.max_publishers;
        ps.max_nodes = limits.max_nodes;
        ps.subscriber_max_buffer_size = limits.buffer;
        ps.subscriber_expired_connection_buffer =
            EXPIRED_CONNECTION_BUFFER.max(ps.subscriber_max_borrowed_samples).max(limits.max_publishers);
        let ev = &mut cfg.defaults.event;
        ev.max_listeners = limits.max_listeners;
        ev.max_notifiers = limits.max_notifiers;
        ev.max_nodes = limits.max_nodes;
        Ok(cfg)
    }

    /// Writes the run's config to [`Self::config_file`] (creating the base directory).
    pub fn write_config(&self, cfg: &Config) -> Result<(), NamingError> {
        let path = self.config_file();
        let err = |reason: String| NamingError::ConfigFile { what: "write", path: path.clone(), reason };
        std::fs::create_dir_all(&self.base).map_err(|e| err(e.to_string()))?;
        let text = toml::to_string(cfg).map_err(|e| err(e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| err(e.to_string()))
    }

    /// Reads the run's config back from [`Self::config_file`].
    pub fn read_config(&self) -> Result<Config, NamingError> {
        let path = self.config_file();
        let err = |reason: String| NamingError::ConfigFile { what: "read", path: path.clone(), reason };
        let text = std::fs::read_to_string(&path).map_err(|e| err(e.to_string()))?;
        toml::from_str(&text).map_err(|e| err(e.to_string()))
    }

    /// Creates the base directory and then `make`s the run's first file in it (its lock
    /// file), again if a run that just ended removed the empty default base in between
    /// ([`Self::remove_base_if_empty`]); once that file exists the base is not empty.
    pub fn in_base<T>(&self, mut make: impl FnMut() -> std::io::Result<T>) -> std::io::Result<T> {
        let mut tries = 0;
        loop {
            std::fs::create_dir_all(&self.base)?;
            match make() {
                Err(e) if e.kind() == std::io::ErrorKind::NotFound && tries < 8 => tries += 1,
                done => return done,
            }
        }
    }

    /// Removes the default base directory ([`DEFAULT_BASE_DIR`], on /dev/shm) when the last
    /// run in it has ended, so that a finished run leaves nothing in /dev/shm (`rmdir` fails
    /// on a directory that still holds another run's files, and a base given by
    /// [`BASE_DIR_ENV`] belongs to whoever set it and is left alone).
    pub fn remove_base_if_empty(&self) {
        if self.base == StdPath::new(DEFAULT_BASE_DIR) {
            let _ = std::fs::remove_dir(&self.base);
        }
    }

    /// Installs the run's config file as this process's global iceoryx2 config, so that even
    /// iceoryx2's internal fallbacks stay inside the run. Only the first call in a process
    /// takes effect (iceoryx2 allows one global config per process); it returns whether the
    /// installed global config is this run's.
    pub fn install_global(&self) -> Result<bool, NamingError> {
        let path = self.config_file();
        let s = path.display().to_string();
        let fp = FilePath::new(s.as_bytes()).map_err(|e| NamingError::Rejected {
            what: "config file path",
            value: s.clone(),
            reason: format!("{e:?}"),
        })?;
        let cfg = Config::setup_global_config_from_file(&fp).map_err(|e| NamingError::ConfigFile {
            what: "install",
            path: path.clone(),
            reason: format!("{e:?}"),
        })?;
        Ok(cfg.global.prefix.as_bytes() == self.prefix().as_bytes())
    }
}

/// An iceoryx2 service name from a string made here (always valid).
fn service(name: String) -> ServiceName {
    // Names built below are short ASCII; iceoryx2 only rejects empty or over-long names.
    match ServiceName::new(&name) {
        Ok(n) => n,
        Err(_) => unreachable!("mlcd service names are short ASCII: {name}"),
    }
}

/// Service names of a run, by role and agent id.
pub mod topics {
    use super::*;

    /// Agent `id`'s desired jet ([`crate::wire::JetMsg`]); one publisher (the agent).
    pub fn desired(id: u32) -> ServiceName {
        service(format!("mlcd/agent/{id}/desired"))
    }
    /// Agent `id`'s wake-up event: one listener (the agent), notified by the leaders whose
    /// publication completes its inputs of a tick.
    pub fn agent_wake(id: u32) -> ServiceName {
        service(format!("mlcd/agent/{id}/wake"))
    }
    /// The planner's α and s jets ([`crate::wire::PlanMsg`]).
    pub fn plan() -> ServiceName {
        service("mlcd/planner/plan".into())
    }
    /// The planner's wake-up event (acks and control).
    pub fn planner_wake() -> ServiceName {
        service("mlcd/planner/wake".into())
    }
    /// Physics's wake-up event.
    pub fn physics_wake() -> ServiceName {
        service("mlcd/physics/wake".into())
    }
    /// Physics telemetry ([`crate::wire::TelemetryHeader`] + [`crate::wire::VehicleWire`] slice).
    pub fn telemetry() -> ServiceName {
        service("mlcd/physics/telemetry".into())
    }
    /// The broker's wake-up event (telemetry, plan, ready).
    pub fn broker_wake() -> ServiceName {
        service("mlcd/broker/wake".into())
    }
    /// Broker → planner acknowledgements ([`crate::wire::AckMsg`]).
    pub fn ack() -> ServiceName {
        service("mlcd/broker/ack".into())
    }
    /// Broker → every node control messages ([`crate::wire::ControlMsg`]); the event service
    /// of the same name wakes every node (used only for start, stop and faults).
    pub fn control() -> ServiceName {
        service("mlcd/control".into())
    }
    /// Node → broker: fault notices applied ([`crate::wire::AppliedMsg`]); every node publishes.
    pub fn applied() -> ServiceName {
        service("mlcd/broker/applied".into())
    }
    /// Raw transport probe `n` ([`crate::wire::ProbeMsg`]; pub/sub and event of one name).
    pub fn probe(n: u32) -> ServiceName {
        service(format!("mlcd/probe/{n}"))
    }
}

/// iceoryx2 node names of a run.
pub mod node_names {
    /// The node name of agent `id`.
    pub fn agent(id: u32) -> String {
        format!("agent-{id}")
    }
    /// The planner's node name.
    pub const PLANNER: &str = "planner";
    /// Physics's node name.
    pub const PHYSICS: &str = "physics";
    /// The broker's node name.
    pub const BROKER: &str = "broker";
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> ServiceLimits {
        ServiceLimits {
            max_subscribers: 70,
            max_publishers: 2,
            max_nodes: 80,
            max_listeners: 70,
            max_notifiers: 70,
            buffer: 4,
            creation_timeout_s: 10.0,
        }
    }

    #[test]
    fn run_config_is_isolated_and_has_cleanup_scans_off() {
        let ns = RunNamespace::from_id(StdPath::new("/tmp/mlcd-test-base"), "r1x2");
        let cfg = ns.config(&limits()).unwrap();
        assert_eq!(cfg.global.root_path().as_bytes(), b"/tmp/mlcd-test-base/r1x2/");
        assert_eq!(cfg.global.prefix.as_bytes(), b"mlcd_r1x2_");
        assert!(!cfg.global.node.cleanup_dead_nodes_on_creation);
        assert!(!cfg.global.node.cleanup_dead_nodes_on_destruction);
        assert!(!cfg.global.service.cleanup_dead_nodes_on_open);
        assert_eq!(cfg.global.creation_timeout, Duration::from_secs(10));
        assert_eq!(cfg.defaults.publish_subscribe.max_subscribers, 70);
        assert_eq!(cfg.defaults.event.max_listeners, 70);
        assert_eq!(cfg.defaults.publish_subscribe.subscriber_expired_connection_buffer, EXPIRED_CONNECTION_BUFFER);
    }

    #[test]
    fn default_base_dir_is_on_tmpfs() {
        assert!(StdPath::new(DEFAULT_BASE_DIR).starts_with(SHM_DIR));
    }

    #[test]
    fn config_file_round_trips() {
        let dir = std::env::temp_dir().join(format!("mlcd-naming-test-{}", std::process::id()));
        let ns = RunNamespace::from_id(&dir, "r9");
        let cfg = ns.config(&limits()).unwrap();
        ns.write_config(&cfg).unwrap();
        let back = ns.read_config().unwrap();
        assert_eq!(back, cfg);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn in_base_recreates_a_vanished_base_and_only_the_default_base_is_removed() {
        let dir = std::env::temp_dir().join(format!("mlcd-naming-base-{}", std::process::id()));
        let ns = RunNamespace::from_id(&dir, "r3");
        let mut first = true;
        // The base vanishes between its creation and the first file: in_base tries again.
        let f = ns
            .in_base(|| {
                if std::mem::take(&mut first) {
                    std::fs::remove_dir(&dir)?;
                }
                std::fs::File::create(ns.lock_file())
            })
            .unwrap();
        drop(f);
        assert!(ns.lock_file().exists());
        std::fs::remove_file(ns.lock_file()).unwrap();
        // Not the default base: left alone even when empty.
        ns.remove_base_if_empty();
        assert!(dir.exists());
        std::fs::remove_dir(&dir).unwrap();
    }

    #[test]
    fn service_names_carry_role_and_id_only() {
        assert_eq!(topics::desired(42).as_str(), "mlcd/agent/42/desired");
        assert_eq!(topics::agent_wake(7).as_str(), "mlcd/agent/7/wake");
        assert_eq!(topics::plan().as_str(), "mlcd/planner/plan");
    }
}
