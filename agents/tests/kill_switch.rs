//! Thread mode's SIGKILL, with a real iceoryx2 node in a real thread: the killed thread stops
//! at its next wake-up and leaves its node behind exactly as a crash would, until the
//! broker's cleanup releases it; then nothing of it remains.

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use mlcd_agents::ipc::{self, KillState, KillSwitch, NodeError, Profile, StopFlag, Svc, Woke};
use mlcd_common::naming::{RunNamespace, ServiceLimits};
use std::sync::Arc;
use std::time::{Duration, Instant};

const GUARD: Duration = Duration::from_secs(30);

fn limits() -> ServiceLimits {
    ServiceLimits {
        max_subscribers: 4,
        max_publishers: 2,
        max_nodes: 8,
        max_listeners: 4,
        max_notifiers: 4,
        buffer: 4,
        creation_timeout_s: 2.0,
    }
}

/// The states iceoryx2's `Node::list` reports for the node named `name` in this namespace.
fn listed(cfg: &Config, name: &str) -> Vec<&'static str> {
    let mut v = Vec::new();
    let _ = Node::<Svc>::list(cfg, |state| {
        let (tag, details) = match &state {
            NodeState::Alive(n) => ("alive", n.details().clone()),
            NodeState::Dead(n) => ("dead", n.details().clone()),
            _ => ("other", None),
        };
        if details.is_some_and(|d| d.name().as_str() == name) {
            v.push(tag);
        }
        CallbackProgression::Continue
    });
    v
}

fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < GUARD, "guard: {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn a_killed_thread_abandons_its_node_until_released() {
    let base = std::env::temp_dir().join(format!("mlcd-killswitch-{}", std::process::id()));
    let ns = RunNamespace::from_id(&base, &format!("ks{}", std::process::id()));
    let cfg = ns.config(&limits()).unwrap();
    let switch = Arc::new(KillSwitch::default());
    let stop = StopFlag::new().for_thread(switch.clone(), false);
    let thread_cfg = cfg.clone();
    let victim = std::thread::spawn(move || -> Result<u64, NodeError> {
        let name = NodeName::new("victim").unwrap();
        let node = NodeBuilder::new().name(&name).config(&thread_cfg).create::<Svc>().unwrap();
        let ws = WaitSetBuilder::new().create::<Svc>().unwrap();
        let _tick = ws.attach_interval(Duration::from_millis(5)).unwrap();
        let mut prof = Profile::default();
        let mut wakes = 0;
        loop {
            if ipc::wait_watching(&node, &ws, false, None, &stop, &mut prof, |_| false)?.0 == Woke::Terminate {
                return Ok(wakes);
            }
            wakes += 1;
        }
    });
    wait_for("the victim's node exists", || listed(&cfg, "victim") == ["alive"]);
    assert_eq!(switch.state(), KillState::Running);
    switch.request();
    wait_for("the victim stops at its crash point", || switch.state() == KillState::Crashed);
    // Crashed, not cleaned: its iceoryx2 node is still there. iceoryx2 even calls it alive —
    // its liveness lock belongs to this process — which is why the broker confirms thread
    // deaths from the kill switch, not from `Node::list`.
    std::thread::sleep(Duration::from_millis(20));
    assert!(!victim.is_finished(), "a crashed thread holds its node until released");
    assert_eq!(listed(&cfg, "victim"), ["alive"]);
    switch.release();
    let r = victim.join().expect("no panic");
    assert!(matches!(r, Err(NodeError::Killed { ref node }) if node == "victim"), "{r:?}");
    assert_eq!(listed(&cfg, "victim"), Vec::<&str>::new(), "released, its node is gone");
    // What any finished namespace keeps (the broker's `Namespace::remove` does the same).
    let _ = std::fs::remove_dir_all(&base);
    for e in std::fs::read_dir(mlcd_common::naming::SHM_DIR).unwrap().flatten() {
        if e.file_name().to_string_lossy().starts_with(&ns.prefix()) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

#[test]
fn a_kill_switch_that_was_never_pulled_does_nothing() {
    let switch = KillSwitch::default();
    switch.release(); // cleanup of a node that was not killed: harmless
    assert_eq!(switch.state(), KillState::Released);
    let fresh = KillSwitch::default();
    fresh.request();
    fresh.request();
    assert_eq!(fresh.state(), KillState::Requested);
}
