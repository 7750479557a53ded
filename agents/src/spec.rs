//! What every node of a run is told: the run spec (scenario, namespace, clock) and the
//! wake-up topology derived from the formation.

use mlcd_common::faults::{BypassPlan, FaultPolicy};
use mlcd_common::formation::Formation;
use mlcd_common::naming::{RunNamespace, ServiceLimits};
use mlcd_common::scenario::Scenario;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How time advances in a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// Deterministic and as fast as possible: every node waits for all its inputs of tick k,
    /// the planner waits (with a window) for tick k to be recorded.
    Lockstep,
    /// Paced by the wall clock at the planner rate; nodes use the newest data.
    Realtime,
}

impl Clock {
    /// The name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Clock::Lockstep => "lockstep",
            Clock::Realtime => "realtime",
        }
    }
}

/// Which node a process or thread runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum NodeKind {
    /// The QP planner.
    Planner,
    /// The vehicles.
    Physics,
    /// One agent, by id.
    Agent(u32),
    /// The in-run transport probe (`mlcd run --probe`).
    Probe,
}

impl NodeKind {
    /// The iceoryx2 node name.
    pub fn node_name(self) -> String {
        use mlcd_common::naming::node_names;
        match self {
            NodeKind::Planner => node_names::PLANNER.into(),
            NodeKind::Physics => node_names::PHYSICS.into(),
            NodeKind::Agent(id) => node_names::agent(id),
            NodeKind::Probe => "probe".into(),
        }
    }
}

/// Everything a node needs to join a run. Written by the broker as JSON next to the run's
/// iceoryx2 config (process mode) or handed over in memory (thread mode).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunSpec {
    /// The effective scenario (after command-line overrides).
    pub scenario: Scenario,
    /// The run's iceoryx2 namespace.
    pub namespace: RunNamespace,
    /// The limits every service was created with.
    pub limits: ServiceLimits,
    /// lockstep or realtime.
    pub clock: Clock,
    /// Busy-poll instead of sleeping on events.
    pub poll: bool,
    /// Number of planner ticks.
    pub ticks: u64,
    /// Lockstep: how many ticks the planner may run ahead of the last recorded tick.
    pub window: u64,
    /// Lockstep: the planner's batch (issue 13, tick cost): once the window is full it
    /// publishes only when at least this many ticks may go, then all of them, and rings the
    /// primary leaders once ([`crate::step::planner`]). 0 or 1: every tick as soon as it may.
    #[serde(default)]
    pub batch: u64,
    /// The run's output directory (nodes write `profile/<node>.json` there).
    pub out: std::path::PathBuf,
    /// Whether the in-run transport probe runs (the planner then notifies it too).
    #[serde(default)]
    pub probe: bool,
    /// What followers do when a leader dies.
    #[serde(default)]
    pub policy: mlcd_common::faults::FaultPolicy,
    /// `--rt-priority BASE --rt-order …`: every node runs under SCHED_FIFO
    /// ([`crate::sched`]); `None`: the default scheduler.
    #[serde(default)]
    pub rt: Option<crate::sched::RtSched>,
    /// `mlcd replay` (issue 14.4): the realtime run whose recorded choices every node makes
    /// (`DIR/replay/`, [`crate::choices`]); the clock is then lockstep.
    #[serde(default)]
    pub replay: Option<std::path::PathBuf>,
}

/// Environment variable set on a node the broker restarts after a fault: it rejoins a run
/// in progress (its first inputs are of some tick > 0).
pub const REJOIN_ENV: &str = "MLCD_REJOIN";

/// What a node noticed about a fault, reported in its profile (`extra.faults_seen`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultSeen {
    /// The dead node: an agent id, or `None` for the planner.
    pub target: Option<u32>,
    /// When this node acted on it (`CLOCK_MONOTONIC` ns).
    pub ns: u64,
    /// The first tick it published (or stepped) without the dead node's data.
    pub tick: u64,
    /// How it learnt it: "control" (the broker's notice) or "deadline" (an input deadline).
    pub how: String,
}

/// Why a spec file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    /// I/O.
    #[error("unable to {what} the run spec {path}: {reason}")]
    File {
        /// read / write.
        what: &'static str,
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

impl RunSpec {
    /// The spec file of a namespace.
    pub fn file(ns: &RunNamespace) -> std::path::PathBuf {
        ns.base.join(format!("{}.spec.json", ns.run_id))
    }

    /// Writes the spec as JSON (f64 values round-trip exactly).
    pub fn write(&self, path: &Path) -> Result<(), SpecError> {
        let err = |reason: String| SpecError::File { what: "write", path: path.display().to_string(), reason };
        let text = serde_json::to_string(self).map_err(|e| err(e.to_string()))?;
        std::fs::write(path, text).map_err(|e| err(e.to_string()))
    }

    /// Reads a spec written by [`RunSpec::write`].
    pub fn read(path: &Path) -> Result<Self, SpecError> {
        let err = |reason: String| SpecError::File { what: "read", path: path.display().to_string(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        serde_json::from_str(&text).map_err(|e| err(e.to_string()))
    }

    /// Planner period in ns.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.scenario.planner.rate_hz).round() as u64
    }

    /// The realtime input deadline in ns (`runtime.deadline_periods` planner periods).
    pub fn deadline_ns(&self) -> u64 {
        (self.scenario.runtime.deadline_periods * 1e9 / self.scenario.planner.rate_hz).round() as u64
    }
}

/// Who wakes whom: the event fan-out of one tick, derived from the β graph.
///
/// An agent needs a wake-up only when *all* its inputs of a tick are there. In lockstep,
/// leader `m` publishes tick k only after all of its own (transitive) leaders have, and a
/// published sample sits in every subscriber's queue before `send` returns. So among an
/// agent's leaders only those that are not an ancestor of another of its leaders need to
/// notify it (`wakers`): when the last of them notifies, everything is in. In helix67 every
/// follower has exactly one waker (its interior leader), so it wakes once per tick; interior
/// leaders have their three primary leaders; primary leaders are woken by the planner.
/// Physics is notified only by the agents that lead nobody (the leaves).
#[derive(Debug, Clone, PartialEq)]
pub struct Topology {
    /// Dense agent → the dense leaders that notify it (empty for primary leaders).
    pub wakers: Vec<Vec<usize>>,
    /// Dense agent → the dense agents it notifies.
    pub wakees: Vec<Vec<usize>>,
    /// Dense agent → the dense agents that subscribe to it.
    pub followers: Vec<Vec<usize>>,
    /// Dense agents that notify physics.
    pub physics_wakers: Vec<usize>,
    /// Dense agents the planner notifies: the live primary leaders and the orphans.
    pub planner_wakees: Vec<usize>,
    /// Dense agent → how many agents may ever subscribe to it (its transitive followers: with
    /// `bypass`, any descendant may read it once the agents between them died).
    pub max_readers: Vec<usize>,
    /// Dense agent → how many agents may ever wake it (its transitive leaders).
    pub max_wakers: Vec<usize>,
}

/// Transitive leaders of every agent as rows of bits (bit `l` of row `i`: `l` is an ancestor
/// of `i`), built in dense order, where leaders precede their followers. N²/64 words: at
/// 1000 agents 16 KiB a topology rather than the 1 MB of a `Vec<Vec<bool>>`, and a row is
/// merged 64 agents at a time (every agent node derives its topology at start-up, issue 13).
struct Ancestry {
    words: usize,
    bits: Vec<u64>,
}

impl Ancestry {
    fn new(n: usize) -> Self {
        let words = n.div_ceil(64);
        Self { words, bits: vec![0; n * words] }
    }

    /// Makes `l` (`l < i`) and every ancestor of `l` an ancestor of `i`.
    fn add(&mut self, i: usize, l: usize) {
        assert!(l < i, "leader {l} does not precede its follower {i} in dense order");
        let w = self.words;
        let (head, tail) = self.bits.split_at_mut(i * w);
        let row = &mut tail[..w];
        for (a, &b) in row.iter_mut().zip(&head[l * w..(l + 1) * w]) {
            *a |= b;
        }
        row[l / 64] |= 1 << (l % 64);
    }

    /// Whether `l` is an ancestor of `i`.
    fn has(&self, i: usize, l: usize) -> bool {
        (self.bits[i * self.words + l / 64] >> (l % 64)) & 1 == 1
    }

    /// Calls `visit` with every ancestor of `i`, ascending.
    fn for_each(&self, i: usize, mut visit: impl FnMut(usize)) {
        for (k, &word) in self.bits[i * self.words..(i + 1) * self.words].iter().enumerate() {
            let mut rest = word;
            while rest != 0 {
                visit(k * 64 + rest.trailing_zeros() as usize);
                rest &= rest - 1;
            }
        }
    }
}

impl Topology {
    /// Derives the topology of a formation.
    pub fn new(f: &Formation) -> Self {
        Self::live(f, &vec![false; f.len()])
    }

    /// The topology once the agents flagged in `dead` (dense) are gone (issue 5): a dead
    /// agent notifies nobody and is notified by nobody; ancestry only runs through live
    /// agents. Its followers then need wake-ups from their live leaders, an interior leader
    /// whose followers all died becomes a physics waker, and a led agent with no live leader
    /// left is an *orphan*: it computes every input itself (hold) and is paced by the
    /// planner's ticks (`planner_wakees`).
    pub fn live(f: &Formation, dead: &[bool]) -> Self {
        let n = f.len();
        let mut ancestors = Ancestry::new(n);
        for i in 0..n {
            if dead[i] {
                continue;
            }
            for &l in &f.rows[i].leaders {
                if !dead[l] {
                    ancestors.add(i, l);
                }
            }
        }
        let mut wakers = vec![Vec::new(); n];
        let mut wakees = vec![Vec::new(); n];
        let mut followers = vec![Vec::new(); n];
        let mut live_followers = vec![0usize; n];
        for (i, row) in f.rows.iter().enumerate() {
            let leaders = &row.leaders;
            for &l in leaders {
                followers[l].push(i);
                if dead[i] || dead[l] {
                    continue;
                }
                live_followers[l] += 1;
                let implied = leaders.iter().any(|&m| m != l && !dead[m] && ancestors.has(m, l));
                if !implied {
                    wakers[i].push(l);
                    wakees[l].push(i);
                }
            }
        }
        for w in wakers.iter_mut() {
            w.sort_unstable();
        }
        let physics_wakers = (0..n).filter(|&j| !dead[j] && live_followers[j] == 0).collect();
        let planner_wakees =
            (0..n).filter(|&j| !dead[j] && (f.alpha_index[j].is_some() || wakers[j].is_empty())).collect();
        let (max_readers, max_wakers) = Self::bounds(f);
        Self { wakers, wakees, followers, physics_wakers, planner_wakees, max_readers, max_wakers }
    }

    /// The topology under `policy`: [`Topology::bypass`] for `bypass`, else [`Topology::live`].
    pub fn for_policy(f: &Formation, dead: &[bool], policy: FaultPolicy) -> Self {
        if policy == FaultPolicy::Bypass {
            Self::bypass(f, dead)
        } else {
            Self::live(f, dead)
        }
    }

    /// The topology of the `bypass` policy once the agents flagged in `dead` are gone: every
    /// live agent reads the sources of its [`BypassPlan`] (its live leaders and the nearest
    /// live ancestors of its dead ones, perhaps the plan). The same wake-up rule on that read
    /// graph: among an agent's sources only those that are not an ancestor (in the read
    /// graph) of another of its sources wake it; an agent that reads only the plan is woken
    /// by the planner; physics by the live agents nobody reads. With no deaths this is
    /// exactly [`Topology::new`].
    pub fn bypass(f: &Formation, dead: &[bool]) -> Self {
        if !dead.contains(&true) {
            // Without deaths every plan's sources are the agent's own leaders: the plain
            // topology (asserted by the tests), without N plans of O(N) each (issue 13: every
            // agent node derives its topology at start-up).
            return Self::live(f, dead);
        }
        let n = f.len();
        let plans: Vec<Option<BypassPlan>> = (0..n).map(|i| (!dead[i]).then(|| BypassPlan::new(f, i, dead))).collect();
        // Sources precede their readers in dense order (they are ancestors in the β graph).
        let mut ancestors = Ancestry::new(n);
        for i in 0..n {
            let Some(p) = &plans[i] else { continue };
            for &l in &p.sources {
                ancestors.add(i, l);
            }
        }
        let mut wakers = vec![Vec::new(); n];
        let mut wakees = vec![Vec::new(); n];
        let mut read = vec![false; n];
        for i in 0..n {
            let Some(p) = &plans[i] else { continue };
            for &l in &p.sources {
                read[l] = true;
                if !p.sources.iter().any(|&m| m != l && ancestors.has(m, l)) {
                    wakers[i].push(l);
                    wakees[l].push(i);
                }
            }
        }
        let mut followers = vec![Vec::new(); n];
        for (i, row) in f.rows.iter().enumerate() {
            for &l in &row.leaders {
                followers[l].push(i);
            }
        }
        let physics_wakers = (0..n).filter(|&j| !dead[j] && !read[j]).collect();
        let planner_wakees =
            (0..n).filter(|&j| !dead[j] && (f.alpha_index[j].is_some() || wakers[j].is_empty())).collect();
        let (max_readers, max_wakers) = Self::bounds(f);
        Self { wakers, wakees, followers, physics_wakers, planner_wakees, max_readers, max_wakers }
    }

    /// Transitive followers and transitive leaders of every agent (service sizing).
    fn bounds(f: &Formation) -> (Vec<usize>, Vec<usize>) {
        let n = f.len();
        let mut anc = Ancestry::new(n);
        for i in 0..n {
            for &l in &f.rows[i].leaders {
                anc.add(i, l);
            }
        }
        let mut readers = vec![0usize; n];
        let mut wakers = vec![0usize; n];
        for (i, w) in wakers.iter_mut().enumerate() {
            anc.for_each(i, |j| {
                readers[j] += 1;
                *w += 1;
            });
        }
        (readers, wakers)
    }

    /// The most subscribers any agent's desired-jet service has (followers + physics).
    pub fn max_fan_out(&self) -> usize {
        self.followers.iter().map(|v| v.len()).max().unwrap_or(0) + 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_helix67_follower_is_woken_by_exactly_its_interior_leader() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let t = Topology::new(&f);
        for i in 0..f.len() {
            match f.layer[i] {
                1 => assert!(t.wakers[i].is_empty()),
                2 => assert_eq!(t.wakers[i].len(), 3, "interior leader {} has no ordering among its leaders", f.ids[i]),
                _ => {
                    assert_eq!(t.wakers[i].len(), 1, "follower {}", f.ids[i]);
                    assert_eq!(f.layer[t.wakers[i][0]], 2);
                }
            }
        }
        // Physics is woken by the leaves only: the 54 followers.
        assert_eq!(t.physics_wakers.len(), 54);
        assert!(t.physics_wakers.iter().all(|&j| f.layer[j] == 3));
    }

    #[test]
    fn a_dead_interior_leaders_followers_are_woken_by_its_live_leaders_and_orphans_by_the_planner() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let idx = |id: u32| f.index[&id];
        let mut dead = vec![false; f.len()];
        dead[idx(9)] = true;
        let t = Topology::live(&f, &dead);
        // Follower 23 (leaders 9, 7, 2): with 9 dead, 7 and 2 wake it, nobody waits on 9.
        let w: Vec<u32> = t.wakers[idx(23)].iter().map(|&j| f.ids[j]).collect();
        assert_eq!(w.iter().copied().collect::<std::collections::BTreeSet<_>>(), [2, 7].into());
        assert!(t.wakees[idx(9)].is_empty() && t.wakers[idx(9)].is_empty());
        assert!(!t.physics_wakers.contains(&idx(9)));
        assert!(t.planner_wakees.iter().all(|&j| f.layer[j] == 1));
        // Kill 9, 7 and 2: follower 23 has no live leader left — an orphan the planner paces.
        dead[idx(7)] = true;
        dead[idx(2)] = true;
        let t = Topology::live(&f, &dead);
        assert!(t.wakers[idx(23)].is_empty());
        assert!(t.planner_wakees.contains(&idx(23)));
        // No dead agent is woken or wakes anybody; every live leaf rings physics.
        for d in [9, 7, 2] {
            assert!(!t.planner_wakees.contains(&idx(d)));
        }
        assert_eq!(Topology::live(&f, &vec![false; f.len()]), Topology::new(&f));
    }

    #[test]
    fn bypass_topology_wakes_from_the_new_sources_and_equals_the_plain_one_without_deaths() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let idx = |id: u32| f.index[&id];
        assert_eq!(Topology::bypass(&f, &vec![false; f.len()]), Topology::new(&f));
        // Interior leader 9 dead: its followers read 9's leaders too; the last of those in
        // the read graph wakes them (no primary leader is an ancestor of another).
        let mut dead = vec![false; f.len()];
        dead[idx(9)] = true;
        let t = Topology::bypass(&f, &dead);
        let p = BypassPlan::new(&f, idx(23), &dead);
        let mut w = t.wakers[idx(23)].clone();
        w.sort();
        assert_eq!(w, p.sources, "every source of 23 is a primary leader: all wake it");
        assert!(t.wakees[idx(9)].is_empty() && !t.physics_wakers.contains(&idx(9)));
        // Primary leader 2 dead as well: followers of 9 read the plan, but live primary
        // leaders still complete their inputs, so the planner does not wake them.
        dead[idx(2)] = true;
        let t = Topology::bypass(&f, &dead);
        assert!(!t.planner_wakees.contains(&idx(23)));
        // Every source of a live agent is live and wakes it or is an ancestor of a waker.
        for i in (0..f.len()).filter(|&i| !dead[i]) {
            for &s in &BypassPlan::new(&f, i, &dead).sources {
                assert!(!dead[s]);
            }
            for &w in &t.wakers[i] {
                assert!(t.wakees[w].contains(&i));
            }
        }
        // The core leader may be read by every agent below it.
        assert_eq!(t.max_readers[f.primary[f.n_pl() - 1]], f.len() - f.n_pl());
    }

    /// The topology rules evaluated the slow, obvious way: ancestors by walking up the read
    /// graph from each agent.
    fn naive_ancestors(n: usize, reads: &dyn Fn(usize) -> Vec<usize>) -> Vec<std::collections::BTreeSet<usize>> {
        let mut anc = vec![std::collections::BTreeSet::new(); n];
        for (i, a) in anc.iter_mut().enumerate() {
            let mut stack = reads(i);
            while let Some(l) = stack.pop() {
                if a.insert(l) {
                    stack.extend(reads(l));
                }
            }
        }
        anc
    }

    #[test]
    fn bit_row_ancestry_matches_a_naive_walk_on_a_generated_250_agent_team_with_and_without_deaths() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/gen250.toml");
        let (_, f) = mlcd_common::load::load(Some(&path)).unwrap();
        let n = f.len();
        let leaders = |i: usize| f.rows[i].leaders.clone();
        let anc = naive_ancestors(n, &leaders);
        let t = Topology::new(&f);
        for i in 0..n {
            assert_eq!(t.max_wakers[i], anc[i].len(), "transitive leaders of {}", f.ids[i]);
            assert_eq!(t.max_readers[i], (0..n).filter(|&j| anc[j].contains(&i)).count());
            let want: Vec<usize> = leaders(i)
                .into_iter()
                .filter(|&l| !leaders(i).iter().any(|&m| m != l && anc[m].contains(&l)))
                .collect::<std::collections::BTreeSet<_>>()
                .into_iter()
                .collect();
            assert_eq!(t.wakers[i], want, "wakers of {}", f.ids[i]);
        }
        // Rows of several words: agents far down the dense order with ancestors in word 0.
        assert!((128..n).any(|i| anc[i].iter().any(|&l| l < 64)), "a team that tests rows of several words");
        // Some agents of every layer dead: bypass against the naive walk of the read graph.
        let mut dead = vec![false; n];
        for i in (0..n).step_by(7) {
            dead[i] = true;
        }
        let plans: Vec<Option<BypassPlan>> =
            (0..n).map(|i| (!dead[i]).then(|| BypassPlan::new(&f, i, &dead))).collect();
        let sources = |i: usize| plans[i].as_ref().map(|p| p.sources.clone()).unwrap_or_default();
        let anc = naive_ancestors(n, &sources);
        let t = Topology::bypass(&f, &dead);
        for i in 0..n {
            let want: Vec<usize> = sources(i)
                .into_iter()
                .filter(|&l| !sources(i).iter().any(|&m| m != l && anc[m].contains(&l)))
                .collect();
            let mut got = t.wakers[i].clone();
            got.sort_unstable();
            assert_eq!(got, want, "bypass wakers of {}", f.ids[i]);
        }
        assert_eq!(Topology::bypass(&f, &vec![false; n]), Topology::live(&f, &vec![false; n]));
    }

    #[test]
    fn wakers_are_leaders_and_list_their_wakees() {
        let (_, f) = mlcd_common::load::load(None).unwrap();
        let t = Topology::new(&f);
        for i in 0..f.len() {
            for &w in &t.wakers[i] {
                assert!(f.rows[i].leaders.contains(&w));
                assert!(t.wakees[w].contains(&i));
            }
            for &l in &f.rows[i].leaders {
                assert!(t.followers[l].contains(&i));
            }
        }
    }
}
