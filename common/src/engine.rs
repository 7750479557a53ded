//! The world: every vehicle of the team, stepped over planner ticks.
//!
//! This is the one implementation of "between two planner ticks every vehicle follows the
//! desired jet of the last tick, evaluated at its own time": over tick k, vehicle i follows
//!
//! ```text
//! p_i^d(τ) = Taylor_4[ jet_i(t_k) ](τ − t_k),   τ ∈ [t_k, t_{k+1}),
//! ```
//!
//! integrated in `steps_per_tick` RK4 steps of `vehicle.step`. `mlcd sim` calls
//! [`World::advance`] in-process; the distributed physics node calls the very same function
//! with the jets it received over iceoryx2, which is why a lockstep run reproduces the
//! reference simulation bit for bit.

use crate::formation::{dist, Formation};
use crate::jet::Jet3;
use crate::quad::{ControllerFault, Vehicle};
use crate::scenario::Scenario;
use crate::telemetry::{TickRecord, VehicleSample};

/// Why the world could not be built.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// A vehicle could not be initialised on its trajectory.
    #[error("unable to initialise the vehicle of agent {agent} since {fault}")]
    Init {
        /// Agent id.
        agent: u32,
        /// The controller's reason.
        fault: ControllerFault,
    },
    /// The number of desired jets does not match the team.
    #[error("expected {expected} desired jets, got {got}")]
    Jets {
        /// N.
        expected: usize,
        /// What was passed.
        got: usize,
    },
}

/// One controller fault, for the run's report.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultEvent {
    /// Tick during which it happened.
    pub k: u64,
    /// Agent id.
    pub agent: u32,
    /// What happened.
    pub fault: ControllerFault,
}

/// All vehicles of the team.
pub struct World {
    ids: Vec<u32>,
    vehicles: Vec<Vehicle>,
    rate_hz: f64,
    h: f64,
    steps: usize,
    record: TickRecord,
    positions: Vec<[f64; 3]>,
    faults_pending: Vec<u32>,
    /// The first controller faults of the run (at most [`World::MAX_FAULT_EVENTS`]).
    pub fault_events: Vec<FaultEvent>,
    /// Total number of faulted steps.
    pub fault_count: u64,
}

impl World {
    /// How many fault events are kept in detail.
    pub const MAX_FAULT_EVENTS: usize = 100;

    /// Puts every vehicle on its trajectory, from the desired jets of tick 0.
    pub fn new(sc: &Scenario, f: &Formation, desired0: &[Jet3]) -> Result<World, WorldError> {
        if desired0.len() != f.len() {
            return Err(WorldError::Jets { expected: f.len(), got: desired0.len() });
        }
        let mut vehicles = Vec::with_capacity(f.len());
        for (i, jet) in desired0.iter().enumerate() {
            let v = Vehicle::new(&sc.vehicle, jet).map_err(|fault| WorldError::Init { agent: f.ids[i], fault })?;
            vehicles.push(v);
        }
        let record = TickRecord { vehicles: vec![VehicleSample::default(); f.len()], ..TickRecord::default() };
        Ok(World {
            ids: f.ids.clone(),
            vehicles,
            rate_hz: sc.planner.rate_hz,
            h: sc.vehicle.step,
            steps: sc.steps_per_tick(),
            record,
            positions: vec![[0.0; 3]; f.len()],
            faults_pending: vec![0; f.len()],
            fault_events: Vec::new(),
            fault_count: 0,
        })
    }

    /// Number of vehicles.
    pub fn len(&self) -> usize {
        self.vehicles.len()
    }

    /// True when there are no vehicles.
    pub fn is_empty(&self) -> bool {
        self.vehicles.is_empty()
    }

    /// The vehicles (read-only).
    pub fn vehicles(&self) -> &[Vehicle] {
        &self.vehicles
    }

    /// t_k = k / rate, the one formula every node uses for tick times.
    pub fn tick_time(k: u64, rate_hz: f64) -> f64 {
        k as f64 / rate_hz
    }

    /// Records every vehicle at t_k against the tick's desired jets, then integrates every
    /// vehicle to t_{k+1} following its jet's Taylor extrapolation.
    pub fn advance(&mut self, k: u64, desired: &[Jet3]) -> Result<&TickRecord, WorldError> {
        if desired.len() != self.vehicles.len() {
            return Err(WorldError::Jets { expected: self.vehicles.len(), got: desired.len() });
        }
        let t_k = Self::tick_time(k, self.rate_hz);
        self.sample(k, t_k, desired);
        for (i, (v, jet)) in self.vehicles.iter_mut().zip(desired).enumerate() {
            let follow = |tau: f64| jet.taylor(tau - t_k);
            for s in 0..self.steps {
                let t = t_k + s as f64 * self.h;
                if let Err(fault) = v.step(t, self.h, &follow) {
                    self.faults_pending[i] += 1;
                    self.fault_count += 1;
                    if self.fault_events.len() < Self::MAX_FAULT_EVENTS {
                        self.fault_events.push(FaultEvent { k, agent: self.ids[i], fault });
                    }
                }
            }
        }
        Ok(&self.record)
    }

    fn sample(&mut self, k: u64, t_k: f64, desired: &[Jet3]) {
        let r = &mut self.record;
        r.k = k;
        r.t = t_k;
        let (mut err_max, mut err_sum) = (0.0f64, 0.0);
        for (i, (v, jet)) in self.vehicles.iter().zip(desired).enumerate() {
            let pos = v.position();
            let err = dist(pos, jet.pos());
            err_max = err_max.max(err);
            err_sum += err;
            r.vehicles[i] = VehicleSample {
                des: jet.pos(),
                pos,
                err,
                rotors: v.rotor_speeds(),
                thrust: v.thrust(),
                faults: std::mem::take(&mut self.faults_pending[i]),
                _pad: 0,
            };
        }
        r.err_max = err_max;
        r.err_mean = err_sum / self.vehicles.len().max(1) as f64;
        for (p, v) in self.positions.iter_mut().zip(&r.vehicles) {
            *p = v.pos;
        }
        let (dmin, a, b) = crate::safety::min_distance(&self.positions);
        r.min_distance = dmin;
        r.min_pair = (a as u32, b as u32);
    }
}
