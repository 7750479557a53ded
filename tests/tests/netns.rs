//! The separate-hosts harness (issue 15): test hosts in their own network and mount
//! namespaces ([`mlcd_tests::netns::TestHost`]), the delaying TCP relay
//! ([`mlcd_tests::relay::Relay`]) and the raw zenoh round trip (`mlcd bench zenoh`) between them.
//!
//! Needs root, iproute2 and util-linux (CI runs as root; `.ci/run` installs the tools): a test
//! that cannot set its hosts up fails saying so, it does not skip. After every test no
//! namespace, veth or process of it is left ([`finish`]).

use mlcd_tests::netns::{hosts_file, link_exists, netns_exists, TestHost};
use mlcd_tests::relay::{Delay, Relay, SplitMix64};
use mlcd_tests::{assert_same_csvs, code, run, stderr, stdout, tempdir};
use serde_json::Value;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::{Duration, Instant};

const GUARD: Duration = Duration::from_secs(120);

/// Every test here that starts a host, a daemon or traffic takes this lock, so that none
/// runs beside another in this binary. The delay tests need it: the relay's threads, the
/// pings and two hosts' 69 processes share the same two cores, and anything running
/// meanwhile shows up as extra delay. A lockstep run across hosts beside the latency test
/// once made its undelayed cross-host hop 3.9 ms at p50 and hid the 2 ms delay in that
/// noise. CI later saw the undelayed end to end at 6.3 ms at p50 with lighter tests, which
/// did not take the lock then, free to set up namespaces and ping beside it (not shown to be
/// the cause: the relay test itself changed too, see `bench_across`).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}
const PORT: u16 = 7447;

/// Drops the hosts and checks that nothing of them is left: namespace, veth, process.
fn finish(hosts: Vec<TestHost>) {
    let made: Vec<(String, String, Vec<i32>)> =
        hosts.iter().map(|h| (h.netns().to_string(), h.veth().to_string(), h.pids())).collect();
    drop(hosts);
    for (ns, veth, pids) in made {
        assert!(!netns_exists(&ns), "the namespace {ns} is left");
        assert!(!link_exists(&veth), "the veth {veth} is left");
        for p in pids {
            assert!(gone(p), "process {p} of {ns} is left");
        }
    }
}

/// Whether process `p` no longer runs: gone, or a zombie that a handle the test still holds
/// will reap (not an orphan: it runs nothing).
fn gone(p: i32) -> bool {
    let stat = std::fs::read_to_string(format!("/proc/{p}/stat")).unwrap_or_default();
    stat.is_empty() || stat.rsplit(')').next().is_some_and(|rest| rest.trim_start().starts_with('Z'))
}

/// Starts `mlcd bench zenoh --role pong --listen tcp/ADDR:7447` in `host`.
fn pong(host: &TestHost, key: &str) -> mlcd_tests::netns::HostProcess {
    host.spawn_mlcd(&["bench", "zenoh", "--role", "pong", "--listen", &host.endpoint(PORT), "--key", key])
}

/// Runs the ping in `host` towards `endpoint` and returns its JSON report, checked against
/// `mlcd schema bench-zenoh`.
fn ping(host: &TestHost, endpoint: &str, key: &str, extra: &[&str]) -> Value {
    let dir = tempdir();
    let json = dir.path().join("bench-zenoh.json");
    let json_s = json.to_str().expect("utf-8 path");
    let mut args = vec!["bench", "zenoh", "--role", "ping", "--connect", endpoint, "--key", key, "--json", json_s];
    args.extend_from_slice(extra);
    let p = host.spawn_mlcd(&args);
    let o = p.wait_output(GUARD).unwrap_or_else(|| panic!("the ping in {} did not end within {GUARD:?}", host.name()));
    assert_eq!(code(&o), 0, "ping from {} to {endpoint}: {}\n{}", host.name(), stdout(&o), stderr(&o));
    eprintln!("{}", stdout(&o));
    let text = std::fs::read_to_string(&json).unwrap_or_else(|e| panic!("{}: {e}", json.display()));
    let v: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", json.display()));
    let o = run(&["schema", "bench-zenoh"]);
    assert_eq!(code(&o), 0, "mlcd schema bench-zenoh: {}", stderr(&o));
    let schema: Value = serde_json::from_str(&stdout(&o)).expect("the schema is JSON");
    let validator = jsonschema::validator_for(&schema).expect("a valid JSON Schema");
    let errors: Vec<String> = validator.iter_errors(&v).map(|e| format!("{}: {e}", e.instance_path())).collect();
    assert!(errors.is_empty(), "bench-zenoh.json does not validate: {errors:?}");
    let mut broken = v.clone();
    broken["sent"] = "three hundred".into();
    assert!(!validator.is_valid(&broken), "a broken bench-zenoh.json validates");
    v
}

fn f(v: &Value, path: &str) -> f64 {
    v.pointer(path).and_then(Value::as_f64).unwrap_or_else(|| panic!("{path} missing in {v}"))
}

#[test]
fn relay_delays_every_chunk_and_keeps_the_order() {
    let _serial = serial();
    // An echo server on loopback, the relay in front of it with 2 ms ± 0.5 ms.
    let echo = TcpListener::bind("127.0.0.1:0").expect("bind the echo server");
    let target = echo.local_addr().expect("echo address");
    std::thread::spawn(move || {
        if let Ok((mut s, _)) = echo.accept() {
            let mut buf = [0u8; 4096];
            while let Ok(n) = s.read(&mut buf) {
                if n == 0 || s.write_all(&buf[..n]).is_err() {
                    break;
                }
            }
        }
    });
    let delay = Delay::new(Duration::from_millis(2), Duration::from_micros(500));
    let relay =
        Relay::start("127.0.0.1:0".parse::<SocketAddr>().expect("addr"), target, delay).expect("start the relay");
    let mut c = TcpStream::connect(relay.addr()).expect("connect to the relay");
    c.set_nodelay(true).expect("nodelay");
    c.set_read_timeout(Some(Duration::from_secs(10))).expect("timeout");
    let mut rtts = Vec::new();
    // Messages one at a time, then a burst written back to back: both must come back intact
    // and in order.
    for i in 0u32..50 {
        let t0 = Instant::now();
        c.write_all(&i.to_le_bytes()).expect("write");
        let mut b = [0u8; 4];
        c.read_exact(&mut b).expect("read the echo");
        assert_eq!(u32::from_le_bytes(b), i, "message {i} came back wrong");
        rtts.push(t0.elapsed());
    }
    let burst: Vec<u8> = (0u32..2000).flat_map(u32::to_le_bytes).collect();
    for chunk in burst.chunks(40) {
        c.write_all(chunk).expect("write the burst");
    }
    let mut back = vec![0u8; burst.len()];
    c.read_exact(&mut back).expect("read the burst");
    assert!(back == burst, "the burst came back out of order or altered");
    let st = relay.stats();
    assert_eq!(st.connections, 1);
    assert_eq!(st.out_of_order, 0);
    assert_eq!(st.bytes[0], 50 * 4 + burst.len() as u64, "bytes client → target");
    assert_eq!(st.bytes[1], st.bytes[0], "bytes target → client");
    let min = st.min_applied.expect("chunks were relayed");
    assert!(min >= Duration::from_micros(1500), "a chunk was delayed only {min:?} (2 ms − 0.5 ms at least)");
    // Each round trip crosses the relay twice: ≥ 2 × 1.5 ms.
    let rtt_min = rtts.iter().min().copied().unwrap_or_default();
    assert!(rtt_min >= Duration::from_millis(3), "round trip {rtt_min:?} < 2 × 1.5 ms");
    // The jitter is seeded: the same seed draws the same delays, another seed others, all
    // within 2 ms ± 0.5 ms.
    let draws = |seed: u64| {
        let mut r = SplitMix64::new(seed);
        (0..100).map(|_| Delay { seed, ..delay }.draw(&mut r)).collect::<Vec<_>>()
    };
    assert_eq!(draws(7), draws(7));
    assert_ne!(draws(7), draws(8));
    assert!(draws(7).iter().all(|d| *d >= Duration::from_micros(1500) && *d <= Duration::from_micros(2500)));
}

#[test]
fn dev_shm_is_private_to_each_host() {
    let _serial = serial();
    let (a, b) = (TestHost::new("a"), TestHost::new("b"));
    let name = format!("mlcd-netns-probe-{}", std::process::id());
    let o = a.run("sh", &["-c", &format!("echo a > /dev/shm/{name} && mkdir -p /tmp/mlcd-ipc/{name}")]);
    assert!(o.status.success(), "writing in a's /dev/shm: {}", String::from_utf8_lossy(&o.stderr));
    assert!(a.shm_files().contains(&name), "a does not see its own file: {:?}", a.shm_files());
    assert!(!b.shm_files().contains(&name), "b sees a's /dev/shm file");
    assert!(!std::path::Path::new("/dev/shm").join(&name).exists(), "the root namespace sees a's /dev/shm file");
    assert!(a.path("/tmp/mlcd-ipc").join(&name).is_dir(), "a does not see its /tmp/mlcd-ipc");
    assert!(!b.path("/tmp/mlcd-ipc").join(&name).exists(), "b sees a's /tmp/mlcd-ipc");
    assert!(!std::path::Path::new("/tmp/mlcd-ipc").join(&name).exists(), "root sees a's /tmp/mlcd-ipc");
    // The processes of a host run in its network namespace, with its address only.
    let o = b.run("ip", &["-o", "-4", "addr", "show"]);
    let addrs = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(addrs.contains(&b.addr().to_string()) && !addrs.contains(&a.addr().to_string()), "b's addresses: {addrs}");
    finish(vec![a, b]);
}

#[test]
fn zenoh_round_trip_between_two_hosts_over_the_veth() {
    let _serial = serial();
    let (a, b) = (TestHost::new("a"), TestHost::new("b"));
    let _pong = pong(&a, "veth");
    let v = ping(&b, &a.endpoint(PORT), "veth", &["--count", "300"]);
    assert_eq!(v["sent"], 300);
    assert_eq!(v["answered"], 300, "every ping answered over the veth: {v}");
    assert_eq!(v["lost"], 0);
    let p50 = f(&v, "/round_trip_us/p50");
    assert!(
        p50 > 0.0 && p50 <= f(&v, "/round_trip_us/p99") && f(&v, "/round_trip_us/p99") <= f(&v, "/round_trip_us/max")
    );
    eprintln!("veth round trip: p50 {p50} µs, p99 {} µs", f(&v, "/round_trip_us/p99"));
    // The pong has no host in common with b but the link: through b's address only.
    finish(vec![a, b]);
}

#[test]
fn relay_delay_of_2ms_adds_about_4ms_to_the_round_trip() {
    let _serial = serial();
    let (a, b) = (TestHost::new("a"), TestHost::new("b"));
    let _pong = pong(&a, "delay");
    let direct = ping(&b, &a.endpoint(PORT), "delay", &["--count", "300"]);
    let target = SocketAddr::from((a.addr(), PORT));
    let delay = Delay::new(Duration::from_millis(2), Duration::from_micros(500));
    let relay = Relay::start(SocketAddr::from((b.gateway(), 0)), target, delay).expect("start the relay");
    let delayed = ping(&b, &relay.endpoint(), "delay", &["--count", "300"]);
    let (d0, d1) = (f(&direct, "/round_trip_us/p50"), f(&delayed, "/round_trip_us/p50"));
    eprintln!("round trip p50: direct {d0} µs, through the relay (2 ms ± 0.5 ms) {d1} µs: +{} µs", d1 - d0);
    // Applied: each way crosses the relay once, ≥ 1.5 ms each, about 2 ms.
    assert!(d1 - d0 >= 2500.0, "the relay's delay is not applied: +{} µs", d1 - d0);
    assert!(d1 - d0 <= 15_000.0, "far more than 2 × 2 ms added: +{} µs", d1 - d0);
    assert!(f(&delayed, "/round_trip_us/p50") >= 3000.0);
    // In order, nothing lost: every ping answered in time, no late answer.
    assert_eq!(delayed["answered"], 300, "{delayed}");
    assert_eq!(delayed["late"], 0, "{delayed}");
    let st = relay.stats();
    assert!(st.connections >= 1 && st.chunks[0] >= 300 && st.chunks[1] >= 300, "{st:?}");
    assert_eq!(st.out_of_order, 0);
    assert!(st.min_applied.is_some_and(|m| m >= Duration::from_micros(1500)), "{st:?}");
    // Where the kernel has netem, the same delay on the veth itself (this kernel may not).
    if b.try_netem(Duration::from_millis(2), Duration::from_micros(500)) {
        let netem = ping(&b, &a.endpoint(PORT), "delay", &["--count", "300"]);
        let d2 = f(&netem, "/round_trip_us/p50");
        eprintln!("netem 2 ms ± 0.5 ms on b's link (one way): p50 {d2} µs");
        assert!(d2 - d0 >= 1500.0, "netem's delay is not applied: +{} µs", d2 - d0);
    } else {
        eprintln!("this kernel has no netem qdisc: the relay was used");
    }
    drop(relay);
    finish(vec![a, b]);
}

#[test]
fn link_down_for_2s_then_up_the_ping_recovers() {
    let _serial = serial();
    let (a, b) = (TestHost::new("a"), TestHost::new("b"));
    let _pong = pong(&a, "cut");
    let dir = tempdir();
    let json = dir.path().join("bench-zenoh.json");
    let json_s = json.to_str().expect("utf-8 path");
    let args = [
        "bench",
        "zenoh",
        "--role",
        "ping",
        "--connect",
        &a.endpoint(PORT),
        "--key",
        "cut",
        "--count",
        "800",
        "--interval-ms",
        "10",
        "--timeout-ms",
        "300",
        "--json",
        json_s,
    ];
    let mut p = b.spawn_mlcd(&args);
    // Wait until the ping measures, then cut b's link for 2 s.
    if let Err(seen) = p.wait_for_line("measuring", GUARD) {
        panic!("the ping never started measuring: {seen:?}");
    }
    std::thread::sleep(Duration::from_millis(500));
    b.link_down();
    std::thread::sleep(Duration::from_secs(2));
    b.link_up();
    let o = p.wait_output(GUARD).expect("the ping ends");
    assert_eq!(code(&o), 0, "{}\n{}", stdout(&o), stderr(&o));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).expect("bench-zenoh.json")).expect("json");
    eprintln!("{v}");
    assert!(v["lost"].as_u64().is_some_and(|l| l > 0), "the cut lost no ping: is the link really cut? {v}");
    assert!(f(&v, "/longest_gap_s") >= 1.5, "no gap of about 2 s without answers: {v}");
    assert!(
        v["answered_after_last_loss"].as_u64().is_some_and(|n| n >= 50),
        "the ping did not recover after the link came back: {v}"
    );
    finish(vec![a, b]);
}

#[test]
fn a_panicking_test_leaves_no_namespace_veth_or_process() {
    let _serial = serial();
    let mut names = None;
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let h = TestHost::new("doomed");
        // A process and its grandchild, as a daemon and its nodes would be.
        let p = h.spawn("sh", &["-c", "sleep 300 & exec sleep 301"]);
        std::thread::sleep(Duration::from_millis(200));
        let pids = h.pids();
        names = Some((h.netns().to_string(), h.veth().to_string(), pids.clone()));
        std::mem::forget(p); // even a leaked handle must not leave the process behind
        assert!(pids.len() >= 2, "the host runs its two processes: {pids:?}");
        panic!("the test fails here");
    }));
    assert!(r.is_err());
    let (ns, veth, pids) = names.expect("the host was set up");
    assert!(!netns_exists(&ns), "the namespace {ns} is left");
    assert!(!link_exists(&veth), "the veth {veth} is left");
    std::thread::sleep(Duration::from_millis(100));
    for p in pids {
        // Gone, or a zombie of the leaked handle (no longer running).
        assert!(gone(p), "process {p} of {ns} is left");
    }
}

#[test]
fn hosts_file_is_the_issue_format() {
    let t = hosts_file("auto", &[("a", "tcp/127.0.0.1:7447"), ("b", "tcp/127.0.0.1:7448")]);
    assert_eq!(
        t,
        "placement = \"auto\"\n\n[[hosts]]\nname = \"a\"\nendpoint = \"tcp/127.0.0.1:7447\"\n\n[[hosts]]\nname = \"b\"\nendpoint = \"tcp/127.0.0.1:7448\"\n"
    );
}

#[test]
fn bench_zenoh_refuses_bad_flags_with_exit_2() {
    for (args, names) in [
        (&["bench", "zenoh", "--connect", "nope"][..], "--connect \"nope\""),
        (&["bench", "zenoh", "--connect", "udp/127.0.0.1:7447"][..], "only tcp/"),
        (&["bench", "zenoh", "--connect", "tcp/127.0.0.1:7447", "--size", "3"][..], "--size 3"),
        (&["bench", "zenoh", "--connect", "tcp/127.0.0.1:7447", "--count", "0"][..], "--count"),
        (&["bench", "zenoh", "--connect", "tcp/127.0.0.1:7447", "--key", "a/*"][..], "--key"),
        (&["bench", "zenoh", "--role", "ping"][..], "--connect"),
    ] {
        let o = run(args);
        assert_eq!(code(&o), 2, "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(names), "{args:?}: the message does not name {names}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{args:?}: {}", stderr(&o));
    }
}

/// Starts `mlcd host --name NAME --listen tcp/ADDR:7447` in `host` and waits for its
/// "listening" line.
fn daemon(host: &TestHost) -> mlcd_tests::netns::HostProcess {
    let mut d = host.spawn_mlcd(&["host", "--name", host.name(), "--listen", &host.endpoint(PORT)]);
    if let Err(seen) = d.wait_for_line("listening on", GUARD) {
        panic!("mlcd host in {} did not listen: {seen:?}", host.name());
    }
    d
}

/// `mlcd run --hosts HF ARGS…` from the root namespace (the broker's site: it reaches every
/// host over the bridge), namespaces under `ipc`, under a deadlock guard.
fn run_across(
    hf: &std::path::Path,
    ipc: &std::path::Path,
    out: &std::path::Path,
    args: &[&str],
) -> std::process::Output {
    let mut c = std::process::Command::new(mlcd_tests::mlcd());
    c.args(["run", "--hosts"]).arg(hf).args(["--no-figures", "--out"]).arg(out).args(args);
    c.env("MLCD_IPC_DIR", ipc).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
    let mut child = c.spawn().expect("start mlcd run");
    let t0 = Instant::now();
    while child.try_wait().expect("waitable").is_none() {
        if t0.elapsed() > GUARD {
            let _ = child.kill();
            panic!("deadlock guard: mlcd run --hosts did not end within {GUARD:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().expect("output")
}

/// Lockstep with every node on separate hosts (own netns, private /dev/shm; only zenoh over
/// the veth between them) writes the same CSVs as `mlcd sim`; afterwards no host has a file
/// of the run in its /dev/shm or a process but its daemon.
fn lockstep_in_separate_hosts(scenario: Option<&str>, placement: &str, names: &[&str], duration: &str) {
    let hosts: Vec<TestHost> = names.iter().map(|n| TestHost::new(n)).collect();
    let daemons: Vec<_> = hosts.iter().map(daemon).collect();
    let (sim, out, ipc, dir) = (tempdir(), tempdir(), tempdir(), tempdir());
    let eps: Vec<String> = hosts.iter().map(|h| h.endpoint(PORT)).collect();
    let entries: Vec<(&str, &str)> = hosts.iter().zip(&eps).map(|(h, e)| (h.name(), e.as_str())).collect();
    let hf = dir.path().join("hosts.toml");
    std::fs::write(&hf, hosts_file(placement, &entries)).expect("write the hosts file");
    let sim_out = sim.path().to_str().expect("utf-8");
    let mut sim_args = vec!["sim", "--duration", duration, "--no-figures", "--out", sim_out];
    let mut args = vec!["--duration", duration];
    if let Some(s) = scenario {
        sim_args.insert(1, s);
        args.insert(0, s);
    }
    let o = run(&sim_args);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let o = run_across(&hf, ipc.path(), out.path(), &args);
    assert_eq!(code(&o), 0, "mlcd run --hosts across {names:?} failed: {}", stderr(&o));
    assert_same_csvs(
        sim.path(),
        out.path(),
        &format!("the run across separate hosts {names:?} ({placement}), the reference mlcd sim"),
    );
    let s = mlcd_tests::json(out.path(), "summary.json");
    assert_eq!(s["runtime"]["complete"], true);
    let h = &s["runtime"]["hosts"]["hosts"];
    for (k, host) in hosts.iter().enumerate() {
        assert_eq!(h[k]["name"], host.name());
        assert!(h[k]["nodes"].as_array().is_some_and(|n| !n.is_empty()), "host {} ran no node: {h}", host.name());
    }
    assert!(s["runtime"]["hosts"]["crossing_edges"].as_u64().is_some_and(|c| c > 0));
    // Each host's part ends and cleans its private /dev/shm; only the daemon lives on.
    let run_id = s["runtime"]["run_id"].as_str().expect("run_id").to_string();
    for (host, d) in hosts.iter().zip(&daemons) {
        mlcd_tests::swarm::wait_until(Duration::from_secs(20), "the host's cleanup", || {
            host.shm_files().iter().all(|f| !f.contains(&run_id)) && host.pids() == vec![d.id()]
        });
        assert_eq!(host.shm_files(), Vec::<String>::new(), "{}'s /dev/shm after the run", host.name());
    }
    assert!(mlcd_tests::swarm::entries(ipc.path()).is_empty(), "the broker's namespace is left");
    drop(daemons);
    finish(hosts);
}

#[test]
fn lockstep_across_two_separate_hosts_by_layer_equals_the_reference_simulation() {
    let _serial = serial();
    lockstep_in_separate_hosts(None, "layer", &["a", "b"], "2");
}

#[test]
fn lockstep_across_three_separate_hosts_auto_equals_the_reference_simulation() {
    let _serial = serial();
    let hex13 = concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/hex13.toml");
    lockstep_in_separate_hosts(Some(hex13), "auto", &["a", "b", "c"], "3");
}

/// `mlcd bench latency --hosts HF scenarios/hex13.toml` from the root namespace: its
/// `bench-latency-hosts.json` and the run's `summary.json`.
fn bench_across(hf: &std::path::Path) -> (Value, Value) {
    let (out, ipc) = (tempdir(), tempdir());
    let mut c = std::process::Command::new(mlcd_tests::mlcd());
    c.args(["bench", "latency", "--hosts"]).arg(hf).args(["--rate", "50", "--duration", "3", "--samples", "200"]);
    // hex13 (7 leaders on a, 6 followers on b), not the paper's 67: with 67 agents the two
    // hosts' bursts overlap on the two cores when nothing delays them, and the delay lets a
    // finish before b starts, so the end to end grew by only 0.4–0.9 × the delay (CI once
    // failed at 807 µs); with 13 it grows by 0.9 × (1776–1821 µs in three runs).
    c.arg(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/hex13.toml"));
    c.arg("--out").arg(out.path()).env("MLCD_IPC_DIR", ipc.path());
    let o = c.output().expect("run mlcd bench latency --hosts");
    assert_eq!(code(&o), 0, "mlcd bench latency --hosts: {}", stderr(&o));
    eprintln!("{}", stdout(&o));
    (
        mlcd_tests::json(out.path(), "bench-latency-hosts.json"),
        mlcd_tests::json(&out.path().join("hosts-run"), "summary.json"),
    )
}

/// How many times the critical path planner → layer 1 → … → layer L → physics goes from
/// host `from` to host `to`, from the run's own placement (every layer on one host).
fn crossings_on_the_path(summary: &Value, from: &str, to: &str) -> usize {
    let hosts = summary["runtime"]["hosts"]["hosts"].as_array().expect("runtime.hosts");
    let site = |node: &str| -> String {
        let h = hosts.iter().find(|h| h["nodes"].as_array().is_some_and(|n| n.iter().any(|x| x == node)));
        h.and_then(|h| h["name"].as_str()).unwrap_or_else(|| panic!("{node} ran on no host")).to_string()
    };
    let agents = summary["formation"]["agents"].as_array().expect("formation.agents");
    let layers = agents.iter().filter_map(|a| a["layer"].as_u64()).max().expect("layers");
    let mut path = vec![site("planner")];
    for l in 1..=layers {
        let on: std::collections::BTreeSet<String> = agents
            .iter()
            .filter(|a| a["layer"].as_u64() == Some(l))
            .map(|a| site(&format!("agent-{}", a["id"])))
            .collect();
        assert_eq!(on.len(), 1, "layer {l} is split over hosts {on:?}: the path is not one line");
        path.extend(on);
    }
    path.push(site("physics"));
    path.windows(2).filter(|w| w[0] == from && w[1] == to).count()
}

#[test]
fn a_relay_delay_of_2ms_grows_the_latency_by_about_the_delay_per_crossing_on_the_path() {
    let _serial = serial();
    let (a, b) = (TestHost::new("a"), TestHost::new("b"));
    let _daemons = (daemon(&a), daemon(&b));
    let dir = tempdir();
    let write = |name: &str, b_endpoint: &str| {
        let p = dir.path().join(format!("hosts-{name}.toml"));
        let a_ep = a.endpoint(PORT);
        std::fs::write(&p, hosts_file("layer", &[("a", &a_ep), ("b", b_endpoint)])).expect("write the hosts file");
        p
    };
    // Everything that goes to b's daemon (from the broker and from a) goes through the relay;
    // what b sends to a goes straight to a's daemon.
    let delay = Delay::new(Duration::from_millis(2), Duration::from_micros(500));
    let relay = Relay::start(SocketAddr::from((b.gateway(), 0)), SocketAddr::from((b.addr(), PORT)), delay)
        .expect("start the relay");
    let (straight, relayed) = (write("direct", &b.endpoint(PORT)), write("relay", &relay.endpoint()));
    // Two runs of each, alternated, and the lesser p50 of each kind: both hosts, the relay and
    // this harness share two cores, and one burst of load in a single run moves its p50 by
    // hundreds of µs. The least of two runs is the run that load disturbed least.
    let (mut direct, mut delayed) = (Vec::new(), Vec::new());
    let mut summary = Value::Null;
    for _ in 0..2 {
        direct.push(bench_across(&straight).0);
        let (d, s) = bench_across(&relayed);
        delayed.push(d);
        summary = s;
    }
    assert_eq!(relay.stats().out_of_order, 0);
    // Layer placement: leaders and planner/physics on a, the followers on b, which lead nobody:
    // every crossing edge goes a → b, through the relay.
    let edges_b = &summary["runtime"]["hosts"]["hosts"][1]["edges_out"];
    assert_eq!(edges_b.as_array().map(Vec::len), Some(0), "b leads someone on a: {edges_b}");
    let crossings = crossings_on_the_path(&summary, "a", "b");
    assert!(crossings >= 1, "no delayed crossing on the path");
    let d = 2000.0; // µs
    let g = |runs: &[Value], k: &str| runs.iter().map(|v| f(v, &format!("/{k}/p50"))).fold(f64::INFINITY, f64::min);
    let (e0, e1) = (g(&direct, "end_to_end"), g(&delayed, "end_to_end"));
    let (c0, c1) = (g(&direct, "cross_host_hop"), g(&delayed, "cross_host_hop"));
    let (l0, l1) = (g(&direct, "local_hop"), g(&delayed, "local_hop"));
    eprintln!(
        "through the relay (2 ms ± 0.5 ms, {crossings} delayed crossing(s) on the path): end to end p50 \
         {e0:.0} → {e1:.0} µs (+{:.0}), cross-host hop p50 {c0:.0} → {c1:.0} µs (+{:.0}), local hop p50 \
         {l0:.0} → {l1:.0} µs",
        e1 - e0,
        c1 - c0
    );
    let want = d * crossings as f64;
    assert!(
        (0.5 * want..=2.0 * want).contains(&(e1 - e0)),
        "end to end grew by {:.0} µs, expected about {want:.0} µs ({crossings} × 2 ms), within [0.5, 2]×",
        e1 - e0
    );
    // Each cross-host hop crosses the relay once.
    assert!(
        (0.5 * d..=2.0 * d).contains(&(c1 - c0)),
        "the cross-host hop grew by {:.0} µs, expected about 2000 µs, within [0.5, 2]×",
        c1 - c0
    );
    // The raw zenoh round trip to b crosses the relay both ways; to a it does not.
    let z = |runs: &[Value], k: usize| g(runs, &format!("raw_zenoh/{k}/round_trip_us"));
    assert!(z(&delayed, 1) - z(&direct, 1) >= 2.0 * 1500.0, "the relay did not delay b's round trip");
    drop(relay);
    drop(_daemons);
    finish(vec![a, b]);
}
