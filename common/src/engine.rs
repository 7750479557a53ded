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
//!
//! Vehicles are independent between ticks, so large teams are stepped on scoped worker
//! threads (crossbeam), each over a contiguous chunk of vehicles, and the controller faults of
//! the chunks are appended in chunk order: the result is identical to the one-thread pass,
//! bit for bit (tested). Teams below [`World::MIN_VEHICLES_PER_THREAD`] per thread stay on the
//! calling thread. The closest pair of the tick's recorded positions is found on a grid
//! ([`crate::spatial::PairFinder`], kept across ticks: O(N log N), no allocation per tick);
//! with worker threads it runs on a scoped thread of its own while the vehicles are stepped
//! (it only reads the positions copied at t_k), so the one serial pass of a tick besides the
//! sampling overlaps the integration. The calling thread steps the first chunk itself.
//!
//! Parking (issue 9 §2): the vehicle of a dead agent that landed under failsafe `land` is
//! parked by [`World::park`]: from then on it is no longer integrated, its rotor speeds and
//! thrust are 0 in every record, and it stays in the closest-pair check at its ground
//! position. A run in which nothing is parked takes exactly the same steps as before (the
//! parked flag is only read).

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
    /// A vehicle worker thread panicked (a bug: the vehicle step itself never panics).
    #[error("a vehicle worker thread panicked")]
    Worker,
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
    pairs: crate::spatial::PairFinder,
    threads: usize,
    /// The first controller faults of the run (at most [`World::MAX_FAULT_EVENTS`]).
    pub fault_events: Vec<FaultEvent>,
    /// Total number of faulted steps.
    pub fault_count: u64,
}

impl World {
    /// How many fault events are kept in detail.
    pub const MAX_FAULT_EVENTS: usize = 100;

    /// Fewer vehicles than this per worker thread are not worth a thread.
    pub const MIN_VEHICLES_PER_THREAD: usize = 128;

    /// Steps the vehicles on `threads` worker threads at most (1: on the calling thread).
    /// The default is the machine's parallelism, limited by [`Self::MIN_VEHICLES_PER_THREAD`].
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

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
            pairs: crate::spatial::PairFinder::new(),
            threads: std::thread::available_parallelism()
                .map_or(1, |n| n.get())
                .min(f.len() / Self::MIN_VEHICLES_PER_THREAD)
                .max(1),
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

    /// Parks vehicle `i` (dense index) on the ground plane at `ground_z` with its rotors
    /// stopped ([`Vehicle::park`]); it is not integrated any more. Idempotent; an index out
    /// of range is ignored (false).
    pub fn park(&mut self, i: usize, ground_z: f64) -> bool {
        match self.vehicles.get_mut(i) {
            Some(v) => {
                v.park(ground_z);
                true
            }
            None => false,
        }
    }

    /// How many vehicles are parked.
    pub fn parked(&self) -> usize {
        self.vehicles.iter().filter(|v| v.is_parked()).count()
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
        let (steps, h) = (self.steps, self.h);
        // Each chunk steps its vehicles and returns its faults (global index, fault) in order.
        let step_chunk = |base: usize, vs: &mut [Vehicle], js: &[Jet3]| -> Vec<(usize, ControllerFault)> {
            let mut faults = Vec::new();
            for (o, (v, jet)) in vs.iter_mut().zip(js).enumerate() {
                if v.is_parked() {
                    continue;
                }
                let follow = |tau: f64| jet.taylor(tau - t_k);
                for s in 0..steps {
                    let t = t_k + s as f64 * h;
                    if let Err(fault) = v.step(t, h, &follow) {
                        faults.push((base + o, fault));
                    }
                }
            }
            faults
        };
        let n = self.vehicles.len();
        let faults: Vec<(usize, ControllerFault)> = if self.threads <= 1 || n < 2 {
            self.closest_pair();
            step_chunk(0, &mut self.vehicles, desired)
        } else {
            let chunk = n.div_ceil(self.threads);
            let (positions, pairs) = (&self.positions, &mut self.pairs);
            let (closest, parts) = crossbeam::thread::scope(|scope| {
                let closest = scope.spawn(move |_| pairs.closest(positions));
                let mut chunks = self.vehicles.chunks_mut(chunk).zip(desired.chunks(chunk)).enumerate();
                let first = chunks.next();
                let handles: Vec<_> =
                    chunks.map(|(c, (vs, js))| scope.spawn(move |_| step_chunk(c * chunk, vs, js))).collect();
                let mut parts = vec![Ok(first.map(|(_, (vs, js))| step_chunk(0, vs, js)).unwrap_or_default())];
                parts.extend(handles.into_iter().map(|h| h.join()));
                (closest.join(), parts)
            })
            .map_err(|_| WorldError::Worker)?;
            let (dmin, a, b) = closest.map_err(|_| WorldError::Worker)?;
            self.record.min_distance = dmin;
            self.record.min_pair = (a as u32, b as u32);
            let mut all = Vec::new();
            for part in parts {
                all.extend(part.map_err(|_| WorldError::Worker)?);
            }
            all
        };
        for (i, fault) in faults {
            self.faults_pending[i] += 1;
            self.fault_count += 1;
            if self.fault_events.len() < Self::MAX_FAULT_EVENTS {
                self.fault_events.push(FaultEvent { k, agent: self.ids[i], fault });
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
    }

    /// The closest pair of the positions recorded at t_k, into the record.
    fn closest_pair(&mut self) {
        let (dmin, a, b) = self.pairs.closest(&self.positions);
        self.record.min_distance = dmin;
        self.record.min_pair = (a as u32, b as u32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Smoothly moving targets: agent i flies its reference position shifted along x at 0.5 m/s.
    fn jets(f: &Formation, k: u64, rate: f64) -> Vec<Jet3> {
        let t = k as f64 / rate;
        f.reference
            .iter()
            .map(|r| {
                let mut j = Jet3::at_rest([r[0] + 0.5 * t, r[1], r[2] + 10.0]);
                j.d[1][0] = 0.5;
                j
            })
            .collect()
    }

    #[test]
    fn worker_threads_give_the_one_thread_result_bit_for_bit() {
        let (sc, f) = crate::load::load(None).expect("embedded scenario");
        let rate = sc.planner.rate_hz;
        let mut one = World::new(&sc, &f, &jets(&f, 0, rate)).expect("world").with_threads(1);
        let mut two = World::new(&sc, &f, &jets(&f, 0, rate)).expect("world").with_threads(2);
        let mut three = World::new(&sc, &f, &jets(&f, 0, rate)).expect("world").with_threads(3);
        for k in 0..50 {
            let d = jets(&f, k, rate);
            let a = one.advance(k, &d).expect("one thread").clone();
            let b = two.advance(k, &d).expect("two threads").clone();
            let c = three.advance(k, &d).expect("three threads").clone();
            for (x, y) in [(&a, &b), (&a, &c)] {
                assert_eq!(x.min_distance.to_bits(), y.min_distance.to_bits(), "tick {k}");
                assert_eq!(x.min_pair, y.min_pair);
                for (u, v) in x.vehicles.iter().zip(&y.vehicles) {
                    assert_eq!(u.pos.map(f64::to_bits), v.pos.map(f64::to_bits), "tick {k}");
                    assert_eq!(u.rotors.map(f64::to_bits), v.rotors.map(f64::to_bits));
                }
            }
        }
        for w in [&two, &three] {
            for (u, v) in one.vehicles().iter().zip(w.vehicles()) {
                assert_eq!(u.position().map(f64::to_bits), v.position().map(f64::to_bits));
            }
        }
        assert_eq!(one.fault_count, two.fault_count);
    }

    #[test]
    fn a_parked_vehicle_stays_on_the_ground_with_its_rotors_stopped_and_is_still_checked() {
        let (sc, f) = crate::load::load(None).expect("embedded scenario");
        let rate = sc.planner.rate_hz;
        // Vehicle b flies 2 m above vehicle a; once parked 0.3 m above a's height, the pair
        // (a, b) is the closest of the team.
        let (a, b) = (0, 1);
        let jets = |k: u64| {
            let mut d = jets(&f, k, rate);
            d[b] = d[a];
            d[b].d[0][2] += 2.0;
            d
        };
        let mut w = World::new(&sc, &f, &jets(0)).expect("world").with_threads(1);
        let mut free = World::new(&sc, &f, &jets(0)).expect("world").with_threads(1);
        for k in 0..5 {
            w.advance(k, &jets(k)).expect("advance");
            free.advance(k, &jets(k)).expect("advance");
        }
        let pos: Vec<[f64; 3]> = w.vehicles().iter().map(Vehicle::position).collect();
        let (d0, _, _) = crate::spatial::closest_pair(&pos);
        let ground = pos[a][2] + 0.3;
        assert!(w.park(b, ground) && !w.park(f.len(), ground));
        let at = w.vehicles()[b].position();
        assert_eq!(at, [pos[b][0], pos[b][1], ground]);
        assert_eq!(w.parked(), 1);
        for k in 5..20 {
            let d = jets(k);
            let r = w.advance(k, &d).expect("advance").clone();
            let g = free.advance(k, &d).expect("advance").clone();
            let p = &r.vehicles[b];
            assert_eq!(p.pos, at, "tick {k}: a parked vehicle does not move");
            assert_eq!((p.rotors, p.thrust), ([0.0; 4], 0.0), "tick {k}: rotors stopped");
            // Every other vehicle flies exactly as in the run without parking.
            for (i, (u, v)) in r.vehicles.iter().zip(&g.vehicles).enumerate().filter(|(i, _)| *i != b) {
                assert_eq!(u.pos.map(f64::to_bits), v.pos.map(f64::to_bits), "tick {k} vehicle {i}");
            }
            if k == 5 {
                // Still in the closest-pair check, at its ground position.
                assert_eq!(r.min_distance.to_bits(), dist(r.vehicles[a].pos, at).to_bits());
                assert!(r.min_distance < d0, "{} vs {d0}", r.min_distance);
                assert_eq!(r.min_pair, (a as u32, b as u32));
            }
        }
    }
}
