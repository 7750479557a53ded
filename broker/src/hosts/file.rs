//! `mlcd run --hosts FILE`: the hosts file and the placement of every node on a host.
//!
//! ```toml
//! placement = "auto"            # or "layer", or a table of agent-id ranges (below)
//! planner = "a"                 # optional: default the first host
//! physics = "a"                 # optional: default the first host
//! [[hosts]]
//! name = "a"
//! endpoint = "tcp/127.0.0.1:7447"
//! [[hosts]]
//! name = "b"
//! endpoint = "tcp/127.0.0.1:7448"
//! ```
//!
//! Ranges: `[placement.ranges]` maps a host to comma-separated agent ids and inclusive
//! ranges, e.g. `a = "1-19"`, `b = "20-40, 41, 42-67"`; every agent must be placed exactly once.
//!
//! Placement rules:
//! - `layer`: layer ℓ of L goes to host ⌊(ℓ − 1)·H / L⌋ of H (contiguous groups of layers,
//!   leaders first).
//! - `auto`: the *waker tree* — each led agent hangs under its first waker
//!   ([`Topology::wakers`], the leader whose publication completes its inputs), primary
//!   leaders are the roots — is walked depth-first (children in dense order) and the walk is
//!   cut into H consecutive pieces of ⌈N/H⌉ agents. A depth-first walk keeps every subtree
//!   contiguous, so at most H − 1 subtrees are split and a follower lands with the leader
//!   that wakes it; balanced sizes come from the equal cuts.

use anyhow::anyhow;
use mlcd_agents::gateway::{Sites, BROKER_SITE};
use mlcd_agents::Topology;
use mlcd_common::formation::Formation;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::CliError;

/// One `[[hosts]]` table.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct HostEntry {
    /// The host's name (its `mlcd host --name`).
    pub name: String,
    /// Its zenoh endpoint, e.g. `tcp/192.168.1.20:7447`.
    pub endpoint: String,
}

/// `placement = …`.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize)]
#[serde(untagged)]
enum PlacementRaw {
    Rule(String),
    Table { ranges: BTreeMap<String, String> },
}

#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    #[serde(default)]
    placement: Option<PlacementRaw>,
    #[serde(default)]
    planner: Option<String>,
    #[serde(default)]
    physics: Option<String>,
    #[serde(default)]
    hosts: Vec<HostEntry>,
}

/// How agents are spread over the hosts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Placement {
    /// Depth-first cuts of the waker tree (module doc).
    Auto,
    /// Contiguous groups of layers.
    Layer,
    /// Host → agent ids.
    Ranges(BTreeMap<String, Vec<u32>>),
}

impl Placement {
    /// Its name in `summary.json`.
    pub fn name(&self) -> &'static str {
        match self {
            Placement::Auto => "auto",
            Placement::Layer => "layer",
            Placement::Ranges(_) => "ranges",
        }
    }
}

/// A parsed hosts file.
#[derive(Debug, Clone)]
pub struct HostsFile {
    /// The file.
    pub path: PathBuf,
    /// The hosts in file order.
    pub hosts: Vec<HostEntry>,
    /// The placement.
    pub placement: Placement,
    /// The planner's host (index into `hosts`).
    pub planner: usize,
    /// Physics' host.
    pub physics: usize,
}

fn bad(path: &Path, field: &str, what: impl std::fmt::Display) -> CliError {
    CliError::bad(anyhow!("{}: {field}: {what}", path.display()))
}

/// Whether a host name can be part of a zenoh key expression and is not the broker's.
fn valid_name(n: &str) -> bool {
    !n.is_empty()
        && n != "broker"
        && n.len() <= 64
        && n.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
}

/// Parses `"1-19, 20, 22-30"` into ids.
fn parse_ids(s: &str) -> Option<Vec<u32>> {
    let mut v = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (u32, u32) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
                if a > b {
                    return None;
                }
                v.extend(a..=b);
            }
            None => v.push(part.parse().ok()?),
        }
    }
    Some(v)
}

impl HostsFile {
    /// Reads and checks a hosts file (every problem names the file and the field; exit 2).
    pub fn read(path: &Path) -> Result<Self, CliError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| CliError::bad(anyhow!("unable to read the hosts file {}: {e}", path.display())))?;
        Self::parse(path, &text)
    }

    /// Parses the text of a hosts file.
    pub fn parse(path: &Path, text: &str) -> Result<Self, CliError> {
        let raw: Raw = toml::from_str(text).map_err(|e| CliError::bad(anyhow!("{}: {e}", path.display())))?;
        if raw.hosts.is_empty() {
            return Err(bad(path, "hosts", "no [[hosts]] table: name at least one host"));
        }
        for (k, h) in raw.hosts.iter().enumerate() {
            if !valid_name(&h.name) {
                return Err(bad(
                    path,
                    &format!("hosts[{k}].name"),
                    format_args!("`{}` is not a host name (letters, digits, - _ . ; not `broker`)", h.name),
                ));
            }
            if raw.hosts[..k].iter().any(|o| o.name == h.name) {
                return Err(bad(path, &format!("hosts[{k}].name"), format_args!("host `{}` is listed twice", h.name)));
            }
            if !h.endpoint.starts_with("tcp/") || h.endpoint.len() <= 4 {
                return Err(bad(
                    path,
                    &format!("hosts[{k}].endpoint"),
                    format_args!("`{}` is not a zenoh TCP endpoint such as tcp/192.168.1.20:7447", h.endpoint),
                ));
            }
        }
        let host_index = |field: &str, n: &str| {
            raw.hosts
                .iter()
                .position(|h| h.name == n)
                .ok_or_else(|| bad(path, field, format_args!("unknown host `{n}` (not in [[hosts]])")))
        };
        let planner = raw.planner.as_deref().map(|n| host_index("planner", n)).transpose()?.unwrap_or(0);
        let physics = raw.physics.as_deref().map(|n| host_index("physics", n)).transpose()?.unwrap_or(0);
        let placement = match raw.placement {
            None => Placement::Auto,
            Some(PlacementRaw::Rule(r)) => match r.as_str() {
                "auto" => Placement::Auto,
                "layer" => Placement::Layer,
                other => {
                    return Err(bad(
                        path,
                        "placement",
                        format_args!("`{other}`: expected \"auto\", \"layer\" or a [placement.ranges] table"),
                    ))
                }
            },
            Some(PlacementRaw::Table { ranges }) => {
                let mut m = BTreeMap::new();
                for (host, spec) in ranges {
                    let field = format!("placement.ranges.{host}");
                    host_index(&field, &host)?;
                    let ids = parse_ids(&spec).ok_or_else(|| {
                        bad(path, &field, format_args!("`{spec}`: expected ids and ranges like \"1-19, 25\""))
                    })?;
                    m.insert(host, ids);
                }
                Placement::Ranges(m)
            }
        };
        Ok(Self { path: path.to_path_buf(), hosts: raw.hosts, placement, planner, physics })
    }

    /// Places every node: site 0 is the broker, site 1 + k host k.
    pub fn place(&self, f: &Formation) -> Result<Sites, CliError> {
        let h = self.hosts.len();
        let n = f.len();
        let host_of: Vec<usize> = match &self.placement {
            Placement::Layer => {
                let l = f.n_layers.max(1) as usize;
                (0..n).map(|i| ((f.layer[i] as usize).saturating_sub(1) * h / l).min(h - 1)).collect()
            }
            Placement::Auto => auto(f, h),
            Placement::Ranges(m) => {
                let mut at: Vec<Option<usize>> = vec![None; n];
                for (host, ids) in m {
                    let k = self.hosts.iter().position(|x| &x.name == host).unwrap_or(0);
                    let field = format!("placement.ranges.{host}");
                    for id in ids {
                        let Some(&i) = f.index.get(id) else {
                            return Err(bad(&self.path, &field, format_args!("agent {id} is not in the scenario")));
                        };
                        if let Some(o) = at[i] {
                            return Err(bad(
                                &self.path,
                                &field,
                                format_args!(
                                    "agent {id} is placed on `{}` and on `{host}`: ranges overlap",
                                    self.hosts[o].name
                                ),
                            ));
                        }
                        at[i] = Some(k);
                    }
                }
                let missing: Vec<String> = (0..n).filter(|&i| at[i].is_none()).map(|i| f.ids[i].to_string()).collect();
                if !missing.is_empty() {
                    return Err(bad(
                        &self.path,
                        "placement.ranges",
                        format_args!("agents placed nowhere: {}", missing.join(", ")),
                    ));
                }
                at.into_iter().map(|x| x.unwrap_or(0)).collect()
            }
        };
        let mut names = vec!["broker".to_string()];
        names.extend(self.hosts.iter().map(|x| x.name.clone()));
        Ok(Sites {
            names,
            agent: host_of.into_iter().map(|k| k + 1).collect(),
            planner: self.planner + 1,
            physics: self.physics + 1,
        })
    }
}

/// `auto`: depth-first cuts of the waker tree (module doc).
fn auto(f: &Formation, h: usize) -> Vec<usize> {
    let n = f.len();
    let topo = Topology::new(f);
    let mut children = vec![Vec::new(); n];
    let mut roots = Vec::new();
    for i in 0..n {
        match topo.wakers[i].first().or(f.rows[i].leaders.first()) {
            Some(&p) if f.alpha_index[i].is_none() => children[p].push(i),
            _ => roots.push(i),
        }
    }
    let mut order = Vec::with_capacity(n);
    let mut stack: Vec<usize> = roots.into_iter().rev().collect();
    while let Some(i) = stack.pop() {
        order.push(i);
        stack.extend(children[i].iter().rev());
    }
    let per = n.div_ceil(h.max(1)).max(1);
    let mut host_of = vec![0; n];
    for (k, &i) in order.iter().enumerate() {
        host_of[i] = (k / per).min(h - 1);
    }
    host_of
}

/// The leader → follower edges whose ends are on different sites: (leader id, follower id).
pub fn crossing_edges(f: &Formation, sites: &Sites) -> Vec<(u32, u32)> {
    let mut v = Vec::new();
    for (i, row) in f.rows.iter().enumerate() {
        for &l in &row.leaders {
            if sites.agent[l] != sites.agent[i] {
                v.push((f.ids[l], f.ids[i]));
            }
        }
    }
    v
}

/// Whether the broker's site holds no node (it never does: nodes run on hosts).
pub fn broker_holds_no_node(sites: &Sites) -> bool {
    !sites.node_sites().contains(&BROKER_SITE)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
placement = "auto"
[[hosts]]
name = "a"
endpoint = "tcp/127.0.0.1:7447"
[[hosts]]
name = "b"
endpoint = "tcp/127.0.0.1:7448"
"#;

    fn file(text: &str) -> Result<HostsFile, CliError> {
        HostsFile::parse(Path::new("hosts.toml"), text)
    }

    #[test]
    fn the_issues_minimal_file_places_every_agent_on_two_balanced_hosts() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let h = file(MINIMAL).unwrap();
        assert_eq!(h.placement, Placement::Auto);
        let s = h.place(&f).unwrap();
        assert!(broker_holds_no_node(&s));
        assert_eq!((s.planner, s.physics), (1, 1));
        let on_a = s.agent.iter().filter(|&&x| x == 1).count();
        assert_eq!(on_a, f.len().div_ceil(2));
        // A led agent sits with the leader that wakes it unless its subtree was cut: far
        // fewer waker edges cross than by layer (where every follower's does), and fewer
        // leader → follower edges in all.
        let topo = Topology::new(&f);
        let split = |s: &Sites| {
            (0..f.len())
                .filter(|&i| {
                    f.alpha_index[i].is_none() && topo.wakers[i].first().is_some_and(|&w| s.agent[w] != s.agent[i])
                })
                .count()
        };
        let by_layer = file(&MINIMAL.replace("\"auto\"", "\"layer\"")).unwrap().place(&f).unwrap();
        assert!(2 * split(&s) < split(&by_layer), "auto split {} waker edges, layer {}", split(&s), split(&by_layer));
        assert!(crossing_edges(&f, &s).len() < crossing_edges(&f, &by_layer).len());
    }

    #[test]
    fn layer_placement_puts_leaders_first() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let s = file(&MINIMAL.replace("\"auto\"", "\"layer\"")).unwrap().place(&f).unwrap();
        for i in 0..f.len() {
            assert_eq!(s.agent[i], if f.layer[i] == f.n_layers { 2 } else { 1 }, "agent {}", f.ids[i]);
        }
    }

    #[test]
    fn ranges_must_cover_every_agent_once_and_errors_name_the_field() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let max = *f.ids.iter().max().unwrap();
        let min = *f.ids.iter().min().unwrap();
        let ok = format!("{MINIMAL}\n").replace("placement = \"auto\"\n", "")
            + &format!("[placement.ranges]\na = \"{min}-19\"\nb = \"20-{max}\"\n");
        let s = file(&ok).unwrap().place(&f).unwrap();
        assert_eq!(s.agent[f.index[&min]], 1);
        let overlap = ok.replace("b = \"20-", "b = \"19-");
        let e = file(&overlap).unwrap().place(&f).unwrap_err().to_string();
        assert!(e.contains("hosts.toml: placement.ranges.b") && e.contains("overlap"), "{e}");
        let hole = ok.replace("b = \"20-", "b = \"21-");
        let e = file(&hole).unwrap().place(&f).unwrap_err().to_string();
        assert!(e.contains("placed nowhere: 20"), "{e}");
        let unknown = ok.replace("b = \"20-", "c = \"20-");
        let e = file(&unknown).unwrap_err().to_string();
        assert!(e.contains("placement.ranges.c") && e.contains("unknown host `c`"), "{e}");
        let e = file(&MINIMAL.replace("\"auto\"", "\"nearest\"")).unwrap_err().to_string();
        assert!(e.contains("hosts.toml: placement"), "{e}");
        let e = file(&format!("planner = \"z\"\n{MINIMAL}")).unwrap_err().to_string();
        assert!(e.contains("hosts.toml: planner: unknown host `z`"), "{e}");
        let e = file(&MINIMAL.replace("tcp/127.0.0.1:7448", "127.0.0.1:7448")).unwrap_err().to_string();
        assert!(e.contains("hosts[1].endpoint"), "{e}");
        assert!(matches!(file("placement = \"auto\"\n"), Err(CliError::BadInput(_))));
    }
}
