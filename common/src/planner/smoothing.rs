//! The C⁴ smoothing of α: a 5th-order critically damped prefilter `ω⁵/(s+ω)⁵`.
//!
//! The QP output `u_k` is held over each tick (zero-order hold) and drives, per leader,
//!
//! ```text
//! y⁽⁵⁾ + 5ω y⁽⁴⁾ + 10ω² y⁽³⁾ + 10ω³ ÿ + 5ω⁴ ẏ + ω⁵ y = ω⁵ u
//! ```
//!
//! in companion form with state `x = [y, ẏ, ÿ, y⁽³⁾, y⁽⁴⁾]`, which *is* the jet the leaders use
//! (`Jet1`). The state is continuous, so α and its derivatives up to snap are continuous across
//! ticks; only y⁽⁵⁾ jumps when u does. Discretisation is exact for a held input:
//! `x_{k+1} = Φ x_k + Γ u_k` with `[Φ Γ; 0 1] = exp([A B; 0 0] T)` (matrix exponential).
//!
//! **Why the output stays in the certified set.** The impulse response of `ω⁵/(s+ω)⁵` is
//! `h(t) = ω⁵ t⁴ e^{−ωt} / 4!`, non-negative with unit integral. Starting at rest on `u_0`
//! (as if `u = u_0` for all t < 0), `y(t) = ∫ h(t−τ) u(τ) dτ` is a weighted average of past
//! inputs with non-negative weights summing to 1: a convex combination of QP outputs. The
//! certified set is a polytope (convex), and the prefilter acts on every leader with the same
//! weights, so the α *vector* is a convex combination of α vectors in the set, hence in it.

use crate::jet::{Jet1, JET_ORDERS};
use nalgebra::{SMatrix, SVector};

/// The exact ZOH discretisation of `ω⁵/(s+ω)⁵` over one period.
#[derive(Debug, Clone, PartialEq)]
pub struct Prefilter {
    /// ω_f (rad/s).
    pub omega: f64,
    /// Period T (s).
    pub period: f64,
    /// Φ = e^{AT}.
    pub phi: SMatrix<f64, 5, 5>,
    /// Γ = ∫₀ᵀ e^{Aτ} dτ B.
    pub gamma: SVector<f64, 5>,
}

/// The companion matrix A and input B of `ω⁵/(s+ω)⁵`.
pub fn companion(omega: f64) -> (SMatrix<f64, 5, 5>, SVector<f64, 5>) {
    let w = omega;
    let mut a = SMatrix::<f64, 5, 5>::zeros();
    for i in 0..4 {
        a[(i, i + 1)] = 1.0;
    }
    // (s+ω)⁵ = s⁵ + 5ω s⁴ + 10ω² s³ + 10ω³ s² + 5ω⁴ s + ω⁵
    let c = [w.powi(5), 5.0 * w.powi(4), 10.0 * w.powi(3), 10.0 * w * w, 5.0 * w];
    for (i, ci) in c.iter().enumerate() {
        a[(4, i)] = -ci;
    }
    let mut b = SVector::<f64, 5>::zeros();
    b[4] = w.powi(5);
    (a, b)
}

impl Prefilter {
    /// Discretises the prefilter of bandwidth `omega` for the period `period`.
    pub fn new(omega: f64, period: f64) -> Self {
        let (a, b) = companion(omega);
        let mut m = SMatrix::<f64, 6, 6>::zeros();
        for i in 0..5 {
            for j in 0..5 {
                m[(i, j)] = a[(i, j)] * period;
            }
            m[(i, 5)] = b[i] * period;
        }
        let e = m.exp();
        let mut phi = SMatrix::<f64, 5, 5>::zeros();
        let mut gamma = SVector::<f64, 5>::zeros();
        for i in 0..5 {
            for j in 0..5 {
                phi[(i, j)] = e[(i, j)];
            }
            gamma[i] = e[(i, 5)];
        }
        Self { omega, period, phi, gamma }
    }

    /// A state at rest on `u`: `[u, 0, 0, 0, 0]`.
    pub fn at_rest(u: f64) -> Jet1 {
        let mut x = [0.0; JET_ORDERS];
        x[0] = u;
        x
    }

    /// One period with input `u` held: `x ← Φ x + Γ u`.
    #[inline]
    pub fn step(&self, x: &mut Jet1, u: f64) {
        let mut next = [0.0; JET_ORDERS];
        for (i, n) in next.iter_mut().enumerate() {
            let mut acc = self.gamma[i] * u;
            for (j, xj) in x.iter().enumerate() {
                acc += self.phi[(i, j)] * xj;
            }
            *n = acc;
        }
        *x = next;
    }

    /// The exact state `τ` seconds after `x` with `u` held (0 ≤ τ, any length): evaluates the
    /// continuous signal inside a tick. Computes a matrix exponential per call (not for hot loops).
    pub fn advance(&self, x: &Jet1, u: f64, tau: f64) -> Jet1 {
        let mut out = *x;
        Prefilter::new(self.omega, tau).step(&mut out, u);
        out
    }

    /// The 5th derivative `y⁽⁵⁾ = ω⁵ u − Σ c_i x_i` at state `x` with input `u`.
    pub fn fifth_derivative(&self, x: &Jet1, u: f64) -> f64 {
        let (a, b) = companion(self.omega);
        (0..5).map(|j| a[(4, j)] * x[j]).sum::<f64>() + b[4] * u
    }
}
