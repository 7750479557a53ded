//! Rotor mixing, Luukkonen's "+" layout (docs/docs/quadcopter.md §3).
//!
//! Forward, from squared rotor speeds ω_i² (rad²/s²) to thrust p (N) and body torque τ (N·m):
//!
//! ```text
//! p   = k Σ ω_i²
//! τ_φ = l k (ω₄² − ω₂²)
//! τ_θ = l k (ω₃² − ω₁²)
//! τ_ψ = b (−ω₁² + ω₂² − ω₃² + ω₄²)
//! ```
//!
//! Inverse:
//!
//! ```text
//! ω₁² = p/4k − τ_θ/2lk − τ_ψ/4b
//! ω₂² = p/4k − τ_φ/2lk + τ_ψ/4b
//! ω₃² = p/4k + τ_θ/2lk − τ_ψ/4b
//! ω₄² = p/4k + τ_φ/2lk + τ_ψ/4b
//! ```
//!
//! Geometry implied by the signs: rotor 1 at +x_b, 2 at −y_b, 3 at −x_b, 4 at +y_b; rotors 1 and 3
//! spin about +z_b, 2 and 4 about −z_b. Rotors are numbered 1…4 in docs and errors, stored at
//! index 0…3.

/// The mixer with its reciprocals precomputed (no division on the hot path).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mixer {
    /// k, thrust coefficient (N·s²).
    k: f64,
    /// l·k (N·m·s²).
    lk: f64,
    /// b, drag-torque coefficient (N·m·s²).
    b: f64,
    /// 1/4k.
    inv_4k: f64,
    /// 1/2lk.
    inv_2lk: f64,
    /// 1/4b.
    inv_4b: f64,
}

impl Mixer {
    /// From k (N·s²), arm l (m) and b (N·m·s²); all must be > 0 (checked by
    /// [`super::VehicleConfig::validate`]).
    pub fn new(k_thrust: f64, arm: f64, b_drag: f64) -> Self {
        Self {
            k: k_thrust,
            lk: arm * k_thrust,
            b: b_drag,
            inv_4k: 1.0 / (4.0 * k_thrust),
            inv_2lk: 1.0 / (2.0 * arm * k_thrust),
            inv_4b: 1.0 / (4.0 * b_drag),
        }
    }

    /// Forward mixing: squared rotor speeds → (p, τ). See the module docs.
    #[inline]
    pub fn forward(&self, omega_sq: &[f64; 4]) -> (f64, [f64; 3]) {
        let [w1, w2, w3, w4] = *omega_sq;
        let p = self.k * (w1 + w2 + w3 + w4);
        let tau = [self.lk * (w4 - w2), self.lk * (w3 - w1), self.b * (-w1 + w2 - w3 + w4)];
        (p, tau)
    }

    /// Inverse mixing: (p, τ) → squared rotor speeds ω_i². The result may be negative, which no
    /// rotor can produce; the controller reports it as a fault.
    #[inline]
    pub fn inverse(&self, p: f64, tau: &[f64; 3]) -> [f64; 4] {
        let base = p * self.inv_4k;
        let roll = tau[0] * self.inv_2lk;
        let pitch = tau[1] * self.inv_2lk;
        let yaw = tau[2] * self.inv_4b;
        [base - pitch - yaw, base - roll + yaw, base + pitch - yaw, base + roll + yaw]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hover_thrust_splits_evenly_over_the_rotors() {
        let m = Mixer::new(2.980e-6, 0.225, 1.140e-7);
        let w = m.inverse(4.0, &[0.0; 3]);
        for wi in w {
            assert!((wi - 1.0 / 2.980e-6).abs() < 1e-6);
        }
    }

    #[test]
    fn single_rotor_produces_the_documented_torque_signs() {
        let m = Mixer::new(1.0, 1.0, 1.0);
        // rotor 1 (+x_b) alone: r × F = (l,0,0) × (0,0,T) gives −τ_θ; it spins about +z_b, so −τ_ψ.
        assert_eq!(m.forward(&[1.0, 0.0, 0.0, 0.0]), (1.0, [0.0, -1.0, -1.0]));
        // rotor 4 (+y_b) alone: (0,l,0) × (0,0,T) gives +τ_φ; it spins about −z_b, so +τ_ψ.
        assert_eq!(m.forward(&[0.0, 0.0, 0.0, 1.0]), (1.0, [1.0, 0.0, 1.0]));
    }
}
