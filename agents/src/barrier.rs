//! The tick barrier: one wake-up of physics per tick instead of one per leaf agent.
//!
//! Physics needs every agent's jet of tick k. In the leader tree the agents that lead nobody
//! (the leaves: helix67's 54 followers) publish last, so physics must hear from each of them
//! — but waking physics once per leaf costs ≈ 25 µs of CPU per wake-up, 54 times a tick.
//! Instead every leaf, after publishing tick k, increments a per-tick counter in a small
//! shared-memory ring; the leaf that brings it to the number of leaves is the last one and
//! it alone notifies physics. The iceoryx2 samples themselves still carry the data; this only
//! decides who rings the bell. (A late leaf in realtime never blocks physics: physics also
//! wakes on its input deadline.)
//!
//! The ring is a file in /dev/shm named with the run's prefix, created by the broker, so the
//! namespace cleanup removes it with the rest of the run.
//!
//! Slot encoding: `tick << 20 | count` in one `AtomicU64`; a slot whose tick is older than
//! the one arriving is reset by the first arrival of the new tick.

use mlcd_common::naming::{RunNamespace, SHM_DIR};
use std::fs::{File, OpenOptions};
use std::os::fd::AsRawFd;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

const COUNT_BITS: u32 = 20;
const COUNT_MASK: u64 = (1 << COUNT_BITS) - 1;

/// The shared per-tick arrival counters of a run.
pub struct TickBarrier {
    ptr: *const AtomicU64,
    len: usize,
    _file: File,
}

// SAFETY: the mapping is only accessed through atomics; it stays mapped for the lifetime of
// the value.
unsafe impl Send for TickBarrier {}

impl TickBarrier {
    /// Number of ticks the ring holds (physics is never that far behind the leaves).
    pub const SLOTS: usize = 1024;

    /// The file of a run's barrier.
    pub fn path(ns: &RunNamespace) -> PathBuf {
        PathBuf::from(SHM_DIR).join(format!("{}tick_barrier", ns.prefix()))
    }

    fn map(file: File) -> std::io::Result<Self> {
        let len = Self::SLOTS * std::mem::size_of::<AtomicU64>();
        // SAFETY: mapping `len` bytes of a file at least that long, shared, read-write.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(Self { ptr: p as *const AtomicU64, len, _file: file })
    }

    /// Creates the barrier of a run (broker), zeroed.
    pub fn create(ns: &RunNamespace) -> std::io::Result<Self> {
        let f = OpenOptions::new().read(true).write(true).create_new(true).open(Self::path(ns))?;
        f.set_len((Self::SLOTS * std::mem::size_of::<AtomicU64>()) as u64)?;
        Self::map(f)
    }

    /// Opens the barrier of a run (nodes).
    pub fn open(ns: &RunNamespace) -> std::io::Result<Self> {
        let f = OpenOptions::new().read(true).write(true).open(Self::path(ns))?;
        Self::map(f)
    }

    fn slot(&self, tick: u64) -> &AtomicU64 {
        // SAFETY: index < SLOTS, the mapping holds SLOTS atomics and lives as long as self.
        unsafe { &*self.ptr.add((tick % Self::SLOTS as u64) as usize) }
    }

    /// One more agent has published tick `tick`; true when it was the `expected`-th (the
    /// caller is the last and must ring the bell).
    pub fn arrive(&self, tick: u64, expected: u64) -> bool {
        let s = self.slot(tick);
        let mut cur = s.load(Ordering::Acquire);
        loop {
            let (t, c) = (cur >> COUNT_BITS, cur & COUNT_MASK);
            let new = if t == tick {
                (tick << COUNT_BITS) | (c + 1)
            } else if t < tick {
                (tick << COUNT_BITS) | 1
            } else {
                return false; // the slot already serves a newer tick: this one is long done
            };
            match s.compare_exchange_weak(cur, new, Ordering::AcqRel, Ordering::Acquire) {
                Ok(_) => return new & COUNT_MASK == expected,
                Err(v) => cur = v,
            }
        }
    }

    /// [`Self::arrive`] for every tick in `from..=to` (a realtime agent that skipped ticks
    /// has published them all, by the newest); true when any of them completed.
    pub fn arrive_range(&self, from: u64, to: u64, expected: u64) -> bool {
        let from = from.max(to.saturating_sub(Self::SLOTS as u64 - 1));
        let mut done = false;
        for k in from..=to {
            done |= self.arrive(k, expected);
        }
        done
    }
}

impl Drop for TickBarrier {
    fn drop(&mut self) {
        // SAFETY: unmapping exactly the mapping made in `map`.
        unsafe { libc::munmap(self.ptr as *mut libc::c_void, self.len) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_last_arrival_of_a_tick_rings_and_slots_are_reused() {
        let ns = RunNamespace::from_id(std::path::Path::new("/tmp"), &format!("bartest{}", std::process::id()));
        let b = TickBarrier::create(&ns).unwrap();
        let other = TickBarrier::open(&ns).unwrap();
        assert!(!b.arrive(0, 3));
        assert!(!other.arrive(0, 3));
        assert!(b.arrive(0, 3));
        // Tick 1024 reuses slot 0.
        assert!(!b.arrive(TickBarrier::SLOTS as u64, 2));
        assert!(other.arrive(TickBarrier::SLOTS as u64, 2));
        // An arrival for the old tick of that slot is ignored.
        assert!(!b.arrive(0, 1));
        // A skipping agent completes every tick it skipped.
        assert!(b.arrive_range(5, 7, 1));
        assert!(!b.arrive(6, 1));
        drop((b, other));
        std::fs::remove_file(TickBarrier::path(&ns)).unwrap();
    }

    #[test]
    fn concurrent_arrivals_ring_exactly_once_per_tick() {
        let ns = RunNamespace::from_id(std::path::Path::new("/tmp"), &format!("barconc{}", std::process::id()));
        let b = TickBarrier::create(&ns).unwrap();
        let rings = std::sync::atomic::AtomicU64::new(0);
        std::thread::scope(|s| {
            for _ in 0..8 {
                s.spawn(|| {
                    let mine = TickBarrier::open(&ns).unwrap();
                    for k in 0..500 {
                        if mine.arrive(k, 8) {
                            rings.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                });
            }
        });
        assert_eq!(rings.load(Ordering::Relaxed), 500);
        drop(b);
        std::fs::remove_file(TickBarrier::path(&ns)).unwrap();
    }
}
