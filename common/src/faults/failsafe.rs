//! What the vehicle of a dead agent does: its onboard computer crashed, its autopilot takes
//! over (as real autopilots do on loss of offboard control).
//!
//! - `land` (default): from the vehicle's last commanded state, the jet is continued by the
//!   hold extrapolator (it comes to rest smoothly, C⁴) plus a vertical descent
//!   `z_off(τ)` at `land_speed` down to `ground_z`, built from the C⁴ smoothstep so that
//!   nothing jumps (see [`LandProfile`]). When the descent is over the vehicle is parked on
//!   the ground plane with its rotors stopped (`World::park`: no longer integrated, rotor
//!   speeds and thrust 0).
//! - `hover`: the hold extrapolator alone (the behaviour before issue 9): the wreck hovers
//!   where it died — inside a moving formation it is eventually hit (`mlcd check` and the run
//!   summary warn).
//!
//! The vehicle stays in the collision checks the whole way.

use crate::jet::{Jet3, JET_ORDERS};

/// `[faults] failsafe`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FailsafeMode {
    /// Descend straight down to `ground_z` and stay there.
    #[default]
    Land,
    /// Hold where it died.
    Hover,
}

/// Why a failsafe name does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown failsafe `{0}` (expected land or hover)")]
pub struct FailsafeParseError(pub String);

/// Why a scenario's `[faults]` failsafe fields do not make a failsafe. Each names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FailsafeError {
    /// `faults.failsafe` is not a known mode.
    #[error("field `faults.failsafe`: {0}")]
    Mode(#[from] FailsafeParseError),
    /// `faults.land_speed` is not a positive speed.
    #[error("field `faults.land_speed` must be a positive speed in m/s, got {0}")]
    LandSpeed(f64),
    /// `faults.ground_z` is not finite.
    #[error("field `faults.ground_z` must be a finite height in m, got {0}")]
    GroundZ(f64),
}

impl FailsafeMode {
    /// Parses `land` or `hover`.
    pub fn parse(s: &str) -> Result<Self, FailsafeParseError> {
        match s {
            "land" => Ok(Self::Land),
            "hover" => Ok(Self::Hover),
            other => Err(FailsafeParseError(other.to_string())),
        }
    }
    /// The name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Land => "land",
            Self::Hover => "hover",
        }
    }
}

/// The resolved failsafe of a run.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Failsafe {
    /// land or hover.
    pub mode: FailsafeMode,
    /// Cruise descent speed (m/s).
    pub land_speed: f64,
    /// Height of the ground plane (m).
    pub ground_z: f64,
}

/// Default descent speed (m/s).
pub const LAND_SPEED: f64 = 0.5;

/// Time of the C⁴ speed ramps at the start and end of the descent (s): peak vertical
/// acceleration `2.46 v / T_r` (0.6 m/s² at 0.5 m/s).
pub const LAND_RAMP_S: f64 = 2.0;

impl Failsafe {
    /// The default ground: the bottom of the containment ball over the run,
    /// `min_t s_z(t) − a_max`, sampled at every planner tick.
    pub fn default_ground_z(sc: &crate::scenario::Scenario) -> f64 {
        let ticks = sc.ticks();
        let mut zmin = f64::INFINITY;
        for k in 0..=ticks {
            zmin = zmin.min(sc.trajectory.jet(k as f64 / sc.planner.rate_hz).d[0][2]);
        }
        zmin - sc.safety.a_max
    }

    /// The scenario's failsafe (`[faults] failsafe`, `land_speed`, `ground_z`, with defaults).
    pub fn of(sc: &crate::scenario::Scenario) -> Result<Self, FailsafeError> {
        let fc = &sc.faults;
        let mode = match fc.failsafe.as_deref() {
            Some(m) => FailsafeMode::parse(m)?,
            None => FailsafeMode::default(),
        };
        let land_speed = fc.land_speed.unwrap_or(LAND_SPEED);
        if !(land_speed.is_finite() && land_speed > 0.0) {
            return Err(FailsafeError::LandSpeed(land_speed));
        }
        let ground_z = fc.ground_z.unwrap_or_else(|| Self::default_ground_z(sc));
        if !ground_z.is_finite() {
            return Err(FailsafeError::GroundZ(ground_z));
        }
        Ok(Self { mode, land_speed, ground_z })
    }
}

impl Failsafe {
    /// The warning `mlcd check` and the run summary print for `hover`: a hovering wreck
    /// inside a moving formation will eventually be hit.
    pub fn warning(&self) -> Option<String> {
        (self.mode == FailsafeMode::Hover).then(|| {
            "faults.failsafe = \"hover\": a dead agent's vehicle hovers where it died; inside a moving formation \
             it will eventually be hit (the default \"land\" descends to faults.ground_z)"
                .to_string()
        })
    }

    /// As JSON for the run summary.
    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({ "mode": self.mode.name(), "land_speed": self.land_speed, "ground_z": self.ground_z })
    }
}

/// `W(t) = ∫₀ᵗ w(τ/T) dτ` of the C⁴ smoothstep `w` ([`glide_weight`]) with its derivatives
/// to order 4: `W' = w, W'' = w', …`. For t ≥ T, `W = t − T/2`.
fn ramp_integral(t: f64, dur: f64) -> [f64; JET_ORDERS] {
    if t <= 0.0 {
        return [0.0; JET_ORDERS];
    }
    let g = glide_weight(t, dur);
    let w0 = if t >= dur {
        t - dur / 2.0
    } else {
        // P(x) = ∫₀ˣ p = 21x⁶ − 60x⁷ + 67.5x⁸ − 35x⁹ + 7x¹⁰ (P(1) = 1/2).
        let x = t / dur;
        dur * x.powi(6) * (21.0 + x * (-60.0 + x * (67.5 + x * (-35.0 + x * 7.0))))
    };
    [w0, g[0], g[1], g[2], g[3]]
}

/// The vertical descent of a landing vehicle: `z_off(τ) = −v (W(τ) − W(τ − T₁))` with
/// `T₁ = D / v` for a drop of D metres — a speed profile that ramps up to v over
/// [`LAND_RAMP_S`] with the C⁴ smoothstep, cruises, and ramps down to rest exactly D lower
/// (`∫ (w(τ/T) − w((τ−T₁)/T)) dτ = T₁`). Every derivative to snap is continuous, and zero at
/// both ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandProfile {
    /// Drop (m, ≥ 0).
    pub drop: f64,
    /// Cruise speed (m/s).
    pub speed: f64,
}

impl LandProfile {
    /// From height `z` to `ground_z` at `speed` (no drop when already at or below the ground).
    pub fn new(z: f64, ground_z: f64, speed: f64) -> Self {
        Self { drop: (z - ground_z).max(0.0), speed }
    }
    /// Duration of the descent (s).
    pub fn duration(&self) -> f64 {
        self.drop / self.speed + LAND_RAMP_S
    }
    /// The vertical offset jet (position … snap) τ seconds after the death.
    pub fn offset(&self, tau: f64) -> [f64; JET_ORDERS] {
        if self.drop <= 0.0 {
            return [0.0; JET_ORDERS];
        }
        let t1 = self.drop / self.speed;
        let (a, b) = (ramp_integral(tau, LAND_RAMP_S), ramp_integral(tau - t1, LAND_RAMP_S));
        let mut out = [0.0; JET_ORDERS];
        for k in 0..JET_ORDERS {
            out[k] = -self.speed * (a[k] - b[k]);
        }
        if tau >= t1 + LAND_RAMP_S {
            out = [-self.drop, 0.0, 0.0, 0.0, 0.0];
        }
        out
    }
    /// Applies the descent to a jet (its z components).
    pub fn apply(&self, tau: f64, jet: &mut Jet3) {
        let off = self.offset(tau);
        for k in 0..JET_ORDERS {
            jet.d[k][2] += off[k];
        }
    }
}

/// The C⁴ smoothstep `w(τ) = τ⁵(126 − 420τ + 540τ² − 315τ³ + 70τ⁴)` on [0, 1] and its first
/// four derivatives with respect to t = τ·T (w and w′…w⁗ vanish at both ends but w(1) = 1).
pub fn glide_weight(t: f64, dur: f64) -> [f64; JET_ORDERS] {
    let x = (t / dur).clamp(0.0, 1.0);
    if x >= 1.0 {
        return [1.0, 0.0, 0.0, 0.0, 0.0];
    }
    // p(x) = 126x⁵ − 420x⁶ + 540x⁷ − 315x⁸ + 70x⁹ and its derivatives in x.
    let c = [(5, 126.0), (6, -420.0), (7, 540.0), (8, -315.0), (9, 70.0)];
    let mut out = [0.0; JET_ORDERS];
    for (k, o) in out.iter_mut().enumerate() {
        let mut v = 0.0;
        for &(p, a) in &c {
            if p >= k {
                let fall: f64 = (0..k).map(|j| (p - j) as f64).product();
                v += a * fall * x.powi((p - k) as i32);
            }
        }
        *o = v / dur.powi(k as i32);
    }
    out
}

/// The C⁴ glide from jet `a` to jet `b` with weight jet `g` (from [`glide_weight`]):
/// `p = a + w (b − a)`, `p⁽ⁿ⁾ = a⁽ⁿ⁾ + Σₖ C(n,k) w⁽ᵏ⁾ (b − a)⁽ⁿ⁻ᵏ⁾` to snap — no jump in any
/// derivative. Returns `b` itself once the glide is over (w = 1, exact bits).
pub fn blend(a: &Jet3, b: &Jet3, g: &[f64; JET_ORDERS]) -> Jet3 {
    if g[0] >= 1.0 {
        return *b;
    }
    let binom = |n: usize, k: usize| -> f64 { (0..k).map(|j| (n - j) as f64 / (j + 1) as f64).product() };
    let mut out = *a;
    for n in 0..JET_ORDERS {
        for c in 0..3 {
            let mut v = 0.0;
            for k in 0..=n {
                v += binom(n, k) * g[k] * (b.d[n - k][c] - a.d[n - k][c]);
            }
            out.d[n][c] += v;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_descent_is_c4_reaches_the_ground_and_cruises_at_land_speed() {
        let p = LandProfile::new(12.0, 2.0, 0.5);
        assert_eq!(p.offset(0.0), [0.0; JET_ORDERS]);
        let end = p.offset(p.duration() + 1.0);
        assert!((end[0] + 10.0).abs() < 1e-12 && end[1..].iter().all(|&d| d == 0.0), "{end:?}");
        // Just before the end: at rest to numerical precision, 10 m lower.
        let near = p.offset(p.duration() - 1e-7);
        assert!((near[0] + 10.0).abs() < 1e-9 && near[1].abs() < 1e-9, "{near:?}");
        // Cruise: exactly −v.
        assert!((p.offset(10.0)[1] + 0.5).abs() < 1e-12);
        // Each derivative is the finite difference of the one below it, across the ramps.
        let h = 1e-5;
        for t in [0.3, 1.0, 1.9, 5.0, 19.5, 20.7, 21.9] {
            let (a, b, m) = (p.offset(t - h), p.offset(t + h), p.offset(t));
            for k in 0..4 {
                let fd = (b[k] - a[k]) / (2.0 * h);
                assert!((fd - m[k + 1]).abs() < 1e-5 * (1.0 + m[k + 1].abs()), "t {t} order {k}: {fd} vs {}", m[k + 1]);
            }
        }
        // No drop below the ground.
        assert_eq!(LandProfile::new(1.0, 2.0, 0.5).offset(3.0), [0.0; JET_ORDERS]);
    }

    #[test]
    fn the_glide_starts_at_a_and_ends_exactly_on_b() {
        let a = Jet3::at_rest([0.0, 0.0, 0.0]);
        let mut b = Jet3::at_rest([1.0, 2.0, 3.0]);
        b.d[1] = [0.1, 0.0, 0.0];
        assert_eq!(blend(&a, &b, &glide_weight(0.0, 5.0)).d, a.d);
        assert_eq!(blend(&a, &b, &glide_weight(5.0, 5.0)).d, b.d);
        let mid = blend(&a, &b, &glide_weight(2.5, 5.0));
        assert!((mid.d[0][1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_failsafe_fields_are_named() {
        let (mut sc, _) = crate::load::load(None).unwrap();
        sc.faults.failsafe = Some("crash".into());
        assert!(Failsafe::of(&sc).unwrap_err().to_string().contains("faults.failsafe"));
        sc.faults.failsafe = Some("hover".into());
        assert!(Failsafe::of(&sc).unwrap().warning().is_some());
        sc.faults.land_speed = Some(0.0);
        assert!(Failsafe::of(&sc).unwrap_err().to_string().contains("faults.land_speed"));
        sc.faults.land_speed = None;
        sc.faults.ground_z = Some(f64::NAN);
        assert!(Failsafe::of(&sc).unwrap_err().to_string().contains("faults.ground_z"));
        assert!(crate::load::validate(&sc).is_err(), "validation rejects it too");
    }

    #[test]
    fn the_default_ground_is_below_the_whole_formation() {
        let (sc, _) = crate::load::load(None).unwrap();
        let fs = Failsafe::of(&sc).unwrap();
        assert_eq!(fs.mode, FailsafeMode::Land);
        for k in 0..sc.ticks() {
            assert!(sc.trajectory.jet(k as f64 / sc.planner.rate_hz).d[0][2] - sc.safety.a_max >= fs.ground_z - 1e-12);
        }
    }
}
