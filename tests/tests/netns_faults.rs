//! Faults across hosts that really are separate (issue 15): each `mlcd host` daemon in a
//! [`TestHost`] of its own (network namespace, veth on a private bridge, private tmpfs
//! `/dev/shm` and `/tmp/mlcd-ipc`), the broker in the root namespace; only zenoh over the
//! veths passes between them. The same faults as `hosts_faults.rs` (127.0.0.1 daemons), plus
//! what only separate hosts can show: a cut link, and each host's own `/dev/shm`.
//!
//! Needs root, iproute2 and util-linux, as `netns.rs` (CI runs as root): a test that cannot
//! set its hosts up fails saying so, it does not skip. The tests of this binary take one lock
//! (each runs ≈ 70 processes on 2 cores, and the link cut is timed); another binary's hosts
//! get their own bridge and subnet (`mlcd_tests::netns`), so they may run beside these.
//! After every test: no file in any host's `/dev/shm`, no process in any host but its
//! daemon (then none at all), no namespace or veth left.

use mlcd_tests::netns::{hosts_file, link_exists, netns_exists, HostProcess, TestHost};
use mlcd_tests::swarm::wait_until;
use mlcd_tests::{assert_same_csvs, code, json, run, stderr, tempdir};
use serde_json::Value;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const PORT: u16 = 7447;
const GUARD: Duration = Duration::from_secs(120);

static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// `mlcd host` in `host`, its namespaces under the host's private `/tmp/mlcd-ipc` (so the
/// nodes' logs a fault keeps are not in its `/dev/shm`); returns once it listens.
fn daemon(host: &TestHost) -> HostProcess {
    let mut c = host.command(mlcd_tests::mlcd());
    c.args(["host", "--name", host.name(), "--listen", &host.endpoint(PORT)]);
    c.env("MLCD_IPC_DIR", "/tmp/mlcd-ipc").stdout(Stdio::piped()).stderr(Stdio::inherit());
    let mut d = host.spawn_command(c);
    if let Err(seen) = d.wait_for_line("listening on", GUARD) {
        panic!("mlcd host in {} did not listen: {seen:?}", host.name());
    }
    d
}

/// Hosts `a` (leaders, planner, physics) and `b` (the followers) by layer, each with its
/// daemon, and the hosts file.
struct Two {
    hosts: Vec<TestHost>,
    daemons: Vec<HostProcess>,
    _dir: tempfile::TempDir,
    file: std::path::PathBuf,
}

fn two_hosts() -> Two {
    let hosts = vec![TestHost::new("a"), TestHost::new("b")];
    let daemons: Vec<HostProcess> = hosts.iter().map(daemon).collect();
    let dir = tempdir();
    let eps: Vec<String> = hosts.iter().map(|h| h.endpoint(PORT)).collect();
    let file = dir.path().join("hosts.toml");
    std::fs::write(&file, hosts_file("layer", &[("a", &eps[0]), ("b", &eps[1])])).expect("write the hosts file");
    Two { hosts, daemons, _dir: dir, file }
}

/// Starts `mlcd run --hosts HF --no-figures --out OUT ARGS…` in the root namespace (the
/// broker reaches the hosts over the bridge), its stderr into `OUT.broker.err` (removed by [`wait_run`]).
fn start_run(hf: &Path, ipc: &Path, out: &Path, args: &[&str]) -> (Child, std::path::PathBuf) {
    let err = out.with_extension("broker.err");
    let f = std::fs::File::create(&err).expect("the broker's stderr file");
    let child = Command::new(mlcd_tests::mlcd())
        .args(["run", "--hosts"])
        .arg(hf)
        .args(["--no-figures", "--out"])
        .arg(out)
        .args(args)
        .env("MLCD_IPC_DIR", ipc)
        .stdout(Stdio::null())
        .stderr(f)
        .spawn()
        .expect("start mlcd run --hosts");
    (child, err)
}

/// Waits for the broker under the deadlock guard; its exit code and stderr.
fn wait_run(mut child: Child, err: &Path) -> (i32, String) {
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("waitable") {
            break s;
        }
        if t0.elapsed() > GUARD {
            let _ = child.kill();
            let _ = child.wait();
            let text = read(err);
            let _ = std::fs::remove_file(err);
            panic!("deadlock guard: mlcd run --hosts did not end within {GUARD:?}: {text}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    // The file sits beside the output tempdir, which removes only itself.
    let text = read(err);
    let _ = std::fs::remove_file(err);
    (status.code().unwrap_or(-1), text)
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_default()
}

/// After a run: every host's `/dev/shm` empty and no process in it but its daemon (if it
/// lives); then the daemons are stopped and nothing of the hosts is left.
fn finish(two: Two, run_id: &str) {
    let Two { hosts, mut daemons, .. } = two;
    for (h, d) in hosts.iter().zip(daemons.iter_mut()) {
        let daemon = if d.try_wait().is_none() { vec![d.id()] } else { Vec::new() };
        let what = format!("{}'s cleanup of run {run_id} (its /dev/shm empty, only its daemon)", h.name());
        wait_until(Duration::from_secs(20), &what, || h.shm_files().is_empty() && h.pids() == daemon);
        assert_eq!(h.shm_files(), Vec::<String>::new(), "{}'s /dev/shm after the run", h.name());
    }
    drop(daemons);
    let made: Vec<(String, String)> = hosts.iter().map(|h| (h.netns().to_string(), h.veth().to_string())).collect();
    drop(hosts);
    for (ns, veth) in made {
        assert!(!netns_exists(&ns), "the namespace {ns} is left");
        assert!(!link_exists(&veth), "the veth {veth} is left");
    }
}

/// `summary.json` validates against `mlcd schema summary` (its `runtime.hosts.hosts[k].link`
/// included), and a broken `link` does not.
fn assert_valid_summary(s: &Value) {
    let o = run(&["schema", "summary"]);
    assert_eq!(code(&o), 0, "mlcd schema summary: {}", stderr(&o));
    let schema: Value = serde_json::from_str(&mlcd_tests::stdout(&o)).expect("the schema is JSON");
    let validator = jsonschema::validator_for(&schema).expect("a valid JSON Schema");
    let errors: Vec<String> = validator.iter_errors(s).map(|e| format!("{}: {e}", e.instance_path())).collect();
    assert!(errors.is_empty(), "summary.json does not validate: {errors:?}");
    let mut broken = s.clone();
    broken["runtime"]["hosts"]["hosts"][1]["link"]["longest_silence_s"] = "long".into();
    assert!(!validator.is_valid(&broken), "a summary.json with a broken link validates");
}

fn run_id(s: &Value) -> String {
    s["runtime"]["run_id"].as_str().expect("runtime.run_id").to_string()
}

#[test]
fn a_2s_link_cut_stalls_lockstep_which_resumes_with_the_csvs_of_sim_and_records_the_stall() {
    let _serial = serial();
    let two = two_hosts();
    let (sim, out, ipc) = (tempdir(), tempdir(), tempdir());
    // Long enough that the run still steps when the link comes back (≈ 27 ms a simulated
    // second across two hosts, README "Across hosts").
    let duration = "300";
    let o = run(&["sim", "--duration", duration, "--no-figures", "--out", sim.path().to_str().expect("utf-8")]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let (mut broker, err) = start_run(&two.file, ipc.path(), out.path(), &["--duration", duration]);
    wait_until(Duration::from_secs(60), "the run to start", || out.path().join("services.json").exists());
    std::thread::sleep(Duration::from_millis(500));
    let b = &two.hosts[1];
    let t_cut = Instant::now();
    b.link_down();
    std::thread::sleep(Duration::from_secs(2));
    b.link_up();
    let cut = t_cut.elapsed();
    assert!(broker.try_wait().expect("waitable").is_none(), "the run ended during the cut: {}", read(&err));
    let (rc, e) = wait_run(broker, &err);
    assert_eq!(rc, 0, "the run did not survive the 2 s cut: {e}");
    assert_same_csvs(sim.path(), out.path(), "a run across hosts whose link was cut for 2 s");
    let s = json(out.path(), "summary.json");
    assert_eq!(s["runtime"]["complete"], true);
    assert_valid_summary(&s);
    let hs = &s["runtime"]["hosts"]["hosts"];
    assert!(hs[1].get("lost").is_none(), "b was taken for lost: {}", hs[1]);
    let link = &hs[1]["link"];
    let stalls = link["stalls"].as_array().unwrap_or_else(|| panic!("b's link stalls are not recorded: {}", hs[1]));
    let longest = link["longest_silence_s"].as_f64().expect("longest_silence_s");
    eprintln!(
        "link of b cut for {cut:?}: b's longest silence {longest} s, stalls {stalls:?}; a's link: {}",
        hs[0]["link"]
    );
    let lease = 6.0; // broker/src/hosts/link.rs LEASE_MS
    assert!(
        stalls.iter().any(|st| st["resumed"] == true && st["silent_s"].as_f64().is_some_and(|d| d >= 1.5)),
        "no stall of about 2 s recorded for b: {link}"
    );
    assert!((1.5..lease).contains(&longest), "b's longest silence {longest} s, not about the 2 s cut: {link}");
    // a's link stayed up: no silence as long as the cut.
    let a_longest = hs[0]["link"]["longest_silence_s"].as_f64().expect("a's longest_silence_s");
    assert!(a_longest < 1.5, "a's link was silent {a_longest} s though only b's was cut: {}", hs[0]["link"]);
    finish(two, &run_id(&s));
}

#[test]
fn a_remote_agent_kill_in_a_separate_host_gives_the_csv_bytes_of_the_same_kill_on_one_host() {
    let _serial = serial();
    let two = two_hosts();
    let (one, out, ipc) = (tempdir(), tempdir(), tempdir());
    let fault = ["--duration", "8", "--kill", "20@5"];
    let mut args = vec!["run", "--no-figures", "--out", one.path().to_str().expect("utf-8")];
    args.extend_from_slice(&fault);
    let o = run(&args);
    assert_eq!(code(&o), 0, "one host: {}", stderr(&o));
    let (broker, err) = start_run(&two.file, ipc.path(), out.path(), &fault);
    let (rc, e) = wait_run(broker, &err);
    assert_eq!(rc, 0, "across separate hosts: {e}");
    assert_same_csvs(one.path(), out.path(), "--kill 20@5 on host b");
    let s = json(out.path(), "summary.json");
    let hosts = s["runtime"]["hosts"]["hosts"].as_array().expect("runtime.hosts.hosts");
    assert!(hosts[1]["nodes"].as_array().is_some_and(|n| n.iter().any(|x| x == "agent-20")), "agent 20 not on b");
    let f = &s["faults"][0];
    assert_eq!((f["target"].as_u64(), f["kind"].as_str()), (Some(20), Some("kill")), "{f}");
    assert_eq!(f["broker"]["confirmed_by"], "iceoryx2 on its host", "{f}");
    // b keeps the nodes' logs after a fault, in its private /tmp/mlcd-ipc, not /dev/shm.
    let id = run_id(&s);
    let logs = two.hosts[1].path(format!("/tmp/mlcd-ipc/{id}s2.out/logs"));
    wait_until(Duration::from_secs(20), "b's logs of the run", || logs.is_dir());
    finish(two, &id);
}

#[test]
fn a_remote_hosts_daemon_sigkilled_mid_run_is_a_lost_host_the_run_survives_and_its_dev_shm_is_emptied() {
    let _serial = serial();
    let mut two = two_hosts();
    let out = tempdir();
    let ipc = tempdir();
    // Realtime: physics and the leaders on a (by layer), b's 54 followers lost with its
    // daemon become crash faults and the run flies on to its end.
    let (broker, err) = start_run(&two.file, ipc.path(), out.path(), &["--clock", "realtime", "--duration", "8"]);
    wait_until(Duration::from_secs(60), "the run to start", || out.path().join("services.json").exists());
    std::thread::sleep(Duration::from_secs(1));
    let t_kill = Instant::now();
    two.daemons[1].kill();
    let (rc, e) = wait_run(broker, &err);
    eprintln!("the run ended {:.1} s after b's daemon was SIGKILLed", t_kill.elapsed().as_secs_f64());
    assert_eq!(rc, 0, "the run did not survive the loss of b: {e}");
    assert!(e.contains("host b is gone"), "{e}");
    let s = json(out.path(), "summary.json");
    assert_eq!(s["runtime"]["complete"], true, "{}", s["runtime"]);
    let b = &s["runtime"]["hosts"]["hosts"][1];
    let lost = b["lost"]["nodes"].as_array().unwrap_or_else(|| panic!("b's loss is not recorded: {b}"));
    assert_eq!(lost.len(), 54, "{b}");
    let faults = s["faults"].as_array().expect("faults");
    assert_eq!(faults.len(), 54, "one fault per lost node");
    assert!(faults.iter().all(|f| f["kind"] == "crash"), "{faults:?}");
    let last = b["link"]["stalls"].as_array().and_then(|v| v.last().cloned()).expect("b's link stall");
    assert_eq!(last["resumed"], false, "{b}");
    // Nobody is left in b to clean its /dev/shm but the part's sentinel: it did.
    let id = run_id(&s);
    let log = two.hosts[1].path(format!("/tmp/mlcd-ipc/{id}s2.out/logs/sentinel.log"));
    wait_until(Duration::from_secs(20), "b's sentinel to clean up", || read(&log).contains("cleaned"));
    eprintln!("{}", read(&log));
    finish(two, &id);
}

#[test]
fn a_link_cut_longer_than_the_lease_is_a_lost_host_named_by_the_run() {
    let _serial = serial();
    let two = two_hosts();
    let (out, ipc) = (tempdir(), tempdir());
    let (mut broker, err) = start_run(&two.file, ipc.path(), out.path(), &["--duration", "300"]);
    wait_until(Duration::from_secs(60), "the run to start", || out.path().join("services.json").exists());
    std::thread::sleep(Duration::from_millis(500));
    // a runs physics: its loss ends the run (docs/hosts.md), so the test need not wait for the
    // policy to fly 54 followers on.
    let a = &two.hosts[0];
    a.link_down();
    let t_cut = Instant::now();
    // The broker says so on stderr when it takes a for lost.
    let mut lost = None;
    while t_cut.elapsed() < Duration::from_secs(12) && lost.is_none() {
        lost = read(&err).contains("host a is gone").then(|| t_cut.elapsed());
        std::thread::sleep(Duration::from_millis(20));
    }
    let lost = lost.unwrap_or_else(|| {
        a.link_up();
        panic!("a was not lost within 12 s of the cut: {}", read(&err))
    });
    // A host that does not come back does not hang the run: the link stays down until the
    // run ends (under a guard).
    let mut ended = None;
    while t_cut.elapsed() < Duration::from_secs(45) && ended.is_none() {
        ended = broker.try_wait().expect("waitable").map(|_| t_cut.elapsed());
        std::thread::sleep(Duration::from_millis(20));
    }
    a.link_up();
    let (rc, e) = wait_run(broker, &err);
    let ended = ended.unwrap_or_else(|| panic!("the run did not end within 45 s of the cut, a's link down: {e}"));
    eprintln!(
        "a's link cut: the broker took a for lost {:.2} s later, the run ended {:.2} s after the cut",
        lost.as_secs_f64(),
        ended.as_secs_f64()
    );
    assert_eq!(rc, 1, "{e}");
    assert!(e.contains("host a is gone") && e.contains("physics"), "{e}");
    // Not before the lease (6 s, less the last beat's 0.1 s) ran out: a 2 s cut survives.
    assert!(lost >= Duration::from_millis(5500), "a was lost {lost:?} after the cut, before the 6 s lease");
    let s = json(out.path(), "summary.json");
    assert_eq!(s["runtime"]["complete"], false);
    let h = &s["runtime"]["hosts"]["hosts"][0];
    assert!(h["lost"]["after_s"].as_f64().is_some(), "a's loss is not recorded: {h}");
    let last = h["link"]["stalls"].as_array().and_then(|v| v.last().cloned()).unwrap_or_else(|| panic!("{h}"));
    assert_eq!(last["resumed"], false, "{h}");
    assert!(last["silent_s"].as_f64().is_some_and(|d| d >= 5.5), "{h}");
    // a's daemon lost the broker's token too: it stopped and cleaned its part, and lives on.
    let id = run_id(&s);
    finish(two, &id);
}

#[test]
fn a_separate_hosts_start_up_failure_leaves_no_file_in_any_hosts_dev_shm_within_seconds() {
    // issue 15 (hostedge): host b's daemon runs from a copy of mlcd deleted once it listens,
    // so its part cannot start (its sentinel cannot be executed) and the broker fails the
    // start-up. Host a's part, whose gateway waits for host b's subscribers, must be removed
    // at once (the broker's liveliness token goes), not after the gateway's 30 s match
    // timeout: within 5 s each host's own /dev/shm is empty and only its daemon runs there.
    let _serial = serial();
    let hosts = vec![TestHost::new("a"), TestHost::new("b")];
    let bin = tempdir();
    let exe = bin.path().join("mlcd");
    std::fs::copy(mlcd_tests::mlcd(), &exe).expect("copy mlcd");
    let mut c = hosts[1].command(&exe);
    c.args(["host", "--name", "b", "--listen", &hosts[1].endpoint(PORT)]);
    c.env("MLCD_IPC_DIR", "/tmp/mlcd-ipc").stdout(Stdio::piped()).stderr(Stdio::inherit());
    let mut db = hosts[1].spawn_command(c);
    if let Err(seen) = db.wait_for_line("listening on", GUARD) {
        panic!("mlcd host in b did not listen: {seen:?}");
    }
    std::fs::remove_file(&exe).expect("delete the copy");
    let daemons = vec![daemon(&hosts[0]), db];
    let dir = tempdir();
    let file = dir.path().join("hosts.toml");
    let eps: Vec<String> = hosts.iter().map(|h| h.endpoint(PORT)).collect();
    std::fs::write(&file, hosts_file("layer", &[("a", &eps[0]), ("b", &eps[1])])).expect("write the hosts file");
    let (out, ipc) = (tempdir(), tempdir());
    let (broker, err) = start_run(&file, ipc.path(), out.path(), &["--duration", "5"]);
    let (rc, e) = wait_run(broker, &err);
    assert_eq!(rc, 1, "{e}");
    assert!(e.contains("host b") && e.contains("No such file"), "{e}");
    let t0 = Instant::now();
    for (h, d) in hosts.iter().zip(&daemons) {
        let what = format!("{}'s cleanup after the start-up failure (its /dev/shm empty, only its daemon)", h.name());
        wait_until(Duration::from_secs(5), &what, || h.shm_files().is_empty() && h.pids() == vec![d.id()]);
    }
    eprintln!("both hosts clean {:.2} s after the broker's end", t0.elapsed().as_secs_f64());
    finish(Two { hosts, daemons, _dir: dir, file }, "(start-up failure)");
}
