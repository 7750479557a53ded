//! The planner's QP (paper eqs. 18–25) and its clarabel wrapper.
//!
//! Decision vector `X = [α_1 … α_{n_pl}, s_x, s_y, s_z]` (eq. 15–17), nominal position
//! `p = R X` with `R = [Δ I₃]` (rows R_X, R_Y, R_Z of eqs. 15–17). The QP is
//!
//! ```text
//! minimise ½ XᵀHX + kᵀX                                    (18)
//! s.t.     A_ineq X ≤ B_ineq                               (19a, 20, 21)
//!          A_eq X = B_eq(t) = [0; s(t)]                     (19b, 22, 23)
//! H  = ζI + R_XᵀR_X + R_YᵀR_Y + R_ZᵀR_Z                     (24)
//! kᵀ = −c (s_x R_X + s_y R_Y + s_z R_Z)                      (25, c = 2 as printed)
//! ```
//!
//! With c = 2 (objective `paper`) this is the QP exactly as printed, and
//! `½XᵀHX + kᵀX = ½‖p − 2s‖² + ½ζ‖X‖² − 2‖s‖²`: it drives `p` toward `2s`. With c = 1
//! (objective `centroid`) it is `½‖p − s‖² + ½ζ‖X‖² − ½‖s‖²`, i.e. `‖Δα‖² + ζ‖α‖²` once s is
//! pinned: α is constant. Only `k` and `B_eq` change with t, so one clarabel solver is set up
//! once and updated in place each tick (`update_q`, `update_b`; presolve is off so the
//! updates are allowed).
//!
//! Clarabel's form is `min ½xᵀPx + qᵀx, Ax + s_c = b, s_c ∈ K`: P = H (upper triangle),
//! q = k, A = [A_eq; A_ineq], K = {0}⁴ × ℝ₊^m.

use crate::formation::Formation;
use crate::safety::{AlphaBounds, BoundsError};
use crate::scenario::Objective;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

/// What went wrong in a QP solve.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QpError {
    /// Clarabel refused the problem data or settings.
    #[error("clarabel rejected the QP at setup: {0}")]
    Setup(String),
    /// Clarabel refused an in-place data update.
    #[error("clarabel refused the in-place data update: {0}")]
    Update(String),
    /// The constraints have no solution.
    #[error("the QP is infeasible (clarabel status {status}): the α constraints are empty")]
    Infeasible {
        /// Clarabel's status.
        status: String,
    },
    /// The solver stopped without a solution.
    #[error("clarabel failed: status {status} after {iterations} iterations")]
    Failed {
        /// Clarabel's status.
        status: String,
        /// Iterations run.
        iterations: u32,
    },
    /// The solver claimed success but the result is not finite.
    #[error("clarabel returned a non-finite solution")]
    NonFinite,
    /// The returned α violates one of its rows by more than [`VERIFY_TOL`], also after a
    /// strict re-solve.
    #[error("clarabel returned α violating a row by {violation:.3e} (status {status}), also after a strict re-solve")]
    Unverified {
        /// Clarabel's status of the strict re-solve.
        status: String,
        /// The largest row violation `coeffs·α − rhs`.
        violation: f64,
    },
}

/// A returned α is flown only when every row holds within this (absolute, per row).
pub const VERIFY_TOL: f64 = 1e-9;

/// The status of a solve whose α was returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum QpStatus {
    /// Clarabel's `Solved`.
    Solved,
    /// Clarabel's `AlmostSolved` (reduced accuracy): only flown once verified against the rows.
    AlmostSolved,
}

impl QpStatus {
    /// Clarabel's name of the status.
    pub fn name(self) -> &'static str {
        match self {
            QpStatus::Solved => "Solved",
            QpStatus::AlmostSolved => "AlmostSolved",
        }
    }
}

/// `R_c = [Δ_c, e_c]`, c ∈ {x, y, z}: the rows of eqs. 15–17, length n_pl + 3.
pub fn r_rows(f: &Formation) -> [Vec<f64>; 3] {
    let n_pl = f.n_pl();
    let mut r = [vec![0.0; n_pl + 3], vec![0.0; n_pl + 3], vec![0.0; n_pl + 3]];
    for (c, row) in r.iter_mut().enumerate() {
        for (l, col) in f.delta.iter().enumerate() {
            row[l] = col[c];
        }
        row[n_pl + c] = 1.0;
    }
    r
}

/// H of eq. 24 as a dense row-major (n_pl+3)² matrix.
pub fn hessian(f: &Formation, zeta: f64) -> Vec<Vec<f64>> {
    let n = f.n_pl() + 3;
    let r = r_rows(f);
    let mut h = vec![vec![0.0; n]; n];
    for (i, hi) in h.iter_mut().enumerate() {
        for (j, hij) in hi.iter_mut().enumerate() {
            *hij = r.iter().map(|rc| rc[i] * rc[j]).sum::<f64>() + if i == j { zeta } else { 0.0 };
        }
    }
    h
}

/// The factor c of `k = −c Σ s_c R_cᵀ`: 2 as printed (eq. 25), 1 for the centroid objective.
pub fn k_factor(objective: Objective) -> f64 {
    match objective {
        Objective::Paper => 2.0,
        Objective::Centroid => 1.0,
    }
}

/// k of eq. 25 into `out` (length n_pl + 3).
pub fn linear_term_into(r: &[Vec<f64>; 3], s: [f64; 3], objective: Objective, out: &mut [f64]) {
    let c = k_factor(objective);
    for (i, o) in out.iter_mut().enumerate() {
        *o = -c * (s[0] * r[0][i] + s[1] * r[1][i] + s[2] * r[2][i]);
    }
}

/// One clarabel solver for the α QP, set up once and updated in place.
pub struct AlphaQp {
    solver: DefaultSolver<f64>,
    /// The same problem with [`strict_settings`], set up on the first re-solve.
    strict: Option<DefaultSolver<f64>>,
    p: CscMatrix<f64>,
    a: CscMatrix<f64>,
    r: [Vec<f64>; 3],
    q: Vec<f64>,
    b: Vec<f64>,
    objective: Objective,
    n_pl: usize,
    /// Number of inequality rows.
    m_ineq: usize,
    /// The inequality rows `coeffs · α ≤ rhs` the solver holds (after merging).
    rows: Vec<(Vec<f64>, f64)>,
}

impl std::fmt::Debug for AlphaQp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AlphaQp").field("n_pl", &self.n_pl).field("m_ineq", &self.m_ineq).finish()
    }
}

/// Solver settings: quiet, presolve off (so `update_q`/`update_b` are allowed), tolerances
/// 1e-9 (defaults 1e-8), no iterative refinement (measured in `benches/planner.rs`).
fn settings() -> Result<DefaultSettings<f64>, QpError> {
    // Iterative refinement costs ~30 % of a solve on this 10-variable problem; clarabel's
    // termination test uses the true residuals, so a `Solved` status still means the
    // tolerances below hold (the KKT tests check it).
    let s = DefaultSettings::<f64> {
        verbose: false,
        presolve_enable: false,
        input_sparse_dropzeros: false,
        tol_gap_abs: 1e-9,
        tol_gap_rel: 1e-9,
        tol_feas: 1e-9,
        iterative_refinement_enable: false,
        max_iter: 100,
        ..Default::default()
    };
    Ok(s)
}

/// The re-solve settings when a point fails verification: iterative refinement on, tighter
/// tolerances and more iterations.
fn strict_settings() -> DefaultSettings<f64> {
    DefaultSettings::<f64> {
        verbose: false,
        presolve_enable: false,
        input_sparse_dropzeros: false,
        tol_gap_abs: 1e-11,
        tol_gap_rel: 1e-11,
        tol_feas: 1e-11,
        iterative_refinement_enable: true,
        max_iter: 400,
        ..Default::default()
    }
}

impl AlphaQp {
    /// Sets up the QP for `bounds`' rows, with ζ and the objective.
    pub fn new(f: &Formation, zeta: f64, objective: Objective, bounds: &AlphaBounds) -> Result<Self, QpError> {
        let n_pl = f.n_pl();
        let n = n_pl + 3;
        let h = hessian(f, zeta);
        // Upper triangle of H, column by column.
        let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
        for (j, _) in h.iter().enumerate() {
            for (i, hi) in h.iter().enumerate().take(j + 1) {
                if hi[j] != 0.0 || i == j {
                    pi.push(i);
                    pj.push(j);
                    pv.push(hi[j]);
                }
            }
        }
        let p = CscMatrix::new_from_triplets(n, n, pi, pj, pv);
        // A = [A_eq (eq. 22); A_ineq (eq. 20 + certified rows)]. Rows with identical coefficients
        // are merged (the smallest right-hand side wins): the set is the same, the KKT system smaller.
        let rows = bounds.merged_rows();
        let m_ineq = rows.len();
        let m = 4 + m_ineq;
        let (mut ai, mut aj, mut av) = (Vec::new(), Vec::new(), Vec::new());
        for e in 0..4 {
            ai.push(e);
            aj.push(n_pl - 1 + e);
            av.push(1.0);
        }
        for (r, (coeffs, _)) in rows.iter().enumerate() {
            for (l, &c) in coeffs.iter().enumerate() {
                if c != 0.0 {
                    ai.push(4 + r);
                    aj.push(l);
                    av.push(c);
                }
            }
        }
        let a = CscMatrix::new_from_triplets(m, n, ai, aj, av);
        let mut b = vec![0.0; m];
        for (r, (_, rhs)) in rows.iter().enumerate() {
            b[4 + r] = *rhs;
        }
        let q = vec![0.0; n];
        let cones = [SupportedConeT::ZeroConeT(4), SupportedConeT::NonnegativeConeT(m_ineq)];
        let solver =
            DefaultSolver::new(&p, &q, &a, &b, &cones, settings()?).map_err(|e| QpError::Setup(e.to_string()))?;
        if !solver.is_data_update_allowed() {
            return Err(QpError::Setup("clarabel does not allow in-place updates of this problem".into()));
        }
        Ok(Self { solver, strict: None, p, a, r: r_rows(f), q, b, objective, n_pl, m_ineq, rows })
    }

    /// Solves for `s` (`B_eq = [0; s]`, k from s), writing α (length n_pl) into `alpha`.
    /// Allocation-free apart from what clarabel does inside `solve`. The α written is not yet
    /// verified against the rows ([`AlphaQp::max_violation`]; [`crate::planner::Planner`] does).
    pub fn solve(&mut self, s: [f64; 3], alpha: &mut [f64]) -> Result<QpStatus, QpError> {
        linear_term_into(&self.r, s, self.objective, &mut self.q);
        self.b[1..4].copy_from_slice(&s);
        self.solver.update_q(&self.q).map_err(|e| QpError::Update(e.to_string()))?;
        self.solver.update_b(&self.b).map_err(|e| QpError::Update(e.to_string()))?;
        self.solver.solve();
        Self::take(&self.solver, self.n_pl, alpha)
    }

    /// The same solve with the strict settings (iterative refinement, tolerances 1e-11, 400
    /// iterations), on a second solver set up the first time it is needed.
    pub fn solve_strict(&mut self, s: [f64; 3], alpha: &mut [f64]) -> Result<QpStatus, QpError> {
        linear_term_into(&self.r, s, self.objective, &mut self.q);
        self.b[1..4].copy_from_slice(&s);
        if self.strict.is_none() {
            let m_ineq = self.m_ineq;
            let cones = [SupportedConeT::ZeroConeT(4), SupportedConeT::NonnegativeConeT(m_ineq)];
            let solver = DefaultSolver::new(&self.p, &self.q, &self.a, &self.b, &cones, strict_settings())
                .map_err(|e| QpError::Setup(e.to_string()))?;
            self.strict = Some(solver);
        }
        let Some(solver) = self.strict.as_mut() else { return Err(QpError::Setup("no strict solver".into())) };
        solver.update_q(&self.q).map_err(|e| QpError::Update(e.to_string()))?;
        solver.update_b(&self.b).map_err(|e| QpError::Update(e.to_string()))?;
        solver.solve();
        Self::take(solver, self.n_pl, alpha)
    }

    fn take(solver: &DefaultSolver<f64>, n_pl: usize, alpha: &mut [f64]) -> Result<QpStatus, QpError> {
        let sol = &solver.solution;
        let status = match sol.status {
            SolverStatus::Solved => QpStatus::Solved,
            SolverStatus::AlmostSolved => QpStatus::AlmostSolved,
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                return Err(QpError::Infeasible { status: format!("{:?}", sol.status) })
            }
            st => return Err(QpError::Failed { status: format!("{st:?}"), iterations: sol.iterations }),
        };
        if sol.x.iter().any(|x| !x.is_finite()) {
            return Err(QpError::NonFinite);
        }
        alpha.copy_from_slice(&sol.x[..n_pl]);
        Ok(status)
    }

    /// The largest violation `max(0, coeffs·α − rhs)` of the solver's rows at `alpha`
    /// (α order, length n_pl; the core's coefficient is 0 in every row).
    pub fn max_violation(&self, alpha: &[f64]) -> f64 {
        self.rows.iter().map(|(c, rhs)| c.iter().zip(alpha).map(|(c, a)| c * a).sum::<f64>() - rhs).fold(0.0, f64::max)
    }

    /// The full primal solution X of the last solve.
    pub fn x(&self) -> &[f64] {
        &self.solver.solution.x
    }
    /// Clarabel's duals z of the last solve (4 equality rows, then the inequality rows).
    pub fn z(&self) -> &[f64] {
        &self.solver.solution.z
    }
    /// Clarabel's slacks s_c of the last solve.
    pub fn slacks(&self) -> &[f64] {
        &self.solver.solution.s
    }
    /// The current q (= k) and b.
    pub fn q_b(&self) -> (&[f64], &[f64]) {
        (&self.q, &self.b)
    }
    /// Clarabel's iteration count of the last solve.
    pub fn iterations(&self) -> u32 {
        self.solver.solution.iterations
    }
    /// The inequality rows `coeffs · α ≤ rhs` in the solver, in the order of its duals
    /// `z[4..]` (rows of [`AlphaBounds`] with identical coefficients merged).
    pub fn rows(&self) -> &[(Vec<f64>, f64)] {
        &self.rows
    }
    /// Number of inequality rows.
    pub fn m_ineq(&self) -> usize {
        self.m_ineq
    }
}

/// A point of the α constraint set (the centroid QP's minimiser at s = 0), or why there is none.
pub fn feasible_point(f: &Formation, bounds: &AlphaBounds) -> Result<Vec<f64>, BoundsError> {
    let mut qp = AlphaQp::new(f, 1e-3, Objective::Centroid, bounds).map_err(|e| BoundsError(e.to_string()))?;
    let mut alpha = vec![0.0; f.n_pl()];
    match qp.solve([0.0; 3], &mut alpha) {
        Ok(_) => Ok(alpha),
        Err(QpError::Infeasible { .. }) => Err(BoundsError(
            "the certified rows of the triangles are jointly infeasible together with the α box and containment \
             (each triangle alone is feasible, but neighbouring triangles share a leader and no α satisfies all)"
                .into(),
        )),
        Err(e) => Err(BoundsError(e.to_string())),
    }
}
