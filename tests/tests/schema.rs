//! `mlcd schema NAME` (issue 12): every JSON file mlcd writes validates against the JSON
//! Schema the binary prints for it, checked with a real validator (the `jsonschema` crate);
//! a deliberately broken copy of each file is rejected, so the schemas constrain something.
//!
//! The files are real: a short `mlcd sim` (with `run.mcap`), `mlcd plan`, a lockstep
//! `mlcd run` (process mode), `mlcd bench sim`, `mlcd bench faults` (one kill, realtime),
//! `mlcd bench faults --sweep` (one random case) and `mlcd bench latency` (event-driven only).

use mlcd_tests::swarm;
use mlcd_tests::{code, json, run, stderr, stdout, tempdir};
use serde_json::Value;
use std::path::Path;
use std::time::Duration;

const GUARD: Duration = Duration::from_secs(300);

/// The schema `mlcd schema NAME` prints.
fn schema(name: &str) -> Value {
    let o = run(&["schema", name]);
    assert_eq!(code(&o), 0, "mlcd schema {name}: {}", stderr(&o));
    serde_json::from_str(&stdout(&o)).unwrap_or_else(|e| panic!("mlcd schema {name} prints no json: {e}"))
}

/// Every violation of `instance` against `schema`, as text (empty: valid).
fn violations(schema: &Value, instance: &Value) -> Vec<String> {
    let v = jsonschema::validator_for(schema).unwrap_or_else(|e| panic!("not a valid JSON Schema: {e}"));
    v.iter_errors(instance).map(|e| format!("{}: {e}", e.instance_path())).collect()
}

/// `dir/file` validates against `mlcd schema NAME`; `break_it` makes a copy that must not.
fn check(name: &str, dir: &Path, file: &str, break_it: impl FnOnce(&mut Value)) {
    let s = schema(name);
    let v = json(dir, file);
    let errors = violations(&s, &v);
    assert!(errors.is_empty(), "{file} does not validate against `mlcd schema {name}`:\n{}", errors.join("\n"));
    let mut broken = v.clone();
    break_it(&mut broken);
    assert_ne!(broken, v, "the broken copy of {file} must differ");
    assert!(!violations(&s, &broken).is_empty(), "a broken {file} validates against `mlcd schema {name}`");
}

fn obj(v: &mut Value) -> &mut serde_json::Map<String, Value> {
    v.as_object_mut().expect("a json object")
}

#[test]
fn sim_and_plan_files_validate_against_their_schemas() {
    let (sim, plan) = (tempdir(), tempdir());
    let o = run(&["sim", "--duration", "5", "--no-figures", "--out", sim.path().to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(json(sim.path(), "summary.json")["runtime"]["recording"].is_object(), "the sim recorded run.mcap");
    check("summary", sim.path(), "summary.json", |v| {
        obj(v).remove("vehicle_ticks");
    });
    check("summary", sim.path(), "summary.json", |v| v["agents"] = "sixty-seven".into());
    check("summary", sim.path(), "summary.json", |v| v["formation"]["triangles"][0] = serde_json::json!([1, 2]));
    check("plan", sim.path(), "plan.json", |v| v["ticks"] = (-1).into());
    let o = run(&["plan", "--duration", "5", "--out", plan.path().to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    check("plan", plan.path(), "plan.json", |v| {
        obj(v).remove("bounds");
    });
}

#[test]
fn run_files_validate_against_their_schemas() {
    let (ipc, out) = (tempdir(), tempdir());
    let args = ["run", "--duration", "5", "--no-figures", "--out", out.path().to_str().unwrap()];
    let o = swarm::run_guarded(ipc.path(), &args, GUARD);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    check("summary", out.path(), "summary.json", |v| v["runtime"]["complete"] = "yes".into());
    check("summary", out.path(), "summary.json", |v| {
        obj(&mut v["latency_us"]).remove("end_to_end");
    });
    check("services", out.path(), "services.json", |v| v["pids"][0]["pid"] = (-5).into());
}

#[test]
fn bench_reports_validate_against_their_schemas() {
    let (ipc, out) = (tempdir(), tempdir());
    let dir = |d: &str| out.path().join(d).to_str().unwrap().to_string();
    let bench = |args: &[&str]| {
        let o = swarm::run_guarded(ipc.path(), args, GUARD);
        assert_eq!(code(&o), 0, "mlcd {args:?}: {}", stderr(&o));
    };
    bench(&["bench", "sim", "--duration", "2", "--repeat", "1", "--out", &dir("sim")]);
    check("bench-sim", &out.path().join("sim"), "bench-sim.json", |v| v["wall"]["p50"] = Value::Null);
    bench(&["bench", "faults", "--duration", "4", "--kills", "1", "--out", &dir("faults")]);
    check("bench-faults", &out.path().join("faults"), "bench-faults.json", |v| {
        obj(v).remove("detection_latency_ms");
    });
    bench(&[
        "bench",
        "faults",
        "--sweep",
        "--random",
        "1",
        "--seeds",
        "1",
        "--jobs",
        "1",
        "--duration",
        "11",
        "--out",
        &dir("sweep"),
    ]);
    let sweep = out.path().join("sweep");
    assert_eq!(json(&sweep, "bench-faults-sweep.json")["cases"].as_array().map(Vec::len), Some(1));
    check("bench-faults-sweep", &sweep, "bench-faults-sweep.json", |v| v["cases"][0]["result"]["exit"] = 1.5.into());
    bench(&["bench", "latency", "--duration", "2", "--samples", "50", "--no-poll", "--out", &dir("latency")]);
    check("bench-latency", &out.path().join("latency"), "bench-latency.json", |v| {
        obj(&mut v["swarm"][0]).remove("latency_us");
    });
    bench(&["bench", "scale", "--agents", "13", "--duration", "1", "--realtime-duration", "0", "--out", &dir("scale")]);
    check("bench-scale", &out.path().join("scale"), "bench-scale.json", |v| v["rows"][0]["agents"] = "13".into());
}

#[test]
fn an_unknown_schema_name_is_bad_input() {
    let o = run(&["schema", "nope"]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("nope") && stderr(&o).contains("summary"), "{}", stderr(&o));
}
