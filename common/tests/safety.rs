//! Safety: the closed-form σ_min against SVD, the certified constraints against SVD on the
//! real geometry, the exact worst case over a box, the certificate of helix67 and the
//! bound-feasibility messages of `load::load`.

use mlcd_common::certificate::Certificate;
use mlcd_common::formation::Formation;
use mlcd_common::load;
use mlcd_common::safety::{
    self, sigma_min_closed_form, sigma_min_svd, worst_sigma_box, AlphaBounds, RowKind, SafetyRule,
};
use mlcd_common::scenario::{ConstraintMode, Scenario, ScenarioError, HELIX67_TOML};
use proptest::prelude::*;

/// helix67 with `edit` applied to its text, parsed, validated, its formation built and its
/// bounds checked (what `load::load` does).
fn helix_with(edit: impl Fn(String) -> String) -> Result<(Scenario, Formation), ScenarioError> {
    let sc = Scenario::from_toml(&edit(HELIX67_TOML.to_string()), "edited.toml")?;
    load::validate(&sc)?;
    let f = Formation::new(&sc)?;
    load::check_bounds(&sc, &f)?;
    Ok((sc, f))
}

/// Three boundary leaders 120° apart, interior agents at the cell centroids: wide cells where
/// the Weyl rows keep more of the α box than the box rule.
const TRI3: &str = r#"
[scenario]
name = "tri3"
duration = 10.0
[safety]
delta = 0.1
epsilon = 0.3
a_max = 100.0
alpha_min = 0.1
alpha_max = 5.0
[planner]
constraints = "certified"
[[agents]]
id = 1
layer = 1
reference = [10.0, 0.0, 0.0]
[[agents]]
id = 2
layer = 1
reference = [-5.0, 8.660254037844386, 0.0]
[[agents]]
id = 3
layer = 1
reference = [-5.0, -8.660254037844386, 0.0]
[[agents]]
id = 4
layer = 1
core = true
reference = [0.0, 0.0, 0.0]
[[agents]]
id = 5
layer = 2
leaders = [4, 1, 2]
weights = [0.3333333333333333, 0.3333333333333333, 0.3333333333333334]
[[agents]]
id = 6
layer = 2
leaders = [4, 2, 3]
weights = [0.3333333333333333, 0.3333333333333333, 0.3333333333333334]
[[agents]]
id = 7
layer = 2
leaders = [4, 3, 1]
weights = [0.3333333333333333, 0.3333333333333333, 0.3333333333333334]
"#;

fn tri3() -> (Scenario, Formation) {
    let sc = Scenario::from_toml(TRI3, "tri3.toml").expect("parses");
    sc.validate().expect("valid");
    let f = Formation::new(&sc).expect("formation");
    load::check_bounds(&sc, &f).expect("bounds feasible");
    (sc, f)
}

fn unit(theta: f64) -> [f64; 3] {
    [theta.cos(), theta.sin(), 0.0]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    /// The closed form of docs/math.md equals the SVD of Q_j built from the real geometry
    /// (Q a_l0 = α_l a_l0, Q a_m0 = α_m a_m0, Q n = ᾱ n), for any norms of a_l0, a_m0 and any
    /// tilt of the cell's plane.
    #[test]
    fn sigma_min_closed_form_equals_svd(
        al in 0.05f64..20.0, am in 0.05f64..20.0,
        theta in 0.1f64..3.0, nl in 0.5f64..30.0, nm in 0.5f64..30.0,
        tilt in -1.0f64..1.0, phase in 0.0f64..std::f64::consts::TAU,
    ) {
        let rot = |v: [f64; 3]| {
            // Rotate about x by `tilt` so the plane is not horizontal.
            let (s, c) = tilt.sin_cos();
            [v[0], c * v[1] - s * v[2], s * v[1] + c * v[2]]
        };
        let ul = unit(phase);
        let um = unit(phase + theta);
        let a_l0 = rot([nl * ul[0], nl * ul[1], 0.0]);
        let a_m0 = rot([nm * um[0], nm * um[1], 0.0]);
        let kappa = 1.0 / (theta / 2.0).tan();
        let cf = sigma_min_closed_form(al, am, kappa);
        let svd = sigma_min_svd(al, am, a_l0, a_m0);
        prop_assert!((cf - svd).abs() <= 1e-9 * al.max(am), "closed form {cf}, svd {svd}");
    }

    /// Issue 11 §4: near α_l ≈ α_m in a right-angled cell the closed form agrees with the SVD
    /// to 1e-12 relative (the textbook `F − √(F² − 4α_l²α_m²)` loses ≈ 1e-8 there). In such a
    /// cell `Q` is symmetric with eigenvalues α_l, α_m, ᾱ, so σ_min = min(α_l, α_m) exactly.
    #[test]
    fn sigma_min_closed_form_is_cancellation_free_in_right_angled_cells(
        al in 0.05f64..20.0, rel in -1e-5f64..1e-5, nl in 0.5f64..30.0, nm in 0.5f64..30.0,
        tilt in -1.0f64..1.0, phase in 0.0f64..std::f64::consts::TAU,
    ) {
        let am = al * (1.0 + rel);
        let (s, c) = tilt.sin_cos();
        let rot = |v: [f64; 3]| [v[0], c * v[1] - s * v[2], s * v[1] + c * v[2]];
        let (ul, um) = (unit(phase), unit(phase + std::f64::consts::FRAC_PI_2));
        let a_l0 = rot([nl * ul[0], nl * ul[1], 0.0]);
        let a_m0 = rot([nm * um[0], nm * um[1], 0.0]);
        let kappa = 1.0 / std::f64::consts::FRAC_PI_4.tan();
        let cf = sigma_min_closed_form(al, am, kappa);
        let svd = sigma_min_svd(al, am, a_l0, a_m0);
        let exact = al.min(am);
        prop_assert!((cf - exact).abs() <= 1e-12 * exact, "closed form {cf}, exact {exact}");
        prop_assert!((cf - svd).abs() <= 1e-12 * svd, "closed form {cf}, svd {svd}");
    }

    /// σ_min over a box is smallest at a corner: no point of a dense grid is below the
    /// corner minimum.
    #[test]
    fn worst_sigma_over_a_box_is_at_a_corner(
        a0 in 0.05f64..5.0, da in 0.0f64..10.0, b0 in 0.05f64..5.0, db in 0.0f64..10.0, theta in 0.1f64..3.0,
    ) {
        let kappa = 1.0 / (theta / 2.0).tan();
        let (a, b) = ([a0, a0 + da], [b0, b0 + db]);
        let (w, at) = worst_sigma_box(a, b, kappa);
        prop_assert!((sigma_min_closed_form(at[0], at[1], kappa) - w).abs() < 1e-15);
        const N: usize = 48;
        for i in 0..=N {
            for j in 0..=N {
                let x = a[0] + (a[1] - a[0]) * i as f64 / N as f64;
                let y = b[0] + (b[1] - b[0]) * j as f64 / N as f64;
                let s = sigma_min_closed_form(x, y, kappa);
                prop_assert!(s >= w - 1e-12 * w.max(1.0), "grid ({x}, {y}) gives {s} < corner minimum {w}");
            }
        }
    }

    /// Box rule: σ_min ≥ min(α_l, α_m)·sin θ. Weyl: σ_min ≥ ᾱ − k|h| with k = max(κ, 1/κ),
    /// for acute and obtuse cells alike.
    #[test]
    fn both_linear_lower_bounds_hold(al in 0.01f64..20.0, am in 0.01f64..20.0, theta in 0.05f64..3.1) {
        let kappa = 1.0 / (theta / 2.0).tan();
        let s = sigma_min_closed_form(al, am, kappa);
        let tol = 1e-12 * al.max(am);
        prop_assert!(s >= al.min(am) * theta.sin() - tol);
        let k = safety::weyl_constant(kappa);
        prop_assert!(s >= 0.5 * (al + am) - k * 0.5 * (am - al).abs() - tol);
    }
}

/// Samples α uniformly in the per-leader intervals of `b`, keeps those in the certified set,
/// plus points on the Weyl lines, and checks σ_min by SVD on the real geometry.
fn check_certified_by_svd(f: &Formation, b: &AlphaBounds, seed: u64, samples: usize) -> usize {
    let mut rng = seed;
    let mut next = move || {
        // xorshift64*: deterministic, no dependency.
        rng ^= rng >> 12;
        rng ^= rng << 25;
        rng ^= rng >> 27;
        (rng.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    let n_pl = f.n_pl();
    let mut accepted = 0;
    let mut alpha = vec![0.0; n_pl];
    let check = |alpha: &[f64], accepted: &mut usize| {
        if !b.contains(alpha, 0.0) {
            return;
        }
        *accepted += 1;
        for (j, t) in f.triangles.iter().enumerate() {
            let s = sigma_min_svd(alpha[t.l], alpha[t.m], f.reference[f.primary[t.l]], f.reference[f.primary[t.m]]);
            assert!(s >= b.lambda[j] * (1.0 - 1e-9), "α = {alpha:?}: triangle {} σ_min {s} < λ {}", j + 1, b.lambda[j]);
        }
    };
    for _ in 0..samples {
        for (a, (lo, hi)) in alpha.iter_mut().zip(b.lower.iter().zip(&b.upper)).take(n_pl - 1) {
            // Bias toward the lower bound where the constraints bind.
            let u = next().powi(3);
            *a = lo + u * (hi - lo);
        }
        alpha[n_pl - 1] = 0.0;
        check(&alpha, &mut accepted);
        // Move one Weyl row to equality, keeping the other coordinates.
        for (j, t) in f.triangles.iter().enumerate() {
            if b.rules[j] == Some(SafetyRule::Weyl) {
                let k = safety::weyl_constant(t.kappa);
                let mut a2 = alpha.clone();
                a2[t.l] = (2.0 * b.lambda[j] - (1.0 - k) * a2[t.m]) / (1.0 + k) + 1e-12;
                check(&a2, &mut accepted);
                let mut a3 = alpha.clone();
                a3[t.m] = (2.0 * b.lambda[j] - (1.0 - k) * a3[t.l]) / (1.0 + k) + 1e-12;
                check(&a3, &mut accepted);
            }
        }
    }
    accepted
}

#[test]
fn certified_constraints_guarantee_sigma_min_on_helix67() {
    let (mut sc, f) = load::load(None).expect("loads");
    sc.planner.constraints = ConstraintMode::Certified;
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    assert!(b.rules.iter().all(|r| r.is_some()));
    let n = check_certified_by_svd(&f, &b, 0x9E37_79B9_7F4A_7C15, 20_000);
    assert!(n > 10_000, "only {n} samples landed in the certified set");
    // The corners of the certified box, where the bound is tightest.
    for t in &f.triangles {
        let mut alpha = b.lower.clone();
        alpha[t.m] = b.upper[t.m];
        assert!(b.contains(&alpha, 1e-12));
    }
}

#[test]
fn certified_constraints_guarantee_sigma_min_with_weyl_rows() {
    // A narrow box [0.6, 1.2]: in the 45° cells the Weyl wedge keeps more of it than the box
    // rule (α ≥ 0.832); in the 90° cells the box rule costs nothing.
    let (sc, f) = helix_with(|t| {
        t.replace("alpha_max = 5.0", "alpha_max = 1.2")
            .replace("constraints = \"paper\"", "constraints = \"certified\"")
    })
    .expect("loads");
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    use SafetyRule::{BoxRule, Weyl};
    assert_eq!(b.rules, vec![Some(Weyl), Some(BoxRule), Some(Weyl), Some(Weyl), Some(BoxRule), Some(Weyl)]);
    assert_eq!(b.rows.iter().filter(|r| r.kind == RowKind::Weyl).count(), 8);
    let n = check_certified_by_svd(&f, &b, 7, 20_000);
    assert!(n > 2_000, "only {n} samples landed in the certified set");
    assert!(Certificate::new(&sc, &f).expect("cert").provably_safe);
}

#[test]
fn certified_constraints_guarantee_sigma_min_in_obtuse_cells() {
    // θ = 120°: κ = cot 60° < 1, the Weyl constant is 1/κ.
    let (sc, f) = tri3();
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    assert!(f.triangles.iter().all(|t| t.kappa < 1.0));
    let n = check_certified_by_svd(&f, &b, 7, 20_000);
    assert!(n > 5_000, "only {n} samples landed in the certified set");
    // The paper box alone is not safe there: α_min = 0.1 < λ.
    let mut paper = sc.clone();
    paper.planner.constraints = ConstraintMode::Paper;
    assert!(!Certificate::new(&paper, &f).expect("cert").provably_safe);
    assert!(Certificate::new(&sc, &f).expect("cert").provably_safe);
}

#[test]
fn helix67_paper_box_is_not_provably_safe_but_certified_is() {
    let (mut sc, f) = load::load(None).expect("loads");
    let c = Certificate::new(&sc, &f).expect("certificate");
    assert_eq!(c.mode, ConstraintMode::Paper);
    assert!(!c.provably_safe);
    // Triangles (core, 1, 2) etc. have θ ≈ 45.5°, κ ≈ 2.385: the corner (0.6, 5.0) gives 0.453.
    let bad: Vec<usize> = c.triangles.iter().filter(|t| !t.box_safe).map(|t| t.triangle).collect();
    assert_eq!(bad, vec![1, 3, 4, 6]);
    let t1 = &c.triangles[0];
    assert!((t1.kappa - 2.385).abs() < 1e-3);
    assert!((t1.box_worst_sigma - 0.453).abs() < 1e-3);
    assert_eq!(t1.box_worst_at, [0.6, 5.0]);
    assert!(
        c.reasons[0].starts_with("triangle 1: α_1 = 0.6, α_2 = 5 gives σ_min = 0.453 < λ = 0.593"),
        "{}",
        c.reasons[0]
    );
    assert!(c.containment.iter().all(|l| l.box_contained));

    sc.planner.constraints = ConstraintMode::Certified;
    let c = Certificate::new(&sc, &f).expect("certificate");
    assert!(c.provably_safe, "{:?}", c.reasons);
    for t in &c.triangles {
        let w = t.certified_worst_sigma.expect("certified worst case");
        assert!(w >= t.lambda, "triangle {}: {w} < {}", t.triangle, t.lambda);
    }
}

#[test]
fn default_bounds_follow_eqs_30_and_31() {
    let (sc, f) = helix_with(|t| t.replace("alpha_min = 0.6\n", "").replace("alpha_max = 5.0\n", "")).expect("loads");
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    let lam = safety::lambdas(&sc, &f);
    assert_eq!(b.alpha_min, lam.iter().copied().fold(0.0, f64::max));
    assert!((b.alpha_min - 0.8 / 1.3399834161494526).abs() < 1e-12);
    assert!((b.alpha_max - (100.93 - 0.8) / 401f64.sqrt()).abs() < 1e-12);
    assert_eq!(b.alpha_min_source, "eq. 30");
    assert_eq!(b.alpha_max_source, "eq. 31");
}

#[test]
fn alpha_min_above_the_derived_alpha_max_is_rejected() {
    let err = helix_with(|t| t.replace("alpha_min = 0.6", "alpha_min = 6.0").replace("alpha_max = 5.0\n", ""))
        .expect_err("must be rejected");
    let msg = err.to_string();
    assert!(msg.contains("edited.toml"), "{msg}");
    assert!(msg.contains("α_min = 6.0000 (safety.alpha_min) is greater than α_max = 5.0003 (eq. 31)"), "{msg}");
}

#[test]
fn infeasible_certified_bounds_name_the_binding_triangle() {
    // Containment: α_1 ≤ (10.81 − 0.8)/√401 = 0.4999, below λ = 0.593 of triangle 1, so
    // neither the box rule (α ≥ 0.832) nor the Weyl rows (ᾱ − κ|h| ≤ min α for κ > 1) can hold.
    let err = helix_with(|t| {
        t.replace("alpha_min = 0.6", "alpha_min = 0.3")
            .replace("a_max = 100.93", "a_max = 10.81")
            .replace("constraints = \"paper\"", "constraints = \"certified\"")
    })
    .expect_err("must be rejected");
    let msg = err.to_string();
    assert!(msg.contains("triangle 1 (core 7, leaders 1, 2) needs α ≥ 0.8320 by the box rule"), "{msg}");
    assert!(msg.contains("containment allows α_1 ≤ 0.4999"), "{msg}");

    // The same numbers in paper mode only use the box, which is feasible.
    assert!(helix_with(|t| t
        .replace("alpha_min = 0.6", "alpha_min = 0.3")
        .replace("alpha_max = 5.0", "alpha_max = 0.45"))
    .is_ok());
}

#[test]
fn containment_below_alpha_min_is_rejected_in_certified_mode() {
    let err = helix_with(|t| {
        t.replace("a_max = 100.93", "a_max = 10.81").replace("constraints = \"paper\"", "constraints = \"certified\"")
    })
    .expect_err("must be rejected");
    let msg = err.to_string();
    assert!(msg.contains("containment allows α_1 ≤ 0.4999"), "{msg}");
    assert!(msg.contains("α_min = 0.6000"), "{msg}");
}

#[test]
fn paper_box_beyond_containment_is_reported_by_the_certificate() {
    // α_max = 6 puts leader 1 at 6·√401 = 120 m from s, beyond a_max − 0.8.
    let (sc, f) = helix_with(|t| t.replace("alpha_max = 5.0", "alpha_max = 6.0")).expect("loads");
    let c = Certificate::new(&sc, &f).expect("certificate");
    assert!(!c.provably_safe);
    assert!(!c.containment[0].box_contained);
    assert!(c.containment[1].box_contained);
    assert!(c.reasons.iter().any(|r| r.starts_with("leader 1: α_max = 6")), "{:?}", c.reasons);
}

#[test]
fn triangle_sigmas_match_the_svd_of_each_cell() {
    let (_, f) = load::load(None).expect("loads");
    let alpha = [0.7, 4.2, 1.1, 0.9, 2.5, 3.3, 0.0];
    let s = safety::triangle_sigmas(&f, &alpha);
    for (j, t) in f.triangles.iter().enumerate() {
        let svd = sigma_min_svd(alpha[t.l], alpha[t.m], f.reference[f.primary[t.l]], f.reference[f.primary[t.m]]);
        assert!((s[j] - svd).abs() < 1e-10, "triangle {}: {} vs {svd}", j + 1, s[j]);
    }
}

#[test]
fn min_distance_of_the_reference_formation_is_the_smallest_p_min() {
    let (_, f) = load::load(None).expect("loads");
    let (d, i, j) = safety::min_distance(&f.reference);
    let p_min = f.triangles.iter().map(|t| t.p_min).fold(f64::INFINITY, f64::min);
    assert!(d <= p_min + 1e-12);
    assert!((safety::min_distance(&[f.reference[i], f.reference[j]]).0 - d).abs() < 1e-15);
    // Brute force over all pairs.
    let mut best = f64::INFINITY;
    for a in 0..f.len() {
        for b in a + 1..f.len() {
            best = best.min(mlcd_common::formation::dist(f.reference[a], f.reference[b]));
        }
    }
    assert_eq!(d, best);
}

#[test]
fn a_degenerate_box_is_certified_when_its_point_is_safe() {
    // α_min = α_max = 1.0 ≥ λ/sin θ = 0.832: a single point, safe by the box rule.
    let (sc, f) = helix_with(|t| {
        t.replace("alpha_min = 0.6", "alpha_min = 1.0")
            .replace("alpha_max = 5.0", "alpha_max = 1.0")
            .replace("constraints = \"paper\"", "constraints = \"certified\"")
    })
    .expect("a single safe point is a valid α set");
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    assert!(b.rules.iter().all(|r| *r == Some(SafetyRule::BoxRule)));
    assert!(Certificate::new(&sc, &f).expect("cert").provably_safe);
    // α = 0.7 for everyone: the box rule fails (0.7 < 0.832) but the Weyl rows hold on the
    // diagonal (0.7 ≥ λ), so the 45° cells fall back to them.
    let (sc, f) = helix_with(|t| {
        t.replace("alpha_min = 0.6", "alpha_min = 0.7")
            .replace("alpha_max = 5.0", "alpha_max = 0.7")
            .replace("constraints = \"paper\"", "constraints = \"certified\"")
    })
    .expect("a single safe point is a valid α set");
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    assert_eq!(b.rules[0], Some(SafetyRule::Weyl));
    assert_eq!(b.rules[1], Some(SafetyRule::BoxRule));
}

/// The textbook form `σ² = (F − √(F² − 4α_l²α_m²))/2` really loses accuracy at α_l ≈ α_m
/// (so the property test above can fail), and [`sigma_min_closed_form`] does not.
#[test]
fn textbook_sigma_form_cancels_where_the_closed_form_does_not() {
    let (al, am, kappa) = (1.0f64, 1.0 + 3e-9, 1.0f64);
    let abar = 0.5 * (al + am);
    let h = 0.5 * (am - al);
    let f = 2.0 * abar * abar + h * h * (kappa * kappa + 1.0 / (kappa * kappa));
    let textbook = (0.5 * (f - (f * f - 4.0 * al * al * am * am).max(0.0).sqrt())).sqrt();
    let exact = al.min(am);
    assert!((textbook - exact).abs() > 1e-10, "textbook {textbook} vs {exact}");
    assert!((sigma_min_closed_form(al, am, kappa) - exact).abs() <= 1e-15);
}
