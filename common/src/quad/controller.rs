//! The input–output feedback-linearizing controller (docs/docs/quadcopter.md §4).
//!
//! Outputs y = (x, y, z, ψ), inputs u = (p̈, ω̇_x, ω̇_y, ω̇_z); relative degrees {4, 4, 4, 2}, which
//! sum to the 14 states, so there are no zero dynamics (§4 step 2). With the controller's model
//! drag A_c (= A when `drag_in_controller`, else 0):
//!
//! ```text
//! step 1   m r̈    = p b₃ − m g e₃ − A_c ṙ
//!          m r⁽³⁾ = ṗ b₃ + p R(ω × e₃) − A_c r̈,            ω × e₃ = (ω_y, −ω_x, 0)
//! step 4   v      = r_d⁽⁴⁾ + k₃ e⁽³⁾ + k₂ ë + k₁ ė + k₀ e,     e = r_d − r (r̈, r⁽³⁾ from step 1)
//! step 5   c      = Rᵀ(m v + A_c r⁽³⁾) − 2ṗ (ω × e₃) − p ω × (ω × e₃)
//!          p̈ = c₃,  ω̇_y = c₁/p,  ω̇_x = −c₂/p
//! step 6   ψ̈_cmd  = ψ̈_d + k_ψ1(ψ̇_d − ψ̇) + k_ψ0(ψ_d − ψ),   ψ_d ≡ 0
//!          γ      = φ̇(cφ ω_y − sφ ω_z)/cθ + θ̇ sθ (sφ ω_y + cφ ω_z)/cθ²
//!          ω̇_z    = [cθ(ψ̈_cmd − γ) − sφ ω̇_y] / cφ
//! step 7   τ      = J ω̇ + ω × Jω
//! step 8   ω_i²   = mixer⁻¹(p, τ)          (p the thrust *state*)
//! ```
//!
//! When the model matches the plant, each position error obeys e⁽⁴⁾ + k₃e⁽³⁾ + k₂ë + k₁ė + k₀e = 0
//! and the yaw error ë_ψ + k_ψ1 ė_ψ + k_ψ0 e_ψ = 0 exactly (up to integration error).
//!
//! The decoupling matrix has det Δ = p² cos φ / (m³ cos θ) (§4 step 3): it is singular only at
//! p = 0 or roll/pitch = 90°, which is what the faults [`ControllerFault::ThrustTooLow`] and
//! [`ControllerFault::TiltTooLarge`] guard.

use super::model::{gyro, Kinematics, Params, STATE_DIM};
use super::ControllerFault;
use crate::jet::Jet3;

/// One evaluation of the controller: the commanded inputs and what the rotors make of them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Command {
    /// u₁ = p̈, commanded thrust acceleration (N/s²).
    pub p_ddot: f64,
    /// Commanded body angular acceleration ω̇ (rad/s²).
    pub omega_dot: [f64; 3],
    /// τ = J ω̇ + ω × Jω (N·m), the torque asked of the mixer.
    pub torque: [f64; 3],
    /// ω_i² = mixer⁻¹(p, τ) before saturation (rad²/s²); may be negative or out of bounds.
    pub omega_sq: [f64; 4],
    /// True when some ω_i² left [ω_min², ω_max²] and the rotors were saturated into it; the
    /// plant then receives the thrust and torque of the saturated rotors.
    pub saturated: bool,
}

impl Command {
    /// Rotor speeds (rad/s) the rotors actually spin at: √ω_i² clamped into [ω_min, ω_max].
    pub fn rotor_speeds(&self, omega_min: f64, omega_max: f64) -> [f64; 4] {
        self.omega_sq.map(|w2| w2.max(0.0).sqrt().clamp(omega_min, omega_max))
    }
}

/// The controller's output with the thrust and torque the plant receives.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Actuation {
    pub cmd: Command,
    /// Thrust applied along b₃ (N): the state p, or k Σ ω_i² of the saturated rotors.
    pub thrust: f64,
    /// Torque applied (N·m): τ, or the saturated rotors' torque.
    pub torque: [f64; 3],
    /// The first fault found at this evaluation, in the order non-finite, thrust, tilt, rotors.
    pub fault: Option<ControllerFault>,
}

/// Evaluates the controller (module docs) at state `x` for the desired jet `d` (ψ_d ≡ 0).
///
/// Never divides by a vanishing p, cos φ or cos θ: when they leave their bounds the fault is
/// recorded and the bound is used in the division, and the rotor speeds are clamped into
/// [ω_min, ω_max], so the actuation is finite whenever the state and `d` are.
#[inline]
pub(crate) fn evaluate(prm: &Params, x: &[f64; STATE_DIM], kin: &Kinematics, d: &Jet3) -> Actuation {
    let mut fault = None;
    let (v, w) = ([x[3], x[4], x[5]], [x[9], x[10], x[11]]);
    let (p, p_dot) = (x[12], x[13]);
    let ac = prm.drag_ctrl;
    let b3 = kin.b3();

    // Step 1: the model's r̈ and r⁽³⁾.
    let f = [p * b3[0] - ac[0] * v[0], p * b3[1] - ac[1] * v[1], p * b3[2] - prm.mg - ac[2] * v[2]];
    let acc = [f[0] * prm.inv_m, f[1] * prm.inv_m, f[2] * prm.inv_m];
    let u = [w[1], -w[0], 0.0]; // ω × e₃
    let b3_dot = kin.rotate(&u); // ḃ₃ = R(ω × e₃)
    let mut jerk = [0.0; 3];
    for c in 0..3 {
        jerk[c] = (p_dot * b3[c] + p * b3_dot[c] - ac[c] * acc[c]) * prm.inv_m;
    }

    // Step 4: outer linear law v = r_d⁽⁴⁾ + k₃e⁽³⁾ + k₂ë + k₁ė + k₀e.
    let [k3, k2, k1, k0] = prm.gains;
    let mut q = [0.0; 3]; // m v + A_c r⁽³⁾
    for c in 0..3 {
        let vc = d.d[4][c]
            + k3 * (d.d[3][c] - jerk[c])
            + k2 * (d.d[2][c] - acc[c])
            + k1 * (d.d[1][c] - v[c])
            + k0 * (d.d[0][c] - x[c]);
        q[c] = prm.m * vc + ac[c] * jerk[c];
    }

    // Step 5: c = Rᵀ q − 2ṗ (ω × e₃) − p ω × (ω × e₃), ω × (ω × e₃) = (ω_z ω_x, ω_z ω_y, −ω_x² − ω_y²).
    let rq = kin.rotate_back(&q);
    let wwe = [w[2] * w[0], w[2] * w[1], -w[0] * w[0] - w[1] * w[1]];
    let c1 = rq[0] - 2.0 * p_dot * u[0] - p * wwe[0];
    let c2 = rq[1] - 2.0 * p_dot * u[1] - p * wwe[1];
    let c3 = rq[2] - p * wwe[2];
    let p_ddot = c3;
    let p_div = if p >= prm.min_thrust {
        p
    } else {
        fault.get_or_insert(ControllerFault::ThrustTooLow { thrust: p, min: prm.min_thrust });
        prm.min_thrust
    };
    let wdot_y = c1 / p_div;
    let wdot_x = -c2 / p_div;

    // Step 6: yaw.
    let (sphi, cphi, stheta, ctheta) = (kin.sphi, kin.cphi, kin.stheta, kin.ctheta);
    if cphi < prm.cos_max_tilt || ctheta < prm.cos_max_tilt {
        fault.get_or_insert(ControllerFault::TiltTooLarge {
            roll_deg: x[6].to_degrees(),
            pitch_deg: x[7].to_degrees(),
            max_deg: prm.max_tilt_deg,
        });
    }
    let guard = |c: f64| if c.abs() >= prm.cos_max_tilt { c } else { prm.cos_max_tilt.copysign(c) };
    let (cphi_div, ctheta_div) = (guard(cphi), guard(ctheta));
    let [kpsi1, kpsi0] = prm.yaw_gains;
    let psi_dot = kin.yaw_num / ctheta_div;
    let psi_ddot_cmd = -kpsi1 * psi_dot - kpsi0 * x[8];
    let gamma = kin.eta_dot[0] * (cphi * w[1] - sphi * w[2]) / ctheta_div
        + kin.eta_dot[1] * stheta * kin.yaw_num / (ctheta_div * ctheta_div);
    let wdot_z = (ctheta * (psi_ddot_cmd - gamma) - sphi * wdot_y) / cphi_div;
    let omega_dot = [wdot_x, wdot_y, wdot_z];

    // Step 7: τ = J ω̇ + ω × Jω.
    let g = gyro(&prm.j, &w);
    let torque = [prm.j[0] * wdot_x + g[0], prm.j[1] * wdot_y + g[1], prm.j[2] * wdot_z + g[2]];

    // Step 8: rotor speeds from the thrust state.
    let omega_sq = prm.mixer.inverse(p, &torque);
    if !(p_ddot + wdot_x + wdot_y + wdot_z).is_finite() {
        // A NaN/∞ anywhere in the state or the jet ends up in the command.
        fault = Some(ControllerFault::NonFinite);
    }
    let mut applied = omega_sq;
    let mut saturated = false;
    for (i, w2) in applied.iter_mut().enumerate() {
        if !(*w2 >= prm.omega_min_sq && *w2 <= prm.omega_max_sq) {
            saturated = true;
            fault.get_or_insert(ControllerFault::RotorSpeedOutOfBounds {
                rotor: i + 1,
                omega: w2.abs().sqrt().copysign(*w2),
                omega_sq: *w2,
                min: prm.omega_min,
                max: prm.omega_max,
            });
            *w2 = w2.clamp(prm.omega_min_sq, prm.omega_max_sq);
        }
    }
    let (thrust, applied_torque) = if saturated { prm.mixer.forward(&applied) } else { (p, torque) };
    Actuation { cmd: Command { p_ddot, omega_dot, torque, omega_sq, saturated }, thrust, torque: applied_torque, fault }
}
