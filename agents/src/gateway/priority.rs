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

/// Sets the nice value of every zenoh runtime thread of this process; how many it set.
pub fn zenoh_threads(nice: i32) -> std::io::Result<usize> {
    let mut done = 0;
    for e in std::fs::read_dir("/proc/self/task")? {
        let e = e?;
        let Some(tid) = e.file_name().to_str().and_then(|t| t.parse::<libc::id_t>().ok()) else { continue };
        let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
        if is_zenoh_thread(comm.trim_end()) {
            set(tid, nice)?;
            done += 1;
        }
    }
    Ok(done)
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
