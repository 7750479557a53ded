//! Every pair, exactly (issue 11): the all-pairs certificate against sampled α, the certified
//! pair rows, and the two-followers-across-an-edge case of the issue.

use mlcd_common::certificate::Certificate;
use mlcd_common::formation::{dist, Formation};
use mlcd_common::load;
use mlcd_common::planner::Planner;
use mlcd_common::safety::{self, pairs, AlphaBounds, RowKind};
use mlcd_common::scenario::{ConstraintMode, Scenario, HELIX67_TOML};
use proptest::prelude::*;

/// xorshift64*: deterministic uniform [0, 1) without a dependency.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn build(text: &str, mode: ConstraintMode) -> (Scenario, Formation) {
    let mut sc = Scenario::from_toml(text, "test.toml").expect("parses");
    sc.planner.constraints = mode;
    load::validate(&sc).expect("valid");
    let f = Formation::new(&sc).expect("formation");
    load::check_bounds(&sc, &f).expect("cells' bounds feasible");
    (sc, f)
}

/// helix67 plus followers `extra`: `(id, [leaders], [weights])`, layer 3.
fn helix_plus(extra: &[(u32, [u32; 3], [f64; 3])]) -> String {
    let mut t = HELIX67_TOML.to_string();
    for (id, l, w) in extra {
        t.push_str(&format!(
            "\n[[agents]]\nid = {id}\nlayer = 3\nleaders = [{}, {}, {}]\nweights = [{}, {}, {}]\n",
            l[0], l[1], l[2], w[0], w[1], w[2]
        ));
    }
    t
}

/// The case: one follower in cell 3 (7, 3, 4) and one in cell 4 (7, 4, 5), 0.70 m
/// apart across their shared edge 7–4 (more than 2ε = 0.6 m, less than 2(δ+ε) = 0.8 m).
fn two_followers() -> String {
    helix_plus(&[(68, [7, 3, 4], [0.465, 0.035, 0.5]), (69, [7, 5, 4], [0.465, 0.035, 0.5])])
}

/// Desired positions (relative to s) of every agent for α.
fn positions(f: &Formation, alpha: &[f64]) -> Vec<[f64; 3]> {
    f.bary
        .iter()
        .map(|w| {
            let mut p = [0.0; 3];
            for (l, &wl) in w.iter().enumerate() {
                let a = f.reference[f.primary[l]];
                for k in 0..3 {
                    p[k] += wl * alpha[l] * a[k];
                }
            }
            p
        })
        .collect()
}

/// `samples` α of the set `b` (rejection sampling in its bounding box, biased to the faces,
/// plus the box corners), calling `visit` with each.
fn sample_set(b: &AlphaBounds, n_pl: usize, seed: u64, samples: usize, mut visit: impl FnMut(&[f64])) -> usize {
    let mut rng = Rng(seed | 1);
    let mut alpha = vec![0.0; n_pl];
    let mut accepted = 0;
    let mut tries = 0;
    while accepted < samples && tries < samples * 200 {
        tries += 1;
        for l in 0..n_pl - 1 {
            let (lo, hi) = (b.lower[l], b.upper[l]);
            let u = rng.next();
            // A third of the coordinates at a face: the worst cases live on the boundary.
            alpha[l] = match (rng.next() * 3.0) as u32 {
                0 => lo,
                1 => hi,
                _ => lo + u * (hi - lo),
            };
        }
        alpha[n_pl - 1] = 0.0;
        if b.contains(&alpha, 0.0) {
            accepted += 1;
            visit(&alpha);
        }
    }
    accepted
}

/// The smallest pairwise distance of the desired positions at α.
fn min_pair(f: &Formation, alpha: &[f64]) -> (f64, usize, usize) {
    safety::min_distance(&positions(f, alpha))
}

#[test]
fn two_followers_across_an_edge_are_caught_and_fixed() {
    let text = two_followers();
    // Paper box: the pair table names the pair, the verdict is no.
    let (sc, f) = build(&text, ConstraintMode::Paper);
    let c = Certificate::new(&sc, &f).expect("certificate");
    assert!(!c.provably_safe);
    let w = &c.pairs.worst[0];
    assert_eq!(w.agents, [68, 69], "{:?}", c.pairs.worst[0]);
    assert!(!w.same_cell);
    assert_eq!(w.cells, [vec![3], vec![4]]);
    assert!((w.reference_distance - 0.70).abs() < 1e-9, "{}", w.reference_distance);
    // Exact: the worst case is at the smallest α of the box for this pair (0.6 · 0.70).
    assert!((w.distance - 0.42).abs() < 1e-6, "{}", w.distance);
    assert!(c.reasons.iter().any(|r| r.contains("agents 68 (cell 3) and 69 (cell 4)")), "{:?}", c.reasons);

    // Certified: before issue 11 this said "provably safe" and the plan reached 0.56 m.
    let (sc, f) = build(&text, ConstraintMode::Certified);
    let b = AlphaBounds::new(&sc, &f).expect("certified bounds");
    let rows: Vec<_> = b.rows.iter().filter(|r| r.kind == RowKind::Pair).collect();
    assert_eq!(rows.len(), 1, "one pair row");
    assert_eq!(rows[0].pair, Some([68, 69]));
    let c = Certificate::new(&sc, &f).expect("certificate");
    assert!(c.provably_safe, "{:?}", c.reasons);
    assert_eq!(c.pairs.pair_rows, 1);
    let w = c.pairs.worst.iter().find(|w| w.agents == [68, 69]).expect("pair in the table");
    assert!(w.pair_row && w.distance >= 0.8 * (1.0 - 1e-9), "{w:?}");

    // 10 000 random α of the certified set keep every pair ≥ 2(δ+ε).
    let r = 2.0 * (sc.safety.delta + sc.safety.epsilon);
    let mut worst = f64::INFINITY;
    let n = sample_set(&b, f.n_pl(), 11, 10_000, |a| {
        let (d, i, j) = min_pair(&f, a);
        assert!(d >= r * (1.0 - 1e-12), "α = {a:?}: agents {} and {} at {d}", f.ids[i], f.ids[j]);
        worst = worst.min(d);
    });
    assert_eq!(n, 10_000);
    assert!(worst < r * 1.2, "the samples reach near the bound ({worst})");

    // The certified planner, both objectives, the whole run: no tick below the bound.
    for obj in [mlcd_common::scenario::Objective::Paper, mlcd_common::scenario::Objective::Centroid] {
        let mut sc = sc.clone();
        sc.planner.objective = obj;
        let mut p = Planner::new(&sc, &f).expect("planner");
        let mut alpha = vec![0.0; f.n_pl()];
        for k in 0..sc.ticks() {
            let t = p.tick(k).expect("tick");
            for (a, j) in alpha.iter_mut().zip(&t.alpha) {
                *a = j[0];
            }
            let (d, i, j) = min_pair(&f, &alpha);
            assert!(d >= r * (1.0 - 1e-9), "{obj:?} tick {k}: agents {} and {} at {d}", f.ids[i], f.ids[j]);
        }
    }
}

#[test]
fn helix67_certified_needs_no_pair_row_and_every_pair_is_safe() {
    let (sc, f) = build(HELIX67_TOML, ConstraintMode::Certified);
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    assert!(b.rows.iter().all(|r| r.kind != RowKind::Pair));
    let t = pairs::analyse(&sc, &f, &b).expect("pairs");
    assert_eq!(t.pairs, 67 * 66 / 2);
    assert!(t.all_safe());
    assert!(t.pruned > 2000, "the bounds prune most pairs: {}", t.pruned);
    let r = t.bound;
    let n = sample_set(&b, f.n_pl(), 5, 10_000, |a| {
        let (d, _, _) = min_pair(&f, a);
        assert!(d >= r, "α = {a:?}: {d}");
    });
    assert_eq!(n, 10_000);
}

#[test]
fn the_exact_worst_case_is_not_beaten_by_samples() {
    // The paper box on helix67: every solved pair's minimum is ≤ any sampled distance.
    let (sc, f) = build(&two_followers(), ConstraintMode::Paper);
    let b = AlphaBounds::new(&sc, &f).expect("bounds");
    let t = pairs::analyse(&sc, &f, &b).expect("pairs");
    let idx: Vec<(usize, usize, f64)> =
        t.worst.iter().map(|w| (f.index[&w.agents[0]], f.index[&w.agents[1]], w.distance)).collect();
    sample_set(&b, f.n_pl(), 3, 3000, |a| {
        let p = positions(&f, a);
        for &(i, j, d) in &idx {
            assert!(dist(p[i], p[j]) >= d - 1e-7, "α = {a:?} beats the QP for {} {}", f.ids[i], f.ids[j]);
        }
    });
    // And the reported α really reaches the reported distance.
    for w in &t.worst {
        let p = positions(&f, &w.alpha);
        let d = dist(p[f.index[&w.agents[0]]], p[f.index[&w.agents[1]]]);
        assert!((d - w.distance).abs() < 1e-9, "{w:?}: {d}");
        assert!(b.contains(&w.alpha, 1e-8), "{w:?} outside the box");
    }
}

#[test]
fn a_pair_no_row_can_fix_is_named() {
    // Two followers 0.05 m apart across the edge and α ≤ 0.9: n·Dα reaches at most 0.045 m.
    let text = helix_plus(&[(68, [7, 3, 4], [0.4975, 0.0025, 0.5]), (69, [7, 5, 4], [0.4975, 0.0025, 0.5])])
        .replace("alpha_max = 5.0", "alpha_max = 0.9");
    let (sc, f) = build(&text, ConstraintMode::Certified);
    let e = AlphaBounds::new(&sc, &f).expect_err("cannot be fixed");
    assert!(e.0.contains("agents 68 (cell 3) and 69 (cell 4)"), "{e}");
    assert!(e.0.contains("place them further apart"), "{e}");
    let c = Certificate::new(&sc, &f).expect("certificate still built");
    assert!(!c.provably_safe);
    assert!(c.reasons.iter().any(|r| r.contains("68 (cell 3) and 69 (cell 4)")), "{:?}", c.reasons);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    /// Random cross-cell placements: two followers in neighbouring cells near their shared
    /// edge. `check` is never "provably safe" where a sampled α of the set brings some pair
    /// below 2(δ+ε), in either mode; in certified mode a safe verdict survives the samples.
    #[test]
    fn check_is_never_safe_where_a_sample_collides(
        cell in 0usize..6, along in 0.15f64..0.85, off_a in 0.0005f64..0.02, off_b in 0.0005f64..0.02,
        certified in any::<bool>(), seed in 1u64..1000,
    ) {
        // Cell j = (7, j, j+1) and j+1 = (7, j+1, j+2) share the edge 7–(j+1).
        let j = cell as u32 + 1;
        let (l, m, q) = (j, j % 6 + 1, (j + 1) % 6 + 1);
        let core = 1.0 - along;
        let text = helix_plus(&[
            (68, [7, l, m], [core - off_a, off_a, along]),
            (69, [7, q, m], [core - off_b, off_b, along]),
        ]);
        let mode = if certified { ConstraintMode::Certified } else { ConstraintMode::Paper };
        let (sc, f) = build(&text, mode);
        let c = Certificate::new(&sc, &f).expect("certificate");
        let r = 2.0 * (sc.safety.delta + sc.safety.epsilon);
        let mut below = None;
        let floor = c.pairs.worst[0].distance.min(r);
        let mut beaten = None;
        sample_set(&c.bounds, f.n_pl(), seed, 1500, |a| {
            let (d, _, _) = min_pair(&f, a);
            if d < r * (1.0 - 1e-9) && below.is_none() {
                below = Some((d, a.to_vec()));
            }
            if d < floor - 1e-7 && beaten.is_none() {
                beaten = Some((d, a.to_vec()));
            }
        });
        if let Some((d, a)) = below {
            prop_assert!(!c.provably_safe, "provably safe, but α = {a:?} reaches {d} < {r}");
            prop_assert!(c.pairs.below > 0, "the pair table misses α = {a:?} at {d} < {r}");
        }
        // The worst pair of the table is the true minimum: no sample gets closer.
        prop_assert!(beaten.is_none(), "{beaten:?} beats the worst pair of the table, {floor}");
    }
}
