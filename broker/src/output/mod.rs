//! Output files of a run: written as `NAME.tmp` and renamed into place only when complete,
//! so a failed or interrupted run never leaves a truncated file under its final name.
//!
//! The JSON files have one serde type each, written and read by the same code, and each type
//! has a JSON Schema (`mlcd schema NAME`, [`schema`]):
//! - [`summary::Summary`]: `summary.json` of `mlcd sim` and `mlcd run`;
//! - [`plan::PlanSummary`]: `plan.json` (also `summary.json`'s `plan`);
//! - [`bench`]: `bench-latency.json`, `bench-sim.json`, `bench-faults.json`,
//!   `bench-faults-sweep.json`;
//! - [`summary::ServicesFile`]: `services.json` of `mlcd run`.
//!
//! Numbers that can be undefined (the smallest distance of a run without a tick is +∞) are
//! written as JSON `null` (JSON has no ∞ or NaN) and read back as NaN ([`real`]).

pub mod bench;
pub mod plan;
pub mod real;
pub mod schema;
pub mod summary;

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// A file of the record could not be written.
#[derive(Debug, thiserror::Error)]
#[error("unable to write {path}")]
pub struct RecordError {
    /// The file.
    pub path: String,
    /// Why.
    pub source: std::io::Error,
}

/// Maps an I/O error on `path` to a [`RecordError`].
pub fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError { path: path.display().to_string(), source }
}

/// A file written as `NAME.tmp` and renamed into place by [`Pending::commit`]; dropped
/// uncommitted, it removes its `.tmp`.
pub struct Pending {
    tmp: PathBuf,
    path: PathBuf,
    w: Option<BufWriter<File>>,
}

impl Pending {
    /// Creates `dir/name.tmp` (removing a stale `dir/name`).
    pub fn create(dir: &Path, name: &str) -> Result<Self, RecordError> {
        let path = dir.join(name);
        let tmp = dir.join(format!("{name}.tmp"));
        if path.exists() {
            std::fs::remove_file(&path).map_err(io_err(&path))?;
        }
        let f = File::create(&tmp).map_err(io_err(&tmp))?;
        Ok(Self { tmp, path, w: Some(BufWriter::new(f)) })
    }
    /// Appends one line (the newline is added).
    pub fn line(&mut self, line: &str) -> Result<(), RecordError> {
        match self.w.as_mut() {
            Some(w) => writeln!(w, "{line}").map_err(io_err(&self.tmp)),
            None => Err(RecordError {
                path: self.path.display().to_string(),
                source: std::io::Error::other("the file was already completed"),
            }),
        }
    }
    /// Flushes, syncs and renames into place.
    pub fn commit(&mut self) -> Result<(), RecordError> {
        if let Some(w) = self.w.take() {
            let f = w
                .into_inner()
                .map_err(|e| RecordError { path: self.tmp.display().to_string(), source: e.into_error() })?;
            f.sync_all().map_err(io_err(&self.tmp))?;
        }
        std::fs::rename(&self.tmp, &self.path).map_err(io_err(&self.path))
    }
}

impl Drop for Pending {
    fn drop(&mut self) {
        if self.tmp.exists() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Writes `text` to `dir/name` through `dir/name.tmp`.
pub fn write_atomic(dir: &Path, name: &str, text: &str) -> Result<PathBuf, RecordError> {
    let mut p = Pending::create(dir, name)?;
    p.line(text.trim_end_matches('\n'))?;
    p.commit()?;
    Ok(dir.join(name))
}

/// Writes `value` as pretty JSON to `dir/name` through `dir/name.tmp`. A value that cannot be
/// serialised is an error naming the file, never an empty file.
pub fn write_json(dir: &Path, name: &str, value: &impl serde::Serialize) -> Result<PathBuf, RecordError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| RecordError {
        path: dir.join(name).display().to_string(),
        source: std::io::Error::other(format!("unable to serialise it as JSON since {e}")),
    })?;
    write_atomic(dir, name, &text)
}
