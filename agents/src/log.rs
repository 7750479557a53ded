//! Structured per-node logs, through `tracing`.
//!
//! Every node runs inside a `tracing` subscriber of its own, so a user debugging a run reads
//! one file per node in `DIR/logs/<node>.log`, every line carrying the node's name (the
//! `node` span; in thread mode the file's name alone, see [`scoped`]) and, for events about
//! a tick, the `tick` field:
//!
//! ```text
//! 2026-12-16T07:12:03.123456Z  INFO node{node="agent-23"}: mlcd_agents::log: node started kind=Agent(23) rejoin=false
//! ```
//!
//! The level comes from `RUST_LOG` (the usual `tracing-subscriber` filter syntax; targets
//! start with `mlcd`, so `RUST_LOG=mlcd=debug` turns on every mlcd debug event), default
//! [`DEFAULT_FILTER`]; `mlcd -v …` sets `RUST_LOG=mlcd=debug` for the run when it is unset.
//! Process mode writes to stderr, which the broker already sends to `logs/<node>.log`;
//! thread mode appends to that file itself (the subscriber is the thread's default, so the
//! nodes of one process never mix their lines), opening it for each line and closing it
//! after: a node logs a few lines per run (start, faults, end), and a descriptor held per
//! thread would cost one open file per agent in the one process (issue 13).

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::EnvFilter;

/// The filter variable.
pub const FILTER_ENV: &str = "RUST_LOG";

/// The filter when `RUST_LOG` is unset: node start/end, faults and warnings.
pub const DEFAULT_FILTER: &str = "mlcd=info";

/// The filter of this process: `RUST_LOG`, or [`DEFAULT_FILTER`] when unset or invalid.
pub fn filter() -> EnvFilter {
    EnvFilter::try_from_env(FILTER_ENV).unwrap_or_else(|_| EnvFilter::new(DEFAULT_FILTER))
}

/// A log file opened for each line (one `write` of the whole formatted event) and closed
/// after it; stderr when it cannot be opened, rather than not logging at all.
struct PerLine(PathBuf);

/// One line's writer of [`PerLine`].
enum LineWriter {
    File(std::fs::File),
    Stderr(std::io::Stderr),
}

impl Write for LineWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            LineWriter::File(f) => f.write(buf),
            LineWriter::Stderr(e) => e.write(buf),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            LineWriter::File(f) => f.flush(),
            LineWriter::Stderr(e) => e.flush(),
        }
    }
}

impl<'a> MakeWriter<'a> for PerLine {
    type Writer = LineWriter;
    fn make_writer(&'a self) -> LineWriter {
        match OpenOptions::new().create(true).append(true).open(&self.0) {
            Ok(f) => LineWriter::File(f),
            Err(_) => LineWriter::Stderr(std::io::stderr()),
        }
    }
}

/// Runs `f` with node `node`'s subscriber as the calling thread's default, inside the `node`
/// span when it logs to stderr (process mode). `to_file`: append to `<out>/logs/<node>.log` (thread mode), opened for each line;
/// otherwise stderr. When the file cannot be opened the node logs to stderr rather than not
/// at all.
pub fn scoped<T>(out: &Path, node: &str, to_file: bool, f: impl FnOnce() -> T) -> T {
    let file = to_file
        .then(|| {
            let path = out.join("logs").join(format!("{node}.log"));
            // Created now, so that a node that never logs still has its (empty) file.
            OpenOptions::new().create(true).append(true).open(&path).ok().map(|_| PerLine(path))
        })
        .flatten();
    let builder = tracing_subscriber::fmt().with_env_filter(filter()).with_ansi(false);
    // A thread node (`to_file`) logs to a file named after it, so its lines carry no `node`
    // span: tracing-subscriber keeps spans in a sharded slab whose thread ids are limited to
    // 4 096 per process, and the 4 097th node thread to open a span panicked (issue 13, 5 000
    // agents in thread mode). Events without a span never touch that slab.
    match (file, to_file) {
        (Some(file), _) => tracing::subscriber::with_default(builder.with_writer(file).finish(), f),
        (None, true) => tracing::subscriber::with_default(builder.with_writer(std::io::stderr).finish(), f),
        (None, false) => tracing::subscriber::with_default(builder.with_writer(std::io::stderr).finish(), || {
            let span = tracing::info_span!("node", node);
            let _entered = span.enter();
            f()
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_node_writes_its_own_file_with_its_name_and_the_tick() {
        let dir = std::env::temp_dir().join(format!("mlcd-log-test-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("logs")).expect("temp dir");
        scoped(&dir, "agent-23", true, || tracing::info!(tick = 42u64, "leader dead"));
        scoped(&dir, "agent-24", true, || tracing::debug!(tick = 1u64, "below the default level"));
        let text = std::fs::read_to_string(dir.join("logs").join("agent-23.log")).expect("log written");
        assert!(!text.contains("node{"), "no span in a thread node's file: {text}");
        assert!(text.contains("tick=42") && text.contains("leader dead"), "{text}");
        if std::env::var_os(FILTER_ENV).is_none() {
            let other = std::fs::read_to_string(dir.join("logs").join("agent-24.log")).unwrap_or_default();
            assert!(!other.contains("below the default level"), "debug is off by default: {other}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
