//! Recording (issue 14): `run.mcap` read back with the `mcap` crate, and the live view over
//! the Foxglove WebSocket protocol with a real client on loopback.

use mlcd_tests::swarm::{self, entries};
use mlcd_tests::{code, json, run, stderr, tempdir};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const GUARD: Duration = Duration::from_secs(300);

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios").join(name)
}

/// Every message of `dir/run.mcap` by topic: (log time, JSON), in file order; and the
/// channels of its summary: topic → (schema name, schema encoding, message encoding).
struct Read {
    by_topic: BTreeMap<String, Vec<(u64, Value)>>,
    channels: BTreeMap<String, (String, String, String)>,
    order: Vec<u64>,
}

fn read_mcap(dir: &Path) -> Read {
    let bytes = std::fs::read(dir.join("run.mcap")).expect("run.mcap exists");
    let summary = mcap::Summary::read(&bytes).expect("readable summary").expect("the file has a summary section");
    let mut channels = BTreeMap::new();
    for c in summary.channels.values() {
        let schema = c.schema.as_ref().expect("every channel has a schema");
        channels.insert(c.topic.clone(), (schema.name.clone(), schema.encoding.clone(), c.message_encoding.clone()));
    }
    let mut by_topic: BTreeMap<String, Vec<(u64, Value)>> = BTreeMap::new();
    let mut order = Vec::new();
    for m in mcap::MessageStream::new(&bytes).expect("message stream") {
        let m = m.expect("a valid message");
        let v: Value = serde_json::from_slice(&m.data).expect("every message is JSON");
        order.push(m.log_time);
        by_topic.entry(m.channel.topic.clone()).or_default().push((m.log_time, v));
    }
    Read { by_topic, channels, order }
}

/// docs/recording.md, "Channels": the same list for every team (the agents are arrays).
const DOCUMENTED: [&str; 11] = [
    "/scene",
    "/tracking",
    "/alpha",
    "/triangles",
    "/planner",
    "/latency",
    "/log",
    "/faults/detections",
    "/agents/pose",
    "/agents/desired",
    "/agents/state",
];

fn documented_topics() -> BTreeSet<String> {
    DOCUMENTED.iter().map(|s| s.to_string()).collect()
}

/// Agent `id`'s entry in the per-agent arrays of `/agents/state` message `st`.
fn slot(st: &Value, id: u32) -> usize {
    let ids = st["ids"].as_array().expect("ids");
    ids.iter().position(|x| x.as_u64() == Some(u64::from(id))).unwrap_or_else(|| panic!("agent {id} in {ids:?}"))
}

#[test]
fn a_short_sim_records_every_documented_channel_at_the_mcap_rate_in_time_order() {
    let dir = tempdir();
    let out = dir.path().to_str().unwrap();
    // 6 s at 10 Hz = 60 ticks; 2 Hz → a frame every 5 ticks: 12 frames (t = 0, 0.5, …, 5.5).
    let o = run(&["sim", "--duration", "6", "--mcap-hz", "2", "--out", out, "--no-figures"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let r = read_mcap(dir.path());
    let topics: BTreeSet<String> = r.channels.keys().cloned().collect();
    assert_eq!(topics, documented_topics());
    assert_eq!(r.channels["/scene"], ("foxglove.SceneUpdate".into(), "jsonschema".into(), "json".into()));
    assert_eq!(r.channels["/agents/pose"].0, "foxglove.PosesInFrame");
    assert_eq!(r.channels["/agents/desired"].0, "foxglove.PosesInFrame");
    assert_eq!(r.channels["/agents/state"].0, "mlcd.AgentStates");
    assert_eq!(r.channels["/log"].0, "foxglove.Log");
    assert_eq!(r.channels["/alpha"].0, "mlcd.Alpha");
    let count = |t: &str| r.by_topic.get(t).map_or(0, Vec::len);
    for t in
        ["/scene", "/tracking", "/alpha", "/triangles", "/planner", "/agents/pose", "/agents/desired", "/agents/state"]
    {
        assert_eq!(count(t), 12, "{t}");
    }
    // A fault-free single-process run has no latency, faults or detections.
    assert_eq!(count("/latency"), 0);
    assert_eq!(count("/log"), 0);
    assert_eq!(count("/faults/detections"), 0);
    assert_eq!(r.order.len(), 12 * 8, "8 messages a frame, whatever the team's size");
    // Log times: t_k in ns, strictly increasing per channel, never decreasing over the file.
    let scene_times: Vec<u64> = r.by_topic["/scene"].iter().map(|(t, _)| *t).collect();
    assert_eq!(scene_times, (0..12).map(|i| i * 500_000_000).collect::<Vec<u64>>());
    for (topic, msgs) in &r.by_topic {
        assert!(msgs.windows(2).all(|w| w[0].0 < w[1].0), "{topic}: log times not increasing");
    }
    assert!(r.order.windows(2).all(|w| w[0] <= w[1]), "file order is not time order");
    // The scene: 67 spheres of diameter 2ε = 0.6 m, 6 cells, the containment ball.
    let scene = &r.by_topic["/scene"][3].1;
    let e = &scene["entities"];
    assert_eq!(e[0]["id"], "vehicles");
    assert_eq!(e[0]["spheres"].as_array().map(Vec::len), Some(67));
    assert_eq!(e[0]["spheres"][0]["size"]["x"], 0.6);
    assert_eq!(e[2]["lines"][0]["points"].as_array().map(Vec::len), Some(36));
    assert_eq!(e[4]["id"], "containment");
    // Numbers agree with the CSVs: agent 67's actual position at t = 1.5 s vs agents.csv at
    // the same tick is not logged there (0.5 Hz), so compare the team error with tracking.csv.
    let tracking = std::fs::read_to_string(dir.path().join("tracking.csv")).unwrap();
    let row15: Vec<f64> = tracking.lines().nth(16).unwrap().split(',').map(|x| x.parse().unwrap()).collect();
    let msg = &r.by_topic["/tracking"][3].1;
    assert_eq!(msg["t"].as_f64(), Some(1.5));
    assert_eq!(row15[0], 1.5);
    assert_eq!(msg["err_max"].as_f64(), Some(row15[1]));
    let tri = &r.by_topic["/triangles"][0].1;
    assert_eq!(tri["sigma_min"].as_array().map(Vec::len), Some(6));
    assert_eq!(tri["lambda"].as_array().map(Vec::len), Some(6));
    let alpha = &r.by_topic["/alpha"][0].1;
    assert_eq!(alpha["raw"].as_array().map(Vec::len), Some(7));
    // The team's numbers: an array per field, one entry per agent, ids 1..=67 in order.
    let st = &r.by_topic["/agents/state"][0].1;
    assert_eq!(st["ids"], serde_json::json!((1..=67).collect::<Vec<u32>>()));
    for k in ["error", "thrust", "rotors", "faults", "state"] {
        assert_eq!(st[k].as_array().map(Vec::len), Some(67), "/agents/state.{k}");
    }
    assert_eq!(st["rotors"][66].as_array().map(Vec::len), Some(4));
    assert!(st["state"].as_array().into_iter().flatten().all(|s| s == "flying"), "{st}");
    // The poses are where the scene draws the vehicles.
    let poses = &r.by_topic["/agents/pose"][3].1;
    assert_eq!(poses["poses"].as_array().map(Vec::len), Some(67));
    assert_eq!(poses["frame_id"], "world");
    assert_eq!(poses["poses"][5]["position"], e[0]["spheres"][5]["pose"]["position"]);
    let s = json(dir.path(), "summary.json");
    let rec = &s["runtime"]["recording"];
    assert_eq!(rec["frames"], 12);
    assert_eq!(rec["queue_dropped"], 0);
    assert_eq!(rec["messages"].as_u64(), Some(r.order.len() as u64));
    assert!(std::fs::read_dir(dir.path()).unwrap().all(|e| !e.unwrap().path().to_string_lossy().ends_with(".tmp")));
}

#[test]
fn no_mcap_writes_none_and_bad_recording_flags_are_bad_input() {
    let dir = tempdir();
    let out = dir.path().to_str().unwrap();
    let o = run(&["sim", "--duration", "1", "--no-mcap", "--out", out, "--no-figures"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(!dir.path().join("run.mcap").exists());
    assert!(json(dir.path(), "summary.json").pointer("/runtime/recording").is_none());
    for (flag, value) in [("--mcap-hz", "0"), ("--mcap-hz", "-3"), ("--live", "not-an-address")] {
        let o = run(&["sim", "--duration", "1", flag, value, "--out", out, "--no-figures"]);
        assert_eq!(code(&o), 2, "{flag} {value}: {}", stderr(&o));
        assert!(stderr(&o).contains(flag), "{flag}: {}", stderr(&o));
    }
    // An address already taken: bad input before anything runs, no file left behind.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let fresh = tempdir();
    let o = run(&["sim", "--duration", "1", "--out", fresh.path().to_str().unwrap(), "--no-figures", "--live", &addr]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("--live {addr}")), "{}", stderr(&o));
    assert!(!fresh.path().join("run.mcap").exists() && !fresh.path().join("run.mcap.tmp").exists());
}

#[test]
fn a_lockstep_swarm_recording_equals_the_simulation_and_logs_a_kill_with_latency() {
    let ipc = tempdir();
    let (sim, out) = (tempdir(), tempdir());
    let sc = scenario("hex13.toml");
    let sc = sc.to_str().unwrap();
    // The reference and the swarm record the same 4 s, 2 Hz frames, agent 8's view.
    let shared = ["--duration", "4", "--mcap-hz", "2", "--agent", "8", "--no-figures"];
    let sim_dir = sim.path().to_str().unwrap();
    let o = run(&[&["sim", sc, "--out", sim_dir][..], &shared].concat());
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let out_dir = out.path().to_str().unwrap();
    let run_args = ["run", sc, "--mode", "thread", "--kill", "7@2", "--policy", "hold", "--out", out_dir];
    let args = [&run_args[..], &shared].concat();
    let o = swarm::run_guarded(ipc.path(), &args, GUARD);
    assert!(code(&o) <= 1, "{}", String::from_utf8_lossy(&o.stderr));
    let (a, b) = (read_mcap(sim.path()), read_mcap(out.path()));
    // Before the kill the lockstep swarm flew exactly like the reference: same poses, byte for byte.
    let before = |r: &Read, topic: &str| -> Vec<(u64, Value)> {
        r.by_topic[topic].iter().filter(|(t, _)| *t < 2_000_000_000).cloned().collect()
    };
    for topic in ["/agents/pose", "/agents/desired"] {
        assert_eq!(before(&a, topic), before(&b, topic), "{topic}");
    }
    assert_eq!(b.by_topic["/scene"].len(), 8);
    // The swarm adds the latency channel: one message per frame, one number per layer.
    let lat = &b.by_topic["/latency"];
    assert!(lat.len() >= 7, "{} latency messages", lat.len());
    assert!(lat.iter().all(|(_, v)| v["end_to_end_us"].as_f64().is_some_and(|x| x > 0.0)));
    // The kill is a log line at its time, and agent 7 is dead in the later frames.
    let log = &b.by_topic["/log"];
    let kill = log.iter().find(|(_, v)| v["message"].as_str().is_some_and(|m| m.contains("agent 7 killed")));
    let (t_kill, _) = kill.unwrap_or_else(|| panic!("no kill in /log: {log:?}"));
    assert!((1_900_000_000..=2_200_000_000).contains(t_kill), "kill logged at {t_kill} ns");
    assert!(log.iter().any(|(_, v)| v["message"].as_str().is_some_and(|m| m.starts_with("detected: agent 7"))));
    assert!(log.windows(2).all(|w| w[0].0 <= w[1].0));
    let last = &b.by_topic["/agents/state"].last().expect("agent states").1;
    assert_eq!(last["state"][slot(last, 7)], "dead");
    assert_eq!(last["state"][slot(last, 8)], "flying");
    let dets = b.by_topic.get("/faults/detections").cloned().unwrap_or_default();
    assert!(!dets.is_empty(), "the followers' detections of the kill");
    assert!(dets.windows(2).all(|w| w[0].0 <= w[1].0));
    assert_eq!(entries(ipc.path()), Vec::<String>::new());
    // `mlcd report` animates the run: every vehicle in both views, cells, the kill flashing.
    let o = run(&["report", out.path().to_str().unwrap(), "--agent", "8"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let svg = std::fs::read_to_string(out.path().join("formation-anim.svg")).expect("formation-anim.svg");
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    assert_eq!(svg.matches("<title>agent ").count(), 2 * 13, "13 vehicles in two views");
    assert_eq!(svg.matches("<polygon").count(), 2 * 6, "hex13's 6 cells in two views");
    assert!(svg.contains("<animate attributeName=\"cx\""));
    assert_eq!(svg.matches(">kill agent 7</text>").count(), 2, "the kill flashes in both views");
}

#[test]
fn the_live_view_streams_the_scene_to_a_foxglove_websocket_client() {
    use tungstenite::client::IntoClientRequest;
    let ipc = tempdir();
    let out = tempdir();
    // A free loopback port.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let sc = scenario("hex13.toml");
    let args = [
        "run",
        sc.to_str().unwrap(),
        "--agent",
        "8",
        "--duration",
        "6",
        "--mode",
        "thread",
        "--clock",
        "realtime",
        "--no-mcap",
        "--mcap-hz",
        "5",
        "--out",
        out.path().to_str().unwrap(),
        "--no-figures",
        "--live",
        &addr,
    ];
    let mut child = swarm::command(ipc.path(), &args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("mlcd starts");
    let t0 = Instant::now();
    let mut ws = loop {
        let mut req = format!("ws://{addr}").into_client_request().unwrap();
        req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().unwrap());
        match tungstenite::connect(req) {
            Ok((ws, resp)) => {
                let proto = resp.headers().get("Sec-WebSocket-Protocol").and_then(|h| h.to_str().ok());
                assert_eq!(proto, Some("foxglove.websocket.v1"));
                break ws;
            }
            Err(_) => {
                assert!(child.try_wait().unwrap().is_none(), "mlcd ended before the client could connect");
                assert!(t0.elapsed() < GUARD, "deadlock guard: no live server on {addr}");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    };
    let text = |ws: &mut tungstenite::WebSocket<_>| -> Value {
        match ws.read().expect("a message") {
            tungstenite::Message::Text(t) => serde_json::from_str(t.as_str()).expect("JSON"),
            m => panic!("expected text, got {m:?}"),
        }
    };
    let info = text(&mut ws);
    assert_eq!(info["op"], "serverInfo");
    let adv = text(&mut ws);
    assert_eq!(adv["op"], "advertise");
    let chans = adv["channels"].as_array().expect("channels");
    assert_eq!(chans.len(), DOCUMENTED.len());
    let scene = chans.iter().find(|c| c["topic"] == "/scene").expect("a /scene channel");
    assert_eq!(scene["schemaName"], "foxglove.SceneUpdate");
    assert_eq!(scene["encoding"], "json");
    let sub = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 42, "channelId": scene["id"]}]});
    ws.send(tungstenite::Message::text(sub.to_string())).unwrap();
    let mut scenes = 0;
    let mut last_t = None;
    while scenes < 3 {
        assert!(t0.elapsed() < GUARD, "deadlock guard: no scene received");
        match ws.read() {
            Ok(tungstenite::Message::Binary(b)) => {
                assert_eq!(b[0], 0x01, "message data opcode");
                assert_eq!(u32::from_le_bytes(b[1..5].try_into().unwrap()), 42, "our subscription id");
                let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
                assert!(last_t.is_none_or(|l| t > l), "log times increase");
                last_t = Some(t);
                let v: Value = serde_json::from_slice(&b[13..]).expect("scene JSON");
                assert_eq!(v["entities"][0]["spheres"].as_array().map(Vec::len), Some(13));
                scenes += 1;
            }
            Ok(_) => {}
            Err(e) => panic!("the live stream ended after {scenes} scenes: {e}"),
        }
    }
    drop(ws);
    while child.try_wait().expect("waitable").is_none() {
        assert!(t0.elapsed() < GUARD, "deadlock guard: mlcd run did not end");
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = child.wait_with_output().unwrap();
    assert!(code(&o) <= 1, "{}", String::from_utf8_lossy(&o.stderr));
    let s = json(out.path(), "summary.json");
    let rec = &s["runtime"]["recording"];
    assert_eq!(rec["live"]["clients"], 1, "{rec}");
    assert!(rec["live"]["sent"].as_u64().is_some_and(|n| n >= 3), "{rec}");
    assert!(rec["queue_dropped"].is_u64(), "drops are counted: {rec}");
    assert_eq!(rec["lossless"], false);
    assert!(!out.path().join("run.mcap").exists());
}
