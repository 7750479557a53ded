//! The fault-free reference jets of the formation (issue 15, hostedge; moved here from the
//! physics step in session 9 so that agents use the very same code): what a node ghosts an
//! agent from when the agent died before its first jet, so that there is always a sample to
//! ghost from.

use crate::formation::Formation;
use crate::jet::Jet3;
use crate::planner::Planner;
use crate::scenario::Scenario;

/// The fault-free desired jets of the formation, tick by tick. A replica of the scenario's
/// plan — the planner's own deterministic ticks 0, 1, … k — composed exactly as the agents
/// compose it, in dense order:
///
/// `p_l = α_l a_l0 + s` for a primary leader (paper eq. 4), `p_i = Σ_j β_ij p_j` over its
/// leaders for the others (eq. 2), with position … snap (`Formation::desired_jets`).
///
/// Every node can compute it from the scenario alone, so a seed taken from it — physics'
/// for a dead agent's vehicle, a `hold`/`reweight` follower's for a dead leader's ghost — and
/// with it the run, is the same on every node and on one host or across hosts (lockstep:
/// the same bytes for the same kill). Build it on first use; the replica costs one QP solve
/// per tick up to the tick asked for.
pub struct Reference {
    planner: Planner,
    /// The next tick the replica plans.
    next: u64,
    /// Every agent's jet of tick `next − 1`.
    jets: Vec<Jet3>,
}

impl Reference {
    /// The replica of `sc`'s plan over formation `f`.
    pub fn new(sc: &Scenario, f: &Formation) -> Result<Self, String> {
        let planner = Planner::new(sc, f).map_err(|e| e.to_string())?;
        Ok(Self { planner, next: 0, jets: vec![Jet3::default(); f.len()] })
    }

    /// Dense agent `i`'s fault-free desired jet at tick `k` (ticks asked in increasing order;
    /// an earlier one gives the latest computed).
    pub fn jet(&mut self, f: &Formation, i: usize, k: u64) -> Result<Jet3, String> {
        while self.next <= k {
            let p = self.planner.tick(self.next).map_err(|e| e.to_string())?;
            f.desired_jets(&p.alpha, &p.s, &mut self.jets);
            self.next += 1;
        }
        self.jets.get(i).copied().ok_or_else(|| format!("no agent of dense index {i} in the formation"))
    }
}
