//! `mlcd sim`: the single-process reference simulation, end to end through the real binary.

use mlcd_tests::{code, json, run, stderr, tempdir, without_timing};
use serde_json::Value;

fn f(v: &Value, p: &str) -> f64 {
    v.pointer(p).and_then(Value::as_f64).unwrap_or_else(|| panic!("summary has no number at {p}"))
}

#[test]
fn short_certified_helix_tracks_without_collision_near_hover() {
    let dir = tempdir();
    let out = dir.path().to_str().unwrap();
    let o = run(&["sim", "--duration", "60", "--constraints", "certified", "--out", out, "--no-figures"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let s = json(dir.path(), "summary.json");
    assert_eq!(s["mode"], "sim");
    assert_eq!(s["agents"], 67);
    assert_eq!(s["constraints"], "certified");
    // Tracking error bounded well inside δ = 0.1 m.
    assert!(f(&s, "/tracking_error/max") < 0.02, "tracking error {}", s["tracking_error"]);
    assert!(f(&s, "/tracking_error/p99") <= f(&s, "/tracking_error/max"));
    assert_eq!(s["tracking_error"]["per_agent_max"].as_object().map(|m| m.len()), Some(67));
    // Certified mode: the desired deformation never breaks σ_min ≥ λ_j, and nobody collides.
    assert_eq!(s["safety_violations"], 0);
    assert_eq!(s["collisions"], 0);
    assert_eq!(s["containment_violations"], 0);
    assert!(f(&s, "/min_distance") > f(&s, "/collision_distance"));
    // Thrust and rotor speeds near hover (mg = 4.591 N, 620.6 rad/s).
    assert!(
        (f(&s, "/thrust/min") - 4.591).abs() < 0.2 && (f(&s, "/thrust/max") - 4.591).abs() < 0.2,
        "{}",
        s["thrust"]
    );
    assert!(f(&s, "/rotor_speed/min") > 600.0 && f(&s, "/rotor_speed/max") < 645.0, "{}", s["rotor_speed"]);
    assert_eq!(s["controller_faults"], 0);
    // The files of the run directory, with their headers.
    let header = |name: &str| {
        let text = std::fs::read_to_string(dir.path().join(name)).unwrap();
        text.lines().next().unwrap_or_default().to_string()
    };
    assert!(header("alpha.csv").starts_with("t,alpha_1,alpha_2"));
    assert!(header("plan.csv").starts_with("t,p_x,p_y,p_z,s_x,s_y,s_z,sigma_1"));
    assert_eq!(header("tracking.csv"), "t,err_max,err_mean,min_distance");
    assert_eq!(header("agents.csv"), "t,agent,layer,des_x,des_y,des_z,x,y,z,error,w1,w2,w3,w4,thrust");
    // 60 s at 10 Hz: 600 ticks (+ header).
    let rows = std::fs::read_to_string(dir.path().join("alpha.csv")).unwrap().lines().count();
    assert_eq!(rows, 601);
    // No temporary file is left behind.
    for e in std::fs::read_dir(dir.path()).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(!name.ends_with(".tmp"), "left {name}");
    }
}

#[test]
fn two_runs_produce_identical_bytes() {
    let (a, b) = (tempdir(), tempdir());
    for d in [&a, &b] {
        let o = run(&["sim", "--duration", "20", "--out", d.path().to_str().unwrap(), "--no-figures"]);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
    }
    for name in ["alpha.csv", "plan.csv", "tracking.csv", "agents.csv"] {
        let x = std::fs::read(a.path().join(name)).unwrap();
        let y = std::fs::read(b.path().join(name)).unwrap();
        assert!(!x.is_empty());
        assert!(x == y, "{name} differs between two identical runs");
    }
    assert_eq!(without_timing(json(a.path(), "summary.json")), without_timing(json(b.path(), "summary.json")));
}

#[test]
fn figures_are_written_and_report_re_renders_them() {
    let dir = tempdir();
    let out = dir.path().to_str().unwrap();
    let o = run(&["sim", "--duration", "20", "--out", out, "--agent", "14"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    for fig in ["alpha", "agent-14", "formation", "safety", "tracking"] {
        for ext in ["png", "svg"] {
            let p = dir.path().join(format!("{fig}.{ext}"));
            let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
            assert!(len > 1000, "{} missing or empty", p.display());
        }
    }
    std::fs::remove_file(dir.path().join("alpha.png")).unwrap();
    let o = run(&["report", out]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let png = std::fs::read(dir.path().join("alpha.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn an_unknown_agent_for_the_figure_is_bad_input() {
    let dir = tempdir();
    let o = run(&["sim", "--duration", "1", "--out", dir.path().to_str().unwrap(), "--agent", "999"]);
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("--agent 999"), "{}", stderr(&o));
}

#[test]
fn every_scenario_in_the_repo_runs_and_keeps_its_promise() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
    let mut seen = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "toml") {
            continue;
        }
        seen += 1;
        let out = tempdir();
        let o = run(&[
            "sim",
            p.to_str().unwrap(),
            "--duration",
            "10",
            "--out",
            out.path().to_str().unwrap(),
            "--no-figures",
        ]);
        assert_eq!(code(&o), 0, "{}: {}", p.display(), stderr(&o));
        let s = json(out.path(), "summary.json");
        assert_eq!(s["collisions"], 0, "{}", p.display());
        assert!(f(&s, "/tracking_error/max") < 0.1, "{}: {}", p.display(), s["tracking_error"]["max"]);
        // Certified scenarios never break the σ bound.
        if s["constraints"] == "certified" {
            assert_eq!(s["safety_violations"], 0, "{}", p.display());
            let c = run(&["check", p.to_str().unwrap()]);
            assert_eq!(code(&c), 0, "{} should be provably safe", p.display());
        }
    }
    assert!(seen >= 3, "expected the scenarios of the repo, found {seen}");
}
