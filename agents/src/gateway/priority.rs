//! The gateway's CPU priority (issue 15, session 9): on a machine the swarm keeps busy, a
//! crossing waits in the run queue three times (gateway-out's wake-up, zenoh's transmit and
//! receive tasks) behind the agents that woke in the same burst. Where the process may
//! (root, or `CAP_SYS_NICE`), the gateway's threads get a lower nice value than the agents'
//! 0: gateway-out's thread, and zenoh's runtime threads of the process (`app-*`, `acc-*`,
//! `net-*`, `rx-*`, `tx-*`), which run the gateway-in callback and carry every zenoh sample
//! (the daemon's protocol and pongs included). Threads only: Linux keeps a nice value per
//! thread, so the agents, other processes, keep theirs (`posix_spawn` children inherit the
//! spawning thread's value, and no node is spawned from a zenoh thread or gateway-out).
//!
//! On by default since session 10 ([`DEFAULT_NICE`] = −10): `MLCD_GATEWAY_NICE=N` in the
//! environment of the `mlcd host` daemon (and of `mlcd run` / `mlcd bench` for the broker's
//! site) chooses another value, `0` leaves the threads as they are. One log line per gateway
//! (`mlcd gateway <site>: gateway-out and zenoh's N runtime threads at nice -10`). Measured on
//! two cores (docs/hosts-latency.md, sessions 9 and 10) it makes the 2-host lockstep paper
//! run ≈ 10 % shorter and the cross-host hop ≈ 15 % shorter (the local hop longer: the agents
//! wait behind the gateway). Session 9 kept it opt-in because with it `hosts_faults`'
//! `a_host_daemon_killed_with_its_process_group_mid_run_leaves_nothing_in_its_dev_shm`
//! failed 2 times in 7 (0 faults recorded instead of 54). Session 10 found why: that test's
//! 30 s lockstep run (300 ticks) took 0.28 s across two daemons with the faster gateway, so
//! its "mid-run" kill, 300 ms after `services.json`, came after the clock's end, when a lost
//! host is rightly no fault. A test bug, not a race: the mid-run tests now fly 300 s
//! (`MID_RUN`). The value is an integer −20 … 19 (a daemon's threads keep a value once set).
//! Refused (`EPERM`, `EACCES`: neither root, nor `CAP_SYS_NICE`, nor an `RLIMIT_NICE` that
//! allows it): one log line, the run goes on at the default priority.

/// The environment variable that sets the gateway's nice value.
pub const NICE_ENV: &str = "MLCD_GATEWAY_NICE";

/// The nice value used when [`NICE_ENV`] is not set.
pub const DEFAULT_NICE: i32 = -10;

/// The nice value asked for: [`NICE_ENV`] or [`DEFAULT_NICE`]; a message naming the variable
/// when it is not an integer −20 … 19.
pub fn wanted() -> Result<i32, String> {
    match std::env::var(NICE_ENV) {
        Err(std::env::VarError::NotPresent) => Ok(DEFAULT_NICE),
        Err(std::env::VarError::NotUnicode(_)) => Err(format!("{NICE_ENV}: not UTF-8")),
        Ok(v) => match v.trim().parse::<i32>() {
            Ok(n) if (-20..=19).contains(&n) => Ok(n),
            _ => Err(format!("{NICE_ENV}={v:?}: must be an integer from -20 to 19 (0: leave the gateway's priority)")),
        },
    }
}

/// Sets the nice value of the calling thread (Linux: `setpriority(PRIO_PROCESS, 0, …)`
/// names the thread).
pub fn this_thread(nice: i32) -> std::io::Result<()> {
    set(0, nice)
}

fn set(tid: libc::id_t, nice: i32) -> std::io::Result<()> {
    // SAFETY: setpriority only reads its integer arguments; on Linux, PRIO_PROCESS with a
    // thread id (or 0, the caller) changes that one thread's nice value.
    let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, nice) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Whether a thread name is one of zenoh's runtime pools (`<pool>-<n>`).
fn is_zenoh_thread(comm: &str) -> bool {
    comm.split_once('-').is_some_and(|(pool, n)| {
        matches!(pool, "app" | "acc" | "net" | "rx" | "tx") && !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit())
    })
}

/// The thread ids of zenoh's runtime threads in this process.
fn zenoh_tids() -> std::io::Result<Vec<libc::id_t>> {
    let mut tids = Vec::new();
    for e in std::fs::read_dir("/proc/self/task")? {
        let e = e?;
        let Some(tid) = e.file_name().to_str().and_then(|t| t.parse::<libc::id_t>().ok()) else { continue };
        let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
        if is_zenoh_thread(comm.trim_end()) {
            tids.push(tid);
        }
    }
    Ok(tids)
}

/// Sets the nice value of every zenoh runtime thread of this process; how many it set.
pub fn zenoh_threads(nice: i32) -> std::io::Result<usize> {
    let tids = zenoh_tids()?;
    for &tid in &tids {
        set(tid, nice)?;
    }
    Ok(tids.len())
}

/// The gateway's threads under `SCHED_FIFO` above every node of a run that has
/// `--rt-priority` (issue 15, session 11).
///
/// With `--rt-priority` every node runs under `SCHED_FIFO`, which preempts any thread of the
/// normal policy whatever its nice value: the gateway at nice −10 would wait for every agent
/// the tick's burst woke, on both hosts, before it carries a sample. So a run with
/// real-time priorities puts gateway-out and zenoh's runtime threads at
/// [`fifo_priority`] `= top + 1` (`top` = [`crate::sched::top_priority`], the highest a node
/// of the run uses): a crossing is carried as soon as it is published, ahead of the
/// followers it wakes. Every gateway thread blocks between samples, so it cannot starve the
/// nodes. zenoh's threads belong to the process (the `mlcd host` daemon outlives the run):
/// [`FifoGuard`] puts them back under the normal policy, at the nice value they had, when
/// the gateway stops.
pub fn fifo_priority(rt: crate::sched::RtSched, layers: u32) -> u32 {
    (crate::sched::top_priority(rt, layers) + 1).min(crate::sched::MAX_PRIORITY)
}

/// zenoh's runtime threads under `SCHED_FIFO` for as long as this lives ([`fifo_priority`]).
pub struct FifoGuard {
    /// (thread id, its nice value before).
    threads: Vec<(libc::id_t, i32)>,
}

impl FifoGuard {
    /// Puts every zenoh runtime thread of this process under `SCHED_FIFO` at `priority`.
    /// On a refusal nothing stays changed (the threads already moved are put back).
    pub fn zenoh_threads(priority: u32) -> std::io::Result<FifoGuard> {
        let mut g = FifoGuard { threads: Vec::new() };
        for tid in zenoh_tids()? {
            let before = nice_of(tid);
            fifo(tid, priority)?;
            g.threads.push((tid, before));
        }
        Ok(g)
    }

    /// How many threads it moved.
    pub fn len(&self) -> usize {
        self.threads.len()
    }

    /// Whether it moved none.
    pub fn is_empty(&self) -> bool {
        self.threads.is_empty()
    }
}

impl Drop for FifoGuard {
    fn drop(&mut self) {
        for &(tid, nice) in &self.threads {
            // A thread that ended meanwhile fails with ESRCH: nothing to put back.
            if normal(tid).is_ok() {
                let _ = set(tid, nice);
            }
        }
    }
}

/// `SCHED_FIFO` at `priority` for thread `tid` (0: the caller).
pub fn fifo(tid: libc::id_t, priority: u32) -> std::io::Result<()> {
    policy(tid, libc::SCHED_FIFO, priority)
}

/// The normal policy (`SCHED_OTHER`) for thread `tid`.
fn normal(tid: libc::id_t) -> std::io::Result<()> {
    policy(tid, libc::SCHED_OTHER, 0)
}

fn policy(tid: libc::id_t, policy: libc::c_int, priority: u32) -> std::io::Result<()> {
    let param = libc::sched_param { sched_priority: priority as i32 };
    // SAFETY: plain syscall with a valid, initialised parameter; on Linux the pid argument
    // names one thread.
    let rc = unsafe { libc::sched_setscheduler(tid as libc::pid_t, policy, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Thread `tid`'s nice value (0 if the kernel does not say).
fn nice_of(tid: libc::id_t) -> i32 {
    // SAFETY: getpriority only reads its integer arguments. −1 is also a valid value, so
    // errno tells an error apart.
    unsafe {
        *libc::__errno_location() = 0;
        let n = libc::getpriority(libc::PRIO_PROCESS, tid);
        if n == -1 && *libc::__errno_location() != 0 {
            0
        } else {
            n
        }
    }
}

#[cfg(test)]
mod tests {
    use super::is_zenoh_thread;

    #[test]
    fn zenoh_s_pools_are_recognised_by_name_and_nothing_else() {
        for t in ["app-0", "acc-0", "net-1", "rx-0", "tx-12"] {
            assert!(is_zenoh_thread(t), "{t}");
        }
        for t in ["mlcd", "gateway-out", "rx-", "tx-a", "beat", "spawner-0", "app"] {
            assert!(!is_zenoh_thread(t), "{t}");
        }
    }
}
