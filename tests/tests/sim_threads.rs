//! `mlcd sim` on worker threads (issue 13): the vehicles are stepped in chunks on scoped
//! threads and the closest pair is searched beside them; any thread count writes the very
//! bytes of the one-thread run, on a generated team large enough to be split.

use mlcd_tests::{code, json, run, stderr, tempdir, without_timing};

#[test]
fn worker_threads_write_the_bytes_of_the_one_thread_run_on_a_generated_team() {
    let dir = tempdir();
    let team = dir.path().join("gen700.toml");
    let o = run(&["generate", "--agents", "700", "--out", team.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let team = team.to_str().unwrap();
    // 1 thread, the default (2 on these machines: 700 vehicles are 5 chunks' worth), 3 and 7
    // (chunks of uneven length: 700 = 6 · 100 + 100, 3 · 234 − 2).
    let runs: Vec<(String, tempfile::TempDir)> = ["1", "default", "3", "7"]
        .iter()
        .map(|t| {
            let out = tempdir();
            let mut args = vec!["sim", team, "--duration", "6", "--log-hz", "10", "--no-figures"];
            args.extend(["--out", out.path().to_str().unwrap()]);
            if *t != "default" {
                args.extend(["--threads", t]);
            }
            let o = run(&args);
            assert_eq!(code(&o), 0, "--threads {t}: {}", stderr(&o));
            (t.to_string(), out)
        })
        .collect();
    let (_, one) = &runs[0];
    let rows = std::fs::read_to_string(one.path().join("agents.csv")).unwrap().lines().count();
    assert_eq!(rows, 1 + 60 * 700, "every vehicle logged every tick");
    for (t, other) in &runs[1..] {
        for name in ["alpha.csv", "plan.csv", "tracking.csv", "agents.csv"] {
            let x = std::fs::read(one.path().join(name)).unwrap();
            let y = std::fs::read(other.path().join(name)).unwrap();
            assert!(x == y, "{name}: --threads {t} differs from --threads 1");
        }
        assert_eq!(
            without_timing(json(one.path(), "summary.json")),
            without_timing(json(other.path(), "summary.json")),
            "summary.json: --threads {t}"
        );
    }
}

#[test]
fn zero_threads_is_bad_input() {
    let dir = tempdir();
    let o = run(&["sim", "--duration", "1", "--threads", "0", "--out", dir.path().to_str().unwrap()]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("--threads"), "{}", stderr(&o));
}
