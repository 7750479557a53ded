//! Reading a run directory: CSV tables by column name, and the few json fields the figures use.
//!
//! Tolerance rules: an absent file is `None` (its figures are skipped with a note); a file
//! that is present must parse, and every error names the file and, for CSV, the line; for
//! json, the field.
//!
//! The json is deserialised with the output types of [`crate::output`] where the figures need
//! a whole part (`formation`: [`FormationSummary`], a fault's target: [`FaultTarget`]); the
//! figures read any json file of a run (`summary.json` of `mlcd sim` / `mlcd run`, else
//! `plan.json` of `mlcd plan`), so every field they use is optional ([`InfoFile`]).

use super::FigureError;
use crate::output::summary::{ControllerFaultEvent, FaultTarget, FormationSummary};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A CSV file held column by column.
#[derive(Debug, Clone)]
pub struct Table {
    /// Where it was read from.
    pub path: PathBuf,
    names: Vec<String>,
    cols: Vec<Vec<f64>>,
}

impl Table {
    /// Reads `path`; `Ok(None)` if it does not exist. Every cell must be a number (`NaN` and
    /// `inf` are accepted); an empty file is a table with no columns and no rows.
    pub fn read(path: &Path) -> Result<Option<Table>, FigureError> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(FigureError::Read { path: path.to_path_buf(), source: e }),
        };
        Self::parse(path, &text).map(Some)
    }

    /// Parses CSV text read from `path` (the path is only used in messages).
    pub fn parse(path: &Path, text: &str) -> Result<Table, FigureError> {
        let err = |line: u64, message: String| FigureError::Csv { path: path.to_path_buf(), line, message };
        let mut rdr = csv::ReaderBuilder::new().has_headers(true).trim(csv::Trim::All).from_reader(text.as_bytes());
        let header = rdr.headers().map_err(|e| err(csv_line(&e), format!("unreadable header: {e}")))?.clone();
        let names: Vec<String> = header.iter().map(str::to_string).collect();
        for (i, n) in names.iter().enumerate() {
            if n.is_empty() {
                return Err(err(1, format!("header column {} has no name", i + 1)));
            }
            if names[..i].contains(n) {
                return Err(err(1, format!("header names column `{n}` twice")));
            }
        }
        let mut cols = vec![Vec::new(); names.len()];
        for rec in rdr.records() {
            let rec = rec.map_err(|e| err(csv_line(&e), csv_message(&e)))?;
            let line = rec.position().map_or(0, |p| p.line());
            // The reader rejects rows whose length differs from the header's.
            for ((cell, name), col) in rec.iter().zip(&names).zip(&mut cols) {
                let v: f64 =
                    cell.parse().map_err(|_| err(line, format!("column `{name}`: `{cell}` is not a number")))?;
                col.push(v);
            }
        }
        Ok(Table { path: path.to_path_buf(), names, cols })
    }

    /// The column called `name`, if the header has it.
    pub fn col(&self, name: &str) -> Option<&[f64]> {
        self.names.iter().position(|n| n == name).map(|i| self.cols[i].as_slice())
    }

    /// Number of data rows.
    pub fn rows(&self) -> usize {
        self.cols.first().map_or(0, Vec::len)
    }

    /// The columns named `<prefix><k>` for k = 1, 2, … as (k, column), sorted by k.
    pub fn indexed(&self, prefix: &str) -> Vec<(usize, &[f64])> {
        let mut v: Vec<(usize, &[f64])> = self
            .names
            .iter()
            .zip(&self.cols)
            .filter_map(|(n, c)| n.strip_prefix(prefix)?.parse::<usize>().ok().map(|k| (k, c.as_slice())))
            .collect();
        v.sort_by_key(|(k, _)| *k);
        v
    }

    /// The file's name for notes (`alpha.csv`).
    pub fn file_name(&self) -> String {
        file_name(&self.path)
    }
}

/// The last component of a path, for messages.
pub fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into_owned())
}

fn csv_line(e: &csv::Error) -> u64 {
    e.position().map_or(1, |p| p.line())
}

fn csv_message(e: &csv::Error) -> String {
    match e.kind() {
        csv::ErrorKind::UnequalLengths { expected_len, len, .. } => {
            format!("row has {len} fields but the header has {expected_len}")
        }
        csv::ErrorKind::Utf8 { .. } => "row is not valid UTF-8".to_string(),
        _ => e.to_string(),
    }
}

/// A value given once for every leader or once per leader.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum PerLeader {
    /// The same for all.
    All(f64),
    /// One per boundary leader, in α order.
    Each(Vec<f64>),
}

impl PerLeader {
    /// The value for 0-based α index `k`.
    pub fn at(&self, k: usize) -> Option<f64> {
        match self {
            PerLeader::All(v) => Some(*v),
            PerLeader::Each(v) => v.get(k).copied(),
        }
    }
}

/// One agent of the json's `formation.agents`.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentInfo {
    /// Agent id.
    pub id: u32,
    /// Layer (1 = primary leaders).
    pub layer: u32,
}

/// An injected fault.
#[derive(Debug, Clone, PartialEq)]
pub struct Fault {
    /// Simulated time of injection (s).
    pub at: f64,
    /// A short label: the fault's kind (if given) and target.
    pub label: String,
    /// The agent it targeted, if an agent.
    pub agent: Option<u32>,
    /// The animation's label: `kill agent 3`, `kill planner`, `fault ?`.
    pub flash: String,
}

/// Latency percentiles (µs) of one stage, in the order the json gives them.
#[derive(Debug, Clone, PartialEq)]
pub struct Latency {
    /// `layer_1`, …, `end_to_end`.
    pub stage: String,
    /// (`p50`, value), (`p90`, value), …
    pub values: Vec<(String, f64)>,
}

/// The fields of a run's json file the figures read, each optional (`null` is absent).
#[derive(Debug, Deserialize)]
struct InfoFile {
    #[serde(default)]
    lambda: Option<Vec<f64>>,
    #[serde(default)]
    collision_distance: Option<f64>,
    #[serde(default)]
    delta: Option<f64>,
    #[serde(default)]
    alpha_bounds: Option<BoundsFile>,
    #[serde(default)]
    formation: Option<FormationSummary>,
    #[serde(default)]
    faults: Option<Vec<FaultMark>>,
    #[serde(default)]
    latency_us: Option<BTreeMap<String, Stage>>,
    #[serde(default)]
    rate_hz: Option<f64>,
    #[serde(default)]
    controller_fault_events: Option<Vec<ControllerFaultEvent>>,
}

/// `alpha_bounds`: per leader, or one value for all.
#[derive(Debug, Deserialize)]
struct BoundsFile {
    min: PerLeader,
    max: PerLeader,
}

/// What the figures mark of a fault ([`crate::output::summary::FaultRecord`] has more).
#[derive(Debug, Deserialize)]
struct FaultMark {
    injected_at: f64,
    #[serde(default)]
    target: Option<FaultTarget>,
    #[serde(default, alias = "type")]
    kind: Option<String>,
}

/// One entry of `latency_us`: percentiles of a stage (`end_to_end`), or a group of stages by
/// layer (`mlcd run`'s `layers`, `hop`: [`crate::output::summary::RunLatency`]).
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum Stage {
    Stats(BTreeMap<String, Option<f64>>),
    Group(BTreeMap<String, BTreeMap<String, Option<f64>>>),
}

/// The json fields the figures use (`summary.json` of a sim/run, else `plan.json`).
#[derive(Debug, Clone, Default)]
pub struct Info {
    /// The file read, if any.
    pub path: Option<PathBuf>,
    /// λ_j, the lower bound on σ_min(Q_j) per triangle (eq. 29).
    pub lambda: Option<Vec<f64>>,
    /// 2ε (m).
    pub collision_distance: Option<f64>,
    /// δ, the tracking-error bound (eq. 28), if the run states it.
    pub delta: Option<f64>,
    /// The α box (eqs. 30–31).
    pub alpha_bounds: Option<(PerLeader, PerLeader)>,
    /// `formation.agents`.
    pub agents: Vec<AgentInfo>,
    /// `formation.triangles` as agent ids (core, l, m).
    pub triangles: Vec<[u32; 3]>,
    /// `faults`.
    pub faults: Vec<Fault>,
    /// `latency_us`, layers in numeric order, then `end_to_end`, then anything else.
    pub latency: Vec<Latency>,
    /// Planner rate (Hz), if the file states it.
    pub rate_hz: Option<f64>,
    /// `controller_fault_events` as (tick, agent id).
    pub controller_faults: Vec<(u64, u32)>,
}

impl Info {
    /// Reads the first of `summary.json`, `plan.json` that exists in `dir`.
    pub fn read(dir: &Path) -> Result<Info, FigureError> {
        for name in ["summary.json", "plan.json"] {
            let path = dir.join(name);
            match std::fs::read_to_string(&path) {
                Ok(text) => return Self::parse(&path, &text),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(FigureError::Read { path, source: e }),
            }
        }
        Ok(Info::default())
    }

    /// Parses json text read from `path`; an error names the field (`formation.agents[3].id`)
    /// or, when the text is not json, the line and column.
    pub fn parse(path: &Path, text: &str) -> Result<Info, FigureError> {
        let bad = |message: String| FigureError::Json { path: path.to_path_buf(), message };
        let mut de = serde_json::Deserializer::from_str(text);
        let file: InfoFile = serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let field = e.path().to_string();
            let inner = e.into_inner();
            if inner.is_syntax() || inner.is_eof() || field == "." {
                bad(format!("not a valid run file: {inner}"))
            } else {
                bad(format!("field `{field}`: {inner}"))
            }
        })?;
        let mut info = Info {
            path: Some(path.to_path_buf()),
            lambda: file.lambda,
            collision_distance: file.collision_distance,
            delta: file.delta,
            alpha_bounds: file.alpha_bounds.map(|b| (b.min, b.max)),
            rate_hz: file.rate_hz,
            controller_faults: file.controller_fault_events.into_iter().flatten().map(|e| (e.tick, e.agent)).collect(),
            ..Info::default()
        };
        if let Some(f) = file.formation {
            info.agents = f.agents.iter().map(|a| AgentInfo { id: a.id, layer: a.layer }).collect();
            info.triangles = f.triangles;
        }
        for m in file.faults.into_iter().flatten() {
            let agent = match &m.target {
                Some(FaultTarget::Agent(id)) => Some(*id),
                _ => None,
            };
            let who = match &m.target {
                Some(FaultTarget::Agent(id)) => format!("agent {id}"),
                Some(FaultTarget::Node(name)) => name.clone(),
                None => "?".into(),
            };
            let flash = format!("{} {who}", m.kind.as_deref().unwrap_or("fault"));
            let target = m.target.map(|t| match t {
                FaultTarget::Agent(id) => id.to_string(),
                FaultTarget::Node(name) => name,
            });
            let label = match (m.kind, target) {
                (Some(k), Some(t)) => format!("{k} {t}"),
                (None, Some(t)) => format!("fault {t}"),
                (Some(k), None) => k,
                (None, None) => "fault".into(),
            };
            info.faults.push(Fault { at: m.injected_at, label, agent, flash });
        }
        // Stages are maps of percentiles; `mlcd run` groups them (`layers.1`, `hop.2`): a
        // group becomes `layer_1`, `hop_2`, …
        let mut stages: Vec<Latency> = Vec::new();
        let values = |p: BTreeMap<String, Option<f64>>| -> Vec<(String, f64)> {
            let mut v: Vec<(String, f64)> = p
                .into_iter()
                .filter(|(name, _)| name != "count" && name != "mean")
                .filter_map(|(name, x)| x.map(|x| (name, x)))
                .collect();
            v.sort_by_key(|(n, _)| percentile_rank(n));
            v
        };
        for (stage, entry) in file.latency_us.into_iter().flatten() {
            match entry {
                Stage::Group(g) if !g.is_empty() => {
                    let prefix = if stage == "layers" { "layer" } else { stage.as_str() };
                    for (k, p) in g {
                        stages.push(Latency { stage: format!("{prefix}_{k}"), values: values(p) });
                    }
                }
                Stage::Group(_) => stages.push(Latency { stage, values: Vec::new() }),
                Stage::Stats(p) => stages.push(Latency { stage, values: values(p) }),
            }
        }
        stages.sort_by_key(|s| stage_rank(&s.stage));
        info.latency = stages;
        Ok(info)
    }

    /// Layer of each agent id from `formation.agents`.
    pub fn layers(&self) -> BTreeMap<u32, u32> {
        self.agents.iter().map(|a| (a.id, a.layer)).collect()
    }

    /// The json's file name for notes.
    pub fn file_name(&self) -> String {
        self.path.as_deref().map_or_else(|| "summary.json/plan.json".into(), file_name)
    }
}

/// Sort key of a percentile name: `p50` < `p90` < `p99` < `p999` < `max`, others last.
fn percentile_rank(name: &str) -> (u8, u64, String) {
    match name {
        "min" => (0, 0, String::new()),
        "max" => (2, 0, String::new()),
        _ => match name.strip_prefix('p').and_then(|d| d.parse::<u64>().ok()) {
            // p999 means 99.9: compare as the decimal fraction 0.<digits>.
            Some(_) => {
                let digits = &name[1..];
                let scaled = format!("{digits:0<6}").parse::<u64>().unwrap_or(u64::MAX);
                (1, scaled, String::new())
            }
            None => (3, 0, name.to_string()),
        },
    }
}

/// Sort key of a latency stage: `layer_1`, `layer_2`, …, then `end_to_end`, then others by name.
fn stage_rank(stage: &str) -> (u8, u64, String) {
    if let Some(k) = stage.strip_prefix("layer_").and_then(|d| d.parse::<u64>().ok()) {
        (0, k, String::new())
    } else if stage == "end_to_end" {
        (1, 0, String::new())
    } else {
        (2, 0, stage.to_string())
    }
}

/// Everything read from a run directory.
#[derive(Debug, Clone)]
pub struct Run {
    /// The directory.
    pub dir: PathBuf,
    /// `alpha.csv`.
    pub alpha: Option<Table>,
    /// `plan.csv`.
    pub plan: Option<Table>,
    /// `tracking.csv`.
    pub tracking: Option<Table>,
    /// `agents.csv`.
    pub agents: Option<Table>,
    /// `summary.json` or `plan.json`.
    pub info: Info,
}

impl Run {
    /// Reads every known file of `dir`. A missing or unlistable directory is an error; a
    /// missing file is `None`.
    pub fn load(dir: &Path) -> Result<Run, FigureError> {
        match std::fs::metadata(dir) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(FigureError::MissingDir { dir: dir.to_path_buf() })
            }
            Err(e) => return Err(FigureError::UnreadableDir { dir: dir.to_path_buf(), reason: e.to_string() }),
            Ok(m) if !m.is_dir() => {
                return Err(FigureError::UnreadableDir { dir: dir.to_path_buf(), reason: "not a directory".into() })
            }
            Ok(_) => {}
        }
        std::fs::read_dir(dir)
            .map_err(|e| FigureError::UnreadableDir { dir: dir.to_path_buf(), reason: e.to_string() })?;
        Ok(Run {
            dir: dir.to_path_buf(),
            alpha: Table::read(&dir.join("alpha.csv"))?,
            plan: Table::read(&dir.join("plan.csv"))?,
            tracking: Table::read(&dir.join("tracking.csv"))?,
            agents: Table::read(&dir.join("agents.csv"))?,
            info: Info::read(dir)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_reads_columns_by_name_and_index() {
        let t =
            Table::parse(Path::new("alpha.csv"), "t,alpha_2,alpha_1,alpha_10\n0,2,1,10\n0.1,2.5,1.5,NaN\n").unwrap();
        assert_eq!(t.rows(), 2);
        assert_eq!(t.col("t"), Some(&[0.0, 0.1][..]));
        let ks: Vec<usize> = t.indexed("alpha_").iter().map(|(k, _)| *k).collect();
        assert_eq!(ks, vec![1, 2, 10]);
        assert!(t.indexed("alpha_")[2].1[1].is_nan());
        assert!(t.col("missing").is_none());
    }

    #[test]
    fn table_error_names_file_line_and_column() {
        let e = Table::parse(Path::new("/r/plan.csv"), "t,p_x\n0,1\n0.1,oops\n").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("plan.csv:3"), "{msg}");
        assert!(msg.contains("`p_x`") && msg.contains("oops"), "{msg}");
        let e = Table::parse(Path::new("/r/plan.csv"), "t,p_x\n0,1\n0.1\n").unwrap_err();
        assert!(e.to_string().contains("plan.csv:3"), "{e}");
        assert!(e.to_string().contains("1 fields but the header has 2"), "{e}");
    }

    #[test]
    fn empty_csv_is_an_empty_table() {
        let t = Table::parse(Path::new("a.csv"), "").unwrap();
        assert_eq!(t.rows(), 0);
        assert!(t.col("t").is_none());
        let t = Table::parse(Path::new("a.csv"), "t,alpha_1\n").unwrap();
        assert_eq!(t.rows(), 0);
        assert_eq!(t.col("t"), Some(&[][..]));
    }

    #[test]
    fn header_without_names_or_with_duplicates_is_an_error() {
        for text in ["t,,x\n0,1,2\n", ",\n1,2\n", "t,t\n0,1\n"] {
            let e = Table::parse(Path::new("a.csv"), text).unwrap_err();
            assert!(e.to_string().starts_with("a.csv:"), "{e}");
        }
    }

    #[test]
    fn json_fields_are_read_and_sorted() {
        let text = r#"{"lambda":[0.5,0.6],"collision_distance":0.6,"alpha_bounds":{"min":0.6,"max":[5,4]},
            "formation":{"agents":[{"id":1,"layer":1,"reference":[1,0,0],"leaders":[]}],"triangles":[[7,1,2]]},
            "faults":[{"target":3,"injected_at":12.5,"kind":"kill"}],
            "latency_us":{"end_to_end":{"max":90,"p50":10},"layer_10":{"p999":7,"p99":5},"layer_2":{"p50":1}}}"#;
        let i = Info::parse(Path::new("summary.json"), text).unwrap();
        assert_eq!(i.lambda, Some(vec![0.5, 0.6]));
        assert_eq!(i.collision_distance, Some(0.6));
        let (lo, hi) = i.alpha_bounds.unwrap();
        assert_eq!((lo.at(3), hi.at(1), hi.at(2)), (Some(0.6), Some(4.0), None));
        assert_eq!(i.triangles, vec![[7, 1, 2]]);
        let kill = Fault { at: 12.5, label: "kill 3".into(), agent: Some(3), flash: "kill agent 3".into() };
        assert_eq!(i.faults, vec![kill]);
        let stages: Vec<&str> = i.latency.iter().map(|l| l.stage.as_str()).collect();
        assert_eq!(stages, vec!["layer_2", "layer_10", "end_to_end"]);
        let e2e: Vec<&str> = i.latency[2].values.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(e2e, vec!["p50", "max"]);
        let l10: Vec<&str> = i.latency[1].values.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(l10, vec!["p99", "p999"]);
    }

    #[test]
    fn json_with_a_wrong_type_names_the_field() {
        let e = Info::parse(Path::new("summary.json"), r#"{"lambda": "x"}"#).unwrap_err();
        assert!(e.to_string().contains("summary.json") && e.to_string().contains("`lambda`"), "{e}");
        let e = Info::parse(Path::new("plan.json"), "{\n\"a\": }").unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
    }
}
