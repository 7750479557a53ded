//! The safety certificate of a scenario (`mlcd check`): per triangle the worst σ_min over
//! the paper box and over the certified set, per leader the containment, every pair's worst
//! case, and the verdict with one reason per failure.
//!
//! It sits above [`crate::safety`] and [`crate::planner`]: whether the certified rows are
//! jointly feasible is decided by solving the planner's QP once
//! ([`crate::planner::qp::feasible_point`]).

use crate::formation::{norm, Formation};
use crate::planner::qp::feasible_point;
use crate::safety::{
    min_distance, pairs, weyl_set, worst_sigma_box, worst_sigma_polygon, AlphaBounds, BoundsError, PairTable,
    SafetyRule, SIGMA_RTOL,
};
use crate::scenario::{ConstraintMode, Scenario};
use serde::{Deserialize, Serialize};

/// The certificate of one triangle cell.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TriangleCertificate {
    /// 1-based triangle number.
    pub triangle: usize,
    /// Id of the core leader.
    pub core: u32,
    /// Ids of the two boundary leaders (l, m).
    pub leaders: [u32; 2],
    /// Number of agents in the cell.
    pub agents: usize,
    /// `p_min,j` (m) and the agent pair at it.
    pub p_min: f64,
    /// The agent ids at `p_min`.
    pub p_min_pair: [u32; 2],
    /// `λ_j = 2(δ+ε)/p_min,j`.
    pub lambda: f64,
    /// θ_j (degrees).
    pub theta_deg: f64,
    /// κ_j = cot(θ_j/2).
    pub kappa: f64,
    /// The paper box for (α_l, α_m): `[α_min, α_max]` each.
    pub box_alpha: [f64; 2],
    /// Exact worst σ_min over the paper box and where (α_l, α_m).
    pub box_worst_sigma: f64,
    /// (α_l, α_m) at the worst case.
    pub box_worst_at: [f64; 2],
    /// True when the paper box guarantees σ_min ≥ λ_j.
    pub box_safe: bool,
    /// The box rule's bound λ_j / sin θ_j.
    pub box_rule_bound: f64,
    /// Certified mode (whether or not it is the judged one): the rule used.
    pub certified_rule: Option<SafetyRule>,
    /// Certified mode: worst σ_min over the certified set projected on (α_l, α_m).
    pub certified_worst_sigma: Option<f64>,
    /// (α_l, α_m) at that worst case.
    pub certified_worst_at: Option<[f64; 2]>,
}

/// Containment of one boundary leader.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LeaderContainment {
    /// Agent id.
    pub id: u32,
    /// ‖a_l0‖ (m).
    pub reference_norm: f64,
    /// `(a_max − 2(δ+ε))/‖a_l0‖`.
    pub bound: f64,
    /// True when the paper box's α_max respects it.
    pub box_contained: bool,
}

/// The safety certificate of a scenario (`mlcd check`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Certificate {
    /// Scenario name.
    pub scenario: String,
    /// The constraint mode judged.
    pub mode: ConstraintMode,
    /// δ (m).
    pub delta: f64,
    /// ε (m).
    pub epsilon: f64,
    /// a_max (m).
    pub a_max: f64,
    /// a_0 = max ‖a_l0‖ (m).
    pub a0: f64,
    /// Effective α_min and where it comes from.
    pub alpha_min: f64,
    /// Source of α_min.
    pub alpha_min_source: String,
    /// Effective α_max.
    pub alpha_max: f64,
    /// Source of α_max.
    pub alpha_max_source: String,
    /// Per triangle.
    pub triangles: Vec<TriangleCertificate>,
    /// Per boundary leader.
    pub containment: Vec<LeaderContainment>,
    /// The smallest reference distance over *all* pairs (m) and the agent ids: pairs in
    /// different cells are not covered by eq. 29 (p_min,j is per cell); the distance monitor
    /// watches them.
    pub reference_min_distance: f64,
    /// The agent ids at `reference_min_distance`.
    pub reference_min_pair: [u32; 2],
    /// Every pair over the judged set ([`pairs::analyse`]): the verdict needs all of them.
    pub pairs: PairTable,
    /// The active constraints of the judged mode.
    pub bounds: AlphaBounds,
    /// What `certified` mode would enforce (also filled when judging `paper`); `None` with
    /// [`Certificate::certified_error`] when the certified set is empty.
    pub certified: Option<AlphaBounds>,
    /// Why the certified set is empty, if it is.
    pub certified_error: Option<String>,
    /// The verdict: the configured mode provably keeps agents apart and contained.
    pub provably_safe: bool,
    /// Why not, one line per failure.
    pub reasons: Vec<String>,
}

impl Certificate {
    /// Builds the certificate of `sc` in its configured constraint mode.
    pub fn new(sc: &Scenario, f: &Formation) -> Result<Self, BoundsError> {
        let paper = AlphaBounds::per_cell(sc, f, ConstraintMode::Paper)?;
        let (certified, certified_error) = match AlphaBounds::with_mode(sc, f, ConstraintMode::Certified) {
            Ok(b) => match feasible_point(f, &b) {
                Ok(_) => (Some(b), None),
                Err(e) => (None, Some(e.0)),
            },
            Err(e) => (None, Some(e.0)),
        };
        let mut reasons = Vec::new();
        let bounds = match sc.planner.constraints {
            ConstraintMode::Paper => paper.clone(),
            ConstraintMode::Certified => match &certified {
                Some(b) => b.clone(),
                None => {
                    // The cells' rows exist (else this is bad input); the pairs could not be fixed.
                    let b = AlphaBounds::per_cell(sc, f, ConstraintMode::Certified)?;
                    reasons.push(format!("certified set: {}", certified_error.clone().unwrap_or_default()));
                    b
                }
            },
        };
        let pairs = pairs::analyse(sc, f, &bounds)?;
        let name = |id: u32| {
            let i = f.index[&id];
            let cs: Vec<String> = f.cells_of[i].iter().map(|c| (c + 1).to_string()).collect();
            format!("{id} (cell {})", cs.join(", "))
        };
        const REASON_PAIRS: usize = 8;
        for w in pairs.worst.iter().filter(|w| w.distance < pairs.bound * (1.0 - SIGMA_RTOL)).take(REASON_PAIRS) {
            let a: Vec<String> = w.alpha[..w.alpha.len() - 1].iter().map(|x| format!("{x:.4}")).collect();
            reasons.push(format!(
                "agents {} and {}: α = [{}] brings them to {:.4} m < 2(δ+ε) = {} m (reference distance {:.4} m, {})",
                name(w.agents[0]),
                name(w.agents[1]),
                a.join(", "),
                w.distance,
                pairs.bound,
                w.reference_distance,
                if w.same_cell { "same cell" } else { "different cells" }
            ));
        }
        if pairs.below as usize > REASON_PAIRS {
            reasons.push(format!(
                "… and {} more pairs below 2(δ+ε) (see the pair table)",
                pairs.below as usize - REASON_PAIRS
            ));
        }
        let core = f.ids[f.primary[f.n_pl() - 1]];
        let mut triangles = Vec::new();
        let tol = |lam: f64| lam * (1.0 - SIGMA_RTOL);
        for (j, t) in f.triangles.iter().enumerate() {
            let lam = bounds.lambda[j];
            let bx = [paper.alpha_min, paper.alpha_max];
            let (ws, at) = worst_sigma_box(bx, bx, t.kappa);
            let box_safe = ws >= tol(lam);
            let (idl, idm) = (f.ids[f.primary[t.l]], f.ids[f.primary[t.m]]);
            if bounds.mode == ConstraintMode::Paper && !box_safe {
                reasons.push(format!(
                    "triangle {}: α_{idl} = {}, α_{idm} = {} gives σ_min = {ws:.3} < λ = {lam:.3}",
                    j + 1,
                    at[0],
                    at[1]
                ));
            }
            let (mut cw, mut ca, mut crule) = (None, None, None);
            if let Some((cb, rule)) = certified.as_ref().and_then(|cb| cb.rules[j].map(|r| (cb, r))) {
                let (la, ua) = ([cb.lower[t.l], cb.upper[t.l]], [cb.lower[t.m], cb.upper[t.m]]);
                let (s, x) = match rule {
                    SafetyRule::BoxRule => worst_sigma_box(la, ua, t.kappa),
                    SafetyRule::Weyl => worst_sigma_polygon(&weyl_set(la, ua, t.kappa, lam), t.kappa),
                };
                if s < tol(lam) && bounds.mode == ConstraintMode::Certified {
                    reasons.push(format!(
                        "triangle {}: the certified set still reaches α_{idl} = {:.4}, α_{idm} = {:.4} with σ_min = \
                         {s:.4} < λ = {lam:.4}",
                        j + 1,
                        x[0],
                        x[1]
                    ));
                }
                cw = Some(s);
                ca = Some(x);
                crule = Some(rule);
            }
            triangles.push(TriangleCertificate {
                triangle: j + 1,
                core,
                leaders: [idl, idm],
                agents: t.members.len(),
                p_min: t.p_min,
                p_min_pair: [t.p_min_pair.0, t.p_min_pair.1],
                lambda: lam,
                theta_deg: t.theta.to_degrees(),
                kappa: t.kappa,
                box_alpha: bx,
                box_worst_sigma: ws,
                box_worst_at: at,
                box_safe,
                box_rule_bound: lam / t.theta.sin(),
                certified_rule: crule,
                certified_worst_sigma: cw,
                certified_worst_at: ca,
            });
        }
        let mut containment = Vec::new();
        for l in 0..f.n_pl() - 1 {
            let id = f.ids[f.primary[l]];
            let c = bounds.containment[l];
            let box_contained = paper.alpha_max <= c * (1.0 + 1e-12);
            if bounds.mode == ConstraintMode::Paper && !box_contained {
                reasons.push(format!(
                    "leader {id}: α_max = {} puts it {:.3} m from s(t), beyond a_max − 2(δ+ε) = {:.3} m (containment needs \
                     α_{id} ≤ {c:.4})",
                    paper.alpha_max,
                    paper.alpha_max * norm(f.reference[f.primary[l]]),
                    sc.safety.a_max - 2.0 * (sc.safety.delta + sc.safety.epsilon)
                ));
            }
            containment.push(LeaderContainment {
                id,
                reference_norm: norm(f.reference[f.primary[l]]),
                bound: c,
                box_contained,
            });
        }
        let (rd, ri, rj) = min_distance(&f.reference);
        Ok(Self {
            scenario: sc.scenario.name.clone(),
            reference_min_distance: rd,
            reference_min_pair: [f.ids[ri], f.ids[rj]],
            mode: bounds.mode,
            delta: sc.safety.delta,
            epsilon: sc.safety.epsilon,
            a_max: sc.safety.a_max,
            a0: f.a0(),
            alpha_min: bounds.alpha_min,
            alpha_min_source: bounds.alpha_min_source.clone(),
            alpha_max: bounds.alpha_max,
            alpha_max_source: bounds.alpha_max_source.clone(),
            triangles,
            containment,
            pairs,
            bounds,
            certified,
            certified_error,
            provably_safe: reasons.is_empty(),
            reasons,
        })
    }
}
