//! Thread mode's in-process wake-ups (issue 13, session 9): doorbells.
//!
//! In thread mode every node is a thread of the broker's one process, and an iceoryx2 event
//! of the process-local variant is a unix socketpair: a `send(2)` per notification and a
//! `setsockopt`/`fcntl`/`recv` per wait, ≈ 30 µs per wake-up, which was most of the CPU of
//! a 5 000-agent realtime run (docs/scale.md). A [`Doorbell`] is the same wake-up
//! without a descriptor:
//!
//! - the pending event ids are one atomic bit set, `pending ← pending | 2^id` per ring;
//! - the listening thread waits with [`std::thread::park_timeout`], woken by
//!   [`std::thread::Thread::unpark`] (a futex on Linux: no system call when the listener is
//!   not parked, one `futex(FUTEX_WAKE)` when it is);
//! - only the ring that turns `pending` from 0 to non-zero unparks: every later ring finds
//!   its bit already promised to a wake-up (the listener has not yet drained the set), so a
//!   burst of rings costs one unpark;
//! - the listener drains by swap (`bits ← swap(pending, 0)`) and parks only after a swap
//!   returned 0: a ring between the swap and the park sets the thread's park token, so
//!   `park_timeout` returns at once — no lost wake-up.
//!
//! Doorbells are found through a run's [`Board`], created by the broker with the run's
//! services and registered under the run's id ([`install`]); a node opens the bell of a
//! service by (run id, service name) ([`open`]), so two runs in one process never share a
//! bell, and a restarted node's new incarnation finds the same bell and re-registers itself
//! as its listener ([`Doorbell::listen`]). Data still travels on iceoryx2's zero-copy
//! publish/subscribe; only the wake-ups change.
//!
//! **The futex hash** (issue 13, session 10). A parked thread waits in the kernel on a futex
//! queued in one bucket of a hash table, and every `futex(FUTEX_WAKE)` walks its bucket's
//! chain comparing keys. Since Linux 6.16 a threaded process has its own (private) table,
//! sized at thread creation to `4·min(threads, CPUs)` buckets, at least 16: on a 2-core
//! machine 16 buckets for the ≈ 5 000 parked agent threads of thread mode, ≈ 310 waiters
//! per chain, each a cache miss in another thread's kernel stack — `futex_wake`'s own time
//! was 9.6 % of a 5 000-agent realtime run (`perf`, session 10). [`install`] therefore
//! sizes the table to the run's listeners ([`size_futex_hash`]):
//! `slots = 2^⌈log₂(4·listeners)⌉` (≈ 0.25 waiters per bucket, the kernel's own load factor
//! for threads ≤ CPUs), never shrinking it; kernels without a private table (older than
//! 6.16) keep their global one, sized by the CPUs.

use std::cell::Cell;
use std::collections::{BTreeMap, HashMap};
use std::marker::PhantomData;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::Thread;
use std::time::{Duration, Instant};

/// The event ids a doorbell carries: 0 ..= 31.
pub const MAX_ID: usize = 31;

/// One listener's doorbell: pending event ids and the listening thread.
#[derive(Debug, Default)]
pub struct Doorbell {
    /// Bit `id` set: event `id` rung and not yet drained.
    pending: AtomicU32,
    /// The listening thread and its registration number ([`Doorbell::listen`]).
    waiter: Mutex<Option<(u64, Thread)>>,
    /// Registrations so far (each listener's number).
    listens: AtomicU64,
}

impl Doorbell {
    /// A doorbell without a listener.
    pub fn new() -> Self {
        Self::default()
    }

    fn waiter(&self) -> MutexGuard<'_, Option<(u64, Thread)>> {
        // A poisoned lock only means a thread panicked while holding it; the value (a thread
        // handle) is still whole.
        self.waiter.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Rings event `id` (at most [`MAX_ID`]; larger ids ring [`MAX_ID`]): sets its bit and, if
    /// the set was empty, unparks the listener (if there is one: a ring of a bell whose
    /// listener died is kept for its next incarnation, as iceoryx2 keeps an event's count).
    /// Returns whether this ring unparked a listener.
    pub fn ring(&self, id: usize) -> bool {
        let bit = 1u32 << id.min(MAX_ID);
        // SeqCst pairs with the listener's swap: a listener that swapped 0 before this
        // fetch_or is unparked below; one that swaps after it sees the bit.
        if self.pending.fetch_or(bit, Ordering::SeqCst) != 0 {
            return false;
        }
        match &*self.waiter() {
            Some((_, t)) => {
                t.unpark();
                true
            }
            None => false,
        }
    }

    /// Registers the calling thread as the bell's listener (replacing a previous one: a
    /// restarted node's new incarnation) and returns its handle. Pending rings stay pending.
    pub fn listen(self: &Arc<Self>) -> BellListener {
        let number = self.listens.fetch_add(1, Ordering::SeqCst) + 1;
        *self.waiter() = Some((number, std::thread::current()));
        BellListener { bell: Arc::clone(self), number, stats: Cell::new(BellStats::default()), _not_send: PhantomData }
    }

    /// Whether some thread listens.
    pub fn has_listener(&self) -> bool {
        self.waiter().is_some()
    }
}

/// What a [`BellListener`] saw (a node's profile reports it).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct BellStats {
    /// Waits and drains that found rings pending.
    pub rung: u64,
    /// Times the thread parked (the rest of its waits found a ring at once or timed out).
    pub parks: u64,
    /// Waits that ended by their timeout, nothing rung.
    pub timeouts: u64,
}

/// The listening end of a [`Doorbell`], bound to the thread that called
/// [`Doorbell::listen`] (it is not `Send`: only that thread's park is unparked). Dropping it
/// unregisters the thread, unless a newer listener replaced it.
#[derive(Debug)]
pub struct BellListener {
    bell: Arc<Doorbell>,
    number: u64,
    stats: Cell<BellStats>,
    _not_send: PhantomData<*const ()>,
}

impl BellListener {
    /// Takes every pending ring at once, without waiting: the set of event ids rung
    /// (bit `id`), 0 if none.
    pub fn try_wait(&self) -> u32 {
        let bits = self.bell.pending.swap(0, Ordering::SeqCst);
        if bits != 0 {
            self.count(|s| s.rung += 1);
        }
        bits
    }

    /// Waits until a ring or `timeout`, and takes every pending ring (as [`try_wait`](Self::try_wait)):
    /// 0 when the timeout passed with nothing rung. Spurious unparks (another user of the
    /// thread's park token) only loop.
    pub fn timed_wait(&self, timeout: Duration) -> u32 {
        let deadline = Instant::now().checked_add(timeout);
        loop {
            let bits = self.try_wait();
            if bits != 0 {
                return bits;
            }
            let left = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::MAX,
            };
            if left.is_zero() {
                self.count(|s| s.timeouts += 1);
                return 0;
            }
            self.count(|s| s.parks += 1);
            std::thread::park_timeout(left);
        }
    }

    /// What this listener saw so far.
    pub fn stats(&self) -> BellStats {
        self.stats.get()
    }

    fn count(&self, f: impl FnOnce(&mut BellStats)) {
        let mut s = self.stats.get();
        f(&mut s);
        self.stats.set(s);
    }
}

impl Drop for BellListener {
    fn drop(&mut self) {
        let mut w = self.bell.waiter();
        if w.as_ref().is_some_and(|(n, _)| *n == self.number) {
            *w = None;
        }
    }
}

/// The doorbells of one run, by service name; created by the broker with the run's services.
#[derive(Debug, Default)]
pub struct Board {
    bells: HashMap<String, Arc<Doorbell>>,
}

impl Board {
    /// The bell of `service`, if the run has one.
    pub fn get(&self, service: &str) -> Option<&Arc<Doorbell>> {
        self.bells.get(service)
    }
}

/// Why a bell could not be installed or opened.
#[derive(Debug, thiserror::Error)]
pub enum BellError {
    /// [`install`] for a run id already installed in this process.
    #[error("the doorbells of run {0} are already installed in this process")]
    Installed(String),
    /// [`open`] of a run or service without a bell.
    #[error("run {run} has no doorbell for service {service}")]
    Missing {
        /// The run id.
        run: String,
        /// The service name.
        service: String,
    },
}

/// The boards of the runs of this process, by run id.
static BOARDS: Mutex<BTreeMap<String, Arc<Board>>> = Mutex::new(BTreeMap::new());

fn boards() -> MutexGuard<'static, BTreeMap<String, Arc<Board>>> {
    BOARDS.lock().unwrap_or_else(|p| p.into_inner())
}

/// The registration of a run's [`Board`]: [`open`] finds its bells while it lives; dropping
/// it unregisters them (bells already opened stay valid for their holders).
#[derive(Debug)]
pub struct Installed {
    run: String,
    board: Arc<Board>,
}

impl Installed {
    /// The bell of `service` (the broker rings through it).
    pub fn get(&self, service: &str) -> Option<&Arc<Doorbell>> {
        self.board.get(service)
    }
}

impl Drop for Installed {
    fn drop(&mut self) {
        let mut b = boards();
        if b.get(&self.run).is_some_and(|x| Arc::ptr_eq(x, &self.board)) {
            b.remove(&self.run);
        }
    }
}

/// Creates and registers a doorbell for each of `services` under run id `run`, and sizes
/// the process's futex hash for that many parked listeners ([`size_futex_hash`]).
pub fn install<'a>(run: &str, services: impl IntoIterator<Item = &'a str>) -> Result<Installed, BellError> {
    let board =
        Arc::new(Board { bells: services.into_iter().map(|s| (s.to_string(), Arc::new(Doorbell::new()))).collect() });
    let sized = size_futex_hash(board.bells.len());
    tracing::debug!(?sized, listeners = board.bells.len(), "futex hash");
    let mut b = boards();
    if b.contains_key(run) {
        return Err(BellError::Installed(run.to_string()));
    }
    b.insert(run.to_string(), Arc::clone(&board));
    Ok(Installed { run: run.to_string(), board })
}

/// `prctl(2)`'s process-private futex hash (Linux ≥ 6.16: `PR_FUTEX_HASH` and its two
/// commands, from `linux/prctl.h`; not all libc versions name them).
const PR_FUTEX_HASH: libc::c_int = 78;
const PR_FUTEX_HASH_SET_SLOTS: libc::c_ulong = 1;
const PR_FUTEX_HASH_GET_SLOTS: libc::c_ulong = 2;
/// The largest table [`size_futex_hash`] asks for: 2^16 buckets (4 MiB of kernel memory at
/// 64 B a bucket), enough for 16 384 parked threads at its load factor.
const MAX_FUTEX_SLOTS: usize = 1 << 16;

/// The buckets of this process's private futex hash: `Some(0)` when it uses the kernel's
/// global one, `None` when the kernel has no private hash (older than 6.16).
pub fn futex_hash_slots() -> Option<usize> {
    // SAFETY: PR_FUTEX_HASH_GET_SLOTS reads no pointer; the unused arguments are zero, as
    // prctl(2) asks.
    let rc = unsafe {
        libc::prctl(PR_FUTEX_HASH, PR_FUTEX_HASH_GET_SLOTS, 0 as libc::c_ulong, 0 as libc::c_ulong, 0 as libc::c_ulong)
    };
    usize::try_from(rc).ok()
}

/// What [`size_futex_hash`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FutexHash {
    /// The table already had `slots` ≥ the wanted buckets.
    Kept {
        /// Its buckets.
        slots: usize,
    },
    /// The table was resized from `from` to `to` buckets.
    Grown {
        /// Buckets before.
        from: usize,
        /// Buckets now.
        to: usize,
    },
    /// No private futex hash in this kernel, or the kernel refused the size (out of
    /// memory): nothing changed; rings still work, each wake walks longer chains.
    Unsupported,
}

/// Sizes this process's private futex hash for `listeners` threads parked at once:
/// `slots = 2^⌈log₂(4·listeners)⌉`, at most [`MAX_FUTEX_SLOTS`], only ever growing it (two
/// runs in one process keep the larger). See the module's "The futex hash".
pub fn size_futex_hash(listeners: usize) -> FutexHash {
    let want = listeners.saturating_mul(4).next_power_of_two().min(MAX_FUTEX_SLOTS);
    match futex_hash_slots() {
        None => FutexHash::Unsupported,
        Some(slots) if slots >= want => FutexHash::Kept { slots },
        Some(from) => {
            // SAFETY: PR_FUTEX_HASH_SET_SLOTS takes the bucket count (a power of two) and
            // flags (0: the table stays resizable); it reads no pointer.
            let rc = unsafe {
                libc::prctl(
                    PR_FUTEX_HASH,
                    PR_FUTEX_HASH_SET_SLOTS,
                    want as libc::c_ulong,
                    0 as libc::c_ulong,
                    0 as libc::c_ulong,
                )
            };
            if rc == 0 {
                FutexHash::Grown { from, to: want }
            } else {
                FutexHash::Unsupported
            }
        }
    }
}

/// The doorbell of `service` in run `run` ([`install`]).
pub fn open(run: &str, service: &str) -> Result<Arc<Doorbell>, BellError> {
    boards()
        .get(run)
        .and_then(|board| board.get(service).cloned())
        .ok_or_else(|| BellError::Missing { run: run.to_string(), service: service.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicBool;

    #[test]
    fn a_ring_delivers_its_ids_and_a_wait_without_one_honours_its_timeout() {
        let bell = Arc::new(Doorbell::new());
        let l = bell.listen();
        assert_eq!(l.try_wait(), 0);
        bell.ring(0);
        bell.ring(3);
        bell.ring(3);
        assert_eq!(l.timed_wait(Duration::from_secs(5)), 0b1001, "ids 0 and 3, each once");
        assert_eq!(l.try_wait(), 0, "drained by the wait");
        let t0 = Instant::now();
        assert_eq!(l.timed_wait(Duration::from_millis(30)), 0);
        let waited = t0.elapsed();
        assert!(waited >= Duration::from_millis(30), "returned after {waited:?}, before its timeout");
        assert!(waited < Duration::from_secs(2), "returned after {waited:?}");
        assert_eq!(l.stats().timeouts, 1);
    }

    #[test]
    fn a_ring_from_another_thread_wakes_a_parked_listener() {
        let bell = Arc::new(Doorbell::new());
        let l = bell.listen();
        let b = Arc::clone(&bell);
        let ringer = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            b.ring(1)
        });
        let t0 = Instant::now();
        assert_eq!(l.timed_wait(Duration::from_secs(10)), 0b10);
        assert!(t0.elapsed() < Duration::from_secs(5), "woken by the ring, not the timeout");
        assert!(ringer.join().unwrap_or(false), "the ring of an empty set unparks the listener");
        assert!(l.stats().parks >= 1);
    }

    /// Many ringers, one listener that counts its wake-ups: every round's ring is seen
    /// (the ringers wait for the listener to acknowledge the previous round, so a lost
    /// wake-up would hang the round until the long timeout and fail the test).
    #[test]
    fn no_ring_is_lost_under_concurrent_rings_and_waits() {
        const ROUNDS: u64 = 5_000;
        let bell = Arc::new(Doorbell::new());
        let l = bell.listen();
        let seen = Arc::new(AtomicU64::new(0));
        let done = Arc::new(AtomicBool::new(false));
        let ringers: Vec<_> = (0..3)
            .map(|k| {
                let (bell, seen, done) = (Arc::clone(&bell), Arc::clone(&seen), Arc::clone(&done));
                std::thread::spawn(move || {
                    let mut last = u64::MAX;
                    while !done.load(Ordering::SeqCst) {
                        let s = seen.load(Ordering::SeqCst);
                        if s != last {
                            last = s;
                            bell.ring(k);
                        } else {
                            std::thread::yield_now();
                        }
                    }
                })
            })
            .collect();
        let mut ids = 0u32;
        for round in 0..ROUNDS {
            let bits = l.timed_wait(Duration::from_secs(20));
            assert_ne!(bits, 0, "round {round}: a ring was lost (the wait timed out)");
            ids |= bits;
            seen.store(round + 1, Ordering::SeqCst);
        }
        done.store(true, Ordering::SeqCst);
        for r in ringers {
            assert!(r.join().is_ok());
        }
        assert_eq!(ids, 0b111, "every ringer's id delivered");
        assert_eq!(l.stats().rung, ROUNDS);
    }

    #[test]
    fn a_new_listener_replaces_the_old_and_the_old_ones_drop_keeps_it() {
        let bell = Arc::new(Doorbell::new());
        let old = bell.listen();
        bell.ring(0);
        let new = bell.listen();
        drop(old);
        assert!(bell.has_listener(), "the old incarnation's drop unregisters only itself");
        assert_eq!(new.try_wait(), 1, "a pending ring is kept for the new incarnation");
        drop(new);
        assert!(!bell.has_listener());
        assert!(!bell.ring(0), "no listener to unpark");
    }

    /// On a kernel with a private futex hash (Linux ≥ 6.16), installing a run's bells sizes
    /// it to ≥ 4 buckets a listener (the kernel's own default is 16 on two cores).
    #[test]
    fn installing_bells_sizes_the_futex_hash_for_their_listeners() {
        let names: Vec<String> = (0..3_000).map(|k| format!("svc-{k}")).collect();
        let before = futex_hash_slots();
        let run = install("bell-test-futex", names.iter().map(|s| s.as_str())).unwrap_or_else(|e| panic!("{e}"));
        match (before, futex_hash_slots()) {
            (None, after) => {
                assert_eq!(after, None);
                eprintln!("this kernel has no private futex hash: nothing to size");
            }
            (Some(_), after) => {
                let after = after.unwrap_or(0);
                assert!(after >= 4 * 3_000, "{after} buckets for 3 000 listeners");
                assert!(after.is_power_of_two(), "{after}");
                assert_eq!(size_futex_hash(10), FutexHash::Kept { slots: after }, "never shrunk");
            }
        }
        drop(run);
    }

    #[test]
    fn runs_are_kept_apart_and_a_board_is_unregistered_on_drop() {
        let a = install("bell-test-a", ["x", "y"]).unwrap_or_else(|e| panic!("{e}"));
        let b = install("bell-test-b", ["x"]).unwrap_or_else(|e| panic!("{e}"));
        assert!(matches!(install("bell-test-a", ["x"]), Err(BellError::Installed(_))));
        let ax = open("bell-test-a", "x").unwrap_or_else(|e| panic!("{e}"));
        let bx = open("bell-test-b", "x").unwrap_or_else(|e| panic!("{e}"));
        assert!(!Arc::ptr_eq(&ax, &bx), "two runs, two bells");
        assert!(a.get("x").is_some_and(|x| Arc::ptr_eq(x, &ax)));
        assert!(matches!(open("bell-test-b", "y"), Err(BellError::Missing { .. })));
        drop(a);
        assert!(open("bell-test-a", "x").is_err(), "unregistered with its run");
        assert!(open("bell-test-b", "x").is_ok());
        drop(b);
    }
}
