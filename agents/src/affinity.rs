//! Thread mode's opt-in CPU affinity by sector (issue 13, session 10):
//! `MLCD_THREAD_AFFINITY=sectors`.
//!
//! In thread mode every agent is a thread of one process, woken once per tick by the last of
//! its leaders to publish ([`crate::bell`]). A wake-up of a thread that last ran on another
//! CPU costs the kernel a remote enqueue and a reschedule IPI (in a virtual machine, an exit
//! on both sides). With the variable set, each agent thread pins itself to one CPU of the
//! process's allowed set, chosen by the *sector* of its reference position around the
//! team's centroid:
//!
//! `sector_i = ⌊k·(atan2(y_i − ȳ, x_i − x̄) + π) / 2π⌋` (clamped to `k − 1`), CPU = the
//! `sector_i`-th allowed CPU, `k` = the number of allowed CPUs,
//!
//! where `(x_i, y_i)` is agent i's reference position `a_i0` (paper eq. 4's reference
//! configuration) and `(x̄, ȳ)` the mean over the team. A follower's leaders are the corners
//! of its cell (eq. 2's nonzero β_ij): near it, so mostly in its sector and on its CPU, and
//! their ring is a local enqueue. Rings across a sector boundary stay remote. The planner,
//! physics and the broker are not pinned. Off by default: it trades the scheduler's load
//! balancing for locality, which only pays where the agents' threads outnumber the CPUs
//! many times over (docs/scale.md, "Thread mode, session 10").

use mlcd_common::formation::Formation;

/// The environment variable that turns the pinning on (value `sectors`).
pub const ENV: &str = "MLCD_THREAD_AFFINITY";

/// Whether [`ENV`] asks for pinning by sector. Any other value than `sectors` (or unset) is off.
pub fn requested() -> bool {
    std::env::var(ENV).is_ok_and(|v| v == "sectors")
}

/// The CPUs the calling thread may run on, in increasing order (empty if the kernel does not say).
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: an all-zero cpu_set_t is a valid empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
    let rc = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return Vec::new();
    }
    // SAFETY: every index is below CPU_SETSIZE, the set's size.
    (0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }).collect()
}

/// Agent `i`'s sector among `k` around the team's centroid (module doc), in `0..k`.
pub fn sector(f: &Formation, i: usize, k: usize) -> usize {
    let n = f.reference.len().max(1) as f64;
    let (sx, sy) = f.reference.iter().fold((0.0, 0.0), |(sx, sy), p| (sx + p[0], sy + p[1]));
    let p = f.reference[i];
    let angle = (p[1] - sy / n).atan2(p[0] - sx / n) + std::f64::consts::PI;
    ((k as f64 * angle / std::f64::consts::TAU) as usize).min(k.saturating_sub(1))
}

/// Pins the calling thread (agent `i`'s) to the CPU of its sector; returns that CPU, or
/// `None` if there is at most one allowed CPU or the kernel refused (then nothing changed).
pub fn pin_agent(f: &Formation, i: usize) -> Option<usize> {
    let cpus = allowed_cpus();
    if cpus.len() < 2 || i >= f.reference.len() {
        return None;
    }
    let cpu = cpus[sector(f, i, cpus.len())];
    // SAFETY: as in `allowed_cpus`.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `cpu` came from `allowed_cpus`, below CPU_SETSIZE.
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    (rc == 0).then_some(cpu)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sectors_cover_every_cpu_and_pinning_keeps_a_thread_on_its_cpu() {
        let (_, f) = mlcd_common::load::load(None).unwrap_or_else(|e| panic!("{e}"));
        for k in [1, 2, 3, 8] {
            let mut used = vec![0usize; k];
            for i in 0..f.len() {
                let s = sector(&f, i, k);
                assert!(s < k, "sector {s} of {k}");
                used[s] += 1;
            }
            assert!(used.iter().all(|&u| u > 0), "k = {k}: every sector has agents: {used:?}");
        }
        let t = std::thread::spawn(move || {
            let pinned = pin_agent(&f, 0);
            (pinned, allowed_cpus())
        });
        let (pinned, after) = t.join().unwrap_or_else(|_| panic!("the pinning thread panicked"));
        if allowed_cpus().len() >= 2 {
            let cpu = pinned.unwrap_or_else(|| panic!("pinning refused"));
            assert_eq!(after, vec![cpu], "the thread runs only on its sector's CPU");
        } else {
            assert_eq!(pinned, None, "one CPU: nothing to pin");
        }
    }
}
