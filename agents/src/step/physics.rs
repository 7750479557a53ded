//! The pure part of the physics node (issue 9): every decision of its loop, no IPC.
//!
//! The shell (`crate::physics`) pushes what its ports received ([`PhysicsStep::push_jet`])
//! and the broker's fault notices ([`PhysicsStep::on_notices`], which answers with the
//! notices as applied, for the choice log), then calls [`PhysicsStep::step`] until it returns
//! `None`: each call steps one tick of the [`World`] and returns its telemetry (header and
//! vehicles) and its decision (the inputs whose sample was not the tick's own). The rules:
//!
//! - **lockstep**: tick k is stepped once every live agent's jet of tick k is in, with exactly
//!   those jets (a dead or rejoining agent's ghost replaces its missing sample), through the
//!   same [`World::advance`] as the reference simulation.
//! - **realtime**: tick k is stepped when every live agent's newest jet is of tick ≥ k, or the
//!   input deadline after the first such look passed; a late agent's newest jet m is
//!   extrapolated to t_k (`m.taylor(t_k − t_m)`: its vehicle keeps flying its last command).
//!   Vehicles start on the trajectory of tick 0: tick 0 waits for every agent.
//! - **replay** (issue 14.4): the recorded [`Event`]s decide — each notice is applied before
//!   the tick it was applied before, each tick uses exactly the recorded samples (waiting
//!   until they have arrived) — through the realtime code, so the operations are the same.
//!
//! Notices: `AGENT_DEAD` makes the agent's stream a ghost source and starts its vehicle's
//! failsafe ([`Wreck`]: land from the height of its newest jet, or hover); `AGENT_ALIVE`
//! (restart) ends it and glides back. A landed wreck is parked on the ground, rotors stopped.
//! An agent that died before it published anything (killed at tick 0 in realtime, a crash
//! at start) is ghosted from its [`Reference`] jet of the notice's tick, so that physics never
//! waits for a sample that cannot come (issue 15, hostedge; `hold`/`reweight` followers seed
//! their ghost of such a leader from the same reference, session 9).

use super::choice::{Event, Lag};
use super::feed::Feed;
use crate::fault::{Seen, SourceState};
use crate::ipc::NodeError;
use crate::spec::{Clock, RunSpec};
use mlcd_common::engine::World;
use mlcd_common::faults::{
    blend, glide_weight, Failsafe, FailsafeMode, FaultPolicy, HoldExtrapolator, LandProfile, Reference,
};
use mlcd_common::formation::Formation;
use mlcd_common::jet::Jet3;
use mlcd_common::scenario::Scenario;
use mlcd_common::wire::{control, JetMsg, TelemetryHeader, VehicleWire};
use std::collections::VecDeque;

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

/// How a physics step runs: its clock and the run's numbers.
#[derive(Debug, Clone)]
pub struct PhysicsParams {
    /// lockstep (or replay, which runs under the lockstep clock).
    pub lockstep: bool,
    /// The fault policy (`restart` never lands a wreck: its agent comes back).
    pub policy: FaultPolicy,
    /// Ticks of the run.
    pub ticks: u64,
    /// Realtime input deadline (ns).
    pub deadline_ns: u64,
}

impl PhysicsParams {
    /// The parameters of `spec`'s run.
    pub fn of(spec: &RunSpec) -> Self {
        Self {
            lockstep: spec.clock == Clock::Lockstep,
            policy: spec.policy,
            ticks: spec.ticks,
            deadline_ns: spec.deadline_ns(),
        }
    }
}

/// One stepped tick: what to publish and the decision behind it.
#[derive(Debug)]
pub struct Stepped<'a> {
    /// The telemetry header (`wakeups` is 0: the shell counts its wake-ups).
    pub header: TelemetryHeader,
    /// Every vehicle at t_k, in dense order.
    pub vehicles: &'a [VehicleWire],
    /// The inputs whose sample was not the tick's own (realtime; empty in lockstep).
    pub lags: &'a [Lag],
}

/// The samples one tick is stepped from: how many were not the tick's own, the planner's
/// origin stamp and t_k.
struct Taken {
    stale: u32,
    origin_ns: u64,
    t: f64,
}

/// What the replay record says to do next.
enum Replayed {
    /// Not replaying: the clock's rules decide.
    Live,
    /// The record's next decision waits for samples (or the record is done).
    Wait,
    /// A recorded notice was applied.
    Notice,
    /// Step the tick from the samples now in `picked`.
    Tick,
}

/// Every decision of the physics node (module docs).
pub struct PhysicsStep {
    sc: Scenario,
    f: Formation,
    me: String,
    p: PhysicsParams,
    land: bool,
    period_s: f64,
    omega: f64,
    feeds: Vec<Feed<JetMsg>>,
    states: Vec<SourceState>,
    wreck: Wreck,
    world: Option<World>,
    desired: Vec<Jet3>,
    /// (jet tick, publish ns) of the sample each vehicle flew last.
    used: Vec<(u64, u64)>,
    picked: Vec<Option<JetMsg>>,
    lags: Vec<Lag>,
    tel: Vec<VehicleWire>,
    next: u64,
    first_seen_ns: Option<u64>,
    script: Option<VecDeque<Event>>,
    /// The seeds of agents dead before their first jet (built on first use).
    reference: Option<Reference>,
    /// Fault notices acted upon (the node's profile).
    pub seen: Seen,
    /// Ticks stepped.
    pub ticks: u64,
    /// Vehicle-ticks flown from a sample not of the tick (late, extrapolated or ghost).
    pub stale: u64,
}

impl PhysicsStep {
    /// The step of the vehicles of `f` (named `me` in messages). Errors: the scenario's
    /// failsafe is invalid.
    pub fn new(sc: &Scenario, f: Formation, me: String, p: PhysicsParams) -> Result<Self, NodeError> {
        let failsafe = Failsafe::of(sc).map_err(|e| NodeError::Setup { node: me.clone(), what: e.to_string() })?;
        let n = f.len();
        let period_s = 1.0 / sc.planner.rate_hz;
        let omega = sc.planner.smoothing_bandwidth;
        let feeds = f.ids.iter().map(|id| Feed::new(format!("agent {id}"), p.lockstep)).collect();
        Ok(Self {
            sc: sc.clone(),
            land: failsafe.mode == FailsafeMode::Land && p.policy != FaultPolicy::Restart,
            wreck: Wreck::new(n, failsafe, omega, period_s),
            period_s,
            omega,
            feeds,
            states: vec![SourceState::default(); n],
            world: None,
            desired: vec![Jet3::default(); n],
            used: vec![(0, 0); n],
            picked: vec![None; n],
            lags: Vec::new(),
            tel: vec![VehicleWire::default(); n],
            next: 0,
            first_seen_ns: None,
            script: None,
            reference: None,
            seen: Seen::default(),
            ticks: 0,
            stale: 0,
            f,
            me,
            p,
        })
    }

    /// Replay: make exactly these recorded decisions (in order) instead of the clock's.
    /// Realtime streams have gaps: every input keeps its messages until their recorded use.
    pub fn replay(&mut self, events: Vec<Event>) {
        for feed in &mut self.feeds {
            feed.lenient = true;
            feed.keep = true;
        }
        self.script = Some(events.into());
    }

    /// Whether the step runs under the lockstep clock (replay included).
    pub fn lockstep(&self) -> bool {
        self.p.lockstep
    }

    /// The next tick to step.
    pub fn next(&self) -> u64 {
        self.next
    }

    /// Lockstep with a dead or rejoining agent: the shell waits a few ms at most and polls
    /// its control port at every wake-up.
    pub fn degraded(&self) -> bool {
        self.p.lockstep && self.states.iter().any(SourceState::ghosting)
    }

    /// Whether this step replays a record.
    pub fn replaying(&self) -> bool {
        self.script.is_some()
    }

    /// Inputs skipped over (realtime).
    pub fn skipped(&self) -> u64 {
        self.feeds.iter().map(|b| b.skipped).sum()
    }

    /// The world, once the first tick was stepped (its controller-fault events).
    pub fn world(&self) -> Option<&World> {
        self.world.as_ref()
    }

    /// A jet from dense agent `d` arrived. Lockstep: a gap in its ticks is a lost sample.
    pub fn push_jet(&mut self, d: usize, m: JetMsg) -> Result<(), NodeError> {
        let strict = self.p.lockstep;
        match self.feeds.get_mut(d) {
            Some(feed) => feed.push(&self.me, m, strict),
            None => Ok(()),
        }
    }

    /// Fault notices `(kind, target)` from the broker, in arrival order, applied before the
    /// next tick. Returns them as applied (with the tick of the target's newest sample, the
    /// height its vehicle lands from) for the choice log. Replay ignores the broker's
    /// notices: it applies the recorded ones where they were applied.
    pub fn on_notices(&mut self, notices: impl IntoIterator<Item = (u32, u32)>) -> Vec<Event> {
        let mut applied = Vec::new();
        if self.script.is_some() {
            return applied;
        }
        for (kind, target) in notices {
            let newest = self.f.index.get(&target).and_then(|&d| self.feeds[d].newest);
            applied.push(Event::Notice { at: self.next, kind, target, sample: newest.map(|m| m.tick) });
            self.apply_notice(kind, target, newest.map(|m| m.jet3().pos()[2]));
        }
        applied
    }

    /// A fault notice at tick `next`: a dead agent's vehicle flies its failsafe from its
    /// newest jet (at height `z`), a restarted one glides back.
    fn apply_notice(&mut self, kind: u32, target: u32, z: Option<f64>) {
        let Some(&d) = self.f.index.get(&target) else { return };
        match kind {
            control::AGENT_DEAD if !self.states[d].dead => {
                let z = match z {
                    None if self.feeds[d].newest.is_none() => self.seed(d).map(|m| m.jet3().pos()[2]),
                    z => z,
                };
                self.states[d].dead = true;
                self.feeds[d].lenient = true;
                self.seen.push(Some(target), self.next, "control");
                if self.land {
                    // From the tick the notice names on (lockstep: `next`), descend.
                    self.wreck.land(d, self.next, z);
                }
            }
            control::AGENT_ALIVE if self.states[d].dead => {
                self.states[d].dead = false;
                self.states[d].rejoining = true;
                self.wreck.clear(d);
            }
            _ => {}
        }
    }

    /// Dense agent `d` died before it published a jet: its stream's newest sample becomes
    /// its [`Reference`] jet of tick `next` (a replay also queues it, where the record takes
    /// the samples from), which its ghost then brings to rest. `None` (and a message) if the
    /// reference cannot be planned: physics then waits for the agent as before.
    fn seed(&mut self, d: usize) -> Option<JetMsg> {
        let next = self.next;
        if self.reference.is_none() {
            match Reference::new(&self.sc, &self.f) {
                Ok(r) => self.reference = Some(r),
                Err(e) => {
                    eprintln!("{}: no reference jet for agent {}: {e}", self.me, self.f.ids[d]);
                    return None;
                }
            }
        }
        let jet = match self.reference.as_mut().map(|r| r.jet(&self.f, d, next)) {
            Some(Ok(j)) => j,
            Some(Err(e)) => {
                eprintln!("{}: no reference jet for agent {}: {e}", self.me, self.f.ids[d]);
                return None;
            }
            None => return None,
        };
        let m = JetMsg {
            tick: next,
            t: next as f64 / self.sc.planner.rate_hz,
            origin_ns: 0,
            publish_ns: 0,
            sender: self.f.ids[d],
            flags: 0,
            jet: jet.d,
        };
        let feed = &mut self.feeds[d];
        feed.newest = Some(m);
        if self.script.is_some() {
            feed.queue.push_back(m);
        }
        Some(m)
    }

    /// Steps the next tick if its inputs are ready (module docs): its telemetry and decision,
    /// or `None` (wait for more input). `now` reads the monotonic clock (ns).
    pub fn step(&mut self, now: &mut dyn FnMut() -> u64) -> Result<Option<Stepped<'_>>, NodeError> {
        loop {
            if self.next >= self.p.ticks {
                return Ok(None);
            }
            let taken = match self.replayed()? {
                Replayed::Wait => return Ok(None),
                Replayed::Notice => continue,
                Replayed::Tick => self.take_newest(true, now),
                Replayed::Live if self.p.lockstep => self.take_lockstep()?,
                Replayed::Live => {
                    for (p, b) in self.picked.iter_mut().zip(&self.feeds) {
                        *p = b.newest;
                    }
                    self.take_newest(false, now)
                }
            };
            let Some(taken) = taken else { return Ok(None) };
            return self.fly(taken, now).map(Some);
        }
    }

    /// Replay: applies the recorded notice due now, or picks the recorded samples of the tick
    /// due now into `picked`.
    fn replayed(&mut self) -> Result<Replayed, NodeError> {
        let Some(sc) = self.script.as_mut() else { return Ok(Replayed::Live) };
        match sc.front().cloned() {
            None => Ok(Replayed::Wait),
            Some(Event::Notice { kind, target, sample, .. }) => {
                let d = self.f.index.get(&target).copied();
                let z = match (d, sample) {
                    (Some(d), Some(k)) => match self.feeds[d].take_at(k) {
                        Some(m) => Some(m.jet3().pos()[2]),
                        None => return Ok(Replayed::Wait), // not arrived yet
                    },
                    _ => None,
                };
                sc.pop_front();
                self.apply_notice(kind, target, z);
                Ok(Replayed::Notice)
            }
            Some(Event::Tick(c)) => {
                let next = self.next;
                if c.tick != next {
                    return Err(NodeError::Setup {
                        node: self.me.clone(),
                        what: format!("replay: the record steps tick {} where {next} is due", c.tick),
                    });
                }
                for (i, (p, b)) in self.picked.iter_mut().zip(self.feeds.iter_mut()).enumerate() {
                    *p = b.take_at(c.sample(i as u16));
                }
                if let Some(i) = self.picked.iter().position(Option::is_none) {
                    // A recorded sample has not arrived yet, or it was lost.
                    let (b, k) = (&self.feeds[i], c.sample(i as u16));
                    if b.gone(k) {
                        return Err(NodeError::SampleLost {
                            node: self.me.clone(),
                            from: b.from.clone(),
                            expected: k,
                            got: k + 1,
                        });
                    }
                    return Ok(Replayed::Wait);
                }
                sc.pop_front();
                Ok(Replayed::Tick)
            }
        }
    }

    /// Lockstep: tick `next` from exactly the jets of tick `next` once every live agent's is
    /// in (a ghost source's missing sample is its ghost). A live stream already past `next`
    /// lost a sample: an error.
    fn take_lockstep(&mut self) -> Result<Option<Taken>, NodeError> {
        let next = self.next;
        for (b, st) in self.feeds.iter_mut().zip(&self.states) {
            if st.ghosting() {
                b.skip_to(next);
            }
        }
        let ready =
            |b: &Feed<JetMsg>, st: &SourceState| b.front_tick() == Some(next) || (st.ghosting() && b.newest.is_some());
        if !self.feeds.iter().zip(&self.states).all(|(b, st)| ready(b, st)) {
            let lost = self
                .feeds
                .iter()
                .zip(&self.states)
                .find(|(b, st)| !st.ghosting() && !b.lenient && b.front_tick().is_some_and(|k| k < next));
            if let Some((b, _)) = lost {
                return Err(NodeError::SampleLost {
                    node: self.me.clone(),
                    from: b.from.clone(),
                    expected: next,
                    got: b.front_tick().unwrap_or(0),
                });
            }
            return Ok(None);
        }
        self.lags.clear();
        let flown = self.world.is_some();
        let (mut stale, mut origin_ns, mut t) = (0, 0, next as f64 * self.period_s);
        for (i, b) in self.feeds.iter_mut().enumerate() {
            if b.front_tick() == Some(next) {
                let Some(m) = b.queue.pop_front() else { unreachable!("front_tick is the queue's front") };
                self.desired[i] =
                    real(&mut self.wreck, &mut self.states[i], i, next, flown.then_some(&self.desired[i]), &m);
                self.used[i] = (m.tick, m.publish_ns);
                origin_ns = m.origin_ns;
                t = m.t;
            } else {
                let Some(g) = self.states[i].ghost(b.newest.as_ref(), next, self.omega, self.period_s) else {
                    unreachable!("ready checked a sample exists")
                };
                self.desired[i] = self.wreck.fly(i, next, g);
                stale += 1;
            }
        }
        Ok(Some(Taken { stale, origin_ns, t }))
    }

    /// Realtime (and replay, `replayed`: the recorded samples): tick `next` from the samples
    /// in `picked` once every live one is of tick ≥ `next`, or the deadline after the first
    /// look passed; a late sample is extrapolated to t_k, a dead agent's is its ghost.
    fn take_newest(&mut self, replayed: bool, now: &mut dyn FnMut() -> u64) -> Option<Taken> {
        let next = self.next;
        let live = self.picked.iter().zip(&self.states).filter(|(_, st)| !st.ghosting());
        let lead = live.filter_map(|(m, _)| m.filter(|m| m.tick >= next)).min_by_key(|m| m.tick)?;
        let now = now();
        let seen = *self.first_seen_ns.get_or_insert(now);
        let all_present = self.picked.iter().all(Option::is_some);
        let complete = all_present
            && self.picked.iter().zip(&self.states).all(|(m, st)| st.ghosting() || m.is_some_and(|m| m.tick >= next));
        // Vehicles start on the trajectory of tick 0: wait for all of it.
        let late_ok = next > 0 && all_present && now.saturating_sub(seen) >= self.p.deadline_ns;
        if !(complete || late_ok || replayed) {
            return None;
        }
        let t = next as f64 / self.sc.planner.rate_hz;
        self.lags.clear();
        let flown = self.world.is_some();
        let mut stale = 0;
        for (i, m) in self.picked.iter().enumerate() {
            let Some(m) = m else { unreachable!("all present") };
            if m.tick != next {
                self.lags.push(Lag { input: i as u16, lag: (next as i64 - m.tick as i64) as i32 });
            }
            if m.tick == next {
                self.desired[i] =
                    real(&mut self.wreck, &mut self.states[i], i, next, flown.then_some(&self.desired[i]), m);
            } else if self.states[i].ghosting() {
                let g = self.states[i].ghost_from(m, next, self.omega, self.period_s);
                self.desired[i] = self.wreck.fly(i, next, g);
                stale += 1;
            } else {
                self.desired[i] = m.jet3().taylor(t - m.t);
                stale += 1;
            }
            self.used[i] = (m.tick, m.publish_ns);
        }
        self.first_seen_ns = None;
        Some(Taken { stale, origin_ns: if lead.tick == next { lead.origin_ns } else { 0 }, t })
    }

    /// Flies tick `next` with `desired` (parking the landed wrecks first) and assembles its
    /// telemetry.
    fn fly(&mut self, taken: Taken, now: &mut dyn FnMut() -> u64) -> Result<Stepped<'_>, NodeError> {
        let setup =
            |e: mlcd_common::engine::WorldError| NodeError::Setup { node: self.me.clone(), what: e.to_string() };
        let (next, n) = (self.next, self.f.len());
        let received_ns = now();
        let w = match self.world.as_mut() {
            Some(w) => w,
            None => self.world.insert(World::new(&self.sc, &self.f, &self.desired).map_err(setup)?),
        };
        // A landed wreck is parked on the ground, rotors stopped (issue 9 §2).
        if self.land {
            for i in 0..n {
                if self.wreck.landed(i, next) {
                    w.park(i, self.wreck.ground_z());
                }
            }
        }
        let rec = w.advance(next, &self.desired).map_err(setup)?;
        let header = TelemetryHeader {
            tick: next,
            t: taken.t,
            origin_ns: taken.origin_ns,
            received_ns,
            done_ns: now(),
            err_max: rec.err_max,
            err_mean: rec.err_mean,
            min_distance: rec.min_distance,
            n: n as u32,
            wakeups: 0,
            stale: taken.stale,
            min_pair_a: rec.min_pair.0,
            min_pair_b: rec.min_pair.1,
            pad: 0,
        };
        for (i, (out, v)) in self.tel.iter_mut().zip(&rec.vehicles).enumerate() {
            *out = VehicleWire {
                des: v.des,
                pos: v.pos,
                err: v.err,
                rotors: v.rotors,
                thrust: v.thrust,
                published_ns: self.used[i].1,
                jet_tick: self.used[i].0,
                fault: v.faults,
                agent: self.f.ids[i],
            };
        }
        self.ticks += 1;
        self.stale += u64::from(taken.stale);
        self.next += 1;
        Ok(Stepped { header, vehicles: &self.tel, lags: &self.lags })
    }
}

/// Vehicle `i` flies its agent's jet `m` of tick `k`: a restarted agent's first one starts
/// the rejoin glide from `held` (what the vehicle flew last; `None` before the first tick
/// was flown — an agent restarted before the clock started, issue 15 hostedge — when the
/// vehicle simply starts on its agent's jet).
fn real(wreck: &mut Wreck, st: &mut SourceState, i: usize, k: u64, held: Option<&Jet3>, m: &JetMsg) -> Jet3 {
    if let (true, Some(held)) = (st.rejoining, held) {
        wreck.rejoin(i, k, held);
    }
    st.got_real();
    wreck.glide(i, k, m.jet3())
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEADLINE: u64 = 50_000_000;

    fn params(lockstep: bool) -> PhysicsParams {
        PhysicsParams { lockstep, policy: FaultPolicy::Bypass, ticks: 1000, deadline_ns: DEADLINE }
    }

    /// The embedded paper scenario's step; `ground`: the ground plane this far below the
    /// vehicles (a short descent).
    fn physics(lockstep: bool, ground: Option<f64>) -> (PhysicsStep, Formation) {
        let (mut sc, f) = mlcd_common::load::load(None).expect("embedded scenario");
        sc.faults.ground_z = ground.map(|g| Z - g);
        (PhysicsStep::new(&sc, f.clone(), "physics".into(), params(lockstep)).expect("step"), f)
    }

    const Z: f64 = 5.0;

    /// Agent `d` hovers at its own grid point; each tick's jet is the same state.
    fn jet(tick: u64, d: usize) -> JetMsg {
        let mut m = JetMsg {
            tick,
            t: tick as f64 * 0.1,
            origin_ns: 100 + tick,
            publish_ns: 0,
            sender: 0,
            flags: 0,
            jet: [[0.0; 3]; mlcd_common::jet::JET_ORDERS],
        };
        m.jet[0] = [4.0 * (d % 10) as f64, 4.0 * (d / 10) as f64, Z];
        m
    }

    fn push_all(s: &mut PhysicsStep, n: usize, tick: u64, except: &[usize]) {
        for d in (0..n).filter(|d| !except.contains(d)) {
            s.push_jet(d, jet(tick, d)).expect("in order");
        }
    }

    /// One step at a fixed clock reading: (tick, stale, lags, vehicles) or None.
    fn step_at(s: &mut PhysicsStep, now: u64) -> Option<(TelemetryHeader, Vec<Lag>, Vec<VehicleWire>)> {
        let mut clock = move || now;
        s.step(&mut clock).expect("step").map(|t| (t.header, t.lags.to_vec(), t.vehicles.to_vec()))
    }

    #[test]
    fn lockstep_steps_a_tick_once_every_jet_of_it_is_in_with_exactly_those() {
        let (mut s, f) = physics(true, None);
        let n = f.len();
        push_all(&mut s, n, 0, &[7]);
        assert!(step_at(&mut s, 0).is_none(), "agent 7's jet of tick 0 is missing");
        push_all(&mut s, n, 1, &[7]);
        assert!(step_at(&mut s, 0).is_none(), "still missing: tick 1 waits behind tick 0");
        s.push_jet(7, jet(0, 7)).expect("in order");
        let (h, lags, v) = step_at(&mut s, 5).expect("tick 0 complete");
        assert_eq!((h.tick, h.stale, h.origin_ns, h.n as usize), (0, 0, 100, n));
        assert!(lags.is_empty());
        for (d, v) in v.iter().enumerate() {
            assert_eq!((v.des, v.jet_tick, v.agent), (jet(0, d).jet[0], 0, f.ids[d]), "vehicle {d}");
        }
        assert!(step_at(&mut s, 5).is_none(), "tick 1 lacks agent 7's jet");
        assert_eq!((s.next(), s.ticks, s.stale), (1, 1, 0));
        // A gap in a live stream is a lost sample, never a silent skip.
        let e = s.push_jet(7, jet(2, 7)).expect_err("tick 1 lost");
        assert!(e.to_string().contains("expected tick 1, received tick 2"), "{e}");
    }

    #[test]
    fn realtime_extrapolates_a_late_input_once_the_deadline_passed() {
        let (mut s, f) = physics(false, None);
        let n = f.len();
        push_all(&mut s, n, 0, &[3]);
        assert!(step_at(&mut s, 1_000).is_none(), "tick 0 waits for every agent, deadline or not");
        assert!(step_at(&mut s, 1_000 + 10 * DEADLINE).is_none());
        s.push_jet(3, jet(0, 3)).expect("first");
        assert_eq!(step_at(&mut s, 2_000).map(|t| t.0.tick), Some(0));
        push_all(&mut s, n, 1, &[3]);
        assert!(step_at(&mut s, 10_000).is_none(), "first look at tick 1: agent 3 is late");
        assert!(step_at(&mut s, 10_000 + DEADLINE - 1).is_none(), "not yet the deadline");
        let (h, lags, v) = step_at(&mut s, 10_000 + DEADLINE).expect("deadline passed");
        assert_eq!((h.tick, h.stale, h.origin_ns), (1, 1, 101));
        assert_eq!(lags, vec![Lag { input: 3, lag: 1 }]);
        let late = jet(0, 3).jet3().taylor(0.1);
        assert_eq!((v[3].des, v[3].jet_tick), (late.pos(), 0), "agent 3's tick-0 jet at t_1");
        assert_eq!((v[4].des, v[4].jet_tick), (jet(1, 4).jet[0], 1));
        // A complete tick needs no deadline.
        push_all(&mut s, n, 2, &[]);
        let (h, lags, _) = step_at(&mut s, 20_000).expect("complete");
        assert_eq!((h.tick, h.stale, lags.len()), (2, 0, 0));
    }

    #[test]
    fn a_death_notice_starts_the_failsafe_and_lockstep_stops_waiting_for_the_dead() {
        let (mut s, f) = physics(true, Some(10.0));
        let (n, d) = (f.len(), 12);
        push_all(&mut s, n, 0, &[]);
        step_at(&mut s, 0).expect("tick 0");
        assert!(!s.degraded());
        let applied = s.on_notices([(control::AGENT_DEAD, f.ids[d])]);
        let expect = Event::Notice { at: 1, kind: control::AGENT_DEAD, target: f.ids[d], sample: Some(0) };
        assert_eq!(applied, vec![expect], "logged with the sample the descent starts from");
        assert!(s.degraded());
        assert_eq!(s.seen.0.iter().map(|e| (e.target, e.tick)).collect::<Vec<_>>(), vec![(Some(f.ids[d]), 1)]);
        let mut z = Z;
        for k in 1..60 {
            push_all(&mut s, n, k, &[d]);
            let (h, _, v) = step_at(&mut s, 0).expect("the dead agent is not waited for");
            assert_eq!((h.tick, h.stale), (k, 1));
            assert!(v[d].des[2] <= z && z - v[d].des[2] < 0.06, "tick {k}: a smooth descent, {}", v[d].des[2]);
            z = v[d].des[2];
            assert_eq!(v[d].jet_tick, 0, "flies from its last jet");
            assert_eq!(v[d + 1].des, jet(k, d + 1).jet[0], "the live vehicles fly their jets");
        }
        assert!(z < Z - 0.5, "descending: {z}");
        // A second notice of the same death changes nothing.
        s.on_notices([(control::AGENT_DEAD, f.ids[d])]);
        assert_eq!(s.seen.0.len(), 1);
    }

    #[test]
    fn an_agent_dead_before_its_first_jet_is_ghosted_from_its_reference_jet() {
        // issue 15 (hostedge): no sample to ghost from, so physics once waited for ever.
        for lockstep in [true, false] {
            let (mut s, f) = physics(lockstep, None);
            let (n, d) = (f.len(), 30);
            push_all(&mut s, n, 0, &[d]);
            assert!(step_at(&mut s, 0).is_none(), "tick 0 waits for agent {d}");
            assert!(step_at(&mut s, 10 * DEADLINE).is_none(), "deadline or not");
            let applied = s.on_notices([(control::AGENT_DEAD, f.ids[d])]);
            assert_eq!(
                applied,
                vec![Event::Notice { at: 0, kind: control::AGENT_DEAD, target: f.ids[d], sample: None }]
            );
            let (h, _, v) = step_at(&mut s, 10 * DEADLINE).expect("the dead agent is not waited for");
            assert_eq!(h.tick, 0);
            // The seed: agent d's fault-free desired jet of tick 0, from the replica plan.
            let (sc, _) = mlcd_common::load::load(None).expect("embedded scenario");
            let mut p = mlcd_common::planner::Planner::new(&sc, &f).expect("planner");
            let t0 = p.tick(0).expect("tick 0").clone();
            let mut want = vec![Jet3::default(); n];
            f.desired_jets(&t0.alpha, &t0.s, &mut want);
            assert_eq!(v[d].des, want[d].pos(), "lockstep {lockstep}: the reference position of tick 0");
            assert_eq!(v[d + 1].des, jet(0, d + 1).jet[0], "the live vehicles fly their jets");
            let mut last = v[d].des;
            for k in 1..20 {
                push_all(&mut s, n, k, &[d]);
                let (h, _, v) = step_at(&mut s, 10 * DEADLINE + k).expect("ghosted");
                assert_eq!(h.tick, k);
                let step = mlcd_common::formation::dist(v[d].des, last);
                assert!(step < 0.5, "tick {k}: the ghost moves smoothly ({step} m)");
                last = v[d].des;
            }
        }
    }

    #[test]
    fn a_landed_wreck_is_parked_on_the_ground_with_its_rotors_stopped() {
        let drop = 0.3;
        let (mut s, f) = physics(true, Some(drop));
        let (n, d) = (f.len(), 40);
        push_all(&mut s, n, 0, &[]);
        step_at(&mut s, 0).expect("tick 0");
        s.on_notices([(control::AGENT_DEAD, f.ids[d])]);
        let mut parked_at = None;
        for k in 1..400 {
            push_all(&mut s, n, k, &[d]);
            let (_, _, v) = step_at(&mut s, 0).expect("tick");
            let parked = s.world().expect("world").parked();
            if parked == 0 {
                assert!(v[d].rotors.iter().any(|w| *w > 0.0), "tick {k}: flying until it landed");
                continue;
            }
            assert_eq!(parked, 1, "only the wreck");
            parked_at.get_or_insert(k);
            assert_eq!(v[d].rotors, [0.0; 4], "tick {k}: rotors stopped");
            assert!((v[d].pos[2] - (Z - drop)).abs() < 1e-9, "tick {k}: on the ground, {}", v[d].pos[2]);
            assert!(v[d + 1].rotors.iter().all(|w| *w > 0.0), "the others fly on");
        }
        let k = parked_at.expect("the wreck was parked");
        assert!(k > 10, "not before its descent is over: tick {k}");
    }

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
