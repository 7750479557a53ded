//! The recorder of a run: `tracking.csv`, `agents.csv` and the vehicle half of
//! `summary.json`. `mlcd sim` feeds it in-process, `mlcd run` from the physics node's
//! telemetry; the same code writes both, so a lockstep run's files equal the reference's.
//!
//! Files are written as `<name>.tmp` and renamed when the run finishes, so a crash never
//! leaves a half-written file that looks complete.

use mlcd_common::formation::{dist, Formation};
use mlcd_common::jet::Jet3;
use mlcd_common::scenario::Scenario;
use mlcd_common::telemetry::TickRecord;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::output::summary::{
    AlphaBox, ControllerFaultEvent, FaultRecord, FormationAgent, FormationSummary, Range, Runtime, SimRuntime, Summary,
    SwarmFacts, SwarmRuntime, TrackingError, VehicleSummary,
};
use crate::output::Pending;
pub use crate::output::{write_atomic, RecordError};

/// `{min, max}` accumulator.
#[derive(Debug, Clone, Copy)]
struct Extent {
    min: f64,
    max: f64,
}

impl Extent {
    fn new() -> Self {
        Self { min: f64::INFINITY, max: f64::NEG_INFINITY }
    }
    fn add(&mut self, x: f64) {
        self.min = self.min.min(x);
        self.max = self.max.max(x);
    }
    fn summary(&self) -> Range {
        Range { min: self.min, max: self.max }
    }
}

/// Records the vehicles of a run.
pub struct VehicleRecorder {
    ids: Vec<u32>,
    layers: Vec<u32>,
    tracking: Pending,
    agents: Pending,
    log_every: u64,
    collision_distance: f64,
    a_max: f64,
    errors: Vec<f64>,
    per_agent_max: Vec<f64>,
    min_distance: f64,
    min_pair: (u32, u32),
    min_distance_t: f64,
    collisions: BTreeSet<(u32, u32)>,
    containment_violations: u64,
    /// Vehicles of dead agents (issue 9): outside the formation, not held to its containment
    /// ball (a landed wreck stays behind); still in the collision checks.
    pub wrecked: Vec<bool>,
    thrust: Extent,
    rotor: Extent,
    faults: u64,
    ticks: u64,
    /// Scratch for the collision check: the tick's positions and the grid.
    positions: Vec<[f64; 3]>,
    pairs: mlcd_common::spatial::PairFinder,
}

impl VehicleRecorder {
    /// Opens `tracking.csv` and `agents.csv` in `dir`.
    pub fn create(dir: &Path, sc: &Scenario, f: &Formation, log_hz: f64) -> Result<Self, RecordError> {
        let mut tracking = Pending::create(dir, "tracking.csv")?;
        tracking.line("t,err_max,err_mean,min_distance")?;
        let mut agents = Pending::create(dir, "agents.csv")?;
        agents.line("t,agent,layer,des_x,des_y,des_z,x,y,z,error,w1,w2,w3,w4,thrust")?;
        let log_every = (sc.planner.rate_hz / log_hz).round().max(1.0) as u64;
        Ok(Self {
            ids: f.ids.clone(),
            layers: f.layer.clone(),
            tracking,
            agents,
            log_every,
            collision_distance: 2.0 * sc.safety.epsilon,
            a_max: sc.safety.a_max,
            errors: Vec::new(),
            per_agent_max: vec![0.0; f.len()],
            min_distance: f64::INFINITY,
            min_pair: (0, 0),
            min_distance_t: 0.0,
            collisions: BTreeSet::new(),
            containment_violations: 0,
            wrecked: vec![false; f.len()],
            thrust: Extent::new(),
            rotor: Extent::new(),
            faults: 0,
            ticks: 0,
            positions: Vec::new(),
            pairs: mlcd_common::spatial::PairFinder::new(),
        })
    }

    /// Records one tick; `s` is the team's desired centre s(t_k) (the containment ball's centre).
    pub fn record(&mut self, r: &TickRecord, s: &Jet3) -> Result<(), RecordError> {
        self.ticks += 1;
        self.tracking.line(&format!("{},{:e},{:e},{}", r.t, r.err_max, r.err_mean, r.min_distance))?;
        if r.min_distance < self.min_distance {
            let id = |i: u32| self.ids.get(i as usize).copied();
            let (Some(a), Some(b)) = (id(r.min_pair.0), id(r.min_pair.1)) else {
                return Err(RecordError {
                    path: "tracking.csv".into(),
                    source: std::io::Error::other(format!(
                        "tick {} names the closest pair of vehicles ({}, {}) outside the {} vehicles",
                        r.k,
                        r.min_pair.0,
                        r.min_pair.1,
                        self.ids.len()
                    )),
                });
            };
            self.min_distance = r.min_distance;
            self.min_pair = (a, b);
            self.min_distance_t = r.t;
        }
        if r.min_distance < self.collision_distance {
            // Every pair closer than the collision distance, on a grid (no O(N²) pass): the
            // same pairs as the all-pairs loop, since `pairs_within` tests `|a − b| < d`.
            self.positions.clear();
            self.positions.extend(r.vehicles.iter().map(|v| v.pos));
            for (a, b) in self.pairs.within(&self.positions, self.collision_distance) {
                self.collisions.insert((self.ids[a], self.ids[b]));
            }
        }
        let log = r.k.is_multiple_of(self.log_every);
        for (i, v) in r.vehicles.iter().enumerate() {
            self.errors.push(v.err);
            self.per_agent_max[i] = self.per_agent_max[i].max(v.err);
            self.thrust.add(v.thrust);
            for w in v.rotors {
                self.rotor.add(w);
            }
            self.faults += u64::from(v.faults);
            if dist(v.pos, s.pos()) > self.a_max && !self.wrecked[i] {
                self.containment_violations += 1;
            }
            if log {
                self.agents.line(&format!(
                    "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.3e},{:.4},{:.4},{:.4},{:.4},{:.6}",
                    r.t,
                    self.ids[i],
                    self.layers[i],
                    v.des[0],
                    v.des[1],
                    v.des[2],
                    v.pos[0],
                    v.pos[1],
                    v.pos[2],
                    v.err,
                    v.rotors[0],
                    v.rotors[1],
                    v.rotors[2],
                    v.rotors[3],
                    v.thrust
                ))?;
            }
        }
        Ok(())
    }

    /// Commits the CSVs and returns the vehicle half of `summary.json`.
    pub fn finish(mut self) -> Result<VehicleSummary, RecordError> {
        self.tracking.commit()?;
        self.agents.commit()?;
        let n = self.errors.len();
        let p99 = if n == 0 {
            0.0
        } else {
            let idx = mlcd_common::stats::rank(n, 0.99) - 1; // nearest rank
            let (_, v, _) = self.errors.select_nth_unstable_by(idx, f64::total_cmp);
            *v
        };
        let max = self.per_agent_max.iter().copied().fold(0.0, f64::max);
        let per_agent_max = self.ids.iter().zip(&self.per_agent_max).map(|(id, e)| (id.to_string(), *e)).collect();
        Ok(VehicleSummary {
            tracking_error: TrackingError { max, p99, per_agent_max },
            min_distance: self.min_distance,
            min_distance_pair: [self.min_pair.0, self.min_pair.1],
            min_distance_t: self.min_distance_t,
            collision_distance: self.collision_distance,
            collisions: self.collisions.len(),
            collision_pairs: self.collisions.iter().take(50).map(|p| [p.0, p.1]).collect(),
            containment_violations: self.containment_violations,
            thrust: self.thrust.summary(),
            rotor_speed: self.rotor.summary(),
            controller_faults: self.faults,
            vehicle_ticks: self.ticks,
        })
    }
}

/// The formation as the figures want it: agents with layer, reference and leaders; triangles
/// as `[core, l, m]` agent ids.
pub fn formation_summary(f: &Formation) -> FormationSummary {
    let agents = (0..f.len())
        .map(|i| FormationAgent {
            id: f.ids[i],
            layer: f.layer[i],
            reference: f.reference[i],
            leaders: f.rows[i].leaders.iter().map(|&j| f.ids[j]).collect(),
            weights: f.rows[i].weights.clone(),
        })
        .collect();
    let core = f.ids[f.primary[f.n_pl() - 1]];
    let triangles = f.triangles.iter().map(|t| [core, f.ids[f.primary[t.l]], f.ids[f.primary[t.m]]]).collect();
    FormationSummary { agents, triangles }
}

/// The run's own facts: the head of `summary.json`, before the vehicles' and the planner's
/// records are added by [`RunRecorder::finish`].
#[derive(Debug, Clone)]
pub struct RunFacts {
    /// `sim`, `process` or `thread`.
    pub mode: String,
    /// Number of ticks recorded.
    pub ticks: u64,
    /// Wall time (s).
    pub wall_s: f64,
    /// The vehicles' controller faults in detail.
    pub controller_fault_events: Vec<ControllerFaultEvent>,
    /// The node faults (a sim: none).
    pub faults: Vec<FaultRecord>,
    /// A swarm run's clock, processes and latency.
    pub swarm: Option<SwarmFacts>,
    /// A swarm run's runtime facts.
    pub runtime: Option<SwarmRuntime>,
}

/// Everything a run writes: the planner's files (`alpha.csv`, `plan.csv`, `plan.json`) and the
/// vehicles' (`tracking.csv`, `agents.csv`), and finally `summary.json`.
pub struct RunRecorder {
    plan: crate::plan_record::PlanRecorder,
    vehicles: VehicleRecorder,
    dir: PathBuf,
    formation: FormationSummary,
    delta: f64,
    scenario: String,
    rate_hz: f64,
    vehicle_step_s: f64,
    objective: String,
    constraints: String,
    agents: usize,
    /// `run.mcap` / the live view (issue 14), when on.
    recording: Option<crate::recording::Recording>,
}

impl RunRecorder {
    /// Marks the vehicle of dense agent `i` as a dead agent's (or back: `false`).
    pub fn set_wrecked(&mut self, i: usize, wrecked: bool) {
        if let Some(w) = self.vehicles.wrecked.get_mut(i) {
            *w = wrecked;
        }
    }

    /// Opens every file of a run in `dir` (which must exist).
    pub fn create(
        dir: &Path,
        sc: &Scenario,
        f: &Formation,
        bounds: &mlcd_common::safety::AlphaBounds,
        log_hz: f64,
    ) -> Result<Self, RecordError> {
        let plan = crate::plan_record::PlanRecorder::create(dir, sc, f, bounds)?;
        let vehicles = VehicleRecorder::create(dir, sc, f, log_hz)?;
        Ok(Self {
            plan,
            vehicles,
            dir: dir.to_path_buf(),
            formation: formation_summary(f),
            delta: sc.safety.delta,
            scenario: sc.scenario.name.clone(),
            rate_hz: sc.planner.rate_hz,
            vehicle_step_s: sc.vehicle.step,
            objective: sc.planner.objective.name().to_string(),
            constraints: sc.planner.constraints.name().to_string(),
            agents: f.len(),
            recording: None,
        })
    }

    /// Also records every tick into `recording` (`run.mcap`, the live view).
    pub fn attach(&mut self, recording: Option<crate::recording::Recording>) {
        self.recording = recording;
    }

    /// Swarm runs, before [`RunRecorder::record`] of the same tick: hands the recording the
    /// supervisor's fault records and the tick's timing (`origin_ns`, `received_ns`, `pubs`).
    pub fn swarm_tick(
        &mut self,
        f: &Formation,
        sup: &crate::launch::supervise::Supervisor,
        tick: &mlcd_common::wire::TelemetryHeader,
        pubs: &[(u64, u64)],
    ) {
        if let Some(r) = self.recording.as_mut() {
            r.swarm(f, sup, tick.t, tick.tick, (tick.origin_ns, tick.received_ns), pubs);
        }
    }

    /// Records planner tick k and the vehicles at t_k.
    pub fn record(&mut self, plan: &mlcd_common::planner::PlanTick, tick: &TickRecord) -> Result<(), RecordError> {
        self.plan.record(plan)?;
        if let Some(r) = self.recording.as_mut() {
            r.tick(plan, tick);
        }
        self.vehicles.record(tick, &plan.s)
    }

    /// Commits every file and writes `summary.json`: the run's facts + the planner's record +
    /// the vehicles' record (+ the recording's, when on). Returns the summary.
    pub fn finish(mut self, head: RunFacts) -> Result<Summary, RecordError> {
        let recording = match self.recording.take() {
            Some(r) => Some(r.finish(&head.faults)?),
            None => None,
        };
        let plan = self.plan.finish()?;
        let vehicles = self.vehicles.finish()?;
        let duration_s = head.ticks as f64 / self.rate_hz;
        let runtime = match (head.runtime, recording) {
            (Some(mut r), recording) => {
                r.recording = recording;
                Some(Runtime::Swarm(Box::new(r)))
            }
            (None, Some(recording)) => Some(Runtime::Sim(SimRuntime { recording })),
            (None, None) => None,
        };
        let summary = Summary {
            mode: head.mode,
            scenario: self.scenario,
            agents: self.agents,
            duration_s,
            ticks: head.ticks,
            rate_hz: self.rate_hz,
            vehicle_step_s: self.vehicle_step_s,
            objective: self.objective,
            constraints: self.constraints,
            wall_s: head.wall_s,
            rtf: if head.wall_s > 0.0 { duration_s / head.wall_s } else { 0.0 },
            controller_fault_events: head.controller_fault_events,
            faults: head.faults,
            swarm: head.swarm,
            runtime,
            vehicles,
            lambda: plan.lambda.clone(),
            alpha_bounds: AlphaBox { min: plan.bounds.lower.clone(), max: plan.bounds.upper.clone() },
            delta: self.delta,
            safety_violations: plan.safety_violations,
            plan,
            formation: self.formation,
        };
        crate::output::write_json(&self.dir, "summary.json", &summary)?;
        Ok(summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mlcd_common::telemetry::VehicleSample;

    /// The collision pairs found on the grid are the all-pairs loop's: a team squeezed into a
    /// small box, so that many pairs (and chains of them) are closer than 2ε.
    #[test]
    fn collision_pairs_on_the_grid_are_the_all_pairs_ones() {
        let (sc, f) = mlcd_common::load::load(None).expect("embedded scenario");
        let dir = tempfile::tempdir().expect("tempdir");
        let mut rec = VehicleRecorder::create(dir.path(), &sc, &f, sc.runtime.log_hz).expect("recorder");
        let d = 2.0 * sc.safety.epsilon;
        let mut brute = BTreeSet::new();
        for k in 0..5u64 {
            let pos: Vec<[f64; 3]> = (0..f.len())
                .map(|i| {
                    let x = ((i * 37 + k as usize * 11) % 101) as f64 / 101.0;
                    let y = ((i * 53 + k as usize * 7) % 89) as f64 / 89.0;
                    [3.0 * x, 3.0 * y, 10.0 + 0.2 * ((i % 5) as f64)]
                })
                .collect();
            for a in 0..pos.len() {
                for b in a + 1..pos.len() {
                    if dist(pos[a], pos[b]) < d {
                        brute.insert((f.ids[a], f.ids[b]));
                    }
                }
            }
            let (dmin, a, b) = mlcd_common::spatial::closest_pair(&pos);
            let vehicles = pos.iter().map(|&p| VehicleSample { des: p, pos: p, ..VehicleSample::default() }).collect();
            let r = TickRecord {
                k,
                t: k as f64 / sc.planner.rate_hz,
                vehicles,
                err_max: 0.0,
                err_mean: 0.0,
                min_distance: dmin,
                min_pair: (a as u32, b as u32),
            };
            rec.record(&r, &Jet3::at_rest([1.5, 1.5, 10.0])).expect("record");
        }
        assert!(brute.len() > 20, "the test squeezes many pairs together: {}", brute.len());
        assert_eq!(rec.collisions, brute);
        let v = rec.finish().expect("finish");
        assert_eq!(v.collisions, brute.len());
    }
}
