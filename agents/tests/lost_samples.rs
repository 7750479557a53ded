//! Lockstep must never lose a sample, and must notice if one is lost: a real iceoryx2
//! subscriber whose buffer overflows reports the gap in tick numbers as an error, while the
//! realtime reading counts it and moves on to the newest sample.

use iceoryx2::prelude::*;
use mlcd_agents::ipc::{Inbox, NodeError, Svc};
use mlcd_common::naming::{RunNamespace, ServiceLimits};
use mlcd_common::wire::JetMsg;

fn jet(tick: u64) -> JetMsg {
    JetMsg { tick, t: tick as f64, origin_ns: 0, publish_ns: 0, sender: 1, flags: 0, jet: [[0.0; 3]; 5] }
}

#[test]
fn an_overflowing_subscriber_is_reported_as_lost_samples_in_lockstep_and_counted_in_realtime() {
    let base = std::env::temp_dir().join(format!("mlcd-lost-{}", std::process::id()));
    let ns = RunNamespace::from_id(&base, "lost");
    let limits = ServiceLimits {
        max_subscribers: 4,
        max_publishers: 2,
        max_nodes: 8,
        max_listeners: 4,
        max_notifiers: 4,
        buffer: 2,
        creation_timeout_s: 5.0,
    };
    let cfg = ns.config(&limits).unwrap();
    let node = NodeBuilder::new().config(&cfg).create::<Svc>().unwrap();
    let name = ServiceName::new("mlcd/test/lost").unwrap();
    let svc = node
        .service_builder(&name)
        .publish_subscribe::<JetMsg>()
        .subscriber_max_buffer_size(2)
        .enable_safe_overflow(true)
        .create()
        .unwrap();
    let publisher = svc.publisher_builder().create().unwrap();
    let mut strict = Inbox::<JetMsg>::open(&node, &name, "agent 1".into(), 2).unwrap();
    let mut lenient = Inbox::<JetMsg>::open(&node, &name, "agent 1".into(), 2).unwrap();

    // Ticks 0 and 1 fit: no loss.
    for k in 0..2 {
        publisher.send_copy(jet(k)).unwrap();
    }
    assert_eq!(strict.drain("test", true).unwrap(), 2);
    assert_eq!(lenient.drain("test", false).unwrap(), 2);
    assert_eq!(strict.queue.iter().map(|m| m.tick).collect::<Vec<_>>(), vec![0, 1]);

    // Ticks 2..=5 into a buffer of 2: the oldest two are overwritten.
    for k in 2..6 {
        publisher.send_copy(jet(k)).unwrap();
    }
    match strict.drain("test", true) {
        Err(NodeError::SampleLost { expected, got, .. }) => assert_eq!((expected, got), (2, 4)),
        other => panic!("a lost sample must be an error in lockstep, got {other:?}"),
    }
    assert_eq!(lenient.drain("test", false).unwrap(), 2);
    assert_eq!(lenient.skipped, 2);
    assert_eq!(lenient.newest.map(|m| m.tick), Some(5));
    drop((strict, lenient, publisher, svc, node));
    let _ = std::fs::remove_dir_all(&base);
    let prefix = ns.prefix();
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        if e.file_name().to_string_lossy().starts_with(&prefix) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}
