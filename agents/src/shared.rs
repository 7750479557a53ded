//! The team data every node of a process derives from the scenario, derived once per process
//! and shared (issue 13, thread mode's memory).
//!
//! An agent node reads the whole formation (its rows, barycentric coordinates, cells: ≈ 0.45 KB
//! an agent) to compose its desired jet, `p_i = Σ_j β_ij p_j` order by order (paper, eq. (13)).
//! In process mode each node process derives its own copy, as it must. In thread mode the N
//! agent threads of the one process did the same, and each held two copies (its own and its
//! step's): 2 · N formations of O(N) bytes, the N² term that made a 5 000-agent thread-mode run
//! reach 23 GB during start-up (profile in docs/scale.md). Here the first
//! node of a process derives it and the others share it, read-only, behind an [`Arc`]. The
//! formation cache is a [`Weak`] reference; the topology cache ([`topology`]) holds its
//! formation (and one topology) until the next run of the process replaces them. The same scenario gives the same formation (it is a pure function of the
//! scenario), so sharing changes no output.

use crate::spec::Topology;
use mlcd_common::faults::FaultPolicy;
use mlcd_common::formation::Formation;
use mlcd_common::scenario::{Scenario, ScenarioError};
use std::sync::{Arc, Mutex, Weak};

/// The last scenario a formation was derived from, and that formation while a node uses it.
static LAST: Mutex<Option<(Scenario, Weak<Formation>)>> = Mutex::new(None);

/// The last topology derived from the shared formation: that formation (held, so that its
/// address names it), the dead agents and the policy it was derived for, the topology.
type TopologyKey = (Arc<Formation>, Vec<bool>, FaultPolicy);
static TOPOLOGY: Mutex<Option<(TopologyKey, Arc<Topology>)>> = Mutex::new(None);

/// The formation of `sc`: the one this process already derived from an equal scenario while
/// it is still in use, else a new one (which later callers then share). Holding the lock
/// while deriving makes the threads that start together wait for the first one rather than
/// derive N copies at once.
pub fn formation(sc: &Scenario) -> Result<Arc<Formation>, ScenarioError> {
    // A poisoned lock only means a thread panicked holding it; the cache is plain data.
    let mut last = LAST.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((s, w)) = last.as_ref() {
        if s == sc {
            if let Some(f) = w.upgrade() {
                return Ok(f);
            }
        }
    }
    let f = Arc::new(Formation::new(sc)?);
    *last = Some((sc.clone(), Arc::downgrade(&f)));
    Ok(f)
}

/// The scenario a `hold`/`reweight`/`restart` agent step keeps to build its
/// [`Reference`](mlcd_common::faults::Reference) replica should a leader die before its first
/// jet (session 9, faultedge): shared like [`formation`], so thread mode holds one copy, not N.
static SCENARIO: Mutex<Option<Weak<Scenario>>> = Mutex::new(None);

/// `sc` behind an [`Arc`]: the one this process already holds for an equal scenario while it is
/// still in use, else a new copy (which later callers then share).
pub fn scenario(sc: &Scenario) -> Arc<Scenario> {
    let mut last = SCENARIO.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(s) = last.as_ref().and_then(Weak::upgrade).filter(|s| **s == *sc) {
        return s;
    }
    let s = Arc::new(sc.clone());
    *last = Some(Arc::downgrade(&s));
    s
}

/// [`Topology::for_policy`] of `f` with the agents flagged in `dead` gone, shared the same
/// way: an agent node derives it at start-up (twice: its step and its wake-up wiring) and
/// again on every fault notice, and in thread mode all N threads ask for the same one at the
/// same moment. Derived once per (formation, dead set, policy) while it is the newest asked
/// for; a topology is O(N) vectors plus two N²/64-word ancestry tables while it is derived
/// (at 5 000 agents ≈ 6 MB), which N threads deriving it at once held N times. Only the
/// process's shared formation ([`formation`]) is cached; any other is derived afresh.
pub fn topology(f: &Formation, dead: &[bool], policy: FaultPolicy) -> Arc<Topology> {
    let shared = LAST.lock().unwrap_or_else(|e| e.into_inner()).as_ref().and_then(|(_, w)| w.upgrade());
    let Some(shared) = shared.filter(|s| std::ptr::eq(&**s, f)) else {
        return Arc::new(Topology::for_policy(f, dead, policy));
    };
    let mut last = TOPOLOGY.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(((sf, sd, sp), t)) = last.as_ref() {
        if Arc::ptr_eq(sf, &shared) && sd.as_slice() == dead && *sp == policy {
            return t.clone();
        }
    }
    let t = Arc::new(Topology::for_policy(f, dead, policy));
    *last = Some(((shared, dead.to_vec(), policy), t.clone()));
    t
}

/// What [`formation`], [`topology`] (no agent dead) and [`scenario`] give for a run,
/// derived now and shared while this value lives.
pub struct Warm {
    _formation: Arc<Formation>,
    _topology: Arc<Topology>,
    _scenario: Arc<Scenario>,
}

/// Derives a run's shared team data once, ahead of its nodes: the run's launcher calls this
/// before it forks the node processes (issue 13), so each child finds the formation, its
/// topology and the scenario in the memory it inherits — one derivation of O(N) work for N
/// nodes rather than N of them (a sixth of a 1 000-process start-up's CPU, docs/scale.md,
/// "Session 12"). Outputs do not change: a cached value is the one the node would derive.
pub fn warm(sc: &Scenario, policy: FaultPolicy) -> Result<Warm, ScenarioError> {
    let f = formation(sc)?;
    let t = topology(&f, &vec![false; f.len()], policy);
    Ok(Warm { _topology: t, _formation: f, _scenario: scenario(sc) })
}

#[cfg(test)]
mod tests {
    use super::{formation, topology};
    use crate::spec::Topology;
    use mlcd_common::faults::FaultPolicy;
    use std::sync::Arc;

    #[test]
    fn nodes_of_one_process_share_one_formation_and_its_topology_equal_to_fresh_ones() {
        let (sc, f0) = mlcd_common::load::load(None).unwrap();
        let a = formation(&sc).unwrap();
        let b = formation(&sc).unwrap();
        assert!(Arc::ptr_eq(&a, &b), "the second node shares the first one's formation");
        assert_eq!(a.ids, f0.ids);
        assert_eq!(a.reference, f0.reference);
        let mut other = sc.clone();
        other.runtime.subscriber_buffer += 1;
        let c = formation(&other).unwrap();
        assert!(!Arc::ptr_eq(&a, &c), "another scenario gets its own formation");
        assert_eq!(c.ids, f0.ids);

        // (One test: the cache is the process's, and tests run in parallel.)
        let f = formation(&other).unwrap();
        let alive = vec![false; f.len()];
        let a = topology(&f, &alive, FaultPolicy::Bypass);
        let b = topology(&f, &alive, FaultPolicy::Bypass);
        assert!(std::sync::Arc::ptr_eq(&a, &b));
        assert_eq!(*a, Topology::for_policy(&f0, &alive, FaultPolicy::Bypass));
        let mut dead = alive.clone();
        dead[f.len() - 1] = true;
        let c = topology(&f, &dead, FaultPolicy::Bypass);
        assert_eq!(*c, Topology::for_policy(&f0, &dead, FaultPolicy::Bypass));
        let own = topology(&f0, &alive, FaultPolicy::Bypass);
        assert_eq!(*own, *a, "a formation not shared gets a fresh topology, the same");
    }
}
