//! Thread mode on iceoryx2's process-local services (issue 13): the shipped 1 000-agent team
//! (`scenarios/gen1000.toml`) flown in thread mode, lockstep, for a few seconds — one process,
//! 1 002 node threads — equals `mlcd sim` byte for byte, and the process's descriptor count,
//! sampled from `/proc/PID/fd` while it runs, stays below 4 per agent plus a constant
//! (was ≈ 68 per agent on inter-process services), and its peak resident memory, sampled from
//! `/proc/PID/status`, stays below 1.5 MB an agent (888 MB measured; 2 474 MB before the
//! formation, topology and scratch tables became one per process, issue 13 session 7).
//! Nothing of the run is left in /dev/shm. A realtime thread-mode run holds no descriptor per
//! node for its choice log.
//!
//! Session 9 (issue 13, threadbell): the agents' and physics' wake-ups are in-process doorbells
//! (`mlcd_agents::bell`), not iceoryx2's socketpair events, so the process's descriptors no
//! longer grow with the team: below [`CONSTANT`] at 250 and 1 000 agents alike (≈ 3.7 an agent
//! before). A realtime run's agents and physics are woken through them (the summary's
//! `doorbell_rings`).

use mlcd_tests::swarm::{self, entries, shm_files};
use mlcd_tests::{assert_same_csvs, code, tempdir};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const GUARD: Duration = Duration::from_secs(300);

/// Descriptors of a thread-mode run whatever its size (session 9: none per agent): the
/// broker's outputs, its WaitSet and listener, the planner's; 23 measured at 250 agents.
const CONSTANT: usize = 60;

/// Peak resident memory allowed per agent (kB): 888 kB measured at 1 000 agents, 2 474 kB
/// with every agent thread deriving its own formation and topology (session 6).
const RSS_KB_PER_AGENT: u64 = 1_500;

/// `VmRSS` of process `pid` in kB (0 once it is gone).
fn rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

/// Waits for the run, sampling its descriptors and resident memory every 50 ms; asserts it
/// succeeded and returns (peak descriptors, peak kB).
fn sampled(mut child: std::process::Child) -> (usize, u64) {
    let fd_dir = PathBuf::from(format!("/proc/{}/fd", child.id()));
    let (mut peak, mut peak_rss, t0) = (0usize, 0u64, Instant::now());
    let status = loop {
        if let Some(st) = child.try_wait().expect("wait for mlcd run") {
            break st;
        }
        assert!(t0.elapsed() < GUARD, "deadlock guard: the run did not end");
        peak = peak.max(std::fs::read_dir(&fd_dir).map(|d| d.count()).unwrap_or(0));
        peak_rss = peak_rss.max(rss_kb(child.id()));
        std::thread::sleep(Duration::from_millis(50));
    };
    let out = child.wait_with_output().expect("output");
    assert!(status.success(), "mlcd run --mode thread failed:\n{}", String::from_utf8_lossy(&out.stderr));
    (peak, peak_rss)
}

fn outputs<'a>(mut cmd: Vec<&'a str>, out: &'a str) -> Vec<&'a str> {
    cmd.extend_from_slice(&["--duration", "3", "--log-hz", "10", "--out", out, "--no-figures", "--no-mcap"]);
    cmd
}

#[test]
fn a_1000_agent_thread_run_equals_sim_with_no_descriptor_and_1_5_mb_an_agent() {
    let sc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/gen1000.toml");
    let sc = sc.to_str().unwrap();
    let (ipc, dir) = (tempdir(), tempdir());
    let (run_out, sim_out) = (dir.path().join("run"), dir.path().join("sim"));
    let o = mlcd_tests::run(&outputs(vec!["sim", sc], sim_out.to_str().unwrap()));
    assert_eq!(code(&o), 0, "{}", mlcd_tests::stderr(&o));

    let child = swarm::spawn(ipc.path(), &outputs(vec!["run", sc, "--mode", "thread"], run_out.to_str().unwrap()));
    let (peak, peak_rss) = sampled(child);
    let agents = 1000;
    assert!(peak > 0, "sampled while the nodes ran ({peak} descriptors)");
    assert!(peak < CONSTANT, "{peak} descriptors for {agents} agents: {CONSTANT} at most, none an agent");
    assert!(peak_rss > 100_000, "sampled while the nodes ran ({peak_rss} kB)");
    assert!(
        peak_rss < RSS_KB_PER_AGENT * agents as u64,
        "{peak_rss} kB resident for {agents} agents: {RSS_KB_PER_AGENT} kB an agent at most"
    );

    assert_same_csvs(&sim_out, &run_out, "the thread-mode run, the reference mlcd sim");
    let id = swarm::run_id(&run_out);
    assert_eq!(entries(ipc.path()), Vec::<String>::new(), "namespace files left");
    assert_eq!(shm_files(&id), Vec::<PathBuf>::new(), "shared memory of run {id} left in /dev/shm");
}

/// Starts `scenarios/gen250.toml` in thread mode, realtime, into `out`, with its namespace
/// under `ipc`.
fn spawn_realtime_gen250(ipc: &Path, out: &Path) -> std::process::Child {
    let sc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/gen250.toml");
    swarm::spawn(
        ipc,
        &outputs(vec!["run", sc.to_str().unwrap(), "--mode", "thread", "--clock", "realtime"], out.to_str().unwrap()),
    )
}

/// Realtime thread mode: every node writes its choice log (issue 14.4) through a mapping and
/// holds no descriptor for it while it runs, so a realtime team needs no more descriptors
/// than a lockstep one (before: one more per node, ≈ 4.7 an agent, and a 5 000-agent realtime
/// run reached this machine's 20 000). `replay.rs` replays such logs byte for byte.
#[test]
fn a_realtime_thread_run_holds_no_descriptor_per_choice_log() {
    let (ipc, dir) = (tempdir(), tempdir());
    let out = dir.path().join("run");
    let child = spawn_realtime_gen250(ipc.path(), &out);
    let (peak, _) = sampled(child);
    let agents = 250;
    let logs = std::fs::read_dir(out.join("replay"))
        .map(|d| d.flatten().filter(|e| e.file_name().to_string_lossy().ends_with(".0.bin")).count())
        .unwrap_or(0);
    assert!(logs >= agents + 2, "a choice log per node: {logs}");
    assert!(peak > 0, "sampled while the nodes ran ({peak} descriptors)");
    assert!(peak < CONSTANT, "{peak} descriptors for {agents} realtime agents: {CONSTANT} at most, none an agent");
    let id = swarm::run_id(&out);
    assert_eq!(entries(ipc.path()), Vec::<String>::new(), "namespace files left");
    assert_eq!(shm_files(&id), Vec::<PathBuf>::new(), "shared memory of run {id} left in /dev/shm");
}

/// Session 9: a realtime thread-mode run wakes its agents and physics through their doorbells
/// (`mlcd_agents::bell`): every agent layer's wake-ups that published something found a ring
/// (`doorbell_rings` ≥ wake-ups − idle ones, none stale), physics found one for every tick,
/// the agents parked between ticks (they sleep, not spin), received control only on its
/// rings and timeouts (session 10), and end-to-end latency was sampled on (nearly) every
/// tick of a run that keeps up.
#[test]
fn a_realtime_thread_run_wakes_its_agents_and_physics_through_their_doorbells() {
    let (ipc, dir) = (tempdir(), tempdir());
    let out = dir.path().join("run");
    let child = spawn_realtime_gen250(ipc.path(), &out);
    let _ = sampled(child);
    let s = mlcd_tests::json(&out, "summary.json");
    let profile = s["runtime"]["profile"].as_object().expect("runtime.profile");
    let n = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap_or_else(|| panic!("{k} missing in {v}"));
    let mut layers = 0;
    for (k, p) in profile.iter().filter(|(k, _)| k.starts_with("agents_layer_")) {
        layers += 1;
        let (rings, parks) = (n(p, "doorbell_rings"), n(p, "doorbell_parks"));
        let productive = n(p, "wakeups") - n(p, "idle_wakeups");
        assert_eq!(n(p, "stale"), 0, "{k}: no input deadline passed: {p}");
        assert!(productive > 0 && rings >= productive, "{k}: every publishing wake-up found a ring: {p}");
        assert!(parks >= n(p, "nodes") * 10, "{k}: the agents parked between ticks: {p}");
        // Session 10: control is received only on a CONTROL ring (start, stop) or a wait
        // that timed out (an idle wake-up), not on every input wake-up.
        let polls = n(p, "control_polls");
        assert!(polls >= 2 * n(p, "nodes"), "{k}: start and stop received by every agent: {p}");
        assert!(
            polls <= n(p, "idle_wakeups") + 3 * n(p, "nodes") && polls < n(p, "wakeups") / 2,
            "{k}: control polled on input wake-ups: {p}"
        );
    }
    assert!(layers >= 3, "agent layers in the profile: {layers}");
    let ticks = s["ticks"].as_u64().expect("ticks");
    let phys = &profile["physics"];
    assert!(n(phys, "doorbell_rings") >= ticks - 1, "physics woken by its doorbell every tick: {phys}");
    assert!(profile["planner"].get("doorbell_rings").is_none(), "the planner stays on its iceoryx2 event");
    let e2e = n(&s["latency_us"]["end_to_end"], "count");
    assert!(e2e + 2 >= ticks, "end-to-end sampled on {e2e} of {ticks} ticks");
}

/// `mlcd_agents::affinity::ENV`.
const AFFINITY: &str = "MLCD_THREAD_AFFINITY";

/// The CPUs this process may run on, from `/proc/self/status`'s `Cpus_allowed_list`
/// (`0-1`, `0,2-3`); what `mlcd run`, started from here, inherits.
fn allowed_cpus() -> Vec<usize> {
    let status = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    let list = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).expect("Cpus_allowed_list");
    let mut cpus = Vec::new();
    for part in list.trim().split(',').filter(|p| !p.is_empty()) {
        let (a, b) = part.split_once('-').unwrap_or((part, part));
        let (a, b): (usize, usize) = (a.parse().expect("a CPU index"), b.parse().expect("a CPU index"));
        cpus.extend(a..=b);
    }
    cpus
}

/// Opt-in affinity (`MLCD_THREAD_AFFINITY=sectors`, issue 13 session 10): every agent thread
/// pins itself to one CPU of its sector, the summary says how many ran on which CPU
/// (`runtime.profile.agents_layer_*.cpu_pinned`), and the pinning changes where threads run,
/// never what they compute: the CSVs equal the unpinned run's byte for byte. Unset, no agent
/// is pinned and the field is absent.
#[test]
fn pinned_by_sector_the_summary_counts_every_agent_per_cpu_and_the_csvs_do_not_change() {
    let sc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/gen250.toml");
    let sc = sc.to_str().unwrap();
    let (ipc, dir) = (tempdir(), tempdir());
    let run = |name: &str, pinned: bool| -> (PathBuf, serde_json::Value) {
        let out = dir.path().join(name);
        let mut c = swarm::command(ipc.path(), &outputs(vec!["run", sc, "--mode", "thread"], out.to_str().unwrap()));
        c.env_remove(AFFINITY);
        if pinned {
            c.env(AFFINITY, "sectors");
        }
        let o = c.output().expect("run mlcd");
        assert_eq!(code(&o), 0, "{name}: {}", mlcd_tests::stderr(&o));
        let s = mlcd_tests::json(&out, "summary.json");
        (out, s)
    };
    let (free_out, free) = run("free", false);
    let (pinned_out, pinned) = run("pinned", true);
    assert_same_csvs(&free_out, &pinned_out, "the pinned run, the unpinned one");
    let layers = |s: &serde_json::Value| -> Vec<serde_json::Value> {
        let p = s["runtime"]["profile"].as_object().expect("runtime.profile");
        p.iter().filter(|(k, _)| k.starts_with("agents_layer_")).map(|(_, v)| v.clone()).collect()
    };
    for l in layers(&free) {
        assert!(l.get("cpu_pinned").is_none(), "unset, an agent was pinned: {l}");
    }
    let cpus = allowed_cpus();
    let mut per_cpu = std::collections::BTreeMap::<String, u64>::new();
    for l in layers(&pinned) {
        if cpus.len() < 2 {
            assert!(l.get("cpu_pinned").is_none(), "one allowed CPU: nothing to pin to: {l}");
            continue;
        }
        let m = l["cpu_pinned"].as_object().unwrap_or_else(|| panic!("cpu_pinned missing: {l}"));
        let sum: u64 = m.values().filter_map(serde_json::Value::as_u64).sum();
        assert_eq!(Some(sum), l["nodes"].as_u64(), "every agent of the layer pinned: {l}");
        for (cpu, n) in m {
            assert!(cpus.iter().any(|c| c.to_string() == *cpu), "pinned to CPU {cpu}, not allowed ({cpus:?})");
            *per_cpu.entry(cpu.clone()).or_default() += n.as_u64().unwrap_or(0);
        }
    }
    if cpus.len() >= 2 {
        assert_eq!(per_cpu.values().sum::<u64>(), 250, "{per_cpu:?}");
        assert!(per_cpu.len() >= 2, "the sectors spread the team over the CPUs: {per_cpu:?}");
    }
    assert_eq!(entries(ipc.path()), Vec::<String>::new(), "namespace files left");
}
