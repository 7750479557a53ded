//! The planner's record of a run: `alpha.csv`, `plan.csv` and `plan.json`, written by
//! `mlcd plan`, `mlcd sim` and `mlcd run` alike.
//!
//! - `alpha.csv`: `t,alpha_1,…,alpha_{n_pl}`, the smoothed α (what the leaders fly) per tick;
//! - `plan.csv`: `t,p_x,p_y,p_z,s_x,s_y,s_z,sigma_1..sigma_T,min_distance`: the nominal position
//!   `p = Δα + s` (eq. 6/15, the mean of every desired position), s(t), σ_min(Q_j) of the
//!   smoothed α per triangle, and the smallest pairwise distance of all desired positions;
//! - `plan.json`: [`PlanSummary`] (in [`crate::output::plan`]).
//!
//! Files are written as `NAME.tmp` and renamed when [`PlanRecorder::finish`] succeeds, so a
//! failed run never leaves a truncated file under the final name (the `.tmp` files of a failed
//! run are removed when the recorder is dropped).

use mlcd_common::formation::Formation;
use mlcd_common::jet::Jet3;
use mlcd_common::planner::{PlanTick, SolverStats};
use mlcd_common::safety::{self, AlphaBounds, SIGMA_RTOL};
use mlcd_common::scenario::Scenario;
use std::path::{Path, PathBuf};

pub use crate::output::plan::{MinDistance, PlanSummary, SolveStats};
pub use crate::output::RecordError;
use crate::output::{io_err, Pending};

/// What [`PlanRecorder::record`] measured at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickSafety {
    /// Smallest pairwise desired distance (m).
    pub min_distance: f64,
    /// The dense agent indices at it.
    pub pair: (usize, usize),
    /// True when some triangle's σ_min < λ_j.
    pub violated: bool,
}

/// Writes the planner record of a run, tick by tick, and aggregates `plan.json`.
pub struct PlanRecorder {
    f: Formation,
    dir: PathBuf,
    alpha_csv: Pending,
    plan_csv: Pending,
    summary: PlanSummary,
    jets: Vec<Jet3>,
    pos: Vec<[f64; 3]>,
    alpha0: Vec<f64>,
    sigma: Vec<f64>,
    solve_us: Vec<f64>,
}

impl PlanRecorder {
    /// Creates `dir` if needed and opens the CSVs (as `.tmp`), writing their headers.
    pub fn create(dir: &Path, sc: &Scenario, f: &Formation, bounds: &AlphaBounds) -> Result<Self, RecordError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let n_pl = f.n_pl();
        let nt = f.triangles.len();
        // A stale plan.json of an earlier run must not sit next to this run's files.
        let stale = dir.join("plan.json");
        if stale.exists() {
            std::fs::remove_file(&stale).map_err(io_err(&stale))?;
        }
        let mut alpha_csv = Pending::create(dir, "alpha.csv")?;
        let mut plan_csv = Pending::create(dir, "plan.csv")?;
        let mut h = String::from("t");
        for l in 1..=n_pl {
            h.push_str(&format!(",alpha_{l}"));
        }
        alpha_csv.line(&h)?;
        let mut h = String::from("t,p_x,p_y,p_z,s_x,s_y,s_z");
        for j in 1..=nt {
            h.push_str(&format!(",sigma_{j}"));
        }
        h.push_str(",min_distance");
        plan_csv.line(&h)?;
        let summary = PlanSummary {
            scenario: sc.scenario.name.clone(),
            objective: sc.planner.objective.name().to_string(),
            constraints: sc.planner.constraints.name().to_string(),
            rate_hz: sc.planner.rate_hz,
            ticks: 0,
            solve_us: SolveStats::default(),
            leader_ids: f.primary.iter().map(|&i| f.ids[i]).collect(),
            alpha_min: vec![f64::INFINITY; n_pl],
            alpha_max: vec![f64::NEG_INFINITY; n_pl],
            sigma_min: vec![f64::INFINITY; nt],
            lambda: safety::lambdas(sc, f),
            min_distance: MinDistance { value: f64::INFINITY, t: 0.0, agents: [0, 0] },
            safety_violations: 0,
            violation_fraction: 0.0,
            violations_per_triangle: vec![0; nt],
            first_violation_t: None,
            distance_bound: 2.0 * (sc.safety.delta + sc.safety.epsilon),
            distance_violations: 0,
            solver: None,
            bounds: bounds.clone(),
        };
        Ok(Self {
            f: f.clone(),
            dir: dir.to_path_buf(),
            alpha_csv,
            plan_csv,
            summary,
            jets: vec![Jet3::default(); f.len()],
            pos: vec![[0.0; 3]; f.len()],
            alpha0: vec![0.0; n_pl],
            sigma: vec![0.0; nt],
            solve_us: Vec::new(),
        })
    }

    /// Records one tick: a row of each CSV, and the aggregates.
    pub fn record(&mut self, tick: &PlanTick) -> Result<TickSafety, RecordError> {
        let f = &self.f;
        for (a, j) in self.alpha0.iter_mut().zip(&tick.alpha) {
            *a = j[0];
        }
        f.desired_jets(&tick.alpha, &tick.s, &mut self.jets);
        for (p, j) in self.pos.iter_mut().zip(&self.jets) {
            *p = j.pos();
        }
        let (d, i, j) = safety::min_distance(&self.pos);
        safety::triangle_sigmas_into(f, &self.alpha0, &mut self.sigma);
        let p = f.nominal(&self.alpha0, tick.s.pos());
        let s = tick.s.pos();

        let mut line = format!("{}", tick.t);
        for a in &self.alpha0 {
            line.push_str(&format!(",{a}"));
        }
        self.alpha_csv.line(&line)?;
        let mut line = format!("{},{},{},{},{},{},{}", tick.t, p[0], p[1], p[2], s[0], s[1], s[2]);
        for x in &self.sigma {
            line.push_str(&format!(",{x}"));
        }
        line.push_str(&format!(",{d}"));
        self.plan_csv.line(&line)?;

        let sm = &mut self.summary;
        sm.ticks += 1;
        for (l, &a) in self.alpha0.iter().enumerate() {
            sm.alpha_min[l] = sm.alpha_min[l].min(a);
            sm.alpha_max[l] = sm.alpha_max[l].max(a);
        }
        let mut violated = false;
        for (jt, &x) in self.sigma.iter().enumerate() {
            sm.sigma_min[jt] = sm.sigma_min[jt].min(x);
            if x < sm.lambda[jt] * (1.0 - SIGMA_RTOL) {
                violated = true;
                sm.violations_per_triangle[jt] += 1;
            }
        }
        if violated {
            sm.safety_violations += 1;
            sm.first_violation_t.get_or_insert(tick.t);
        }
        if d < sm.distance_bound * (1.0 - SIGMA_RTOL) {
            sm.distance_violations += 1;
        }
        if d < sm.min_distance.value {
            sm.min_distance = MinDistance { value: d, t: tick.t, agents: [f.ids[i], f.ids[j]] };
        }
        self.solve_us.push(tick.solve_us);
        Ok(TickSafety { min_distance: d, pair: (i, j), violated })
    }

    /// Records the strict planner's counts (written to `plan.json` by [`PlanRecorder::finish`]).
    pub fn set_solver_stats(&mut self, stats: SolverStats) {
        self.summary.solver = Some(stats);
    }

    /// The aggregates so far.
    pub fn summary(&self) -> &PlanSummary {
        &self.summary
    }

    /// Flushes and renames the CSVs and writes `plan.json` (atomically); returns the summary.
    pub fn finish(mut self) -> Result<PlanSummary, RecordError> {
        let mut v = std::mem::take(&mut self.solve_us);
        v.sort_by(f64::total_cmp);
        let pct = |q: f64| -> f64 { mlcd_common::stats::quantile_sorted(&v, q).unwrap_or(0.0) };
        self.summary.solve_us = SolveStats {
            p50: pct(0.5),
            p99: pct(0.99),
            max: v.last().copied().unwrap_or(0.0),
            mean: if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 },
        };
        let sm = &mut self.summary;
        sm.violation_fraction = if sm.ticks == 0 { 0.0 } else { sm.safety_violations as f64 / sm.ticks as f64 };
        self.alpha_csv.commit()?;
        self.plan_csv.commit()?;
        crate::output::write_json(&self.dir, "plan.json", &self.summary)?;
        Ok(self.summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mlcd_common::planner::Planner;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("mlcd-plan-record-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn recorder_writes_three_complete_files() {
        let (sc, f) = mlcd_common::load::load(None).expect("loads");
        let mut p = Planner::new(&sc, &f).expect("planner");
        let dir = tmpdir("ok");
        let mut rec = PlanRecorder::create(&dir, &sc, &f, p.bounds()).expect("create");
        assert!(!dir.join("alpha.csv").exists(), "not complete before finish");
        for k in 0..25 {
            let t = p.tick(k).expect("tick");
            let ts = rec.record(t).expect("record");
            assert!(ts.min_distance > 0.0);
        }
        let s = rec.finish().expect("finish");
        let alpha = std::fs::read_to_string(dir.join("alpha.csv")).expect("alpha.csv");
        let plan = std::fs::read_to_string(dir.join("plan.csv")).expect("plan.csv");
        let lines: Vec<&str> = alpha.lines().collect();
        assert_eq!(lines[0], "t,alpha_1,alpha_2,alpha_3,alpha_4,alpha_5,alpha_6,alpha_7");
        assert_eq!(lines.len(), 26);
        let plines: Vec<&str> = plan.lines().collect();
        assert_eq!(plines[0], "t,p_x,p_y,p_z,s_x,s_y,s_z,sigma_1,sigma_2,sigma_3,sigma_4,sigma_5,sigma_6,min_distance");
        assert_eq!(plines.len(), 26);
        assert!(plines[1..].iter().all(|l| l.split(',').count() == 14));
        let json: PlanSummary =
            serde_json::from_str(&std::fs::read_to_string(dir.join("plan.json")).expect("plan.json")).expect("parses");
        assert_eq!(json, s);
        assert_eq!(json.ticks, 25);
        assert_eq!(json.objective, "paper");
        assert_eq!(json.alpha_min.len(), 7);
        assert_eq!(json.sigma_min.len(), 6);
        // The paper box violates σ_min ≥ λ at t = 0 already (α_1 = 0.6 next to α_2 = 1.58).
        assert_eq!(json.first_violation_t, Some(0.0));
        assert_eq!(json.safety_violations, 25);
        assert!(std::fs::read_dir(&dir).expect("dir").all(|e| !e
            .expect("entry")
            .path()
            .to_string_lossy()
            .ends_with(".tmp")));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_unfinished_record_leaves_no_file_behind() {
        let (sc, f) = mlcd_common::load::load(None).expect("loads");
        let mut p = Planner::new(&sc, &f).expect("planner");
        let dir = tmpdir("abort");
        std::fs::create_dir_all(&dir).expect("mkdir");
        std::fs::write(dir.join("plan.json"), "stale").expect("stale file");
        {
            let mut rec = PlanRecorder::create(&dir, &sc, &f, p.bounds()).expect("create");
            rec.record(p.tick(0).expect("tick")).expect("record");
        }
        let left: Vec<_> = std::fs::read_dir(&dir).expect("dir").map(|e| e.expect("entry").file_name()).collect();
        assert!(left.is_empty(), "left behind: {left:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
