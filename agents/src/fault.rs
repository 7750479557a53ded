//! What a node does about dead sources (issue 5): per input, whether it is dead, whether its
//! stream is contiguous again after a restart, and the ghost that replaces it meanwhile.
//!
//! A dead leader's *ghost* is its last received jet continued by
//! [`HoldExtrapolator`](mlcd_common::faults::HoldExtrapolator), stepped once per planner tick
//! from the tick of that last jet. Every node that needs the ghost (its followers, physics)
//! builds it from the same last sample and steps it the same number of times, so they all
//! agree on it without any extra traffic.

use crate::spec::FaultSeen;
use mlcd_common::faults::HoldExtrapolator;
use mlcd_common::jet::Jet3;
use mlcd_common::wire::JetMsg;

/// The fault state of one input stream.
#[derive(Debug, Clone, Default)]
pub struct SourceState {
    /// Announced dead (and not yet announced back).
    pub dead: bool,
    /// Announced back (restart) but no message of the expected tick seen yet.
    pub rejoining: bool,
    ghost: Option<(HoldExtrapolator, u64)>,
}

impl SourceState {
    /// The stream cannot be waited for: its data of a tick is replaced by the ghost when absent.
    pub fn ghosting(&self) -> bool {
        self.dead || self.rejoining
    }

    /// Real data of the expected tick arrived: a rejoining stream is contiguous again.
    pub fn got_real(&mut self) {
        if self.rejoining {
            self.rejoining = false;
            self.ghost = None;
        }
    }

    /// The ghost's jet at tick `k`, built from `last` (the newest message received, or a
    /// seed: [`mlcd_common::faults::Reference`]) the first time. `None` when there is no
    /// ghost yet and no sample to build it from: the caller must wait or seed it, never fly
    /// a made-up (zero) jet.
    pub fn ghost(&mut self, last: Option<&JetMsg>, k: u64, omega: f64, period: f64) -> Option<Jet3> {
        match last {
            Some(m) => Some(self.ghost_from(m, k, omega, period)),
            None => self.step_ghost(k),
        }
    }

    /// [`SourceState::ghost`] given a sample (the ghost is built from `last` only the first
    /// time).
    pub fn ghost_from(&mut self, last: &JetMsg, k: u64, omega: f64, period: f64) -> Jet3 {
        let (h, at) = self.ghost.get_or_insert_with(|| (HoldExtrapolator::new(&last.jet3(), omega, period), last.tick));
        while *at < k {
            h.step();
            *at += 1;
        }
        *h.jet()
    }

    fn step_ghost(&mut self, k: u64) -> Option<Jet3> {
        let (h, at) = self.ghost.as_mut()?;
        while *at < k {
            h.step();
            *at += 1;
        }
        Some(*h.jet())
    }
}

/// Fault notices acted upon, for the node's profile.
#[derive(Debug, Default, Clone)]
pub struct Seen(pub Vec<FaultSeen>);

impl Seen {
    /// Records that this node acted on the death of `target` at tick `tick`.
    pub fn push(&mut self, target: Option<u32>, tick: u64, how: &str) {
        self.0.push(FaultSeen { target, ns: mlcd_common::wire::monotonic_ns(), tick, how: how.into() });
    }

    /// As JSON for `Profile::extra`.
    pub fn json(&self) -> serde_json::Value {
        serde_json::to_value(&self.0).unwrap_or_default()
    }
}

/// `Σ_j w_j p_j` over jets (reweighted composition; zero weights skipped).
pub fn compose(weights: &[f64], jets: &[Jet3]) -> Jet3 {
    let mut out = Jet3::default();
    for (w, j) in weights.iter().zip(jets) {
        if *w != 0.0 {
            out.add_scaled(*w, j);
        }
    }
    out
}
