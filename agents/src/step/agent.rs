//! The pure part of an agent node (issue 9): its jet of a tick from its inputs, the
//! `reweight`/`hold` row composition with its glides, the held plan of a realtime primary
//! leader. No IPC: the shell (`crate::agent`) moves samples between ports and these; the
//! `bypass` composition is [`mlcd_common::faults::BypassPlan`].

use crate::fault;
use mlcd_common::faults::glide_weight;
use mlcd_common::formation::Formation;
use mlcd_common::jet::Jet3;
use mlcd_common::planner::Prefilter;
use mlcd_common::wire::{flags, PlanMsg};

/// The composition of an agent's jet of a tick from its inputs (eqs. 2 and 4).
pub struct Composer {
    /// Dense index.
    pub i: usize,
    /// Scratch jets indexed by dense agent (only the leaders' entries are used).
    scratch: Vec<Jet3>,
}

impl Composer {
    /// For dense agent `i` of `f`.
    pub fn new(_f: &Formation, i: usize) -> Self {
        // Sized at the first composition from leaders (issue 13: agents that never compose
        // that way, primary leaders and `bypass` agents, hold no jet per dense agent).
        Self { i, scratch: Vec::new() }
    }

    /// A primary leader's jet from the plan (eq. 4).
    pub fn from_plan(&self, f: &Formation, plan: &PlanMsg) -> Jet3 {
        let s = plan.s();
        f.agent_jet(self.i, plan.alpha(), &s, |_| &s)
    }

    /// A led agent's jet from its leaders' jets, given in row order (eq. 2).
    pub fn from_leaders(&mut self, f: &Formation, jets: impl Iterator<Item = Jet3>) -> Jet3 {
        if self.scratch.len() < f.len() {
            self.scratch.resize(f.len(), Jet3::default());
        }
        for (&j, jet) in f.rows[self.i].leaders.iter().zip(jets) {
            self.scratch[j] = jet;
        }
        let scratch = &self.scratch;
        f.agent_jet(self.i, &[], &Jet3::default(), |j| &scratch[j])
    }
}

/// The row's jet from its leaders' jets (real or ghost): the exact reference composition when
/// every leader is live; otherwise by `policy`. Returns the jet and its [`flags`].
///
/// `reweight` uses the weights [`safe_reweight`] accepted for the current dead set (`rw`),
/// when exactly the dead leaders are missing; otherwise (or when refused) the row holds.
/// Every switch of row (held → reweighted, reweighted → other weights, reweighted → held when
/// a second death leaves one live leader) is a step in p_des, so the new row `B` is entered
/// by a C⁴ glide from the row flown before, `A` (`from`; `None` = the held row), over
/// `glide = (t since the switch, T_b)`: `p = A + w(t)(B − A)`, with
/// `p⁽ⁿ⁾ = A⁽ⁿ⁾ + Σₖ C(n,k) w⁽ᵏ⁾ (B − A)⁽ⁿ⁻ᵏ⁾` to snap ([`mlcd_common::faults::blend`]).
pub fn compose_row(
    step: &mut Composer,
    f: &Formation,
    rw: Option<&[f64]>,
    from: Option<&[f64]>,
    glide: Option<(f64, f64)>,
    jets: &[Jet3],
    live: &[bool],
) -> (Jet3, u32) {
    let all_live = live.iter().all(|&l| l);
    let flag = if all_live { 0 } else { flags::HOLD };
    if all_live && glide.is_none() {
        return (step.from_leaders(f, jets.iter().copied()), 0);
    }
    let held = step.from_leaders(f, jets.iter().copied());
    let row = |w: Option<&[f64]>| match w {
        Some(w) => fault::compose(w, jets),
        None => held,
    };
    // Missing leaders must be exactly those with zero weight (the dead).
    let target = rw.filter(|w| w.iter().zip(live).all(|(&x, &l)| l || x == 0.0));
    let b = row(target);
    match glide {
        Some((t, dur)) => {
            let g = glide_weight(t, dur);
            if g[0] >= 1.0 {
                (b, flag)
            } else {
                (mlcd_common::faults::blend(&row(from), &b, &g), flag)
            }
        }
        None => (b, flag),
    }
}

/// Advances a held plan by one tick: α continues through the prefilter with the last QP
/// output held, s is the trajectory at the new tick.
pub fn hold_plan(h: &mut PlanMsg, filter: &Prefilter, traj: &mlcd_common::trajectory::Trajectory, period_s: f64) {
    let n = (h.n_pl as usize).min(h.alpha.len());
    for l in 0..n {
        let u = h.alpha_qp[l];
        filter.step(&mut h.alpha[l], u);
    }
    h.tick += 1;
    h.t = h.tick as f64 * period_s;
    h.s = traj.jet(h.t).d;
    h.origin_ns = 0;
    h.flags = flags::HOLD;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_change_of_row_starts_where_the_previous_row_was_and_ends_on_the_new_one() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let i = f.index[&23];
        let n = f.rows[i].leaders.len();
        let jets: Vec<Jet3> = (0..n).map(|k| Jet3::at_rest([k as f64, 2.0 * k as f64, 1.0])).collect();
        let mut live = vec![true; n];
        live[0] = false; // the first leader died: its jet is a ghost
        let mut step = Composer::new(&f, i);
        let held = step.from_leaders(&f, jets.iter().copied());
        let mut w = vec![0.0; n];
        for x in w.iter_mut().skip(1) {
            *x = 1.0 / (n - 1) as f64;
        }
        let b = fault::compose(&w, &jets);
        let dur = 5.0;
        // held → reweighted: starts on the held row, ends on the reweighted one.
        let (p0, _) = compose_row(&mut step, &f, Some(&w), None, Some((0.0, dur)), &jets, &live);
        assert_eq!(p0.d, held.d);
        let (p1, flag) = compose_row(&mut step, &f, Some(&w), None, Some((dur, dur)), &jets, &live);
        assert_eq!(p1.d, b.d);
        assert_eq!(flag, flags::HOLD);
        // reweighted → held (a second death leaves one live leader): no step either.
        live[1] = false;
        let (q0, _) = compose_row(&mut step, &f, None, Some(&w), Some((0.0, dur)), &jets, &live);
        assert_eq!(q0.d, b.d, "starts where the reweighted row was");
        let (q1, _) = compose_row(&mut step, &f, None, Some(&w), Some((dur, dur)), &jets, &live);
        assert_eq!(q1.d, held.d);
        // No fault: the reference composition, bit for bit.
        let (r, flag) = compose_row(&mut step, &f, None, None, None, &jets, &[true; 3][..n.min(3)]);
        if n == 3 {
            assert_eq!(r.d, held.d);
            assert_eq!(flag, 0);
        }
    }
}
