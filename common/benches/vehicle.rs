//! Cost of the vehicle model: one closed-loop RK4 step (4 controller + plant evaluations) on the
//! paper's helix, and one simulated second of the 67-vehicle team.
//!
//! `cargo bench -p mlcd-common --bench vehicle`. The paper's run is 67 vehicles × 10⁵ steps, so
//! its cost is 6.7·10⁶ × (ns per step); the bench prints that estimate.

use criterion::{criterion_group, criterion_main, Criterion};
use mlcd_common::quad::{Vehicle, VehicleConfig};
use mlcd_common::trajectory::Trajectory;
use std::hint::black_box;
use std::time::Instant;

fn step(c: &mut Criterion) {
    let cfg = VehicleConfig::default();
    let helix = Trajectory::default();
    let traj = |t: f64| helix.jet(t);
    let start = Vehicle::new(&cfg, &traj(0.0)).expect("the default helix starts without fault");
    let mut v = start.clone();
    // Restart every 10⁵ steps (1000 s) so the helix time stays in the paper's range.
    let mut k = 0u64;
    c.bench_function("vehicle_step_helix", |b| {
        b.iter(|| {
            if k == 100_000 {
                v = start.clone();
                k = 0;
            }
            let t = k as f64 * cfg.step;
            k += 1;
            let r = v.step(black_box(t), cfg.step, &traj);
            black_box(r.is_ok())
        })
    });

    // 67 vehicles, 100 steps each (1 s of flight), the desired jet precomputed as it would
    // arrive from the planner: the inner loop of the physics node.
    let mut team: Vec<Vehicle> = (0..67).map(|_| start.clone()).collect();
    c.bench_function("team67_one_second", |b| {
        b.iter(|| {
            for (i, v) in team.iter_mut().enumerate() {
                *v = start.clone();
                for n in 0..100 {
                    let r = v.step(n as f64 * cfg.step, cfg.step, &traj);
                    black_box((i, r.is_ok()));
                }
            }
        })
    });

    // One plain wall-clock measurement of the whole 1000 s paper run (not a criterion sample).
    let t0 = Instant::now();
    let mut faults = 0usize;
    for _ in 0..67 {
        let mut v = start.clone();
        for n in 0..100_000 {
            if v.step(n as f64 * cfg.step, cfg.step, &traj).is_err() {
                faults += 1;
            }
        }
        black_box(v.position());
    }
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "paper run, 67 vehicles × 10⁵ RK4 steps (h = 0.01 s, 1000 s), one thread: {wall:.2} s wall, \
         {:.1} ns/step, {faults} faults",
        wall * 1e9 / 6.7e6
    );
}

criterion_group!(benches, step);
criterion_main!(benches);
