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
    /// The word in `/agent/ID/state.state`.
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
pub fn fixed(s: &mut String, x: f64, prec: usize) {
    if x.is_finite() {
        let _ = write!(s, "{x:.prec$}");
    } else {
        s.push_str("null");
    }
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

/// `/tracking`.
pub fn tracking(s: &mut String, fr: &Frame) {
    s.push_str("{\"t\":");
    num(s, fr.t);
    s.push_str(",\"err_max\":");
    num(s, fr.err_max);
    s.push_str(",\"err_mean\":");
    num(s, fr.err_mean);
    s.push_str(",\"min_distance\":");
    num(s, fr.min_distance);
    s.push('}');
}

/// `/alpha`.
pub fn alpha(s: &mut String, fr: &Frame) {
    s.push_str("{\"t\":");
    num(s, fr.t);
    s.push_str(",\"raw\":");
    array(s, fr.alpha_raw.iter().copied());
    s.push_str(",\"smoothed\":");
    array(s, fr.alpha.iter().copied());
    s.push('}');
}

/// `/triangles`: σ_min(Q_j) (eq. 29) of the smoothed α, λ_j and the margin.
pub fn triangles(s: &mut String, t: f64, sigma: &[f64], lambda: &[f64]) {
    s.push_str("{\"t\":");
    num(s, t);
    s.push_str(",\"sigma_min\":");
    array(s, sigma.iter().copied());
    s.push_str(",\"lambda\":");
    array(s, lambda.iter().copied());
    s.push_str(",\"margin\":");
    array(s, sigma.iter().zip(lambda).map(|(a, b)| a - b));
    s.push('}');
}

/// `/planner`.
pub fn planner(s: &mut String, fr: &Frame) {
    s.push_str("{\"t\":");
    num(s, fr.t);
    s.push_str(",\"solve_us\":");
    num(s, fr.solve_us);
    s.push_str(",\"status\":");
    string(s, fr.planner_status);
    s.push('}');
}

/// `/latency`.
pub fn latency(s: &mut String, t: f64, l: &TickLatency) {
    s.push_str("{\"t\":");
    num(s, t);
    s.push_str(",\"layer_us\":");
    array(s, l.layer_us.iter().copied());
    s.push_str(",\"hop_us\":");
    array(s, l.hop_us.iter().copied());
    s.push_str(",\"end_to_end_us\":");
    num(s, l.end_to_end_us);
    s.push('}');
}

/// `/agent/ID/pose` or `/agent/ID/desired`: a `foxglove.PoseInFrame` in frame `world`
/// (identity orientation: the record carries positions only).
pub fn pose(s: &mut String, log_ns: u64, p: [f64; 3]) {
    s.push_str("{\"timestamp\":");
    time(s, log_ns);
    s.push_str(",\"frame_id\":\"world\",\"pose\":{\"position\":");
    vec3(s, p);
    s.push_str(",\"orientation\":{\"x\":0,\"y\":0,\"z\":0,\"w\":1}}}");
}

/// `/agent/ID/state`.
pub fn agent_state(s: &mut String, t: f64, v: &VehicleSample, state: VehicleState) {
    s.push_str("{\"t\":");
    num(s, t);
    s.push_str(",\"error\":");
    num(s, v.err);
    s.push_str(",\"thrust\":");
    fixed(s, v.thrust, 6);
    s.push_str(",\"rotors\":[");
    for (i, w) in v.rotors.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        fixed(s, *w, 4);
    }
    let _ = write!(s, "],\"faults\":{},\"state\":\"{}\"}}", v.faults, state.name());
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
    s.push_str("{\"x\":");
    fixed(s, p[0], 4);
    s.push_str(",\"y\":");
    fixed(s, p[1], 4);
    s.push_str(",\"z\":");
    fixed(s, p[2], 4);
    s.push('}');
}

#[cfg(test)]
mod tests {
    use super::*;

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
        pose(&mut s, 1_500_000_000, [1.0, -2.0, 3.0]);
        out.push(std::mem::take(&mut s));
        agent_state(&mut s, 1.5, &v, VehicleState::Dead);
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
        assert_eq!(p["pose"]["position"]["y"], -2.0);
        let st: serde_json::Value = serde_json::from_str(&out[6]).unwrap();
        assert!(st["error"].is_null());
        assert_eq!(st["state"], "dead");
        let a: serde_json::Value = serde_json::from_str(&out[1]).unwrap();
        assert!(a["raw"][1].is_null());
        let l: serde_json::Value = serde_json::from_str(&out[7]).unwrap();
        assert_eq!(l["level"], 4);
        assert_eq!(l["message"], "agent \"7\" killed");
    }
}
