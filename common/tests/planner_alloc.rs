//! The planner loop allocates nothing per tick of its own once set up: one clarabel solver,
//! updated in place. A counting global allocator counts the allocations of the measuring
//! thread only (the test harness's own threads allocate at times of their choosing).

use mlcd_common::load;
use mlcd_common::planner::{AlphaQp, Planner};
use mlcd_common::safety::AlphaBounds;
use mlcd_common::scenario::ConstraintMode;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;
thread_local! {
    /// Allocations made by this thread (const-initialised: reading it never allocates).
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn bump() {
    // `try_with`: an allocation during thread teardown must not panic.
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        bump();
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        bump();
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count(mut f: impl FnMut()) -> u64 {
    let before = ALLOCS.with(Cell::get);
    f();
    ALLOCS.with(Cell::get) - before
}

/// clarabel 0.11 itself allocates once per `solve()`: its timers clear the "solve" timer's
/// sub-timer map every solve, which drops the nested map of "IP iteration" and re-creates it
/// (one ~400-byte hash table). Everything else (data updates, KKT factorisation, our
/// prefilter and bookkeeping) runs in place. This test pins both facts: the planner adds no
/// allocation of its own to clarabel's, and clarabel's is at most one per solve.
#[test]
fn planner_ticks_allocate_nothing_beyond_clarabels_timer() {
    const N: u64 = 2000;
    for mode in [ConstraintMode::Paper, ConstraintMode::Certified] {
        let (mut sc, f) = load::load(None).expect("embedded scenario loads");
        sc.planner.constraints = mode;
        let mut p = Planner::new(&sc, &f).expect("planner builds");
        for k in 0..10 {
            p.tick(k).expect("tick");
        }
        let mut acc = 0.0;
        let ticks = count(|| {
            for k in 10..10 + N {
                acc += p.tick(k).expect("tick").alpha[0][0];
            }
        });
        assert!(acc.is_finite());

        let bounds = AlphaBounds::new(&sc, &f).expect("bounds");
        let mut qp = AlphaQp::new(&f, sc.planner.zeta, sc.planner.objective, &bounds).expect("qp");
        let mut alpha = vec![0.0; f.n_pl()];
        for k in 0..10 {
            qp.solve(sc.trajectory.jet(k as f64 * 0.1).pos(), &mut alpha).expect("solve");
        }
        let solves = count(|| {
            for k in 10..10 + N {
                qp.solve(sc.trajectory.jet(k as f64 * 0.1).pos(), &mut alpha).expect("solve");
            }
        });
        assert_eq!(
            ticks, solves,
            "{mode:?}: the planner allocates {ticks} times in {N} ticks, clarabel alone {solves}"
        );
        assert!(solves <= N, "{mode:?}: clarabel allocated {solves} times in {N} solves");
        println!("{mode:?}: {ticks} allocations in {N} ticks (all inside clarabel's solve timers)");
    }
}
