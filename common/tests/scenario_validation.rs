//! Every validation error a scenario can have is reported with a message that names the file,
//! the agent or field, and what is wrong — never a panic.

use mlcd_common::formation::Formation;
use mlcd_common::scenario::{Scenario, ScenarioError, HELIX67_TOML};

const FILE: &str = "bad.toml";

/// Parses, validates and builds the formation, as `load::load` does.
fn check(text: &str) -> Result<(), ScenarioError> {
    let sc = Scenario::from_toml(text, FILE)?;
    mlcd_common::load::validate(&sc)?;
    Formation::new(&sc)?;
    Ok(())
}

/// The helix67 text with one `from` replaced by `to` (the replacement must apply exactly once).
fn helix_with(from: &str, to: &str) -> String {
    assert_eq!(HELIX67_TOML.matches(from).count(), 1, "fixture `{from}` must occur once");
    HELIX67_TOML.replacen(from, to, 1)
}

/// Asserts that `text` is rejected with a message containing every one of `needles`.
fn rejects(text: &str, needles: &[&str]) {
    let err = check(text).expect_err("scenario should be rejected");
    let msg = err.to_string();
    assert!(msg.starts_with(FILE), "message should name the file: {msg}");
    for n in needles {
        assert!(msg.contains(n), "message `{msg}` should mention `{n}`");
    }
}

const AGENT14: &str = "id = 14\nlayer = 3\nleaders = [8, 7, 1]\nweights = [0.6, 0.2, 0.2]\nreference = [10, 2, -0.2]\n";

#[test]
fn the_paper_scenario_is_valid() {
    check(HELIX67_TOML).expect("helix67 must load");
    let sc = Scenario::from_toml(HELIX67_TOML, "helix67").unwrap();
    let f = Formation::new(&sc).unwrap();
    assert_eq!(f.len(), 67);
    assert_eq!(f.n_pl(), 7);
    assert_eq!(f.n_layers, 3);
    assert_eq!(f.triangles.len(), 6);
    // Every follower is strictly inside exactly one triangle.
    for (i, cells) in f.cells_of.iter().enumerate() {
        if f.layer[i] == 3 {
            assert_eq!(cells.len(), 1, "follower {} in cells {cells:?}", f.ids[i]);
            assert!(f.bary[i].iter().filter(|w| **w > 1e-12).count() == 3, "follower {} strictly inside", f.ids[i]);
        }
    }
}

#[test]
fn unknown_field_is_rejected() {
    rejects(&helix_with("duration = 1000.0", "duration = 1000.0\ndurration = 5.0"), &["durration"]);
}

#[test]
fn unknown_agent_referenced_is_rejected() {
    rejects(
        &helix_with(AGENT14, &AGENT14.replace("[8, 7, 1]", "[99, 7, 1]")),
        &["agent 14", "leader 99", "not an agent"],
    );
}

#[test]
fn leader_not_in_previous_layer_is_rejected() {
    // Agent 15 is a layer-3 follower; make it a leader of follower 14 (same layer).
    rejects(
        &helix_with(AGENT14, &AGENT14.replace("[8, 7, 1]", "[15, 7, 1]")),
        &["agent 14", "leader 15", "previous layer"],
    );
}

#[test]
fn negative_weight_is_rejected() {
    let bad = AGENT14.replace("[0.6, 0.2, 0.2]", "[1.2, -0.4, 0.2]");
    rejects(&helix_with(AGENT14, &bad), &["agent 14", "-0.4", "negative"]);
}

#[test]
fn weights_not_summing_to_one_are_rejected() {
    let bad = AGENT14.replace("[0.6, 0.2, 0.2]", "[0.6, 0.2, 0.3]");
    rejects(&helix_with(AGENT14, &bad), &["agent 14", "sum to 1.1", "not 1"]);
}

#[test]
fn duplicate_id_is_rejected() {
    rejects(&helix_with(AGENT14, &AGENT14.replace("id = 14", "id = 15")), &["agent 15", "duplicate"]);
}

#[test]
fn agent_without_leaders_is_rejected() {
    let bad = "id = 14\nlayer = 3\nreference = [10, 2, -0.2]\n";
    rejects(&helix_with(AGENT14, bad), &["agent 14", "no leaders"]);
}

#[test]
fn cycles_are_rejected() {
    // 14 → 15 and 15 → 14.
    let text = helix_with(AGENT14, &AGENT14.replace("[8, 7, 1]", "[15, 7, 1]"));
    let a15 = "id = 15\nlayer = 3\nleaders = [8, 7, 1]";
    assert_eq!(text.matches(a15).count(), 1);
    let text = text.replacen(a15, "id = 15\nlayer = 3\nleaders = [14, 7, 1]", 1);
    rejects(&text, &["cycle", "14", "15"]);
}

#[test]
fn non_finite_numbers_are_rejected() {
    rejects(&helix_with(AGENT14, &AGENT14.replace("[10, 2, -0.2]", "[nan, 2, -0.2]")), &["agent 14", "non-finite"]);
    rejects(&helix_with("omega = 0.01", "omega = inf"), &["trajectory.omega", "finite"]);
    rejects(&helix_with("delta = 0.1", "delta = nan"), &["safety.delta"]);
}

#[test]
fn degenerate_triangle_is_rejected() {
    // Put leader 2 on the line through the core and leader 1.
    rejects(
        &helix_with("reference = [10.0, 10.0, 1.0]", "reference = [10.0, 0.0, -0.5]"),
        &["triangle 1", "degenerate"],
    );
}

#[test]
fn agent_outside_its_cell_is_rejected() {
    // A reference that disagrees with the β row puts the agent outside its cell.
    rejects(
        &helix_with(AGENT14, &AGENT14.replace("[10, 2, -0.2]", "[30, 2, -0.2]")),
        &["agent 14", "outside its cell"],
    );
    // Leaders from two different triangles: 1 and 3 are not adjacent.
    let bad = AGENT14.replace("[8, 7, 1]", "[1, 3, 7]").replace("reference = [10, 2, -0.2]\n", "");
    rejects(&helix_with(AGENT14, &bad), &["agent 14", "outside every triangle cell"]);
}

#[test]
fn empty_alpha_box_is_rejected() {
    rejects(&helix_with("alpha_min = 0.6", "alpha_min = 6.0"), &["safety.alpha_min", "alpha_max", "empty"]);
}

#[test]
fn non_positive_duration_and_rates_are_rejected() {
    rejects(&helix_with("duration = 1000.0", "duration = 0.0"), &["scenario.duration", "> 0"]);
    rejects(&helix_with("rate_hz = 10.0", "rate_hz = -1.0"), &["planner.rate_hz", "> 0"]);
    rejects(&helix_with("log_hz = 0.5", "log_hz = 0.0"), &["runtime.log_hz", "> 0"]);
    rejects(&helix_with("step = 0.01", "step = 0.0"), &["vehicle.step", "> 0"]);
    rejects(&helix_with("step = 0.01", "step = 0.03"), &["vehicle.step", "must divide"]);
}

#[test]
fn malformed_toml_names_the_file() {
    rejects("[scenario\nname = 1", &[]);
}

#[test]
fn a_missing_file_is_an_io_error_naming_it() {
    let err = mlcd_common::load::load(Some(std::path::Path::new("/nonexistent/x.toml"))).expect_err("no file");
    assert!(err.to_string().contains("/nonexistent/x.toml"), "{err}");
}
