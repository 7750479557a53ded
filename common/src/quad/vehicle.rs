//! One quadcopter in closed loop: plant + controller, integrated by RK4 (docs/docs/quadcopter.md §7).

use super::controller::{evaluate, Actuation, Command};
use super::model::{plant_derivative, Kinematics, Params, State, STATE_DIM};
use super::{ControllerFault, StartMode, VehicleConfig};
use crate::jet::Jet3;

/// A quadcopter flying its desired trajectory under the feedback-linearizing controller.
///
/// The controller is evaluated at every RK4 stage, so the loop is continuous-time
/// (docs/quadcopter.md §7): with matching models the position error follows
/// e⁽⁴⁾ + k₃e⁽³⁾ + k₂ë + k₁ė + k₀e = 0 up to the RK4 truncation error.
///
/// Deterministic: no randomness, no threads, no allocation in [`Vehicle::step`]; the same
/// binary given the same inputs produces the same bits.
#[derive(Debug, Clone)]
pub struct Vehicle {
    prm: Params,
    x: [f64; STATE_DIM],
    /// The controller's command at the start state of the last step (or at construction).
    last: Command,
    /// Parked on the ground with its rotors stopped ([`Vehicle::park`]): no longer integrated.
    parked: bool,
}

/// Right-hand side of the closed loop: plant derivative under the controller's actuation.
#[inline]
fn closed_loop(prm: &Params, x: &[f64; STATE_DIM], d: &Jet3) -> ([f64; STATE_DIM], Actuation) {
    let kin = Kinematics::new(x);
    let act = evaluate(prm, x, &kin, d);
    (plant_derivative(prm, x, &kin, act.thrust, &act.torque, act.cmd.p_ddot), act)
}

#[inline]
fn axpy(a: f64, k: &[f64; STATE_DIM], x: &[f64; STATE_DIM]) -> [f64; STATE_DIM] {
    let mut out = [0.0; STATE_DIM];
    for i in 0..STATE_DIM {
        out[i] = x[i] + a * k[i];
    }
    out
}

/// The consistent ("flat") initial state of docs/quadcopter.md §5 for the jet `d`, with ψ = ψ̇ = 0:
///
/// ```text
/// f = m(s̈ + g e₃) + A ṡ,   p = ‖f‖,   b₃ = f/p
/// φ = −asin(b₃,y),   θ = atan2(b₃,x, b₃,z)
/// h = m s⁽³⁾ + A s̈,   ṗ = b₃·h,   ḃ₃ = (h − ṗ b₃)/p
/// (ω_y, −ω_x, ·) = Rᵀ ḃ₃,   ω_z = −tan φ · ω_y
/// ```
///
/// A is the plant's drag: the state is the one in which the real vehicle moves exactly along
/// `d` (its r̈ and r⁽³⁾ equal the jet's).
fn flat_state(prm: &Params, cfg: &VehicleConfig, d: &Jet3) -> Result<State, ControllerFault> {
    let (m, a) = (prm.m, prm.drag_plant);
    let [s, sd, sdd, s3, _] = d.d;
    let f = [m * sdd[0] + a[0] * sd[0], m * sdd[1] + a[1] * sd[1], m * (sdd[2] + cfg.gravity) + a[2] * sd[2]];
    let p = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
    if !p.is_finite() {
        return Err(ControllerFault::NonFinite);
    }
    if p < prm.min_thrust {
        return Err(ControllerFault::ThrustTooLow { thrust: p, min: prm.min_thrust });
    }
    let b3 = [f[0] / p, f[1] / p, f[2] / p];
    let phi = -b3[1].clamp(-1.0, 1.0).asin();
    let theta = b3[0].atan2(b3[2]);
    if phi.cos() < prm.cos_max_tilt || theta.cos() < prm.cos_max_tilt {
        return Err(ControllerFault::TiltTooLarge {
            roll_deg: phi.to_degrees(),
            pitch_deg: theta.to_degrees(),
            max_deg: prm.max_tilt_deg,
        });
    }
    let h = [m * s3[0] + a[0] * sdd[0], m * s3[1] + a[1] * sdd[1], m * s3[2] + a[2] * sdd[2]];
    let p_dot = b3[0] * h[0] + b3[1] * h[1] + b3[2] * h[2];
    let b3_dot = [(h[0] - p_dot * b3[0]) / p, (h[1] - p_dot * b3[1]) / p, (h[2] - p_dot * b3[2]) / p];
    let mut x = [0.0; STATE_DIM];
    x[6] = phi;
    x[7] = theta;
    let body = Kinematics::new(&x).rotate_back(&b3_dot);
    let (wx, wy) = (-body[1], body[0]);
    let wz = -phi.tan() * wy;
    Ok(State { r: s, v: sd, eta: [phi, theta, 0.0], omega: [wx, wy, wz], p, p_dot })
}

impl Vehicle {
    /// Starts on its trajectory: the flat initialisation of docs/quadcopter.md §5 from `desired` (the
    /// desired jet at t = 0), or, with `cfg.start = hover`, level and at rest at `desired.pos()`
    /// with p = m g.
    ///
    /// Errors: [`ControllerFault::InvalidConfig`] when `cfg.validate()` fails;
    /// [`ControllerFault::ThrustTooLow`] / [`ControllerFault::TiltTooLarge`] when the jet asks for
    /// (near) free fall or a tilt beyond `max_tilt_deg`; any fault of the controller's first
    /// evaluation at the initial state (e.g. rotor speeds out of bounds); `NonFinite` for a
    /// non-finite jet.
    pub fn new(cfg: &VehicleConfig, desired: &Jet3) -> Result<Vehicle, ControllerFault> {
        cfg.validate().map_err(|_| ControllerFault::InvalidConfig)?;
        if !desired.is_finite() {
            return Err(ControllerFault::NonFinite);
        }
        let prm = Params::new(cfg);
        let state = match cfg.start {
            StartMode::Flat => flat_state(&prm, cfg, desired)?,
            StartMode::Hover => State::hover(cfg, desired.pos()),
        };
        Self::start(prm, state, desired)
    }

    /// Starts from an arbitrary `state` (e.g. at rest away from the desired position). The
    /// controller is evaluated once at `state` for `desired`; its fault, if any, is returned.
    pub fn with_state(cfg: &VehicleConfig, state: State, desired: &Jet3) -> Result<Vehicle, ControllerFault> {
        cfg.validate().map_err(|_| ControllerFault::InvalidConfig)?;
        if !state.is_finite() || !desired.is_finite() {
            return Err(ControllerFault::NonFinite);
        }
        Self::start(Params::new(cfg), state, desired)
    }

    fn start(prm: Params, state: State, desired: &Jet3) -> Result<Vehicle, ControllerFault> {
        let x = state.to_array();
        let (_, act) = closed_loop(&prm, &x, desired);
        match act.fault {
            Some(f) => Err(f),
            None => Ok(Vehicle { prm, x, last: act.cmd, parked: false }),
        }
    }

    /// One RK4 step of size `h` from time `t`; `desired(τ)` gives the desired jet at the stage
    /// times τ ∈ {t, t + h/2, t + h} (it is called three times).
    ///
    /// ```text
    /// k₁ = f(x, d(t)),  k₂ = f(x + h/2 k₁, d(t+h/2)),  k₃ = f(x + h/2 k₂, d(t+h/2)),  k₄ = f(x + h k₃, d(t+h))
    /// x ← x + h/6 (k₁ + 2k₂ + 2k₃ + k₄)
    /// ```
    ///
    /// where f is the plant (docs/quadcopter.md §3) under the controller (§4) evaluated at that stage.
    ///
    /// Faults: the first fault of the four stages is returned. For `ThrustTooLow`, `TiltTooLarge`
    /// and `RotorSpeedOutOfBounds` the state is still advanced, with the rotors saturated into
    /// [ω_min, ω_max] (and the bounds used in place of a vanishing p, cos φ, cos θ), so a run can
    /// count faults; the thrust state p is then also held inside [4k ω_min², 4k ω_max²] with ṗ
    /// zeroed at the bound (anti-windup). For `NonFinite` (a non-finite jet, or a step that would leave a non-finite
    /// state) and `InvalidStep` the state is left unchanged: it never becomes NaN.
    pub fn step(&mut self, t: f64, h: f64, desired: &dyn Fn(f64) -> Jet3) -> Result<(), ControllerFault> {
        if !(h > 0.0 && h.is_finite()) {
            return Err(ControllerFault::InvalidStep { h });
        }
        if self.parked {
            return Ok(());
        }
        let (d0, dm, d1) = (desired(t), desired(t + 0.5 * h), desired(t + h));
        if !(d0.is_finite() && dm.is_finite() && d1.is_finite()) {
            return Err(ControllerFault::NonFinite);
        }
        let prm = &self.prm;
        let x0 = self.x;
        let (k1, a1) = closed_loop(prm, &x0, &d0);
        let (k2, a2) = closed_loop(prm, &axpy(0.5 * h, &k1, &x0), &dm);
        let (k3, a3) = closed_loop(prm, &axpy(0.5 * h, &k2, &x0), &dm);
        let (k4, a4) = closed_loop(prm, &axpy(h, &k3, &x0), &d1);
        let fault = a1.fault.or(a2.fault).or(a3.fault).or(a4.fault);
        let h6 = h / 6.0;
        let mut xn = [0.0; STATE_DIM];
        for i in 0..STATE_DIM {
            xn[i] = x0[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
        }
        if !xn.iter().all(|v| v.is_finite()) {
            return Err(ControllerFault::NonFinite);
        }
        // Anti-windup: the thrust state cannot leave what the rotors can produce (only ever
        // active while the rotors saturate; p ≈ m g is far inside the range in normal flight).
        let (p_lo, p_hi) = prm.thrust_range;
        if xn[12] > p_hi {
            xn[12] = p_hi;
            xn[13] = xn[13].min(0.0);
        } else if xn[12] < p_lo {
            xn[12] = p_lo;
            xn[13] = xn[13].max(0.0);
        }
        self.x = xn;
        self.last = a1.cmd;
        match fault {
            None => Ok(()),
            Some(f) => Err(f),
        }
    }

    /// Parks the vehicle on the ground at height `ground_z` (issue 9 §2, failsafe `land`):
    /// it touches down level at its current (x, y), with its rotors stopped. From then on
    /// [`Vehicle::step`] leaves it where it is (it is no longer integrated: the model has no
    /// ground contact, so flying it would keep its rotors at hover speed), and
    ///
    /// ```text
    /// r = (x, y, ground_z),  ṙ = 0,  φ = θ = 0,  ω = 0,  p = ṗ = 0,  ω₁…ω₄ = 0
    /// ```
    ///
    /// (ψ is kept). Idempotent.
    pub fn park(&mut self, ground_z: f64) {
        if self.parked {
            return;
        }
        let psi = self.x[8];
        let (x, y) = (self.x[0], self.x[1]);
        self.x = [0.0; STATE_DIM];
        self.x[0] = x;
        self.x[1] = y;
        self.x[2] = ground_z;
        self.x[8] = psi;
        self.parked = true;
    }

    /// True once [`Vehicle::park`] stopped it.
    pub fn is_parked(&self) -> bool {
        self.parked
    }

    /// The closed-loop state derivative at the current state for the desired jet `desired`,
    /// with the controller's command; the controller's fault, if any, instead.
    pub fn state_derivative(&self, desired: &Jet3) -> Result<(State, Command), ControllerFault> {
        let (dx, act) = closed_loop(&self.prm, &self.x, desired);
        match act.fault {
            Some(f) => Err(f),
            None => Ok((State::from_array(&dx), act.cmd)),
        }
    }

    /// The full state.
    pub fn state(&self) -> State {
        State::from_array(&self.x)
    }

    /// r (m).
    pub fn position(&self) -> [f64; 3] {
        [self.x[0], self.x[1], self.x[2]]
    }

    /// ṙ (m/s).
    pub fn velocity(&self) -> [f64; 3] {
        [self.x[3], self.x[4], self.x[5]]
    }

    /// (φ, θ, ψ) (rad).
    pub fn attitude(&self) -> [f64; 3] {
        [self.x[6], self.x[7], self.x[8]]
    }

    /// ω, body rates (rad/s).
    pub fn body_rates(&self) -> [f64; 3] {
        [self.x[9], self.x[10], self.x[11]]
    }

    /// p (N), the thrust state: the paper's "thrust force magnitude".
    pub fn thrust(&self) -> f64 {
        self.x[12]
    }

    /// Rotor speeds ω₁…ω₄ (rad/s) commanded at the *start* state of the last step (the first RK
    /// stage, time t of `step(t, h, ..)`), clamped into [ω_min, ω_max] as the rotors would be.
    /// Right after construction: the command at the initial state for the initial jet, i.e. the
    /// hover-like ≈ 620.6 rad/s for a gentle trajectory.
    /// A parked vehicle's rotors are stopped: 0.
    pub fn rotor_speeds(&self) -> [f64; 4] {
        if self.parked {
            return [0.0; 4];
        }
        self.last.rotor_speeds(self.prm.omega_min, self.prm.omega_max)
    }

    /// The full controller command behind [`Vehicle::rotor_speeds`] (same time).
    pub fn last_command(&self) -> &Command {
        &self.last
    }

    /// det Δ = p² cos φ / (m³ cos θ) of the decoupling matrix at the current state
    /// (docs/quadcopter.md §4 step 3); 205.63 at hover with the default parameters.
    pub fn decoupling_det(&self) -> f64 {
        let (p, phi, theta) = (self.x[12], self.x[6], self.x[7]);
        p * p * phi.cos() / (self.prm.m * self.prm.m * self.prm.m * theta.cos())
    }
}
