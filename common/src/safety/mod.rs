//! Safety: the α bounds, per-triangle singular values, every pair's worst case and the
//! distance monitor (paper §4; the corrections of `docs/math.md`). The certificate that
//! judges a scenario with them is [`crate::certificate`].
//!
//! Inside triangle cell j = (core, boundary l, boundary m) the desired positions are an
//! affine image of the reference ones, `p_i = Q_j a_i0 + b_j` (paper eq. 27). `Q_j` maps
//! `a_l0 → α_l a_l0`, `a_m0 → α_m a_m0` and the cell normal `n → ᾱ n` (ᾱ = (α_l+α_m)/2; the
//! normal is free because every agent of the cell lies in its plane). The paper asks for
//! `σ_min(Q_j) ≥ λ_j = 2(δ+ε)/p_min,j` (eq. 29) and claims that `α_l ≥ α_min = max_j λ_j`
//! (eq. 30) gives it. It does not when α_l ≠ α_m and θ_j ≠ 90°; the closed form is
//!
//! ```text
//! F = 2ᾱ² + h²(κ² + κ⁻²),  h = (α_m − α_l)/2,  κ_j = cot(θ_j/2)
//! σ_min² = (F − √(F² − 4α_l²α_m²)) / 2
//! ```
//!
//! evaluated without cancellation as `2α_lα_m / (√(4ᾱ² + h²(κ−κ⁻¹)²) + |h|(κ+κ⁻¹))`
//! ([`sigma_min_closed_form`]).
//!
//! Two linear sufficient conditions are guarantees (proofs in `docs/math.md`):
//! - **Weyl rows**: `(1+k)α_l + (1−k)α_m ≥ 2λ` and `(1−k)α_l + (1+k)α_m ≥ 2λ`
//!   (from `σ_min(ᾱI + hM) ≥ ᾱ − ‖M‖|h|`), with `k = ‖M‖ = max(κ, 1/κ)`: κ for θ ≤ 90°, but
//!   1/κ for an obtuse cell (see [`weyl_constant`]);
//! - **box rule**: `α_l, α_m ≥ λ / sin θ` (from `σ_min ≥ min(α_l, α_m) sin θ`).
//!
//! The `certified` constraint mode picks, per triangle, the rule that keeps more of the α box
//! (see [`AlphaBounds::new`]) and adds the per-leader containment bounds
//! `α_l ≤ (a_max − 2(δ+ε))/‖a_l0‖`.
//!
//! The worst case of σ_min over a box `[a₀,a₁]×[b₀,b₁]` (0 < a₀, b₀) is attained at a corner
//! (σ_min is 1-homogeneous, and along an edge it increases up to α_l = α_m and decreases
//! after; proof in `docs/math.md`), so [`worst_sigma_box`] is exact.

pub mod pairs;

use crate::formation::{norm, Formation};
use crate::scenario::{ConstraintMode, Scenario};
use nalgebra::Matrix3;
pub use pairs::{PairTable, PairWorst};
use serde::{Deserialize, Serialize};

/// Relative tolerance below which σ_min < λ is attributed to rounding / solver tolerance and
/// not reported as a violation: a violation is `σ_min < λ (1 − SIGMA_RTOL)`.
pub const SIGMA_RTOL: f64 = 1e-6;

/// The smallest singular value of `Q_j` from the closed form (module docs), for
/// `α_l, α_m > 0` and `κ_j = cot(θ_j/2)`.
///
/// The two singular values σ₁ ≥ σ₂ of the in-plane block satisfy `σ₁² + σ₂² = F` and
/// `σ₁σ₂ = α_lα_m`, so with `ᾱ² − h² = α_lα_m`
///
/// ```text
/// (σ₁ + σ₂)² = F + 2α_lα_m = 4ᾱ² + h²(κ − κ⁻¹)²
/// (σ₁ − σ₂)² = F − 2α_lα_m = h²(κ + κ⁻¹)²
/// σ_min = σ₂ = 2α_lα_m / (√(4ᾱ² + h²(κ − κ⁻¹)²) + |h|(κ + κ⁻¹))
/// ```
///
/// Every term is a sum of non-negative quantities: no `F² − 4α_l²α_m²` cancellation, so the
/// result is accurate to a few ulps also at α_l ≈ α_m (where the textbook form loses ≈ 1e-8).
/// The normal direction's singular value ᾱ is never smaller (`σ₂ ≤ √(α_lα_m) ≤ ᾱ`).
pub fn sigma_min_closed_form(alpha_l: f64, alpha_m: f64, kappa: f64) -> f64 {
    let abar = 0.5 * (alpha_l + alpha_m);
    let h = 0.5 * (alpha_m - alpha_l);
    let ki = 1.0 / kappa;
    let sum = (4.0 * abar * abar + h * h * (kappa - ki) * (kappa - ki)).sqrt();
    let diff = h.abs() * (kappa + ki);
    let den = sum + diff;
    if den <= 0.0 {
        return 0.0;
    }
    2.0 * alpha_l * alpha_m / den
}

/// `Q_j` built from the real geometry: `Q a_l0 = α_l a_l0`, `Q a_m0 = α_m a_m0`,
/// `Q n = ᾱ n` with `n = a_l0 × a_m0` (paper eq. 27, the Jacobian of the cell's affine map).
/// `None` when `a_l0`, `a_m0` are collinear.
pub fn triangle_q(alpha_l: f64, alpha_m: f64, a_l0: [f64; 3], a_m0: [f64; 3]) -> Option<Matrix3<f64>> {
    let al = nalgebra::Vector3::from(a_l0);
    let am = nalgebra::Vector3::from(a_m0);
    let n = al.cross(&am);
    let c = Matrix3::from_columns(&[al, am, n]);
    let img = Matrix3::from_columns(&[al * alpha_l, am * alpha_m, n * (0.5 * (alpha_l + alpha_m))]);
    c.try_inverse().map(|ci| img * ci)
}

/// σ_min of [`triangle_q`] by SVD (nalgebra); NaN for collinear references.
pub fn sigma_min_svd(alpha_l: f64, alpha_m: f64, a_l0: [f64; 3], a_m0: [f64; 3]) -> f64 {
    match triangle_q(alpha_l, alpha_m, a_l0, a_m0) {
        Some(q) => q.singular_values().min(),
        None => f64::NAN,
    }
}

/// σ_min of every triangle for the α vector `alpha` (α order, length n_pl), into `out`
/// (length = number of triangles). Closed form; no allocation.
pub fn triangle_sigmas_into(f: &Formation, alpha: &[f64], out: &mut [f64]) {
    for (o, t) in out.iter_mut().zip(&f.triangles) {
        *o = sigma_min_closed_form(alpha[t.l], alpha[t.m], t.kappa);
    }
}

/// σ_min of every triangle for the α vector `alpha` (see [`triangle_sigmas_into`]).
pub fn triangle_sigmas(f: &Formation, alpha: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; f.triangles.len()];
    triangle_sigmas_into(f, alpha, &mut out);
    out
}

/// `λ_j = 2(δ+ε)/p_min,j` for every triangle (paper eq. 29).
pub fn lambdas(sc: &Scenario, f: &Formation) -> Vec<f64> {
    let r = 2.0 * (sc.safety.delta + sc.safety.epsilon);
    f.triangles.iter().map(|t| r / t.p_min).collect()
}

/// The distance monitor: the smallest pairwise distance between `points` and the pair
/// `(i, j)`, `i < j`, at which it occurs (first pair in index order on ties).
/// Fewer than two points give `(∞, 0, 0)`. On a grid, O(N) ([`crate::spatial::closest_pair`]).
pub fn min_distance(points: &[[f64; 3]]) -> (f64, usize, usize) {
    crate::spatial::closest_pair(points)
}

/// Exact worst case (minimum) of σ_min over the box `[a0,a1]×[b0,b1]` (all > 0): the
/// minimum over the corners (module docs). Returns `(σ, [α_l, α_m])`.
pub fn worst_sigma_box(a: [f64; 2], b: [f64; 2], kappa: f64) -> (f64, [f64; 2]) {
    let mut best = (f64::INFINITY, [a[0], b[0]]);
    for &x in &a {
        for &y in &b {
            let s = sigma_min_closed_form(x, y, kappa);
            if s < best.0 {
                best = (s, [x, y]);
            }
        }
    }
    best
}

/// Minimum of σ_min over a convex polygon in the (α_l, α_m) plane, by dense sampling of its
/// edges refined by golden-section search (by 1-homogeneity the minimum lies on the
/// boundary). Numerical, used for reporting; a certified polygon is safe by construction.
pub fn worst_sigma_polygon(poly: &[[f64; 2]], kappa: f64) -> (f64, [f64; 2]) {
    let mut best = (f64::INFINITY, [f64::NAN, f64::NAN]);
    let n = poly.len();
    for e in 0..n {
        let (p, q) = (poly[e], poly[(e + 1) % n]);
        let at = |u: f64| [p[0] + u * (q[0] - p[0]), p[1] + u * (q[1] - p[1])];
        let val = |u: f64| {
            let x = at(u);
            sigma_min_closed_form(x[0], x[1], kappa)
        };
        const SAMPLES: usize = 256;
        let (mut bu, mut bv) = (0.0, val(0.0));
        for k in 1..=SAMPLES {
            let u = k as f64 / SAMPLES as f64;
            let v = val(u);
            if v < bv {
                (bu, bv) = (u, v);
            }
        }
        // Golden section on the bracket around the best sample.
        let h = 1.0 / SAMPLES as f64;
        let (mut lo, mut hi) = ((bu - h).max(0.0), (bu + h).min(1.0));
        let g = 0.5 * (5f64.sqrt() - 1.0);
        for _ in 0..60 {
            let (x1, x2) = (hi - g * (hi - lo), lo + g * (hi - lo));
            if val(x1) < val(x2) {
                hi = x2;
            } else {
                lo = x1;
            }
        }
        let um = 0.5 * (lo + hi);
        let vm = val(um);
        if vm < bv {
            (bu, bv) = (um, vm);
        }
        if bv < best.0 {
            best = (bv, at(bu));
        }
    }
    best
}

/// Clips a convex polygon to the half-plane `c[0] x + c[1] y ≤ c[2]` (Sutherland–Hodgman).
fn clip(poly: &[[f64; 2]], c: [f64; 3]) -> Vec<[f64; 2]> {
    let inside = |p: [f64; 2]| c[0] * p[0] + c[1] * p[1] - c[2];
    let mut out = Vec::with_capacity(poly.len() + 1);
    for i in 0..poly.len() {
        let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
        let (fp, fq) = (inside(p), inside(q));
        if fp <= 0.0 {
            out.push(p);
        }
        if (fp < 0.0 && fq > 0.0) || (fp > 0.0 && fq < 0.0) {
            let u = fp / (fp - fq);
            out.push([p[0] + u * (q[0] - p[0]), p[1] + u * (q[1] - p[1])]);
        }
    }
    out
}

/// Area of a polygon (shoelace).
fn area(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    if n < 3 {
        return 0.0;
    }
    let mut s = 0.0;
    for i in 0..n {
        let (p, q) = (poly[i], poly[(i + 1) % n]);
        s += p[0] * q[1] - q[0] * p[1];
    }
    0.5 * s.abs()
}

fn rect(a: [f64; 2], b: [f64; 2]) -> Vec<[f64; 2]> {
    vec![[a[0], b[0]], [a[1], b[0]], [a[1], b[1]], [a[0], b[1]]]
}

/// The norm `‖M‖ = ‖C diag(−1, 1) C⁻¹‖` of a cell: `max(κ, 1/κ)` with `κ = cot(θ/2)`.
///
/// M is an oblique reflection (M² = I), so ‖M‖ ≥ 1; its singular values are κ and 1/κ. For
/// θ ≤ 90° that is κ, as docs/mlcd-math.md states; for an obtuse cell (θ > 90°, κ < 1) it is
/// 1/κ = tan(θ/2), and Weyl rows built with κ would not be a guarantee.
pub fn weyl_constant(kappa: f64) -> f64 {
    kappa.max(1.0 / kappa)
}

/// The two Weyl rows of a triangle as half-planes `c·(α_l, α_m) ≤ rhs`:
/// `(1+k)α_l + (1−k)α_m ≥ 2λ`, `(1−k)α_l + (1+k)α_m ≥ 2λ`, `k = ‖M‖` ([`weyl_constant`]).
fn weyl_halfplanes(kappa: f64, lambda: f64) -> [[f64; 3]; 2] {
    let k = weyl_constant(kappa);
    [[-(1.0 + k), -(1.0 - k), -2.0 * lambda], [-(1.0 - k), -(1.0 + k), -2.0 * lambda]]
}

/// The part of the box `[a₀,a₁]×[b₀,b₁]` of (α_l, α_m) where both Weyl rows of a triangle
/// (κ, λ) hold, as a convex polygon (empty when they cannot hold in the box).
pub fn weyl_set(a: [f64; 2], b: [f64; 2], kappa: f64, lambda: f64) -> Vec<[f64; 2]> {
    let mut poly = rect(a, b);
    for hp in weyl_halfplanes(kappa, lambda) {
        poly = clip(&poly, hp);
    }
    poly
}

/// Which sufficient condition certifies a triangle in `certified` mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub enum SafetyRule {
    /// `(1±k)α_l + (1∓k)α_m ≥ 2λ`, `k = max(κ, 1/κ)`.
    Weyl,
    /// `α_l, α_m ≥ λ / sin θ`.
    BoxRule,
}

/// What a row of the α constraints is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub enum RowKind {
    /// `−α_l ≤ −α_min` (paper eqs. 20–21, upper half).
    BoxLower,
    /// `α_l ≤ α_max` (paper eqs. 20–21, lower half).
    BoxUpper,
    /// A Weyl row of a triangle.
    Weyl,
    /// A box-rule row `−α_l ≤ −λ/sin θ` of a triangle.
    BoxRule,
    /// `α_l ≤ (a_max − 2(δ+ε))/‖a_l0‖`.
    Containment,
    /// A certified pair row `nᵀD_ij α ≥ 2(δ+ε)` of two agents in different cells
    /// ([`pairs::add_pair_rows`]).
    Pair,
}

/// One linear inequality on α: `Σ_l coeffs[l] α_l ≤ rhs` (α order, length n_pl).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct AlphaRow {
    /// Coefficients over the α vector (α order; the core's is always 0).
    pub coeffs: Vec<f64>,
    /// Right-hand side.
    pub rhs: f64,
    /// What the row is.
    pub kind: RowKind,
    /// The triangle (0-based) a safety row belongs to.
    pub triangle: Option<usize>,
    /// The α index a box or containment row bounds.
    pub leader: Option<usize>,
    /// The agent ids of a pair row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pair: Option<[u32; 2]>,
}

/// The active α constraints of a planner, serialisable: every row of `A_ineq α ≤ B_ineq`
/// restricted to α (the s columns of eq. 20 are zero), plus how they were derived.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct AlphaBounds {
    /// The constraint mode these bounds implement.
    pub mode: ConstraintMode,
    /// Effective α_min.
    pub alpha_min: f64,
    /// `"safety.alpha_min"` or `"eq. 30"`.
    pub alpha_min_source: String,
    /// Effective α_max.
    pub alpha_max: f64,
    /// `"safety.alpha_max"` or `"eq. 31"`.
    pub alpha_max_source: String,
    /// λ_j per triangle.
    pub lambda: Vec<f64>,
    /// The rule used per triangle (certified mode; `None` in paper mode).
    pub rules: Vec<Option<SafetyRule>>,
    /// Per boundary leader (α index): `(a_max − 2(δ+ε))/‖a_l0‖`.
    pub containment: Vec<f64>,
    /// Per α index: the tightest simple lower bound the rows imply (core: 0).
    pub lower: Vec<f64>,
    /// Per α index: the tightest simple upper bound the rows imply (core: 0).
    pub upper: Vec<f64>,
    /// Every inequality row, box rows first in the order of eq. 20.
    pub rows: Vec<AlphaRow>,
}

/// Why the α bounds of a scenario are empty or make the QP infeasible.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{0}")]
pub struct BoundsError(pub String);

impl AlphaRow {
    /// A row on one α: `c·α_l ≤ rhs` (α order, length n_pl).
    fn leader(n_pl: usize, l: usize, c: f64, rhs: f64, kind: RowKind, triangle: Option<usize>) -> Self {
        let mut coeffs = vec![0.0; n_pl];
        coeffs[l] = c;
        Self { coeffs, rhs, kind, triangle, leader: Some(l), pair: None }
    }
}

/// The box `[α_min, α_max]` and where each end comes from.
struct BoxLimits {
    alpha_min: f64,
    alpha_min_source: String,
    alpha_max: f64,
    alpha_max_source: String,
    /// 2(δ+ε).
    margin: f64,
}

impl BoxLimits {
    /// α_min = `safety.alpha_min`, else eq. 30 `max_j λ_j`; α_max = `safety.alpha_max`, else
    /// eq. 31 `(a_max − 2(δ+ε))/a_0`. Errors when the box is not finite, empty or not positive.
    fn of(sc: &Scenario, f: &Formation, lambda: &[f64]) -> Result<Self, BoundsError> {
        let margin = 2.0 * (sc.safety.delta + sc.safety.epsilon);
        let (alpha_min, alpha_min_source) = match sc.safety.alpha_min {
            Some(v) => (v, "safety.alpha_min".to_string()),
            None => (lambda.iter().copied().fold(0.0, f64::max), "eq. 30".to_string()),
        };
        let (alpha_max, alpha_max_source) = match sc.safety.alpha_max {
            Some(v) => (v, "safety.alpha_max".to_string()),
            None => ((sc.safety.a_max - margin) / f.a0(), "eq. 31".to_string()),
        };
        if !(alpha_min.is_finite() && alpha_max.is_finite()) {
            return Err(BoundsError(format!("the α bounds are not finite (α_min = {alpha_min}, α_max = {alpha_max})")));
        }
        if alpha_min > alpha_max {
            return Err(BoundsError(format!(
                "α_min = {alpha_min:.4} ({alpha_min_source}) is greater than α_max = {alpha_max:.4} ({alpha_max_source}): \
                 the α box is empty"
            )));
        }
        if alpha_max <= 0.0 {
            return Err(BoundsError(format!(
                "α_max = {alpha_max:.4} ({alpha_max_source}) is not positive: a_max = {} leaves no room for \
                 2(δ+ε) = {margin}",
                sc.safety.a_max
            )));
        }
        Ok(Self { alpha_min, alpha_min_source, alpha_max, alpha_max_source, margin })
    }
}

fn triangle_name(f: &Formation, j: usize) -> String {
    let t = &f.triangles[j];
    let core = f.ids[f.primary[f.n_pl() - 1]];
    format!("triangle {} (core {core}, leaders {}, {})", j + 1, f.ids[f.primary[t.l]], f.ids[f.primary[t.m]])
}

impl AlphaBounds {
    /// Derives the α constraints of `sc.planner.constraints`.
    ///
    /// - α_min = `safety.alpha_min`, else eq. 30: `max_j λ_j`;
    /// - α_max = `safety.alpha_max`, else eq. 31: `(a_max − 2(δ+ε))/a_0`, `a_0 = max_l ‖a_l0‖`;
    /// - `paper`: the box rows of eqs. 20–21 only;
    /// - `certified`: the box, then per triangle the rule (Weyl or box rule) whose safe set keeps
    ///   the larger area of the triangle's box `[α_min, u_l]×[α_min, u_m]`,
    ///   `u_l = min(α_max, containment_l)`, then the containment rows, then one row per
    ///   cross-cell pair that would otherwise come closer than 2(δ+ε) ([`pairs`]).
    ///
    /// Errors name the binding bound and triangle when the constraint set is empty in a way
    /// visible per leader or per triangle (the joint check is [`crate::load::check_bounds`]).
    pub fn new(sc: &Scenario, f: &Formation) -> Result<Self, BoundsError> {
        Self::with_mode(sc, f, sc.planner.constraints)
    }

    /// [`AlphaBounds::new`] for an explicit mode: [`AlphaBounds::per_cell`], then in certified
    /// mode the pair rows of [`pairs::add_pair_rows`] for the cross-cell pairs the cells' rows
    /// leave below 2(δ+ε) (an error names a pair no such row can fix).
    pub fn with_mode(sc: &Scenario, f: &Formation, mode: ConstraintMode) -> Result<Self, BoundsError> {
        let mut b = Self::per_cell(sc, f, mode)?;
        if mode == ConstraintMode::Certified {
            pairs::add_pair_rows(sc, f, &mut b)?;
        }
        Ok(b)
    }

    /// The rows that do not depend on pairs: the box, and in certified mode each cell's rule
    /// and the containment rows (what [`crate::load::check_bounds`] checks at load).
    pub fn per_cell(sc: &Scenario, f: &Formation, mode: ConstraintMode) -> Result<Self, BoundsError> {
        let n_pl = f.n_pl();
        let nb = n_pl - 1;
        let lambda = lambdas(sc, f);
        let lim = BoxLimits::of(sc, f, &lambda)?;
        let containment: Vec<f64> =
            (0..nb).map(|l| (sc.safety.a_max - lim.margin) / norm(f.reference[f.primary[l]])).collect();
        let mut b = Self {
            mode,
            alpha_min: lim.alpha_min,
            alpha_min_source: lim.alpha_min_source.clone(),
            alpha_max: lim.alpha_max,
            alpha_max_source: lim.alpha_max_source.clone(),
            lambda,
            rules: vec![None; f.triangles.len()],
            containment,
            lower: vec![lim.alpha_min; n_pl],
            upper: vec![lim.alpha_max; n_pl],
            rows: Vec::new(),
        };
        b.lower[nb] = 0.0;
        b.upper[nb] = 0.0;
        b.push_box_rows(n_pl);
        if mode == ConstraintMode::Certified {
            b.clip_upper_by_containment(sc, f, &lim)?;
            let base_upper = b.upper.clone();
            for j in 0..f.triangles.len() {
                b.push_triangle_rule(f, j, &base_upper)?;
            }
            b.push_containment_rows(n_pl);
            // A box rule is only chosen when λ/sin θ ≤ u_l, u_m, so every leader's interval
            // [lower, upper] is non-empty here; the joint check is `load::check_bounds`.
        }
        Ok(b)
    }

    /// The paper's box rows (eqs. 20–21): `−α_l ≤ −α_min` for every boundary leader, then
    /// `α_l ≤ α_max`.
    fn push_box_rows(&mut self, n_pl: usize) {
        let nb = n_pl - 1;
        for l in 0..nb {
            self.rows.push(AlphaRow::leader(n_pl, l, -1.0, -self.alpha_min, RowKind::BoxLower, None));
        }
        for l in 0..nb {
            self.rows.push(AlphaRow::leader(n_pl, l, 1.0, self.alpha_max, RowKind::BoxUpper, None));
        }
    }

    /// Certified mode: `u_l = min(α_max, (a_max − 2(δ+ε))/‖a_l0‖)`; an error names the leader
    /// whose containment bound is below α_min.
    fn clip_upper_by_containment(&mut self, sc: &Scenario, f: &Formation, lim: &BoxLimits) -> Result<(), BoundsError> {
        for l in 0..f.n_pl() - 1 {
            if self.containment[l] < self.upper[l] {
                self.upper[l] = self.containment[l];
            }
            if self.upper[l] < lim.alpha_min {
                return Err(BoundsError(format!(
                    "containment allows α_{} ≤ {:.4} ((a_max − 2(δ+ε))/‖a_l0‖ = ({} − {})/{:.4}) but \
                     α_min = {:.4} ({})",
                    f.ids[f.primary[l]],
                    self.containment[l],
                    sc.safety.a_max,
                    lim.margin,
                    norm(f.reference[f.primary[l]]),
                    lim.alpha_min,
                    lim.alpha_min_source
                )));
            }
        }
        Ok(())
    }

    /// Certified mode, triangle j: the rule (box rule `α_l, α_m ≥ λ/sin θ` or the two Weyl
    /// rows) whose safe set keeps the larger area of the box `[α_min, u_l]×[α_min, u_m]`
    /// (ties to the box rule); an error when neither can hold under `base_upper`.
    fn push_triangle_rule(&mut self, f: &Formation, j: usize, base_upper: &[f64]) -> Result<(), BoundsError> {
        let n_pl = f.n_pl();
        let t = &f.triangles[j];
        let (alpha_min, alpha_max, lambda) = (self.alpha_min, self.alpha_max, self.lambda[j]);
        let (ul, um) = (base_upper[t.l], base_upper[t.m]);
        let r = lambda / t.theta.sin();
        let box_area = (ul - r.max(alpha_min)).max(0.0) * (um - r.max(alpha_min)).max(0.0);
        let poly = weyl_set([alpha_min, ul], [alpha_min, um], t.kappa, lambda);
        let weyl_area = area(&poly);
        // Feasibility separately from area, so a degenerate box (α_min = u_l) still works.
        let box_feasible = r.max(alpha_min) <= ul.min(um);
        let weyl_feasible = !poly.is_empty();
        if !box_feasible && !weyl_feasible {
            let binding = if ul <= um { t.l } else { t.m };
            let why = if base_upper[binding] < alpha_max { "containment" } else { "α_max" };
            return Err(BoundsError(format!(
                "{} needs α ≥ {r:.4} by the box rule (λ/sin θ = {:.4}/sin {:.1}°) and the Weyl rows \
                 (1±k)α_l + (1∓k)α_m ≥ 2λ (k = {:.3}) cannot hold either, but {why} allows α_{} ≤ {:.4}",
                triangle_name(f, j),
                lambda,
                t.theta.to_degrees(),
                weyl_constant(t.kappa),
                f.ids[f.primary[binding]],
                base_upper[binding]
            )));
        }
        // Ties (up to rounding) go to the box rule: it is a per-leader bound.
        if box_feasible && (!weyl_feasible || box_area >= weyl_area * (1.0 - 1e-9)) {
            self.rules[j] = Some(SafetyRule::BoxRule);
            for l in [t.l, t.m] {
                self.rows.push(AlphaRow::leader(n_pl, l, -1.0, -r, RowKind::BoxRule, Some(j)));
                self.lower[l] = self.lower[l].max(r);
            }
        } else {
            self.rules[j] = Some(SafetyRule::Weyl);
            for hp in weyl_halfplanes(t.kappa, lambda) {
                let mut c = vec![0.0; n_pl];
                c[t.l] = hp[0];
                c[t.m] = hp[1];
                self.rows.push(AlphaRow {
                    coeffs: c,
                    rhs: hp[2],
                    kind: RowKind::Weyl,
                    triangle: Some(j),
                    leader: None,
                    pair: None,
                });
            }
        }
        Ok(())
    }

    /// Certified mode: `α_l ≤ (a_max − 2(δ+ε))/‖a_l0‖` for every boundary leader.
    fn push_containment_rows(&mut self, n_pl: usize) {
        for l in 0..n_pl - 1 {
            let c = self.containment[l];
            self.rows.push(AlphaRow::leader(n_pl, l, 1.0, c, RowKind::Containment, None));
        }
    }

    /// The rows of these bounds with rows of identical coefficients merged into the tightest
    /// one, in first-appearance order (what the QP and the pair analysis use).
    pub fn merged_rows(&self) -> Vec<(Vec<f64>, f64)> {
        let mut out: Vec<(Vec<f64>, f64)> = Vec::with_capacity(self.rows.len());
        for r in &self.rows {
            match out.iter_mut().find(|(c, _)| *c == r.coeffs) {
                Some((_, rhs)) => *rhs = rhs.min(r.rhs),
                None => out.push((r.coeffs.clone(), r.rhs)),
            }
        }
        out
    }

    /// True when `alpha` (α order) satisfies every row within `tol` (absolute, on each row).
    pub fn contains(&self, alpha: &[f64], tol: f64) -> bool {
        self.rows.iter().all(|r| r.coeffs.iter().zip(alpha).map(|(c, a)| c * a).sum::<f64>() <= r.rhs + tol)
    }

    /// The largest row violation `max(0, coeffs·α − rhs)`.
    pub fn max_violation(&self, alpha: &[f64]) -> f64 {
        self.rows
            .iter()
            .map(|r| r.coeffs.iter().zip(alpha).map(|(c, a)| c * a).sum::<f64>() - r.rhs)
            .fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_and_area_of_a_unit_square_cut_on_its_diagonal() {
        let sq = rect([0.0, 1.0], [0.0, 1.0]);
        assert!((area(&sq) - 1.0).abs() < 1e-15);
        let half = clip(&sq, [1.0, 1.0, 1.0]);
        assert!((area(&half) - 0.5).abs() < 1e-15);
        assert!(clip(&sq, [1.0, 1.0, -1.0]).len() < 3);
    }

    #[test]
    fn min_distance_finds_the_closest_pair() {
        let p = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [3.0, 0.5, 0.0], [10.0, 0.0, 0.0]];
        let (d, i, j) = min_distance(&p);
        assert!((d - 0.5).abs() < 1e-15);
        assert_eq!((i, j), (1, 2));
        assert_eq!(min_distance(&p[..1]).0, f64::INFINITY);
    }

    #[test]
    fn equal_alphas_give_sigma_alpha() {
        for &k in &[0.5, 1.0, 2.385] {
            assert!((sigma_min_closed_form(1.7, 1.7, k) - 1.7).abs() < 1e-14);
        }
    }
}
