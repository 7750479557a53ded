//! The planner: formation composition, the objective identity of docs/math.md, KKT
//! conditions of clarabel's solutions, typed errors, determinism, and the C⁴ prefilter.

use mlcd_common::formation::Formation;
use mlcd_common::jet::{Jet1, Jet3};
use mlcd_common::load;
use mlcd_common::planner::qp::{self, AlphaQp, QpError};
use mlcd_common::planner::{PlanError, Planner, Prefilter};
use mlcd_common::safety::{self, AlphaBounds, AlphaRow, RowKind, SIGMA_RTOL};
use mlcd_common::scenario::{ConstraintMode, Objective, Scenario};
use proptest::prelude::*;

fn helix67() -> (Scenario, Formation) {
    load::load(None).expect("the embedded scenario loads")
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// β composition: every agent's desired jet is Σ_l w_il (α_l a_l0 + s) order by order, and
    /// the nominal position Δα + s (eq. 15) is the mean of all desired positions (eq. 6).
    #[test]
    fn nominal_is_the_mean_of_desired_positions(
        a in proptest::collection::vec((0.6f64..5.0, -1.0f64..1.0, -1.0f64..1.0), 6), t in 0.0f64..1000.0,
    ) {
        let (sc, f) = helix67();
        let s = sc.trajectory.jet(t);
        let mut alpha: Vec<Jet1> = a.iter().map(|&(x, d1, d2)| [x, d1, d2, 0.1 * d1, 0.01 * d2]).collect();
        alpha.push([0.0; 5]);
        let mut jets = vec![Jet3::default(); f.len()];
        f.desired_jets(&alpha, &s, &mut jets);
        let a0: Vec<f64> = alpha.iter().map(|j| j[0]).collect();
        let p = f.nominal(&a0, s.pos());
        for c in 0..3 {
            let mean = jets.iter().map(|j| j.d[0][c]).sum::<f64>() / f.len() as f64;
            prop_assert!((mean - p[c]).abs() < 1e-10, "axis {c}: mean {mean} vs Δα + s {}", p[c]);
        }
        for (i, j) in jets.iter().enumerate() {
            for k in 0..5 {
                for c in 0..3 {
                    let want: f64 = f.bary[i].iter().zip(&f.primary).zip(&alpha)
                        .map(|((w, &pl), al)| w * al[k] * f.reference[pl][c]).sum::<f64>() + s.d[k][c];
                    prop_assert!((j.d[k][c] - want).abs() < 1e-10, "agent {} order {k}", f.ids[i]);
                }
            }
        }
    }

    /// ½XᵀHX + kᵀX = ½‖p − 2s‖² + ½ζ‖X‖² − 2‖s‖² for the QP as printed, and
    /// ½‖p − s‖² + ½ζ‖X‖² − ½‖s‖² for the centroid objective (docs/math.md).
    #[test]
    fn objective_identity_holds(
        x in proptest::collection::vec(-5.0f64..5.0, 10), s in proptest::array::uniform3(-3.0f64..3.0),
        zeta in 1e-4f64..1.0,
    ) {
        let (_, f) = helix67();
        let h = qp::hessian(&f, zeta);
        let r = qp::r_rows(&f);
        let p: Vec<f64> = r.iter().map(|rc| dot(rc, &x)).collect();
        let quad: f64 = 0.5 * h.iter().zip(&x).map(|(hi, xi)| xi * dot(hi, &x)).sum::<f64>();
        let xx = dot(&x, &x);
        let ss = dot(&s, &s);
        for (obj, c) in [(Objective::Paper, 2.0), (Objective::Centroid, 1.0)] {
            let mut k = vec![0.0; 10];
            qp::linear_term_into(&r, s, obj, &mut k);
            let lhs = quad + dot(&k, &x);
            let d2: f64 = (0..3).map(|i| (p[i] - c * s[i]).powi(2)).sum();
            let rhs = 0.5 * d2 + 0.5 * zeta * xx - 0.5 * c * c * ss;
            prop_assert!((lhs - rhs).abs() <= 1e-10 * (1.0 + lhs.abs()), "{obj:?}: {lhs} vs {rhs}");
        }
    }

    /// The prefilter is a convex combination of its inputs: inputs in a box give outputs in
    /// the box, at every tick, for any bandwidth and period.
    #[test]
    fn prefilter_output_stays_in_the_input_box(
        u in proptest::collection::vec(0.0f64..1.0, 1..400), lo in 0.1f64..3.0, w in 0.01f64..5.0,
        omega in 0.2f64..20.0, period in 0.005f64..0.5,
    ) {
        let pf = Prefilter::new(omega, period);
        let hi = lo + w;
        let map = |x: f64| lo + x * w;
        let mut x = Prefilter::at_rest(map(u[0]));
        for &ui in &u {
            pf.step(&mut x, map(ui));
            prop_assert!(x[0] >= lo - 1e-12 * hi && x[0] <= hi + 1e-12 * hi, "y = {} outside [{lo}, {hi}]", x[0]);
        }
    }
}

/// Clarabel's form: min ½xᵀPx + qᵀx s.t. Ax + s = b, s ∈ {0}⁴ × ℝ₊^m. Checks stationarity
/// Px + q + Aᵀz = 0, primal feasibility Ax + s = b, s ≥ 0 and z ≥ 0 on the inequality rows,
/// complementary slackness zᵢsᵢ = 0, and A_eq X = B_eq (α_core = 0, s pinned).
fn assert_kkt(f: &Formation, zeta: f64, qp: &AlphaQp, s_t: [f64; 3], what: &str) {
    let n_pl = f.n_pl();
    let n = n_pl + 3;
    let h = qp::hessian(f, zeta);
    let (q, b) = qp.q_b();
    let (x, z, sl) = (qp.x(), qp.z(), qp.slacks());
    // Constraint rows of A over X.
    let mut a: Vec<Vec<f64>> = Vec::new();
    for e in 0..4 {
        let mut r = vec![0.0; n];
        r[n_pl - 1 + e] = 1.0;
        a.push(r);
    }
    for (c, _) in qp.rows() {
        let mut r = vec![0.0; n];
        r[..n_pl].copy_from_slice(c);
        a.push(r);
    }
    let scale = 1.0 + q.iter().map(|v| v.abs()).fold(0.0, f64::max);
    for i in 0..n {
        let stat = dot(&h[i], x) + q[i] + a.iter().zip(z).map(|(r, zr)| r[i] * zr).sum::<f64>();
        assert!(stat.abs() < 1e-6 * scale, "{what}: stationarity row {i}: {stat}");
    }
    for (r, row) in a.iter().enumerate() {
        let res = dot(row, x) + sl[r] - b[r];
        assert!(res.abs() < 1e-7, "{what}: primal residual row {r}: {res}");
        if r >= 4 {
            assert!(sl[r] >= -1e-9 && z[r] >= -1e-9, "{what}: row {r}: s = {}, z = {}", sl[r], z[r]);
            assert!((sl[r] * z[r]).abs() < 1e-6, "{what}: complementarity row {r}: s z = {}", sl[r] * z[r]);
            assert!(dot(row, x) <= b[r] + 1e-7, "{what}: row {r} violated");
        }
    }
    assert!(x[n_pl - 1].abs() < 1e-7, "{what}: α_core = {}", x[n_pl - 1]);
    for c in 0..3 {
        assert!((x[n_pl + c] - s_t[c]).abs() < 1e-7, "{what}: s_{c} not pinned: {} vs {}", x[n_pl + c], s_t[c]);
    }
}

#[test]
fn qp_solution_satisfies_kkt() {
    let (sc, f) = helix67();
    for obj in [Objective::Paper, Objective::Centroid] {
        for mode in [ConstraintMode::Paper, ConstraintMode::Certified] {
            let b = AlphaBounds::with_mode(&sc, &f, mode).expect("bounds");
            let mut qp = AlphaQp::new(&f, sc.planner.zeta, obj, &b).expect("qp");
            // Certified rows parallel to the box rows merge into them: 12 rows either way.
            assert_eq!(qp.m_ineq(), 12, "{mode:?}");
            let mut alpha = vec![0.0; f.n_pl()];
            for &t in &[0.0, 12.5, 100.0, 333.3, 646.4, 999.9] {
                let s = sc.trajectory.jet(t).pos();
                qp.solve(s, &mut alpha).expect("solves");
                assert_kkt(&f, sc.planner.zeta, &qp, s, &format!("{obj:?}/{mode:?} t = {t}"));
                assert!(b.contains(&alpha, 1e-8), "{obj:?}/{mode:?} t = {t}: α = {alpha:?} violates the rows");
            }
        }
    }
}

/// An independent check of optimality: no point of the (convex) feasible set sampled around
/// the solution has a smaller objective.
#[test]
fn qp_solution_is_not_beaten_by_feasible_samples() {
    let (sc, f) = helix67();
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    let mut qp = AlphaQp::new(&f, sc.planner.zeta, Objective::Paper, &b).expect("qp");
    let h = qp::hessian(&f, sc.planner.zeta);
    let s = sc.trajectory.jet(250.0).pos();
    let mut alpha = vec![0.0; 7];
    qp.solve(s, &mut alpha).expect("solves");
    let obj = |a: &[f64]| {
        let mut x = a.to_vec();
        x.extend_from_slice(&s);
        let (q, _) = qp.q_b();
        0.5 * h.iter().zip(&x).map(|(hi, xi)| xi * dot(hi, &x)).sum::<f64>() + dot(q, &x)
    };
    let best = obj(&alpha);
    let mut seed = 12345u64;
    for _ in 0..5000 {
        let mut cand = alpha.clone();
        for c in cand.iter_mut().take(6) {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let u = (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            *c = (*c + 0.5 * u).clamp(b.alpha_min, b.alpha_max);
        }
        assert!(obj(&cand) >= best - 1e-8, "{cand:?} beats the QP solution {alpha:?}");
    }
}

#[test]
fn infeasible_qp_is_a_typed_error() {
    let (sc, f) = helix67();
    let mut b = AlphaBounds::new(&sc, &f).expect("bounds");
    // α_1 ≥ 3 and α_1 ≤ 2: empty.
    let mut c = vec![0.0; 7];
    c[0] = -1.0;
    b.rows.push(AlphaRow {
        coeffs: c.clone(),
        rhs: -3.0,
        kind: RowKind::BoxLower,
        triangle: None,
        leader: Some(0),
        pair: None,
    });
    c[0] = 1.0;
    b.rows.push(AlphaRow { coeffs: c, rhs: 2.0, kind: RowKind::BoxUpper, triangle: None, leader: Some(0), pair: None });
    let mut qp = AlphaQp::new(&f, sc.planner.zeta, Objective::Paper, &b).expect("sets up");
    let mut alpha = vec![f64::NAN; 7];
    match qp.solve([0.0, 0.0, 0.6], &mut alpha) {
        Err(QpError::Infeasible { .. }) => {}
        other => panic!("expected Infeasible, got {other:?}"),
    }
    assert!(alpha.iter().all(|a| a.is_nan()), "a failed solve must not write α");
    assert!(qp::feasible_point(&f, &b).is_err());

    // Through the planner: a typed error naming the tick, and the tick can be retried.
    let mut p = Planner::with_bounds(&sc, &f, b).expect("planner");
    for _ in 0..2 {
        match p.tick(0) {
            Err(PlanError::Qp { k: 0, t, error: QpError::Infeasible { .. } }) => assert_eq!(t, 0.0),
            other => panic!("expected PlanError::Qp(Infeasible), got {:?}", other.map(|t| t.k)),
        }
    }
    let e = p
        .tick(0)
        .err()
        .map(|e| format!("{e}: {}", std::error::Error::source(&e).map(|s| s.to_string()).unwrap_or_default()));
    assert_eq!(e.as_deref(), Some("planner tick 0 (t = 0 s) failed: the QP is infeasible (clarabel status PrimalInfeasible): the α constraints are empty"));
}

#[test]
fn empty_alpha_box_is_a_plan_error_not_a_panic() {
    let (mut sc, f) = helix67();
    sc.safety.alpha_min = Some(6.0); // never validated: Planner::new must still refuse
    match Planner::new(&sc, &f) {
        Err(PlanError::Bounds(msg)) => assert!(msg.contains("greater than α_max"), "{msg}"),
        other => panic!("expected PlanError::Bounds, got {:?}", other.map(|_| ())),
    }
}

#[test]
fn ticks_out_of_order_are_refused() {
    let (sc, f) = helix67();
    let mut p = Planner::new(&sc, &f).expect("planner");
    p.tick(0).expect("tick 0");
    p.tick(1).expect("tick 1");
    assert_eq!(p.tick(3).err(), Some(PlanError::OutOfOrder { expected: 2, got: 3 }));
    p.tick(2).expect("tick 2 still due");
}

fn run(sc: &Scenario, f: &Formation, ticks: u64) -> Vec<(Vec<f64>, Vec<Jet1>)> {
    let mut p = Planner::new(sc, f).expect("planner");
    (0..ticks)
        .map(|k| {
            let t = p.tick(k).expect("tick");
            assert_eq!(t.k, k);
            assert_eq!(t.t, k as f64 / sc.planner.rate_hz);
            (t.alpha_qp.clone(), t.alpha.clone())
        })
        .collect()
}

#[test]
fn planner_is_deterministic() {
    let (sc, f) = helix67();
    let a = run(&sc, &f, 500);
    let b = run(&sc, &f, 500);
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        let bits = |v: &(Vec<f64>, Vec<Jet1>)| -> Vec<u64> {
            v.0.iter().chain(v.1.iter().flatten()).map(|x| x.to_bits()).collect()
        };
        assert_eq!(bits(x), bits(y), "tick {k} differs");
    }
}

#[test]
fn first_tick_starts_at_rest_on_the_qp_solution_and_core_is_zero() {
    let (sc, f) = helix67();
    let mut p = Planner::new(&sc, &f).expect("planner");
    let t = p.tick(0).expect("tick");
    for (l, (j, &u)) in t.alpha.iter().zip(&t.alpha_qp).enumerate() {
        assert_eq!(j, &[u, 0.0, 0.0, 0.0, 0.0], "leader {l}");
    }
    assert_eq!(t.alpha[6], [0.0; 5]);
    assert_eq!(t.alpha_qp[6], 0.0);
    assert_eq!(t.s, sc.trajectory.jet(0.0));
    // The paper's QP pushes p toward 2s: at t = 0, s = (0, 0, 0.6) and p_z ≈ 1.2.
    let p_nom = f.nominal(&t.alpha_qp, t.s.pos());
    assert!((p_nom[2] - 1.2).abs() < 0.05, "p = {p_nom:?}");
}

#[test]
fn centroid_objective_gives_a_constant_alpha() {
    let (mut sc, f) = helix67();
    sc.planner.objective = Objective::Centroid;
    let r = run(&sc, &f, 3000);
    for (k, (a, _)) in r.iter().enumerate() {
        for (l, (x, y)) in a.iter().zip(&r[0].0).enumerate() {
            assert!((x - y).abs() < 1e-6, "tick {k} leader {l}: {x} vs {y}");
        }
    }
}

#[test]
fn paper_objective_alpha_varies_in_time() {
    let (sc, f) = helix67();
    let r = run(&sc, &f, 3000);
    let spread = (0..6)
        .map(|l| {
            let v: Vec<f64> = r.iter().map(|x| x.0[l]).collect();
            v.iter().copied().fold(f64::MIN, f64::max) - v.iter().copied().fold(f64::MAX, f64::min)
        })
        .fold(0.0, f64::max);
    assert!(spread > 1.0, "α should swing over the helix, spread {spread}");
}

#[test]
fn certified_run_keeps_every_smoothed_alpha_provably_safe() {
    let (mut sc, f) = helix67();
    sc.planner.constraints = ConstraintMode::Certified;
    let mut p = Planner::new(&sc, &f).expect("planner");
    let b = p.bounds().clone();
    let mut sig = vec![0.0; f.triangles.len()];
    let mut a0 = vec![0.0; f.n_pl()];
    for k in 0..sc.ticks() {
        let t = p.tick(k).expect("tick");
        for (a, j) in a0.iter_mut().zip(&t.alpha) {
            *a = j[0];
        }
        assert!(b.max_violation(&a0) < 1e-8, "tick {k}: smoothed α {a0:?} leaves the certified set");
        safety::triangle_sigmas_into(&f, &a0, &mut sig);
        for (j, (&s, &l)) in sig.iter().zip(&b.lambda).enumerate() {
            assert!(s >= l * (1.0 - SIGMA_RTOL), "tick {k} triangle {}: σ_min {s} < λ {l}", j + 1);
        }
    }
}

#[test]
fn paper_run_violates_the_paper_bound() {
    let (sc, f) = helix67();
    let mut p = Planner::new(&sc, &f).expect("planner");
    let b = p.bounds().clone();
    let mut violating = 0;
    for k in 0..2000 {
        let t = p.tick(k).expect("tick");
        let a0: Vec<f64> = t.alpha.iter().map(|j| j[0]).collect();
        let sig = safety::triangle_sigmas(&f, &a0);
        if sig.iter().zip(&b.lambda).any(|(s, l)| *s < l * (1.0 - SIGMA_RTOL)) {
            violating += 1;
        }
    }
    assert!(violating > 1000, "only {violating} of 2000 ticks violate σ_min ≥ λ");
}

// ---------------------------------------------------------------- prefilter

#[test]
fn prefilter_rest_is_a_fixed_point_and_dc_gain_is_one() {
    let pf = Prefilter::new(2.0, 0.1);
    let mut x = Prefilter::at_rest(1.7);
    pf.step(&mut x, 1.7);
    for (i, v) in x.iter().enumerate() {
        let want = if i == 0 { 1.7 } else { 0.0 };
        assert!((v - want).abs() < 1e-14, "order {i}: {v}");
    }
}

/// Step response of ω⁵/(s+ω)⁵ from rest: y(t) = 1 − e^{−ωt} Σ_{i<5} (ωt)^i / i!, and
/// ẏ(t) = ω (ωt)⁴ e^{−ωt} / 4! (the impulse response): the ZOH discretisation is exact.
#[test]
fn prefilter_matches_the_analytic_step_response() {
    let (omega, period) = (2.0, 0.1);
    let pf = Prefilter::new(omega, period);
    let mut x = Prefilter::at_rest(0.0);
    for k in 1..=60 {
        pf.step(&mut x, 1.0);
        let wt = omega * k as f64 * period;
        let mut sum = 0.0;
        let mut term = 1.0;
        for i in 0..5 {
            if i > 0 {
                term *= wt / i as f64;
            }
            sum += term;
        }
        let y = 1.0 - (-wt).exp() * sum;
        let yd = omega * wt.powi(4) * (-wt).exp() / 24.0;
        assert!((x[0] - y).abs() < 1e-12, "tick {k}: y {} vs {y}", x[0]);
        assert!((x[1] - yd).abs() < 1e-12, "tick {k}: ẏ {} vs {yd}", x[1]);
    }
}

/// Derivatives 0…4 are continuous across a tick while the input jumps; only y⁽⁵⁾ jumps, by
/// ω⁵ Δu. And within a tick every jet entry is the derivative of the previous one.
#[test]
fn prefilter_derivatives_are_continuous_across_ticks() {
    let (omega, period) = (2.0, 0.1);
    let pf = Prefilter::new(omega, period);
    let us = [1.0, 3.0, 0.7, 0.7, 4.2, 1.1];
    let mut x = Prefilter::at_rest(us[0]);
    for w in us.windows(2) {
        let (u0, u1) = (w[0], w[1]);
        let eps = 1e-6;
        let before = pf.advance(&x, u0, period - eps);
        let mut next = x;
        pf.step(&mut next, u0);
        let after = pf.advance(&next, u1, eps);
        for i in 0..5 {
            let scale = 1.0 + omega.powi(i as i32 + 1) * 5.0;
            assert!((after[i] - before[i]).abs() < 4.0 * eps * scale, "order {i} jumps: {} → {}", before[i], after[i]);
            // Sub-stepping reaches the same state as one step (exact discretisation).
            let sub = (0..10).fold(x, |s, _| pf.advance(&s, u0, period / 10.0));
            assert!((sub[i] - next[i]).abs() < 1e-12 * scale, "order {i}: sub-stepped {} vs {}", sub[i], next[i]);
        }
        let jump = pf.fifth_derivative(&next, u1) - pf.fifth_derivative(&next, u0);
        assert!((jump - omega.powi(5) * (u1 - u0)).abs() < 1e-9);
        // Jet entries are derivatives: central differences inside the tick.
        let h = 1e-4;
        let (m, p) = (pf.advance(&x, u0, 0.05 - h), pf.advance(&x, u0, 0.05 + h));
        let c = pf.advance(&x, u0, 0.05);
        for i in 0..4 {
            let fd = (p[i] - m[i]) / (2.0 * h);
            assert!((fd - c[i + 1]).abs() < 1e-5 * (1.0 + c[i + 1].abs()), "order {i}: fd {fd} vs {}", c[i + 1]);
        }
        x = next;
    }
}

#[test]
fn planner_jets_are_continuous_between_ticks() {
    // The jets reported at consecutive ticks agree with the filter's own exact evolution:
    // x(t_{k+1}) = advance(x(t_k), u_k, T), so a vehicle that follows the exact filter
    // between ticks sees no jump in α…α⁽⁴⁾.
    let (sc, f) = helix67();
    let mut p = Planner::new(&sc, &f).expect("planner");
    let period = sc.planner_period();
    let mut prev = p.tick(0).expect("tick").clone();
    for k in 1..300 {
        let t = p.tick(k).expect("tick").clone();
        for l in 0..6 {
            let pred = p.prefilter().advance(&prev.alpha[l], prev.alpha_qp[l], period);
            for i in 0..5 {
                assert!(
                    (pred[i] - t.alpha[l][i]).abs() < 1e-12 * (1.0 + pred[i].abs()),
                    "tick {k} leader {l} order {i}: {} vs {}",
                    pred[i],
                    t.alpha[l][i]
                );
            }
        }
        prev = t;
    }
}

/// Issue 11 §3: over the whole helix67 run, both objectives, paper and certified rows, every
/// QP output the planner flies satisfies its rows within 1e-9, the status counts cover every
/// tick, and (certified) no pair of desired positions comes below 2(δ+ε).
#[test]
fn strict_planner_flies_only_verified_alpha() {
    use mlcd_common::planner::{TickOutcome, VERIFY_TOL};
    use mlcd_common::scenario::ConstraintMode;
    for obj in [Objective::Paper, Objective::Centroid] {
        for mode in [ConstraintMode::Paper, ConstraintMode::Certified] {
            let (mut sc, f) = helix67();
            sc.planner.objective = obj;
            sc.planner.constraints = mode;
            let b = AlphaBounds::new(&sc, &f).expect("bounds");
            let mut p = Planner::new(&sc, &f).expect("planner");
            let r = 2.0 * (sc.safety.delta + sc.safety.epsilon);
            let mut pos = vec![[0.0; 3]; f.len()];
            for k in 0..sc.ticks() {
                let t = p.tick(k).expect("tick");
                assert!(b.max_violation(&t.alpha_qp) <= VERIFY_TOL, "{obj:?}/{mode:?} tick {k}: {:?}", t.alpha_qp);
                if mode == ConstraintMode::Certified {
                    for (i, w) in f.bary.iter().enumerate() {
                        pos[i] = [0.0; 3];
                        for (l, &wl) in w.iter().enumerate() {
                            let a = f.reference[f.primary[l]];
                            for c in 0..3 {
                                pos[i][c] += wl * t.alpha[l][0] * a[c];
                            }
                        }
                    }
                    let (d, _, _) = mlcd_common::safety::min_distance(&pos);
                    assert!(d >= r * (1.0 - 1e-9), "{obj:?} certified tick {k}: {d}");
                }
                assert_ne!(p.last_outcome(), TickOutcome::Fallback, "{obj:?}/{mode:?} tick {k}");
            }
            let s = p.solver_stats();
            assert_eq!(s.solver_status.values().sum::<u64>(), sc.ticks(), "{s:?}");
            assert_eq!(s.unverified_ticks, 0);
            assert_eq!(s.fallback_ticks, 0, "{s:?}");
        }
    }
}
