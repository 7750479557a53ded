//! Desired trajectories `s(t)` of the team, with analytic derivatives up to snap.
//!
//! The paper's helix (§5, "Simulations"): `s(t) = [0.4 ω t, 0.4 sin(π ω t), 0.6 cos(π ω t)]`
//! with ω = 0.01 and T = 1000 s. Written here with `Ω = π w`:
//!
//! ```text
//! s    = [ax·w·t,  ay·sin Ωt,      az·cos Ωt]      + offset
//! ṡ    = [ax·w,    ay·Ω cos Ωt,   −az·Ω sin Ωt]
//! s̈    = [0,      −ay·Ω² sin Ωt,  −az·Ω² cos Ωt]
//! s⁽³⁾ = [0,      −ay·Ω³ cos Ωt,   az·Ω³ sin Ωt]
//! s⁽⁴⁾ = [0,       ay·Ω⁴ sin Ωt,   az·Ω⁴ cos Ωt]
//! ```

use crate::jet::Jet3;
use serde::{Deserialize, Serialize};

/// The `[trajectory]` section of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Trajectory {
    /// The paper's helix; see the module docs.
    Helix {
        /// ω of the paper (1/s); the y/z angular rate is Ω = π ω.
        #[serde(default = "default_omega")]
        omega: f64,
        /// `[ax, ay, az]`: x advances at `ax·ω` m/s; y and z swing with amplitudes ay, az (m).
        #[serde(default = "default_amplitude")]
        amplitude: [f64; 3],
        /// Constant offset added to `s(t)` (m).
        #[serde(default)]
        offset: [f64; 3],
    },
    /// Stand still at `position` (m).
    Hover {
        /// Where the team's centre holds (m).
        #[serde(default)]
        position: [f64; 3],
    },
    /// Straight line at constant velocity: `s(t) = start + velocity·t`.
    Line {
        /// Position at t = 0 (m).
        #[serde(default)]
        start: [f64; 3],
        /// Constant velocity (m/s).
        velocity: [f64; 3],
    },
}

fn default_omega() -> f64 {
    0.01
}
fn default_amplitude() -> [f64; 3] {
    [0.4, 0.4, 0.6]
}

impl Default for Trajectory {
    fn default() -> Self {
        Trajectory::Helix { omega: default_omega(), amplitude: default_amplitude(), offset: [0.0; 3] }
    }
}

impl Trajectory {
    /// `s(t)` and its derivatives up to snap.
    pub fn jet(&self, t: f64) -> Jet3 {
        match *self {
            Trajectory::Helix { omega, amplitude: [ax, ay, az], offset } => {
                let w = std::f64::consts::PI * omega;
                let (sn, cs) = (w * t).sin_cos();
                let (w2, w3, w4) = (w * w, w * w * w, w * w * w * w);
                Jet3 {
                    d: [
                        [ax * omega * t + offset[0], ay * sn + offset[1], az * cs + offset[2]],
                        [ax * omega, ay * w * cs, -az * w * sn],
                        [0.0, -ay * w2 * sn, -az * w2 * cs],
                        [0.0, -ay * w3 * cs, az * w3 * sn],
                        [0.0, ay * w4 * sn, az * w4 * cs],
                    ],
                }
            }
            Trajectory::Hover { position } => Jet3::at_rest(position),
            Trajectory::Line { start, velocity } => {
                let mut j = Jet3::default();
                for c in 0..3 {
                    j.d[0][c] = start[c] + velocity[c] * t;
                    j.d[1][c] = velocity[c];
                }
                j
            }
        }
    }

    /// Every parameter, for finiteness checks: (field name, value).
    pub fn parameters(&self) -> Vec<(&'static str, f64)> {
        match self {
            Trajectory::Helix { omega, amplitude, offset } => {
                let mut v = vec![("trajectory.omega", *omega)];
                v.extend(amplitude.iter().map(|x| ("trajectory.amplitude", *x)));
                v.extend(offset.iter().map(|x| ("trajectory.offset", *x)));
                v
            }
            Trajectory::Hover { position } => position.iter().map(|x| ("trajectory.position", *x)).collect(),
            Trajectory::Line { start, velocity } => {
                let mut v: Vec<_> = start.iter().map(|x| ("trajectory.start", *x)).collect();
                v.extend(velocity.iter().map(|x| ("trajectory.velocity", *x)));
                v
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn helix_derivatives_match_finite_differences() {
        let tr = Trajectory::default();
        let h = 1e-3;
        for &t in &[0.0, 17.3, 512.0] {
            for k in 0..4 {
                let (a, b) = (tr.jet(t - h), tr.jet(t + h));
                let j = tr.jet(t);
                for c in 0..3 {
                    let fd = (b.d[k][c] - a.d[k][c]) / (2.0 * h);
                    let scale = j.d[k + 1][c].abs().max(1e-12);
                    assert!((fd - j.d[k + 1][c]).abs() <= 1e-5 * scale + 1e-12, "order {k} axis {c} t {t}");
                }
            }
        }
    }

    #[test]
    fn helix_is_the_papers() {
        let j = Trajectory::default().jet(1000.0);
        assert!((j.d[0][0] - 4.0).abs() < 1e-12);
        assert!(j.d[0][1].abs() < 1e-12);
        assert!((j.d[0][2] - 0.6).abs() < 1e-12);
    }
}
