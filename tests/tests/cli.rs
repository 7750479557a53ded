//! The command line: help, exit codes, and bad input reported with a clear message and exit 2.

use mlcd_tests::{code, run, stderr, stdout, tempdir};

#[test]
fn every_subcommand_explains_itself() {
    let o = run(&["--help"]);
    assert_eq!(code(&o), 0);
    for sub in ["check", "plan", "sim", "run", "report", "bench"] {
        assert!(stdout(&o).contains(sub), "`mlcd --help` should list {sub}");
        let h = run(&[sub, "--help"]);
        assert_eq!(code(&h), 0, "mlcd {sub} --help");
        assert!(stdout(&h).contains("Usage"), "mlcd {sub} --help");
    }
    for sub in ["latency", "sim"] {
        let h = run(&["bench", sub, "--help"]);
        assert_eq!(code(&h), 0, "mlcd bench {sub} --help");
        assert!(stdout(&h).contains("Usage"), "mlcd bench {sub} --help");
    }
    // The internal node role is hidden from users.
    assert!(
        !stdout(&o).lines().any(|l| l.trim_start().starts_with("node ")),
        "`mlcd --help` should not list the hidden node command"
    );
}

#[test]
fn a_missing_scenario_file_is_bad_input_naming_it() {
    let o = run(&["check", "/nonexistent/scenario.toml"]);
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("/nonexistent/scenario.toml"), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"));
}

#[test]
fn an_invalid_scenario_is_bad_input_naming_the_file_and_field() {
    let dir = tempdir();
    let p = dir.path().join("bad.toml");
    let text = mlcd_common_helix().replace("rate_hz = 10.0", "rate_hz = 0.0");
    std::fs::write(&p, text).unwrap();
    for cmd in ["check", "plan", "sim"] {
        let o = run(&[cmd, p.to_str().unwrap(), "--out", dir.path().join("o").to_str().unwrap()]);
        let o = if cmd == "check" { run(&[cmd, p.to_str().unwrap()]) } else { o };
        assert_eq!(code(&o), 2, "mlcd {cmd}: {}", stderr(&o));
        assert!(stderr(&o).contains("bad.toml") && stderr(&o).contains("planner.rate_hz"), "{}", stderr(&o));
    }
}

#[test]
fn a_non_positive_duration_is_bad_input() {
    let dir = tempdir();
    for d in ["-5", "0", "nan"] {
        let o = run(&["plan", "--duration", d, "--out", dir.path().to_str().unwrap()]);
        assert_eq!(code(&o), 2);
        assert!(stderr(&o).contains("--duration must be a positive number"), "{}", stderr(&o));
    }
}

#[test]
fn check_exits_1_for_the_paper_box_and_0_when_certified() {
    let o = run(&["check"]);
    assert_eq!(code(&o), 1, "{}", stdout(&o));
    assert!(stdout(&o).contains("NOT provably safe"), "{}", stdout(&o));
    let o = run(&["check", "--constraints", "certified"]);
    assert_eq!(code(&o), 0, "{}", stdout(&o));
    let o = run(&["check", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("check --json prints JSON");
    assert!(v.is_object());
}

#[test]
fn plan_writes_its_three_files() {
    let dir = tempdir();
    let o = run(&["plan", "--duration", "10", "--out", dir.path().to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let plan = mlcd_tests::json(dir.path(), "plan.json");
    for key in ["objective", "constraints", "ticks", "solve_us", "alpha_min", "alpha_max", "sigma_min", "min_distance"]
    {
        assert!(plan.get(key).is_some(), "plan.json lacks {key}");
    }
    assert_eq!(plan["ticks"], 100);
    assert!(dir.path().join("alpha.csv").exists() && dir.path().join("plan.csv").exists());
}

#[test]
fn report_on_a_missing_directory_is_bad_input() {
    let o = run(&["report", "/nonexistent/run"]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
}

/// The embedded scenario's text, as the binary has it.
fn mlcd_common_helix() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/helix67.toml")).unwrap()
}

#[test]
fn rt_order_needs_a_priority_and_chain_must_fit_under_99() {
    let o = run(&["run", "--rt-order", "chain", "--duration", "1"]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("--rt-priority"), "{}", stderr(&o));
    // helix67 has 3 layers: physics would run at 97 + 3 + 1 = 101.
    let o = run(&["run", "--rt-priority", "97", "--rt-order", "chain", "--duration", "1", "--out", "/nonexistent/x"]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("101") && stderr(&o).contains("at most 95"), "{}", stderr(&o));
}

#[test]
fn an_out_of_range_rt_priority_is_bad_input() {
    for p in ["0", "100", "x"] {
        let o = run(&["run", "--rt-priority", p, "--duration", "1"]);
        assert_eq!(code(&o), 2, "--rt-priority {p}: {}", stderr(&o));
        assert!(stderr(&o).contains("--rt-priority"), "{}", stderr(&o));
    }
}
