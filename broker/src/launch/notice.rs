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
//! the same wait. In realtime nothing is held: nodes apply notices at once and answer all the
//! same. Kills whose effective tick is below the lockstep window (t < window/rate) cannot be
//! held back (the planner publishes its first `window` ticks without acks): they take effect
//! at the first tick the broker can still reach.

use super::services::Services;
use super::supervise::Supervisor;
use mlcd_common::formation::Formation;
use mlcd_common::wire::{node_code, AppliedMsg};
use std::collections::BTreeMap;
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
    pub fn waiting_for(&mut self, f: &Formation, sup: &Supervisor, seq: u64) -> Result<Option<u32>, NoticeError> {
        let mut live = vec![node_code(None, true)];
        if !sup.planner_down {
            live.push(node_code(None, false));
        }
        live.extend(f.ids.iter().zip(&sup.dead).filter(|(_, d)| !**d).map(|(&id, _)| node_code(Some(id), false)));
        // A replacement never saw the notices sent before it started.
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
        let late = live.into_iter().find(|&c| seq > started_after(c) && self.seen.get(&c).copied().unwrap_or(0) < seq);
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
}

/// The highest tick the broker may acknowledge now (lockstep): `None` holds every ack —
/// a death is being confirmed or a notice is not yet applied everywhere, or the next kill
/// is so close that even the oldest unacknowledged tick would let the planner reach it.
/// Without the exact harness (realtime), no bound.
pub fn ack_bound<S: mlcd_agents::ipc::Transport>(
    f: &Formation,
    sup: &Supervisor,
    applied: &mut Applied,
    svc: &Services<S>,
    window: u64,
) -> Result<Option<u64>, NoticeError> {
    if sup.exact.is_none() {
        return Ok(Some(u64::MAX));
    }
    if sup.busy() || sup.faults.iter().any(|r| r.pending()) {
        return Ok(None);
    }
    applied.drain(svc)?;
    if sup.notice_seq > 0 && applied.waiting_for(f, sup, sup.notice_seq)?.is_some() {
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
