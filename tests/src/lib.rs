//! Shared helpers for the end-to-end tests: find (or build) the real `mlcd` binary and run it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `mlcd` binary of this build: `target/<profile>/mlcd`, next to the test executable's
/// `deps/` directory. `cargo test --workspace` builds it (the broker package is under test);
/// when it is missing (`cargo test -p mlcd-tests` on a fresh tree) it is built here, once.
/// (It is not rebuilt unconditionally: a plain `cargo build` resolves features without the
/// dev-dependencies and would relink a different binary on every test run.)
pub fn mlcd() -> PathBuf {
    static BUILT: std::sync::Once = std::sync::Once::new();
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test> → target/<profile>
    let profile_dir = exe.parent().and_then(Path::parent).map(Path::to_path_buf).unwrap_or_default();
    let bin = profile_dir.join("mlcd");
    BUILT.call_once(|| {
        if bin.exists() {
            return;
        }
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
        cmd.args(["build", "-p", "mlcd-broker", "--bin", "mlcd"]);
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("cargo must be runnable to build the mlcd binary");
        assert!(status.success(), "building the mlcd binary failed");
    });
    bin
}

/// Runs `mlcd ARGS…` to completion.
pub fn run(args: &[&str]) -> Output {
    Command::new(mlcd()).args(args).output().expect("the mlcd binary must start")
}

/// Exit code of an output (−1 when killed by a signal).
pub fn code(o: &Output) -> i32 {
    o.status.code().unwrap_or(-1)
}

/// Standard error as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Standard output as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A fresh temporary directory, removed when dropped.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new().prefix("mlcd-test-").tempdir().expect("a temporary directory")
}

/// Reads and parses `dir/name` as JSON.
pub fn json(dir: &Path, name: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

/// A summary without its timing fields (wall time, real-time factor, solve and latency times,
/// mode and process facts): what must be equal between two runs of the same scenario.
pub fn without_timing(mut v: serde_json::Value) -> serde_json::Value {
    const TIMING: &[&str] = &[
        "wall_s",
        "rtf",
        "solve_us",
        "latency_us",
        "mode",
        "clock",
        "processes",
        "threads",
        "startup_s",
        "nodes",
        "runtime",
    ];
    fn strip(v: &mut serde_json::Value) {
        if let serde_json::Value::Object(m) = v {
            for k in TIMING {
                m.remove(*k);
            }
            for (_, x) in m.iter_mut() {
                strip(x);
            }
        }
    }
    strip(&mut v);
    v
}
