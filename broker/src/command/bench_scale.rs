//! `mlcd bench scale`: how the runtime grows with the team size (issue 13).
//!
//! For every N of `--agents` (default 100, 250, 1000, 5000) it generates a team
//! ([`mlcd_common::generate`], fan-out ≤ 8, the defaults of `mlcd generate`), writes it to
//! `DIR/gen-N.toml`, and runs this very binary as a child, one run at a time:
//!
//! 1. `mlcd sim` for `--duration` simulated seconds: wall time;
//! 2. `mlcd run` lockstep, process mode, same duration: wall time of the ticks, start-up
//!    (launch → every node ready, `runtime.startup_s`), the whole command's wall time, and
//!    whether its CSVs equal the sim's byte for byte; while it runs, the descriptors and RSS
//!    of every node process are sampled from /proc every 200 ms (the maximum per process);
//! 3. `mlcd run --clock realtime` for `--realtime-duration` s (with `--rt-priority BASE`:
//!    under SCHED_FIFO): end-to-end p50/p99 and the stale inputs at physics.
//!
//! A size that does not fit this machine's limits ([`crate::limits`]) or whose run fails is
//! a row that says why; the benchmark goes on. It prints a table and writes
//! `DIR/bench-scale.json` and the log–log figure `DIR/bench-scale.svg` (and `.png`).
//! Timing numbers are only meaningful on an otherwise idle machine: the load average at the
//! start and the end is printed and recorded.

use crate::error::{CliError, CmdResult};
use crate::exit_codes;
use crate::figures::scale::Series;
use crate::output::bench::{BenchScaleReport, Row};
use crate::output::summary::{NodeProfile, Summary};
use clap::Args;
use mlcd_common::generate::{generate, GenerateSpec};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `mlcd bench scale`.
#[derive(Debug, Args)]
pub struct BenchScaleArgs {
    /// Team sizes, comma separated.
    #[arg(long, value_name = "N,N,…", value_delimiter = ',', default_value = "100,250,1000,5000")]
    pub agents: Vec<usize>,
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

fn children_of(ppid: u32) -> Vec<u32> {
    let Ok(dir) = std::fs::read_dir("/proc") else { return Vec::new() };
    dir.flatten()
        .filter_map(|e| e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()))
        .filter(|pid| {
            std::fs::read_to_string(format!("/proc/{pid}/stat")).ok().is_some_and(|s| {
                // pid (comm) state ppid …: comm may hold spaces, so split after the last ')'.
                s.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok())
                    == Some(ppid)
            })
        })
        .collect()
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

fn spawn(args: &[String], watch: bool) -> Result<Child, CliError> {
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
    let mut seen = 0usize;
    let status = loop {
        if let Some(st) = child.try_wait().map_err(|e| CliError::failed(anyhow::anyhow!("waiting for mlcd: {e}")))? {
            break st;
        }
        if watch {
            let kids = children_of(child.id());
            let now = t0.elapsed().as_secs_f64();
            if kids.len() > 1 {
                first.get_or_insert(now);
            }
            if kids.len() > most {
                (most, most_at) = (kids.len(), now);
            }
            seen = kids.len();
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
        // pass over a thousand nodes takes long enough on its own.
        std::thread::sleep(Duration::from_millis(if seen < 300 { 20 } else { 200 }));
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
    let d = format!("{}", args.duration);
    let sc = file.display().to_string();
    let base = |out: &Path| -> Vec<String> {
        vec![
            sc.clone(),
            "--duration".into(),
            d.clone(),
            "--out".into(),
            out.display().to_string(),
            "--no-figures".into(),
            "--no-mcap".into(),
        ]
    };
    // 1. sim
    let sim_dir = dir.join("sim");
    let mut a = vec!["sim".to_string()];
    a.extend(base(&sim_dir));
    let c = spawn(&a, false)?;
    row.sim.exit = Some(c.code);
    row.sim.command_s = Some(c.seconds);
    match summary(&sim_dir) {
        Some(s) if c.code == 0 || c.code == 1 => row.sim.wall_s = Some(s.wall_s),
        _ => row.sim.skipped = Some(why(&c)),
    }
    // 2. lockstep, process mode
    let lim = crate::limits::read();
    if let Some(w) = crate::limits::refuse(n, false, &lim) {
        row.lockstep.skipped = Some(w.clone());
        row.realtime.skipped = Some(w);
        return Ok(row);
    }
    let ls_dir = dir.join("lockstep");
    let mut a = vec!["run".to_string()];
    a.extend(base(&ls_dir));
    let c = spawn(&a, true)?;
    row.lockstep.exit = Some(c.code);
    row.lockstep.command_s = Some(c.seconds);
    match summary(&ls_dir) {
        Some(s) if c.code == 0 || c.code == 1 => {
            row.lockstep.wall_s = Some(s.wall_s);
            row.startup_s = s.runtime.as_ref().and_then(|r| r.swarm()).map(|r| r.startup_s);
            row.csv_identical = Some(same_files(&sim_dir, &ls_dir));
            if let Some(r) = s.runtime.as_ref().and_then(|r| r.swarm()) {
                row.lockstep_batch = Some(r.lockstep_batch);
                let agents = AgentTicks::of(&r.profile);
                row.lockstep_wakeups_per_agent_tick = agents.per_tick(|p| p.wakeups as f64);
                row.lockstep_timer_wakeups_per_agent_tick = agents.per_tick(|p| p.timer_wakeups as f64);
                row.lockstep_agent_cpu_us_per_tick = agents.per_tick(|p| p.cpu_s * 1e6);
            }
            row.before_launch_s = c.spawn_s.map(|s| s.0);
            row.all_spawned_s = c.spawn_s.map(|s| s.1);
        }
        _ => row.lockstep.skipped = Some(why(&c)),
    }
    let agents: Vec<&(u64, u64, bool)> = c.procs.values().filter(|p| p.2).collect();
    row.fds_per_node = median(agents.iter().map(|p| p.0).collect());
    row.rss_mib_per_node = median(agents.iter().map(|p| p.1).collect()).map(|kb| kb as f64 / 1024.0);
    row.fds_max = c.procs.values().map(|p| p.0).max();
    row.rss_mib_max = c.procs.values().map(|p| p.1).max().map(|kb| kb as f64 / 1024.0);
    // 3. realtime
    if args.realtime_duration > 0.0 {
        let rt_dir = dir.join("realtime");
        let mut a = vec![
            "run".to_string(),
            sc.clone(),
            "--clock".into(),
            "realtime".into(),
            "--duration".into(),
            format!("{}", args.realtime_duration),
            "--out".into(),
            rt_dir.display().to_string(),
            "--no-figures".into(),
            "--no-mcap".into(),
        ];
        if let Some(p) = args.rt_priority {
            a.extend(["--rt-priority".to_string(), p.to_string()]);
        }
        let c = spawn(&a, false)?;
        row.realtime.exit = Some(c.code);
        row.realtime.command_s = Some(c.seconds);
        match summary(&rt_dir) {
            Some(s) if c.code == 0 || c.code == 1 => {
                row.realtime.wall_s = Some(s.wall_s);
                let e2e = s.swarm.as_ref().map(|w| &w.latency_us.end_to_end);
                row.e2e_p50_ms = e2e.and_then(|q| q.p50).map(|us| us / 1e3);
                row.e2e_p99_ms = e2e.and_then(|q| q.p99).map(|us| us / 1e3);
                row.stale_inputs = s.runtime.as_ref().and_then(|r| r.swarm()).map(|r| r.stale_inputs);
            }
            _ => row.realtime.skipped = Some(why(&c)),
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

fn print_row(r: &Row, duration_s: f64) {
    let int = |v: Option<u64>| v.map_or("—".into(), |x| x.to_string());
    println!(
        "  {:>6} {:>3} {:>9} {:>9} {:>9} {:>9} {:>5} {:>7} {:>7} {:>8} {:>8} {:>8} {:>7}",
        r.agents,
        r.layers,
        opt(r.sim.wall_s, 2),
        opt(r.lockstep.wall_s, 2),
        opt(r.lockstep.command_s, 2),
        opt(r.startup_s, 2),
        r.csv_identical.map_or("—", |b| if b { "yes" } else { "NO" }),
        int(r.fds_per_node),
        int(r.fds_max),
        opt(r.rss_mib_per_node, 1),
        opt(r.e2e_p50_ms, 1),
        opt(r.e2e_p99_ms, 1),
        int(r.stale_inputs),
    );
    if let (Some(b), Some(a), Some(st), Some(w), Some(c)) =
        (r.before_launch_s, r.all_spawned_s, r.startup_s, r.lockstep.wall_s, r.lockstep.command_s)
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
        (r.lockstep_wakeups_per_agent_tick, r.lockstep_timer_wakeups_per_agent_tick, r.lockstep_agent_cpu_us_per_tick)
    {
        println!(
            "         lockstep agents: {w:.3} wake-ups per agent tick ({t:.3} of them timers), {c:.1} µs CPU per \
             agent tick, planner batch {}",
            r.lockstep_batch.map_or("—".into(), |b| b.to_string())
        );
    }
    for (what, p) in [("sim", &r.sim), ("lockstep", &r.lockstep), ("realtime", &r.realtime)] {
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
    if !(args.duration.is_finite() && args.duration > 0.0) {
        return Err(CliError::bad(anyhow::anyhow!("--duration must be a positive number of seconds")));
    }
    if !(args.realtime_duration.is_finite() && args.realtime_duration >= 0.0) {
        return Err(CliError::bad(anyhow::anyhow!("--realtime-duration must be a number of seconds ≥ 0")));
    }
    super::create_out_dir(&args.out)?;
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let load0 = loadavg();
    println!(
        "mlcd bench scale: N = {:?}, sim and lockstep {} s simulated, realtime {} s{}; {cpus} CPUs, load average {load0:.2}",
        args.agents,
        args.duration,
        args.realtime_duration,
        args.rt_priority.map_or(String::new(), |p| format!(" under SCHED_FIFO {p} (--rt-priority)"))
    );
    println!(
        "  {:>6} {:>3} {:>9} {:>9} {:>9} {:>9} {:>5} {:>7} {:>7} {:>8} {:>8} {:>8} {:>7}",
        "N",
        "P",
        "sim s",
        "lockst s",
        "cmd s",
        "start s",
        "=sim",
        "fd/node",
        "fd max",
        "RSS MiB",
        "e2e p50",
        "p99 ms",
        "stale"
    );
    let mut rows = Vec::new();
    for &n in &args.agents {
        let r = measure(n, args)?;
        print_row(&r, args.duration);
        rows.push(r);
    }
    let load1 = loadavg();
    println!("  load average at the end: {load1:.2}");
    let report = BenchScaleReport {
        duration_s: args.duration,
        realtime_duration_s: args.realtime_duration,
        loadavg: vec![load0, load1],
        cpus,
        rows,
    };
    let text = serde_json::to_string_pretty(&report)
        .map_err(|e| CliError::failed(anyhow::anyhow!("unable to serialise bench-scale.json since {e}")))?;
    crate::output::write_atomic(&args.out, "bench-scale.json", &text).map_err(CliError::failed)?;
    let pts = |f: &dyn Fn(&Row) -> Option<f64>| -> Vec<(f64, f64)> {
        report.rows.iter().filter_map(|r| f(r).map(|v| (r.agents as f64, v))).collect()
    };
    let series = vec![
        Series { label: format!("mlcd sim wall (s, {} s simulated)", args.duration), pts: pts(&|r| r.sim.wall_s) },
        Series { label: "lockstep run wall (s)".into(), pts: pts(&|r| r.lockstep.wall_s) },
        Series { label: "start-up to first tick (s)".into(), pts: pts(&|r| r.startup_s) },
        Series { label: "realtime e2e p99 (ms)".into(), pts: pts(&|r| r.e2e_p99_ms) },
        Series { label: "descriptors per node".into(), pts: pts(&|r| r.fds_per_node.map(|v| v as f64)) },
        Series { label: "RSS per node (MiB)".into(), pts: pts(&|r| r.rss_mib_per_node) },
    ];
    let title = format!("mlcd bench scale ({cpus} CPUs, load {load0:.1}–{load1:.1})");
    let r = crate::figures::scale::render(&args.out, &title, &series).map_err(CliError::failed)?;
    println!(
        "  → {}, {}",
        args.out.join("bench-scale.json").display(),
        r.written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    );
    Ok(exit_codes::SUCCESS)
}
