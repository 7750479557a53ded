//! The exact fault harness (issue 10.1): the notice/applied protocol that makes a lockstep
//! fault take effect at exactly the tick it names.
//!
//! For a kill at time T the effective tick is k = the first tick with t_k ≥ T
//! ([`effective_tick`]). The broker
//! 1. withholds acks so that the planner never publishes tick k before the kill is done
//!    ([`ack_bound`]: an ack of tick a lets the planner publish up to a + window, so at most
//!    k − window − 1 is acknowledged);
//! 2. once tick k − 1 is recorded, kills (SIGKILL / the thread kill switch) — the victim has
//!    then published exactly the ticks < k — and confirms the death as before
//!    ([`super::supervise::Supervisor::check`]);
//! 3. sends the notice `ControlMsg { kind: AGENT_DEAD, target, tick: k, seq }` (seq = 1, 2, …);
//! 4. waits until every live node (planner, physics, live agents) has answered with an
//!    [`AppliedMsg`] of seq ≥ that seq — they have switched to the new rule for tick k and
//!    opened their new subscriptions, which therefore receive tick k — and only then
//!    releases the acks.
//!
//! Restart's `AGENT_ALIVE` (and the `AGENT_DEAD` notices repeated to a replacement) go through
//! the same wait.
//!
//! Notices in flight are bounded ([`Outbox`]): every node's control subscriber holds only
//! `limits.buffer` messages and drops the oldest beyond, so a burst of deaths (a lost host's
//! 54 agents, a restart repeating every dead agent to its replacement) would lose notices and
//! the nodes that missed one would wait forever for a dead agent's jets. The supervisor sends
//! notice s only once every live node has applied s − [`in_flight`]; the rest wait in order. In realtime nothing is held: nodes apply notices at once and answer all the
//! same. Kills whose effective tick is below the lockstep window (t < window/rate) cannot be
//! held back (the planner publishes its first `window` ticks without acks): they take effect
//! at the first tick the broker can still reach.

use super::services::Services;
use super::supervise::Supervisor;
use mlcd_common::formation::Formation;
use mlcd_common::wire::ControlMsg;
use mlcd_common::wire::{node_code, AppliedMsg};
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

/// How long the broker waits for every node to apply a notice before the run fails (a node
/// that never answers is named).
pub const APPLIED_TIMEOUT: Duration = Duration::from_secs(30);

/// The first tick k with t_k = k / rate ≥ `at`.
pub fn effective_tick(at: f64, rate: f64) -> u64 {
    (at * rate - 1e-9).ceil().max(0.0) as u64
}

/// What every node has applied, from the applied topic.
#[derive(Debug, Default)]
pub struct Applied {
    seen: BTreeMap<u32, u64>,
    since: Option<(u64, Instant)>,
}

/// A node's name from its [`node_code`].
fn node_name(code: u32) -> String {
    match code {
        0 => "planner".into(),
        1 => "physics".into(),
        c => format!("agent {}", c - 2),
    }
}

/// Why the broker cannot tell whether a fault notice has been applied everywhere.
#[derive(Debug, thiserror::Error)]
pub enum NoticeError {
    /// The applied-notice subscriber failed.
    #[error("receive applied notices: {0}")]
    Receive(String),
    /// A live node did not answer within [`APPLIED_TIMEOUT`].
    #[error("{node} has not applied fault notice {seq} within {} s", APPLIED_TIMEOUT.as_secs())]
    NotApplied {
        /// The node that did not answer.
        node: String,
        /// The notice.
        seq: u64,
    },
}

impl Applied {
    /// Receives every answer available.
    pub fn drain<S: mlcd_agents::ipc::Transport>(&mut self, svc: &Services<S>) -> Result<(), NoticeError> {
        while let Some(s) = svc.applied_sub.receive().map_err(|e| NoticeError::Receive(format!("{e:?}")))? {
            let m: AppliedMsg = *s.payload();
            let e = self.seen.entry(m.node).or_default();
            *e = (*e).max(m.seq);
        }
        Ok(())
    }

    /// The first live node (planner unless it is down, physics, every agent not dead) that
    /// has not yet applied notice `seq`; errors once it has been waited for longer than
    /// [`APPLIED_TIMEOUT`].
    pub fn waiting_for(&mut self, live: &[(u32, u64)], seq: u64) -> Result<Option<u32>, NoticeError> {
        let late =
            live.iter().find(|&&(c, after)| seq > after && self.seen.get(&c).copied().unwrap_or(0) < seq).map(|l| l.0);
        match late {
            None => self.since = None,
            Some(c) => {
                let since = match self.since {
                    Some((s, t)) if s == seq => t,
                    _ => {
                        let now = Instant::now();
                        self.since = Some((seq, now));
                        now
                    }
                };
                if since.elapsed() > APPLIED_TIMEOUT {
                    return Err(NoticeError::NotApplied { node: node_name(c), seq });
                }
            }
        }
        Ok(late)
    }

    /// The newest notice every live node has applied (a replacement counts the notices sent
    /// before it started as applied).
    pub fn applied_by_all(&self, live: &[(u32, u64)]) -> u64 {
        live.iter().map(|&(c, after)| self.seen.get(&c).copied().unwrap_or(0).max(after)).min().unwrap_or(u64::MAX)
    }
}

/// The live nodes that must apply notices, by [`node_code`], each with the newest notice
/// sent before it started (0 unless it is a replacement, which never saw those): physics,
/// the planner unless it is down, every agent not dead.
pub fn live_nodes(f: &Formation, sup: &Supervisor) -> Vec<(u32, u64)> {
    let mut live = vec![node_code(None, true)];
    if !sup.planner_down {
        live.push(node_code(None, false));
    }
    live.extend(f.ids.iter().zip(&sup.dead).filter(|(_, d)| !**d).map(|(&id, _)| node_code(Some(id), false)));
    let started_after = |c: u32| {
        sup.faults
            .iter()
            .filter(|r| r.ready_ns.is_some())
            .filter(|r| match r.target {
                mlcd_agents::NodeKind::Agent(id) => node_code(Some(id), false) == c,
                mlcd_agents::NodeKind::Planner => node_code(None, false) == c,
                _ => false,
            })
            .map(|r| r.ready_seq)
            .max()
            .unwrap_or(0)
    };
    live.into_iter().map(|c| (c, started_after(c))).collect()
}

/// How many notices may be sent beyond the newest one every live node has applied: half the
/// control subscribers' buffer (`limits.buffer`), leaving room for START and STOP.
pub fn in_flight(buffer: usize) -> u64 {
    (buffer / 2).max(1) as u64
}

/// Control messages the supervisor has issued and not yet sent, in order; each with the
/// index of its fault record (its `notice_ns` is stamped when it goes out).
#[derive(Debug, Default)]
pub struct Outbox {
    queue: VecDeque<(Option<usize>, ControlMsg)>,
}

impl Outbox {
    /// Queues `m` (after everything queued before).
    pub fn push(&mut self, fault: Option<usize>, m: ControlMsg) {
        self.queue.push_back((fault, m));
    }

    /// Whether nothing waits.
    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }

    /// The next message that may go now that every live node has applied notice `applied`
    /// (a message without a notice number goes as soon as it is first), or `None`.
    pub fn next(&mut self, applied: u64, in_flight: u64) -> Option<(Option<usize>, ControlMsg)> {
        let &(_, m) = self.queue.front()?;
        if m.seq > 0 && m.seq > applied.saturating_add(in_flight) {
            return None;
        }
        self.queue.pop_front()
    }
}

/// What the supervisor still waits for before ticks may go on, or `None` when it is settled:
/// a death to be confirmed (and its replacement ready, under `restart`), a notice to be sent,
/// or a live node ([`live_nodes`]) to apply the last notice. Both the lockstep ack bound
/// ([`ack_bound`]) and the start of the clock after kills at t = 0
/// ([`Supervisor::unsettled`]) wait on it. Errors when a live node has not answered within
/// [`APPLIED_TIMEOUT`].
pub fn unsettled<S: mlcd_agents::ipc::Transport>(
    f: &Formation,
    sup: &mut Supervisor,
    svc: &Services<S>,
) -> Result<Option<String>, NoticeError> {
    if sup.busy() || sup.faults.iter().any(|r| r.pending()) {
        return Ok(Some("the death to be confirmed (and its replacement ready)".into()));
    }
    if !sup.outbox.is_empty() {
        return Ok(Some("its notice to be sent".into()));
    }
    sup.applied.drain(svc)?;
    if sup.notice_seq == 0 {
        return Ok(None);
    }
    let live = live_nodes(f, sup);
    let seq = sup.notice_seq;
    Ok(sup.applied.waiting_for(&live, seq)?.map(|c| format!("{} to apply notice {seq}", node_name(c))))
}

/// The highest tick the broker may acknowledge now (lockstep): `None` holds every ack —
/// a death is being confirmed or a notice is not yet applied everywhere, or the next kill
/// is so close that even the oldest unacknowledged tick would let the planner reach it.
/// Without the exact harness (realtime), no bound.
pub fn ack_bound<S: mlcd_agents::ipc::Transport>(
    f: &Formation,
    sup: &mut Supervisor,
    svc: &Services<S>,
    window: u64,
) -> Result<Option<u64>, NoticeError> {
    if sup.exact.is_none() {
        return Ok(Some(u64::MAX));
    }
    if unsettled(f, sup, svc)?.is_some() {
        return Ok(None);
    }
    Ok(match sup.next_kill_tick() {
        Some(k) => k.checked_sub(window + 1),
        None => Some(u64::MAX),
    })
}

#[cfg(test)]
mod tests {
    use super::effective_tick;

    #[test]
    fn a_kill_takes_effect_at_the_first_tick_at_or_after_its_time() {
        assert_eq!(effective_tick(10.0, 10.0), 100);
        assert_eq!(effective_tick(10.01, 10.0), 101);
        assert_eq!(effective_tick(0.0, 10.0), 0);
        assert_eq!(effective_tick(5.1, 10.0), 51, "5.1 × 10 rounds to 51.000000000000004");
    }
}

#[cfg(test)]
mod outbox_tests {
    use super::*;

    fn notice(seq: u64) -> ControlMsg {
        ControlMsg { kind: mlcd_common::wire::control::AGENT_DEAD, target: seq as u32, tick: 0, ns: 0, seq }
    }

    #[test]
    fn the_outbox_keeps_at_most_in_flight_notices_beyond_what_all_applied() {
        let mut o = Outbox::default();
        for s in 1..=6 {
            o.push(Some(s as usize), notice(s));
        }
        let lim = in_flight(9);
        assert_eq!(lim, 4);
        let sent: Vec<u64> = std::iter::from_fn(|| o.next(0, lim)).map(|(_, m)| m.seq).collect();
        assert_eq!(sent, [1, 2, 3, 4], "nothing applied yet: four in flight");
        assert!(o.next(1, lim).is_some_and(|(i, m)| i == Some(5) && m.seq == 5));
        assert!(o.next(1, lim).is_none(), "6 waits until 2 is applied everywhere");
        assert!(o.next(2, lim).is_some());
        assert!(o.is_empty());
    }

    #[test]
    fn a_message_without_a_notice_number_waits_its_turn_but_not_for_acks() {
        let mut o = Outbox::default();
        o.push(None, notice(5));
        o.push(None, ControlMsg { seq: 0, ..notice(0) });
        assert!(o.next(0, 4).is_none(), "5 is beyond 0 + 4");
        assert_eq!(o.next(1, 4).map(|(_, m)| m.seq), Some(5));
        assert_eq!(o.next(1, 4).map(|(_, m)| m.seq), Some(0));
    }
}
