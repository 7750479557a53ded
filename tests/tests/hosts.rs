//! The swarm across hosts over zenoh (issue 15), plain variant: every `mlcd host` daemon runs
//! on 127.0.0.1 with a free port, each with its own iceoryx2 base directory; only zenoh
//! carries samples between the broker and the hosts. (The separate-hosts variant, network
//! namespaces with private /dev/shm, is tests/tests/netns.rs.) Needs nothing special.

use mlcd_tests::daemons::{free_port, hosts_file, Host};
use mlcd_tests::swarm::{alive, assert_no_orphans, entries, shm_files, wait_until};
use mlcd_tests::{assert_same_csvs, code, json, mlcd, run, stderr, tempdir};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `mlcd run --hosts FILE ARGS…` under a deadlock guard, namespaces under `ipc`.
fn run_hosts(ipc: &Path, out: &Path, hosts: &Path, args: &[&str]) -> std::process::Output {
    let mut c = Command::new(mlcd());
    c.args(["run", "--hosts", hosts.to_str().unwrap(), "--no-figures", "--out", out.to_str().unwrap()])
        .args(args)
        .env("MLCD_IPC_DIR", ipc)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = c.spawn().expect("start mlcd run");
    let t0 = Instant::now();
    while child.try_wait().expect("waitable").is_none() {
        if t0.elapsed() > Duration::from_secs(300) {
            let _ = child.kill();
            panic!("deadlock guard: mlcd run --hosts did not end within 300 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("output")
}

/// Lockstep across the hosts equals `mlcd sim` byte for byte; every host cleaned up.
fn lockstep_equals_sim(scenario: Option<&str>, placement: &str, names: &[&str], duration: &str) {
    let hosts: Vec<Host> = names.iter().map(|n| Host::start(n, &[])).collect();
    let refs: Vec<&Host> = hosts.iter().collect();
    let (sim, out, ipc, dir) = (tempdir(), tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), placement, &refs);
    let mut sim_args = vec!["sim", "--duration", duration, "--no-figures", "--out", sim.path().to_str().unwrap()];
    let mut args = vec!["--duration", duration];
    if let Some(s) = scenario {
        sim_args.insert(1, s);
        args.insert(0, s);
    }
    let o = run(&sim_args);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let o = run_hosts(ipc.path(), out.path(), &hf, &args);
    assert_eq!(code(&o), 0, "mlcd run --hosts failed: {}", stderr(&o));
    assert_same_csvs(
        sim.path(),
        out.path(),
        &format!("the run across {names:?} ({placement}), the reference mlcd sim"),
    );
    let s = json(out.path(), "summary.json");
    assert_eq!(s["runtime"]["complete"], true);
    let h = &s["runtime"]["hosts"];
    assert_eq!(h["placement"], placement);
    assert_eq!(h["hosts"].as_array().map(Vec::len), Some(names.len()));
    let all_nodes: usize = h["hosts"].as_array().unwrap().iter().map(|x| x["nodes"].as_array().unwrap().len()).sum();
    assert_eq!(all_nodes, s["agents"].as_u64().unwrap() as usize + 2, "every node ran on exactly one host");
    assert!(h["crossing_edges"].as_u64().unwrap() > 0);
    // runtime.hosts is typed: the summary validates against `mlcd schema summary`, and a
    // host entry with a field of the wrong type does not.
    let o = run(&["schema", "summary"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let schema: serde_json::Value = serde_json::from_str(&mlcd_tests::stdout(&o)).expect("a JSON Schema");
    let v = jsonschema::validator_for(&schema).expect("a valid JSON Schema");
    let errors: Vec<String> = v.iter_errors(&s).map(|e| e.to_string()).collect();
    assert!(errors.is_empty(), "summary.json does not validate: {errors:?}");
    let mut broken = s.clone();
    broken["runtime"]["hosts"]["hosts"][0]["nodes"] = serde_json::json!(7);
    assert!(v.iter_errors(&broken).next().is_some(), "the schema does not type runtime.hosts");
    // The nodes' profiles came back from the hosts.
    for node in ["physics", "planner", "agents_layer_1"] {
        assert!(s["runtime"]["profile"][node].is_object(), "no profile of {node} came back");
    }
    // Nothing left: the broker's namespace, every host's namespace, /dev/shm, processes.
    let run_id = s["runtime"]["run_id"].as_str().unwrap().to_string();
    assert_eq!(entries(ipc.path()), Vec::<String>::new(), "broker namespace files left");
    for host in &hosts {
        wait_until(Duration::from_secs(20), "the host's cleanup", || entries(host.ipc.path()).is_empty());
        assert!(alive(host.pid()), "the daemon {} outlives the run", host.name);
    }
    assert_eq!(shm_files(&run_id), Vec::<PathBuf>::new(), "shared memory left");
    for k in 1..=names.len() {
        assert_eq!(shm_files(&format!("{run_id}s{k}")), Vec::<PathBuf>::new(), "host {k}'s shared memory left");
    }
    assert_no_orphans(&run_id);
}

#[test]
fn lockstep_across_two_hosts_by_layer_equals_the_reference_simulation() {
    lockstep_equals_sim(None, "layer", &["a", "b"], "2");
}

#[test]
fn lockstep_across_three_hosts_auto_equals_the_reference_simulation() {
    let hex13 = concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/hex13.toml");
    lockstep_equals_sim(Some(hex13), "auto", &["a", "b", "c"], "3");
}

#[test]
fn a_host_of_another_protocol_is_refused_with_exit_2_naming_it_and_both_versions() {
    let a = Host::start("a", &[]);
    // A daemon of the previous protocol (1: no `Died` reports, no fault commands).
    let b = Host::start("b", &[("MLCD_HOST_PROTOCOL", "1")]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "auto", &[&a, &b]);
    let o = run_hosts(ipc.path(), out.path(), &hf, &["--duration", "1"]);
    let e = stderr(&o);
    assert_eq!(code(&o), 2, "{e}");
    assert!(
        e.contains("hosts.toml: hosts[1]: host `b`")
            && e.contains("(protocol 1), this broker")
            && e.contains("(protocol 2)"),
        "{e}"
    );
    // Nothing was started anywhere.
    for h in [&a, &b] {
        assert_eq!(entries(h.ipc.path()), Vec::<String>::new());
    }
}

#[test]
fn an_unreachable_host_and_a_bad_hosts_file_are_bad_input() {
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let p = dir.path().join("hosts.toml");
    // Nobody listens on this port.
    std::fs::write(&p, format!("[[hosts]]\nname = \"a\"\nendpoint = \"tcp/127.0.0.1:{}\"\n", free_port())).unwrap();
    let o = run_hosts(ipc.path(), out.path(), &p, &["--duration", "1"]);
    let e = stderr(&o);
    assert_eq!(code(&o), 2, "{e}");
    assert!(e.contains("hosts.toml: hosts[0]: host `a`") && e.contains("did not answer"), "{e}");
    std::fs::write(
        &p,
        "placement = \"auto\"\n[[hosts]]\nname = \"a\"\nendpoint = \"tcp/127.0.0.1:1\"\n[placement.ranges]\n",
    )
    .unwrap();
    let o = run_hosts(ipc.path(), out.path(), &p, &["--duration", "1"]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("hosts.toml"), "{}", stderr(&o));
}

// A killed host daemon and a remote agent's death are faults under the run's policy now
// (issue 15, liveness across hosts): tests/tests/hosts_faults.rs.

/// The JSON Schema `mlcd schema NAME` prints, as a validator.
fn validator(name: &str) -> jsonschema::Validator {
    let o = run(&["schema", name]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let schema: serde_json::Value = serde_json::from_str(&mlcd_tests::stdout(&o)).expect("a JSON Schema");
    jsonschema::validator_for(&schema).expect("a valid JSON Schema")
}

fn p50(v: &serde_json::Value) -> f64 {
    v["p50"].as_f64().unwrap_or_else(|| panic!("no p50 in {v}"))
}

#[test]
fn realtime_across_two_hosts_with_the_probe_completes_and_records_stale_inputs_and_hops_by_host() {
    let a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "auto", &[&a, &b]);
    let o = run_hosts(ipc.path(), out.path(), &hf, &["--clock", "realtime", "--duration", "10", "--probe"]);
    assert_eq!(code(&o), 0, "a realtime run across two hosts failed: {}", stderr(&o));
    let s = json(out.path(), "summary.json");
    let r = &s["runtime"];
    assert_eq!(r["complete"], true, "{r}");
    assert_eq!(s["clock"], "realtime");
    assert_eq!(s["ticks"], r["ticks_planned"]);
    assert!(r["stale_inputs"].as_u64().is_some(), "stale inputs not recorded: {r}");
    let lat = &s["latency_us"];
    // Every tick's hops are split by host: cross + local = all hops of the run.
    let all: u64 = lat["hop"].as_object().expect("hops per layer").values().map(|h| h["count"].as_u64().unwrap()).sum();
    let (cross, local) = (&lat["cross_host_hop"], &lat["local_hop"]);
    let (nc, nl) = (cross["count"].as_u64().unwrap_or(0), local["count"].as_u64().unwrap_or(0));
    assert!(nc > 0 && nl > 0, "hops across and within hosts: {lat}");
    assert_eq!(nc + nl, all, "the split hops do not add up to the run's hops: {lat}");
    assert!(p50(cross) > 0.0 && p50(local) > 0.0 && p50(&lat["end_to_end"]) > 0.0);
    // The probe ran on the planner's host (a) and its raw iceoryx2 hop came back.
    assert!(lat["raw_hop"]["count"].as_u64().is_some_and(|n| n > 0), "no probe hop: {lat}");
    let nodes = &r["hosts"]["hosts"][0]["nodes"];
    assert!(nodes.as_array().unwrap().iter().any(|n| n == "probe"), "the probe is not on the planner's host: {nodes}");
    let errors: Vec<String> = validator("summary").iter_errors(&s).map(|e| e.to_string()).collect();
    assert!(errors.is_empty(), "summary.json does not validate: {errors:?}");
    let run_id = r["run_id"].as_str().unwrap().to_string();
    for h in [&a, &b] {
        wait_until(Duration::from_secs(20), "the host's cleanup", || entries(h.ipc.path()).is_empty());
    }
    for k in 1..=2 {
        assert_eq!(shm_files(&format!("{run_id}s{k}")), Vec::<PathBuf>::new());
    }
    assert_no_orphans(&run_id);
}

#[test]
fn bench_latency_hosts_reports_the_cross_host_hop_the_local_hop_and_the_raw_zenoh_round_trip() {
    let a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let mut c = Command::new(mlcd());
    c.args(["bench", "latency", "--hosts", hf.to_str().unwrap(), "--rate", "20", "--duration", "4"])
        .args(["--samples", "300", "--out", out.path().to_str().unwrap()])
        .env("MLCD_IPC_DIR", ipc.path());
    let o = c.output().expect("run mlcd bench latency --hosts");
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let table = mlcd_tests::stdout(&o);
    assert!(table.contains("cross-host hop") && table.contains("raw zenoh round trip → b"), "{table}");
    let v = json(out.path(), "bench-latency-hosts.json");
    let val = validator("bench-latency-hosts");
    let errors: Vec<String> = val.iter_errors(&v).map(|e| e.to_string()).collect();
    assert!(errors.is_empty(), "bench-latency-hosts.json does not validate: {errors:?}");
    let mut broken = v.clone();
    broken["cross_host_hop"] = serde_json::json!("fast");
    assert!(!val.is_valid(&broken), "the schema does not type cross_host_hop");
    assert_eq!(v["placement"], "layer");
    assert!(v["crossing_edges"].as_u64().is_some_and(|n| n > 0));
    assert!(v["cross_host_hop"]["count"].as_u64().is_some_and(|n| n > 0), "{v}");
    assert!(v["local_hop"]["count"].as_u64().is_some_and(|n| n > 0), "{v}");
    let links = v["raw_zenoh"].as_array().expect("raw_zenoh");
    assert_eq!(links.iter().map(|l| l["host"].as_str().unwrap()).collect::<Vec<_>>(), ["a", "b"]);
    for l in links {
        assert_eq!(l["round_trip_us"]["count"], 300, "{l}");
        assert_eq!(l["lost"], 0, "{l}");
    }
    // The ratio is the report's own numbers.
    let one_way = v["raw_zenoh_one_way_p50_us"].as_f64().expect("one-way p50");
    let ratio = v["cross_p50_over_raw_zenoh_one_way_p50"].as_f64().expect("ratio");
    assert!((ratio - p50(&v["cross_host_hop"]) / one_way).abs() < 1e-9);
    // The pings while the swarm ran (issue 15, hoplat): every host answered during the clock
    // (one ping per host every 5 ms for 4 s: hundreds each), and the target's ratio is
    // against their one-way p50.
    let during = v["raw_zenoh_during_run"].as_array().expect("raw_zenoh_during_run");
    assert_eq!(during.iter().map(|l| l["host"].as_str().unwrap()).collect::<Vec<_>>(), ["a", "b"]);
    for l in during {
        assert!(l["round_trip_us"]["count"].as_u64().is_some_and(|n| n >= 50), "{l}");
    }
    let one_way = v["raw_zenoh_during_run_one_way_p50_us"].as_f64().expect("in-run one-way p50");
    let ratio = v["cross_p50_over_raw_zenoh_during_run_one_way_p50"].as_f64().expect("in-run ratio");
    assert!((ratio - p50(&v["cross_host_hop"]) / one_way).abs() < 1e-9);
    // The pings timed to the ticks' bursts (issue 15, session 9): every host answered
    // during the bursts (80 ticks, a few back-to-back pings each), the target's ratio is
    // against them and the report says so.
    let burst = v["raw_zenoh_burst"].as_array().expect("raw_zenoh_burst");
    assert_eq!(burst.iter().map(|l| l["host"].as_str().unwrap()).collect::<Vec<_>>(), ["a", "b"]);
    for l in burst {
        assert!(l["round_trip_us"]["count"].as_u64().is_some_and(|n| n >= 40), "{l}");
    }
    assert_eq!(v["ratio_uses"], "burst");
    let one_way = v["raw_zenoh_burst_one_way_p50_us"].as_f64().expect("burst one-way p50");
    let ratio = v["cross_p50_over_raw_zenoh_burst_one_way_p50"].as_f64().expect("burst ratio");
    assert!((ratio - p50(&v["cross_host_hop"]) / one_way).abs() < 1e-9);
    assert!(table.contains("raw zenoh round trip → b (burst)"), "{table}");
    assert!(v["raw_iceoryx2_hop"]["count"].as_u64().is_some_and(|n| n > 0), "{v}");
    eprintln!("{table}");
}

/// The `n=` count and the p50 of stage `name` in a gateway trace line (issue 15, hostfast).
fn stage(line: &str, name: &str) -> (u64, u64) {
    let rest = line.split(&format!("[{name}: ")).nth(1).unwrap_or_else(|| panic!("no stage {name:?} in {line:?}"));
    let item = rest.split(']').next().unwrap_or_default();
    let (quantiles, n) = item.split_once(" n=").unwrap_or_else(|| panic!("no count in {item:?}"));
    let p50 = quantiles.split('/').next().and_then(|x| x.parse().ok()).unwrap_or_else(|| panic!("p50 of {item:?}"));
    (n.parse().unwrap_or_else(|_| panic!("count of {item:?}")), p50)
}

/// The one trace line of `site`'s gateway side `side` in a daemon's stderr.
fn trace_line(log: &Path, site: &str, side: &str) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_else(|e| panic!("{}: {e}", log.display()));
    let head = format!("mlcd gateway {site} {side}: crossing trace");
    let lines: Vec<&str> = text.lines().filter(|l| l.starts_with(&head)).collect();
    assert_eq!(lines.len(), 1, "{head}: {text}");
    lines[0].to_string()
}

#[test]
fn the_gateway_trace_counts_every_jet_carried_each_way_at_every_stage() {
    // MLCD_GATEWAY_TRACE=1 (issue 15, hostfast): each side of each host's gateway prints its
    // stages when the run ends. In lockstep nothing is lost, so every jet host a's gateway-out
    // put is a jet host b's gateway-in received, and the other way round; each sample's later
    // stage is stamped after its earlier one, so no stage's p50 is below the one before.
    let dir = tempdir();
    let log = |n: &str| dir.path().join(format!("{n}.stderr"));
    let start = |n: &str| {
        let f = std::fs::File::create(log(n)).expect("create the daemon's stderr file");
        Host::start_logged(n, &[("MLCD_GATEWAY_TRACE", "1")], tempdir(), Stdio::from(f))
    };
    let (a, b) = (start("a"), start("b"));
    let (out, ipc) = (tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let o = run_hosts(ipc.path(), out.path(), &hf, &["--duration", "5"]);
    assert_eq!(code(&o), 0, "mlcd run --hosts failed: {}", stderr(&o));
    // SIGTERM and wait: every gateway has stopped and printed.
    drop((a, b));
    for (from, to) in [("a", "b"), ("b", "a")] {
        let out_line = trace_line(&log(from), from, "out");
        let in_line = trace_line(&log(to), to, "in");
        let (drained, d50) = stage(&out_line, "out: drained from iceoryx2");
        let (put, p50) = stage(&out_line, "out: zenoh put returned");
        let (received, r50) = stage(&in_line, "in: received from zenoh");
        let (rung, g50) = stage(&in_line, "in: published and rung");
        assert!(drained > 0, "{from} → {to} carried no jet: {out_line}");
        assert_eq!((put, received, rung), (drained, drained, drained), "{from} → {to}: {out_line} / {in_line}");
        assert!(d50 <= p50 && r50 <= g50, "{from} → {to}: a later stage before an earlier one: {out_line} / {in_line}");
    }
}

/// One thread's scheduling, from `/proc/PID/task/TID/stat` ("pid (comm) S ppid …": after the
/// last ')' field 3, the state, is [0]; nice (19) is [16], rt_priority (40) [37], policy (41)
/// [38]).
#[derive(Debug)]
struct Task {
    name: String,
    policy: u32,
    priority: u32,
    nice: i64,
}

const SCHED_OTHER: u32 = 0;
const SCHED_FIFO: u32 = 1;

fn task(stat: &Path, name: String) -> Option<Task> {
    let stat = std::fs::read_to_string(stat).ok()?;
    let f: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    Some(Task {
        name,
        nice: f.get(16)?.parse().ok()?,
        priority: f.get(37)?.parse().ok()?,
        policy: f.get(38)?.parse().ok()?,
    })
}

/// Every thread of `pid`.
fn tasks(pid: u32) -> Vec<Task> {
    let Ok(rd) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return Vec::new() };
    rd.flatten()
        .filter_map(|t| {
            let name = std::fs::read_to_string(t.path().join("comm")).ok()?.trim_end().to_string();
            task(&t.path().join("stat"), name)
        })
        .collect()
}

fn is_zenoh_thread(name: &str) -> bool {
    ["app-", "acc-", "net-", "rx-", "tx-"].iter().any(|p| name.starts_with(p))
}

fn is_gateway_thread(name: &str) -> bool {
    name == "gateway-out" || is_zenoh_thread(name)
}

/// A 4 s realtime run by layer across `a` and `b` (host b: the 54 followers) with `extra`
/// flags and the gateway's nice value at its default.
fn layer_run(
    a: &Host,
    b: &Host,
    dirs: &(tempfile::TempDir, tempfile::TempDir, tempfile::TempDir),
    extra: &[&str],
) -> Command {
    let (out, ipc, dir) = dirs;
    let hf = hosts_file(dir.path(), "layer", &[a, b]);
    let mut c = Command::new(mlcd());
    c.args(["run", "--hosts", hf.to_str().unwrap(), "--no-figures", "--clock", "realtime", "--duration", "4"])
        .args(extra)
        .arg("--out")
        .arg(out.path())
        .env("MLCD_IPC_DIR", ipc.path())
        .env_remove("MLCD_GATEWAY_NICE");
    c
}

/// Starts the run `c` (writing into `out`) and, 1 s after its `services.json`, reads the
/// threads of host `b`'s daemon and of every agent process it spawned; then waits for the
/// run's end. (daemon threads, (agent pid, thread), the run's output.)
fn sampled_run(mut c: Command, out: &Path, b: &Host) -> (Vec<Task>, Vec<(u32, Task)>, std::process::Output) {
    let broker = c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().expect("start mlcd run");
    wait_until(Duration::from_secs(60), "the run to start", || out.join("services.json").exists());
    std::thread::sleep(Duration::from_millis(1000));
    let daemon = tasks(b.pid());
    let agents: Vec<u32> = mlcd_tests::swarm::descendants_of(b.pid())
        .into_iter()
        .filter(|&p| mlcd_tests::swarm::cmdline(p).iter().any(|a| a == "agent"))
        .collect();
    let agent_threads = agents.iter().flat_map(|&p| tasks(p).into_iter().map(move |t| (p, t))).collect();
    let o = broker.wait_with_output().expect("output");
    assert_eq!(agents.len(), 54, "host b's agent processes");
    (daemon, agent_threads, o)
}

#[test]
fn by_default_the_gateway_s_threads_run_at_nice_minus_10_and_the_agents_keep_theirs() {
    // issue 15, session 10: `MLCD_GATEWAY_NICE` defaults to −10 (the process may: CI runs as
    // root). 1 s into a realtime run by layer (host b: the 54 followers), host b's daemon has
    // gateway-out and zenoh's runtime threads at −10, and every agent process it spawned
    // keeps the daemon's own value (0 unless the test runs under `nice`) in every thread
    // (nodes are spawned from the run's own thread, not these).
    let a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let dirs = (tempdir(), tempdir(), tempdir());
    let (daemon, agent_threads, o) = sampled_run(layer_run(&a, &b, &dirs, &[]), dirs.0.path(), &b);
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    let at = |pred: &dyn Fn(&str) -> bool| daemon.iter().filter(|t| pred(&t.name)).map(|t| t.nice).collect::<Vec<_>>();
    let out_thread = at(&|c| c == "gateway-out");
    assert_eq!(out_thread, vec![-10], "host b's gateway-out: {daemon:?}");
    let zenoh = at(&is_zenoh_thread);
    assert!(!zenoh.is_empty() && zenoh.iter().all(|&n| n == -10), "host b's zenoh threads: {daemon:?}");
    // The daemon's own nice value (its main thread: 0, or what the test runs under, e.g. `nice`).
    let own =
        task(Path::new(&format!("/proc/{}/stat", b.pid())), "daemon".into()).expect("the daemon's nice value").nice;
    let moved: Vec<_> = agent_threads.iter().filter(|t| t.1.nice != own).collect();
    assert!(moved.is_empty(), "agent threads not at the daemon's nice {own}: {moved:?}");
    assert!(e.contains("mlcd gateway broker: gateway-out and zenoh's"), "the broker's gateway said nothing: {e}");
}

#[test]
fn with_rt_priority_the_gateway_runs_under_sched_fifo_above_every_node_and_goes_back_after_the_run() {
    // issue 15, session 11: under --rt-priority every node is SCHED_FIFO, which a gateway at
    // nice −10 would wait behind. 1 s into a realtime run by layer with --rt-priority 10
    // (flat: every node at 10), host b's gateway-out and zenoh's threads are SCHED_FIFO at
    // 11, its agents at 10 and none above; after the run the daemon's zenoh threads are back
    // under the normal policy at the nice value they had before it.
    let a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let dirs = (tempdir(), tempdir(), tempdir());
    let mut c = layer_run(&a, &b, &dirs, &["--rt-priority", "10"]);
    if !mlcd_tests::rt::fifo_allowed() {
        let o = c.output().expect("run mlcd");
        mlcd_tests::rt::assert_refused(&o, 10);
        return;
    }
    let gateway_threads =
        |pid: u32| -> Vec<Task> { tasks(pid).into_iter().filter(|t| is_gateway_thread(&t.name)).collect() };
    let before = gateway_threads(b.pid());
    assert!(!before.is_empty() && before.iter().all(|t| t.policy == SCHED_OTHER), "host b before the run: {before:?}");
    let (during, agent_threads, o) = sampled_run(c, dirs.0.path(), &b);
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    let gateway: Vec<_> = during.iter().filter(|t| is_gateway_thread(&t.name)).collect();
    assert!(gateway.iter().any(|t| t.name == "gateway-out"), "host b's gateway-out was running: {during:?}");
    assert!(gateway.len() >= 3, "host b's gateway threads: {during:?}");
    let wrong: Vec<_> = gateway.iter().filter(|t| (t.policy, t.priority) != (SCHED_FIFO, 11)).collect();
    assert!(wrong.is_empty(), "host b's gateway threads not SCHED_FIFO 11: {wrong:?}");
    assert!(
        agent_threads.iter().any(|(_, t)| (t.policy, t.priority) == (SCHED_FIFO, 10)),
        "no agent thread at SCHED_FIFO 10: {agent_threads:?}"
    );
    let above: Vec<_> = agent_threads.iter().filter(|(_, t)| t.policy == SCHED_FIFO && t.priority > 10).collect();
    assert!(above.is_empty(), "agent threads above the base priority: {above:?}");
    assert!(e.contains("mlcd gateway broker: gateway-out and zenoh's"), "the broker's gateway said nothing: {e}");
    // The run is over: the daemon's threads are back (its gateway has stopped, the guard
    // restored them), at the nice value they had.
    wait_until(Duration::from_secs(10), "host b's zenoh threads to leave SCHED_FIFO", || {
        gateway_threads(b.pid()).iter().all(|t| t.policy == SCHED_OTHER)
    });
    let after = gateway_threads(b.pid());
    for t in &before {
        let now = after.iter().find(|u| u.name == t.name);
        assert!(
            now.is_none_or(|u| (u.policy, u.nice) == (t.policy, t.nice)),
            "host b's {} before {t:?}, after {now:?}",
            t.name
        );
    }
}
