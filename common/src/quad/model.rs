//! The plant: state, rotation, Euler kinematics and the rigid-body equations (docs/docs/quadcopter.md §2–§3).
//!
//! State (14 values, docs/quadcopter.md §3): position r (m), velocity ṙ (m/s), Euler angles
//! η = (φ, θ, ψ) (rad), body rates ω (rad/s), and the controller's thrust states p (N), ṗ (N/s).
//! World frame z up, gravity −g e₃.
//!
//! ```text
//! R    = R_z(ψ) R_y(θ) R_x(φ)                    body → world (§2)
//! b₃   = R e₃ = [cψ sθ cφ + sψ sφ, sψ sθ cφ − cψ sφ, cθ cφ]
//! m r̈  = T b₃ − m g e₃ − A ṙ                      (§3; T = p unless the rotors saturate)
//! φ̇    = ω_x + sφ tθ ω_y + cφ tθ ω_z             (§2)
//! θ̇    = cφ ω_y − sφ ω_z
//! ψ̇    = (sφ ω_y + cφ ω_z) / cθ
//! J ω̇  = τ − ω × Jω                               (§3; gyroscopic rotor term left out, v1)
//! ṗ    = ṗ,   p̈ = u₁                              (§3, dynamic extension)
//! ```

use super::mixer::Mixer;
use super::VehicleConfig;

/// Number of state components.
pub const STATE_DIM: usize = 14;

/// The 14 plant states (docs/quadcopter.md §3), or, as the result of
/// [`super::Vehicle::state_derivative`], their time derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct State {
    /// r, position (m), world frame, z up.
    pub r: [f64; 3],
    /// ṙ, velocity (m/s).
    pub v: [f64; 3],
    /// η = (φ, θ, ψ): roll, pitch, yaw (rad), 3-2-1 convention (§2).
    pub eta: [f64; 3],
    /// ω = (ω_x, ω_y, ω_z), body rates (rad/s).
    pub omega: [f64; 3],
    /// p, thrust (N): the controller's dynamic-extension state.
    pub p: f64,
    /// ṗ, thrust rate (N/s).
    pub p_dot: f64,
}

impl State {
    /// Level, at rest, hovering at `r`: p = m g, everything else 0.
    pub fn hover(cfg: &VehicleConfig, r: [f64; 3]) -> Self {
        Self { r, p: cfg.mass * cfg.gravity, ..Self::default() }
    }

    /// The state as the flat array the integrator works on:
    /// `[r, ṙ, η, ω, p, ṗ]`.
    #[inline]
    pub fn to_array(&self) -> [f64; STATE_DIM] {
        let (r, v, e, w) = (self.r, self.v, self.eta, self.omega);
        [r[0], r[1], r[2], v[0], v[1], v[2], e[0], e[1], e[2], w[0], w[1], w[2], self.p, self.p_dot]
    }

    /// Inverse of [`State::to_array`].
    #[inline]
    pub fn from_array(x: &[f64; STATE_DIM]) -> Self {
        Self {
            r: [x[0], x[1], x[2]],
            v: [x[3], x[4], x[5]],
            eta: [x[6], x[7], x[8]],
            omega: [x[9], x[10], x[11]],
            p: x[12],
            p_dot: x[13],
        }
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|x| x.is_finite())
    }
}

/// The configuration turned into what the hot path needs (reciprocals, m g, squared bounds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Params {
    pub m: f64,
    pub inv_m: f64,
    /// m g (N), computed once so that a hover state with p = m g balances exactly.
    pub mg: f64,
    pub j: [f64; 3],
    pub inv_j: [f64; 3],
    /// A of the plant (kg/s).
    pub drag_plant: [f64; 3],
    /// A as the controller models it: A or 0 (`drag_in_controller`).
    pub drag_ctrl: [f64; 3],
    /// k₃, k₂, k₁, k₀.
    pub gains: [f64; 4],
    /// k_ψ1, k_ψ0.
    pub yaw_gains: [f64; 2],
    pub mixer: Mixer,
    pub omega_min: f64,
    pub omega_max: f64,
    pub omega_min_sq: f64,
    pub omega_max_sq: f64,
    pub min_thrust: f64,
    /// Thrust range the rotors can produce, 4k ω_min² … 4k ω_max² (N): the thrust state is
    /// held inside it (anti-windup of the dynamic extension).
    pub thrust_range: (f64, f64),
    pub max_tilt_deg: f64,
    /// cos(max tilt): roll or pitch beyond the bound ⇔ cos φ or cos θ below it.
    pub cos_max_tilt: f64,
}

impl Params {
    pub fn new(cfg: &VehicleConfig) -> Self {
        let j = cfg.inertia;
        Self {
            m: cfg.mass,
            inv_m: 1.0 / cfg.mass,
            mg: cfg.mass * cfg.gravity,
            j,
            inv_j: [1.0 / j[0], 1.0 / j[1], 1.0 / j[2]],
            drag_plant: cfg.drag,
            drag_ctrl: if cfg.drag_in_controller { cfg.drag } else { [0.0; 3] },
            gains: cfg.gains,
            yaw_gains: cfg.yaw_gains,
            mixer: Mixer::new(cfg.k_thrust, cfg.arm, cfg.b_drag),
            omega_min: cfg.omega_min,
            omega_max: cfg.omega_max,
            omega_min_sq: cfg.omega_min * cfg.omega_min,
            omega_max_sq: cfg.omega_max * cfg.omega_max,
            min_thrust: cfg.min_thrust,
            thrust_range: (
                4.0 * cfg.k_thrust * cfg.omega_min * cfg.omega_min,
                4.0 * cfg.k_thrust * cfg.omega_max * cfg.omega_max,
            ),
            max_tilt_deg: cfg.max_tilt_deg,
            cos_max_tilt: cfg.max_tilt_deg.to_radians().cos(),
        }
    }
}

/// Everything the controller and the plant share at one state: R, the Euler rates and the
/// trigonometry, computed once per right-hand-side evaluation.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Kinematics {
    pub sphi: f64,
    pub cphi: f64,
    pub stheta: f64,
    pub ctheta: f64,
    /// R, row-major: `rot[i][j]` = R_ij (body → world).
    pub rot: [[f64; 3]; 3],
    /// η̇ = (φ̇, θ̇, ψ̇), §2.
    pub eta_dot: [f64; 3],
    /// sφ ω_y + cφ ω_z (= cθ ψ̇).
    pub yaw_num: f64,
}

impl Kinematics {
    /// R = R_z(ψ) R_y(θ) R_x(φ) and the Euler rates of §2 at state `x`.
    #[inline]
    pub fn new(x: &[f64; STATE_DIM]) -> Self {
        let (sphi, cphi) = x[6].sin_cos();
        let (stheta, ctheta) = x[7].sin_cos();
        let (spsi, cpsi) = x[8].sin_cos();
        let rot = [
            [cpsi * ctheta, cpsi * stheta * sphi - spsi * cphi, cpsi * stheta * cphi + spsi * sphi],
            [spsi * ctheta, spsi * stheta * sphi + cpsi * cphi, spsi * stheta * cphi - cpsi * sphi],
            [-stheta, ctheta * sphi, ctheta * cphi],
        ];
        let (wx, wy, wz) = (x[9], x[10], x[11]);
        let inv_ctheta = 1.0 / ctheta;
        let yaw_num = sphi * wy + cphi * wz;
        let eta_dot = [wx + stheta * inv_ctheta * yaw_num, cphi * wy - sphi * wz, yaw_num * inv_ctheta];
        Self { sphi, cphi, stheta, ctheta, rot, eta_dot, yaw_num }
    }

    /// b₃ = R e₃, the thrust axis in the world frame.
    #[inline]
    pub fn b3(&self) -> [f64; 3] {
        [self.rot[0][2], self.rot[1][2], self.rot[2][2]]
    }

    /// R a.
    #[inline]
    pub fn rotate(&self, a: &[f64; 3]) -> [f64; 3] {
        let r = &self.rot;
        [
            r[0][0] * a[0] + r[0][1] * a[1] + r[0][2] * a[2],
            r[1][0] * a[0] + r[1][1] * a[1] + r[1][2] * a[2],
            r[2][0] * a[0] + r[2][1] * a[1] + r[2][2] * a[2],
        ]
    }

    /// Rᵀ a.
    #[inline]
    pub fn rotate_back(&self, a: &[f64; 3]) -> [f64; 3] {
        let r = &self.rot;
        [
            r[0][0] * a[0] + r[1][0] * a[1] + r[2][0] * a[2],
            r[0][1] * a[0] + r[1][1] * a[1] + r[2][1] * a[2],
            r[0][2] * a[0] + r[1][2] * a[1] + r[2][2] * a[2],
        ]
    }
}

/// ω × Jω for diagonal J: ((J_z − J_y) ω_y ω_z, (J_x − J_z) ω_z ω_x, (J_y − J_x) ω_x ω_y).
#[inline]
pub(crate) fn gyro(j: &[f64; 3], w: &[f64; 3]) -> [f64; 3] {
    [(j[2] - j[1]) * w[1] * w[2], (j[0] - j[2]) * w[2] * w[0], (j[1] - j[0]) * w[0] * w[1]]
}

/// The plant's state derivative (module docs) under thrust `thrust` (N, along b₃), body torque
/// `tau` (N·m) and commanded p̈ `p_ddot` (N/s²).
#[inline]
pub(crate) fn plant_derivative(
    prm: &Params,
    x: &[f64; STATE_DIM],
    kin: &Kinematics,
    thrust: f64,
    tau: &[f64; 3],
    p_ddot: f64,
) -> [f64; STATE_DIM] {
    let b3 = kin.b3();
    let v = [x[3], x[4], x[5]];
    let w = [x[9], x[10], x[11]];
    let a = prm.drag_plant;
    // m r̈ = T b₃ − m g e₃ − A ṙ; the force is formed first so that hover balances exactly.
    let f = [thrust * b3[0] - a[0] * v[0], thrust * b3[1] - a[1] * v[1], thrust * b3[2] - prm.mg - a[2] * v[2]];
    // J ω̇ = τ − ω × Jω
    let g = gyro(&prm.j, &w);
    [
        v[0],
        v[1],
        v[2],
        f[0] * prm.inv_m,
        f[1] * prm.inv_m,
        f[2] * prm.inv_m,
        kin.eta_dot[0],
        kin.eta_dot[1],
        kin.eta_dot[2],
        (tau[0] - g[0]) * prm.inv_j[0],
        (tau[1] - g[1]) * prm.inv_j[1],
        (tau[2] - g[2]) * prm.inv_j[2],
        x[13],
        p_ddot,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_is_orthonormal_and_b3_is_its_third_column() {
        let mut x = [0.0; STATE_DIM];
        x[6] = 0.3;
        x[7] = -0.7;
        x[8] = 2.1;
        let k = Kinematics::new(&x);
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|c| k.rot[c][i] * k.rot[c][j]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-15, "RᵀR[{i}][{j}] = {dot}");
            }
        }
        let (sphi, cphi, st, ct, sp, cp) =
            (0.3f64.sin(), 0.3f64.cos(), (-0.7f64).sin(), (-0.7f64).cos(), 2.1f64.sin(), 2.1f64.cos());
        let b3 = [cp * st * cphi + sp * sphi, sp * st * cphi - cp * sphi, ct * cphi];
        for (got, want) in k.b3().iter().zip(b3) {
            assert!((got - want).abs() < 1e-15);
        }
        let back = k.rotate_back(&k.rotate(&[1.0, -2.0, 0.5]));
        assert!((back[0] - 1.0).abs() < 1e-15 && (back[1] + 2.0).abs() < 1e-15 && (back[2] - 0.5).abs() < 1e-15);
    }

    #[test]
    fn euler_rates_match_the_derivative_of_the_rotation() {
        // Ṙ = R [ω]×: check by finite differences of R along the Euler rates of §2.
        let mut x = [0.0; STATE_DIM];
        x[6..12].copy_from_slice(&[0.2, -0.4, 0.9, 0.3, -0.5, 0.7]);
        let k = Kinematics::new(&x);
        let h = 1e-6;
        let (mut xp, mut xm) = (x, x);
        for c in 0..3 {
            xp[6 + c] += h * k.eta_dot[c];
            xm[6 + c] -= h * k.eta_dot[c];
        }
        let (kp, km) = (Kinematics::new(&xp), Kinematics::new(&xm));
        let w = [0.3, -0.5, 0.7];
        for i in 0..3 {
            // column i of R [ω]× = R (ω × e_i)
            let mut ei = [0.0; 3];
            ei[i] = 1.0;
            let wxe = [w[1] * ei[2] - w[2] * ei[1], w[2] * ei[0] - w[0] * ei[2], w[0] * ei[1] - w[1] * ei[0]];
            let want = k.rotate(&wxe);
            for (r, want) in want.iter().enumerate() {
                let fd = (kp.rot[r][i] - km.rot[r][i]) / (2.0 * h);
                assert!((fd - want).abs() < 1e-8, "Ṙ[{r}][{i}]: fd {fd} vs {want}");
            }
        }
    }
}
