//! The pure part of the physics node (issue 9): what the vehicles of dead and rejoining
//! agents fly. No IPC: the shell (`crate::physics`) applies it to the jets it received.

use mlcd_common::faults::{blend, glide_weight, Failsafe, HoldExtrapolator, LandProfile};

/// What physics flies for the vehicles of dead and rejoining agents (issue 9): the pure
/// failsafe rules, per vehicle, in ticks.
///
/// - dead, `land`: the ghost (the last jet brought smoothly to rest) plus the C⁴ descent
///   [`LandProfile`] from the tick of the notice, down to `ground_z`;
/// - dead, `hover` (or `restart`, until the agent is back): the ghost alone;
/// - rejoining (restart): a C⁴ glide ([`blend`]) from the held state, continued by the hold
///   extrapolator, to the agent's jets, over `max(5/ω, 2.46 d / v_g)` for a gap of d metres
///   at `v_g` = [`REJOIN_SPEED`] — never a jump.
pub struct Wreck {
    landing: Vec<Option<(u64, LandProfile)>>,
    gliding: Vec<Option<(u64, f64, HoldExtrapolator)>>,
    failsafe: Failsafe,
    omega: f64,
    period_s: f64,
}

/// Peak speed of the rejoin glide toward the formation (m/s).
pub const REJOIN_SPEED: f64 = 2.0;

impl Wreck {
    /// For `n` vehicles.
    pub fn new(n: usize, failsafe: Failsafe, omega: f64, period_s: f64) -> Self {
        Self { landing: vec![None; n], gliding: (0..n).map(|_| None).collect(), failsafe, omega, period_s }
    }
    /// Vehicle `i` lands from tick `k` on, from height `z` (its last jet's; none: no descent).
    pub fn land(&mut self, i: usize, k: u64, z: Option<f64>) {
        if let Some(z) = z {
            self.landing[i] = Some((k, LandProfile::new(z, self.failsafe.ground_z, self.failsafe.land_speed)));
        }
    }
    /// True once vehicle `i`'s descent is over at tick `k` (its desired jet at rest on the
    /// ground since `LandProfile::duration`): the shell then parks it
    /// (`World::park`, rotors stopped). Never for a vehicle that had nothing to descend.
    pub fn landed(&self, i: usize, k: u64) -> bool {
        self.landing
            .get(i)
            .copied()
            .flatten()
            .is_some_and(|(k0, p)| p.drop > 0.0 && k.saturating_sub(k0) as f64 * self.period_s >= p.duration())
    }
    /// The height of the ground plane the wrecks land on (m).
    pub fn ground_z(&self) -> f64 {
        self.failsafe.ground_z
    }
    /// Vehicle `i`'s agent is back: no more descent.
    pub fn clear(&mut self, i: usize) {
        self.landing[i] = None;
    }
    /// The desired jet of a dead agent's vehicle at tick `k` from its ghost.
    pub fn fly(&self, i: usize, k: u64, mut ghost: mlcd_common::jet::Jet3) -> mlcd_common::jet::Jet3 {
        if let Some((k0, p)) = self.landing[i] {
            p.apply(k.saturating_sub(k0) as f64 * self.period_s, &mut ghost);
        }
        ghost
    }
    /// The agent of vehicle `i` is back at tick `k`; `held` is what the vehicle flew last.
    pub fn rejoin(&mut self, i: usize, k: u64, held: &mlcd_common::jet::Jet3) {
        let h = HoldExtrapolator::new(held, self.omega, self.period_s);
        self.gliding[i] = Some((k, 0.0, h));
    }
    /// The desired jet of vehicle `i` at tick `k` given its agent's jet: the jet itself, or
    /// during a rejoin glide the blend from the held state.
    pub fn glide(&mut self, i: usize, k: u64, jet: mlcd_common::jet::Jet3) -> mlcd_common::jet::Jet3 {
        let Some((k0, dur, h)) = self.gliding[i].as_mut() else { return jet };
        let held = *h.step();
        if *dur == 0.0 {
            let gap = mlcd_common::formation::dist(held.pos(), jet.pos());
            *dur = (5.0 / self.omega).max(2.46 * gap / REJOIN_SPEED);
        }
        let g = glide_weight(k.saturating_sub(*k0) as f64 * self.period_s, *dur);
        if g[0] >= 1.0 {
            self.gliding[i] = None;
            return jet;
        }
        blend(&held, &jet, &g)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mlcd_common::faults::FailsafeMode;
    use mlcd_common::jet::Jet3;

    fn fs() -> Failsafe {
        Failsafe { mode: FailsafeMode::Land, land_speed: 0.5, ground_z: -10.0 }
    }

    #[test]
    fn a_landing_wreck_descends_smoothly_to_the_ground_and_stays() {
        let mut w = Wreck::new(2, fs(), 2.0, 0.1);
        let mut last = Jet3::at_rest([1.0, 2.0, 5.0]);
        last.d[1] = [0.3, 0.0, 0.0];
        let mut ghost = mlcd_common::faults::HoldExtrapolator::new(&last, 2.0, 0.1);
        w.land(0, 100, Some(5.0));
        let mut prev = last;
        for k in 100..600 {
            let j = w.fly(0, k, *ghost.step());
            // No jump: per tick the position moves by at most the cruise speed (+ ghost).
            assert!((j.d[0][2] - prev.d[0][2]).abs() <= 0.5 * 0.1 + 1e-3, "tick {k}");
            prev = j;
        }
        assert!((prev.d[0][2] + 10.0).abs() < 1e-6, "on the ground: {}", prev.d[0][2]);
        // 15 m at 0.5 m/s plus the ramps: 32 s = 320 ticks after the notice, then parked.
        assert!(!w.landed(0, 100 + 319) && w.landed(0, 100 + 320) && w.landed(0, 599));
        assert!(!w.landed(1, 599), "a flying vehicle is never parked");
        assert!(prev.d[1].iter().all(|v| v.abs() < 1e-6), "at rest: {:?}", prev.d[1]);
        // The other vehicle flies its jets untouched.
        let j = Jet3::at_rest([0.0, 0.0, 3.0]);
        assert_eq!(w.fly(1, 200, j).d, j.d);
        assert_eq!(w.glide(1, 200, j).d, j.d);
    }

    #[test]
    fn a_rejoin_glides_from_the_held_state_to_the_agents_jets() {
        let mut w = Wreck::new(1, fs(), 2.0, 0.1);
        let held = Jet3::at_rest([0.0, 0.0, 0.0]);
        w.rejoin(0, 50, &held);
        let target = |k: u64| {
            let mut j = Jet3::at_rest([4.0 + 0.1 * k as f64 * 0.1, 0.0, 0.0]);
            j.d[1] = [0.1, 0.0, 0.0];
            j
        };
        let first = w.glide(0, 50, target(50));
        assert!(first.d[0][0].abs() < 1e-9, "starts at the held state: {:?}", first.d[0]);
        let mut prev = first;
        let mut k = 51;
        loop {
            let j = w.glide(0, k, target(k));
            assert!((j.d[0][0] - prev.d[0][0]).abs() < REJOIN_SPEED * 0.1 * 1.3 + 0.02, "tick {k}: no jump");
            prev = j;
            if j.d == target(k).d {
                break;
            }
            k += 1;
            assert!(k < 1000, "the glide ends");
        }
    }
}
