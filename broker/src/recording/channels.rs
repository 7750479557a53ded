//! The channels of a recording: topic, schema name, JSON Schema, and how often each is written.
//!
//! Every message is JSON (`message_encoding = "json"`) with a JSON Schema
//! (`schema_encoding = "jsonschema"`). The Foxglove well-known schemas are recognised by their
//! name (`foxglove.SceneUpdate`, `foxglove.PoseInFrame`, `foxglove.Log`), so Foxglove's 3D, Plot
//! and Log panels show them without configuration; the numeric channels are plain objects
//! (`mlcd.*`) that the Plot panel reads by message path, e.g. `/agent/67/state.error`.
//!
//! The schemas below are written for this project and describe exactly the fields we emit.
//! They follow the Foxglove schema reference (field names, `{sec, nsec}` times, enum numbers).

/// One channel of the recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Channel {
    /// Topic (`/scene`, `/agent/67/pose`, …).
    pub topic: String,
    /// Schema name (`foxglove.SceneUpdate`, `mlcd.Alpha`, …).
    pub schema_name: &'static str,
    /// The JSON Schema text.
    pub schema: &'static str,
}

/// What a channel holds, in the order of [`Channels::list`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    /// `/scene`: the 3D scene of one logged tick.
    Scene,
    /// `/tracking`: team tracking error and min distance.
    Tracking,
    /// `/alpha`: α raw (QP) and smoothed.
    Alpha,
    /// `/triangles`: σ_min(Q_j) and λ_j per triangle.
    Triangles,
    /// `/planner`: solve time and status.
    Planner,
    /// `/latency`: per layer and per hop (swarm runs only).
    Latency,
    /// `/log`: faults, detections by the broker, recoveries, controller faults.
    Log,
    /// `/faults/detections`: when each node acted on each fault (known at the end of a run).
    Detections,
    /// `/agents/pose`: every agent's actual position.
    Poses,
    /// `/agents/desired`: every agent's desired position.
    Desired,
    /// `/agents/state`: every agent's error, thrust, rotor speeds, faults and state.
    States,
}

/// The channel list of a run. Channel `i` of [`Channels::list`] has the recording-wide id
/// `i + 1` (MCAP channel ids and WebSocket channel ids alike).
#[derive(Debug, Clone)]
pub struct Channels {
    list: Vec<Channel>,
}

impl Default for Channels {
    fn default() -> Self {
        Self::new()
    }
}

impl Channels {
    /// Every channel of a run (the same list for every team: the agents are arrays).
    pub fn new() -> Self {
        let list = vec![
            ch("/scene", "foxglove.SceneUpdate", SCENE_UPDATE),
            ch("/tracking", "mlcd.Tracking", TRACKING),
            ch("/alpha", "mlcd.Alpha", ALPHA),
            ch("/triangles", "mlcd.Triangles", TRIANGLES),
            ch("/planner", "mlcd.Planner", PLANNER),
            ch("/latency", "mlcd.Latency", LATENCY),
            ch("/log", "foxglove.Log", LOG),
            ch("/faults/detections", "foxglove.Log", LOG),
            ch("/agents/pose", "foxglove.PosesInFrame", POSES_IN_FRAME),
            ch("/agents/desired", "foxglove.PosesInFrame", POSES_IN_FRAME),
            ch("/agents/state", "mlcd.AgentStates", AGENT_STATES),
        ];
        Self { list }
    }

    /// Every channel, in id order (id = index + 1).
    pub fn list(&self) -> &[Channel] {
        &self.list
    }

    /// The index of `topic` in [`Channels::list`].
    pub fn index(&self, topic: Topic) -> usize {
        match topic {
            Topic::Scene => 0,
            Topic::Tracking => 1,
            Topic::Alpha => 2,
            Topic::Triangles => 3,
            Topic::Planner => 4,
            Topic::Latency => 5,
            Topic::Log => 6,
            Topic::Detections => 7,
            Topic::Poses => 8,
            Topic::Desired => 9,
            Topic::States => 10,
        }
    }
}

fn ch(topic: &str, schema_name: &'static str, schema: &'static str) -> Channel {
    Channel { topic: topic.to_string(), schema_name, schema }
}

/// `foxglove.SceneUpdate` (the parts used: spheres, cubes, lines, triangles).
pub const SCENE_UPDATE: &str = r##"{"title":"foxglove.SceneUpdate","type":"object","$defs":{
"Time":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},
"Vector3":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},
"Quaternion":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}},
"Pose":{"type":"object","properties":{"position":{"$ref":"#/$defs/Vector3"},"orientation":{"$ref":"#/$defs/Quaternion"}}},
"Color":{"type":"object","properties":{"r":{"type":"number"},"g":{"type":"number"},"b":{"type":"number"},"a":{"type":"number"}}},
"Shape":{"type":"object","properties":{"pose":{"$ref":"#/$defs/Pose"},"size":{"$ref":"#/$defs/Vector3"},"color":{"$ref":"#/$defs/Color"}}},
"Line":{"type":"object","properties":{"type":{"type":"integer","description":"0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},"pose":{"$ref":"#/$defs/Pose"},"thickness":{"type":"number"},"scale_invariant":{"type":"boolean"},"points":{"type":"array","items":{"$ref":"#/$defs/Vector3"}},"color":{"$ref":"#/$defs/Color"},"colors":{"type":"array","items":{"$ref":"#/$defs/Color"}},"indices":{"type":"array","items":{"type":"integer"}}}},
"Triangles":{"type":"object","properties":{"pose":{"$ref":"#/$defs/Pose"},"points":{"type":"array","items":{"$ref":"#/$defs/Vector3"}},"color":{"$ref":"#/$defs/Color"},"colors":{"type":"array","items":{"$ref":"#/$defs/Color"}},"indices":{"type":"array","items":{"type":"integer"}}}},
"Entity":{"type":"object","properties":{"timestamp":{"$ref":"#/$defs/Time"},"frame_id":{"type":"string"},"id":{"type":"string"},"lifetime":{"$ref":"#/$defs/Time"},"frame_locked":{"type":"boolean"},"metadata":{"type":"array","items":{"type":"object","properties":{"key":{"type":"string"},"value":{"type":"string"}}}},
"arrows":{"type":"array"},"cubes":{"type":"array","items":{"$ref":"#/$defs/Shape"}},"spheres":{"type":"array","items":{"$ref":"#/$defs/Shape"}},"cylinders":{"type":"array"},"lines":{"type":"array","items":{"$ref":"#/$defs/Line"}},"triangles":{"type":"array","items":{"$ref":"#/$defs/Triangles"}},"texts":{"type":"array"},"models":{"type":"array"}}}},
"properties":{"deletions":{"type":"array"},"entities":{"type":"array","items":{"$ref":"#/$defs/Entity"}}}}"##;

/// `foxglove.PosesInFrame`: one pose per agent, in dense order.
pub const POSES_IN_FRAME: &str = r##"{"title":"foxglove.PosesInFrame","type":"object","$defs":{
"Vector3":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},
"Quaternion":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}},
"properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},
"poses":{"type":"array","description":"one per agent, in the order of /agents/state.ids","items":{"type":"object","properties":{"position":{"$ref":"#/$defs/Vector3"},"orientation":{"$ref":"#/$defs/Quaternion"}}}}}}"##;

/// `foxglove.Log`.
pub const LOG: &str = r##"{"title":"foxglove.Log","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"level":{"type":"integer","description":"0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
"message":{"type":"string"},"name":{"type":"string"},"file":{"type":"string"},"line":{"type":"integer","minimum":0}}}"##;

/// `mlcd.Tracking`.
pub const TRACKING: &str = r##"{"title":"mlcd.Tracking","type":"object","properties":{
"t":{"type":"number","description":"simulated time (s)"},"err_max":{"type":"number","description":"max ‖p_desired − p‖ over the team (m)"},
"err_mean":{"type":"number","description":"mean tracking error (m)"},"min_distance":{"type":"number","description":"smallest distance between two vehicles (m)"}}}"##;

/// `mlcd.Alpha`.
pub const ALPHA: &str = r##"{"title":"mlcd.Alpha","type":"object","properties":{"t":{"type":"number"},
"raw":{"type":"array","items":{"type":"number"},"description":"the QP's α per primary leader (core last, 0)"},
"smoothed":{"type":"array","items":{"type":"number"},"description":"the prefiltered α the leaders fly"}}}"##;

/// `mlcd.Triangles`.
pub const TRIANGLES: &str = r##"{"title":"mlcd.Triangles","type":"object","properties":{"t":{"type":"number"},
"sigma_min":{"type":"array","items":{"type":"number"},"description":"σ_min(Q_j) of the smoothed α per triangle (eq. 29)"},
"lambda":{"type":"array","items":{"type":"number"},"description":"λ_j per triangle"},
"margin":{"type":"array","items":{"type":"number"},"description":"σ_min − λ_j"}}}"##;

/// `mlcd.Planner`.
pub const PLANNER: &str = r##"{"title":"mlcd.Planner","type":"object","properties":{"t":{"type":"number"},
"solve_us":{"type":"number","description":"wall time of the QP solve (µs)"},"status":{"type":"string","description":"solved | held (planner down, α held)"}}}"##;

/// `mlcd.Latency`.
pub const LATENCY: &str = r##"{"title":"mlcd.Latency","type":"object","properties":{"t":{"type":"number"},
"layer_us":{"type":"array","items":{"type":"number"},"description":"planner publish → layer L's last agent published (µs)"},
"hop_us":{"type":"array","items":{"type":"number"},"description":"largest hop of layer L: an agent's publish − its latest input's publish (µs)"},
"end_to_end_us":{"type":"number","description":"planner publish → physics had every jet (µs)"}}}"##;

/// `mlcd.AgentStates`: an array per field, one entry per agent (dense order, `ids`).
pub const AGENT_STATES: &str = r##"{"title":"mlcd.AgentStates","type":"object","properties":{"t":{"type":"number"},
"ids":{"type":"array","items":{"type":"integer"},"description":"agent id of each entry (the order of every array here and of /agents/pose, /agents/desired)"},
"error":{"type":"array","items":{"type":"number"},"description":"‖p_desired − p‖ per agent (m)"},
"thrust":{"type":"array","items":{"type":"number"},"description":"thrust per agent (N)"},
"rotors":{"type":"array","items":{"type":"array","items":{"type":"number"}},"description":"rotor speeds ω1..ω4 per agent (rad/s)"},
"faults":{"type":"array","items":{"type":"integer"},"description":"controller faults this tick per agent"},
"state":{"type":"array","items":{"type":"string"},"description":"flying | faulted | dead | restarting, per agent"}}}"##;
