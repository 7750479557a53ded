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
//! Vehicles are independent between ticks, so large teams are split into contiguous chunks
//! (about [`World::CHUNKS_PER_THREAD`] per thread) and each tick is one run of a
//! [`crate::pool::Pool`]: persistent worker threads, parked between ticks, and the calling
//! thread claim the tick's tasks in order — sample every chunk at t_k, the closest pair of the
//! sampled positions on a grid ([`crate::spatial::PairFinder`], kept across ticks: O(N log N),
//! no allocation per tick), step every chunk to t_{k+1} — so the sampling and the closest pair
//! run beside the integration and a thread that is slower or descheduled leaves its chunks to
//! the others. Each task writes only its chunk's slot; the samples, the error sums
//! (`err_max = max_i e_i`, `err_mean = (Σ_i e_i)/N`, summed in the team's order) and the
//! controller faults are merged in the team's order afterwards: the result is identical to
//! the one-thread pass, bit for bit (tested). Teams below [`World::MIN_VEHICLES_PER_THREAD`]
//! per thread stay on the calling thread (one chunk, no worker).
//!
//! Parking (issue 9 §2): the vehicle of a dead agent that landed under failsafe `land` is
//! parked by [`World::park`]: from then on it is no longer integrated, its rotor speeds and
//! thrust are 0 in every record, and it stays in the closest-pair check at its ground
//! position. A run in which nothing is parked takes exactly the same steps as before (the
//! parked flag is only read).

use crate::formation::{dist, Formation};
use crate::jet::Jet3;
use crate::pool::{lock, Pool};
use crate::quad::{ControllerFault, Vehicle};
use crate::scenario::Scenario;
use crate::telemetry::{TickRecord, VehicleSample};
use std::sync::{Condvar, Mutex, RwLock};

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
    /// The worker threads could not be started.
    #[error("unable to start the vehicle worker threads: {0}")]
    Spawn(String),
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

/// One tick's inputs, published before the pool runs.
#[derive(Debug, Clone, Copy, Default)]
struct TickInput {
    t_k: f64,
}

/// A contiguous chunk of vehicles, only ever locked by the one task that works on it.
struct Chunk {
    vehicles: Vec<Vehicle>,
    /// Faulted steps per vehicle since its last sample.
    pending: Vec<u32>,
}

/// What a chunk's tasks produced this tick.
#[derive(Default)]
struct ChunkOut {
    samples: Vec<VehicleSample>,
    positions: Vec<[f64; 3]>,
    /// (global index, fault) in vehicle and step order.
    faults: Vec<(usize, ControllerFault)>,
}

/// The closest-pair task's finder and result.
struct Closest {
    pairs: crate::spatial::PairFinder,
    positions: Vec<[f64; 3]>,
    result: (f64, usize, usize),
}

/// The world's tick as a [`crate::pool::Job`] of `2m + 1` tasks over its `m` chunks:
///
/// ```text
/// 0 … m−1     sample chunk c at t_k (record its vehicles against their jets, copy positions)
/// m           the closest pair of the positions sampled at t_k (grid, spatial::PairFinder)
/// m+1 … 2m    step chunk c: every vehicle follows its jet's Taylor extrapolation to t_{k+1}
/// ```
///
/// Tasks are claimed in that order, so every sample task is claimed (and is running or done)
/// before any later one; tasks from m on wait until all samples are done. Each task writes
/// only its chunk's slot and does per vehicle exactly the floating-point operations of the
/// one-thread pass, so the tick's result does not depend on which thread ran what.
struct TickJob {
    chunk: usize,
    chunks: Vec<(Mutex<Chunk>, Mutex<ChunkOut>)>,
    jets: RwLock<Vec<Jet3>>,
    input: Mutex<TickInput>,
    closest: Mutex<Closest>,
    /// Sample tasks done this tick.
    sampled: Mutex<usize>,
    sampled_cv: Condvar,
    steps: usize,
    h: f64,
}

impl TickJob {
    fn sample(&self, c: usize) {
        struct Counted<'a>(&'a TickJob);
        impl Drop for Counted<'_> {
            fn drop(&mut self) {
                let mut n = lock(&self.0.sampled);
                *n += 1;
                if *n == self.0.chunks.len() {
                    self.0.sampled_cv.notify_all();
                }
            }
        }
        let _counted = Counted(self);
        let (chunk, out) = &self.chunks[c];
        let (mut chunk, mut out) = (lock(chunk), lock(out));
        let jets = self.jets.read().unwrap_or_else(std::sync::PoisonError::into_inner);
        let base = c * self.chunk;
        let out = &mut *out;
        out.samples.clear();
        out.positions.clear();
        let chunk = &mut *chunk;
        for (o, v) in chunk.vehicles.iter().enumerate() {
            let jet = &jets[base + o];
            let pos = v.position();
            out.samples.push(VehicleSample {
                des: jet.pos(),
                pos,
                err: dist(pos, jet.pos()),
                rotors: v.rotor_speeds(),
                thrust: v.thrust(),
                faults: std::mem::take(&mut chunk.pending[o]),
                _pad: 0,
            });
            out.positions.push(pos);
        }
    }

    fn wait_sampled(&self) {
        let mut n = lock(&self.sampled);
        while *n < self.chunks.len() {
            n = self.sampled_cv.wait(n).unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }

    fn closest(&self) {
        let mut cl = lock(&self.closest);
        let cl = &mut *cl;
        cl.positions.clear();
        for (_, out) in &self.chunks {
            cl.positions.extend_from_slice(&lock(out).positions);
        }
        cl.result = cl.pairs.closest(&cl.positions);
    }

    fn step(&self, c: usize) {
        let TickInput { t_k } = *lock(&self.input);
        let (steps, h) = (self.steps, self.h);
        let (chunk, out) = &self.chunks[c];
        let mut chunk = lock(chunk);
        let jets = self.jets.read().unwrap_or_else(std::sync::PoisonError::into_inner);
        let base = c * self.chunk;
        let mut faults = Vec::new();
        for (o, v) in chunk.vehicles.iter_mut().enumerate() {
            if v.is_parked() {
                continue;
            }
            let jet = &jets[base + o];
            let follow = |tau: f64| jet.taylor(tau - t_k);
            for s in 0..steps {
                let t = t_k + s as f64 * h;
                if let Err(fault) = v.step(t, h, &follow) {
                    faults.push((base + o, fault));
                }
            }
        }
        drop(jets);
        let mut out = lock(out);
        out.faults.clear();
        out.faults.append(&mut faults);
    }
}

impl crate::pool::Job for TickJob {
    fn tasks(&self) -> usize {
        2 * self.chunks.len() + 1
    }

    fn run(&self, task: usize) {
        let m = self.chunks.len();
        if task < m {
            self.sample(task);
            return;
        }
        self.wait_sampled();
        if task == m {
            self.closest();
        } else {
            self.step(task - m - 1);
        }
    }
}

/// All vehicles of the team.
pub struct World {
    ids: Vec<u32>,
    rate_hz: f64,
    record: TickRecord,
    pool: Pool<TickJob>,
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

    /// Chunks per thread: small enough that a thread that is descheduled (the machine is
    /// shared) or slower leaves its remaining chunks to the others.
    pub const CHUNKS_PER_THREAD: usize = 16;

    /// Fewest vehicles in a chunk (with worker threads).
    pub const MIN_CHUNK: usize = 32;

    /// Steps the vehicles on `threads` threads at most (1: on the calling thread; the
    /// calling thread is one of them). The default is the machine's parallelism, limited by
    /// [`Self::MIN_VEHICLES_PER_THREAD`]. Errors: the worker threads could not be started.
    pub fn with_threads(self, threads: usize) -> Result<Self, WorldError> {
        let threads = threads.max(1);
        if threads == self.pool.workers() + 1 {
            return Ok(self);
        }
        let World { ids, rate_hz, record, pool, fault_events, fault_count } = self;
        let mut vehicles = Vec::with_capacity(ids.len());
        let mut pending = Vec::with_capacity(ids.len());
        for (chunk, _) in &pool.job().chunks {
            let mut c = lock(chunk);
            vehicles.append(&mut c.vehicles);
            pending.append(&mut c.pending);
        }
        let (steps, h) = (pool.job().steps, pool.job().h);
        drop(pool);
        let pool = Self::pool(vehicles, pending, steps, h, threads)?;
        Ok(World { ids, rate_hz, record, pool, fault_events, fault_count })
    }

    /// The chunks and the pool of `threads − 1` workers over `vehicles`.
    fn pool(
        mut vehicles: Vec<Vehicle>,
        mut pending: Vec<u32>,
        steps: usize,
        h: f64,
        threads: usize,
    ) -> Result<Pool<TickJob>, WorldError> {
        let n = vehicles.len();
        let chunk =
            if threads <= 1 { n.max(1) } else { n.div_ceil(threads * Self::CHUNKS_PER_THREAD).max(Self::MIN_CHUNK) };
        let mut chunks = Vec::with_capacity(n.div_ceil(chunk));
        while !vehicles.is_empty() {
            let rest = vehicles.split_off(chunk.min(vehicles.len()));
            let rest_pending = pending.split_off(chunk.min(pending.len()));
            let out = ChunkOut {
                samples: Vec::with_capacity(vehicles.len()),
                positions: Vec::with_capacity(vehicles.len()),
                faults: Vec::new(),
            };
            chunks.push((Mutex::new(Chunk { vehicles, pending }), Mutex::new(out)));
            vehicles = rest;
            pending = rest_pending;
        }
        let job = TickJob {
            chunk,
            chunks,
            jets: RwLock::new(vec![Jet3::default(); n]),
            input: Mutex::new(TickInput::default()),
            closest: Mutex::new(Closest {
                pairs: crate::spatial::PairFinder::new(),
                positions: Vec::with_capacity(n),
                result: (f64::INFINITY, 0, 0),
            }),
            sampled: Mutex::new(0),
            sampled_cv: Condvar::new(),
            steps,
            h,
        };
        Pool::new(job, threads - 1, "mlcd-vehicles").map_err(|e| WorldError::Spawn(e.to_string()))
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
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(f.len() / Self::MIN_VEHICLES_PER_THREAD)
            .max(1);
        let pool = Self::pool(vehicles, vec![0; f.len()], sc.steps_per_tick(), sc.vehicle.step, threads)?;
        Ok(World {
            ids: f.ids.clone(),
            rate_hz: sc.planner.rate_hz,
            record,
            pool,
            fault_events: Vec::new(),
            fault_count: 0,
        })
    }

    /// Number of vehicles.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// True when there are no vehicles.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Parks vehicle `i` (dense index) on the ground plane at `ground_z` with its rotors
    /// stopped ([`Vehicle::park`]); it is not integrated any more. Idempotent; an index out
    /// of range is ignored (false).
    pub fn park(&mut self, i: usize, ground_z: f64) -> bool {
        let job = self.pool.job();
        match job.chunks.get(i / job.chunk) {
            Some((chunk, _)) => match lock(chunk).vehicles.get_mut(i % job.chunk) {
                Some(v) => {
                    v.park(ground_z);
                    true
                }
                None => false,
            },
            None => false,
        }
    }

    /// How many vehicles are parked.
    pub fn parked(&self) -> usize {
        self.pool.job().chunks.iter().map(|(c, _)| lock(c).vehicles.iter().filter(|v| v.is_parked()).count()).sum()
    }

    /// A copy of every vehicle, in the formation's dense order.
    pub fn vehicles(&self) -> Vec<Vehicle> {
        self.pool.job().chunks.iter().flat_map(|(c, _)| lock(c).vehicles.clone()).collect()
    }

    /// Worker threads besides the calling thread.
    pub fn workers(&self) -> usize {
        self.pool.workers()
    }

    /// t_k = k / rate, the one formula every node uses for tick times.
    pub fn tick_time(k: u64, rate_hz: f64) -> f64 {
        k as f64 / rate_hz
    }

    /// Records every vehicle at t_k against the tick's desired jets, then integrates every
    /// vehicle to t_{k+1} following its jet's Taylor extrapolation (the tasks of `TickJob`,
    /// on the pool; the faults and the record are then merged in the team's order).
    pub fn advance(&mut self, k: u64, desired: &[Jet3]) -> Result<&TickRecord, WorldError> {
        if desired.len() != self.ids.len() {
            return Err(WorldError::Jets { expected: self.ids.len(), got: desired.len() });
        }
        let t_k = Self::tick_time(k, self.rate_hz);
        {
            let job = self.pool.job();
            job.jets.write().unwrap_or_else(std::sync::PoisonError::into_inner).copy_from_slice(desired);
            *lock(&job.input) = TickInput { t_k };
            *lock(&job.sampled) = 0;
        }
        self.pool.run().map_err(|_| WorldError::Worker)?;
        let job = self.pool.job();
        let r = &mut self.record;
        r.k = k;
        r.t = t_k;
        let mut faults = Vec::new();
        let mut at = 0;
        for (_, out) in &job.chunks {
            let out = lock(out);
            r.vehicles[at..at + out.samples.len()].copy_from_slice(&out.samples);
            at += out.samples.len();
            faults.extend_from_slice(&out.faults);
        }
        let (mut err_max, mut err_sum) = (0.0f64, 0.0);
        for v in &r.vehicles {
            err_max = err_max.max(v.err);
            err_sum += v.err;
        }
        r.err_max = err_max;
        r.err_mean = err_sum / self.ids.len().max(1) as f64;
        let (dmin, a, b) = lock(&job.closest).result;
        r.min_distance = dmin;
        r.min_pair = (a as u32, b as u32);
        for (i, fault) in faults {
            if let Some((c, _)) = job.chunks.get(i / job.chunk) {
                lock(c).pending[i % job.chunk] += 1;
            }
            self.fault_count += 1;
            if self.fault_events.len() < Self::MAX_FAULT_EVENTS {
                self.fault_events.push(FaultEvent { k, agent: self.ids[i], fault });
            }
        }
        Ok(&self.record)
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
        let mut one = World::new(&sc, &f, &jets(&f, 0, rate)).expect("world").with_threads(1).expect("threads");
        let mut two = World::new(&sc, &f, &jets(&f, 0, rate)).expect("world").with_threads(2).expect("threads");
        let mut three = World::new(&sc, &f, &jets(&f, 0, rate)).expect("world").with_threads(3).expect("threads");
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
        let mut w = World::new(&sc, &f, &jets(0)).expect("world").with_threads(1).expect("threads");
        let mut free = World::new(&sc, &f, &jets(0)).expect("world").with_threads(1).expect("threads");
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
