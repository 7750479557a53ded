//! `mlcd bench scale`: how the runtime grows with the team size (issue 13).
//!
//! For every N of `--agents` (default 100, 250, 1000, 5000) it generates a team
//! ([`mlcd_common::generate`], fan-out ≤ 8, the defaults of `mlcd generate`), writes it to
//! `DIR/gen-N.toml`, and runs this very binary as a child, one run at a time:
//!
//! 1. `mlcd sim` for `--duration` simulated seconds: wall time;
//!
//! then for each mode of `--modes` (default `process,thread`; session 9: thread mode's rows
//! were measured by hand before), into `DIR/nN/MODE/`:
//!
//! 2. `mlcd run --mode MODE` lockstep, same duration: wall time of the ticks, start-up
//!    (launch → every node ready, `runtime.startup_s`), the whole command's wall time, and
//!    whether its CSVs equal the sim's byte for byte; while it runs, descriptors and RSS are
//!    sampled from /proc (every 20 ms, 200 ms for a large run; the maximum over time): in
//!    process mode of every node process (the median agent node and the largest process),
//!    in thread mode of the one process;
//! 3. `mlcd run --mode MODE --clock realtime` for `--realtime-duration` s (with
//!    `--rt-priority BASE`: under SCHED_FIFO): end-to-end p50/p99 and their sample count,
//!    the stale inputs at physics, the CPU per tick (Σ `runtime.profile.*.cpu_s` /
//!    `runtime.ticks_planned`) and per agent tick; in thread mode the one process's
//!    descriptors and RSS are sampled as well (not process mode's nodes: a /proc pass over
//!    a thousand of them would load the measurement).
//!
//! A size that does not fit this machine's limits in a mode ([`crate::limits::refuse`],
//! per mode: process mode's largest process needs ≈ 7.5 N descriptors, thread mode's one
//! process ≈ 3.96 N and 64 MiB + 780 KiB·N + 24 B·N² of memory) or whose run fails is a
//! row that says why; the benchmark goes on. It prints a table (a line per N and mode) and
//! writes `DIR/bench-scale.json` and the log–log figure `DIR/bench-scale.svg` (and `.png`),
//! both modes in it (process solid, thread dashed). Timing numbers are only meaningful on an
//! otherwise idle machine: the load average at the start and the end is printed and recorded.

use crate::cli::ModeArg;
use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use crate::figures::scale::Series;
use crate::output::bench::{BenchScaleReport, ModeRow, Row};
use crate::output::summary::{NodeProfile, Summary};
use clap::Args;
use mlcd_common::generate::{generate, GenerateSpec};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `mlcd bench scale`.
#[derive(Debug, Clone, Args)]
pub struct BenchScaleArgs {
    /// Team sizes, comma separated.
    #[arg(long, value_name = "N,N,…", value_delimiter = ',', default_value = "100,250,1000,5000")]
    pub agents: Vec<usize>,
    /// The modes to run each size in, comma separated, in this order (process: one process
    /// per node; thread: every node a thread of one process).
    #[arg(long, value_name = "MODE,MODE", value_enum, value_delimiter = ',', default_value = "process,thread")]
    pub modes: Vec<ModeArg>,
    /// Simulated seconds of the sim and lockstep runs.
    #[arg(long, value_name = "SECONDS", default_value_t = 20.0)]
    pub duration: f64,
    /// Simulated (= wall) seconds of the realtime run (0: skip it).
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0)]
    pub realtime_duration: f64,
    /// Run the realtime runs under SCHED_FIFO at this base priority (`mlcd run --rt-priority`;
    /// needs root or CAP_SYS_NICE). Default: the normal scheduler, as the targets ask.
    #[arg(long, value_name = "PRIORITY", value_parser = clap::value_parser!(u8).range(1..=99))]
    pub rt_priority: Option<u8>,
    /// Where to write the teams, the runs, bench-scale.json and the figure.
    #[arg(long, value_name = "DIR", default_value = "mlcd-bench-scale")]
    pub out: PathBuf,
    /// Add these sizes to the rows of DIR/bench-scale.json (a size measured again replaces
    /// its row) and draw the table and figure from them all: one size per run, e.g. one per
    /// hold of a machine lock. The durations, modes and --rt-priority must be the same.
    #[arg(long)]
    pub append: bool,
}

fn loadavg() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

/// Runs `mlcd ARGS…` (this binary) to its end; samples its children's descriptors and RSS.
struct Child {
    code: i32,
    seconds: f64,
    stderr: String,
    /// Per child pid: (max fds, max RSS kB, is an agent node).
    procs: BTreeMap<u32, (u64, u64, bool)>,
    /// Seconds from the start to the first node process seen, and to the moment the most
    /// node processes were alive (the 200 ms sampling period is the resolution).
    spawn_s: Option<(f64, f64)>,
}

/// The processes below `root` (one pass over /proc): the broker's children, and the node
/// processes its launcher forked (`launch::launcher`).
fn descendants_of(root: u32) -> Vec<u32> {
    let Ok(dir) = std::fs::read_dir("/proc") else { return Vec::new() };
    let parent: Vec<(u32, u32)> = dir
        .flatten()
        .filter_map(|e| e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()))
        .filter_map(|pid| {
            let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
            // pid (comm) state ppid …: comm may hold spaces, so split after the last ')'.
            let ppid = s.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok())?;
            Some((pid, ppid))
        })
        .collect();
    let mut out = Vec::new();
    let mut todo = vec![root];
    while let Some(p) = todo.pop() {
        let kids: Vec<u32> = parent.iter().filter(|&&(_, pp)| pp == p).map(|&(pid, _)| pid).collect();
        todo.extend(&kids);
        out.extend(kids);
    }
    out
}

fn sample(pid: u32) -> Option<(u64, u64, bool)> {
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0);
    let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    let cmd = String::from_utf8_lossy(&cmd);
    let agent = cmd.contains("\0node\0") && cmd.contains("\0agent\0");
    Some((fds, rss, agent))
}

fn spawn(args: &[String], watch: Watch) -> Result<Child, CliError> {
    let exe = std::env::current_exe()
        .map_err(|e| CliError::failed(anyhow::anyhow!("unable to find the mlcd binary itself: {e}")))?;
    let t0 = Instant::now();
    let mut child = Command::new(exe)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| CliError::failed(anyhow::anyhow!("unable to start mlcd {}: {e}", args.join(" "))))?;
    let mut procs: BTreeMap<u32, (u64, u64, bool)> = BTreeMap::new();
    let (mut first, mut most, mut most_at) = (None, 0usize, 0.0);
    // stderr is read on a thread so that a chatty child never blocks on a full pipe.
    let err = child.stderr.take();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(mut e) = err {
            let _ = std::io::Read::read_to_string(&mut e, &mut s);
        }
        s
    });
    // Whether a /proc pass is long: many node processes, or one process with many descriptors.
    let mut big = false;
    let status = loop {
        if let Some(st) = child.try_wait().map_err(|e| CliError::failed(anyhow::anyhow!("waiting for mlcd: {e}")))? {
            break st;
        }
        if watch == Watch::Itself {
            if let Some((fds, rss, _)) = sample(child.id()) {
                let e = procs.entry(child.id()).or_insert((0, 0, false));
                e.0 = e.0.max(fds);
                e.1 = e.1.max(rss);
                big = fds >= 1000;
            }
        } else if watch == Watch::Children {
            let kids = descendants_of(child.id());
            let now = t0.elapsed().as_secs_f64();
            // The sentinel and the launcher come first; a third process is a node.
            if kids.len() > 2 {
                first.get_or_insert(now);
            }
            if kids.len() > most {
                (most, most_at) = (kids.len(), now);
            }
            big = kids.len() >= 300;
            for pid in kids {
                if let Some((fds, rss, agent)) = sample(pid) {
                    let e = procs.entry(pid).or_insert((0, 0, agent));
                    e.0 = e.0.max(fds);
                    e.1 = e.1.max(rss);
                    e.2 |= agent;
                }
            }
        }
        // A short run of a small team is over in a few hundred ms: sample it often; a /proc
        // pass over a thousand nodes (or thousands of descriptors) takes long enough on its own.
        std::thread::sleep(Duration::from_millis(if big { 200 } else { 20 }));
    };
    let stderr = reader.join().unwrap_or_default();
    let spawn_s = first.map(|f| (f, most_at));
    Ok(Child { code: status.code().unwrap_or(-1), seconds: t0.elapsed().as_secs_f64(), stderr, procs, spawn_s })
}

/// The last non-empty line of a child's stderr (its error message).
fn why(c: &Child) -> String {
    let line = c.stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no message");
    format!("exit {}: {line}", c.code)
}

fn summary(dir: &Path) -> Option<Summary> {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).ok()?).ok()
}

fn median(mut v: Vec<u64>) -> Option<u64> {
    v.sort_unstable();
    v.get(v.len().checked_sub(1)? / 2).copied()
}

fn same_files(a: &Path, b: &Path) -> bool {
    ["alpha.csv", "plan.csv", "tracking.csv", "agents.csv"].iter().all(|f| {
        match (std::fs::read(a.join(f)), std::fs::read(b.join(f))) {
            (Ok(x), Ok(y)) => x == y,
            _ => false,
        }
    })
}

/// What [`spawn`] samples from /proc while the child runs.
#[derive(Clone, Copy, PartialEq)]
enum Watch {
    /// Nothing (process mode's realtime run: a /proc pass over its nodes would load it).
    Nothing,
    /// The child's children: process mode's node processes.
    Children,
    /// The child itself: thread mode's one process.
    Itself,
}

/// Whether sizes are measured in process mode, thread mode.
fn mode_name(m: ModeArg) -> &'static str {
    match m {
        ModeArg::Process => "process",
        ModeArg::Thread => "thread",
    }
}

fn measure(n: usize, args: &BenchScaleArgs) -> Result<Row, CliError> {
    let spec = GenerateSpec { agents: n, ..GenerateSpec::default() };
    let mut row = Row { agents: n, ..Row::default() };
    let g = match generate(&spec) {
        Ok(g) => g,
        Err(e) => {
            row.sim.skipped = Some(format!("cannot generate {n} agents: {e}"));
            return Ok(row);
        }
    };
    row.layers = g.layers;
    let file = args.out.join(format!("gen-{n}.toml"));
    crate::output::write_atomic(&args.out, &format!("gen-{n}.toml"), &g.text).map_err(CliError::failed)?;
    let dir = args.out.join(format!("n{n}"));
    let sc = file.display().to_string();
    // 1. sim
    let sim_dir = dir.join("sim");
    let mut a = vec!["sim".to_string()];
    a.extend(run_args(&sc, args.duration, &sim_dir));
    let c = spawn(&a, Watch::Nothing)?;
    row.sim.exit = Some(c.code);
    row.sim.command_s = Some(c.seconds);
    match summary(&sim_dir) {
        Some(s) if c.code == 0 || c.code == 1 => row.sim.wall_s = Some(s.wall_s),
        _ => row.sim.skipped = Some(why(&c)),
    }
    let lim = crate::limits::read();
    for &m in &args.modes {
        let r = measure_mode(n, m, &sc, &sim_dir, &dir.join(mode_name(m)), &lim, args)?;
        match m {
            ModeArg::Process => row.process = Some(r),
            ModeArg::Thread => row.thread = Some(r),
        }
    }
    Ok(row)
}

/// `SCENARIO --duration D --out DIR --no-figures --no-mcap`.
fn run_args(sc: &str, duration: f64, out: &Path) -> Vec<String> {
    vec![
        sc.to_string(),
        "--duration".into(),
        format!("{duration}"),
        "--out".into(),
        out.display().to_string(),
        "--no-figures".into(),
        "--no-mcap".into(),
    ]
}

/// Σ `cpu_s` of every node kind / ticks planned (s per tick).
fn cpu_s_per_tick(r: &crate::output::summary::SwarmRuntime) -> Option<f64> {
    (r.ticks_planned > 0).then(|| r.profile.values().map(|p| p.cpu_s).sum::<f64>() / r.ticks_planned as f64)
}

/// One size in one mode: the limits check, then a lockstep and a realtime `mlcd run`.
fn measure_mode(
    n: usize,
    m: ModeArg,
    sc: &str,
    sim_dir: &Path,
    dir: &Path,
    lim: &crate::limits::Limits,
    args: &BenchScaleArgs,
) -> Result<ModeRow, CliError> {
    let thread = m == ModeArg::Thread;
    let mut row = ModeRow::default();
    if let Some(w) = crate::limits::refuse(n, thread, lim) {
        row.lockstep.skipped = Some(w.clone());
        row.realtime.skipped = Some(w);
        return Ok(row);
    }
    let mode = ["--mode".to_string(), mode_name(m).to_string()];
    // 2. lockstep
    let ls_dir = dir.join("lockstep");
    let mut a = vec!["run".to_string()];
    a.extend(run_args(sc, args.duration, &ls_dir));
    a.extend(mode.iter().cloned());
    let c = spawn(&a, if thread { Watch::Itself } else { Watch::Children })?;
    row.lockstep.exit = Some(c.code);
    row.lockstep.command_s = Some(c.seconds);
    match summary(&ls_dir) {
        Some(s) if c.code == 0 || c.code == 1 => {
            row.lockstep.wall_s = Some(s.wall_s);
            row.csv_identical = Some(same_files(sim_dir, &ls_dir));
            if let Some(r) = s.runtime.as_ref().and_then(|r| r.swarm()) {
                row.startup_s = Some(r.startup_s);
                row.lockstep_batch = Some(r.lockstep_batch);
                let agents = AgentTicks::of(&r.profile);
                row.lockstep_wakeups_per_agent_tick = agents.per_tick(|p| p.wakeups as f64);
                row.lockstep_timer_wakeups_per_agent_tick = agents.per_tick(|p| p.timer_wakeups as f64);
                row.lockstep_agent_cpu_us_per_tick = agents.per_tick(|p| p.cpu_s * 1e6);
            }
            if !thread {
                row.before_launch_s = c.spawn_s.map(|s| s.0);
                row.all_spawned_s = c.spawn_s.map(|s| s.1);
            }
        }
        _ => row.lockstep.skipped = Some(why(&c)),
    }
    if !thread {
        let agents: Vec<&(u64, u64, bool)> = c.procs.values().filter(|p| p.2).collect();
        row.fds_per_node = median(agents.iter().map(|p| p.0).collect());
        row.rss_mib_per_node = median(agents.iter().map(|p| p.1).collect()).map(|kb| kb as f64 / 1024.0);
    }
    row.fds_max = c.procs.values().map(|p| p.0).max();
    row.rss_mib_max = c.procs.values().map(|p| p.1).max().map(|kb| kb as f64 / 1024.0);
    // 3. realtime
    if args.realtime_duration > 0.0 {
        let rt_dir = dir.join("realtime");
        let mut a = vec!["run".to_string()];
        a.extend(run_args(sc, args.realtime_duration, &rt_dir));
        a.extend(mode.iter().cloned());
        a.extend(["--clock".to_string(), "realtime".into()]);
        if let Some(p) = args.rt_priority {
            a.extend(["--rt-priority".to_string(), p.to_string()]);
        }
        let c = spawn(&a, if thread { Watch::Itself } else { Watch::Nothing })?;
        row.realtime.exit = Some(c.code);
        row.realtime.command_s = Some(c.seconds);
        match summary(&rt_dir) {
            Some(s) if c.code == 0 || c.code == 1 => {
                row.realtime.wall_s = Some(s.wall_s);
                let e2e = s.swarm.as_ref().map(|w| &w.latency_us.end_to_end);
                row.e2e_p50_ms = e2e.and_then(|q| q.p50).map(|us| us / 1e3);
                row.e2e_p99_ms = e2e.and_then(|q| q.p99).map(|us| us / 1e3);
                row.e2e_samples = e2e.map(|q| q.count);
                if let Some(r) = s.runtime.as_ref().and_then(|r| r.swarm()) {
                    row.stale_inputs = Some(r.stale_inputs);
                    row.realtime_startup_s = Some(r.startup_s);
                    row.realtime_cpu_ms_per_tick = cpu_s_per_tick(r).map(|s| s * 1e3);
                    row.realtime_agent_cpu_us_per_tick = AgentTicks::of(&r.profile).per_tick(|p| p.cpu_s * 1e6);
                }
            }
            _ => row.realtime.skipped = Some(why(&c)),
        }
        if thread {
            row.realtime_fds_max = c.procs.values().map(|p| p.0).max();
            row.realtime_rss_mib_max = c.procs.values().map(|p| p.1).max().map(|kb| kb as f64 / 1024.0);
        }
    }
    Ok(row)
}

/// The agent layers of a run's `runtime.profile`, for figures per agent tick over all of them.
struct AgentTicks<'a>(Vec<&'a NodeProfile>);

impl<'a> AgentTicks<'a> {
    fn of(profile: &'a BTreeMap<String, NodeProfile>) -> Self {
        Self(profile.iter().filter(|(k, _)| k.starts_with("agents_layer_")).map(|(_, p)| p).collect())
    }

    /// `Σ x(layer) / Σ nodes × ticks` (`None` without agent ticks).
    fn per_tick(&self, x: impl Fn(&NodeProfile) -> f64) -> Option<f64> {
        let ticks: f64 = self.0.iter().map(|p| (p.nodes as u64 * p.ticks) as f64).sum();
        (ticks > 0.0).then(|| self.0.iter().map(|p| x(p)).sum::<f64>() / ticks)
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("—".into(), |x| format!("{x:.digits$}"))
}

const HEADER: [&str; 17] = [
    "N", "P", "mode", "sim s", "lockst s", "cmd s", "start s", "=sim", "fd/node", "fd max", "RSS/node", "RSS max",
    "rt start", "e2e p50", "p99 ms", "stale", "CPU/tick",
];

fn print_cells(c: &[String]) {
    println!(
        "  {:>6} {:>2} {:>7} {:>7} {:>8} {:>7} {:>7} {:>4} {:>7} {:>6} {:>8} {:>7} {:>8} {:>7} {:>7} {:>7} {:>8}",
        c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11], c[12], c[13], c[14], c[15], c[16]
    );
}

fn print_row(r: &Row, duration_s: f64) {
    let int = |v: Option<u64>| v.map_or("—".into(), |x| x.to_string());
    let modes = [("process", &r.process), ("thread", &r.thread)];
    let mut first = true;
    for (name, m) in modes.iter().filter_map(|(n, m)| m.as_ref().map(|m| (*n, m))) {
        print_cells(&[
            r.agents.to_string(),
            r.layers.to_string(),
            name.to_string(),
            if first { opt(r.sim.wall_s, 2) } else { "″".into() },
            opt(m.lockstep.wall_s, 2),
            opt(m.lockstep.command_s, 2),
            opt(m.startup_s, 2),
            m.csv_identical.map_or("—", |b| if b { "yes" } else { "NO" }).into(),
            int(m.fds_per_node),
            int(m.fds_max),
            opt(m.rss_mib_per_node, 1),
            opt(m.rss_mib_max, 1),
            opt(m.realtime_startup_s, 2),
            opt(m.e2e_p50_ms, 1),
            opt(m.e2e_p99_ms, 1),
            int(m.stale_inputs),
            opt(m.realtime_cpu_ms_per_tick, 1),
        ]);
        first = false;
        print_details(m, duration_s);
    }
    if first {
        println!("  {:>6} {:>2} (no run)", r.agents, r.layers);
    }
    if let Some(s) = &r.sim.skipped {
        println!("         sim: {s}");
    }
}

fn print_details(m: &ModeRow, duration_s: f64) {
    if let (Some(b), Some(a), Some(st), Some(w), Some(c)) =
        (m.before_launch_s, m.all_spawned_s, m.startup_s, m.lockstep.wall_s, m.lockstep.command_s)
    {
        println!(
            "         lockstep command {c:.2} s = set-up before launch ≈ {b:.2} s, spawn → all alive ≈ {:.2} s, \
             launch → all ready {st:.2} s, ticks {w:.2} s ({:.3} s per simulated s), teardown and outputs ≈ {:.2} s",
            (a - b).max(0.0),
            w / duration_s,
            (c - b - st - w).max(0.0)
        );
    }
    if let (Some(w), Some(t), Some(c)) =
        (m.lockstep_wakeups_per_agent_tick, m.lockstep_timer_wakeups_per_agent_tick, m.lockstep_agent_cpu_us_per_tick)
    {
        println!(
            "         lockstep agents: {w:.3} wake-ups per agent tick ({t:.3} of them timers), {c:.1} µs CPU per \
             agent tick, planner batch {}",
            m.lockstep_batch.map_or("—".into(), |b| b.to_string())
        );
    }
    if let (Some(c), Some(a)) = (m.realtime_cpu_ms_per_tick, m.realtime_agent_cpu_us_per_tick) {
        println!(
            "         realtime: {c:.1} ms CPU per tick (all nodes), {a:.1} µs per agent tick, {} end-to-end samples{}",
            m.e2e_samples.map_or("—".into(), |n| n.to_string()),
            match (m.realtime_fds_max, m.realtime_rss_mib_max) {
                (Some(f), Some(r)) => format!(", the process at most {f} descriptors and {r:.1} MiB"),
                _ => String::new(),
            }
        );
    }
    for (what, p) in [("lockstep", &m.lockstep), ("realtime", &m.realtime)] {
        if let Some(s) = &p.skipped {
            println!("         {what}: {s}");
        }
    }
}

/// Runs `mlcd bench scale`.
pub fn run(args: &BenchScaleArgs) -> CmdResult {
    if args.agents.is_empty() || args.agents.iter().any(|&n| n < 7) {
        return Err(CliError::bad(anyhow::anyhow!("--agents: every size must be at least 7, got {:?}", args.agents)));
    }
    if args.modes.is_empty() {
        return Err(CliError::bad(anyhow::anyhow!("--modes: name at least one of process, thread")));
    }
    if !(args.duration.is_finite() && args.duration > 0.0) {
        return Err(CliError::bad(anyhow::anyhow!("--duration must be a positive number of seconds")));
    }
    if !(args.realtime_duration.is_finite() && args.realtime_duration >= 0.0) {
        return Err(CliError::bad(anyhow::anyhow!("--realtime-duration must be a number of seconds ≥ 0")));
    }
    let mut modes = Vec::new();
    for &m in &args.modes {
        if !modes.contains(&m) {
            modes.push(m);
        }
    }
    let args = &BenchScaleArgs { modes, ..args.clone() };
    super::create_out_dir(&args.out)?;
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let load0 = loadavg();
    let names: Vec<String> = args.modes.iter().map(|&m| mode_name(m).to_string()).collect();
    println!(
        "mlcd bench scale: N = {:?}, modes {}, sim and lockstep {} s simulated, realtime {} s{}; {cpus} CPUs, load average {load0:.2}",
        args.agents,
        names.join(", "),
        args.duration,
        args.realtime_duration,
        args.rt_priority.map_or(String::new(), |p| format!(" under SCHED_FIFO {p} (--rt-priority)"))
    );
    print_cells(&HEADER.map(String::from));
    let mut rows = if args.append { earlier_rows(args, &names)? } else { Vec::new() };
    for &n in &args.agents {
        let l0 = loadavg();
        let mut r = measure(n, args)?;
        r.loadavg = vec![l0, loadavg()];
        print_row(&r, args.duration);
        rows.retain(|o| o.agents != n);
        rows.push(r);
    }
    rows.sort_by_key(|r| r.agents);
    if args.append && rows.len() > args.agents.len() {
        println!("  every row of {} now:", args.out.join("bench-scale.json").display());
        print_cells(&HEADER.map(String::from));
        for r in &rows {
            print_row(r, args.duration);
        }
    }
    let load1 = loadavg();
    println!(
        "  (RSS in MiB; thread mode: fd max and RSS max are its one process; CPU/tick: realtime, ms of CPU per tick over every node)"
    );
    println!("  load average at the end: {load1:.2}");
    let report = BenchScaleReport {
        duration_s: args.duration,
        realtime_duration_s: args.realtime_duration,
        modes: names,
        rt_priority: args.rt_priority,
        loadavg: vec![load0, load1],
        cpus,
        rows,
    };
    let text = serde_json::to_string_pretty(&report)
        .map_err(|e| CliError::failed(anyhow::anyhow!("unable to serialise bench-scale.json since {e}")))?;
    crate::output::write_atomic(&args.out, "bench-scale.json", &text).map_err(CliError::failed)?;
    let loads: Vec<f64> =
        report.rows.iter().flat_map(|r| r.loadavg.iter().copied()).filter(|l| l.is_finite()).collect();
    let (lo, hi) = loads.iter().fold((load0.min(load1), load0.max(load1)), |(a, b), &l| (a.min(l), b.max(l)));
    let title = format!("mlcd bench scale ({cpus} CPUs, load {lo:.1}–{hi:.1})");
    let r = crate::figures::scale::render(&args.out, &title, &series(&report)).map_err(CliError::failed)?;
    println!(
        "  → {}, {}",
        args.out.join("bench-scale.json").display(),
        r.written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    );
    Ok(exit_codes::SUCCESS)
}

/// `--append`: the rows of `DIR/bench-scale.json`, if any, after checking that they were
/// measured as this run measures (exit 2 naming the file and the flag otherwise).
fn earlier_rows(args: &BenchScaleArgs, modes: &[String]) -> Result<Vec<Row>, CliError> {
    let path = args.out.join("bench-scale.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(CliError::bad(anyhow::anyhow!("--append: unable to read {}: {e}", path.display()))),
    };
    let old: BenchScaleReport = serde_json::from_str(&text)
        .map_err(|e| CliError::bad(anyhow::anyhow!("--append: {} is not a bench-scale.json: {e}", path.display())))?;
    let differs = |what: &str, was: String, now: String| {
        CliError::bad(anyhow::anyhow!(
            "--append: {} was measured with {what} {was}, this run with {now}; use the same flags or another --out",
            path.display()
        ))
    };
    if old.duration_s != args.duration {
        return Err(differs("--duration", old.duration_s.to_string(), args.duration.to_string()));
    }
    if old.realtime_duration_s != args.realtime_duration {
        return Err(differs(
            "--realtime-duration",
            old.realtime_duration_s.to_string(),
            args.realtime_duration.to_string(),
        ));
    }
    if old.modes != modes {
        return Err(differs("--modes", old.modes.join(","), modes.join(",")));
    }
    if old.rt_priority != args.rt_priority {
        let p = |v: Option<u8>| v.map_or("none".to_string(), |p| p.to_string());
        return Err(differs("--rt-priority", p(old.rt_priority), p(args.rt_priority)));
    }
    Ok(old.rows)
}

/// The figure's curves: per quantity one colour, process mode solid, thread mode dashed.
fn series(report: &BenchScaleReport) -> Vec<Series> {
    let pts = |f: &dyn Fn(&Row) -> Option<f64>| -> Vec<(f64, f64)> {
        report.rows.iter().filter_map(|r| f(r).map(|v| (r.agents as f64, v))).collect()
    };
    let mut out = vec![Series {
        label: format!("mlcd sim wall (s, {} s simulated)", report.duration_s),
        pts: pts(&|r| r.sim.wall_s),
        colour: 0,
        dashed: false,
    }];
    type Of = fn(&ModeRow) -> Option<f64>;
    let quantities: [(&str, Of); 8] = [
        ("lockstep run wall (s)", |m| m.lockstep.wall_s),
        ("start-up to first tick (s)", |m| m.startup_s),
        ("realtime e2e p99 (ms)", |m| m.e2e_p99_ms),
        ("descriptors, largest process", |m| m.fds_max.map(|v| v as f64)),
        ("RSS, largest process (MiB)", |m| m.rss_mib_max),
        ("realtime CPU per tick (ms)", |m| m.realtime_cpu_ms_per_tick),
        // Process mode only (thread mode's nodes have no process of their own).
        ("descriptors per agent node", |m| m.fds_per_node.map(|v| v as f64)),
        ("RSS per agent node (MiB)", |m| m.rss_mib_per_node),
    ];
    for (k, (label, of)) in quantities.iter().enumerate() {
        for (mode, thread) in [("process", false), ("thread", true)] {
            let p = pts(&|r| (if thread { r.thread.as_ref() } else { r.process.as_ref() }).and_then(of));
            if !p.is_empty() {
                out.push(Series { label: format!("{label}, {mode}"), pts: p, colour: k + 1, dashed: thread });
            }
        }
    }
    out
}
