//! A node's view of one input stream, without the port: the received messages in tick order,
//! the newest one, and the rule that detects lost samples. The shell receives from the
//! iceoryx2 subscriber and pushes each message here; the pure steps read it.
//!
//! The rule (also the physics node's, through [`crate::ipc::Inbox::drain`]): every message must bring the tick
//! after the previous one. Lockstep (`strict`): a gap is a lost sample, an error. Realtime:
//! gaps are counted as skipped and only the newest message matters. After a fault
//! (`lenient`: the source died, or this node rejoined a run) gaps are accepted and messages
//! older than the next expected tick are dropped.

use crate::ipc::{NodeError, Ticked};
use std::collections::VecDeque;

/// One input stream's received messages.
#[derive(Debug, Clone)]
pub struct Feed<T: Ticked> {
    /// Human name of the source (for messages).
    pub from: String,
    next: u64,
    /// Received, not yet consumed, in tick order (only when `keep`).
    pub queue: VecDeque<T>,
    /// The newest message received.
    pub newest: Option<T>,
    /// Messages skipped over (realtime).
    pub skipped: u64,
    /// Gaps accepted, older messages dropped (see the module docs).
    pub lenient: bool,
    /// Keep every message in `queue` (lockstep, replay), not only the newest.
    pub keep: bool,
}

impl<T: Ticked> Feed<T> {
    /// An empty feed from `from`.
    pub fn new(from: String, keep: bool) -> Self {
        Self { from, next: 0, queue: VecDeque::new(), newest: None, skipped: 0, lenient: false, keep }
    }

    /// One received message. `strict`: a gap is an error (lockstep).
    pub fn push(&mut self, node: &str, m: T, strict: bool) -> Result<(), NodeError> {
        if self.lenient && m.tick() < self.next {
            return Ok(());
        }
        if m.tick() != self.next && !self.lenient {
            if strict || m.tick() < self.next {
                return Err(NodeError::SampleLost {
                    node: node.to_string(),
                    from: self.from.clone(),
                    expected: self.next,
                    got: m.tick(),
                });
            }
            self.skipped += m.tick() - self.next;
        }
        self.next = m.tick() + 1;
        self.newest = Some(m);
        if self.keep {
            self.queue.push_back(m);
        }
        Ok(())
    }

    /// Drops queued messages older than `tick` and, when lenient, expects nothing older.
    pub fn skip_to(&mut self, tick: u64) {
        while self.queue.front().is_some_and(|m| m.tick() < tick) {
            self.queue.pop_front();
        }
        if self.lenient {
            self.next = self.next.max(tick);
        }
    }

    /// The tick of the oldest unconsumed message.
    pub fn front_tick(&self) -> Option<u64> {
        self.queue.front().map(|m| m.tick())
    }

    /// Whether the message of tick `k` can no longer come (replay): a newer one arrived and
    /// none of tick `k` is queued — it was lost (a subscriber buffer overflowed).
    pub fn gone(&self, k: u64) -> bool {
        self.newest.is_some_and(|m| m.tick() > k) && !self.queue.iter().any(|m| m.tick() == k)
    }

    /// The queued message of tick `k` (replay), dropping the older ones; `None` while it has
    /// not arrived.
    pub fn take_at(&mut self, k: u64) -> Option<T> {
        self.skip_to(k);
        self.queue.front().filter(|m| m.tick() == k).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mlcd_common::jet::JET_ORDERS;
    use mlcd_common::wire::JetMsg;

    fn m(tick: u64) -> JetMsg {
        JetMsg { tick, t: 0.0, origin_ns: 0, publish_ns: 0, sender: 0, flags: 0, jet: [[0.0; 3]; JET_ORDERS] }
    }

    #[test]
    fn a_lockstep_gap_is_a_lost_sample_a_realtime_gap_is_counted() {
        let mut a = Feed::new("agent 1".into(), true);
        a.push("me", m(0), true).expect("first");
        let e = a.push("me", m(2), true).expect_err("gap");
        assert!(e.to_string().contains("expected tick 1, received tick 2"), "{e}");
        let mut b = Feed::new("agent 1".into(), false);
        b.push("me", m(0), false).expect("first");
        b.push("me", m(3), false).expect("gap accepted");
        assert_eq!((b.skipped, b.newest.map(|m| m.tick), b.queue.len()), (2, Some(3), 0));
        b.lenient = true;
        b.push("me", m(1), false).expect("older dropped");
        assert_eq!(b.newest.map(|m| m.tick), Some(3));
    }

    #[test]
    fn take_at_finds_the_recorded_sample_and_drops_older_ones() {
        let mut a = Feed::new("agent 1".into(), true);
        for k in [0, 1, 3] {
            a.push("me", m(k), false).expect("push");
        }
        assert_eq!(a.take_at(1).map(|m| m.tick), Some(1));
        assert_eq!(a.take_at(2).map(|m| m.tick), None, "tick 2 never came");
        assert_eq!(a.take_at(3).map(|m| m.tick), Some(3));
        assert_eq!(a.take_at(4).map(|m| m.tick), None, "not yet");
    }
}
