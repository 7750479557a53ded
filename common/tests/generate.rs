//! `mlcd generate` (issue 13): generated teams are valid scenarios, respect the fan-out, are
//! deterministic, and pass the all-pairs certificate in certified mode by construction.

use mlcd_common::certificate::Certificate;
use mlcd_common::formation::Formation;
use mlcd_common::generate::{generate, GenTrajectory, GenerateSpec};
use mlcd_common::scenario::{ConstraintMode, Scenario};
use proptest::prelude::*;
use std::collections::BTreeMap;

fn spec(agents: usize, fanout: usize, boundary: usize) -> GenerateSpec {
    GenerateSpec { agents, fanout, boundary, ..GenerateSpec::default() }
}

fn load(text: &str) -> (Scenario, Formation) {
    let sc = Scenario::from_toml(text, "generated.toml").expect("parses");
    mlcd_common::load::validate(&sc).expect("validates");
    let f = Formation::new(&sc).expect("formation");
    mlcd_common::load::check_bounds(&sc, &f).expect("bounds");
    (sc, f)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, .. ProptestConfig::default() })]

    /// Random (N, K, B): the file is valid, fan-out ≤ K, every follower is led by agents of an
    /// earlier layer, and the output is the same for the same arguments.
    #[test]
    fn generated_teams_are_valid_bounded_and_deterministic(
        n in 7usize..600, k in 4usize..12, b in 3usize..10,
        traj in prop_oneof![Just(GenTrajectory::Helix), Just(GenTrajectory::Line), Just(GenTrajectory::Hover)],
    ) {
        let n = n.max(b + 1);
        let s = GenerateSpec { trajectory: traj, ..spec(n, k, b) };
        let g = match generate(&s) {
            Ok(g) => g,
            Err(e) => { prop_assert!(e.0.contains("--fanout"), "{e}"); return Ok(()); }
        };
        prop_assert_eq!(g.agents.len(), n);
        let again = generate(&s).expect("same arguments");
        prop_assert!(g.text == again.text, "not deterministic");
        let (_, f) = load(&g.text);
        prop_assert_eq!(f.len(), n);
        let layer: BTreeMap<u32, u32> = g.agents.iter().map(|a| (a.id, a.layer)).collect();
        let mut fan: BTreeMap<u32, usize> = BTreeMap::new();
        for a in &g.agents {
            for l in &a.leaders {
                *fan.entry(*l).or_default() += 1;
                prop_assert!(layer[l] < a.layer, "agent {} led by {} of layer {}", a.id, l, layer[l]);
            }
        }
        prop_assert!(fan.values().all(|&c| c <= k), "fan-out {:?} > {k}", fan.values().max());
        prop_assert_eq!(g.max_fanout, fan.values().copied().max().unwrap_or(0));
    }

    /// --layers P is honoured exactly, or refused with a message naming the flag.
    #[test]
    fn explicit_layers_are_honoured_or_refused(n in 7usize..400, p in 1u32..7) {
        match generate(&GenerateSpec { layers: Some(p), ..spec(n, 8, 6) }) {
            Ok(g) => prop_assert_eq!(g.layers, p),
            Err(e) => prop_assert!(e.0.starts_with(&format!("--layers {p}")), "{e}"),
        }
    }
}

#[test]
fn bad_arguments_name_their_flag() {
    for (s, flag) in [
        (spec(5, 8, 6), "--agents 5"),
        (spec(100, 1, 6), "--fanout 1"),
        (spec(100, 8, 2), "--boundary 2"),
        (GenerateSpec { epsilon: -1.0, ..spec(100, 8, 6) }, "--epsilon -1"),
        (GenerateSpec { delta: f64::NAN, ..spec(100, 8, 6) }, "--delta NaN"),
    ] {
        let e = generate(&s).expect_err("refused");
        assert!(e.0.starts_with(flag), "{e}");
    }
}

/// Files of N = 7 … 5 000 pass `mlcd check --constraints certified` (every pair).
#[test]
fn generated_teams_pass_the_certified_check() {
    for (n, b) in [(7, 6), (13, 6), (67, 6), (250, 6), (1000, 6), (5000, 6), (300, 3), (300, 4), (400, 9)] {
        let g = generate(&spec(n, 8, b)).expect("generates");
        let (mut sc, f) = load(&g.text);
        assert_eq!(sc.planner.constraints, ConstraintMode::Certified);
        sc.planner.constraints = ConstraintMode::Certified;
        let c = Certificate::new(&sc, &f).expect("certificate");
        assert!(c.provably_safe, "N = {n}, B = {b}: {:?}", c.reasons);
        assert!(c.pairs.all_safe());
        assert!(g.max_fanout <= 8, "N = {n}: fan-out {}", g.max_fanout);
    }
}
