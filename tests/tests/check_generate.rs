//! `mlcd check` on every pair and `mlcd generate`, end to end through the real binary.

use mlcd_tests::{code, run, stderr, stdout, tempdir};

/// helix67 plus one follower in cell 3 and one in cell 4, 0.70 m apart across edge 7–4.
fn two_followers(dir: &std::path::Path, alpha_max: Option<f64>, weights: &str) -> std::path::PathBuf {
    let mut t = mlcd_common::scenario::HELIX67_TOML.to_string();
    if let Some(a) = alpha_max {
        t = t.replace("alpha_max = 5.0", &format!("alpha_max = {a}"));
    }
    for (id, l) in [(68, "[7, 3, 4]"), (69, "[7, 5, 4]")] {
        t.push_str(&format!("\n[[agents]]\nid = {id}\nlayer = 3\nleaders = {l}\nweights = {weights}\n"));
    }
    let p = dir.join("two.toml");
    std::fs::write(&p, t).unwrap();
    p
}

#[test]
fn check_names_the_cross_cell_pair_and_certified_mode_fixes_it() {
    let d = tempdir();
    let p = two_followers(d.path(), None, "[0.465, 0.035, 0.5]");
    let p = p.to_str().unwrap();
    let o = run(&["check", p]);
    assert_eq!(code(&o), 1, "{}", stdout(&o));
    assert!(stdout(&o).contains("agents 68 (cell 3) and 69 (cell 4)"), "{}", stdout(&o));
    let o = run(&["check", p, "--constraints", "certified"]);
    assert_eq!(code(&o), 0, "{}", stdout(&o));
    assert!(stdout(&o).contains("1 certified pair rows"), "{}", stdout(&o));
    assert!(stdout(&o).contains("68–69") && stdout(&o).contains("(pair row)"), "{}", stdout(&o));
    let o = run(&["check", p, "--constraints", "certified", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(v["pairs"]["pair_rows"], 1);
    assert_eq!(v["pairs"]["below"], 0);
    assert_eq!(v["provably_safe"], true);

    // The certified plan keeps every pair ≥ 2(δ+ε), and nothing flies unverified.
    let out = d.path().join("plan");
    let o = run(&["plan", p, "--constraints", "certified", "--duration", "200", "--out", out.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = mlcd_tests::json(&out, "plan.json");
    assert_eq!(s["distance_violations"], 0, "{}", s["min_distance"]);
    assert!(s["min_distance"]["value"].as_f64().unwrap() >= 0.8 * (1.0 - 1e-9));
    assert_eq!(s["solver"]["unverified_ticks"], 0);
    assert_eq!(s["solver"]["fallback_ticks"], 0);
}

#[test]
fn a_pair_certified_mode_cannot_fix_is_named_with_exit_1() {
    let d = tempdir();
    let p = two_followers(d.path(), Some(0.9), "[0.4975, 0.0025, 0.5]");
    let o = run(&["check", p.to_str().unwrap(), "--constraints", "certified"]);
    assert_eq!(code(&o), 1, "{}{}", stdout(&o), stderr(&o));
    assert!(stdout(&o).contains("place them further apart"), "{}", stdout(&o));
    // The planner refuses it as bad input.
    let out = d.path().join("plan");
    let o = run(&["plan", p.to_str().unwrap(), "--constraints", "certified", "--out", out.to_str().unwrap()]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
}

#[test]
fn generate_writes_a_deterministic_file_that_check_proves_safe() {
    let d = tempdir();
    let a = d.path().join("a.toml");
    let b = d.path().join("b.toml");
    for f in [&a, &b] {
        let o = run(&["generate", "--agents", "300", "--fanout", "6", "--out", f.to_str().unwrap()]);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let o = run(&["check", a.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stdout(&o));
    assert!(stdout(&o).contains("verdict: provably safe with constraints = certified"));
    // The shipped files are what the generator writes today.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
    for n in ["250", "1000"] {
        let f = d.path().join(format!("gen{n}.toml"));
        let o = run(&["generate", "--agents", n, "--out", f.to_str().unwrap()]);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
        assert_eq!(
            std::fs::read(&f).unwrap(),
            std::fs::read(root.join(format!("gen{n}.toml"))).unwrap(),
            "scenarios/gen{n}.toml is stale: regenerate it"
        );
    }
    // Bad flags: exit 2, the flag named, no file.
    let bad = d.path().join("bad.toml");
    let o = run(&["generate", "--agents", "3", "--out", bad.to_str().unwrap()]);
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("--agents 3"), "{}", stderr(&o));
    assert!(!bad.exists());
}
