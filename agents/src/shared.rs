//! The team data every node of a process derives from the scenario, derived once per process
//! and shared (issue 13, thread mode's memory).
//!
//! An agent node reads the whole formation (its rows, barycentric coordinates, cells: ≈ 0.45 KB
//! an agent) to compose its desired jet, `p_i = Σ_j β_ij p_j` order by order (paper, eq. (13)).
//! In process mode each node process derives its own copy, as it must. In thread mode the N
//! agent threads of the one process did the same, and each held two copies (its own and its
//! step's): 2 · N formations of O(N) bytes, the N² term that made a 5 000-agent thread-mode run
//! reach 23 GB during start-up (profile in the README's thread-mode section). Here the first
//! node of a process derives it and the others share it, read-only, behind an [`Arc`]; the
//! process keeps only a [`Weak`] reference, so the formation lives exactly as long as a node
//! uses it. The same scenario gives the same formation (it is a pure function of the
//! scenario), so sharing changes no output.

use mlcd_common::formation::Formation;
use mlcd_common::scenario::{Scenario, ScenarioError};
use std::sync::{Arc, Mutex, Weak};

/// The last scenario a formation was derived from, and that formation while a node uses it.
static LAST: Mutex<Option<(Scenario, Weak<Formation>)>> = Mutex::new(None);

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

#[cfg(test)]
mod tests {
    use super::formation;
    use std::sync::Arc;

    #[test]
    fn nodes_of_one_process_share_one_formation_while_it_is_used() {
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
    }
}
