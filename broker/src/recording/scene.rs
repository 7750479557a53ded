//! The 3D scene of one logged tick as a `foxglove.SceneUpdate` (frame `world`, metres).
//!
//! Entities (each replaced by the next update under the same id):
//! - `vehicles`: one sphere of diameter 2ε per vehicle at its actual position p_i, coloured
//!   by layer; a faulted controller is drawn red, a restarting node yellow, a dead node dark
//!   grey with a red cross;
//! - `desired`: a small cube at each desired position p_i,desired = Σ_j w_ij p_j (eq. 6/15);
//! - `cells`: the triangle cells (core, l, m) of the primary leaders' actual positions, edges
//!   and a translucent fill;
//! - `trajectory`: s(t) over the whole run (sampled once, ≤ 240 points), and a marker at s(t_k);
//! - `containment`: the ball ‖p − s(t)‖ ≤ a_max every vehicle must stay in.

use super::frame::{fixed, fixed_object, string, time, vec3, Frame, VehicleState};
use mlcd_common::formation::Formation;
use mlcd_common::scenario::Scenario;
use std::fmt::Write;

/// Layer colours (RGB), cycled.
pub const LAYER_COLOURS: [[f64; 3]; 6] = [
    [0.12, 0.47, 0.71],
    [1.00, 0.50, 0.05],
    [0.17, 0.63, 0.17],
    [0.58, 0.40, 0.74],
    [0.55, 0.34, 0.29],
    [0.89, 0.47, 0.76],
];

/// Colour of layer `l` (1-based).
pub fn layer_colour(l: u32) -> [f64; 3] {
    LAYER_COLOURS[(l.max(1) as usize - 1) % LAYER_COLOURS.len()]
}

/// Builds the scene of each frame; holds what does not change over a run.
#[derive(Debug, Clone)]
pub struct SceneBuilder {
    layers: Vec<u32>,
    epsilon: f64,
    a_max: f64,
    /// Dense indices (core, l, m) of each triangle.
    cells: Vec<[usize; 3]>,
    /// The `points` array of s(t), pre-rendered.
    trajectory: String,
    /// What never changes in a vehicle's shapes, pre-rendered ([`shape_tail`]): its sphere's
    /// size and colour per layer (flying) and per fault state, its cube's per layer.
    sphere_tails: Vec<String>,
    state_tails: [String; 3],
    cube_tails: Vec<String>,
}

const IDENTITY: &str = "{\"position\":{\"x\":0,\"y\":0,\"z\":0},\"orientation\":{\"x\":0,\"y\":0,\"z\":0,\"w\":1}}";

fn colour(s: &mut String, c: [f64; 3], a: f64) {
    fixed_object(s, &["r", "g", "b", "a"], &[c[0], c[1], c[2], a], 3);
}

fn pose_at(s: &mut String, p: [f64; 3]) {
    s.push_str("{\"position\":");
    vec3(s, p);
    s.push_str(",\"orientation\":{\"x\":0,\"y\":0,\"z\":0,\"w\":1}}");
}

fn shape(s: &mut String, p: [f64; 3], size: f64, c: [f64; 3], a: f64) {
    shape_with(s, p, &shape_tail(size, c, a));
}

/// The end of a shape after its pose: `,"size":…,"color":…}`.
fn shape_tail(size: f64, c: [f64; 3], a: f64) -> String {
    let mut s = String::from(",\"size\":");
    vec3(&mut s, [size; 3]);
    s.push_str(",\"color\":");
    colour(&mut s, c, a);
    s.push('}');
    s
}

/// A shape at `p` whose size and colour were pre-rendered ([`shape_tail`]).
fn shape_with(s: &mut String, p: [f64; 3], tail: &str) {
    s.push_str("{\"pose\":");
    pose_at(s, p);
    s.push_str(tail);
}

/// Which primitive arrays an entity has; the others are written empty.
#[derive(Default)]
struct Parts<'a> {
    spheres: &'a str,
    cubes: &'a str,
    lines: &'a str,
    triangles: &'a str,
}

fn entity(s: &mut String, log_ns: u64, id: &str, p: Parts<'_>) {
    s.push_str("{\"timestamp\":");
    time(s, log_ns);
    s.push_str(",\"frame_id\":\"world\",\"id\":");
    string(s, id);
    let _ = write!(
        s,
        ",\"lifetime\":{{\"sec\":0,\"nsec\":0}},\"frame_locked\":false,\"metadata\":[],\"arrows\":[],\
         \"cubes\":[{}],\"spheres\":[{}],\"cylinders\":[],\"lines\":[{}],\"triangles\":[{}],\"texts\":[],\"models\":[]}}",
        p.cubes, p.spheres, p.lines, p.triangles
    );
}

fn line(s: &mut String, kind: u8, thickness: f64, points: &str, c: [f64; 3], a: f64) {
    let _ = write!(s, "{{\"type\":{kind},\"pose\":{IDENTITY},\"thickness\":");
    fixed(s, thickness, 3);
    let _ = write!(s, ",\"scale_invariant\":true,\"points\":[{points}],\"color\":");
    colour(s, c, a);
    s.push_str(",\"colors\":[],\"indices\":[]}");
}

impl SceneBuilder {
    /// For a run of `sc` with formation `f`.
    pub fn new(sc: &Scenario, f: &Formation) -> Self {
        let n_pl = f.n_pl();
        let core = f.primary[n_pl - 1];
        let cells = f.triangles.iter().map(|t| [core, f.primary[t.l], f.primary[t.m]]).collect();
        let duration = sc.scenario.duration.max(0.0);
        let samples = 240usize;
        let mut trajectory = String::new();
        for i in 0..=samples {
            let t = duration * i as f64 / samples as f64;
            if i > 0 {
                trajectory.push(',');
            }
            vec3(&mut trajectory, sc.trajectory.jet(t).pos());
        }
        let eps = sc.safety.epsilon;
        let sphere_tails = LAYER_COLOURS.iter().map(|&c| shape_tail(2.0 * eps, c, 0.9)).collect();
        let cube_tails = LAYER_COLOURS.iter().map(|&c| shape_tail(0.5 * eps, c, 0.45)).collect();
        let state_tails =
            [[0.9, 0.05, 0.05], [0.95, 0.85, 0.1], [0.25, 0.25, 0.25]].map(|c| shape_tail(2.0 * eps, c, 1.0));
        Self {
            layers: f.layer.clone(),
            epsilon: eps,
            a_max: sc.safety.a_max,
            cells,
            trajectory,
            sphere_tails,
            state_tails,
            cube_tails,
        }
    }

    /// The colour slot of vehicle `i`'s layer ([`layer_colour`]).
    fn slot(&self, i: usize) -> usize {
        (self.layers.get(i).copied().unwrap_or(1).max(1) as usize - 1) % LAYER_COLOURS.len()
    }

    /// The `foxglove.SceneUpdate` JSON of `fr`, into `s`.
    pub fn build(&self, s: &mut String, log_ns: u64, fr: &Frame) {
        let mut spheres = String::with_capacity(160 * fr.vehicles.len());
        let mut cubes = String::with_capacity(160 * fr.vehicles.len());
        let mut crosses = String::new();
        for (i, v) in fr.vehicles.iter().enumerate() {
            let state = fr.states.get(i).copied().unwrap_or_default();
            let tail = match state {
                VehicleState::Flying => &self.sphere_tails[self.slot(i)],
                VehicleState::Faulted => &self.state_tails[0],
                VehicleState::Restarting => &self.state_tails[1],
                VehicleState::Dead => &self.state_tails[2],
            };
            if !spheres.is_empty() {
                spheres.push(',');
            }
            shape_with(&mut spheres, v.pos, tail);
            if !cubes.is_empty() {
                cubes.push(',');
            }
            shape_with(&mut cubes, v.des, &self.cube_tails[self.slot(i)]);
            if state == VehicleState::Dead {
                let r = 2.0 * self.epsilon;
                let p = v.pos;
                for (dx, dy) in [(r, r), (r, -r)] {
                    if !crosses.is_empty() {
                        crosses.push(',');
                    }
                    vec3(&mut crosses, [p[0] - dx, p[1] - dy, p[2]]);
                    crosses.push(',');
                    vec3(&mut crosses, [p[0] + dx, p[1] + dy, p[2]]);
                }
            }
        }
        let mut lines = String::new();
        if !crosses.is_empty() {
            line(&mut lines, 2, 4.0, &crosses, [0.9, 0.05, 0.05], 1.0);
        }
        // Cells: edges as a line list, faces as a triangle list.
        let mut edges = String::new();
        let mut faces = String::new();
        for c in &self.cells {
            let Some(p) = c.iter().map(|&i| fr.vehicles.get(i).map(|v| v.pos)).collect::<Option<Vec<_>>>() else {
                continue;
            };
            for (a, b) in [(0, 1), (1, 2), (2, 0)] {
                if !edges.is_empty() {
                    edges.push(',');
                }
                vec3(&mut edges, p[a]);
                edges.push(',');
                vec3(&mut edges, p[b]);
            }
            for q in &p {
                if !faces.is_empty() {
                    faces.push(',');
                }
                vec3(&mut faces, *q);
            }
        }
        let mut cell_lines = String::new();
        line(&mut cell_lines, 2, 2.0, &edges, [0.2, 0.2, 0.2], 0.8);
        let mut cell_faces = String::new();
        let _ = write!(cell_faces, "{{\"pose\":{IDENTITY},\"points\":[{faces}],\"color\":");
        colour(&mut cell_faces, [0.4, 0.6, 0.9], 0.12);
        cell_faces.push_str(",\"colors\":[],\"indices\":[]}");
        let mut traj = String::new();
        line(&mut traj, 0, 1.5, &self.trajectory, [0.1, 0.1, 0.1], 0.6);
        let mut marker = String::new();
        shape(&mut marker, fr.s, 0.6 * self.epsilon, [0.0, 0.0, 0.0], 1.0);
        let mut ball = String::new();
        shape(&mut ball, fr.s, 2.0 * self.a_max, [0.3, 0.6, 1.0], 0.06);

        s.push_str("{\"deletions\":[],\"entities\":[");
        entity(s, log_ns, "vehicles", Parts { spheres: &spheres, lines: &lines, ..Parts::default() });
        s.push(',');
        entity(s, log_ns, "desired", Parts { cubes: &cubes, ..Parts::default() });
        s.push(',');
        entity(s, log_ns, "cells", Parts { lines: &cell_lines, triangles: &cell_faces, ..Parts::default() });
        s.push(',');
        entity(s, log_ns, "trajectory", Parts { lines: &traj, spheres: &marker, ..Parts::default() });
        s.push(',');
        entity(s, log_ns, "containment", Parts { spheres: &ball, ..Parts::default() });
        s.push_str("]}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mlcd_common::telemetry::VehicleSample;

    #[test]
    fn the_paper_scene_is_json_with_one_sphere_per_vehicle_and_a_cross_per_dead_one() {
        let (sc, f) = mlcd_common::load::load(None).expect("paper scenario");
        let b = SceneBuilder::new(&sc, &f);
        let mut states = vec![VehicleState::Flying; f.len()];
        states[3] = VehicleState::Dead;
        let fr = Frame {
            t: 2.0,
            vehicles: (0..f.len())
                .map(|i| VehicleSample { pos: f.reference[i], des: f.reference[i], ..VehicleSample::default() })
                .collect(),
            states,
            ..Frame::default()
        };
        let mut s = String::new();
        b.build(&mut s, 2_000_000_000, &fr);
        let v: serde_json::Value = serde_json::from_str(&s).unwrap_or_else(|e| panic!("{e}: {s}"));
        let ents = v["entities"].as_array().expect("entities");
        let ids: Vec<&str> = ents.iter().filter_map(|e| e["id"].as_str()).collect();
        assert_eq!(ids, ["vehicles", "desired", "cells", "trajectory", "containment"]);
        assert_eq!(ents[0]["spheres"].as_array().map(Vec::len), Some(f.len()));
        assert_eq!(ents[0]["spheres"][0]["size"]["x"], 2.0 * sc.safety.epsilon);
        assert_eq!(ents[0]["lines"][0]["points"].as_array().map(Vec::len), Some(4), "one cross = 2 segments");
        assert_eq!(ents[1]["cubes"].as_array().map(Vec::len), Some(f.len()));
        assert_eq!(ents[2]["lines"][0]["points"].as_array().map(Vec::len), Some(6 * f.triangles.len()));
        assert_eq!(ents[2]["triangles"][0]["points"].as_array().map(Vec::len), Some(3 * f.triangles.len()));
        assert_eq!(ents[3]["lines"][0]["points"].as_array().map(Vec::len), Some(241));
        assert_eq!(ents[4]["spheres"][0]["size"]["x"], 2.0 * sc.safety.a_max);
        assert_eq!(ents[0]["timestamp"]["sec"], 2);
    }
}
