//! Planner tick with the clarabel solver set up once and updated in place.
//!
//! Prints p50/p99 of one `Planner::tick` (QP update + solve + prefilter) over a 1000 s helix67
//! run per objective/constraint mode, then runs the criterion benchmark of the same tick.

use criterion::{criterion_group, Criterion};
use mlcd_common::load;
use mlcd_common::planner::Planner;
use mlcd_common::scenario::{ConstraintMode, Objective, Scenario};
use std::hint::black_box;
use std::time::Instant;

fn helix67(objective: Objective, constraints: ConstraintMode) -> (Scenario, mlcd_common::formation::Formation) {
    let (mut sc, f) = match load::load(None) {
        Ok(x) => x,
        Err(e) => panic!("embedded scenario does not load: {e}"),
    };
    sc.planner.objective = objective;
    sc.planner.constraints = constraints;
    (sc, f)
}

fn percentiles() {
    for (o, c) in [
        (Objective::Paper, ConstraintMode::Paper),
        (Objective::Paper, ConstraintMode::Certified),
        (Objective::Centroid, ConstraintMode::Paper),
    ] {
        let (sc, f) = helix67(o, c);
        let mut p = match Planner::new(&sc, &f) {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        let n = sc.ticks();
        let mut tick_us = Vec::with_capacity(n as usize);
        let mut solve_us = Vec::with_capacity(n as usize);
        let mut iters = 0u64;
        for k in 0..n {
            let t0 = Instant::now();
            let r = p.tick(k);
            let dt = t0.elapsed().as_secs_f64() * 1e6;
            match r {
                Ok(t) => solve_us.push(t.solve_us),
                Err(e) => panic!("{e}"),
            }
            iters += p.qp().iterations() as u64;
            tick_us.push(dt);
        }
        let pct = |v: &mut Vec<f64>, q: f64| {
            v.sort_by(f64::total_cmp);
            v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
        };
        println!(
            "planner tick helix67 objective={} constraints={}: {} ticks, tick p50 {:.1} µs p99 {:.1} µs max {:.1} µs; \
             solve p50 {:.1} µs; {:.1} clarabel iterations/tick",
            o.name(),
            c.name(),
            n,
            pct(&mut tick_us, 0.5),
            pct(&mut tick_us, 0.99),
            pct(&mut tick_us, 1.0),
            pct(&mut solve_us, 0.5),
            iters as f64 / n as f64
        );
    }
}

fn bench_tick(c: &mut Criterion) {
    for mode in [ConstraintMode::Paper, ConstraintMode::Certified] {
        let (sc, f) = helix67(Objective::Paper, mode);
        let mut p = match Planner::new(&sc, &f) {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        };
        let mut k = 0u64;
        c.bench_function(&format!("planner_tick_{}", mode.name()), |b| {
            b.iter(|| {
                let t = p.tick(k).map(|t| t.alpha[0][0]);
                k += 1;
                black_box(t).ok()
            })
        });
    }
}

criterion_group!(benches, bench_tick);

fn main() {
    percentiles();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
