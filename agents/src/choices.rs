//! The choice log of a realtime node (issue 14.4): `DIR/replay/<node>.<n>.bin`, the node's
//! decisions ([`crate::step::choice`]) as it makes them, for `mlcd replay`.
//!
//! The file is preallocated (sparse: untouched pages cost nothing) and memory-mapped
//! shared, so recording a tick is a copy into the page cache — no syscall on the hot path —
//! and a SIGKILLed node's choices up to its last published tick survive it: the kernel
//! writes the pages back whatever happens to the process. Each record's marker is written
//! last (after a release fence), so a kill mid-record leaves no half record; the reader
//! stops at the first zero marker. `n` counts the node's incarnations (a restarted node
//! writes the next file). At a clean end the file is cut to what was written.

use crate::step::choice::{self, Lag};
use memmap2::MmapMut;
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::sync::atomic::{fence, Ordering};

/// The directory of a run's choice logs.
pub fn dir(out: &Path) -> PathBuf {
    out.join("replay")
}

/// The file of incarnation `n` of node `node`.
pub fn file(out: &Path, node: &str, n: u32) -> PathBuf {
    dir(out).join(format!("{node}.{n}.bin"))
}

/// A node's choice log, mapped.
pub struct ChoiceLog {
    /// The shared mapping of the file (memmap2; dropped before the file is cut at the end).
    map: Option<MmapMut>,
    cap: usize,
    at: usize,
    /// The file's path: it is opened again only to cut it at the end. The mapping does not
    /// need its descriptor, so none is held while the node runs (a thread-mode team of N
    /// agents would otherwise hold N more open files, issue 13).
    path: PathBuf,
    body: Vec<u8>,
    /// Records that did not fit (the log is then incomplete and replay refuses it).
    pub overflow: u64,
}

impl ChoiceLog {
    /// Creates the next incarnation's log of `node` in `out`, room for `ticks` ticks of at most
    /// `inputs` lagged inputs each and `notices` notices.
    pub fn create(out: &Path, node: &str, ticks: u64, inputs: usize, notices: usize) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir(out))?;
        let mut n = 0;
        let (file, path) = loop {
            let path = file(out, node, n);
            match OpenOptions::new().read(true).write(true).create_new(true).open(&path) {
                Ok(f) => break (f, path),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 10_000 => n += 1,
                Err(e) => return Err(e),
            }
        };
        let cap = choice::FILE_HEAD
            + (ticks as usize).saturating_mul(choice::tick_len(inputs))
            + notices.saturating_mul(choice::NOTICE_LEN);
        file.set_len(cap as u64)?;
        // SAFETY: the file was just created (`create_new`) by this node and sized to `cap`;
        // nothing else maps or resizes it while this value lives (it is cut only in `drop`,
        // after the mapping is gone).
        let map = unsafe { MmapMut::map_mut(&file)? };
        drop(file);
        let mut log = Self { map: Some(map), cap, at: 0, path, body: Vec::new(), overflow: 0 };
        log.put(&choice::file_head(), &[]);
        Ok(log)
    }

    /// Writes `body` then `head` (the marker) at the cursor.
    fn put(&mut self, head: &[u8], body: &[u8]) {
        let len = head.len() + body.len();
        if self.at + len > self.cap {
            self.overflow += 1;
            return;
        }
        let Some(map) = self.map.as_mut() else { return };
        let at = self.at;
        map[at + head.len()..at + len].copy_from_slice(body);
        fence(Ordering::Release);
        map[at..at + head.len()].copy_from_slice(head);
        self.at += len;
    }

    /// Records that tick `tick` was published (stepped) from these samples.
    pub fn tick(&mut self, tick: u64, hold: bool, lags: &[Lag]) {
        let mut body = std::mem::take(&mut self.body);
        let head = choice::encode_tick(tick, hold, lags, &mut body);
        self.put(&head, &body);
        self.body = body;
    }

    /// Records that a notice was applied before tick `at`.
    pub fn notice(&mut self, at: u64, kind: u32, target: u32, sample: Option<u64>) {
        let (head, body) = choice::encode_notice(at, kind, target, sample);
        self.put(&head, &body);
    }
}

impl Drop for ChoiceLog {
    fn drop(&mut self) {
        drop(self.map.take());
        if let Ok(f) = OpenOptions::new().write(true).open(&self.path) {
            let _ = f.set_len(self.at as u64);
        }
    }
}

/// A node's choices: in a realtime run, its log to write; in a replay (`spec.replay`), the
/// decisions to make, one list per incarnation (a restarted node's replacement made the
/// second, and so on). `inputs`: the most inputs one of its ticks may use.
#[allow(clippy::type_complexity)]
pub fn setup(
    spec: &crate::spec::RunSpec,
    node: &str,
    inputs: usize,
) -> Result<(Option<ChoiceLog>, Option<Vec<Vec<choice::Event>>>), crate::ipc::NodeError> {
    let setup = |what: String| crate::ipc::NodeError::Setup { node: node.to_string(), what };
    if let Some(from) = &spec.replay {
        let logs = read(from, node).map_err(|e| setup(format!("replay: {e}")))?;
        if logs.is_empty() {
            return Err(setup(format!("replay: {} has no choices of {node}", dir(from).display())));
        }
        return Ok((None, Some(logs)));
    }
    if spec.clock != crate::spec::Clock::Realtime {
        return Ok((None, None));
    }
    let log = ChoiceLog::create(&spec.out, node, spec.ticks, inputs, 64 + 4 * inputs)
        .map_err(|e| setup(format!("create its choice log in {}: {e}", dir(&spec.out).display())))?;
    Ok((Some(log), None))
}

/// Reads every incarnation of `node`'s log in `out`, in order.
pub fn read(out: &Path, node: &str) -> Result<Vec<Vec<choice::Event>>, String> {
    let mut all = Vec::new();
    for n in 0.. {
        let p = file(out, node, n);
        let bytes = match std::fs::read(&p) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => break,
            Err(e) => return Err(format!("{}: {e}", p.display())),
        };
        all.push(choice::decode(&bytes).map_err(|e| format!("{}: {e}", p.display()))?);
    }
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::step::choice::{Event, PLAN_INPUT};

    #[test]
    fn a_log_reads_back_and_a_second_incarnation_gets_its_own_file() {
        let out = std::env::temp_dir().join(format!("mlcd-choices-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        {
            let mut a = ChoiceLog::create(&out, "agent-3", 10, 2, 4).expect("create");
            a.tick(0, false, &[]);
            a.notice(1, 3, 9, None);
            a.tick(1, true, &[Lag { input: PLAN_INPUT, lag: 1 }]);
            // Killed here: the mapping is not unmapped, the file not cut.
            std::mem::forget(a);
        }
        let b = ChoiceLog::create(&out, "agent-3", 10, 2, 4).expect("second");
        drop(b);
        let logs = read(&out, "agent-3").expect("read");
        assert_eq!(logs.len(), 2);
        assert_eq!(logs[0].len(), 3, "the killed incarnation's records survive: {:?}", logs[0]);
        assert!(matches!(&logs[0][2], Event::Tick(c) if c.hold && c.sample(PLAN_INPUT) == 0));
        assert!(logs[1].is_empty());
        let _ = std::fs::remove_dir_all(&out);
    }

    #[test]
    fn records_past_the_capacity_are_counted_not_written() {
        let out = std::env::temp_dir().join(format!("mlcd-choices-cap-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let mut a = ChoiceLog::create(&out, "physics", 1, 0, 0).expect("create");
        a.tick(0, false, &[]);
        a.tick(1, false, &[]);
        assert_eq!(a.overflow, 1);
        drop(a);
        assert_eq!(read(&out, "physics").expect("read")[0].len(), 1);
        let _ = std::fs::remove_dir_all(&out);
    }
}
