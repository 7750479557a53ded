//! The tick barriers: one wake-up per tick of every node that waits for several inputs —
//! physics, and each agent with more than one waker (helix67's interior leaders, woken by
//! three primary leaders) — instead of one per input.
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
//! Agents the same way: a led agent whose wakers (the leaders whose publication can complete
//! its inputs, [`crate::spec::Topology`]) are several has a ring of its own; each waker counts
//! its arrival there and only the last one of a tick notifies it, so it wakes once per tick.
//!
//! The rings are one file in /dev/shm named with the run's prefix, created by the broker, so
//! the namespace cleanup removes it with the rest of the run: ring 0 is physics', ring
//! `1 + i` dense agent i's.
//!
//! Slot encoding: `tick << 20 | count` in one `AtomicU64`; a slot whose tick is older than
//! the one arriving is reset by the first arrival of the new tick.

use memmap2::MmapRaw;
use mlcd_common::naming::{RunNamespace, SHM_DIR};
use std::fs::{File, OpenOptions};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

const COUNT_BITS: u32 = 20;
const COUNT_MASK: u64 = (1 << COUNT_BITS) - 1;

/// The shared per-tick arrival counters of a run: `rings` rings of [`Self::SLOTS`] slots.
pub struct TickBarrier {
    /// The shared mapping of the file (memmap2; unmapped on drop).
    map: MmapRaw,
    rings: usize,
}

/// Which ring: physics', or a dense agent's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ring {
    /// Physics (woken by the leaves).
    Physics,
    /// Dense agent i (woken by its wakers).
    Agent(usize),
}

impl Ring {
    fn index(self) -> usize {
        match self {
            Ring::Physics => 0,
            Ring::Agent(i) => 1 + i,
        }
    }
}

impl TickBarrier {
    /// Number of ticks the ring holds (physics is never that far behind the leaves).
    pub const SLOTS: usize = 1024;

    /// The file of a run's barrier.
    pub fn path(ns: &RunNamespace) -> PathBuf {
        PathBuf::from(SHM_DIR).join(format!("{}tick_barrier", ns.prefix()))
    }

    const RING_BYTES: usize = Self::SLOTS * std::mem::size_of::<AtomicU64>();

    fn map(file: File) -> std::io::Result<Self> {
        let len = usize::try_from(file.metadata()?.len()).map_err(std::io::Error::other)?;
        let rings = len / Self::RING_BYTES;
        if rings == 0 || len % Self::RING_BYTES != 0 {
            return Err(std::io::Error::other(format!("tick barrier file of {len} bytes is not whole rings")));
        }
        // Shared, read-write, the whole file; the file may be closed once it is mapped.
        let map = MmapRaw::map_raw(&file)?;
        if map.len() != len || map.as_ptr().align_offset(std::mem::align_of::<AtomicU64>()) != 0 {
            return Err(std::io::Error::other("tick barrier mapping has the wrong size or alignment"));
        }
        Ok(Self { map, rings })
    }

    /// Creates the barrier of a run of `agents` agents (broker), zeroed: physics' ring and
    /// one per agent (pages of unused rings are never touched, so cost no memory).
    pub fn create(ns: &RunNamespace, agents: usize) -> std::io::Result<Self> {
        let f = OpenOptions::new().read(true).write(true).create_new(true).open(Self::path(ns))?;
        f.set_len(((1 + agents) * Self::RING_BYTES) as u64)?;
        Self::map(f)
    }

    /// Opens the barrier of a run (nodes).
    pub fn open(ns: &RunNamespace) -> std::io::Result<Self> {
        let f = OpenOptions::new().read(true).write(true).open(Self::path(ns))?;
        Self::map(f)
    }

    /// The slot of `tick` in ring `r` (< rings).
    fn slot(&self, r: usize, tick: u64) -> &AtomicU64 {
        let i = r * Self::SLOTS + (tick % Self::SLOTS as u64) as usize;
        // SAFETY: the mapping is `rings × SLOTS` 8-byte-aligned `AtomicU64`s (checked in
        // `map`: page-aligned, whole rings), r < rings (checked by the caller) and the slot
        // index < SLOTS, so `i` is inside it; it lives as long as `self`, and every process
        // touches it only through atomics. (There is no safe way to view shared memory as
        // atomics: this is the one unsafe line of the barrier.)
        unsafe { &*self.map.as_ptr().cast::<AtomicU64>().add(i) }
    }

    /// One more waker of `ring` has published tick `tick`; true when it was the
    /// `expected`-th (the caller is the last and must ring the bell). A ring the file does
    /// not have always rings: a wake-up too many, never one lost.
    pub fn arrive(&self, ring: Ring, tick: u64, expected: u64) -> bool {
        let r = ring.index();
        if r >= self.rings {
            return true;
        }
        let s = self.slot(r, tick);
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
    pub fn arrive_range(&self, ring: Ring, from: u64, to: u64, expected: u64) -> bool {
        let from = from.max(to.saturating_sub(Self::SLOTS as u64 - 1));
        let mut done = false;
        for k in from..=to {
            done |= self.arrive(ring, k, expected);
        }
        done
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_last_arrival_of_a_tick_rings_and_slots_are_reused() {
        let ns = RunNamespace::from_id(std::path::Path::new("/tmp"), &format!("bartest{}", std::process::id()));
        let b = TickBarrier::create(&ns, 4).unwrap();
        let other = TickBarrier::open(&ns).unwrap();
        let p = Ring::Physics;
        assert!(!b.arrive(p, 0, 3));
        assert!(!other.arrive(p, 0, 3));
        assert!(b.arrive(p, 0, 3));
        // Tick 1024 reuses slot 0.
        assert!(!b.arrive(p, TickBarrier::SLOTS as u64, 2));
        assert!(other.arrive(p, TickBarrier::SLOTS as u64, 2));
        // An arrival for the old tick of that slot is ignored.
        assert!(!b.arrive(p, 0, 1));
        // A skipping agent completes every tick it skipped.
        assert!(b.arrive_range(p, 5, 7, 1));
        assert!(!b.arrive(p, 6, 1));
        // Rings are independent: agent 3's (the last) counts its own arrivals.
        assert!(!other.arrive(Ring::Agent(3), 5, 2));
        assert!(b.arrive(Ring::Agent(3), 5, 2));
        assert!(!b.arrive(Ring::Agent(2), 5, 2));
        assert!(b.arrive(Ring::Agent(4), 5, 2), "a ring beyond the file rings every time");
        drop((b, other));
        std::fs::remove_file(TickBarrier::path(&ns)).unwrap();
    }

    #[test]
    fn concurrent_arrivals_ring_exactly_once_per_tick() {
        let ns = RunNamespace::from_id(std::path::Path::new("/tmp"), &format!("barconc{}", std::process::id()));
        let b = TickBarrier::create(&ns, 1).unwrap();
        let rings = std::sync::atomic::AtomicU64::new(0);
        std::thread::scope(|s| {
            for _ in 0..8 {
                s.spawn(|| {
                    let mine = TickBarrier::open(&ns).unwrap();
                    for k in 0..500 {
                        if mine.arrive(Ring::Agent(0), k, 8) {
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
