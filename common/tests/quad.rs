//! The sanity tests of docs/quadcopter.md §8 for the vehicle model and its feedback-linearizing
//! controller, plus the fault behaviour. Run with `cargo test --release -p mlcd-common --test quad`
//! (add `-- --nocapture` to see the measured numbers).

use mlcd_common::jet::Jet3;
use mlcd_common::quad::mixer::Mixer;
use mlcd_common::quad::{ControllerFault, StartMode, State, Vehicle, VehicleConfig};
use mlcd_common::trajectory::Trajectory;
use proptest::prelude::*;

fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn hover_cfg() -> VehicleConfig {
    VehicleConfig { start: StartMode::Hover, ..VehicleConfig::default() }
}

/// What a run saw, sampled after every step.
#[derive(Debug, Default)]
struct Run {
    /// max ‖r_d − r‖ over the whole run (m).
    max_err: f64,
    /// max ‖r_d − r‖ over t > `late` (m).
    max_err_late: f64,
    /// ‖r_d − r‖ at the end (m), and the error vector.
    final_err: [f64; 3],
    final_pos: [f64; 3],
    max_abs_psi: f64,
    max_tilt_deg: f64,
    thrust: (f64, f64),
    rotor: (f64, f64),
    min_det: f64,
    faults: usize,
}

/// Flies `v` from t = 0 to `t_end` with step `h` along `traj`, recording the numbers of [`Run`].
fn fly(v: &mut Vehicle, traj: &dyn Fn(f64) -> Jet3, h: f64, t_end: f64, late: f64) -> Run {
    let mut run =
        Run { thrust: (f64::MAX, f64::MIN), rotor: (f64::MAX, f64::MIN), min_det: f64::MAX, ..Run::default() };
    let n = (t_end / h).round() as usize;
    for k in 0..n {
        let t = k as f64 * h;
        if v.step(t, h, traj).is_err() {
            run.faults += 1;
        }
        let t1 = (k + 1) as f64 * h;
        let e = sub(traj(t1).pos(), v.position());
        let en = norm(e);
        run.max_err = run.max_err.max(en);
        if t1 > late {
            run.max_err_late = run.max_err_late.max(en);
        }
        run.final_err = e;
        let [phi, theta, psi] = v.attitude();
        run.max_abs_psi = run.max_abs_psi.max(psi.abs());
        run.max_tilt_deg = run.max_tilt_deg.max(phi.abs().max(theta.abs()).to_degrees());
        run.thrust = (run.thrust.0.min(v.thrust()), run.thrust.1.max(v.thrust()));
        for w in v.rotor_speeds() {
            run.rotor = (run.rotor.0.min(w), run.rotor.1.max(w));
        }
        run.min_det = run.min_det.min(v.decoupling_det());
        assert!(v.state().is_finite(), "state became non-finite at t = {t1}");
    }
    run.final_pos = v.position();
    run
}

#[test]
fn hover_is_an_exact_equilibrium() {
    let cfg = hover_cfg();
    let here = Jet3::at_rest([1.0, -2.0, 3.0]);
    let v = Vehicle::new(&cfg, &here).unwrap();
    let (dx, cmd) = v.state_derivative(&here).unwrap();
    assert_eq!(dx, State::default(), "state derivative at hover must be exactly 0");
    assert_eq!(cmd.p_ddot, 0.0);
    assert_eq!(cmd.torque, [0.0; 3]);
    assert_eq!(cmd.omega_dot, [0.0; 3]);
    assert!(!cmd.saturated);
    for w in v.rotor_speeds() {
        assert!((w - 620.611).abs() < 5e-4, "hover rotor speed {w}");
    }
    assert!((v.thrust() - 4.591).abs() < 1e-3 && (v.thrust() - 0.468 * 9.81).abs() < 1e-15);
    // Stepping keeps it there, bit for bit.
    let mut w = v.clone();
    for k in 0..100 {
        w.step(k as f64 * 0.01, 0.01, &|_| here).unwrap();
    }
    assert_eq!(w.state(), v.state());
    // The flat initialisation of a jet at rest is the same hover state.
    let flat = Vehicle::new(&VehicleConfig::default(), &here).unwrap();
    assert_eq!(flat.state(), v.state());
    println!("hover: p = {} N, ω_i = {:?} rad/s", v.thrust(), v.rotor_speeds());
}

proptest! {
    #[test]
    fn mixer_round_trip_returns_thrust_and_torque(
        p in 0.5f64..20.0, tx in -0.05f64..0.05, ty in -0.05f64..0.05, tz in -0.005f64..0.005,
    ) {
        let m = Mixer::new(2.980e-6, 0.225, 1.140e-7);
        let tau = [tx, ty, tz];
        let (p2, tau2) = m.forward(&m.inverse(p, &tau));
        prop_assert!((p2 - p).abs() <= 1e-12 * p);
        // The torques are differences of ω_i² ~ p/4k, so their error scales with p, not with τ.
        let scale = [0.225 * p, 0.225 * p, 1.140e-7 / 2.980e-6 * p];
        for c in 0..3 {
            let tol = 1e-10 * scale[c].max(tau[c].abs());
            prop_assert!((tau2[c] - tau[c]).abs() <= tol, "axis {} {} vs {}", c, tau2[c], tau[c]);
        }
    }
}

#[test]
fn mixer_round_trip_is_tight_at_typical_commands() {
    let m = Mixer::new(2.980e-6, 0.225, 1.140e-7);
    for &(p, tau) in &[(4.59108, [0.01, -0.02, 0.001]), (4.8, [-0.003, 0.004, -0.0007]), (6.0, [0.0, 0.0, 0.0])] {
        let (p2, tau2) = m.forward(&m.inverse(p, &tau));
        assert!(((p2 - p) / p).abs() < 1e-10);
        for c in 0..3 {
            assert!(((tau2[c] - tau[c]) / tau[c].abs().max(1e-3)).abs() < 1e-10, "{tau2:?} vs {tau:?}");
        }
    }
}

#[test]
fn decoupling_determinant_at_hover_is_205_63() {
    let v = Vehicle::new(&hover_cfg(), &Jet3::at_rest([0.0; 3])).unwrap();
    let det = v.decoupling_det();
    println!("det Δ at hover = {det}");
    assert!((det - 205.63).abs() < 5e-3, "det {det}");
}

/// e(t_end) of e⁽⁴⁾ + k₃e⁽³⁾ + k₂ë + k₁ė + k₀e = 0 from `y0` = (e, ė, ë, e⁽³⁾)(0), by RK4 with a tiny
/// step: the independent reference for the exact-linearisation checks.
fn linear_error(gains: [f64; 4], y0: [f64; 4], t_end: f64) -> f64 {
    let [k3, k2, k1, k0] = gains;
    let f = |y: [f64; 4]| [y[1], y[2], y[3], -k3 * y[3] - k2 * y[2] - k1 * y[1] - k0 * y[0]];
    let (mut y, h) = (y0, 1e-4);
    for _ in 0..(t_end / h).round() as usize {
        let a = f(y);
        let b = f(std::array::from_fn(|i| y[i] + 0.5 * h * a[i]));
        let c = f(std::array::from_fn(|i| y[i] + 0.5 * h * b[i]));
        let d = f(std::array::from_fn(|i| y[i] + h * c[i]));
        y = std::array::from_fn(|i| y[i] + h / 6.0 * (a[i] + 2.0 * b[i] + 2.0 * c[i] + d[i]));
    }
    y[0]
}

fn scalar_error(gains: [f64; 4], t_end: f64) -> f64 {
    linear_error(gains, [1.0, 0.0, 0.0, 0.0], t_end)
}

#[test]
fn closed_loop_error_follows_the_linear_ode_exactly() {
    for (gains, want) in [([10.0, 35.0, 50.0, 24.0], -0.184763), ([8.0, 24.0, 32.0, 16.0], -0.151204)] {
        let cfg = VehicleConfig { gains, ..VehicleConfig::default() };
        let goal = Jet3::at_rest([1.0, 1.0, 1.0]);
        let mut v = Vehicle::with_state(&cfg, State::hover(&cfg, [0.0; 3]), &goal).unwrap();
        for k in 0..300 {
            v.step(k as f64 * 0.01, 0.01, &|_| goal).unwrap();
        }
        let reference = -scalar_error(gains, 3.0);
        assert!((reference - want).abs() < 1e-6, "scalar ODE gives {reference}, docs/quadcopter.md §8 says {want}");
        let r = v.position();
        println!("gains {gains:?}: x(3)−1 = {:.7}, y(3)−1 = {:.7}, z(3)−1 = {:.7}", r[0] - 1.0, r[1] - 1.0, r[2] - 1.0);
        for (c, rc) in r.iter().enumerate() {
            assert!((rc - 1.0 - want).abs() < 1e-5, "axis {c}: {} vs {want}", rc - 1.0);
            assert!((rc - 1.0 - reference).abs() < 1e-7, "axis {c}: {} vs ODE {reference}", rc - 1.0);
        }
        assert!(v.attitude()[2].abs() < 1e-9, "yaw drifted: {}", v.attitude()[2]);
    }
}

#[test]
fn unit_step_settles_without_overshoot_within_rotor_and_tilt_bands() {
    let cfg = VehicleConfig::default();
    let goal = Jet3::at_rest([1.0, 1.0, 1.0]);
    let mut v = Vehicle::with_state(&cfg, State::hover(&cfg, [0.0; 3]), &goal).unwrap();
    let h = cfg.step;
    let (mut overshoot, mut settled_at, mut rotor, mut thrust, mut tilt) =
        (f64::MIN, 0.0, (f64::MAX, f64::MIN), (f64::MAX, f64::MIN), 0.0f64);
    for k in 0..2000 {
        v.step(k as f64 * h, h, &|_| goal).unwrap();
        let t = (k + 1) as f64 * h;
        let r = v.position();
        for c in r {
            overshoot = overshoot.max(c - 1.0);
            if (c - 1.0).abs() > 0.01 {
                settled_at = t;
            }
        }
        for w in v.rotor_speeds() {
            rotor = (rotor.0.min(w), rotor.1.max(w));
        }
        thrust = (thrust.0.min(v.thrust()), thrust.1.max(v.thrust()));
        let [phi, theta, _] = v.attitude();
        tilt = tilt.max(phi.abs().max(theta.abs()).to_degrees());
        assert!(v.decoupling_det() > 0.0);
    }
    println!(
        "step: overshoot {overshoot:e} m, 1 % settled at {settled_at:.2} s, rotors {rotor:?} rad/s, \
         thrust {thrust:?} N, tilt {tilt:.3}°"
    );
    assert!(overshoot < 1e-6, "overshoot {overshoot}");
    assert!(settled_at <= 6.5, "1 % settling at {settled_at} s");
    assert!(rotor.0 >= 600.0 && rotor.1 <= 660.0, "rotor band {rotor:?}");
    assert!(tilt < 5.0, "tilt {tilt}°");
}

#[test]
fn helix_with_flat_start_is_tracked_to_machine_precision() {
    let cfg = VehicleConfig::default();
    let helix = Trajectory::default();
    let traj = |t: f64| helix.jet(t);
    let mut v = Vehicle::new(&cfg, &traj(0.0)).unwrap();
    let run = fly(&mut v, &traj, cfg.step, 1000.0, 0.0);
    println!("helix flat: {run:?}");
    assert_eq!(run.faults, 0);
    assert!(run.max_err < 1e-9, "max |e| {}", run.max_err);
    assert!(run.max_abs_psi < 1e-12, "ψ {}", run.max_abs_psi);
    assert!((run.final_pos[0] - 4.0).abs() < 1e-9, "final x {}", run.final_pos[0]);
    assert!(run.thrust.0 > 4.58 && run.thrust.1 < 4.60, "thrust band {:?}", run.thrust);
    assert!(run.rotor.0 > 620.0 && run.rotor.1 < 621.2, "rotor band {:?}", run.rotor);
    assert!(run.max_tilt_deg < 0.05, "tilt {}", run.max_tilt_deg);
    assert!(run.min_det > 0.0);
}

#[test]
fn helix_from_hover_converges_within_a_centimetre() {
    let cfg = hover_cfg();
    let helix = Trajectory::default();
    let traj = |t: f64| helix.jet(t);
    let mut v = Vehicle::new(&cfg, &traj(0.0)).unwrap();
    let run = fly(&mut v, &traj, cfg.step, 1000.0, 20.0);
    println!("helix hover start: {run:?}");
    assert_eq!(run.faults, 0);
    assert!(run.max_err < 0.01, "max |e| {}", run.max_err);
    assert!(run.max_err > 1e-3, "the hover start should show its initial velocity mismatch: {}", run.max_err);
    assert!(run.max_err_late < 1e-8, "|e(t > 20 s)| {}", run.max_err_late);
    assert!(run.max_abs_psi < 1e-12, "ψ {}", run.max_abs_psi);
    assert!((run.final_pos[0] - 4.0).abs() < 1e-8, "final x {}", run.final_pos[0]);
    assert!(run.max_tilt_deg < 0.15, "tilt {}", run.max_tilt_deg);
    assert!(run.min_det > 0.0);
}

#[test]
fn tracking_is_invariant_to_the_step_size() {
    let helix = Trajectory::default();
    let traj = |t: f64| helix.jet(t);
    // Compared at 2 s, while the hover start's error is still millimetres, and at the end.
    let mut at_2 = Vec::new();
    let mut at_end = Vec::new();
    for h in [0.001, 0.01, 0.05] {
        let cfg = VehicleConfig { step: h, ..hover_cfg() };
        let mut v = Vehicle::new(&cfg, &traj(0.0)).unwrap();
        let early = fly(&mut v, &traj, h, 2.0, 0.0);
        let n = ((1000.0 - 2.0) / h).round() as usize;
        for k in 0..n {
            v.step(2.0 + k as f64 * h, h, &traj).unwrap();
        }
        at_2.push(early.final_err);
        at_end.push(sub(traj(1000.0).pos(), v.position()));
    }
    println!("error at 2 s for h = 0.001, 0.01, 0.05: {at_2:?}\nerror at 1000 s: {at_end:?}");
    for k in 1..3 {
        let d2 = norm(sub(at_2[k], at_2[0]));
        let dend = norm(sub(at_end[k], at_end[0]));
        assert!(d2 < 1e-8, "error at 2 s differs by {d2} m between h = 0.001 and run {k}");
        assert!(dend < 1e-8, "final error differs by {dend} m");
    }
    // The comparison at 2 s is not vacuous: the error there is still far from 0.
    assert!(norm(at_2[0]) > 1e-3, "{:?}", at_2[0]);
}

#[test]
fn drag_must_be_modelled_in_the_controller_too() {
    let helix = Trajectory::default();
    let traj = |t: f64| helix.jet(t);
    let both = VehicleConfig::default();
    let mut v = Vehicle::new(&both, &traj(0.0)).unwrap();
    let with = fly(&mut v, &traj, both.step, 1000.0, 0.0);
    let plant_only = VehicleConfig { drag_in_controller: false, ..VehicleConfig::default() };
    let mut v = Vehicle::new(&plant_only, &traj(0.0)).unwrap();
    let without = fly(&mut v, &traj, plant_only.step, 1000.0, 200.0);
    println!(
        "drag in both: max |e| = {:e} m; drag only in the plant: max |e| = {:e} m (t > 200 s)",
        with.max_err, without.max_err_late
    );
    assert!(with.max_err < 1e-9);
    assert!(without.max_err_late > 1.2e-2 && without.max_err_late < 1.8e-2, "{}", without.max_err_late);
}

#[test]
fn impossible_command_is_a_typed_fault_not_nan() {
    let cfg = VehicleConfig { omega_max: 700.0, ..hover_cfg() };
    let mut v = Vehicle::new(&cfg, &Jet3::at_rest([0.0; 3])).unwrap();
    let far = Jet3::at_rest([100.0, 0.0, 0.0]);
    let first = v.step(0.0, cfg.step, &|_| far);
    match first {
        Err(ControllerFault::RotorSpeedOutOfBounds { rotor, omega, max, .. }) => {
            assert!((1..=4).contains(&rotor));
            assert!(!(0.0..=700.0).contains(&omega), "reported ω {omega} should be out of bounds");
            assert_eq!(max, 700.0);
        }
        other => panic!("expected a rotor-speed fault, got {other:?}"),
    }
    assert!(v.state().is_finite());
    for w in v.rotor_speeds() {
        assert!((0.0..=700.0).contains(&w), "applied rotor speed {w} outside the bounds");
    }
    // Keep flying into the impossible command: faults are counted, the state never goes NaN.
    let mut faults = 1;
    let mut kinds = std::collections::HashSet::new();
    for k in 1..2000 {
        match v.step(k as f64 * cfg.step, cfg.step, &|_| far) {
            Ok(()) => {}
            Err(f) => {
                faults += 1;
                kinds.insert(std::mem::discriminant(&f));
                assert_ne!(f, ControllerFault::NonFinite, "at step {k}");
            }
        }
        assert!(v.state().is_finite(), "step {k}: {:?}", v.state());
    }
    println!("impossible command: {faults} faulted steps of 2000, {} kinds; final state {:?}", kinds.len(), v.state());
    assert!(faults > 10);
}

#[test]
fn start_rejects_free_fall_and_extreme_tilt() {
    let cfg = VehicleConfig::default();
    let mut free_fall = Jet3::at_rest([0.0; 3]);
    free_fall.d[2] = [0.0, 0.0, -cfg.gravity];
    assert!(matches!(Vehicle::new(&cfg, &free_fall), Err(ControllerFault::ThrustTooLow { .. })));
    let mut sideways = Jet3::at_rest([0.0; 3]);
    sideways.d[2] = [10.0 * cfg.gravity, 0.0, 0.0];
    match Vehicle::new(&cfg, &sideways) {
        Err(ControllerFault::TiltTooLarge { pitch_deg, max_deg, .. }) => {
            assert!((pitch_deg - 10.0f64.atan().to_degrees()).abs() < 1e-9, "pitch {pitch_deg}");
            assert_eq!(max_deg, 60.0);
        }
        other => panic!("expected a tilt fault, got {other:?}"),
    }
    // A moderate tilt is fine and is started exactly on the jet.
    let mut lean = Jet3::at_rest([0.0; 3]);
    lean.d[2] = [cfg.gravity, 0.0, 0.0];
    let v = Vehicle::new(&cfg, &lean).unwrap();
    assert!((v.attitude()[1] - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
}

#[test]
fn tilt_beyond_the_bound_is_reported_during_a_step() {
    let cfg = VehicleConfig { max_tilt_deg: 20.0, ..hover_cfg() };
    let here = Jet3::at_rest([0.0; 3]);
    let mut s = State::hover(&cfg, [0.0; 3]);
    s.eta = [0.0, 25f64.to_radians(), 0.0];
    assert!(matches!(Vehicle::with_state(&cfg, s, &here), Err(ControllerFault::TiltTooLarge { .. })));
    let mut v = Vehicle::new(&cfg, &here).unwrap();
    let mut lean = here;
    lean.d[2] = [cfg.gravity, 0.0, 0.0]; // asks for 45° of pitch
    let mut seen = None;
    for k in 0..500 {
        if let Err(f) = v.step(k as f64 * cfg.step, cfg.step, &|_| lean) {
            seen.get_or_insert(f);
        }
        assert!(v.state().is_finite());
    }
    assert!(matches!(seen, Some(ControllerFault::TiltTooLarge { max_deg, .. }) if max_deg == 20.0), "{seen:?}");
}

#[test]
fn non_finite_input_leaves_the_state_unchanged() {
    let cfg = VehicleConfig::default();
    let here = Jet3::at_rest([0.0; 3]);
    let mut v = Vehicle::new(&cfg, &here).unwrap();
    let before = v.state();
    let mut bad = here;
    bad.d[3][1] = f64::NAN;
    assert_eq!(v.step(0.0, 0.01, &|_| bad), Err(ControllerFault::NonFinite));
    assert_eq!(v.state(), before);
    assert_eq!(v.step(0.0, 0.0, &|_| here), Err(ControllerFault::InvalidStep { h: 0.0 }));
    assert!(matches!(v.step(0.0, f64::NAN, &|_| here), Err(ControllerFault::InvalidStep { .. })));
    assert_eq!(v.state(), before);
    assert_eq!(Vehicle::new(&cfg, &bad).err(), Some(ControllerFault::NonFinite));
    let mut s = before;
    s.omega[0] = f64::INFINITY;
    assert_eq!(Vehicle::with_state(&cfg, s, &here).err(), Some(ControllerFault::NonFinite));
}

#[test]
fn invalid_configuration_is_rejected_by_name() {
    let cfg = VehicleConfig { mass: -1.0, ..VehicleConfig::default() };
    assert_eq!(Vehicle::new(&cfg, &Jet3::at_rest([0.0; 3])).err(), Some(ControllerFault::InvalidConfig));
    assert!(cfg.validate().unwrap_err().contains("vehicle.mass"));
    // Positive but not Hurwitz: s⁴ + s³ + s² + 10s + 1.
    let unstable = VehicleConfig { gains: [1.0, 1.0, 10.0, 1.0], ..VehicleConfig::default() };
    assert!(unstable.validate().unwrap_err().contains("Hurwitz"));
    assert!(VehicleConfig::default().validate().is_ok());
    assert!(VehicleConfig { gains: [8.0, 24.0, 32.0, 16.0], ..VehicleConfig::default() }.validate().is_ok());
}

#[test]
fn two_runs_are_bit_identical() {
    let cfg = hover_cfg();
    let helix = Trajectory::default();
    let traj = |t: f64| helix.jet(t);
    let mut a = Vehicle::new(&cfg, &traj(0.0)).unwrap();
    let mut b = Vehicle::new(&cfg, &traj(0.0)).unwrap();
    for k in 0..5000 {
        let t = k as f64 * cfg.step;
        a.step(t, cfg.step, &traj).unwrap();
        b.step(t, cfg.step, &traj).unwrap();
    }
    let (sa, sb) = (a.state().to_array(), b.state().to_array());
    for i in 0..sa.len() {
        assert_eq!(sa[i].to_bits(), sb[i].to_bits(), "component {i}");
    }
    assert_eq!(a.rotor_speeds(), b.rotor_speeds());
}

#[test]
fn saturated_rotors_recover_once_the_command_is_feasible() {
    // A 5 m step asks for more than ω_max = 650 rad/s allows: the rotors saturate for a while,
    // the step still advances, and the vehicle then settles on the goal.
    let cfg = VehicleConfig { omega_max: 650.0, ..hover_cfg() };
    let mut v = Vehicle::new(&cfg, &Jet3::at_rest([0.0; 3])).unwrap();
    let goal = Jet3::at_rest([5.0, -5.0, 5.0]);
    let (mut faults, mut last_fault_t, mut max_w) = (0, 0.0, 0.0f64);
    for k in 0..3000 {
        let t = k as f64 * cfg.step;
        match v.step(t, cfg.step, &|_| goal) {
            Ok(()) => {}
            Err(ControllerFault::RotorSpeedOutOfBounds { .. }) => {
                faults += 1;
                last_fault_t = t;
            }
            Err(f) => panic!("unexpected fault {f:?} at t = {t}"),
        }
        max_w = v.rotor_speeds().iter().fold(max_w, |a, w| a.max(*w));
        assert!(v.thrust() <= 4.0 * cfg.k_thrust * 650.0 * 650.0 * (1.0 + 1e-12));
    }
    let e = norm(sub(goal.pos(), v.position()));
    println!(
        "saturation: {faults} faulted steps, last at {last_fault_t:.2} s, max applied ω {max_w:.2}, final |e| {e:e} m"
    );
    assert!(faults > 0, "the command was expected to saturate the rotors");
    assert!(max_w <= 650.0);
    assert!(e < 1e-3, "did not recover: |e| = {e}");
}

#[test]
fn yaw_error_follows_its_second_order_ode_while_position_steps() {
    // ψ(0) = 0.5 with ψ_d ≡ 0 and (s+2)²: ψ(t) = 0.5 (1 + 2t) e^{−2t}; the position step runs
    // through R with ψ ≠ 0 and must still follow the quartic error ODE on every axis.
    let cfg = VehicleConfig::default();
    let goal = Jet3::at_rest([1.0, 1.0, 1.0]);
    let mut s = State::hover(&cfg, [0.0; 3]);
    s.eta[2] = 0.5;
    let mut v = Vehicle::with_state(&cfg, s, &goal).unwrap();
    for k in 0..300 {
        v.step(k as f64 * 0.01, 0.01, &|_| goal).unwrap();
    }
    let psi_want = 0.5 * 7.0 * (-6.0f64).exp();
    let psi = v.attitude()[2];
    println!("ψ(3) = {psi:.9} (ODE {psi_want:.9}); r(3) − 1 = {:?}", v.position().map(|c| c - 1.0));
    assert!((psi - psi_want).abs() < 1e-8, "ψ(3) = {psi}, want {psi_want}");
    for c in v.position() {
        assert!((c - 1.0 + 0.184763).abs() < 1e-5, "{c}");
    }
}

#[test]
fn error_from_an_arbitrary_state_follows_the_linear_ode() {
    // Tilted, rotating, off-hover thrust: the output derivatives at t = 0 come from the model
    // (docs/quadcopter.md §4 step 1), re-derived here from §2–§3 independently of the crate.
    let cfg = VehicleConfig::default();
    let (m, g, a) = (cfg.mass, cfg.gravity, cfg.drag);
    let s = State {
        r: [0.0; 3],
        v: [0.1, -0.2, 0.05],
        eta: [0.1, -0.15, 0.4],
        omega: [0.2, -0.1, 0.3],
        p: 5.0,
        p_dot: 0.3,
    };
    let goal = Jet3::at_rest([0.5, -0.5, 0.2]);
    let [phi, theta, psi] = s.eta;
    let (sf, cf, st, ct, sp, cp) = (phi.sin(), phi.cos(), theta.sin(), theta.cos(), psi.sin(), psi.cos());
    // Columns of R = R_z R_y R_x: b₁, b₂, b₃.
    let b1 = [cp * ct, sp * ct, -st];
    let b2 = [cp * st * sf - sp * cf, sp * st * sf + cp * cf, ct * sf];
    let b3 = [cp * st * cf + sp * sf, sp * st * cf - cp * sf, ct * cf];
    let [wx, wy, _] = s.omega;
    let mut y0 = [[0.0; 4]; 3];
    for c in 0..3 {
        let acc = (s.p * b3[c] - if c == 2 { m * g } else { 0.0 } - a[c] * s.v[c]) / m;
        let b3dot = wy * b1[c] - wx * b2[c]; // R (ω × e₃)
        let jerk = (s.p_dot * b3[c] + s.p * b3dot - a[c] * acc) / m;
        y0[c] = [goal.pos()[c] - s.r[c], -s.v[c], -acc, -jerk];
    }
    let psi_dot = (sf * s.omega[1] + cf * s.omega[2]) / ct;
    let mut v = Vehicle::with_state(&cfg, s, &goal).unwrap();
    for k in 0..300 {
        v.step(k as f64 * 0.01, 0.01, &|_| goal).unwrap();
    }
    for (c, y0c) in y0.iter().enumerate() {
        let e = goal.pos()[c] - v.position()[c];
        let want = linear_error(cfg.gains, *y0c, 3.0);
        println!("axis {c}: e(3) = {e:.10}, ODE {want:.10}");
        assert!((e - want).abs() < 1e-7, "axis {c}: e(3) = {e}, ODE {want}");
    }
    // Yaw: ë + 4ė + 4e = 0 with e(0) = −ψ, ė(0) = −ψ̇: e(t) = (e₀ + (ė₀ + 2e₀) t) e^{−2t}.
    let (e0, ed0) = (-psi, -psi_dot);
    let want = (e0 + (ed0 + 2.0 * e0) * 3.0) * (-6.0f64).exp();
    let e = -v.attitude()[2];
    assert!((e - want).abs() < 1e-8, "yaw error {e}, ODE {want}");
}
