//! The figures of a run directory: every expected file is written and valid, a malformed
//! file is an error naming it, a missing file skips its figure, and `mlcd report` exits
//! 0 / 2 accordingly.
//!
//! The run directories here are synthetic but shaped like real ones: the paper's 67-agent
//! formation (from the embedded helix67 scenario) following the helix s(t) with slowly varying
//! α, for 1000 s at 10 Hz (10 000 planner rows) and a 1 Hz agents.csv.

use mlcd_broker::figures::{self, FigureError};
use mlcd_common::formation::Formation;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Every figure a full sim/run directory yields, for agent 67.
const ALL: [&str; 6] = ["alpha", "agent-67", "formation", "safety", "tracking", "latency"];

fn formation() -> Formation {
    mlcd_common::load::load(None).expect("embedded helix67 scenario loads").1
}

/// α_l(t) for boundary leader l (0-based): slow, between about 0.8 and 4.4; the core's is 0.
fn alpha(l: usize, n_pl: usize, t: f64) -> f64 {
    if l == n_pl - 1 {
        return 0.0;
    }
    let lf = l as f64;
    2.6 + 1.8 * (2.0 * std::f64::consts::PI * t / (350.0 + 40.0 * lf) + 0.9 * lf).sin()
}

/// The paper's helix s(t) with ω = 0.01, amplitudes (0.4, 0.4, 0.6).
fn helix(t: f64) -> [f64; 3] {
    let w = std::f64::consts::PI * 0.01;
    [0.4 * 0.01 * t, 0.4 * (w * t).sin(), 0.6 * (w * t).cos()]
}

/// Desired position of dense agent i: Σ_l bary_il (α_l a_l0 + s) (eqs. 2 and 4).
fn desired(f: &Formation, i: usize, al: &[f64], s: [f64; 3]) -> [f64; 3] {
    let mut p = s;
    for (l, &w) in f.bary[i].iter().enumerate() {
        let a = f.reference[f.primary[l]];
        for c in 0..3 {
            p[c] += w * al[l] * a[c];
        }
    }
    p
}

fn min_pair(ps: &[[f64; 3]]) -> f64 {
    let mut m = f64::INFINITY;
    for i in 0..ps.len() {
        for j in 0..i {
            m = m.min(mlcd_common::formation::dist(ps[i], ps[j]));
        }
    }
    m
}

/// Tracking error of agent i at t: decays from ~5 cm to the 1e-14 floor of a converged loop.
fn err(i: usize, t: f64) -> f64 {
    0.05 * (-(t + i as f64) / 40.0).exp() + 1e-14 * (1.0 + (0.37 * t + i as f64).sin().abs())
}

/// Writes a synthetic sim directory: alpha.csv, plan.csv, tracking.csv, agents.csv,
/// summary.json, over `duration` s.
fn write_sim_dir(dir: &Path, duration: f64) {
    let f = formation();
    let n_pl = f.n_pl();
    let n_tri = f.triangles.len();
    let (mut a_csv, mut p_csv, mut t_csv, mut ag_csv) = (String::new(), String::new(), String::new(), String::new());
    a_csv.push('t');
    for l in 1..=n_pl {
        write!(a_csv, ",alpha_{l}").unwrap();
    }
    a_csv.push('\n');
    p_csv.push_str("t,p_x,p_y,p_z,s_x,s_y,s_z");
    for j in 1..=n_tri {
        write!(p_csv, ",sigma_{j}").unwrap();
    }
    p_csv.push_str(",min_distance\n");
    t_csv.push_str("t,err_max,err_mean,min_distance\n");
    ag_csv.push_str("t,agent,layer,des_x,des_y,des_z,x,y,z,error,w1,w2,w3,w4,thrust\n");
    let ticks = (duration * 10.0).round() as usize;
    for k in 0..ticks {
        let t = k as f64 * 0.1;
        let al: Vec<f64> = (0..n_pl).map(|l| alpha(l, n_pl, t)).collect();
        let s = helix(t);
        let des: Vec<[f64; 3]> = (0..f.len()).map(|i| desired(&f, i, &al, s)).collect();
        let act: Vec<[f64; 3]> = des
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let e = err(i, t);
                [p[0] + e * 0.6, p[1] - e * 0.8, p[2]]
            })
            .collect();
        write!(a_csv, "{t}").unwrap();
        for a in &al {
            write!(a_csv, ",{a}").unwrap();
        }
        a_csv.push('\n');
        let p = f.nominal(&al, s);
        write!(p_csv, "{t},{},{},{},{},{},{}", p[0], p[1], p[2], s[0], s[1], s[2]).unwrap();
        for tri in &f.triangles {
            // σ_min of the cell's deformation ≈ the smaller of its two boundary α.
            write!(p_csv, ",{}", 0.95 * al[tri.l].min(al[tri.m])).unwrap();
        }
        let dmin = min_pair(&des);
        writeln!(p_csv, ",{dmin}").unwrap();
        let errs: Vec<f64> = (0..f.len()).map(|i| err(i, t)).collect();
        let emax = errs.iter().copied().fold(0.0, f64::max);
        let emean = errs.iter().sum::<f64>() / errs.len() as f64;
        writeln!(t_csv, "{t},{emax},{emean},{}", min_pair(&act)).unwrap();
        if k % 10 == 0 {
            for i in 0..f.len() {
                let (d, a) = (des[i], act[i]);
                let wob = 0.25 * (0.05 * t + i as f64).sin();
                let w: Vec<f64> = (0..4).map(|r| 620.6 + wob + 0.05 * r as f64).collect();
                let thrust = 4.59 + 0.0035 * (0.05 * t + i as f64).sin();
                writeln!(
                    ag_csv,
                    "{t},{},{},{},{},{},{},{},{},{},{},{},{},{},{thrust}",
                    f.ids[i], f.layer[i], d[0], d[1], d[2], a[0], a[1], a[2], errs[i], w[0], w[1], w[2], w[3]
                )
                .unwrap();
            }
        }
    }
    std::fs::write(dir.join("alpha.csv"), a_csv).unwrap();
    std::fs::write(dir.join("plan.csv"), p_csv).unwrap();
    std::fs::write(dir.join("tracking.csv"), t_csv).unwrap();
    std::fs::write(dir.join("agents.csv"), ag_csv).unwrap();
    std::fs::write(dir.join("summary.json"), summary_json(&f, true)).unwrap();
}

fn summary_json(f: &Formation, with_latency: bool) -> String {
    let agents: Vec<serde_json::Value> = (0..f.len())
        .map(|i| {
            serde_json::json!({"id": f.ids[i], "layer": f.layer[i], "reference": f.reference[i],
                "leaders": f.rows[i].leaders.iter().map(|&j| f.ids[j]).collect::<Vec<_>>()})
        })
        .collect();
    let core = f.ids[f.primary[f.n_pl() - 1]];
    let triangles: Vec<[u32; 3]> =
        f.triangles.iter().map(|t| [core, f.ids[f.primary[t.l]], f.ids[f.primary[t.m]]]).collect();
    let lambda: Vec<f64> = f.triangles.iter().map(|t| 2.0 * (0.1 + 0.3) / t.p_min).collect();
    let mut v = serde_json::json!({
        "lambda": lambda,
        "collision_distance": 0.6,
        "alpha_bounds": {"min": 0.6, "max": 5.0},
        "formation": {"agents": agents, "triangles": triangles},
        "faults": [{"target": 3, "injected_at": 600.0, "kind": "kill"}],
    });
    if with_latency {
        let pct =
            |b: f64| serde_json::json!({"p50": b, "p90": 1.6 * b, "p99": 3.0 * b, "p999": 7.0 * b, "max": 20.0 * b});
        v["latency_us"] = serde_json::json!({"layer_1": pct(12.0), "layer_2": pct(25.0), "layer_3": pct(41.0),
            "end_to_end": pct(48.0)});
    }
    serde_json::to_string_pretty(&v).unwrap()
}

/// A PNG's width and height, after checking its signature, IHDR and IEND chunks.
fn png_size(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert!(b.len() > 1000, "{path:?} is only {} bytes", b.len());
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "{path:?} has no PNG signature");
    assert_eq!(&b[12..16], b"IHDR", "{path:?} does not start with IHDR");
    assert_eq!(&b[b.len() - 8..b.len() - 4], b"IEND", "{path:?} does not end with IEND");
    let be = |o: usize| u32::from_be_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    (be(16), be(20))
}

fn names(paths: &[PathBuf]) -> Vec<String> {
    paths.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect()
}

#[test]
fn render_all_writes_every_figure_as_valid_png_and_svg() {
    let dir = tempfile::tempdir().unwrap();
    write_sim_dir(dir.path(), 1000.0);
    let written = figures::render_all(dir.path(), 67).unwrap();
    let got = names(&written);
    for f in ALL {
        for ext in ["png", "svg"] {
            let n = format!("{f}.{ext}");
            assert!(got.contains(&n), "{n} not written; got {got:?}");
            assert!(dir.path().join(&n).is_file());
        }
        let (w, h) = png_size(&dir.path().join(format!("{f}.png")));
        assert!(w >= 600 && h >= 400, "{f}.png is {w}×{h}");
    }
    // Every static figure as PNG and SVG, and the animation (formation-anim.svg).
    assert!(got.contains(&"formation-anim.svg".to_string()), "no animation; got {got:?}");
    assert_eq!(written.len(), 2 * ALL.len() + 1);
    // The SVGs carry their text as text: axis labels with units, captions, legends.
    let svg = |f: &str| std::fs::read_to_string(dir.path().join(format!("{f}.svg"))).unwrap();
    let expect = [
        ("alpha", vec!["t [s]", "α₁", "α₆", "box [0.6, 5]", "kill 3"]),
        (
            "agent-67",
            vec!["x [m]", "z [m]", "desired (green) vs actual (red)", "ω [rad/s]", "thrust [N]", "ω₄", "error [m]"],
        ),
        ("formation", vec!["x [m]", "y [m]", "t = 0 s", "t = 999 s", "layer 1: primary leaders", "layer 3"]),
        ("safety", vec!["distance [m]", "collision distance 2ε = 0.600 m", "σ_min(Q₆)", "actual (tracking.csv)"]),
        ("tracking", vec!["tracking error [m]", "max over agents", "log scale", "10⁻¹²"]),
        ("latency", vec!["latency [µs]", "layer 1", "end to end", "p99.9", "max"]),
    ];
    for (f, texts) in expect {
        let s = svg(f);
        assert!(s.starts_with("<svg") || s.contains("<svg"), "{f}.svg is not an SVG");
        for t in texts {
            assert!(s.contains(t), "{f}.svg lacks the text {t:?}");
        }
    }
    // α of the core (always 0) is not plotted: six panels, no α₇.
    assert!(!svg("alpha").contains("α₇"));
}

#[test]
fn a_plan_directory_skips_the_vehicle_figures_with_notes() {
    let dir = tempfile::tempdir().unwrap();
    write_sim_dir(dir.path(), 60.0);
    for f in ["tracking.csv", "agents.csv"] {
        std::fs::remove_file(dir.path().join(f)).unwrap();
    }
    let f = formation();
    std::fs::rename(dir.path().join("summary.json"), dir.path().join("plan.json")).unwrap();
    std::fs::write(dir.path().join("plan.json"), summary_json(&f, false)).unwrap();
    let r = figures::render_dir(dir.path(), 67).unwrap();
    assert_eq!(names(&r.written), vec!["alpha.png", "alpha.svg", "safety.png", "safety.svg"]);
    let skipped: Vec<&str> = r.skipped.iter().map(|s| s.figure.as_str()).collect();
    for f in ["agent-67", "formation", "tracking", "latency", "safety/distance"] {
        assert!(skipped.contains(&f), "{f} not noted as skipped: {:?}", r.skipped);
    }
    let why = |f: &str| r.skipped.iter().find(|s| s.figure == f).unwrap().reason.clone();
    assert!(why("agent-67").contains("agents.csv"), "{}", why("agent-67"));
    assert!(why("tracking").contains("tracking.csv"), "{}", why("tracking"));
    assert!(why("latency").contains("plan.json") && why("latency").contains("latency_us"), "{}", why("latency"));
    // Safety still shows the desired distance (plan.csv) and the σ panel.
    let svg = std::fs::read_to_string(dir.path().join("safety.svg")).unwrap();
    assert!(svg.contains("desired (plan.csv)") && !svg.contains("actual (tracking.csv)"));
}

#[test]
fn a_missing_column_skips_only_its_figure() {
    let dir = tempfile::tempdir().unwrap();
    write_sim_dir(dir.path(), 30.0);
    std::fs::write(dir.path().join("tracking.csv"), "t,min_distance\n0,1.5\n0.1,1.5\n").unwrap();
    let r = figures::render_dir(dir.path(), 67).unwrap();
    let got = names(&r.written);
    assert!(!got.contains(&"tracking.png".to_string()));
    assert!(got.contains(&"alpha.png".to_string()) && got.contains(&"safety.png".to_string()));
    let note = r.skipped.iter().find(|s| s.figure == "tracking").expect("tracking noted");
    assert!(note.reason.contains("err_max"), "{}", note.reason);
}

#[test]
fn an_agent_not_in_the_log_is_skipped_with_the_ids_present() {
    let dir = tempfile::tempdir().unwrap();
    write_sim_dir(dir.path(), 5.0);
    let r = figures::render_dir(dir.path(), 999).unwrap();
    let note = r.skipped.iter().find(|s| s.figure == "agent-999").expect("agent-999 noted");
    assert!(note.reason.contains("no rows for agent 999") && note.reason.contains("1…67"), "{}", note.reason);
    assert!(!dir.path().join("agent-999.png").exists());
}

#[test]
fn a_malformed_csv_is_an_error_naming_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    write_sim_dir(dir.path(), 5.0);
    let text = std::fs::read_to_string(dir.path().join("plan.csv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    lines[3] = lines[3].replacen(",", ",abc", 1);
    std::fs::write(dir.path().join("plan.csv"), lines.join("\n")).unwrap();
    let e = figures::render_dir(dir.path(), 67).unwrap_err();
    match &e {
        FigureError::Csv { path, line, .. } => {
            assert!(path.ends_with("plan.csv"), "{path:?}");
            assert_eq!(*line, 4);
        }
        other => panic!("expected a CSV error, got {other:?}"),
    }
    assert!(e.is_bad_input());
    let msg = e.to_string();
    assert!(msg.contains("plan.csv:4") && msg.contains("`p_x`"), "{msg}");
}

#[test]
fn a_ragged_csv_row_is_an_error_naming_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("alpha.csv"), "t,alpha_1,alpha_2\n0,1,0\n0.1,1\n").unwrap();
    let e = figures::render_dir(dir.path(), 67).unwrap_err();
    assert!(e.to_string().contains("alpha.csv:3"), "{e}");
}

#[test]
fn a_malformed_summary_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("summary.json"), "{\"lambda\": [1, \"two\"]}").unwrap();
    let e = figures::render_dir(dir.path(), 67).unwrap_err();
    assert!(matches!(e, FigureError::Json { .. }) && e.is_bad_input());
    assert!(e.to_string().contains("summary.json") && e.to_string().contains("lambda"), "{e}");
}

#[test]
fn a_missing_directory_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let e = figures::render_dir(&dir.path().join("nope"), 67).unwrap_err();
    assert!(matches!(e, FigureError::MissingDir { .. }) && e.is_bad_input(), "{e:?}");
    let file = dir.path().join("file");
    std::fs::write(&file, "x").unwrap();
    let e = figures::render_dir(&file, 67).unwrap_err();
    assert!(matches!(e, FigureError::UnreadableDir { .. }) && e.is_bad_input(), "{e:?}");
}

#[test]
fn mlcd_report_prints_what_it_wrote_and_exits_by_input() {
    let mlcd = env!("CARGO_BIN_EXE_mlcd");
    let dir = tempfile::tempdir().unwrap();
    write_sim_dir(dir.path(), 20.0);
    let out = Command::new(mlcd).args(["report", "--agent", "14"]).arg(dir.path()).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "stdout {stdout} stderr {}", String::from_utf8_lossy(&out.stderr));
    for f in ["alpha.png", "agent-14.svg", "formation.png", "latency.svg"] {
        assert!(stdout.contains(&format!("wrote {}", dir.path().join(f).display())), "{stdout}");
    }

    let out = Command::new(mlcd).arg("report").arg(dir.path().join("missing")).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not exist"));

    let empty = tempfile::tempdir().unwrap();
    let out = Command::new(mlcd).arg("report").arg(empty.path()).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "an empty directory has nothing to draw");
    assert!(String::from_utf8_lossy(&out.stderr).contains("holds none of"));

    std::fs::write(dir.path().join("agents.csv"), "t,agent\n0,1\nzero,2\n").unwrap();
    let out = Command::new(mlcd).arg("report").arg(dir.path()).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("agents.csv:3") && stderr.contains("zero"), "{stderr}");
}

/// Writes the synthetic 1000 s run into `$MLCD_FIGURES_DEMO` and renders it, for looking at
/// the figures: `MLCD_FIGURES_DEMO=/tmp/demo cargo test --release -p mlcd-broker --test figures
/// -- --ignored --nocapture`.
#[test]
#[ignore = "writes into $MLCD_FIGURES_DEMO for a visual check"]
fn write_demo_run_for_visual_check() {
    let Some(dir) = std::env::var_os("MLCD_FIGURES_DEMO") else {
        eprintln!("set MLCD_FIGURES_DEMO to a directory");
        return;
    };
    let dir = PathBuf::from(dir);
    std::fs::create_dir_all(&dir).unwrap();
    write_sim_dir(&dir, 1000.0);
    let t0 = std::time::Instant::now();
    let written = figures::render_all(&dir, 67).unwrap();
    eprintln!("rendered {} files in {:.3} s", written.len(), t0.elapsed().as_secs_f64());
}

#[test]
fn degenerate_but_valid_inputs_still_render_every_figure() {
    // One row, constant signals, NaN and inf cells, errors exactly 0, every agent at one
    // point, a single latency stage, a fault outside the time range.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    std::fs::write(p.join("alpha.csv"), "t,alpha_1,alpha_2,alpha_3\n5,1,NaN,0\n").unwrap();
    std::fs::write(
        p.join("plan.csv"),
        "t,p_x,p_y,p_z,s_x,s_y,s_z,sigma_1,min_distance\n0,0,0,0,0,0,0,inf,1\n0.1,0,0,0,0,0,0,0.5,1\n",
    )
    .unwrap();
    std::fs::write(p.join("tracking.csv"), "t,err_max,err_mean,min_distance\n0,0,0,1\n0.1,0,0,1\n").unwrap();
    let mut agents = String::from("t,agent,layer,des_x,des_y,des_z,x,y,z,error,w1,w2,w3,w4,thrust\n");
    for id in 1..=3 {
        agents.push_str(&format!("0,{id},1,2,2,2,2,2,2,0,620.6,620.6,620.6,620.6,4.59\n"));
    }
    std::fs::write(p.join("agents.csv"), agents).unwrap();
    std::fs::write(
        p.join("summary.json"),
        r#"{"lambda":[0.6],"collision_distance":0.6,"faults":[{"target":"leader-2","injected_at":1e6}],
            "formation":{"agents":[],"triangles":[[1,2,3],[1,2,99]]},
            "latency_us":{"end_to_end":{"p50":3.5,"max":3.5}}}"#,
    )
    .unwrap();
    let r = figures::render_dir(p, 2).unwrap();
    let got = names(&r.written);
    for f in ["alpha", "agent-2", "formation", "safety", "tracking", "latency"] {
        assert!(got.contains(&format!("{f}.png")), "{f} missing: {got:?}, skipped {:?}", r.skipped);
        png_size(&p.join(format!("{f}.png")));
    }
}
