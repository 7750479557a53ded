//! Jets: a trajectory point with its time derivatives up to snap.
//!
//! The feedback-linearizing controller consumes the 4th derivative of every desired
//! trajectory, so everything that flows from the planner to the vehicles is a [`Jet3`]
//! (position, velocity, acceleration, jerk, snap) or, for scalars such as α, a [`Jet1`].
//! The formation layers are linear (paper eq. 2), so a jet propagates through a layer with
//! the same weights β as a position.

use serde::{Deserialize, Serialize};

/// Number of derivative orders carried: 0 (position) … 4 (snap).
pub const JET_ORDERS: usize = 5;

/// A scalar jet `[x, ẋ, ẍ, x⁽³⁾, x⁽⁴⁾]`.
pub type Jet1 = [f64; JET_ORDERS];

/// A 3-D jet: `d[k]` is the k-th time derivative of the position, in m/sᵏ.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[repr(C)]
pub struct Jet3 {
    /// `d[0]` position, `d[1]` velocity, `d[2]` acceleration, `d[3]` jerk, `d[4]` snap.
    pub d: [[f64; 3]; JET_ORDERS],
}

impl Jet3 {
    /// A jet at rest at `p`.
    pub fn at_rest(p: [f64; 3]) -> Self {
        let mut j = Self::default();
        j.d[0] = p;
        j
    }

    /// Position.
    pub fn pos(&self) -> [f64; 3] {
        self.d[0]
    }

    /// `self += w · other`, order by order. This is the one place where a layer's
    /// convex combination (paper eq. 2) is accumulated, so the single-process reference and
    /// the distributed agents perform the same floating-point operations in the same order.
    #[inline]
    pub fn add_scaled(&mut self, w: f64, other: &Jet3) {
        for k in 0..JET_ORDERS {
            for c in 0..3 {
                self.d[k][c] += w * other.d[k][c];
            }
        }
    }

    /// The leader jet of paper eq. 4 with derivatives: `p_l = α_l a_l0 + s`, so
    /// `p_l⁽ᵏ⁾ = α_l⁽ᵏ⁾ a_l0 + s⁽ᵏ⁾` for k = 0…4.
    pub fn leader(alpha: &Jet1, a0: [f64; 3], s: &Jet3) -> Self {
        let mut j = *s;
        for (row, (a, srow)) in j.d.iter_mut().zip(alpha.iter().zip(&s.d)) {
            for c in 0..3 {
                row[c] = a * a0[c] + srow[c];
            }
        }
        j
    }

    /// Taylor extrapolation of the jet by `dt` seconds, every order truncated after snap:
    /// `x⁽ᵏ⁾(t+dt) ≈ Σ_{m=k}^{4} x⁽ᵐ⁾(t) dt^{m−k}/(m−k)!`.
    ///
    /// This is how a vehicle follows the last planner tick between two ticks; the jump at the
    /// next tick is of the order of the 5th derivative times dt⁵/120.
    pub fn taylor(&self, dt: f64) -> Self {
        let mut out = Jet3::default();
        for k in 0..JET_ORDERS {
            for c in 0..3 {
                let mut acc = 0.0;
                let mut fac = 1.0;
                let mut pow = 1.0;
                for m in k..JET_ORDERS {
                    acc += self.d[m][c] * pow / fac;
                    pow *= dt;
                    fac *= (m - k + 1) as f64;
                }
                out.d[k][c] = acc;
            }
        }
        out
    }

    /// True when every number is finite.
    pub fn is_finite(&self) -> bool {
        self.d.iter().flatten().all(|x| x.is_finite())
    }
}

/// Taylor extrapolation of a scalar jet (see [`Jet3::taylor`]).
pub fn taylor1(j: &Jet1, dt: f64) -> Jet1 {
    let mut out = [0.0; JET_ORDERS];
    for (k, o) in out.iter_mut().enumerate() {
        let mut acc = 0.0;
        let mut fac = 1.0;
        let mut pow = 1.0;
        for (m, x) in j.iter().enumerate().skip(k) {
            acc += x * pow / fac;
            pow *= dt;
            fac *= (m - k + 1) as f64;
        }
        *o = acc;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taylor_of_a_quartic_is_exact() {
        // x(t) = t^4 / 24 at t = 0: jet [0,0,0,0,1]; at t = 2: x = 16/24, ẋ = 8/6, ẍ = 2, x''' = 2.
        let j = Jet3 { d: [[0.0; 3], [0.0; 3], [0.0; 3], [0.0; 3], [1.0; 3]] };
        let e = j.taylor(2.0);
        assert!((e.d[0][0] - 16.0 / 24.0).abs() < 1e-15);
        assert!((e.d[1][1] - 8.0 / 6.0).abs() < 1e-15);
        assert!((e.d[2][2] - 2.0).abs() < 1e-15);
        assert!((e.d[3][0] - 2.0).abs() < 1e-15);
        assert_eq!(e.d[4][0], 1.0);
        assert_eq!(taylor1(&[0.0, 0.0, 0.0, 0.0, 1.0], 2.0)[0], e.d[0][0]);
    }

    #[test]
    fn leader_jet_is_alpha_times_reference_plus_s() {
        let s = Jet3::at_rest([1.0, 2.0, 3.0]);
        let j = Jet3::leader(&[2.0, 0.5, 0.0, 0.0, 0.0], [1.0, -1.0, 0.5], &s);
        assert_eq!(j.d[0], [3.0, 0.0, 4.0]);
        assert_eq!(j.d[1], [0.5, -0.5, 0.25]);
    }
}
