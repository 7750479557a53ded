//! Every pair of agents, exactly (issue 11): the worst-case distance of each pair over the
//! configured α set, and the certified rows that make cross-cell pairs safe.
//!
//! With barycentric weights `w_i` on the primary leaders (`formation`), agent i's desired
//! position is `p_i = Σ_l w_il α_l a_l0 + s`, so for a pair
//!
//! ```text
//! p_i − p_j = D_ij α,   D_ij[:, l] = (w_il − w_jl) a_l0          (s cancels)
//! ```
//!
//! is linear in α, and the smallest distance the pair reaches over a convex α set `A` is the
//! convex QP `min_{α∈A} ‖D_ij α‖²`. The vehicles track within δ and have radius ε, so the pair
//! is safe for every α of `A` when that minimum is at least `r = 2(δ+ε)`.
//!
//! Pruning (every pair, O(N²) with a handful of flops each; no QP): a pair is proven safe
//! without solving when one of two rigorous lower bounds on `min_A ‖D_ij α‖` reaches r:
//!
//! - **projection bound** (any pair): with `n = (a_i0 − a_j0)/‖a_i0 − a_j0‖` and
//!   `g_l = (w_il − w_jl) nᵀa_l0`, `‖D_ij α‖ ≥ nᵀD_ij α = Σ_l g_l α_l ≥ Σ_l min(g_l lo_l, g_l hi_l)`
//!   over the bounding box `[lo, hi]` of `A` (`AlphaBounds::lower/upper`);
//! - **cell bound** (pairs sharing a cell j): `D_ij α = Q_j (a_i0 − a_j0)`, so
//!   `‖D_ij α‖ ≥ σ_j ‖a_i0 − a_j0‖` with σ_j the worst σ_min(Q_j): exact over the bounding box
//!   (`worst_sigma_box`), or λ_j when the certified rule of the cell proves σ_min ≥ λ_j.
//!
//! The remaining pairs (and, for the report, the few with the smallest bound) are solved
//! exactly with clarabel over the whole set (every row, every boundary α: the projection of a
//! polytope with coupling rows is not the rows of the pair's own α).
//!
//! Certified rows: where a pair that shares no cell has `min_A ‖D_ij α‖ < r`, certified mode
//! adds `nᵀD_ij α ≥ r` with n its reference direction (the unit direction of the pair at every
//! uniform scaling α_l = c, the nominal shape). Since `‖x‖ ≥ nᵀx` for a unit n, every α
//! satisfying the row keeps the pair ≥ r apart; the row is linear, so the set stays a convex
//! polytope and the planner's QP stays a QP. A row is only added when the set (with the rows
//! added so far) still reaches `nᵀD_ij α ≥ r`, checked by maximising `nᵀD_ij α` (an LP);
//! otherwise the pair cannot be fixed this way and the error names it.

use super::{worst_sigma_box, AlphaBounds, AlphaRow, BoundsError, RowKind, SIGMA_RTOL};
use crate::formation::{dist as ref_dist, norm, Formation};
use crate::scenario::{ConstraintMode, Scenario};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use serde::{Deserialize, Serialize};

/// Pairs (besides those below the bound) solved exactly for the report: the ones with the
/// smallest lower bound.
pub const REPORT_PAIRS: usize = 12;

/// At most this many rows of the pair table are kept (all pairs below the bound first).
pub const TABLE_MAX: usize = 200;

/// The worst case of one pair over the α set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairWorst {
    /// The agent ids (i, j) in dense (layer, id) order.
    pub agents: [u32; 2],
    /// The cells (1-based triangle numbers) of each agent.
    pub cells: [Vec<usize>; 2],
    /// True when the two agents share a cell (eq. 29 covers them).
    pub same_cell: bool,
    /// Reference distance ‖a_i0 − a_j0‖ (m).
    pub reference_distance: f64,
    /// `min_A ‖D_ij α‖` (m): the smallest desired distance over the set.
    pub distance: f64,
    /// The α (α order, core 0) where it happens.
    pub alpha: Vec<f64>,
    /// `distance − 2(δ+ε)` (m).
    pub margin: f64,
    /// True when the set has a certified pair row for this pair.
    pub pair_row: bool,
}

/// The all-pairs analysis of one α set (`mlcd check`'s pair table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairTable {
    /// The bound r = 2(δ+ε) (m).
    pub bound: f64,
    /// Number of pairs N(N−1)/2.
    pub pairs: u64,
    /// Pairs proven by the projection or cell bound alone.
    pub pruned: u64,
    /// Pairs solved exactly (every unpruned pair, plus [`REPORT_PAIRS`] for the report).
    pub solved: u64,
    /// Pairs whose worst case is below the bound (`< r (1 − SIGMA_RTOL)`).
    pub below: u64,
    /// Certified pair rows in the set.
    pub pair_rows: usize,
    /// The worst pairs, smallest distance first: every pair below the bound, then the closest
    /// of the others (at most [`TABLE_MAX`]).
    pub worst: Vec<PairWorst>,
}

impl PairTable {
    /// True when every pair keeps at least the bound (within `SIGMA_RTOL`).
    pub fn all_safe(&self) -> bool {
        self.below == 0
    }
}

/// Per-agent sparse weights on the boundary leaders.
struct Terms {
    /// Flattened `(α index, w)` of every agent with w ≠ 0 (core excluded: a_core0 = 0).
    terms: Vec<(usize, f64)>,
    /// Agent i's terms are `terms[start[i]..start[i + 1]]`.
    start: Vec<usize>,
}

impl Terms {
    fn new(f: &Formation) -> Self {
        let nb = f.n_pl() - 1;
        let mut terms = Vec::new();
        let mut start = Vec::with_capacity(f.len() + 1);
        for w in &f.bary {
            start.push(terms.len());
            for (l, &x) in w.iter().enumerate().take(nb) {
                if x != 0.0 {
                    terms.push((l, x));
                }
            }
        }
        start.push(terms.len());
        Terms { terms, start }
    }
    fn of(&self, i: usize) -> &[(usize, f64)] {
        &self.terms[self.start[i]..self.start[i + 1]]
    }
}

/// The coefficients `c_l = w_il − w_jl` of the pair's D (α order; columns `c_l a_l0`).
fn pair_coeffs(t: &Terms, i: usize, j: usize, nb: usize) -> Vec<f64> {
    let mut c = vec![0.0; nb];
    for &(l, w) in t.of(i) {
        c[l] += w;
    }
    for &(l, w) in t.of(j) {
        c[l] -= w;
    }
    c
}

/// D = 3 × n_b dense, column l = c_l a_l0.
fn pair_matrix(f: &Formation, c: &[f64]) -> Vec<[f64; 3]> {
    c.iter()
        .enumerate()
        .map(|(l, &cl)| {
            let a = f.reference[f.primary[l]];
            [cl * a[0], cl * a[1], cl * a[2]]
        })
        .collect()
}

fn apply(d: &[[f64; 3]], alpha: &[f64]) -> [f64; 3] {
    let mut x = [0.0; 3];
    for (col, a) in d.iter().zip(alpha) {
        for k in 0..3 {
            x[k] += col[k] * a;
        }
    }
    x
}

/// Pairs that share a cell.
fn share_cell(f: &Formation, i: usize, j: usize) -> bool {
    f.cells_of[i].iter().any(|c| f.cells_of[j].contains(c))
}

/// The lower bound of one cell's σ_min(Q_j) over the set (see module docs).
fn cell_sigma(f: &Formation, b: &AlphaBounds) -> Vec<f64> {
    f.triangles
        .iter()
        .enumerate()
        .map(|(j, t)| {
            let (s, _) = worst_sigma_box([b.lower[t.l], b.upper[t.l]], [b.lower[t.m], b.upper[t.m]], t.kappa);
            let rule = b.mode == ConstraintMode::Certified && b.rules.get(j).copied().flatten().is_some();
            if rule {
                s.max(b.lambda[j])
            } else {
                s
            }
        })
        .collect()
}

/// The rigorous lower bound of `min_A ‖D_ij α‖` (module docs) and the reference distance.
fn lower_bound(f: &Formation, t: &Terms, b: &AlphaBounds, sigma: &[f64], i: usize, j: usize) -> (f64, f64) {
    let (ai, aj) = (f.reference[i], f.reference[j]);
    let d = [ai[0] - aj[0], ai[1] - aj[1], ai[2] - aj[2]];
    let dn = norm(d);
    if dn == 0.0 {
        return (0.0, 0.0);
    }
    let n = [d[0] / dn, d[1] / dn, d[2] / dn];
    // Merge i's and j's terms by α index (at most a few each).
    let mut acc: [(usize, f64); 8] = [(usize::MAX, 0.0); 8];
    let mut k = 0;
    let add = |l: usize, w: f64, acc: &mut [(usize, f64); 8], k: &mut usize| {
        for e in acc.iter_mut().take(*k) {
            if e.0 == l {
                e.1 += w;
                return true;
            }
        }
        if *k < 8 {
            acc[*k] = (l, w);
            *k += 1;
            true
        } else {
            false
        }
    };
    let mut ok = true;
    for &(l, w) in t.of(i) {
        ok &= add(l, w, &mut acc, &mut k);
    }
    for &(l, w) in t.of(j) {
        ok &= add(l, -w, &mut acc, &mut k);
    }
    let mut lb1 = if ok { 0.0 } else { f64::NEG_INFINITY };
    if ok {
        for &(l, c) in acc.iter().take(k) {
            let a = f.reference[f.primary[l]];
            let g = c * (n[0] * a[0] + n[1] * a[1] + n[2] * a[2]);
            lb1 += (g * b.lower[l]).min(g * b.upper[l]);
        }
    }
    let mut lb2 = 0.0f64;
    for &c in &f.cells_of[i] {
        if f.cells_of[j].contains(&c) {
            lb2 = lb2.max(sigma[c] * dn);
        }
    }
    (lb1.max(lb2), dn)
}

/// Settings of the small exact problems: tight tolerances, refinement on.
fn settings() -> DefaultSettings<f64> {
    DefaultSettings::<f64> {
        verbose: false,
        tol_gap_abs: 1e-12,
        tol_gap_rel: 1e-11,
        tol_feas: 1e-11,
        max_iter: 200,
        ..Default::default()
    }
}

/// Why one of the small exact problems of the pair analysis has no solution: clarabel refused
/// it, or stopped with this status. Shown as the bare reason (callers say which pair).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
enum SmallQpError {
    /// Clarabel rejected the problem data.
    #[error("{0}")]
    Setup(String),
    /// Clarabel stopped without a finite solution.
    #[error("{0}")]
    Status(String),
}

/// `min ½xᵀPx + qᵀx` s.t. `A x ≤ b` over the n_b boundary α (P dense n_b × n_b, symmetric;
/// `None` for an LP). Returns x, or clarabel's status when it found no solution.
fn small_qp(nb: usize, p: Option<&[Vec<f64>]>, q: &[f64], rows: &[(Vec<f64>, f64)]) -> Result<Vec<f64>, SmallQpError> {
    let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    if let Some(p) = p {
        for j in 0..nb {
            for i in 0..=j {
                if p[i][j] != 0.0 {
                    pi.push(i);
                    pj.push(j);
                    pv.push(p[i][j]);
                }
            }
        }
    }
    let pm = CscMatrix::new_from_triplets(nb, nb, pi, pj, pv);
    let (mut ai, mut aj, mut av) = (Vec::new(), Vec::new(), Vec::new());
    let mut bv = Vec::with_capacity(rows.len());
    for (r, (c, rhs)) in rows.iter().enumerate() {
        for (l, &x) in c.iter().enumerate().take(nb) {
            if x != 0.0 {
                ai.push(r);
                aj.push(l);
                av.push(x);
            }
        }
        bv.push(*rhs);
    }
    let am = CscMatrix::new_from_triplets(rows.len(), nb, ai, aj, av);
    let cones = [SupportedConeT::NonnegativeConeT(rows.len())];
    let mut solver =
        DefaultSolver::new(&pm, q, &am, &bv, &cones, settings()).map_err(|e| SmallQpError::Setup(e.to_string()))?;
    solver.solve();
    let sol = &solver.solution;
    match sol.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved if sol.x.iter().all(|x| x.is_finite()) => Ok(sol.x.clone()),
        st => Err(SmallQpError::Status(format!("{st:?}"))),
    }
}

/// The rows of `b` restricted to the boundary α (parallel rows merged).
fn boundary_rows(b: &AlphaBounds) -> Vec<(Vec<f64>, f64)> {
    b.merged_rows()
}

/// The exact `min_A ‖D α‖` and its α (α order, core 0).
fn exact(f: &Formation, rows: &[(Vec<f64>, f64)], c: &[f64]) -> Result<(f64, Vec<f64>), SmallQpError> {
    let nb = c.len();
    let d = pair_matrix(f, c);
    let mut p = vec![vec![0.0; nb]; nb];
    for i in 0..nb {
        for j in 0..nb {
            p[i][j] = (0..3).map(|k| d[i][k] * d[j][k]).sum();
        }
    }
    let x = small_qp(nb, Some(&p), &vec![0.0; nb], rows)?;
    let mut alpha = x;
    alpha.push(0.0);
    Ok((norm(apply(&d, &alpha)), alpha))
}

/// The certified pair rows of `b`: dense pair → row index.
fn pair_rows_of(f: &Formation, b: &AlphaBounds) -> std::collections::BTreeSet<(usize, usize)> {
    b.rows
        .iter()
        .filter(|r| r.kind == RowKind::Pair)
        .filter_map(|r| r.pair)
        .filter_map(|[a, c]| Some((*f.index.get(&a)?, *f.index.get(&c)?)))
        .map(|(a, c)| (a.min(c), a.max(c)))
        .collect()
}

/// Every pair of `f` over the set `b`: pruned by the cheap bounds, the rest solved exactly.
pub fn analyse(sc: &Scenario, f: &Formation, b: &AlphaBounds) -> Result<PairTable, BoundsError> {
    let r = 2.0 * (sc.safety.delta + sc.safety.epsilon);
    let n = f.len();
    let nb = f.n_pl() - 1;
    let terms = Terms::new(f);
    let sigma = cell_sigma(f, b);
    let rows = boundary_rows(b);
    let with_row = pair_rows_of(f, b);

    // Pass 1: the bounds. Candidates below r, and the REPORT_PAIRS smallest of the rest.
    let mut cand: Vec<(usize, usize)> = Vec::new();
    let mut near: Vec<(f64, usize, usize)> = Vec::with_capacity(REPORT_PAIRS + 1);
    let mut pruned = 0u64;
    for i in 0..n {
        for j in i + 1..n {
            let (lb, _) = lower_bound(f, &terms, b, &sigma, i, j);
            if lb < r {
                cand.push((i, j));
                continue;
            }
            pruned += 1;
            if near.len() < REPORT_PAIRS || lb < near[near.len() - 1].0 {
                let at = near.partition_point(|e| e.0 <= lb);
                near.insert(at, (lb, i, j));
                near.truncate(REPORT_PAIRS);
            }
        }
    }
    cand.extend(near.iter().map(|&(_, i, j)| (i, j)));

    // Pass 2: exact worst case of every candidate.
    let cells = |i: usize| f.cells_of[i].iter().map(|c| c + 1).collect::<Vec<_>>();
    let mut worst = Vec::with_capacity(cand.len());
    for &(i, j) in &cand {
        let c = pair_coeffs(&terms, i, j, nb);
        let (dist, alpha) = exact(f, &rows, &c).map_err(|st| {
            BoundsError(format!(
                "the exact worst case of agents {} and {} could not be solved (clarabel status {st})",
                f.ids[i], f.ids[j]
            ))
        })?;
        worst.push(PairWorst {
            agents: [f.ids[i], f.ids[j]],
            cells: [cells(i), cells(j)],
            same_cell: share_cell(f, i, j),
            reference_distance: ref_dist(f.reference[i], f.reference[j]),
            distance: dist,
            alpha,
            margin: dist - r,
            pair_row: with_row.contains(&(i, j)),
        });
    }
    worst.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.agents.cmp(&b.agents)));
    let below = worst.iter().filter(|w| w.distance < r * (1.0 - SIGMA_RTOL)).count() as u64;
    let keep = (below as usize).clamp(REPORT_PAIRS, TABLE_MAX);
    worst.truncate(keep);
    Ok(PairTable {
        bound: r,
        pairs: (n as u64) * (n as u64).saturating_sub(1) / 2,
        pruned,
        solved: cand.len() as u64,
        below,
        pair_rows: with_row.len(),
        worst,
    })
}

/// Certified mode: adds `nᵀD_ij α ≥ r` for every pair that shares no cell and whose worst case
/// over `b` (cells' rows, box, containment) is below r (module docs). Pairs are taken closest
/// first; each is re-solved over the rows added so far and skipped when those already fix it.
/// Errors name the pair that cannot be fixed and why.
pub fn add_pair_rows(sc: &Scenario, f: &Formation, b: &mut AlphaBounds) -> Result<(), BoundsError> {
    let r = 2.0 * (sc.safety.delta + sc.safety.epsilon);
    let n = f.len();
    let nb = f.n_pl() - 1;
    let terms = Terms::new(f);
    let sigma = cell_sigma(f, b);
    let mut rows = boundary_rows(b);
    let mut failing: Vec<(f64, usize, usize)> = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            let (lb, _) = lower_bound(f, &terms, b, &sigma, i, j);
            if lb >= r {
                continue;
            }
            let c = pair_coeffs(&terms, i, j, nb);
            let (dist, _) = exact(f, &rows, &c).map_err(|st| {
                BoundsError(format!(
                    "the exact worst case of agents {} and {} could not be solved (clarabel status {st})",
                    f.ids[i], f.ids[j]
                ))
            })?;
            if dist < r {
                failing.push((dist, i, j));
            }
        }
    }
    failing.sort_by(|a, b| a.0.total_cmp(&b.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    let name = |i: usize| {
        let cs: Vec<String> = f.cells_of[i].iter().map(|c| (c + 1).to_string()).collect();
        format!("{} (cell {})", f.ids[i], cs.join(", "))
    };
    for (dist0, i, j) in failing {
        let c = pair_coeffs(&terms, i, j, nb);
        let dref = ref_dist(f.reference[i], f.reference[j]);
        if share_cell(f, i, j) {
            // σ_min(Q_j) ≥ λ_j ≥ r / ‖a_i0 − a_j0‖ holds for every α of the cell's certified rows.
            if dist0 >= r * (1.0 - SIGMA_RTOL) {
                continue;
            }
            return Err(BoundsError(format!(
                "agents {} and {} share a cell but reach {dist0:.4} m < 2(δ+ε) = {r} m over the certified set \
                 (reference distance {dref:.4} m)",
                name(i),
                name(j)
            )));
        }
        let (dist, _) = exact(f, &rows, &c).map_err(|st| BoundsError(format!("pair QP failed: {st}")))?;
        if dist >= r {
            continue;
        }
        if dref == 0.0 {
            return Err(BoundsError(format!(
                "agents {} and {} share their reference position: no α keeps them apart",
                name(i),
                name(j)
            )));
        }
        let d = pair_matrix(f, &c);
        let ai = f.reference[i];
        let aj = f.reference[j];
        let u = [(ai[0] - aj[0]) / dref, (ai[1] - aj[1]) / dref, (ai[2] - aj[2]) / dref];
        let g: Vec<f64> = d.iter().map(|col| u[0] * col[0] + u[1] * col[1] + u[2] * col[2]).collect();
        // The largest nᵀDα the set reaches (an LP): the row is satisfiable iff it is ≥ r.
        let neg: Vec<f64> = g.iter().map(|x| -x).collect();
        let x = small_qp(nb, None, &neg, &rows).map_err(|st| {
            BoundsError(format!(
                "the α set is empty before the row of agents {} and {} (clarabel status {st})",
                name(i),
                name(j)
            ))
        })?;
        let reach: f64 = g.iter().zip(&x).map(|(a, b)| a * b).sum();
        if reach < r * (1.0 + 1e-9) {
            return Err(BoundsError(format!(
                "agents {} and {} come within {dist:.4} m < 2(δ+ε) = {r} m over the certified set (reference \
                 distance {dref:.4} m, different cells), and no α of the set keeps them apart along their reference \
                 direction: n·(p_i − p_j) reaches at most {reach:.4} m, so the sufficient row n·D α ≥ {r} would \
                 empty the set; place them further apart",
                name(i),
                name(j)
            )));
        }
        let mut coeffs: Vec<f64> = g.iter().map(|x| -x).collect();
        coeffs.push(0.0);
        rows.push((coeffs.clone(), -r));
        b.rows.push(AlphaRow {
            coeffs,
            rhs: -r,
            kind: RowKind::Pair,
            triangle: None,
            leader: None,
            pair: Some([f.ids[i], f.ids[j]]),
        });
    }
    Ok(())
}
