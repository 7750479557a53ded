//! Faults: the kill schedule and what a follower does when a leader dies.
//!
//! Pure functions and small state machines, no IPC: the distributed agents call them when
//! their liveness checks (input deadline, iceoryx2 dead-node detection) report a dead leader,
//! and the tests call them directly.
//!
//! # Policies
//! - [`FaultPolicy::Bypass`] (the default): the followers of a dead leader compute its jet
//!   themselves from its nearest live ancestors (and the plan, for a dead primary leader),
//!   bit-identical to the fault-free run: the formation does not change shape at all
//!   ([`super::bypass`]).
//! - [`FaultPolicy::Reweight`]: the follower renormalises β over its live leaders,
//!   `β'_j = β_j / Σ_{live} β_k` ([`reweight`]). The row stays a convex combination, so the
//!   follower stays inside the convex hull of its live leaders — which lie in the follower's own
//!   triangle cell (every leader's barycentric support is inside the follower's, since β ≥ 0) —
//!   and the cell's affine map `p = Q_j a + b_j` (paper eq. 27) still describes it, now with the
//!   moved reference `a'_i = Σ β'_j a_j0`. The certificate's `p_min,j` must then be taken over
//!   the moved references: [`reweighted_p_min`] recomputes it, and `λ_j = 2(δ+ε)/p_min,j` grows
//!   when the follower moved towards a neighbour. **Unsafe when a primary leader dies**: the
//!   cell of that leader collapses (its interior leaders and followers are pulled onto the
//!   remaining edge), which [`safe_reweight`] then refuses row by row, so those rows hold —
//!   and a held row inside a moving formation is eventually hit. Use `bypass`.
//! - [`FaultPolicy::Hold`]: the follower keeps using the dead leader's last jet, continued
//!   smoothly by [`HoldExtrapolator`]: each tick, the jet is advanced through the same
//!   critically damped 5th-order prefilter that smooths α, driven by the leader's last
//!   position, so position … snap stay continuous and the leader's ghost comes to rest.
//! - [`FaultPolicy::Restart`]: the broker respawns the process, which rejoins at the current
//!   tick from what its leaders publish.
//!
//! Planner death: primary leaders continue α with the prefilter and the last QP output held
//! (`Prefilter::step(jet, last α_qp)`), exactly what the planner would publish if its QP kept
//! returning the same α — no jerk into the vehicles.

use crate::formation::{dist, Formation, Row};
use crate::jet::Jet3;
use crate::planner::smoothing::Prefilter;

/// What a follower does when one of its leaders dies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum FaultPolicy {
    /// Compute the dead leader's jet from its live ancestors (exact; [`super::bypass`]).
    #[default]
    Bypass,
    /// Renormalise β over the live leaders.
    Reweight,
    /// Keep using the dead leader's last jet, continued smoothly.
    Hold,
    /// The broker restarts the dead process.
    Restart,
}

/// Why a fault policy name does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown fault policy `{0}` (expected bypass, reweight, hold or restart)")]
pub struct FaultPolicyParseError(pub String);

impl FaultPolicy {
    /// Parses `bypass`, `reweight`, `hold` or `restart`.
    pub fn parse(s: &str) -> Result<Self, FaultPolicyParseError> {
        match s {
            "bypass" => Ok(Self::Bypass),
            "reweight" => Ok(Self::Reweight),
            "hold" => Ok(Self::Hold),
            "restart" => Ok(Self::Restart),
            other => Err(FaultPolicyParseError(other.to_string())),
        }
    }
    /// The name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Bypass => "bypass",
            Self::Reweight => "reweight",
            Self::Hold => "hold",
            Self::Restart => "restart",
        }
    }
}

/// β renormalised over the live leaders: `β'_j = β_j / Σ_{live} β_k` for live j, 0 for dead.
/// `None` when no live leader carries weight (the caller must then hold).
pub fn reweight(row: &Row, alive: impl Fn(usize) -> bool) -> Option<Vec<f64>> {
    let live: f64 = row.leaders.iter().zip(&row.weights).filter(|(j, _)| alive(**j)).map(|(_, w)| *w).sum();
    if live <= 0.0 {
        return None;
    }
    Some(row.leaders.iter().zip(&row.weights).map(|(j, w)| if alive(*j) { w / live } else { 0.0 }).collect())
}

/// [`reweight`] only where it is geometrically safe: agent `i`'s row renormalised over its
/// live leaders (`dead` flags dense agents), accepted when at least two live leaders carry
/// weight and the whole team, moved as the reweighted rows move it, keeps the formation's
/// smallest reference spacing between every two live agents.
///
/// The moved references are `a'_k = Σ_j β'_kj a'_j` in dense order for *every* agent — those
/// that lost a leader take their reweighted row (or hold the dead leader at its reference
/// when fewer than two live leaders remain), and every other agent follows its leaders' moved
/// references — so a follower whose own leader moved is checked too (issue 9: interior leader
/// 8 reweighted onto the midpoint of 7 and 1 put follower 14 exactly on 8). All live agents
/// are checked against each other, so every agent reaches the same verdict for a dead set.
/// Then the certificate's `p_min` (eq. 29) is not reduced by the move, and `σ_min(Q_j) ≥ λ_j`
/// keeps the same meaning. With a single live leader the follower would sit on top of it:
/// `None`, and the caller holds instead.
pub fn safe_reweight(f: &Formation, i: usize, dead: &[bool]) -> Option<Vec<f64>> {
    let rw = |k: usize| -> Option<Vec<f64>> {
        let row = &f.rows[k];
        if row.leaders.is_empty() || !row.leaders.iter().any(|&j| dead[j]) {
            return None;
        }
        let w = reweight(row, |j| !dead[j])?;
        (w.iter().filter(|&&x| x > 0.0).count() >= 2).then_some(w)
    };
    let w = rw(i)?;
    let n = f.len();
    let mut spacing = f64::INFINITY;
    for p in 0..n {
        for q in p + 1..n {
            spacing = spacing.min(dist(f.reference[p], f.reference[q]));
        }
    }
    let mut moved = f.reference.clone();
    for k in 0..n {
        let row = &f.rows[k];
        if row.leaders.is_empty() || dead[k] {
            continue;
        }
        let weights = rw(k).unwrap_or_else(|| row.weights.clone());
        let mut a = [0.0; 3];
        for (&j, &x) in row.leaders.iter().zip(&weights) {
            for c in 0..3 {
                a[c] += x * moved[j][c];
            }
        }
        moved[k] = a;
    }
    let live: Vec<usize> = (0..n).filter(|&k| !dead[k]).collect();
    let ok = live
        .iter()
        .enumerate()
        .all(|(x, &p)| live[x + 1..].iter().all(|&q| dist(moved[p], moved[q]) >= spacing * (1.0 - 1e-9)));
    ok.then_some(w)
}

/// `p_min,j` of cell `j` when agent `moved` sits at the reference `a` instead of its own
/// (the effect of [`reweight`] on the certificate).
pub fn reweighted_p_min(f: &Formation, cell: usize, moved: usize, a: [f64; 3]) -> f64 {
    let refs = |i: usize| if i == moved { a } else { f.reference[i] };
    let m = &f.triangles[cell].members;
    let mut best = f64::INFINITY;
    for (x, &p) in m.iter().enumerate() {
        for &q in &m[x + 1..] {
            best = best.min(dist(refs(p), refs(q)));
        }
    }
    best
}

/// Continues a dead leader's jet smoothly: per axis, the jet is the state of the critically
/// damped prefilter `ω⁵/(s+ω)⁵` driven by the leader's last position, advanced one planner
/// period per tick. Position … snap are continuous at the moment of death and the ghost
/// comes to rest near where the leader was.
#[derive(Debug, Clone)]
pub struct HoldExtrapolator {
    filter: Prefilter,
    jet: Jet3,
    target: [f64; 3],
}

impl HoldExtrapolator {
    /// Starts from the last jet received, for ticks of `period` seconds.
    pub fn new(last: &Jet3, omega: f64, period: f64) -> Self {
        Self { filter: Prefilter::new(omega, period), jet: *last, target: last.pos() }
    }
    /// The current jet.
    pub fn jet(&self) -> &Jet3 {
        &self.jet
    }
    /// Advances one planner period and returns the new jet.
    pub fn step(&mut self) -> &Jet3 {
        for c in 0..3 {
            let mut x = [self.jet.d[0][c], self.jet.d[1][c], self.jet.d[2][c], self.jet.d[3][c], self.jet.d[4][c]];
            self.filter.step(&mut x, self.target[c]);
            for (k, v) in x.iter().enumerate() {
                self.jet.d[k][c] = *v;
            }
        }
        &self.jet
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formation::Row;

    #[test]
    fn reweight_stays_convex_over_live_leaders() {
        let row = Row { leaders: vec![3, 5, 9], weights: vec![0.6, 0.2, 0.2] };
        let w = reweight(&row, |j| j != 5).unwrap();
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert_eq!(w[1], 0.0);
        assert!((w[0] - 0.75).abs() < 1e-15 && (w[2] - 0.25).abs() < 1e-15);
        assert!(reweight(&row, |_| false).is_none());
    }

    #[test]
    fn reweight_is_refused_where_it_would_stack_a_follower_on_a_leader() {
        let (_, f) = crate::load::load(None).unwrap();
        let id = |x: u32| f.index[&x];
        // Issue 9: with primary leader 2 dead, reweighting interior leader 8 onto the midpoint
        // of 7 and 1 put follower 14 (β 0.6, 0.2, 0.2 on 8, 7, 1) on top of it. The team-wide
        // check refuses every reweight of that dead set (all rows hold instead).
        let mut dead = vec![false; f.len()];
        dead[id(2)] = true;
        for k in 0..f.len() {
            assert!(safe_reweight(&f, k, &dead).is_none(), "agent {} reweighted with 2 dead", f.ids[k]);
        }
        // Whatever is accepted for a single death is convex and zero on the dead leader.
        for d in 0..f.len() {
            let mut dead = vec![false; f.len()];
            dead[d] = true;
            for k in 0..f.len() {
                if let Some(w) = safe_reweight(&f, k, &dead) {
                    assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                    assert_eq!(w[f.rows[k].leaders.iter().position(|&j| j == d).unwrap()], 0.0);
                }
            }
        }
        let mut dead = vec![false; f.len()];
        dead[id(9)] = true;
        // Two dead of three: the only live leader would be its position — refused (hold).
        dead[id(7)] = true;
        assert!(safe_reweight(&f, id(23), &dead).is_none());
        // An agent with no dead leader is not reweighted at all.
        assert!(safe_reweight(&f, id(10), &vec![false; f.len()]).is_none());
    }

    #[test]
    fn a_resumed_planner_continues_exactly_where_the_dead_one_stopped() {
        let (sc, f) = crate::load::load(None).unwrap();
        let mut a = crate::planner::Planner::new(&sc, &f).unwrap();
        let mut last = None;
        for k in 0..=20 {
            last = Some(a.tick(k).unwrap().clone());
        }
        let last = last.unwrap();
        // Lockstep: the replacement starts at the next tick; every number equals.
        let mut b = crate::planner::Planner::new(&sc, &f).unwrap();
        b.resume(20, &last.alpha, &last.alpha_qp, 21).unwrap();
        for k in 21..30 {
            let (x, y) = (a.tick(k).unwrap().clone(), b.tick(k).unwrap().clone());
            assert_eq!(x.alpha, y.alpha, "tick {k}");
            assert_eq!(x.alpha_qp, y.alpha_qp);
        }
        // Realtime: resumed later, the α jet continues what the leaders held (Φ x + Γ u_last).
        let mut c = crate::planner::Planner::new(&sc, &f).unwrap();
        c.resume(20, &last.alpha, &last.alpha_qp, 25).unwrap();
        let held = {
            let mut x = last.alpha.clone();
            let core = x.len() - 1; // the core leader's α is not filtered
            let p = Prefilter::new(sc.planner.smoothing_bandwidth, 1.0 / sc.planner.rate_hz);
            for _ in 20..25 {
                for (l, j) in x.iter_mut().enumerate() {
                    if l != core {
                        p.step(j, last.alpha_qp[l]);
                    }
                }
            }
            x
        };
        assert_eq!(c.tick(25).unwrap().alpha, held);
        assert!(c.resume(20, &last.alpha, &last.alpha_qp, 20).is_err(), "resume must move forward");
    }

    #[test]
    fn hold_is_continuous_and_comes_to_rest() {
        let mut j = Jet3::at_rest([1.0, 2.0, 3.0]);
        j.d[1] = [0.5, 0.0, -0.2];
        j.d[2] = [0.01, 0.0, 0.0];
        let mut h = HoldExtrapolator::new(&j, 2.0, 0.1);
        let first = *h.step();
        // After one short period the jet moved by about v·T, not by a jump.
        assert!((first.d[0][0] - (1.0 + 0.05)).abs() < 0.01, "{:?}", first.d[0]);
        for _ in 0..2000 {
            h.step();
        }
        let end = h.jet();
        for c in 0..3 {
            assert!((end.d[0][c] - j.d[0][c]).abs() < 1e-6, "axis {c} rests at its last position");
            assert!(end.d[1][c].abs() < 1e-9);
        }
    }
}
