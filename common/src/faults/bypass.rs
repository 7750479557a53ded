//! The `bypass` policy: a follower of a dead leader computes the dead leader's desired jet
//! itself, exactly as the dead leader would have.
//!
//! Every desired position of the formation is a fixed function of α(t) and s(t): a primary
//! leader's is `p_l = α_l a_l0 + s` (paper eq. 4), every other agent's is
//! `p_i = Σ_j β_ij p_j` (eq. 2). So the death of leader L changes nothing in what its
//! followers must fly: they only lose the *messenger*. A follower i of a dead L reads L's own
//! leaders instead and recomputes `p_L = Σ_m β_Lm p_m`; when some of those are dead too, it
//! goes up their rows again, until it reaches **live ancestors** (the *nearest* live ones:
//! the first live agent on every upward path) or, for a dead primary leader, the plan
//! (`p_l = α_l a_l0 + s` from the planner's α and s jets). Deaths stack without limit.
//!
//! Expanded, this is the composed β of the paper (products of rows,
//! `p_i = Σ_m (Σ_L β_iL β_Lm) p_m`), but computed *recursively* in the same floating-point
//! order as [`Formation::agent_jet`]: each dead ancestor's jet is recomputed with the very
//! operations it would have performed, in dense (layer) order, then the follower's own row.
//! Multiplying the β matrices out would round differently; the recursion makes a live
//! agent's desired jet after any set of deaths **bit-identical** to the fault-free run.
//!
//! In normal operation every agent reads only its immediate leaders ([`BypassPlan::new`]
//! with no deaths gives exactly the row's leaders).

use crate::formation::Formation;
use crate::jet::{Jet1, Jet3};

/// What agent `i` reads and recomputes under the current set of dead agents.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BypassPlan {
    /// The agent.
    pub i: usize,
    /// Live agents it subscribes to (dense, ascending): its live leaders and the nearest live
    /// ancestors of its dead leaders.
    pub sources: Vec<usize>,
    /// Whether it also needs the plan (a dead primary leader among its ancestors, or it is a
    /// primary leader itself).
    pub plan: bool,
    /// Dead ancestors whose jets it recomputes (dense, ascending: every agent comes after its
    /// leaders, so each is computed after what it reads).
    pub recompute: Vec<usize>,
}

impl BypassPlan {
    /// The sources of agent `i` when the agents flagged in `dead` (dense) are dead. With no
    /// dead ancestor: its immediate leaders (or the plan, for a primary leader).
    pub fn new(f: &Formation, i: usize, dead: &[bool]) -> Self {
        let n = f.len();
        let mut source = vec![false; n];
        let mut redo = vec![false; n];
        let mut plan = f.alpha_index[i].is_some();
        let mut stack: Vec<usize> = f.rows[i].leaders.clone();
        while let Some(j) = stack.pop() {
            if !dead.get(j).copied().unwrap_or(false) {
                source[j] = true;
                continue;
            }
            if redo[j] {
                continue;
            }
            redo[j] = true;
            if f.alpha_index[j].is_some() {
                plan = true;
            } else {
                stack.extend(&f.rows[j].leaders);
            }
        }
        let pick = |v: &[bool]| v.iter().enumerate().filter(|(_, &x)| x).map(|(j, _)| j).collect::<Vec<_>>();
        Self { i, sources: pick(&source), plan, recompute: pick(&redo) }
    }

    /// Whether the agent reads anything but its immediate leaders.
    pub fn bypasses(&self) -> bool {
        !self.recompute.is_empty()
    }

    /// The scratch slots [`compose`](Self::compose) reads and writes: one per source, then
    /// one per recomputed dead ancestor — what the composition reads, not N (issue 13: a
    /// jet per dense agent in every agent under `bypass`, the default policy, was 120 B · N²,
    /// ≈ 3 GB at 5 000 agents in thread mode's one process).
    pub fn slots(&self) -> usize {
        self.sources.len() + self.recompute.len()
    }

    /// The scratch slot of dense agent `j`: its place among the [`sources`](Self::sources),
    /// else the sources' count plus its place among [`recompute`](Self::recompute) (both
    /// ascending: a binary search); `None` if the composition does not read `j`.
    pub fn slot(&self, j: usize) -> Option<usize> {
        match self.sources.binary_search(&j) {
            Ok(k) => Some(k),
            Err(_) => self.recompute.binary_search(&j).ok().map(|k| self.sources.len() + k),
        }
    }

    /// Agent `i`'s desired jet. `jets` is indexed by [`slot`](Self::slot) (at least
    /// [`slots`](Self::slots) long) and must hold the jet of every entry of
    /// [`sources`](Self::sources); the slots of [`recompute`](Self::recompute) are
    /// overwritten (scratch). `alpha` and `s` are the plan's α jets and s jet, read only
    /// when [`plan`](Self::plan) is set.
    ///
    /// Dead ancestor L, in ascending dense order: `p_L = α_L a_L0 + s` (eq. 4) if primary,
    /// else `p_L = Σ_m β_Lm p_m` (eq. 2); then `p_i` by its own row — every term through
    /// [`Formation::agent_jet`], so the bits equal the fault-free composition. (By
    /// construction every agent a row reads is a source or an earlier recomputed ancestor;
    /// anything else would read as the zero jet rather than panic.)
    pub fn compose(&self, f: &Formation, alpha: &[Jet1], s: &Jet3, jets: &mut [Jet3]) -> Jet3 {
        for (k, &j) in self.recompute.iter().enumerate() {
            let v = f.agent_jet(j, alpha, s, |m| self.read(jets, m));
            if let Some(x) = jets.get_mut(self.sources.len() + k) {
                *x = v;
            }
        }
        f.agent_jet(self.i, alpha, s, |m| self.read(jets, m))
    }

    /// The jet of agent `m` in the scratch `jets` (by [`slot`](Self::slot)).
    fn read<'a>(&self, jets: &'a [Jet3], m: usize) -> &'a Jet3 {
        let k = self.slot(m);
        debug_assert!(k.is_some(), "agent {} reads agent {m}, neither a source nor recomputed", self.i);
        k.and_then(|k| jets.get(k)).unwrap_or(&ZERO)
    }
}

/// What a row reads for an agent that is neither a source nor recomputed (never, by
/// construction).
static ZERO: Jet3 = Jet3 { d: [[0.0; 3]; crate::jet::JET_ORDERS] };

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(f: &Formation, k: u64) -> (Vec<Jet1>, Jet3, Vec<Jet3>) {
        let (sc, _) = crate::load::load(None).unwrap();
        let mut p = crate::planner::Planner::new(&sc, f).unwrap();
        let mut last = None;
        for t in 0..=k {
            last = Some(p.tick(t).unwrap().clone());
        }
        let last = last.unwrap();
        let mut out = vec![Jet3::default(); f.len()];
        f.desired_jets(&last.alpha, &last.s, &mut out);
        (last.alpha, last.s, out)
    }

    fn check_bits(f: &Formation, dead: &[bool], alpha: &[Jet1], s: &Jet3, truth: &[Jet3]) {
        for i in (0..f.len()).filter(|&i| !dead[i]) {
            let b = BypassPlan::new(f, i, dead);
            assert!(b.sources.iter().all(|&j| !dead[j]), "agent {} reads a dead agent", f.ids[i]);
            // Only live sources (and the plan) are given; everything else is garbage.
            let mut jets = vec![Jet3 { d: [[f64::NAN; 3]; 5] }; b.slots()];
            for &j in &b.sources {
                jets[b.slot(j).unwrap()] = truth[j];
            }
            let (alpha, s) =
                if b.plan { (alpha.to_vec(), *s) } else { (vec![[f64::NAN; 5]; alpha.len()], Jet3::default()) };
            let got = b.compose(f, &alpha, &s, &mut jets);
            for (a, e) in got.d.iter().flatten().zip(truth[i].d.iter().flatten()) {
                assert_eq!(a.to_bits(), e.to_bits(), "agent {} with dead {:?}", f.ids[i], dead);
            }
        }
    }

    #[test]
    fn without_deaths_every_agent_reads_its_immediate_leaders() {
        let (_, f) = crate::load::load(None).unwrap();
        let none = vec![false; f.len()];
        for i in 0..f.len() {
            let b = BypassPlan::new(&f, i, &none);
            let mut row = f.rows[i].leaders.clone();
            row.sort();
            assert_eq!(b.sources, row);
            assert_eq!(b.plan, f.alpha_index[i].is_some());
            assert!(!b.bypasses());
        }
    }

    #[test]
    fn a_dead_interior_leader_is_replaced_by_its_own_leaders() {
        let (_, f) = crate::load::load(None).unwrap();
        let id = |x: u32| f.index[&x];
        let mut dead = vec![false; f.len()];
        dead[id(9)] = true;
        let b = BypassPlan::new(&f, id(23), &dead);
        let mut want: Vec<usize> = f.rows[id(23)].leaders.iter().copied().filter(|&j| j != id(9)).collect();
        want.extend(&f.rows[id(9)].leaders);
        want.sort();
        want.dedup();
        assert_eq!(b.sources, want);
        assert_eq!(b.recompute, vec![id(9)]);
        assert!(!b.plan);
        // A dead primary leader under it as well: the plan replaces it.
        dead[id(2)] = true;
        let b = BypassPlan::new(&f, id(23), &dead);
        assert!(b.plan && !b.sources.contains(&id(2)) && b.recompute == vec![id(2), id(9)]);
    }

    #[test]
    fn bypassed_jets_are_bit_identical_to_the_fault_free_composition() {
        let (_, f) = crate::load::load(None).unwrap();
        let (alpha, s, truth) = reference(&f, 37);
        let id = |x: u32| f.index[&x];
        let sets: Vec<Vec<u32>> = vec![
            vec![2],
            vec![f.ids[f.primary[f.n_pl() - 1]]],
            vec![9],
            vec![40],
            vec![9, 2],
            vec![9, 7, 2],
            vec![40, 9, 2],
        ];
        for set in sets {
            let mut dead = vec![false; f.len()];
            for x in set {
                dead[id(x)] = true;
            }
            check_bits(&f, &dead, &alpha, &s, &truth);
        }
        // Random sets of up to ten deaths (a fixed LCG: the test is reproducible).
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        for _ in 0..40 {
            let mut dead = vec![false; f.len()];
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            for _ in 0..(x >> 60) as usize + 1 {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                dead[(x >> 33) as usize % f.len()] = true;
            }
            check_bits(&f, &dead, &alpha, &s, &truth);
        }
    }
}
