//! The fault schedule: kill specs as the user writes them (`AGENT@T`, `random:K@T`,
//! `planner@T`, `physics@T`), stop specs (`AGENT@T+D`: a hang of D seconds), the seeded
//! generator and the resolved, time-ordered schedule.
//!
//! # Which tick a time names
//! A fault at simulated time `T` in a run at `rate` Hz names tick `k = ⌈T·rate − 10⁻⁹⌉`
//! ([`tick_of`]), the first tick whose time `k / rate` is not before `T`. A run of `ticks`
//! ticks has ticks `0 … ticks − 1`; a fault naming tick `ticks` or later cannot happen and is
//! refused ([`check_in_run`]) instead of being dropped.

/// Who a kill spec targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KillTarget {
    /// One agent, by id.
    Agent(u32),
    /// `K` distinct agents drawn with the run's seed.
    Random(u32),
    /// The planner process.
    Planner,
    /// The physics process (ends the run).
    Physics,
}

/// `TARGET@T`: kill `target` at simulated time `at` (s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KillSpec {
    /// Who.
    pub target: KillTarget,
    /// When (simulated seconds).
    pub at: f64,
}

/// Why a kill spec does not parse. Each message quotes the spec.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KillSpecError {
    /// No `@`.
    #[error("kill `{0}`: expected TARGET@SECONDS, e.g. 42@10 or planner@30")]
    NoTime(String),
    /// The time is not a number.
    #[error("kill `{spec}`: `{when}` is not a time in seconds")]
    Time {
        /// The spec.
        spec: String,
        /// The time as written.
        when: String,
    },
    /// The time is negative or not finite.
    #[error("kill `{0}`: the time must be a finite number ≥ 0")]
    TimeRange(String),
    /// `random:K` with K not a count.
    #[error("kill `{spec}`: `{count}` is not a count of agents")]
    Count {
        /// The spec.
        spec: String,
        /// K as written.
        count: String,
    },
    /// `random:0`.
    #[error("kill `{0}`: random:K needs K ≥ 1")]
    NoAgents(String),
    /// The target is none of the known forms.
    #[error("kill `{spec}`: `{who}` is neither an agent id nor planner, physics or random:K")]
    Target {
        /// The spec.
        spec: String,
        /// The target as written.
        who: String,
    },
}

impl KillSpec {
    /// Parses `AGENT@T`, `random:K@T`, `planner@T` or `physics@T`.
    pub fn parse(s: &str) -> Result<Self, KillSpecError> {
        let spec = || s.to_string();
        let (who, when) = s.split_once('@').ok_or_else(|| KillSpecError::NoTime(spec()))?;
        let at: f64 = when.trim().parse().map_err(|_| KillSpecError::Time { spec: spec(), when: when.to_string() })?;
        if !at.is_finite() || at < 0.0 {
            return Err(KillSpecError::TimeRange(spec()));
        }
        let who = who.trim();
        let target = if who == "planner" {
            KillTarget::Planner
        } else if who == "physics" {
            KillTarget::Physics
        } else if let Some(k) = who.strip_prefix("random:") {
            let count: u32 = k.parse().map_err(|_| KillSpecError::Count { spec: spec(), count: k.to_string() })?;
            if count == 0 {
                return Err(KillSpecError::NoAgents(spec()));
            }
            KillTarget::Random(count)
        } else {
            KillTarget::Agent(who.parse().map_err(|_| KillSpecError::Target { spec: spec(), who: who.to_string() })?)
        };
        Ok(Self { target, at })
    }
}

/// The tick a fault at simulated time `at` names in a run at `rate_hz`: `⌈at·rate − 10⁻⁹⌉`.
pub fn tick_of(at: f64, rate_hz: f64) -> u64 {
    (at * rate_hz - 1e-9).ceil().max(0.0) as u64
}

impl KillSpec {
    /// The target as written (`42`, `random:3`, `planner`, `physics`).
    pub fn target_name(&self) -> String {
        match self.target {
            KillTarget::Agent(id) => id.to_string(),
            KillTarget::Random(k) => format!("random:{k}"),
            KillTarget::Planner => "planner".into(),
            KillTarget::Physics => "physics".into(),
        }
    }
}

/// Refuses faults that cannot happen: every spec must name a tick of the run (see the module
/// doc), and one target cannot be killed twice at the same tick by the user's own specs (the
/// second kill would have nothing to kill). `specs` are `(the spec as the user wrote it and where, spec)`; the error names
/// the spec. Kills drawn by the generator (random, chaos) that meet a dead target are not
/// refused here: the supervisor records them (`docs/faults.md`, "Harness guarantees").
pub fn check_in_run(specs: &[(String, KillSpec)], ticks: u64, rate_hz: f64) -> Result<(), FaultCheckError> {
    let last = ticks.saturating_sub(1) as f64 / rate_hz;
    for (i, (text, s)) in specs.iter().enumerate() {
        if tick_of(s.at, rate_hz) >= ticks {
            return Err(FaultCheckError(format!(
                "{text}: {} s is at or after the end of the run (its last tick is at {last} s): \
                 the kill cannot happen",
                s.at
            )));
        }
        if matches!(s.target, KillTarget::Random(_)) {
            continue;
        }
        if let Some((other, _)) =
            specs[..i].iter().find(|(_, o)| o.target == s.target && tick_of(o.at, rate_hz) == tick_of(s.at, rate_hz))
        {
            return Err(FaultCheckError(format!(
                "{text}: {other} already kills {} at that tick; a target can be killed once per tick",
                s.target_name()
            )));
        }
    }
    Ok(())
}

/// `AGENT@T+D`: stop (SIGSTOP; thread mode: block the node's thread) agent `agent` at
/// simulated time `at` for `for_s` wall-clock seconds, then continue it (SIGCONT).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopSpec {
    /// The agent.
    pub agent: u32,
    /// When (simulated seconds).
    pub at: f64,
    /// How long it stays stopped (wall-clock seconds).
    pub for_s: f64,
}

/// Why a stop spec does not parse. Each message quotes the spec.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StopSpecError {
    /// Not of the form `AGENT@T+D`.
    #[error("stop `{0}`: expected AGENT@SECONDS+SECONDS, e.g. 9@5+20 (stop agent 9 at 5 s for 20 s)")]
    Form(String),
    /// The agent is not an id.
    #[error("stop `{spec}`: `{agent}` is not an agent id")]
    Agent {
        /// The spec.
        spec: String,
        /// The agent as written.
        agent: String,
    },
    /// The time is not a number.
    #[error("stop `{spec}`: `{at}` is not a time in seconds")]
    Time {
        /// The spec.
        spec: String,
        /// The time as written.
        at: String,
    },
    /// The duration is not a number.
    #[error("stop `{spec}`: `{duration}` is not a duration in seconds")]
    Duration {
        /// The spec.
        spec: String,
        /// The duration as written.
        duration: String,
    },
    /// The time is negative or not finite.
    #[error("stop `{0}`: the time must be a finite number ≥ 0")]
    TimeRange(String),
    /// The duration is not positive or not finite.
    #[error("stop `{0}`: the duration must be a finite number > 0")]
    DurationRange(String),
}

impl StopSpec {
    /// Parses `AGENT@T+D`.
    pub fn parse(s: &str) -> Result<Self, StopSpecError> {
        let spec = || s.to_string();
        let (who, when) = s.split_once('@').ok_or_else(|| StopSpecError::Form(spec()))?;
        let (at, d) = when.split_once('+').ok_or_else(|| StopSpecError::Form(spec()))?;
        let agent: u32 =
            who.trim().parse().map_err(|_| StopSpecError::Agent { spec: spec(), agent: who.trim().to_string() })?;
        let at: f64 = at.trim().parse().map_err(|_| StopSpecError::Time { spec: spec(), at: at.to_string() })?;
        let for_s: f64 =
            d.trim().parse().map_err(|_| StopSpecError::Duration { spec: spec(), duration: d.to_string() })?;
        if !at.is_finite() || at < 0.0 {
            return Err(StopSpecError::TimeRange(spec()));
        }
        if !for_s.is_finite() || for_s <= 0.0 {
            return Err(StopSpecError::DurationRange(spec()));
        }
        Ok(Self { agent, at, for_s })
    }
}

/// Why a run's fault specs cannot all happen ([`check_in_run`], [`check_stops`],
/// [`schedule`]): the message names the spec as the user wrote it and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct FaultCheckError(pub String);

/// Refuses stops that cannot happen: each must name an agent of the run and a tick of the
/// run, and two stops of one agent cannot overlap (the second would find it stopped; its
/// stop ends at `at + for_s` in simulated time at the earliest). Returns the stops in time order.
pub fn check_stops(
    specs: &[(String, StopSpec)],
    ticks: u64,
    rate_hz: f64,
    candidates: &[u32],
) -> Result<Vec<StopSpec>, FaultCheckError> {
    let last = ticks.saturating_sub(1) as f64 / rate_hz;
    for (i, (text, s)) in specs.iter().enumerate() {
        if !candidates.contains(&s.agent) {
            return Err(FaultCheckError(format!("{text}: agent {} is not an agent of this scenario", s.agent)));
        }
        if tick_of(s.at, rate_hz) >= ticks {
            return Err(FaultCheckError(format!(
                "{text}: {} s is at or after the end of the run (its last tick is at {last} s): \
                 the stop cannot happen",
                s.at
            )));
        }
        if let Some((other, _)) =
            specs[..i].iter().find(|(_, o)| o.agent == s.agent && o.at < s.at + s.for_s && s.at < o.at + o.for_s)
        {
            return Err(FaultCheckError(format!(
                "{text}: it overlaps {other} (agent {} would already be stopped)",
                s.agent
            )));
        }
    }
    let mut v: Vec<StopSpec> = specs.iter().map(|(_, s)| *s).collect();
    v.sort_by(|a, b| a.at.total_cmp(&b.at));
    Ok(v)
}

/// One resolved kill of the schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kill {
    /// Agent id, or `None` for the planner.
    pub agent: Option<u32>,
    /// True for the physics process.
    pub physics: bool,
    /// Simulated time (s).
    pub at: f64,
}

/// SplitMix64: a small, well-known 64-bit generator, enough for reproducible schedules.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// Seeded generator.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in 0..n (n ≥ 1).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_f64() * n as f64) as usize % n.max(1)
    }
}

/// Resolves kill specs and a chaos rate into a time-ordered schedule. Random targets are drawn
/// from `candidates` (agent ids) with `seed`, without repeating an agent within one spec;
/// chaos kills arrive as a Poisson process of `rate` kills per simulated second over
/// `(0, duration)`, each on a uniformly drawn candidate.
pub fn schedule(
    specs: &[KillSpec],
    chaos_rate: Option<f64>,
    seed: u64,
    duration: f64,
    candidates: &[u32],
) -> Result<Vec<Kill>, FaultCheckError> {
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::new();
    for s in specs {
        match s.target {
            KillTarget::Agent(id) => {
                if !candidates.contains(&id) {
                    return Err(FaultCheckError(format!(
                        "kill {id}@{}: agent {id} is not an agent of this scenario",
                        s.at
                    )));
                }
                out.push(Kill { agent: Some(id), physics: false, at: s.at });
            }
            KillTarget::Planner => out.push(Kill { agent: None, physics: false, at: s.at }),
            KillTarget::Physics => out.push(Kill { agent: None, physics: true, at: s.at }),
            KillTarget::Random(k) => {
                if k as usize > candidates.len() {
                    return Err(FaultCheckError(format!(
                        "kill random:{k}@{}: only {} agents can be killed",
                        s.at,
                        candidates.len()
                    )));
                }
                let mut pool = candidates.to_vec();
                for _ in 0..k {
                    let id = pool.swap_remove(rng.below(pool.len()));
                    out.push(Kill { agent: Some(id), physics: false, at: s.at });
                }
            }
        }
    }
    if let Some(rate) = chaos_rate {
        if !(rate.is_finite() && rate > 0.0) {
            return Err(FaultCheckError(format!(
                "chaos rate must be a positive number of kills per second, got {rate}"
            )));
        }
        let mut t = 0.0;
        loop {
            t += -(1.0 - rng.next_f64()).ln() / rate;
            if t >= duration || candidates.is_empty() {
                break;
            }
            out.push(Kill { agent: Some(candidates[rng.below(candidates.len())]), physics: false, at: t });
        }
    }
    out.sort_by(|a, b| a.at.total_cmp(&b.at));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kill_specs_parse_and_bad_ones_say_why() {
        assert_eq!(KillSpec::parse("42@10.5"), Ok(KillSpec { target: KillTarget::Agent(42), at: 10.5 }));
        assert_eq!(KillSpec::parse("planner@3").map(|k| k.target), Ok(KillTarget::Planner));
        assert_eq!(KillSpec::parse("random:3@1").map(|k| k.target), Ok(KillTarget::Random(3)));
        assert!(KillSpec::parse("42").unwrap_err().to_string().contains("TARGET@SECONDS"));
        assert!(KillSpec::parse("x@1").unwrap_err().to_string().contains("neither an agent id"));
        assert!(KillSpec::parse("4@-1").unwrap_err().to_string().contains("≥ 0"));
        assert!(KillSpec::parse("random:0@1").unwrap_err().to_string().contains("K ≥ 1"));
    }

    #[test]
    fn schedules_are_reproducible_and_random_kills_distinct() {
        let ids: Vec<u32> = (1..=67).collect();
        let specs = [KillSpec::parse("random:5@2").unwrap(), KillSpec::parse("planner@1").unwrap()];
        let a = schedule(&specs, Some(0.5), 7, 20.0, &ids).unwrap();
        let b = schedule(&specs, Some(0.5), 7, 20.0, &ids).unwrap();
        assert_eq!(a, b);
        let c = schedule(&specs, Some(0.5), 8, 20.0, &ids).unwrap();
        assert_ne!(a, c);
        let mut at2: Vec<u32> = a.iter().filter(|k| k.at == 2.0).filter_map(|k| k.agent).collect();
        at2.sort();
        at2.dedup();
        assert_eq!(at2.len(), 5);
        assert!(a.windows(2).all(|w| w[0].at <= w[1].at));
        assert!(a.iter().all(|k| k.at < 20.0));
        assert!(schedule(&[KillSpec::parse("99@1").unwrap()], None, 0, 1.0, &ids)
            .unwrap_err()
            .to_string()
            .contains("99"));
    }

    fn specs(v: &[&str]) -> Vec<(String, KillSpec)> {
        v.iter().map(|s| (s.to_string(), KillSpec::parse(s).unwrap())).collect()
    }

    #[test]
    fn kills_that_cannot_happen_are_refused_naming_the_spec() {
        // 30 s at 10 Hz: ticks 0 … 299, the last at 29.9 s.
        assert_eq!(tick_of(29.9, 10.0), 299);
        assert_eq!(tick_of(29.91, 10.0), 300);
        assert_eq!(tick_of(0.0, 10.0), 0);
        assert!(check_in_run(&specs(&["9@29.9", "physics@29.9", "planner@0"]), 300, 10.0).is_ok());
        for bad in ["9@30", "9@1000", "physics@29.95", "random:2@30"] {
            let e = check_in_run(&specs(&["4@1", bad]), 300, 10.0).unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("end of the run"), "{e}");
        }
        let e = check_in_run(&specs(&["9@5", "9@5.0"]), 300, 10.0).unwrap_err().to_string();
        assert!(e.starts_with("9@5.0: 9@5 already kills 9"), "{e}");
        let e = check_in_run(&specs(&["planner@5", "planner@4.95"]), 300, 10.0).unwrap_err().to_string();
        assert!(e.contains("planner"), "{e}");
        // The same target at another tick, or random draws, are fine here.
        assert!(check_in_run(&specs(&["9@5", "9@5.1", "random:3@5", "random:3@5"]), 300, 10.0).is_ok());
    }

    #[test]
    fn stop_specs_parse_and_overlaps_are_refused() {
        assert_eq!(StopSpec::parse("9@5+20"), Ok(StopSpec { agent: 9, at: 5.0, for_s: 20.0 }));
        assert!(StopSpec::parse("9@5").unwrap_err().to_string().contains("AGENT@SECONDS+SECONDS"));
        assert!(StopSpec::parse("x@5+1").unwrap_err().to_string().contains("not an agent id"));
        assert!(StopSpec::parse("9@5+0").unwrap_err().to_string().contains("> 0"));
        assert!(StopSpec::parse("9@-1+2").unwrap_err().to_string().contains("≥ 0"));
        let s = |v: &[&str]| v.iter().map(|t| (t.to_string(), StopSpec::parse(t).unwrap())).collect::<Vec<_>>();
        let ids = [1, 9];
        assert_eq!(check_stops(&s(&["9@8+1", "1@2+3"]), 300, 10.0, &ids).unwrap()[0].agent, 1);
        assert!(check_stops(&s(&["9@5+20", "9@10+1"]), 300, 10.0, &ids).unwrap_err().to_string().contains("overlaps"));
        assert!(check_stops(&s(&["9@5+2", "9@7+1"]), 300, 10.0, &ids).is_ok());
        assert!(check_stops(&s(&["3@5+2"]), 300, 10.0, &ids).unwrap_err().to_string().contains("agent 3"));
        assert!(check_stops(&s(&["9@30+2"]), 300, 10.0, &ids).unwrap_err().to_string().contains("end of the run"));
    }
}
