//! Fault policies across hosts (issue 15): a remote node's death, a `--kill`/`--stop` aimed at
//! a remote node, a whole host lost. Plain variant: every `mlcd host` daemon runs on
//! 127.0.0.1 with a free port and its own iceoryx2 base directory (needs nothing special);
//! only zenoh carries samples and commands between the broker and the hosts.
//!
//! The key property: in lockstep a fault on a remote node gives **the same CSV bytes** as the
//! same fault on one host. After every run no host keeps files in /dev/shm and no node
//! process of the run survives.

use mlcd_tests::daemons::{hosts_file, Host};
use mlcd_tests::swarm::{assert_no_orphans, entries, shm_files, wait_until};
use mlcd_tests::{assert_same_csvs, code, json, mlcd, run, stderr, tempdir};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The same lockstep fault `fault` on one host and across hosts a (leaders, planner, physics)
/// and b (the 54 followers) by layer: the CSVs are byte-identical; returns the hosts run's
/// summary. Checks the cleanup of both hosts.
fn same_bytes_as_one_host(fault: &[&str]) -> serde_json::Value {
    let a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let (one, out, ipc, dir) = (tempdir(), tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let mut args = vec!["run", "--duration", "8", "--no-figures", "--out", one.path().to_str().unwrap()];
    args.extend_from_slice(fault);
    let o = run(&args);
    assert_eq!(code(&o), 0, "one host: {}", stderr(&o));
    let mut args = vec![
        "run",
        "--hosts",
        hf.to_str().unwrap(),
        "--duration",
        "8",
        "--no-figures",
        "--out",
        out.path().to_str().unwrap(),
    ];
    args.extend_from_slice(fault);
    let o = mlcd_tests::swarm::run_guarded(ipc.path(), &args, Duration::from_secs(120));
    assert_eq!(code(&o), 0, "across hosts: {}", stderr(&o));
    assert_same_csvs(one.path(), out.path(), &format!("{fault:?} across two hosts (the reference: one host)"));
    let s = json(out.path(), "summary.json");
    let run_id = s["runtime"]["run_id"].as_str().expect("run_id").to_string();
    // Both hosts removed their parts (they keep only the nodes' logs after a fault).
    wait_for_cleanup(&[&a, &b]);
    for k in 1..=2 {
        assert_eq!(shm_files(&format!("{run_id}s{k}")), Vec::<PathBuf>::new());
    }
    assert_eq!(shm_files(&run_id), Vec::<PathBuf>::new());
    assert_no_orphans(&run_id);
    s
}

/// Waits until every host removed its part of the run (after a fault a host keeps only the
/// nodes' logs, `*.out`).
fn wait_for_cleanup(hosts: &[&Host]) {
    for h in hosts {
        wait_until(Duration::from_secs(20), "the host's cleanup", || {
            entries(h.ipc.path()).iter().all(|e| e.ends_with(".out"))
        });
    }
}

/// Physics stepped ≥ 90 % of the run's planned ticks: the realtime run kept simulated time
/// with wall time (counts, not timings).
fn assert_physics_kept_up(rt: &serde_json::Value) {
    let planned = rt["ticks_planned"].as_u64().expect("ticks_planned");
    let physics = rt["profile"]["physics"]["ticks"].as_u64().expect("physics' ticks");
    assert!(physics * 10 >= planned * 9, "physics stepped {physics} of {planned} ticks: {}", rt["profile"]["physics"]);
}

/// A 4 s realtime run over hosts a and b (by layer: agent 20 on host b) with `--kill KILL`;
/// asserts it exits 0 complete and returns both hosts and its summary.
fn realtime_remote_kill(kill: &str) -> (Host, Host, serde_json::Value) {
    let a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let args = [
        "run",
        "--hosts",
        hf.to_str().unwrap(),
        "--clock",
        "realtime",
        "--duration",
        "4",
        "--kill",
        kill,
        "--no-figures",
        "--out",
        out.path().to_str().unwrap(),
    ];
    let o = mlcd_tests::swarm::run_guarded(ipc.path(), &args, Duration::from_secs(60));
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = json(out.path(), "summary.json");
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    (a, b, s)
}

fn host_of(s: &serde_json::Value, node: &str) -> String {
    let hosts = s["runtime"]["hosts"]["hosts"].as_array().expect("runtime.hosts.hosts");
    let h = hosts.iter().find(|h| h["nodes"].as_array().unwrap().iter().any(|n| n == node));
    h.and_then(|h| h["name"].as_str()).unwrap_or_default().to_string()
}

#[test]
fn a_remote_agent_kill_gives_the_same_csv_bytes_as_the_same_kill_on_one_host() {
    let s = same_bytes_as_one_host(&["--kill", "20@5"]);
    assert_eq!(host_of(&s, "agent-20"), "b");
    let f = &s["faults"][0];
    assert_eq!(
        (f["target"].as_u64(), f["kind"].as_str(), f["injected_tick"].as_u64()),
        (Some(20), Some("kill"), Some(50))
    );
    assert_eq!(f["broker"]["confirmed_by"], "iceoryx2 on its host");
    assert_eq!(f["policy"], "bypass");
}

#[test]
fn a_bypass_across_hosts_reroutes_the_followers_of_a_dead_leader_bit_for_bit() {
    // Agent 5 runs on host a; twelve of its followers on host b read its leaders (or the plan)
    // from then on: routes that did not cross before the death.
    let s = same_bytes_as_one_host(&["--kill", "5@1"]);
    assert_eq!(host_of(&s, "agent-5"), "a");
    assert_eq!(s["faults"].as_array().map(Vec::len), Some(1));
}

#[test]
fn remote_restart_stop_and_planner_kill_give_the_same_csv_bytes_as_on_one_host() {
    let s = same_bytes_as_one_host(&["--kill", "20@5", "--policy", "restart"]);
    assert!(s["faults"][0]["restart_ready_s"].as_f64().is_some(), "{}", s["faults"][0]);
    let s = same_bytes_as_one_host(&["--stop", "20@5+1"]);
    assert_eq!(s["faults"][0]["kind"], "stop");
    let s = same_bytes_as_one_host(&["--kill", "planner@5"]);
    assert_eq!(host_of(&s, "planner"), "a");
    assert!(s["faults"][0]["rejoin_s"].as_f64().is_some(), "{}", s["faults"][0]);
}

/// Starts a lockstep `mlcd run --hosts HF` of `duration` s and returns once its clock runs.
fn start_run(hf: &Path, out: &Path, ipc: &Path, duration: &str) -> Child {
    let broker = Command::new(mlcd())
        .args(["run", "--hosts", hf.to_str().unwrap(), "--no-figures", "--duration", duration, "--out"])
        .arg(out)
        .env("MLCD_IPC_DIR", ipc)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start mlcd run");
    wait_until(Duration::from_secs(60), "the run to start", || out.join("services.json").exists());
    broker
}

fn wait_guarded(broker: Child, what: &str) -> std::process::Output {
    wait_within(broker, what, Duration::from_secs(120))
}

/// The simulated duration (s) of the lockstep runs whose node or host is killed "mid-run",
/// 300 ms or 500 ms after `services.json`. It must outlast that sleep by far on any machine:
/// session 9's 30 s (300 ticks) took 0.28 s across two daemons once the gateway ran at nice
/// −10, so the kill came after the clock's end and the run rightly recorded no fault (the
/// "0 faults instead of 54" of `a_host_daemon_killed_with_its_process_group_mid_run_…`);
/// 60 s was as close. 300 s is 3 000 ticks, ≈ 2 s across two idle daemons.
const MID_RUN: &str = "300";

/// Waits for the broker at most `guard`: it fails (kills the broker) rather than hangs.
fn wait_within(mut broker: Child, what: &str, guard: Duration) -> std::process::Output {
    let t0 = Instant::now();
    while broker.try_wait().expect("waitable").is_none() {
        if t0.elapsed() > guard {
            let _ = broker.kill();
            let o = broker.wait_with_output().expect("output");
            panic!("the run hangs on {what} after {guard:?}: {}", stderr(&o));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    broker.wait_with_output().expect("output")
}

#[test]
fn a_killed_host_daemon_that_ran_physics_ends_the_run_naming_the_host() {
    let mut a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let broker = start_run(&hf, out.path(), ipc.path(), MID_RUN);
    let run_id = mlcd_tests::swarm::run_id(out.path());
    std::thread::sleep(Duration::from_millis(300));
    a.kill();
    let o = wait_guarded(broker, "physics' host lost");
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(e.contains("host a is gone") && e.contains("physics"), "{e}");
    assert_eq!(json(out.path(), "summary.json")["runtime"]["complete"], false);
    wait_until(Duration::from_secs(20), "host b's cleanup", || {
        entries(b.ipc.path()).iter().all(|e| e.ends_with(".out"))
    });
    assert_eq!(shm_files(&format!("{run_id}s2")), Vec::<PathBuf>::new());
    // The killed daemon's part too: its sentinel (`mlcd sentinel --host a`) kills the nodes
    // and removes the namespace (issue 15: ≈ 359 `mlcd_<run>s1_*` files were left).
    wait_until(Duration::from_secs(20), "host a's sentinel cleanup", || shm_files(&format!("{run_id}s1")).is_empty());
    assert!(!a.ipc.path().join(format!("{run_id}s1.lock")).exists(), "host a's namespace lock is left");
    assert_no_orphans(&run_id);
}

#[test]
fn a_remote_agent_crash_is_a_fault_confirmed_by_its_host_and_the_run_survives() {
    let a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let broker = start_run(&hf, out.path(), ipc.path(), MID_RUN);
    let run_id = mlcd_tests::swarm::run_id(out.path());
    std::thread::sleep(Duration::from_millis(500));
    let victim = mlcd_tests::swarm::descendants_of(b.pid())
        .into_iter()
        .find(|&p| mlcd_tests::swarm::cmdline(p).iter().any(|a| a == "agent"))
        .expect("an agent process under host b's daemon");
    let args = mlcd_tests::swarm::cmdline(victim);
    let id: u64 = args
        .iter()
        .position(|a| a == "agent")
        .and_then(|k| args.get(k + 1))
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("the agent's id in {args:?}"));
    mlcd_tests::swarm::signal(victim, libc::SIGKILL);
    let o = wait_guarded(broker, "a remote crash");
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    let s = json(out.path(), "summary.json");
    let f = &s["faults"][0];
    assert_eq!((f["target"].as_u64(), f["kind"].as_str()), (Some(id), Some("crash")), "{f}");
    assert_eq!(f["broker"]["confirmed_by"], "iceoryx2 on its host");
    for k in 1..=2 {
        assert_eq!(shm_files(&format!("{run_id}s{k}")), Vec::<PathBuf>::new());
    }
    assert_no_orphans(&run_id);
}

#[test]
fn a_remote_agent_killed_before_its_first_jet_gives_the_same_csv_bytes_as_on_one_host() {
    // issue 15 (hostedge): a kill at t = 0 goes before the clock starts, so agent 20 (on
    // host b) dies before it published anything; physics ghosts its vehicle from its
    // reference jet (it had no sample to ghost from, and once waited for ever). Tick-exact:
    // the same bytes as the same kill on one host.
    let s = same_bytes_as_one_host(&["--kill", "20@0"]);
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    assert_eq!(host_of(&s, "agent-20"), "b");
    let f = &s["faults"][0];
    assert_eq!(
        (f["target"].as_u64(), f["kind"].as_str(), f["policy"].as_str(), f["injected_tick"].as_u64()),
        (Some(20), Some("kill"), Some("bypass"), Some(0)),
        "{f}"
    );
    assert_eq!(f["broker"]["confirmed_by"], "iceoryx2 on its host", "{f}");
}

#[test]
fn a_realtime_remote_agent_killed_before_its_first_jet_does_not_stall_the_run() {
    // The same death under the realtime clock: tick 0 waits for every agent's jet, so without
    // a ghost from the reference jet physics never stepped. Counts, not timings: the run
    // reaches its duration and physics steps ≥ 90 % of the planned ticks.
    let (a, b, s) = realtime_remote_kill("20@0");
    let rt = &s["runtime"];
    let f = &s["faults"][0];
    assert_eq!(
        (f["target"].as_u64(), f["kind"].as_str(), f["injected_tick"].as_u64()),
        (Some(20), Some("kill"), Some(0)),
        "{f}"
    );
    assert_physics_kept_up(rt);
    let run_id = rt["run_id"].as_str().expect("run_id").to_string();
    wait_for_cleanup(&[&a, &b]);
    assert_eq!(run_files(&run_id), Vec::<String>::new());
    assert_no_orphans(&run_id);
}

#[test]
fn a_lost_host_that_ran_only_agents_becomes_their_crash_faults_and_the_run_goes_on() {
    // By layer: host a runs the planner, physics and the 13 leaders, host b the 54 followers.
    // Its daemon SIGKILLed mid-run (its agents die with it): 54 crash faults at once, whose
    // notices must all reach every survivor (a burst beyond the control buffers once lost
    // some, and physics then waited for a dead agent's jets until the 90 s stall watchdog).
    let a = Host::start("a", &[]);
    let mut b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let broker = start_run(&hf, out.path(), ipc.path(), MID_RUN);
    let run_id = mlcd_tests::swarm::run_id(out.path());
    std::thread::sleep(Duration::from_millis(300));
    b.kill();
    let o = wait_within(broker, "an agents-only host lost", Duration::from_secs(60));
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    assert!(e.contains("host b is gone"), "{e}");
    let s = json(out.path(), "summary.json");
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    let faults = s["faults"].as_array().expect("faults");
    assert_eq!(faults.len(), 54, "one crash per agent of host b: {faults:?}");
    for f in faults {
        assert_eq!((f["kind"].as_str(), f["policy"].as_str()), (Some("crash"), Some("bypass")), "{f}");
        assert_eq!(f["broker"]["confirmed_by"], "host lost (liveliness)", "{f}");
        assert!(f["target"].as_u64().is_some_and(|t| (14..=67).contains(&t)), "{f}");
        assert!(f["broker"]["notice_latency_ms"].as_f64().is_some(), "every notice went out: {f}");
    }
    let lost = &s["runtime"]["hosts"]["hosts"][1]["lost"];
    assert_eq!(lost["nodes"].as_array().map(Vec::len), Some(54), "{lost}");
    assert!(lost["after_s"].as_f64().is_some_and(|t| t > 0.0), "{lost}");
    assert!(s["runtime"]["hosts"]["hosts"][0]["lost"].is_null());
    // The surviving host cleaned up; the lost one's leftovers are hostlink's (daemon.rs).
    wait_until(Duration::from_secs(20), "host a's cleanup", || {
        entries(a.ipc.path()).iter().all(|e| e.ends_with(".out"))
    });
    assert_eq!(shm_files(&format!("{run_id}s1")), Vec::<PathBuf>::new());
    assert_no_orphans(&run_id);
}

#[test]
fn a_host_whose_nodes_cannot_start_fails_the_run_at_once_naming_it() {
    // Host b's daemon runs from a copy of mlcd deleted once it listens: it answers the
    // handshake, then cannot start its part (the part's sentinel is its first process). The
    // broker must end within seconds naming the host, not after the 60 s readiness guard,
    // and host a, whose gateway waits for host b's subscribers, must remove its part at once
    // (issue 15, hostedge: it waited for its gateway's 30 s match timeout).
    let a = Host::start("a", &[]);
    let bin = tempdir();
    let exe = bin.path().join("mlcd");
    std::fs::copy(mlcd(), &exe).expect("copy mlcd");
    let (ipc_b, out, ipc, dir) = (tempdir(), tempdir(), tempdir(), tempdir());
    let endpoint = format!("tcp/127.0.0.1:{}", mlcd_tests::daemons::free_port());
    let mut daemon = Command::new(&exe)
        .args(["host", "--name", "b", "--listen", &endpoint])
        .env("MLCD_IPC_DIR", ipc_b.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start mlcd host b");
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(daemon.stdout.take().expect("stdout")), &mut line)
        .expect("the daemon's first line");
    assert!(line.contains("listening on"), "{line}");
    std::fs::remove_file(&exe).expect("delete the copy");
    let hf = dir.path().join("hosts.toml");
    let text = format!(
        "placement = \"layer\"\n[[hosts]]\nname = \"a\"\nendpoint = \"{}\"\n[[hosts]]\nname = \"b\"\nendpoint = \"{endpoint}\"\n",
        a.endpoint
    );
    std::fs::write(&hf, text).expect("write the hosts file");
    let t0 = Instant::now();
    let broker = Command::new(mlcd())
        .args(["run", "--hosts", hf.to_str().unwrap(), "--no-figures", "--duration", "5", "--out"])
        .arg(out.path())
        .env("MLCD_IPC_DIR", ipc.path())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start mlcd run");
    // The run never reaches services.json: its id is `r<broker pid>x…`.
    let run_prefix = format!("r{}x", broker.id());
    let o = wait_within(broker, "a host's start-up failure", Duration::from_secs(50));
    let took = t0.elapsed();
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        // The part's first process to start is its sentinel (before the spawn reply: the
        // host refuses the run), then its nodes (after it: the part's `Failed` report).
        (e.contains("host b refused the run: host b: unable to start")
            || e.contains("the part of host b could not start: unable to start"))
            && e.contains("No such file"),
        "{e}"
    );
    assert!(took < Duration::from_secs(20), "the failure took {took:?}: {e}");
    // Within a few seconds of the broker's end: host a removed its part (its gateway stopped
    // waiting for host b when the broker's liveliness token went), no host keeps a file of
    // the run in /dev/shm, no process of the run is left.
    let t1 = Instant::now();
    wait_until(Duration::from_secs(5), "host a's cleanup", || {
        entries(a.ipc.path()).iter().all(|e| e.ends_with(".out"))
    });
    wait_until(Duration::from_secs(5), "no file of the run in /dev/shm", || run_files(&run_prefix).is_empty());
    wait_until(Duration::from_secs(5), "no process of the run", || mlcd_tests::swarm::children_of(a.pid()).is_empty());
    eprintln!("host a's part was removed {:.2} s after the broker's end", t1.elapsed().as_secs_f64());
    assert_no_orphans(&run_prefix);
    let _ = daemon.kill();
    let _ = daemon.wait();
}

/// The /dev/shm files of every part of a run whose id starts with `prefix` (the broker's and
/// every host's `s<k>`).
fn run_files(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| n.starts_with(&format!("mlcd_{prefix}")))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn a_realtime_remote_kill_is_detected_bypassed_and_recorded_and_the_run_survives() {
    let (a, b, s) = realtime_remote_kill("20@2");
    assert_eq!(host_of(&s, "agent-20"), "b");
    let f = &s["faults"][0];
    assert_eq!(
        (f["target"].as_u64(), f["kind"].as_str(), f["policy"].as_str()),
        (Some(20), Some("kill"), Some("bypass")),
        "{f}"
    );
    assert_eq!(f["broker"]["confirmed_by"], "iceoryx2 on its host", "{f}");
    // Detected: by the broker (its host's report) and by the survivors (the notice, or their
    // input deadline first), each with its latency.
    let broker_ms = f["broker"]["detected_latency_ms"].as_f64().expect("the broker's detection latency");
    assert!(broker_ms > 0.0 && broker_ms < 5000.0, "{f}");
    let d = &f["detection_latency_ms"];
    assert!(d["count"].as_u64().is_some_and(|c| c >= 1) && d["p50"].as_f64().is_some(), "{f}");
    assert!(f["injected_at"].as_f64().is_some_and(|t| (2.0..2.5).contains(&t)), "{f}");
    let run_id = s["runtime"]["run_id"].as_str().expect("run_id").to_string();
    wait_for_cleanup(&[&a, &b]);
    for k in 1..=2 {
        assert_eq!(shm_files(&format!("{run_id}s{k}")), Vec::<PathBuf>::new());
    }
    assert_no_orphans(&run_id);
}

#[test]
fn a_host_lost_while_the_run_starts_fails_the_start_up_at_once_naming_it() {
    // Host b's daemon SIGKILLed as soon as its first node process exists: long before the
    // 69 nodes are ready, so the clock has not started. The broker must end within seconds
    // naming host b's nodes and the loss, not after the 60 s readiness guard.
    let a = Host::start("a", &[]);
    let mut b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let broker = Command::new(mlcd())
        .args(["run", "--hosts", hf.to_str().unwrap(), "--no-figures", "--duration", "5", "--out"])
        .arg(out.path())
        .env("MLCD_IPC_DIR", ipc.path())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start mlcd run");
    let run_prefix = format!("r{}x", broker.id());
    wait_until(Duration::from_secs(30), "a node process under host b", || {
        !mlcd_tests::swarm::children_of(b.pid()).is_empty()
    });
    let t0 = Instant::now();
    b.kill();
    let o = wait_within(broker, "a host lost while starting", Duration::from_secs(50));
    let took = t0.elapsed();
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("while starting: agent-") && e.contains("on host b (host lost (liveliness))")
            || e.contains("host b is gone (its liveliness token went away) while the run was starting"),
        "{e}"
    );
    assert!(took < Duration::from_secs(20), "the failure took {took:?}: {e}");
    // Within a few seconds: host a removed its part (its gateway stopped waiting for host
    // b's subscribers when the broker's token went), and the killed host b's part is gone
    // too: its sentinel starts before the part's first file (issue 15, hostedge), so it was
    // there to clean up, however early the daemon died.
    wait_until(Duration::from_secs(5), "host a's cleanup", || {
        entries(a.ipc.path()).iter().all(|e| e.ends_with(".out"))
    });
    wait_until(Duration::from_secs(5), "no file of the run in /dev/shm", || run_files(&run_prefix).is_empty());
    assert_no_orphans(&run_prefix);
}

/// Starts `mlcd run --hosts HF ARGS…` and returns once its clock runs.
fn start_run_with(hf: &Path, out: &Path, ipc: &Path, extra: &[&str]) -> Child {
    let broker = Command::new(mlcd())
        .args(["run", "--hosts", hf.to_str().unwrap(), "--no-figures", "--out"])
        .arg(out)
        .args(extra)
        .env("MLCD_IPC_DIR", ipc)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start mlcd run");
    wait_until(Duration::from_secs(60), "the run to start", || out.join("services.json").exists());
    broker
}

#[test]
fn a_realtime_run_keeps_simulated_time_with_wall_time_after_losing_a_host() {
    // issue 15 (hostedge): a realtime run once stalled ≈ 30 s after losing a host (8 s
    // simulated in 35 s wall), before the notice outbox. By layer: host b runs the 54
    // followers; its daemon SIGKILLed 1 s into a 10 s realtime run. The run must reach its
    // duration and physics must step ≥ 90 % of its 10 s × rate ticks: counts, not timings.
    let a = Host::start("a", &[]);
    let mut b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let broker = start_run_with(&hf, out.path(), ipc.path(), &["--clock", "realtime", "--duration", "10"]);
    let run_id = mlcd_tests::swarm::run_id(out.path());
    std::thread::sleep(Duration::from_millis(1000));
    b.kill();
    let o = wait_within(broker, "a realtime run that lost a host", Duration::from_secs(45));
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    assert!(e.contains("host b is gone"), "{e}");
    let s = json(out.path(), "summary.json");
    let rt = &s["runtime"];
    assert_eq!(rt["complete"], true, "{rt}");
    assert_physics_kept_up(rt);
    assert_eq!(s["faults"].as_array().map(Vec::len), Some(54), "{}", s["faults"]);
    wait_until(Duration::from_secs(20), "host a's cleanup", || {
        entries(a.ipc.path()).iter().all(|e| e.ends_with(".out"))
    });
    wait_until(Duration::from_secs(20), "host b's sentinel cleanup", || shm_files(&format!("{run_id}s2")).is_empty());
    assert_eq!(shm_files(&format!("{run_id}s1")), Vec::<PathBuf>::new());
    assert_eq!(shm_files(&run_id), Vec::<PathBuf>::new());
    assert_no_orphans(&run_id);
}

#[test]
fn a_host_daemon_killed_with_its_process_group_mid_run_leaves_nothing_in_its_dev_shm() {
    // issue 15 (hostedge): after a failed test, a killed daemon's part was left in /dev/shm
    // (259 `mlcd_<run>s1_*` files). Host b (the 54 followers) runs in a process group of its
    // own, SIGKILLed as a whole mid-run: the daemon and its nodes die at once, its part's
    // sentinel (its own group) removes everything; the run goes on with 54 crash faults.
    let a = Host::start("a", &[]);
    let mut b = Host::start_grouped("b");
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let broker = start_run(&hf, out.path(), ipc.path(), MID_RUN);
    let run_id = mlcd_tests::swarm::run_id(out.path());
    std::thread::sleep(Duration::from_millis(300));
    let part = format!("{run_id}s2");
    assert!(!shm_files(&part).is_empty(), "host b's part has files in /dev/shm while it runs");
    b.kill_group();
    wait_until(Duration::from_secs(5), "host b's sentinel cleanup", || {
        shm_files(&part).is_empty() && !b.ipc.path().join(format!("{part}.lock")).exists()
    });
    let o = wait_within(broker, "an agents-only host lost", Duration::from_secs(50));
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    let s = json(out.path(), "summary.json");
    let lost = &s["runtime"]["hosts"]["hosts"][1]["lost"];
    assert_eq!(
        s["faults"].as_array().map(Vec::len),
        Some(54),
        "host b lost mid-run ({lost}, clock {} s): {e}",
        s["wall_s"]
    );
    wait_until(Duration::from_secs(20), "host a's cleanup", || {
        entries(a.ipc.path()).iter().all(|e| e.ends_with(".out"))
    });
    assert_eq!(run_files(&run_id), Vec::<String>::new());
    assert_no_orphans(&run_id);
}

#[test]
fn a_hosts_harness_dropped_while_its_part_starts_leaves_nothing_in_dev_shm() {
    // issue 15 (hostedge): the harness's drop (SIGTERM, SIGKILL after 10 s) of a daemon whose
    // part waits in its gateway for a host that never subscribes. Host b is SIGSTOPped as soon
    // as its part takes its namespace lock, the first thing it does (so it never subscribes
    // nor answers), and host a's gateway waits for b's subscribers;
    // dropping host a then must end that wait at once (SIGTERM aborts the start-up) and leave
    // nothing of the part in /dev/shm, the SIGKILL included (the sentinel runs from before
    // the part's first file).
    let a = Host::start("a", &[]);
    let b = Host::start("b", &[]);
    let (out, ipc, dir) = (tempdir(), tempdir(), tempdir());
    let hf = hosts_file(dir.path(), "layer", &[&a, &b]);
    let mut broker = Command::new(mlcd())
        .args(["run", "--hosts", hf.to_str().unwrap(), "--no-figures", "--duration", "5", "--out"])
        .arg(out.path())
        .env("MLCD_IPC_DIR", ipc.path())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start mlcd run");
    let run_prefix = format!("r{}x", broker.id());
    // Polled tightly: the lock comes tens of milliseconds before the part's subscriber.
    let t0 = Instant::now();
    while !entries(b.ipc.path()).iter().any(|e| e.ends_with(".lock")) {
        assert!(t0.elapsed() < Duration::from_secs(30), "host b's part never started");
        std::thread::sleep(Duration::from_millis(1));
    }
    mlcd_tests::swarm::signal(b.pid(), libc::SIGSTOP);
    wait_until(Duration::from_secs(30), "host a's part in /dev/shm", || {
        run_files(&run_prefix).iter().any(|f| f.contains("s1_"))
    });
    let a_pid = a.pid();
    let nodes = mlcd_tests::swarm::children_of(a_pid).len();
    assert!(nodes <= 1, "host a's part is in its start-up (its sentinel alone): {nodes} child processes");
    let t0 = Instant::now();
    drop(a);
    let took = t0.elapsed();
    assert!(!mlcd_tests::swarm::alive(a_pid), "host a's daemon survived its drop");
    // Before the drop's SIGKILL (10 s). Not at once: host a's session to host b (stopped)
    // waits for zenoh's 3 s open timeout, to open and again to close.
    assert!(took < Duration::from_secs(9), "host a ended only with the drop's SIGKILL ({took:?})");
    eprintln!("host a's drop took {:.2} s", took.as_secs_f64());
    wait_until(Duration::from_secs(5), "no file of host a's part in /dev/shm", || {
        run_files(&run_prefix).iter().all(|f| !f.contains("s1_"))
    });
    mlcd_tests::swarm::signal(b.pid(), libc::SIGCONT);
    let _ = broker.kill();
    let _ = broker.wait();
    drop(b);
    wait_until(Duration::from_secs(10), "no file of the run in /dev/shm", || run_files(&run_prefix).is_empty());
    assert_no_orphans(&run_prefix);
}
