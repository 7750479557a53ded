//! The quadcopter: parameters, plant, input–output feedback-linearizing controller, RK4.
//!
//! See `shared/docs/quadcopter.md` for the model this implements and its sanity values.

use serde::{Deserialize, Serialize};

/// How each vehicle starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum StartMode {
    /// Flat (consistent) initialisation on its desired trajectory: zero error from t = 0.
    #[default]
    Flat,
    /// At rest, level, hovering at its desired position at t = 0.
    Hover,
}

/// `[vehicle]`: the quadcopter's parameters (Luukkonen 2011 set) and controller gains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleConfig {
    /// m, mass (kg).
    pub mass: f64,
    /// g, gravity (m/s²).
    pub gravity: f64,
    /// l, centre-to-rotor arm (m).
    pub arm: f64,
    /// k, thrust coefficient (N·s²): T_i = k ω_i².
    pub k_thrust: f64,
    /// b, rotor drag-torque coefficient (N·m·s²): Q_i = b ω_i².
    pub b_drag: f64,
    /// J = diag(Jxx, Jyy, Jzz) (kg·m²).
    pub inertia: [f64; 3],
    /// A = diag(Ax, Ay, Az), linear aerodynamic drag (kg/s): F = −A ṙ.
    pub drag: [f64; 3],
    /// Whether the controller models the drag (it should: see quadcopter.md §4).
    pub drag_in_controller: bool,
    /// Position gains k₃, k₂, k₁, k₀ of `e⁽⁴⁾ + k₃e⁽³⁾ + k₂ë + k₁ė + k₀e = 0`.
    pub gains: [f64; 4],
    /// Yaw gains k_ψ1, k_ψ0.
    pub yaw_gains: [f64; 2],
    /// RK4 step h (s).
    pub step: f64,
    /// Lower bound on rotor speed (rad/s); leaving it is a controller fault.
    pub omega_min: f64,
    /// Upper bound on rotor speed (rad/s); leaving it is a controller fault.
    pub omega_max: f64,
    /// Largest roll or pitch (deg) before the controller reports approaching its singularity.
    pub max_tilt_deg: f64,
    /// Smallest thrust (N) before the controller reports approaching its singularity.
    pub min_thrust: f64,
    /// `flat` or `hover`.
    pub start: StartMode,
}

impl Default for VehicleConfig {
    fn default() -> Self {
        Self {
            mass: 0.468,
            gravity: 9.81,
            arm: 0.225,
            k_thrust: 2.980e-6,
            b_drag: 1.140e-7,
            inertia: [4.856e-3, 4.856e-3, 8.801e-3],
            drag: [0.25, 0.25, 0.25],
            drag_in_controller: true,
            gains: [10.0, 35.0, 50.0, 24.0],
            yaw_gains: [4.0, 4.0],
            step: 0.01,
            omega_min: 0.0,
            omega_max: 1500.0,
            max_tilt_deg: 60.0,
            min_thrust: 0.05,
            start: StartMode::Flat,
        }
    }
}

impl VehicleConfig {
    /// Checks the values; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let mut named: Vec<(&str, f64)> = vec![
            ("vehicle.mass", self.mass),
            ("vehicle.gravity", self.gravity),
            ("vehicle.arm", self.arm),
            ("vehicle.k_thrust", self.k_thrust),
            ("vehicle.b_drag", self.b_drag),
            ("vehicle.step", self.step),
            ("vehicle.omega_max", self.omega_max),
            ("vehicle.max_tilt_deg", self.max_tilt_deg),
            ("vehicle.min_thrust", self.min_thrust),
        ];
        named.extend(self.inertia.iter().map(|v| ("vehicle.inertia", *v)));
        named.extend(self.gains.iter().map(|v| ("vehicle.gains", *v)));
        named.extend(self.yaw_gains.iter().map(|v| ("vehicle.yaw_gains", *v)));
        for (name, v) in named {
            if !v.is_finite() {
                return Err(format!("field `{name}` is not a finite number ({v})"));
            }
            if v <= 0.0 {
                return Err(format!("field `{name}` must be > 0, got {v}"));
            }
        }
        for v in self.drag.iter().chain([self.omega_min].iter()) {
            if !v.is_finite() || *v < 0.0 {
                return Err(format!("field `vehicle.drag`/`vehicle.omega_min` must be finite and ≥ 0, got {v}"));
            }
        }
        if self.omega_min >= self.omega_max {
            return Err(format!(
                "field `vehicle.omega_min` ({}) must be below `vehicle.omega_max` ({})",
                self.omega_min, self.omega_max
            ));
        }
        if self.max_tilt_deg >= 90.0 {
            return Err(format!("field `vehicle.max_tilt_deg` must be below 90, got {}", self.max_tilt_deg));
        }
        Ok(())
    }
}
