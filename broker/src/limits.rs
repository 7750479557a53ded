//! What a swarm run needs from the machine, checked before anything is launched (issue 13).
//!
//! A run that hits the open-file limit half-way fails deep inside iceoryx2 (thousands of
//! `PerProcessFileHandleLimitReached` warnings, then "unable to notify …"). Instead,
//! [`check`] estimates the run's needs from figures measured on these machines and refuses
//! to start (exit 2) with a message naming the limit, the need and the command that raises
//! it.
//!
//! Measured (iceoryx2 0.10, `ls /proc/PID/fd`, `du /dev/shm`, realtime runs):
//!
//! | run                         | largest process (fds) | agent node (fds) | /dev/shm allocated |
//! |-----------------------------|-----------------------|------------------|--------------------|
//! | helix67, process mode       | broker 528, physics 531 | 210–269        | —                  |
//! | gen250, process mode        | broker 1809, physics 1812 | 571–616      | 21.6 MB            |
//! | helix67, thread mode        | the one process: 4768 |                  | 4.6 MB             |
//! | gen250, thread mode         | the one process: 16 912 |                |                    |
//! | gen100 / gen250 / gen280, thread mode (issue 13, re-measured) | 6 506 / 17 115 / 19 145 | | |
//!
//! Re-measured in process mode once spawn stopped handing the broker's descriptors to every
//! node and the namespace root moved to tmpfs (issue 13; realtime runs, `ls /proc/PID/fd`,
//! `du`):
//!
//! | run                   | broker | physics | agent node | /dev/shm: segments + namespace root |
//! |-----------------------|--------|---------|------------|-------------------------------------|
//! | gen100, process mode  |        | 538     | 48         |                                     |
//! | gen250, process mode  | 1 810  | 1 288   | 47–92      | 21.6 MB + 4.1 MB                    |
//! | gen1000, process mode |        | 5 038   | 46–48      |                                     |
//!
//! An agent node's descriptors depend on its fan-out, not on N (≈ 50–90), so they are not
//! checked. Each service a process uses keeps its files open: the broker holds every service
//! of the run (≈ 7.2 N), physics one subscriber per agent (≈ 5.0 N + 40). So per N agents:
//!
//! ```text
//! process mode:  fds(largest process) ≈ 100 + 7.5 N      (the broker: 7.2 N measured)
//! thread mode:   fds(the process)     ≈ 200, whatever N  (doorbells, issue 13 session 9; see below)
//! tasks (RLIMIT_NPROC counts threads): N + 17 (the nodes, the launcher, the broker's threads), plus what the user already runs
//! /dev/shm:      bytes ≈ N (80 KiB + 112 B · N)          (allocated pages, not apparent size;
//!                                                         16 KiB of it the namespace root)
//! ```
//!
//! Thread mode, per agent at 250 agents (`ls -l /proc/PID/fd` at the run's peak, grouped by
//! what iceoryx2 opened; every agent thread has its own iceoryx2 node, and each node keeps
//! what it opened): 12.5 service static configs + 12.5 dynamic configs (every service opened:
//! its own and its leaders' `desired` 4.9, `wake` events of itself and of those it wakes 3.8,
//! control event + pub-sub, applied 3), 10.5 port tags (one per port), 10.0 connection
//! segments and 7.0 data segments (a publisher and its subscribers in the same process each
//! map them), 4.9 event sockets + 4.9 event-management segments, 5 for the node itself (monitor,
//! its context and lock, details, the WaitSet's epoll), 1 log file: ≈ 68. The growth per agent
//! rises slowly with the depth (≈ 65 at 100 agents, 4 layers; ≈ 68 at 250–280, 5 layers), so
//! 400 + 70 N stays an upper bound (4–14 % above what was measured); 280 agents is the largest
//! thread-mode team under this machine's 20 000 open files (measured: 19 145 at the peak).
//!
//! **Thread mode on process-local services** (issue 13, session 6): thread mode now runs on
//! iceoryx2's `local::Service` (`mlcd_agents::ipc::LocalSvc`): no service, port-tag or segment
//! files at all. What is left per agent is its wake-up listener (a socketpair: 2), one
//! duplicate of that socketpair's sending end in each notifier connected to it (its wakers,
//! planner or physics: ≈ 1.4–1.7 an agent), no control listener (control rings the wake-up
//! event), no WaitSet (the agent waits on its listener), no log descriptor (opened per line).
//! Measured at the run's peak, lockstep, `ls /proc/PID/fd`: gen250 924 (3.7 an agent), gen1000
//! see docs/scale.md. 150 + 3.9 N is above both and lets 5 000 agents
//! (19 650) through this machine's 20 000.
//!
//! Session 8, 5 000 agents (`mlcd generate --agents 5000`, thread mode, the peak of
//! `ls /proc/PID/fd` every 0.5 s): lockstep 19 809, realtime **19 942** (1 000 agents
//! realtime: 4 029), so 150 + 3.9 N was 292 short at 5 000: a limit in between would have
//! let a run start that then failed. Now 150 + 3.96 N (19 950 at 5 000, 4 110 at 1 000),
//! which covers every measurement; 5 000 agents is the largest thread-mode team under this
//! machine's 20 000 (the measured peak is 58 below it).
//!
//! **Session 9: doorbells.** Thread mode's agents and physics now wake through in-process
//! doorbells (`mlcd_agents::bell`) instead of the local services' socketpair events, so no
//! descriptor is left per agent: the one process held 22–42 descriptors at the peak of
//! 250-, 1 000- and 5 000-agent runs, lockstep and realtime (docs/scale.md, "Thread mode's
//! doorbells"). The estimate is now a constant 200 (the broker's own files, the planner's and
//! broker's WaitSets and events, log files opened per line); thread mode's limits are memory
//! (below) and tasks, no longer open files.
//!
//! **Thread mode's memory** (issue 13, session 7). iceoryx2's process-local segments and
//! every node's own tables share the one process, so thread mode is checked against the
//! memory a process can make resident (`MemAvailable`, or the cgroup's `memory.max`). Peak
//! RSS measured (`/usr/bin/time -f %M`, lockstep, 2 s simulated, `mlcd generate` teams), after
//! the formation and topology became one per process (`mlcd_agents::shared`), the per-agent
//! scratch tables were sized on first use and `applied` buffered per connection:
//!
//! | agents | before (session 6) | now     |
//! |--------|--------------------|---------|
//! | 250    | 292 MB             | 200 MB  |
//! | 1 000  | 2 474 MB           | 888 MB  |
//! | 2 000  | 8 597 MB           | 2 078 MB|
//!
//! The exact fit through the three is 9.5 MiB + 723 KiB · N + 159 B · N² (the N² part: each
//! agent's `bypass` scratch of one 120-byte jet per dense agent, its dead/live flags and
//! spare-feed slots, its control connection's used-chunk list of (N + 4)(buffer + 2) bytes);
//! [`thread_mode_memory`] used 64 MiB + 800 KiB · N + 176 B · N² (≈ 10 % over).
//!
//! Session 8: the `bypass` scratch holds a jet per source and recomputed dead ancestor, not
//! per dense agent (`BypassPlan::slots`; with `bypass` the default policy, every composing
//! agent held N jets). Peak RSS measured the same way (`/usr/bin/time -f %M`, lockstep,
//! 2 s simulated; 5 000: 10 s):
//!
//! | agents | session 7 | now      |
//! |--------|-----------|----------|
//! | 250    | 200 MB    | 187 MB   |
//! | 1 000  | 888 MB    | 742 MB   |
//! | 2 000  | 2 078 MB  | 1 517 MB |
//! | 5 000  | 7 076 MB  | 4 177 MB |
//!
//! (MB = 1 000 kB of `%M`.) The fit through 1 000/2 000/5 000 is 22 MiB + 692 KiB · N +
//! 28.5 B · N² (through 250/2 000/5 000: 10.5 MiB + 700 KiB · N + 27.3 B · N²): the N² part
//! fell from 159 to ≈ 28 B, what is left of it being each agent's dead flags and spare-feed
//! slots (9 B · N) and its control connection's chunk list. [`thread_mode_memory`] now uses
//! 64 MiB + 780 KiB · N + 32 B · N² (14–40 % over what was measured; 4 636 MiB at 5 000).
//!
//! Session 9: replay's spare feeds are a short list of the sources a record names
//! (`mlcd_agents::step::spare`), not one 8-byte slot per dense agent in every agent, replay
//! or not (8 B · N², 200 MB at 5 000). Peak RSS measured the same way (lockstep, 2 s
//! simulated; 5 000: 10 s), the machine shared with other builds (RSS does not depend on it):
//!
//! | agents | session 8 binary | now      |
//! |--------|------------------|----------|
//! | 250    | —                | 187 MB   |
//! | 1 000  | 747 MB (10 s)    | 735 MB   |
//! | 2 000  | 1 535 MB         | 1 500 MB |
//! | 5 000  | 4 265 MB         | 4 067 MB |
//!
//! The fit through 1 000/2 000/5 000 is 15.6 MiB + 680 KiB · N + 22.8 B · N² (through
//! 250/2 000/5 000: 9.9 MiB + 684 KiB · N + 22.2 B · N²): the N² part fell by ≈ 6 B, what is
//! left being each agent's dead flags (1 B · N) and its control connection's chunk list.
//! [`thread_mode_memory`] now uses 64 MiB + 780 KiB · N + 24 B · N² (15–44 % over what was
//! measured; 4 444 MiB at 5 000).
//!
//! The coefficients carry a margin of ≈ 5–10 % over the fit; the limits compared are the soft
//! `RLIMIT_NOFILE` and `RLIMIT_NPROC` (not for root, whom the kernel exempts from it) and the
//! free space `statvfs("/dev/shm")`.

use nix::sys::resource::{getrlimit, Resource, RLIM_INFINITY};

/// The estimated needs of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Need {
    /// File descriptors of the largest process of the run.
    pub fds: u64,
    /// Which process that is.
    pub fds_process: &'static str,
    /// Processes and threads the run adds for this user.
    pub tasks: u64,
    /// Bytes of /dev/shm the run allocates.
    pub shm_bytes: u64,
    /// Thread mode: resident bytes of the run's one process at its peak (0: not checked; in
    /// process mode each node is a process of its own, ≈ 10–20 MB whatever N).
    pub mem_bytes: u64,
}

/// The machine's limits, as read now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Soft and hard `RLIMIT_NOFILE` (None: unlimited).
    pub nofile: (Option<u64>, Option<u64>),
    /// Soft `RLIMIT_NPROC` (None: unlimited).
    pub nproc: Option<u64>,
    /// Tasks (processes and threads) this user already runs.
    pub user_tasks: u64,
    /// Free bytes of /dev/shm for an unprivileged user (None: not mounted or unreadable).
    pub shm_free: Option<u64>,
    /// Memory a new process can make resident: `MemAvailable` of /proc/meminfo, or less
    /// when this process's cgroup (v2 `memory.max`) allows less (None: unreadable).
    pub mem_available: Option<(u64, &'static str)>,
}

/// Estimates what a run of `agents` agents needs (see the module docs for the figures).
pub fn need(agents: usize, thread_mode: bool) -> Need {
    let n = agents as u64;
    let (fds, fds_process) = if thread_mode {
        (200, "the run's one process (thread mode)")
    } else {
        (100 + 15 * n / 2, "physics or the broker")
    };
    Need {
        fds,
        fds_process,
        // The nodes, the launcher and the broker's threads (the launcher's reader among them).
        tasks: n + 17,
        // Thread mode: iceoryx2's local services live on the heap; only the tick barrier
        // (8 KiB a ring) and the namespace root are in /dev/shm.
        shm_bytes: if thread_mode { (n + 1) * 8 * 1024 + 16 * 1024 } else { n * (80 * 1024 + 112 * n) },
        mem_bytes: if thread_mode { thread_mode_memory(n) } else { 0 },
    }
}

/// Thread mode's peak resident memory for `n` agents (bytes), from the peak RSS measured
/// (`/usr/bin/time -f %M`, lockstep; see the module docs): a constant, a per-agent part
/// (each agent thread's stack, ports, feeds and iceoryx2 node) and an N² part (every
/// agent's O(N) tables: its dead flags, its control connection's chunk list; no longer its
/// `bypass` scratch, sized by its sources since session 8, nor replay's spare-feed slots,
/// sized by the record since session 9):
///
/// `mem(N) = 64 MiB + 780 KiB · N + 24 B · N²`.
pub fn thread_mode_memory(n: u64) -> u64 {
    THREAD_MEM_BASE + THREAD_MEM_PER_AGENT * n + THREAD_MEM_PER_AGENT_PAIR * n * n
}

/// [`thread_mode_memory`]'s constant (bytes).
const THREAD_MEM_BASE: u64 = 64 << 20;
/// [`thread_mode_memory`]'s per-agent bytes.
const THREAD_MEM_PER_AGENT: u64 = 780 << 10;
/// [`thread_mode_memory`]'s bytes per pair of agents.
const THREAD_MEM_PER_AGENT_PAIR: u64 = 24;

fn finite(v: u64) -> Option<u64> {
    (v != RLIM_INFINITY).then_some(v)
}

/// Reads the limits of this process and the free space of /dev/shm.
pub fn read() -> Limits {
    let nofile = getrlimit(Resource::RLIMIT_NOFILE).map_or((None, None), |(s, h)| (finite(s), finite(h)));
    // The kernel does not enforce RLIMIT_NPROC for real user id 0 (setrlimit(2)).
    let root = std::fs::metadata("/proc/self").map(|m| std::os::unix::fs::MetadataExt::uid(&m) == 0).unwrap_or(false);
    let nproc = getrlimit(Resource::RLIMIT_NPROC).ok().and_then(|(s, _)| finite(s)).filter(|_| !root);
    let shm_free = nix::sys::statvfs::statvfs("/dev/shm").ok().map(|s| s.blocks_available() * s.fragment_size());
    Limits { nofile, nproc, user_tasks: user_tasks(), shm_free, mem_available: mem_available() }
}

/// `MemAvailable` (bytes), and the room this process's cgroup leaves (`memory.max` −
/// `memory.current`, cgroup v2) when that is smaller; with the name of the limit that binds.
fn mem_available() -> Option<(u64, &'static str)> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib = meminfo.lines().find_map(|l| l.strip_prefix("MemAvailable:"))?.trim().strip_suffix("kB")?;
    let avail = (kib.trim().parse::<u64>().ok()? * 1024, "MemAvailable in /proc/meminfo");
    let cgroup = std::fs::read_to_string("/proc/self/cgroup").ok().and_then(|c| {
        let path = c.lines().find_map(|l| l.strip_prefix("0::"))?.trim().to_string();
        let dir = std::path::Path::new("/sys/fs/cgroup").join(path.trim_start_matches('/'));
        let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok()?.trim().parse::<u64>().ok();
        Some(read("memory.max")?.saturating_sub(read("memory.current").unwrap_or(0)))
    });
    Some(match cgroup {
        Some(room) if room < avail.0 => (room, "the cgroup's memory.max"),
        _ => avail,
    })
}

/// Processes and threads of this process's real user (what RLIMIT_NPROC counts).
fn user_tasks() -> u64 {
    use std::os::unix::fs::MetadataExt;
    let Ok(uid) = std::fs::metadata("/proc/self").map(|m| m.uid()) else { return 0 };
    let Ok(dir) = std::fs::read_dir("/proc") else { return 0 };
    let mut n = 0;
    for e in dir.flatten() {
        let name = e.file_name();
        if !name.to_str().is_some_and(|s| s.bytes().all(|b| b.is_ascii_digit())) {
            continue;
        }
        let Ok(status) = std::fs::read_to_string(e.path().join("status")) else { continue };
        let field = |k: &str| status.lines().find_map(|l| l.strip_prefix(k)).map(str::trim);
        let mine =
            field("Uid:").and_then(|u| u.split_whitespace().next()).and_then(|u| u.parse::<u32>().ok()) == Some(uid);
        if mine {
            n += field("Threads:").and_then(|t| t.parse::<u64>().ok()).unwrap_or(1);
        }
    }
    n
}

/// Rounds up to a "nice" limit to suggest: the next power of two ≥ `v`, at least 1024.
fn suggest(v: u64) -> u64 {
    v.max(1024).next_power_of_two()
}

/// Why the run cannot start here, or None when every estimate fits.
pub fn refuse(agents: usize, thread_mode: bool, lim: &Limits) -> Option<String> {
    let need = need(agents, thread_mode);
    let mode = if thread_mode { "thread" } else { "process" };
    if let (Some(soft), hard) = lim.nofile {
        if need.fds > soft {
            let raise = suggest(need.fds);
            let how = match hard {
                Some(h) if raise > h => format!(
                    "the hard limit is {h}, so raise it first as root (/etc/security/limits.conf `nofile`, or \
                     `prlimit --nofile={raise}:{raise} --pid $$`), then `ulimit -n {raise}`"
                ),
                _ => format!("raise it with `ulimit -n {raise}` in the shell that starts mlcd"),
            };
            let alt = if thread_mode { "; or use --mode process (one process per node)" } else { "" };
            return Some(format!(
                "open-file limit too low for {agents} agents in {mode} mode: {} needs about {} file descriptors \
                 (RLIMIT_NOFILE soft limit: {soft}); {how}{alt}",
                need.fds_process, need.fds
            ));
        }
    }
    if let Some(nproc) = lim.nproc {
        let total = lim.user_tasks + need.tasks;
        if total > nproc {
            return Some(format!(
                "process limit too low for {agents} agents in {mode} mode: the run adds about {} processes and threads \
                 to the {} this user already runs, {total} in all (RLIMIT_NPROC soft limit: {nproc}); raise it with \
                 `ulimit -u {}`",
                need.tasks,
                lim.user_tasks,
                suggest(total)
            ));
        }
    }
    if let Some((avail, which)) = lim.mem_available.filter(|_| need.mem_bytes > 0) {
        if need.mem_bytes > avail {
            let mib = |b: u64| b >> 20;
            let fit = (1..=agents as u64).rev().find(|&k| thread_mode_memory(k) <= avail).unwrap_or(0);
            return Some(format!(
                "memory too small for {agents} agents in thread mode: the run's one process needs about {} MiB \
                 resident at its peak, {} MiB are available ({which}); use --mode process (one process per \
                 node), or at most about {fit} agents in thread mode, or free memory first",
                mib(need.mem_bytes),
                mib(avail),
            ));
        }
    }
    if let Some(free) = lim.shm_free {
        if need.shm_bytes > free {
            let mib = |b: u64| b.div_ceil(1 << 20);
            return Some(format!(
                "/dev/shm too small for {agents} agents: the run needs about {} MiB of shared memory, {} MiB are \
                 free; enlarge it with `sudo mount -o remount,size={}M /dev/shm`",
                mib(need.shm_bytes),
                mib(free),
                suggest(mib(need.shm_bytes) * 2)
            ));
        }
    }
    None
}

/// [`refuse`] with this machine's limits, as bad input (exit 2).
pub fn check(agents: usize, thread_mode: bool) -> Result<(), crate::error::CliError> {
    match refuse(agents, thread_mode, &read()) {
        Some(why) => Err(crate::error::CliError::bad(anyhow::anyhow!("{why}"))),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roomy() -> Limits {
        Limits {
            nofile: (Some(20_000), Some(1 << 20)),
            nproc: Some(96_352),
            user_tasks: 500,
            shm_free: Some(25 << 30),
            mem_available: Some((22 << 30, "MemAvailable in /proc/meminfo")),
        }
    }

    #[test]
    fn the_estimates_cover_what_was_measured() {
        // Largest process: 1812 fds at 250 agents (process), 16 912 (thread), 4768 at 67.
        assert!(need(250, false).fds >= 1812 && need(250, false).fds < 2200);
        // Thread mode with doorbells (session 9): 22–42 descriptors at 250, 1 000 and 5 000
        // agents, whatever N.
        assert!(need(250, true).fds >= 42 && need(5000, true).fds >= 42 && need(5000, true).fds < 1000);
        // Thread mode's peak RSS (kB, `/usr/bin/time -f %M`, sessions 8 and 9): covered, within 1.5×.
        let session_8 = [(250, 187_436u64), (1000, 742_060), (2000, 1_517_256), (5000, 4_176_956)];
        let session_9 = [(250, 186_860u64), (1000, 735_344), (2000, 1_499_900), (5000, 4_066_852)];
        for (n, kb) in session_8.into_iter().chain(session_9) {
            let m = need(n, true).mem_bytes;
            assert!(m >= kb * 1024 && m < kb * 1024 * 3 / 2, "{n} agents: {m} B estimated, {kb} kB measured");
        }
        // Segments and the namespace root (on tmpfs since issue 13): 21 624 + 4 060 KiB.
        assert!(need(250, false).shm_bytes >= (21_624 + 4_060) * 1024);
        // Process mode's largest process is the broker: 1810 at 250; physics 5038 at 1000.
        assert!(need(1000, false).fds >= 5038 && need(250, false).fds >= 1810);
    }

    #[test]
    fn each_limit_is_named_with_the_command_that_raises_it() {
        let l = roomy();
        assert_eq!(refuse(67, true, &l), None, "the paper run fits in thread mode");
        assert_eq!(refuse(1000, false, &l), None, "1000 processes fit");
        assert_eq!(refuse(5000, true, &l), None, "5 000 agents fit one process under 20 000 fds");
        assert_eq!(refuse(6000, true, &l), None, "thread mode's descriptors do not grow with N");
        let m = refuse(6000, true, &Limits { nofile: (Some(128), Some(128)), ..l })
            .expect("thread mode needs 200 descriptors");
        assert!(m.contains("RLIMIT_NOFILE") && m.contains("hard limit is 128"), "{m}");
        let low = Limits { nofile: (Some(256), Some(256)), ..l };
        let m = refuse(250, false, &low).expect("256 fds");
        assert!(m.contains("hard limit is 256") && m.contains("ulimit -n 2048"), "{m}");
        let few = Limits { nproc: Some(600), ..l };
        let m = refuse(250, false, &few).expect("nproc");
        assert!(m.contains("RLIMIT_NPROC") && m.contains("ulimit -u 1024"), "{m}");
        let m = refuse(5000, true, &Limits { mem_available: Some((2 << 30, "the cgroup's memory.max")), ..l })
            .expect("5 000 agents in one process do not fit 2 GiB");
        assert!(m.contains("memory too small") && m.contains("memory.max") && m.contains("--mode process"), "{m}");
        assert_eq!(refuse(1000, false, &Limits { mem_available: Some((2 << 30, "x")), ..l }), None, "process mode");
        let small = Limits { shm_free: Some(1 << 20), ..l };
        let m = refuse(250, false, &small).expect("shm");
        assert!(m.contains("/dev/shm") && m.contains("mount -o remount,size="), "{m}");
    }
}
