//! A run's iceoryx2 namespace on disk: create it, hold it, clean what crashed runs left,
//! remove it when the run is over.
//!
//! The broker holds an exclusive `flock` on `<base>/<run>.lock` for the whole run; the kernel
//! drops it when the broker dies, however it dies. A namespace whose lock can be taken
//! belongs to a dead broker. Its nodes are then inspected with iceoryx2's own `Node::list`:
//! dead nodes are removed with `try_remove_stale_resources` (iceoryx2's dead-node cleanup);
//! a namespace with a node still alive is left alone; only a namespace with no node left has
//! its remaining files removed. Files of a live run are never touched.

use iceoryx2::prelude::*;
use mlcd_agents::ipc::Svc;
use mlcd_common::naming::{RunNamespace, SHM_DIR};
use std::fs::File;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

/// Why a namespace could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum NamespaceError {
    /// The base directory or a file in it.
    #[error("unable to {what} {path}: {source}")]
    Io {
        /// What was attempted.
        what: &'static str,
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// The live namespace of this run; holds the lock until dropped.
pub struct Namespace {
    /// Names and paths.
    pub ns: RunNamespace,
    _lock: File,
}

fn try_lock(f: &File) -> bool {
    // libc, not nix: see `sentinel::flock_nb` (nix's `Flock` guard unlocks on drop, which
    // would release the lock the sentinel shares; std's `File::try_lock` is newer than the MSRV).
    // SAFETY: flock on a valid, open file descriptor.
    unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) == 0 }
}

impl Namespace {
    /// Creates a fresh namespace under the base directory and locks it.
    pub fn create() -> Result<Self, NamespaceError> {
        let ns = RunNamespace::new_unique();
        // Lock under a temporary name, then rename: a cleaner never sees an unlocked lock file
        // of a run that is being born.
        let path = ns.lock_file();
        let tmp = path.with_extension("lock.tmp");
        let io = |what, path: &Path| {
            let path = path.to_path_buf();
            move |source| NamespaceError::Io { what, path, source }
        };
        let lock = ns.in_base(|| File::create(&tmp)).map_err(io("create the lock file", &tmp))?;
        if !try_lock(&lock) {
            return Err(NamespaceError::Io {
                what: "lock",
                path: tmp,
                source: std::io::Error::other("another run holds this namespace"),
            });
        }
        std::fs::rename(&tmp, &path).map_err(io("rename the lock file", &path))?;
        Ok(Self { ns, _lock: lock })
    }

    /// A duplicate of the lock's descriptor (the same open file description, so the same
    /// lock), shared with the run's sentinel ([`super::sentinel`]).
    pub fn lock_dup(&self) -> std::io::Result<std::os::fd::OwnedFd> {
        use std::os::fd::AsFd;
        self._lock.as_fd().try_clone_to_owned()
    }

    /// Removes this run's namespace after every node of it is gone: iceoryx2 leaves one
    /// `…global_mgmt` file in /dev/shm and empty directories after a clean shutdown. Dead
    /// nodes (a crashed child) are cleaned through iceoryx2 first. Returns how many nodes
    /// were still alive (then nothing is removed).
    pub fn remove(self) -> usize {
        let alive = clean_nodes(&self.ns);
        if alive == 0 {
            remove_files(&self.ns);
        }
        alive
    }
}

/// The sentinel's cleanup after a dead broker whose node processes it has seen end: when
/// iceoryx2's `Node::list` reports no node of `ns` alive, every file of the run is removed at
/// once. (iceoryx2's per-node `try_remove_stale_resources` costs ≈ 60 ms a node — 4 s for a
/// 69-node run — and does nothing more here: no process of the run is left to share a file
/// with.) Returns how many nodes were still alive (then nothing is removed).
pub fn remove_dead(ns: &RunNamespace) -> usize {
    let alive = alive_nodes(ns);
    if alive == 0 {
        remove_files(ns);
    }
    alive
}

/// Cleans the dead nodes of a namespace with iceoryx2's dead-node cleanup; returns how many
/// nodes are alive.
fn clean_nodes(ns: &RunNamespace) -> usize {
    let Ok(cfg) = ns.read_config() else { return 0 };
    let mut alive = 0;
    let mut dead = Vec::new();
    let _ = Node::<Svc>::list(&cfg, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(view) => dead.push(view),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
        }
        CallbackProgression::Continue
    });
    for view in dead {
        let _ = view.try_remove_stale_resources();
    }
    alive
}

/// How many iceoryx2 nodes of a namespace are alive (`Node::list`; none when its config is
/// gone).
fn alive_nodes(ns: &RunNamespace) -> usize {
    let Ok(cfg) = ns.read_config() else { return 0 };
    let mut alive = 0;
    let _ = Node::<Svc>::list(&cfg, |state| {
        if let NodeState::Alive(_) = state {
            alive += 1;
        }
        CallbackProgression::Continue
    });
    alive
}

fn remove_files(ns: &RunNamespace) {
    let prefix = ns.prefix();
    if let Ok(rd) = std::fs::read_dir(SHM_DIR) {
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    let _ = std::fs::remove_dir_all(ns.root());
    let resume = mlcd_agents::planner::Resume::file(ns);
    for p in [ns.config_file(), mlcd_agents::RunSpec::file(ns), resume, ns.lock_file()] {
        let _ = std::fs::remove_file(p);
    }
    ns.remove_base_if_empty();
}

/// What [`clean_stale`] did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct CleanReport {
    /// Namespaces of dead runs removed.
    pub removed: Vec<String>,
    /// Namespaces of dead brokers with nodes still alive (left alone).
    pub busy: Vec<String>,
}

/// Cleans every namespace under `base` whose broker is dead (its lock is free), using
/// iceoryx2's dead-node cleanup, and removes the ones with no node left. Live runs (locked)
/// are never touched.
pub fn clean_stale(base: &Path) -> CleanReport {
    let mut report = CleanReport::default();
    let Ok(rd) = std::fs::read_dir(base) else { return report };
    let mut ids: Vec<String> = rd
        .flatten()
        .filter_map(|e| e.file_name().to_str().and_then(|n| n.strip_suffix(".lock")).map(str::to_string))
        .collect();
    ids.sort();
    for id in ids {
        let ns = RunNamespace::from_id(base, &id);
        let Ok(f) = File::open(ns.lock_file()) else { continue };
        if !try_lock(&f) {
            continue; // a live run
        }
        if clean_nodes(&ns) == 0 {
            remove_files(&ns);
            report.removed.push(id);
        } else {
            report.busy.push(id);
        }
    }
    report
}
