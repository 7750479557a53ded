//! The quadcopter: parameters, plant, input–output feedback-linearizing controller, RK4.
//!
//! See `docs/quadcopter.md` for the model this implements and its sanity values; section
//! numbers (§n) below are that document's. The paper (Uppaluru & Rastgoftar) gives no vehicle
//! equation: it only names a feedback-linearizing low-level controller.
//!
//! - [`model`]: the 14-state plant (§2–§3): r, ṙ, η = (φ, θ, ψ), ω, thrust p and ṗ;
//! - [`mixer`]: rotor mixing and its inverse (§3);
//! - [`controller`]: the input–output linearization with outputs x, y, z, ψ (§4);
//! - [`Vehicle`]: plant + controller in closed loop, RK4 with the controller at every stage (§7),
//!   flat or hover initialisation (§5).
//!
//! ```
//! use mlcd_common::quad::{Vehicle, VehicleConfig};
//! use mlcd_common::trajectory::Trajectory;
//! let (cfg, helix) = (VehicleConfig::default(), Trajectory::default());
//! let mut quad = Vehicle::new(&cfg, &helix.jet(0.0))?;
//! let desired = |t: f64| helix.jet(t);
//! for n in 0..100 {
//!     quad.step(n as f64 * cfg.step, cfg.step, &desired)?;
//! }
//! let e = helix.jet(1.0).pos()[1] - quad.position()[1];
//! assert!(e.abs() < 1e-9);
//! # Ok::<(), mlcd_common::quad::ControllerFault>(())
//! ```

pub mod controller;
pub mod mixer;
pub mod model;
mod vehicle;

pub use controller::Command;
pub use model::State;
pub use vehicle::Vehicle;

use serde::{Deserialize, Serialize};

/// Why the controller cannot produce (or the rotors cannot realise) the command.
///
/// Faults found during [`Vehicle::step`] leave the step taken with the command saturated
/// (see there), except `NonFinite` and `InvalidStep`, which leave the state unchanged.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ControllerFault {
    /// The thrust state p fell below `min_thrust`: the inversion divides by p and det Δ ∝ p²
    /// (§4 step 3), so the decoupling matrix is near singular. The bound is used in its place.
    #[error("thrust {thrust} N is below the minimum {min} N: the decoupling matrix (det ∝ p²) is near singular")]
    ThrustTooLow {
        /// p (N).
        thrust: f64,
        /// `min_thrust` (N).
        min: f64,
    },
    /// Roll or pitch beyond `max_tilt_deg`: the yaw row divides by cos φ and cos θ, and
    /// det Δ ∝ cos φ / cos θ (§4 step 3) is near singular at 90°.
    #[error(
        "tilt (roll {roll_deg}°, pitch {pitch_deg}°) exceeds the bound {max_deg}°: \
         the decoupling matrix is near singular at 90°"
    )]
    TiltTooLarge {
        /// φ (deg).
        roll_deg: f64,
        /// θ (deg).
        pitch_deg: f64,
        /// `max_tilt_deg`.
        max_deg: f64,
    },
    /// The inverse mixer (§3) asks rotor `rotor` (1…4) for ω² < 0 (no real speed) or for a
    /// speed outside [`omega_min`, `omega_max`]; the rotor is saturated into the bounds.
    #[error("rotor {rotor} would need ω = {omega} rad/s (ω² = {omega_sq} rad²/s²), outside [{min}, {max}] rad/s")]
    RotorSpeedOutOfBounds {
        /// Rotor number, 1…4 (§3 layout).
        rotor: usize,
        /// The speed asked for, signed: −√(−ω²) when ω² < 0 (rad/s).
        omega: f64,
        /// ω² asked for (rad²/s²).
        omega_sq: f64,
        /// `omega_min` (rad/s).
        min: f64,
        /// `omega_max` (rad/s).
        max: f64,
    },
    /// A NaN or ∞ in the desired jet, the state, or the command; the state is left unchanged.
    #[error("non-finite value in the desired jet, the vehicle state or the command")]
    NonFinite,
    /// The RK4 step h is not a finite positive number.
    #[error("integration step h = {h} s is not a finite positive number")]
    InvalidStep {
        /// h (s).
        h: f64,
    },
    /// The [`VehicleConfig`] does not pass [`VehicleConfig::validate`] (which names the field).
    #[error("the vehicle configuration is invalid (VehicleConfig::validate names the field)")]
    InvalidConfig,
}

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
    /// Whether the controller models the drag A (it should: without it the helix error settles
    /// near 1.5 cm, docs/quadcopter.md §4 "Drag consistency"). The plant always has it.
    pub drag_in_controller: bool,
    /// Position gains k₃, k₂, k₁, k₀ of `e⁽⁴⁾ + k₃e⁽³⁾ + k₂ë + k₁ė + k₀e = 0`.
    pub gains: [f64; 4],
    /// Yaw gains k_ψ1, k_ψ0.
    pub yaw_gains: [f64; 2],
    /// RK4 step h (s); 0.01 s has a 20–30× stability margin with the default gains (§7).
    pub step: f64,
    /// Lower bound on rotor speed (rad/s); leaving it is a controller fault.
    pub omega_min: f64,
    /// Upper bound on rotor speed (rad/s); leaving it is a controller fault. Luukkonen gives no
    /// ω_max: the default 1500 rad/s (≈ 2.4× hover speed) is an assumption (docs/quadcopter.md §1, §10).
    pub omega_max: f64,
    /// Largest roll or pitch (deg) before the controller reports approaching its singularity.
    pub max_tilt_deg: f64,
    /// Smallest thrust (N) before the controller reports approaching its singularity.
    pub min_thrust: f64,
    /// `flat` (zero tracking error from t = 0, §5) or `hover` (level and at rest at the desired
    /// position at t = 0).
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
        // Routh–Hurwitz for s⁴ + k₃s³ + k₂s² + k₁s + k₀ (all k > 0 checked above).
        let [k3, k2, k1, k0] = self.gains;
        if !(k3 * k2 > k1 && k3 * k2 * k1 > k1 * k1 + k3 * k3 * k0) {
            return Err(format!(
                "field `vehicle.gains` = {:?} does not make s⁴ + k₃s³ + k₂s² + k₁s + k₀ Hurwitz \
                 (need k₃k₂ > k₁ and k₃k₂k₁ > k₁² + k₃²k₀)",
                self.gains
            ));
        }
        if self.max_tilt_deg >= 90.0 {
            return Err(format!("field `vehicle.max_tilt_deg` must be below 90, got {}", self.max_tilt_deg));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vehicle_section_fills_defaults_and_rejects_unknown_fields() {
        let cfg: VehicleConfig = toml::from_str("step = 0.02\nstart = \"hover\"\ndrag_in_controller = false").unwrap();
        assert_eq!(cfg.step, 0.02);
        assert_eq!(cfg.start, StartMode::Hover);
        assert!(!cfg.drag_in_controller);
        assert_eq!(cfg.mass, VehicleConfig::default().mass);
        assert!(cfg.validate().is_ok());
        assert!(toml::from_str::<VehicleConfig>("stepp = 0.02").is_err());
        assert!(toml::from_str::<VehicleConfig>("start = \"sideways\"").is_err());
    }

    #[test]
    fn validate_names_the_offending_field() {
        let bad = VehicleConfig { omega_min: 2000.0, ..VehicleConfig::default() };
        assert!(bad.validate().unwrap_err().contains("vehicle.omega_min"));
        let bad = VehicleConfig { max_tilt_deg: 95.0, ..VehicleConfig::default() };
        assert!(bad.validate().unwrap_err().contains("vehicle.max_tilt_deg"));
        let bad = VehicleConfig { inertia: [1e-3, f64::NAN, 1e-3], ..VehicleConfig::default() };
        assert!(bad.validate().unwrap_err().contains("vehicle.inertia"));
    }
}
