//! What the run hands the recorder thread, and the JSON of the numeric and log channels.
//!
//! A [`Frame`] is an owned copy of one logged tick (a few kB for 67 agents): building it is
//! the only work the run's own thread does; encoding, compression and I/O happen on the
//! recorder thread.

use mlcd_common::telemetry::VehicleSample;
use std::fmt::Write;

/// How a vehicle is drawn and reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VehicleState {
    /// Following its desired jet.
    #[default]
    Flying,
    /// Its controller reported a fault this tick.
    Faulted,
    /// Its node is dead and not restarted (its vehicle holds the last jet it was given).
    Dead,
    /// Its node died and a replacement is starting.
    Restarting,
}

impl VehicleState {
    /// The word in `/agents/state.state[i]`.
    pub fn name(self) -> &'static str {
        match self {
            VehicleState::Flying => "flying",
            VehicleState::Faulted => "faulted",
            VehicleState::Dead => "dead",
            VehicleState::Restarting => "restarting",
        }
    }
}

/// Per-tick latency of a swarm run (µs), as `summary.json`'s `latency_us` aggregates it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TickLatency {
    /// Per layer: planner publish → the layer's last agent published.
    pub layer_us: Vec<f64>,
    /// Per layer: the largest hop (an agent's publish − its latest input's publish).
    pub hop_us: Vec<f64>,
    /// Planner publish → physics had every jet.
    pub end_to_end_us: f64,
}

/// One logged tick.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// Planner tick.
    pub k: u64,
    /// t_k (s).
    pub t: f64,
    /// The QP's α (α order, core last).
    pub alpha_raw: Vec<f64>,
    /// The smoothed α the leaders fly.
    pub alpha: Vec<f64>,
    /// s(t_k).
    pub s: [f64; 3],
    /// QP solve time (µs).
    pub solve_us: f64,
    /// `solved`, or `held` while a dead planner's α is held.
    pub planner_status: &'static str,
    /// Every vehicle (dense order).
    pub vehicles: Vec<VehicleSample>,
    /// Their states.
    pub states: Vec<VehicleState>,
    /// Team max tracking error (m).
    pub err_max: f64,
    /// Team mean tracking error (m).
    pub err_mean: f64,
    /// Smallest distance between two vehicles (m).
    pub min_distance: f64,
    /// Swarm runs: latency of this tick.
    pub latency: Option<TickLatency>,
}

/// `foxglove.Log` levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// 2.
    Info,
    /// 3.
    Warning,
    /// 4.
    Error,
}

impl Level {
    fn number(self) -> u8 {
        match self {
            Level::Info => 2,
            Level::Warning => 3,
            Level::Error => 4,
        }
    }
}

/// One log message: a fault, a detection, a recovery.
#[derive(Debug, Clone, PartialEq)]
pub struct LogLine {
    /// Simulated time it refers to (s).
    pub t: f64,
    /// Severity.
    pub level: Level,
    /// Who reports it (`broker`, `physics`, `agent-12`, …).
    pub name: String,
    /// The text.
    pub message: String,
}

/// Nanoseconds of simulated time `t` (the log time of every message).
pub fn ns(t: f64) -> u64 {
    if t.is_finite() && t > 0.0 {
        (t * 1e9).round() as u64
    } else {
        0
    }
}

/// A number in JSON (`null` when not finite), shortest round-trip form.
pub fn num(s: &mut String, x: f64) {
    if x.is_finite() {
        let _ = write!(s, "{x:e}");
    } else {
        s.push_str("null");
    }
}

/// A number in JSON with `prec` decimals (`null` when not finite).
///
/// `round(|x|·10^prec)` is written as integer digits with the decimal point put in: the same
/// text as `format!("{x:.prec$}")` except, rarely, in the last digit of an exact tie (the
/// formatter rounds the binary value exactly), and without the sign of a value that rounds
/// to zero. The formatter's exact algorithm (Grisu with a bignum Dragon fallback) was most
/// of the recorder's CPU time (issue 14: every pose is three of these); numbers whose
/// scaled value is 10¹² or more (where the product loses the digit) still go through it.
pub fn fixed(s: &mut String, x: f64, prec: usize) {
    const POW: [u64; 10] = [1, 10, 100, 1_000, 10_000, 100_000, 1_000_000, 10_000_000, 100_000_000, 1_000_000_000];
    if !x.is_finite() {
        s.push_str("null");
        return;
    }
    if let Some(&p) = POW.get(prec) {
        let scaled = (x.abs() * p as f64).round();
        if scaled < 1e12 {
            let v = scaled as u64;
            if x < 0.0 && v != 0 {
                s.push('-');
            }
            let _ = write!(s, "{}", v / p);
            if prec > 0 {
                let _ = write!(s, ".{:0prec$}", v % p);
            }
            return;
        }
    }
    let _ = write!(s, "{x:.prec$}");
}

/// `{"sec":…,"nsec":…}`.
pub fn time(s: &mut String, ns: u64) {
    let _ = write!(s, "{{\"sec\":{},\"nsec\":{}}}", ns / 1_000_000_000, ns % 1_000_000_000);
}

/// A JSON string literal.
pub fn string(s: &mut String, text: &str) {
    s.push_str(&serde_json::Value::String(text.to_string()).to_string());
}

fn array(s: &mut String, xs: impl IntoIterator<Item = f64>) {
    s.push('[');
    for (i, x) in xs.into_iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        num(s, x);
    }
    s.push(']');
}

/// Opens an object with its time: `{"t":t`.
fn open(s: &mut String, t: f64) {
    s.push_str("{\"t\":");
    num(s, t);
}

/// `,"name":` (the names are plain identifiers: nothing to escape).
fn key(s: &mut String, name: &str) {
    s.push_str(",\"");
    s.push_str(name);
    s.push_str("\":");
}

/// `,"name":x`.
fn field(s: &mut String, name: &str, x: f64) {
    key(s, name);
    num(s, x);
}

/// `,"name":[x,…]`.
fn field_array(s: &mut String, name: &str, xs: impl IntoIterator<Item = f64>) {
    key(s, name);
    array(s, xs);
}

/// `/tracking`.
pub fn tracking(s: &mut String, fr: &Frame) {
    open(s, fr.t);
    field(s, "err_max", fr.err_max);
    field(s, "err_mean", fr.err_mean);
    field(s, "min_distance", fr.min_distance);
    s.push('}');
}

/// `/alpha`.
pub fn alpha(s: &mut String, fr: &Frame) {
    open(s, fr.t);
    field_array(s, "raw", fr.alpha_raw.iter().copied());
    field_array(s, "smoothed", fr.alpha.iter().copied());
    s.push('}');
}

/// `/triangles`: σ_min(Q_j) (eq. 29) of the smoothed α, λ_j and the margin.
pub fn triangles(s: &mut String, t: f64, sigma: &[f64], lambda: &[f64]) {
    open(s, t);
    field_array(s, "sigma_min", sigma.iter().copied());
    field_array(s, "lambda", lambda.iter().copied());
    field_array(s, "margin", sigma.iter().zip(lambda).map(|(a, b)| a - b));
    s.push('}');
}

/// `/planner`.
pub fn planner(s: &mut String, fr: &Frame) {
    open(s, fr.t);
    field(s, "solve_us", fr.solve_us);
    s.push_str(",\"status\":");
    string(s, fr.planner_status);
    s.push('}');
}

/// `/latency`.
pub fn latency(s: &mut String, t: f64, l: &TickLatency) {
    open(s, t);
    field_array(s, "layer_us", l.layer_us.iter().copied());
    field_array(s, "hop_us", l.hop_us.iter().copied());
    field(s, "end_to_end_us", l.end_to_end_us);
    s.push('}');
}

/// `/agents/pose` or `/agents/desired`: a `foxglove.PosesInFrame` in frame `world`, one
/// pose per vehicle (`pick` its actual or desired position; identity orientation: the record
/// carries positions only).
pub fn poses(s: &mut String, log_ns: u64, vehicles: &[VehicleSample], pick: impl Fn(&VehicleSample) -> [f64; 3]) {
    s.push_str("{\"timestamp\":");
    time(s, log_ns);
    s.push_str(",\"frame_id\":\"world\",\"poses\":[");
    for (i, v) in vehicles.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        s.push_str("{\"position\":");
        vec3(s, pick(v));
        s.push_str(",\"orientation\":{\"x\":0,\"y\":0,\"z\":0,\"w\":1}}");
    }
    s.push_str("]}");
}

/// `/agents/state`: an array per field, one entry per vehicle (ids in `ids`).
pub fn agent_states(s: &mut String, t: f64, ids: &[u32], vehicles: &[VehicleSample], states: &[VehicleState]) {
    open(s, t);
    s.push_str(",\"ids\":[");
    for (i, id) in ids.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        let _ = write!(s, "{id}");
    }
    s.push(']');
    field_array(s, "error", vehicles.iter().map(|v| v.err));
    s.push_str(",\"thrust\":[");
    for (i, v) in vehicles.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        fixed(s, v.thrust, 6);
    }
    s.push_str("],\"rotors\":[");
    for (i, v) in vehicles.iter().enumerate() {
        s.push_str(if i > 0 { ",[" } else { "[" });
        for (j, w) in v.rotors.iter().enumerate() {
            if j > 0 {
                s.push(',');
            }
            fixed(s, *w, 4);
        }
        s.push(']');
    }
    s.push_str("],\"faults\":[");
    for (i, v) in vehicles.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        let _ = write!(s, "{}", v.faults);
    }
    s.push_str("],\"state\":[");
    for i in 0..vehicles.len() {
        if i > 0 {
            s.push(',');
        }
        let _ = write!(s, "\"{}\"", states.get(i).copied().unwrap_or_default().name());
    }
    s.push_str("]}");
}

/// `foxglove.Log` (`/log`, `/faults/detections`).
pub fn log(s: &mut String, l: &LogLine) {
    s.push_str("{\"timestamp\":");
    time(s, ns(l.t));
    let _ = write!(s, ",\"level\":{},\"message\":", l.level.number());
    string(s, &l.message);
    s.push_str(",\"name\":");
    string(s, &l.name);
    s.push_str(",\"file\":\"\",\"line\":0}");
}

/// `{"x":…,"y":…,"z":…}` at 0.1 mm.
pub fn vec3(s: &mut String, p: [f64; 3]) {
    fixed_object(s, &["x", "y", "z"], &p, 4);
}

/// `{"k0":v0,"k1":v1,…}`, each value with `digits` decimals ([`fixed`]); the keys are plain
/// identifiers (nothing to escape).
pub fn fixed_object(s: &mut String, keys: &[&str], values: &[f64], digits: usize) {
    for (i, (k, &v)) in keys.iter().zip(values).enumerate() {
        s.push_str(if i == 0 { "{\"" } else { ",\"" });
        s.push_str(k);
        s.push_str("\":");
        fixed(s, v, digits);
    }
    s.push('}');
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_point_numbers_match_the_formatter_to_the_last_digit() {
        let mut x = 0.123_456_789_f64;
        let mut differ = 0;
        for i in 0..20_000 {
            // A spread of magnitudes and signs, from 1e-6 to 1e9.
            x = (x * 7.31 + 0.917).fract();
            let v = (x - 0.5) * 10f64.powi((i % 16) - 6);
            for prec in [0, 1, 3, 4, 6] {
                let mut ours = String::new();
                fixed(&mut ours, v, prec);
                let theirs = format!("{v:.prec$}");
                let (a, b): (f64, f64) = (ours.parse().unwrap(), theirs.parse().unwrap());
                let tol = 1.01 * 10f64.powi(-(prec as i32)) + 1e-15 * b.abs();
                assert!((a - b).abs() <= tol, "{v} at {prec}: {ours} vs {theirs}");
                // Only a tie in the last digit or a negative zero may differ.
                differ += usize::from(ours != theirs && !(a == 0.0 && b == 0.0));
            }
        }
        assert!(differ <= 20, "{differ} of 100 000 numbers differ from the formatter");
        let mut s = String::new();
        fixed(&mut s, -2.5e20, 4);
        fixed(&mut s, f64::NAN, 4);
        fixed(&mut s, -1.23456, 4);
        assert_eq!(s, format!("{:.4}null-1.2346", -2.5e20));
    }

    #[test]
    fn every_message_is_valid_json_even_with_non_finite_numbers() {
        let v = VehicleSample { err: f64::NAN, thrust: 4.5, rotors: [620.0; 4], ..VehicleSample::default() };
        let fr = Frame {
            t: 1.5,
            alpha_raw: vec![1.0, f64::INFINITY],
            alpha: vec![1.0, 0.0],
            planner_status: "solved",
            err_max: 1e-5,
            ..Frame::default()
        };
        let mut out = Vec::new();
        let mut s = String::new();
        tracking(&mut s, &fr);
        out.push(std::mem::take(&mut s));
        alpha(&mut s, &fr);
        out.push(std::mem::take(&mut s));
        triangles(&mut s, 1.5, &[0.5, 0.6], &[0.4, 0.4]);
        out.push(std::mem::take(&mut s));
        planner(&mut s, &fr);
        out.push(std::mem::take(&mut s));
        latency(&mut s, 1.5, &TickLatency { layer_us: vec![10.0], hop_us: vec![5.0], end_to_end_us: 20.0 });
        out.push(std::mem::take(&mut s));
        let w = VehicleSample { pos: [1.0, -2.0, 3.0], ..v };
        poses(&mut s, 1_500_000_000, &[v, w], |v| v.pos);
        out.push(std::mem::take(&mut s));
        agent_states(&mut s, 1.5, &[4, 9], &[w, v], &[VehicleState::Flying, VehicleState::Dead]);
        out.push(std::mem::take(&mut s));
        log(
            &mut s,
            &LogLine { t: 2.0, level: Level::Error, name: "broker".into(), message: "agent \"7\" killed".into() },
        );
        out.push(std::mem::take(&mut s));
        for m in &out {
            let v: serde_json::Value = serde_json::from_str(m).unwrap_or_else(|e| panic!("{m}: {e}"));
            assert!(v.is_object(), "{m}");
        }
        let p: serde_json::Value = serde_json::from_str(&out[5]).unwrap();
        assert_eq!(p["timestamp"]["sec"], 1);
        assert_eq!(p["timestamp"]["nsec"], 500_000_000);
        assert_eq!(p["poses"][1]["position"]["y"], -2.0);
        assert_eq!(p["poses"].as_array().map(Vec::len), Some(2));
        let st: serde_json::Value = serde_json::from_str(&out[6]).unwrap();
        assert!(st["error"][1].is_null());
        assert_eq!(st["ids"], serde_json::json!([4, 9]));
        assert_eq!(st["state"], serde_json::json!(["flying", "dead"]));
        assert_eq!(st["rotors"][1], serde_json::json!([620.0, 620.0, 620.0, 620.0]));
        assert_eq!(st["thrust"][0], 4.5);
        let a: serde_json::Value = serde_json::from_str(&out[1]).unwrap();
        assert!(a["raw"][1].is_null());
        let l: serde_json::Value = serde_json::from_str(&out[7]).unwrap();
        assert_eq!(l["level"], 4);
        assert_eq!(l["message"], "agent \"7\" killed");
    }
}
