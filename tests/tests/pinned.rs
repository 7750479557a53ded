//! The paper run's first 20 s, pinned by hash (issue 12): `mlcd sim --duration 20` and the
//! lockstep swarm `mlcd run --duration 20` must write exactly these `alpha.csv`, `plan.csv`,
//! `tracking.csv` and `agents.csv`. Any change to the numbers (planner, formation, vehicle
//! model, controller, recorder format) shows here; a change that is meant to alter them
//! updates [`PINNED`] and says why in its commit.

use mlcd_tests::swarm;
use mlcd_tests::{code, run, stderr, tempdir};
use sha2::{Digest, Sha256};
use std::path::Path;
use std::time::Duration;

/// sha256 of each CSV of the paper scenario's first 20 s (recorded from main at 51d0100).
const PINNED: [(&str, &str); 4] = [
    ("alpha.csv", "31da61d720146b76dd59097eed4bd7bf53fb3e259f02afd318b4c2b880a1d52a"),
    ("plan.csv", "b9448b33d4ec05ecb447e5a626f309002fdad3129bcb8f385eb3372b807d832e"),
    ("tracking.csv", "b5e6e6c6a345ca1f184c8085bdc049131cf5136a1cc88241e879ae53b0ff4114"),
    ("agents.csv", "ba88075a076a43e176ea8f320dafc5bdd98e7c0a9c2eafb09435a19ed733df56"),
];

fn sha256_hex(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Every file whose hash differs, with both hashes (all of them, not only the first).
fn assert_pinned(dir: &Path, what: &str) {
    let wrong: Vec<String> = PINNED
        .iter()
        .filter_map(|(name, want)| {
            let got = sha256_hex(&dir.join(name));
            (got != *want).then(|| format!("{name}: sha256 {got}, pinned {want}"))
        })
        .collect();
    assert!(wrong.is_empty(), "{what}: the paper run's first 20 s changed:\n{}", wrong.join("\n"));
}

#[test]
fn sim_paper_first_20_s_csvs_match_their_pinned_hashes() {
    let dir = tempdir();
    let o = run(&["sim", "--duration", "20", "--no-figures", "--out", dir.path().to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_pinned(dir.path(), "mlcd sim --duration 20");
}

#[test]
fn lockstep_run_paper_first_20_s_csvs_match_their_pinned_hashes() {
    let (ipc, dir) = (tempdir(), tempdir());
    let args =
        ["run", "--duration", "20", "--clock", "lockstep", "--no-figures", "--out", dir.path().to_str().unwrap()];
    let o = swarm::run_guarded(ipc.path(), &args, Duration::from_secs(300));
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_pinned(dir.path(), "mlcd run --duration 20 (lockstep)");
}
