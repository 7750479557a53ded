//! TEMPORARY stand-ins for `mlcd_common::planner::Planner`, `mlcd_common::engine::World` and
//! `mlcd_common::telemetry`, with the same signatures, until those land on `main`.
//! The planner stand-in holds α = 1 (exactly) and follows s(t); the world stand-in tracks
//! perfectly. Everything else in the swarm is the real thing.

use mlcd_common::formation::{dist, Formation};
use mlcd_common::jet::{Jet1, Jet3};
use mlcd_common::scenario::Scenario;

/// Stand-in of `mlcd_common::planner::PlanTick`.
#[derive(Debug, Clone, Default)]
pub struct PlanTick {
    /// Tick.
    pub k: u64,
    /// t_k.
    pub t: f64,
    /// Raw QP α.
    pub alpha_qp: Vec<f64>,
    /// Smoothed α jets.
    pub alpha: Vec<Jet1>,
    /// s jet.
    pub s: Jet3,
    /// Solve time (µs).
    pub solve_us: f64,
}

/// Stand-in of `mlcd_common::planner::Planner`.
pub struct Planner {
    sc: Scenario,
    n_pl: usize,
    out: PlanTick,
}

/// Stand-in planner error.
#[derive(Debug, thiserror::Error)]
#[error("planner: {0}")]
pub struct PlannerError(pub String);

impl Planner {
    /// Stand-in.
    pub fn new(sc: &Scenario, f: &Formation) -> Result<Self, PlannerError> {
        Ok(Self { sc: sc.clone(), n_pl: f.n_pl(), out: PlanTick::default() })
    }
    /// Stand-in.
    pub fn tick(&mut self, k: u64) -> Result<&PlanTick, PlannerError> {
        let t = k as f64 / self.sc.planner.rate_hz;
        self.out = PlanTick {
            k,
            t,
            alpha_qp: vec![1.0; self.n_pl],
            alpha: vec![[1.0, 0.0, 0.0, 0.0, 0.0]; self.n_pl],
            s: self.sc.trajectory.jet(t),
            solve_us: 0.0,
        };
        Ok(&self.out)
    }
}

pub use mlcd_common::telemetry::{TickRecord, VehicleSample};

/// Stand-in world error.
#[derive(Debug, thiserror::Error)]
#[error("world: {0}")]
pub struct WorldError(pub String);

/// Stand-in of `mlcd_common::engine::World`: perfect tracking.
pub struct World {
    rate_hz: f64,
    rec: TickRecord,
}

impl World {
    /// Stand-in.
    pub fn new(sc: &Scenario, f: &Formation, desired0: &[Jet3]) -> Result<World, WorldError> {
        if desired0.len() != f.len() {
            return Err(WorldError(format!("expected {} jets, got {}", f.len(), desired0.len())));
        }
        Ok(World {
            rate_hz: sc.planner.rate_hz,
            rec: TickRecord { vehicles: vec![VehicleSample::default(); f.len()], ..TickRecord::default() },
        })
    }
    /// Stand-in.
    pub fn advance(&mut self, k: u64, desired: &[Jet3]) -> Result<&TickRecord, WorldError> {
        let r = &mut self.rec;
        r.k = k;
        r.t = k as f64 / self.rate_hz;
        for (v, j) in r.vehicles.iter_mut().zip(desired) {
            *v = VehicleSample { des: j.pos(), pos: j.pos(), thrust: 4.59, ..Default::default() };
        }
        r.err_max = 0.0;
        r.err_mean = 0.0;
        r.min_distance = f64::INFINITY;
        for a in 0..desired.len() {
            for b in a + 1..desired.len() {
                let d = dist(desired[a].pos(), desired[b].pos());
                if d < r.min_distance {
                    r.min_distance = d;
                    r.min_pair = (a as u32, b as u32);
                }
            }
        }
        Ok(&self.rec)
    }
}
