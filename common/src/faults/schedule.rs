//! The fault schedule: kill specs as the user writes them (`AGENT@T`, `random:K@T`,
//! `planner@T`, `physics@T`), the seeded generator and the resolved, time-ordered schedule.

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

impl KillSpec {
    /// Parses `AGENT@T`, `random:K@T`, `planner@T` or `physics@T`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (who, when) = s
            .split_once('@')
            .ok_or_else(|| format!("kill `{s}`: expected TARGET@SECONDS, e.g. 42@10 or planner@30"))?;
        let at: f64 = when.trim().parse().map_err(|_| format!("kill `{s}`: `{when}` is not a time in seconds"))?;
        if !at.is_finite() || at < 0.0 {
            return Err(format!("kill `{s}`: the time must be a finite number ≥ 0"));
        }
        let who = who.trim();
        let target =
            if who == "planner" {
                KillTarget::Planner
            } else if who == "physics" {
                KillTarget::Physics
            } else if let Some(k) = who.strip_prefix("random:") {
                let k: u32 = k.parse().map_err(|_| format!("kill `{s}`: `{k}` is not a count of agents"))?;
                if k == 0 {
                    return Err(format!("kill `{s}`: random:K needs K ≥ 1"));
                }
                KillTarget::Random(k)
            } else {
                KillTarget::Agent(who.parse().map_err(|_| {
                    format!("kill `{s}`: `{who}` is neither an agent id nor planner, physics or random:K")
                })?)
            };
        Ok(Self { target, at })
    }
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
) -> Result<Vec<Kill>, String> {
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::new();
    for s in specs {
        match s.target {
            KillTarget::Agent(id) => {
                if !candidates.contains(&id) {
                    return Err(format!("kill {id}@{}: agent {id} is not an agent of this scenario", s.at));
                }
                out.push(Kill { agent: Some(id), physics: false, at: s.at });
            }
            KillTarget::Planner => out.push(Kill { agent: None, physics: false, at: s.at }),
            KillTarget::Physics => out.push(Kill { agent: None, physics: true, at: s.at }),
            KillTarget::Random(k) => {
                if k as usize > candidates.len() {
                    return Err(format!("kill random:{k}@{}: only {} agents can be killed", s.at, candidates.len()));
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
            return Err(format!("chaos rate must be a positive number of kills per second, got {rate}"));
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
        assert!(KillSpec::parse("42").unwrap_err().contains("TARGET@SECONDS"));
        assert!(KillSpec::parse("x@1").unwrap_err().contains("neither an agent id"));
        assert!(KillSpec::parse("4@-1").unwrap_err().contains("≥ 0"));
        assert!(KillSpec::parse("random:0@1").unwrap_err().contains("K ≥ 1"));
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
        assert!(schedule(&[KillSpec::parse("99@1").unwrap()], None, 0, 1.0, &ids).unwrap_err().contains("99"));
    }
}
