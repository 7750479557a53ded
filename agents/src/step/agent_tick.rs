//! The agent node's pure step (issue 9): every decision of its loop, no IPC.
//!
//! The shell ([`crate::agent`]) pushes what its ports received ([`AgentStep::push_jet`],
//! [`AgentStep::push_plan`], [`AgentStep::push_ack`]) and the fault notices
//! ([`AgentStep::on_notices`], which answers with the subscriptions to open or close and
//! whether to rewire the wake-ups), then calls [`AgentStep::advance`]: it returns the jets to
//! publish, each with its decision as a value ([`Choice`]: the tick, the samples used, held
//! or not). The rules, per clock:
//!
//! - **lockstep**: tick k is composed once every live input brought its sample of tick k
//!   (a dead leader's ghost replaces its sample; an orphan is paced by the broker's acks,
//!   `k < W ∨ acked + W ≥ k`); the exact reference composition, bit for bit.
//! - **realtime**: the target is the newest tick any live input brought; it is composed once
//!   every live input has it or the input deadline after the first arrival passed; a late
//!   input's newest jet is extrapolated to t_target (`STALE_INPUT`), a dead one is its ghost.
//!   A primary leader whose plan is a deadline late holds α (`x ← Φ x + Γ u_last`, s from
//!   the trajectory) at one tick per period until a plan arrives.
//! - **replay** (issue 14.4): the recorded [`Event`]s decide instead of the wall clock — each
//!   tick is composed from exactly the samples the realtime run used (waiting until they have
//!   arrived), each notice is applied before the tick it was applied before — through the same
//!   composition code as realtime, so the floating-point operations are the same.
//!
//! Notices: `AGENT_DEAD`/`AGENT_ALIVE` update the dead set; `reweight`/`hold` mark the leader
//! as a ghost source and glide into the new row ([`compose_row`]); `bypass` recomposes the
//! dead leader from its nearest live ancestors ([`BypassPlan`]) and asks for the new sources'
//! subscriptions (from tick `next` on) and to close the unneeded ones.

use super::agent::{compose_row, hold_plan, Composer};
use super::choice::{Choice, Event, Lag, PLAN_INPUT};
use super::feed::Feed;
use super::spare::Spares;
use crate::fault::{Seen, SourceState};
use crate::ipc::NodeError;
use crate::spec::{Clock, RunSpec};
use mlcd_common::faults::{safe_reweight, BypassPlan, FaultPolicy, Reference};
use mlcd_common::formation::Formation;
use mlcd_common::jet::{Jet1, Jet3};
use mlcd_common::planner::Prefilter;
use mlcd_common::scenario::Scenario;
use mlcd_common::trajectory::Trajectory;
use mlcd_common::wire::{control, flags, JetMsg, PlanMsg};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

/// Lockstep wait bound while some source is dead (an orphan paced by acks also polls them at
/// this rate); replay's wait bound always.
pub const DEGRADED_WAIT: Duration = Duration::from_millis(5);

/// Duration of the reweight glide in prefilter time constants: `T_b = 5/ω`.
pub const REWEIGHT_GLIDE_BANDWIDTHS: f64 = 5.0;

/// How an agent step runs: its clock and the run's numbers.
#[derive(Debug, Clone)]
pub struct AgentParams {
    /// lockstep (or replay, which runs under the lockstep clock).
    pub lockstep: bool,
    /// The fault policy.
    pub policy: FaultPolicy,
    /// Ticks of the run.
    pub ticks: u64,
    /// Lockstep window (orphan pacing).
    pub window: u64,
    /// Planner period (ns).
    pub period_ns: u64,
    /// Realtime input deadline (ns).
    pub deadline_ns: u64,
    /// A restarted agent rejoining a run in progress.
    pub rejoin: bool,
}

impl AgentParams {
    /// The parameters of `spec`'s run.
    pub fn of(spec: &RunSpec, rejoin: bool) -> Self {
        Self {
            lockstep: spec.clock == Clock::Lockstep,
            policy: spec.policy,
            ticks: spec.ticks,
            window: spec.window,
            period_ns: spec.period_ns(),
            deadline_ns: spec.deadline_ns(),
            rejoin,
        }
    }
}

/// What the shell must do after notices: ports to open or close, wake-ups to rewire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// Subscribe to dense agent `d`'s jets.
    OpenLeader(usize),
    /// Drop the subscription to dense agent `d`.
    CloseLeader(usize),
    /// Subscribe to the plan.
    OpenPlan,
    /// Drop the plan subscription.
    ClosePlan,
    /// Subscribe to the broker's acks (a lockstep orphan).
    OpenAcks,
    /// Rebuild the wake-up wiring for [`AgentStep::dead`].
    Rewire,
}

/// A jet to publish: the message (the shell stamps `publish_ns`), the tick the agent was at
/// before it (the barrier's range start) and its decision.
#[derive(Debug, Clone)]
pub struct Emit {
    /// The agent's next tick before this publication.
    pub from: u64,
    /// The message.
    pub msg: JetMsg,
    /// Held α (a primary leader).
    pub hold: bool,
    lags: (usize, usize),
}

/// The publications of one [`AgentStep::advance`] (reused: the hot path allocates nothing).
#[derive(Debug, Default)]
pub struct Emitted {
    /// In publication order.
    pub emits: Vec<Emit>,
    lags: Vec<Lag>,
}

impl Emitted {
    /// Forgets the last call's publications.
    pub fn clear(&mut self) {
        self.emits.clear();
        self.lags.clear();
    }
    /// The inputs of `e` that did not use the sample of its tick.
    pub fn lags(&self, e: &Emit) -> &[Lag] {
        &self.lags[e.lags.0..e.lags.1]
    }
    /// `e`'s decision as a value.
    pub fn choice(&self, e: &Emit) -> Choice {
        Choice { tick: e.msg.tick, hold: e.hold, lags: self.lags(e).to_vec() }
    }
    fn lag(&mut self, input: usize, tick: u64, sample: u64) {
        if sample != tick {
            let input = if input == usize::MAX { PLAN_INPUT } else { input as u16 };
            self.lags.push(Lag { input, lag: (tick as i64 - sample as i64) as i32 });
        }
    }
    fn push(&mut self, from: u64, h: Header, flags: u32, jet: &Jet3, hold: bool, lag0: usize) {
        let msg = JetMsg { tick: h.tick, t: h.t, origin_ns: h.origin_ns, publish_ns: 0, sender: 0, flags, jet: jet.d };
        self.emits.push(Emit { from, msg, hold, lags: (lag0, self.lags.len()) });
    }
}

#[derive(Debug, Clone, Copy)]
struct Header {
    tick: u64,
    t: f64,
    origin_ns: u64,
}

fn plan_header(m: &PlanMsg) -> Header {
    Header { tick: m.tick, t: m.t, origin_ns: m.origin_ns }
}

/// One leader input (or, with `bypass`, one source) and its fault state.
#[derive(Debug, Clone)]
struct Lead {
    feed: Feed<JetMsg>,
    dense: usize,
    state: SourceState,
    /// `hold`/`reweight`/`restart`: the leader died before this agent received any jet of
    /// it, and its ghost starts from this sample instead — its [`Reference`] jet of the tick
    /// the notice was applied at ([`AgentStep::seed_ghosts`]). Never taken for a real sample.
    seed: Option<JetMsg>,
}

impl Lead {
    /// The sample a ghost of this leader starts from: the newest received, else the seed.
    /// `None` only while the leader is alive and has not published yet.
    fn last(&self) -> Option<&JetMsg> {
        self.feed.newest.as_ref().or(self.seed.as_ref())
    }
}

/// Every decision of an agent node (module docs).
pub struct AgentStep {
    /// The team's formation, shared with the other nodes of the process ([`crate::shared`]).
    f: Arc<Formation>,
    i: usize,
    me: String,
    p: AgentParams,
    period_s: f64,
    omega: f64,
    blend_s: f64,
    hold_filter: Prefilter,
    traj: Trajectory,
    primary: bool,
    bypass: bool,
    plan: Option<Feed<PlanMsg>>,
    leads: Vec<Lead>,
    dead: Vec<bool>,
    bp: BypassPlan,
    bscratch: Vec<Jet3>,
    comp: Composer,
    next: u64,
    first_seen_ns: Option<u64>,
    planner_dead: bool,
    holding: Option<PlanMsg>,
    acks: bool,
    acked: Option<u64>,
    rw: Option<Vec<f64>>,
    blend_from: Option<u64>,
    glide_from: Option<Vec<f64>>,
    orphan: bool,
    jets: Vec<Jet3>,
    live: Vec<bool>,
    /// The samples a realtime/replay tick composes from, and whether each is a seed.
    picked: Vec<(JetMsg, bool)>,
    /// `hold`/`reweight`/`restart`: the scenario (shared per process, [`crate::shared::scenario`])
    /// and, built on first use, the replica plan a leader dead before its first jet is seeded
    /// from ([`Lead::seed`]).
    sc: Option<Arc<Scenario>>,
    reference: Option<Box<Reference>>,
    /// Replay: sources subscribed but not read now (dense; only those the record names),
    /// and the plan likewise.
    spare: Spares<JetMsg>,
    spare_plan: Option<Feed<PlanMsg>>,
    /// Replay: the recorded decisions still to make.
    script: Option<VecDeque<Event>>,
    /// Replay of a restarted agent: the later incarnations' records (each replacement's),
    /// and the scenario to start each one's fresh step from.
    rebirths: VecDeque<Vec<Event>>,
    rebirth_sc: Option<Box<Scenario>>,
    /// Fault notices acted upon (the node's profile).
    pub seen: Seen,
    /// Ticks published.
    pub published: u64,
    /// Ticks published with a late input or a held plan.
    pub stale: u64,
}

impl AgentStep {
    /// The step of dense agent `i` of `f` (named `me` in messages). Subscribe to
    /// [`AgentStep::sources`] before the first [`AgentStep::advance`].
    pub fn new(sc: &Scenario, f: impl Into<Arc<Formation>>, i: usize, me: String, p: AgentParams) -> Self {
        let f: Arc<Formation> = f.into();
        let period_s = 1.0 / sc.planner.rate_hz;
        let omega = sc.planner.smoothing_bandwidth;
        let primary = f.alpha_index[i].is_some();
        let dead = vec![false; f.len()];
        let keep = p.lockstep;
        let plan = primary.then(|| {
            let mut feed = Feed::new("planner".into(), keep);
            feed.lenient = p.rejoin;
            feed
        });
        let leads = f.rows[i]
            .leaders
            .iter()
            .map(|&j| {
                let mut feed = Feed::new(format!("agent {}", f.ids[j]), keep);
                feed.lenient = p.rejoin;
                Lead { feed, dense: j, state: SourceState::default(), seed: None }
            })
            .collect::<Vec<_>>();
        let n = leads.len();
        let bp = BypassPlan::new(&f, i, &dead);
        let orphan = !primary && crate::shared::topology(&f, &dead, p.policy).wakers[i].is_empty();
        let ghost_sc = (p.policy != FaultPolicy::Bypass && !primary).then(|| crate::shared::scenario(sc));
        Self {
            sc: ghost_sc,
            comp: Composer::new(&f, i),
            // Sized at the first bypass composition ([`Self::bypass_scratch`]; issue 13).
            bscratch: Vec::new(),
            bypass: p.policy == FaultPolicy::Bypass,
            blend_s: REWEIGHT_GLIDE_BANDWIDTHS / omega,
            hold_filter: Prefilter::new(omega, period_s),
            traj: sc.trajectory.clone(),
            i,
            me,
            p,
            period_s,
            omega,
            primary,
            plan,
            leads,
            dead,
            bp,
            next: 0,
            first_seen_ns: None,
            planner_dead: false,
            holding: None,
            acks: false,
            acked: None,
            rw: None,
            blend_from: None,
            glide_from: None,
            orphan,
            jets: Vec::with_capacity(n),
            live: Vec::with_capacity(n),
            picked: Vec::with_capacity(n),
            reference: None,
            spare: Spares::default(),
            spare_plan: None,
            script: None,
            rebirths: VecDeque::new(),
            rebirth_sc: None,
            seen: Seen::default(),
            published: 0,
            stale: 0,
            f,
        }
    }

    /// Replay: make exactly these recorded decisions (in order) instead of the clock's: the
    /// realtime rules with the recorded samples. Every input keeps its messages until the
    /// recorded sample is taken, and every source the record will ever read is subscribed
    /// from the start ([`AgentStep::sources`]): a source opened when a notice is applied
    /// (bypass) may already have published, under the lockstep clock, the samples the
    /// realtime run read after it opened (iceoryx2 services keep no history).
    ///
    /// `incarnations`: one record per incarnation of the agent (a restarted agent's
    /// replacement made the second). When one record is done the next incarnation takes
    /// over as its replacement started: a fresh step (`rejoin`, built from `sc`) that keeps
    /// the messages received so far ([`AgentStep::reincarnate`]).
    pub fn replay(&mut self, sc: &Scenario, incarnations: Vec<Vec<Event>>) {
        let mut incarnations: VecDeque<Vec<Event>> = incarnations.into();
        let events = incarnations.pop_front().unwrap_or_default();
        self.p.lockstep = false; // the realtime rules decide what a notice opens
        for l in &mut self.leads {
            l.feed.keep = true;
        }
        if let Some(p) = &mut self.plan {
            p.keep = true;
        }
        // Every dead set the records go through (each incarnation starts with none dead),
        // and what each makes this agent read.
        let (f, i) = (&self.f, self.i);
        let (mut need, mut plan) = (vec![false; f.len()], false);
        let visit = |dead: &[bool], need: &mut [bool], plan: &mut bool| {
            if self.bypass {
                let bp = BypassPlan::new(f, i, dead);
                for &j in &bp.sources {
                    need[j] = true;
                }
                *plan |= bp.plan;
            } else {
                *plan |= crate::shared::topology(f, dead, self.p.policy).wakers[i].is_empty();
            }
        };
        for record in std::iter::once(&events).chain(&incarnations) {
            let mut dead = vec![false; f.len()];
            visit(&dead, &mut need, &mut plan);
            for ev in record {
                if let Event::Notice { kind, target, .. } = ev {
                    if let Some(&d) = f.index.get(target).filter(|&&d| d != i) {
                        dead[d] = *kind == control::AGENT_DEAD;
                        visit(&dead, &mut need, &mut plan);
                    }
                }
            }
        }
        // A replacement reads its own leaders from its first tick on (not only a bypass's
        // sources): those feeds must survive the earlier incarnations too.
        if !incarnations.is_empty() {
            for &j in &f.rows[i].leaders {
                need[j] = true;
            }
            plan |= self.primary;
        }
        for (j, n) in need.iter().enumerate() {
            if *n && !self.leads.iter().any(|l| l.dense == j) && !self.spare.contains(j) {
                let mut feed = Feed::new(format!("agent {}", f.ids[j]), true);
                feed.lenient = true;
                self.spare.insert(j, feed);
            }
        }
        if plan && self.plan.is_none() && self.spare_plan.is_none() {
            let mut feed = Feed::new("planner".into(), true);
            feed.lenient = true;
            self.spare_plan = Some(feed);
        }
        self.script = Some(events.into());
        self.rebirth_sc = (!incarnations.is_empty()).then(|| Box::new(sc.clone()));
        self.rebirths = incarnations;
    }

    /// Replay: the previous incarnation's record is done (it was killed there); its
    /// replacement takes over with a fresh step, exactly as it started in the realtime run
    /// (`rejoin`: lenient feeds, no state carried over), and the messages this node has
    /// received so far (its subscriptions live on). Counters (published, stale, faults
    /// seen) add up. Returns false when there is no later incarnation.
    fn reincarnate(&mut self) -> bool {
        let (Some(events), Some(sc)) = (self.rebirths.pop_front(), self.rebirth_sc.take()) else { return false };
        let p = AgentParams { rejoin: true, ..self.p.clone() };
        let mut fresh = AgentStep::new(&sc, self.f.clone(), self.i, self.me.clone(), p);
        let later: Vec<Vec<Event>> = std::iter::once(events).chain(std::mem::take(&mut self.rebirths)).collect();
        fresh.replay(&sc, later);
        // The messages received so far, by source.
        let mut old = std::mem::take(&mut self.spare);
        for l in self.leads.drain(..) {
            old.insert(l.dense, l.feed);
        }
        for l in &mut fresh.leads {
            if let Some(mut feed) = old.take(l.dense) {
                feed.lenient = true;
                feed.keep = true;
                l.feed = feed;
            }
        }
        for (j, mut feed) in old.drain() {
            feed.lenient = true;
            fresh.spare.insert(j, feed);
        }
        if let Some(mut feed) = self.plan.take().or(self.spare_plan.take()) {
            feed.lenient = true;
            feed.keep = true;
            match fresh.plan.as_mut() {
                Some(p) => *p = feed,
                None => fresh.spare_plan = Some(feed),
            }
        }
        fresh.seen.0.append(&mut self.seen.0);
        fresh.published += self.published;
        fresh.stale += self.stale;
        *self = fresh;
        true
    }

    /// The subscriptions the step reads now (replay: ever): dense leaders (sources) and
    /// whether the plan.
    pub fn sources(&self) -> (Vec<usize>, bool) {
        let spare = self.spare.sources();
        (self.leads.iter().map(|l| l.dense).chain(spare).collect(), self.plan.is_some() || self.spare_plan.is_some())
    }

    /// Whether this step replays a record (the shell then never closes a subscription).
    pub fn replaying(&self) -> bool {
        self.script.is_some()
    }

    /// The dead set the wake-up wiring is built for.
    pub fn dead(&self) -> &[bool] {
        &self.dead
    }

    /// The next tick to publish.
    pub fn next(&self) -> u64 {
        self.next
    }

    /// Whether the step is done with the run's ticks (replay: with its record).
    pub fn done(&self) -> bool {
        self.next >= self.p.ticks || (self.script.as_ref().is_some_and(|s| s.is_empty()) && self.rebirths.is_empty())
    }

    /// Inputs skipped over (realtime).
    pub fn skipped(&self) -> u64 {
        if self.primary {
            self.plan.as_ref().map_or(0, |p| p.skipped)
        } else {
            self.leads.iter().map(|l| l.feed.skipped).sum()
        }
    }

    /// A jet from dense agent `d` arrived.
    pub fn push_jet(&mut self, d: usize, m: JetMsg) -> Result<(), NodeError> {
        let strict = self.p.lockstep && self.script.is_none();
        match self.leads.iter_mut().find(|l| l.dense == d) {
            Some(l) => l.feed.push(&self.me, m, strict),
            None => match self.spare.get_mut(d) {
                Some(feed) => feed.push(&self.me, m, false),
                None => Ok(()),
            },
        }
    }

    /// A plan message arrived.
    pub fn push_plan(&mut self, m: PlanMsg) -> Result<(), NodeError> {
        let strict = self.p.lockstep && self.script.is_none();
        match self.plan.as_mut().or(self.spare_plan.as_mut()) {
            Some(p) => p.push(&self.me, m, strict),
            None => Ok(()),
        }
    }

    /// The broker recorded tick `tick` (a lockstep orphan's pacing).
    pub fn push_ack(&mut self, tick: u64) {
        self.acked = Some(tick);
    }

    /// How long the shell may wait for its next wake-up (`None`: until woken). Degraded
    /// lockstep (a source is dead): a few ms, so a wake-up lost while the wiring changes
    /// costs milliseconds, never a stall; realtime hold: one period; replay: a few ms.
    pub fn timeout(&self) -> Option<Duration> {
        if self.script.is_some() {
            Some(DEGRADED_WAIT)
        } else if self.holding.is_some() {
            Some(Duration::from_nanos(self.p.period_ns))
        } else if self.p.lockstep && self.dead.iter().any(|&d| d) {
            Some(DEGRADED_WAIT)
        } else {
            None
        }
    }

    /// Fault notices `(kind, target)` from the broker, in arrival order. Returns what the
    /// shell must open, close or rewire (in that order). Replay ignores the broker's notices:
    /// it applies the recorded ones where they were applied.
    pub fn on_notices(&mut self, notices: impl IntoIterator<Item = (u32, u32)>) -> Vec<Request> {
        if self.script.is_some() {
            return Vec::new();
        }
        self.apply_notices(notices)
    }

    fn apply_notices(&mut self, notices: impl IntoIterator<Item = (u32, u32)>) -> Vec<Request> {
        let (f, i, next) = (&self.f, self.i, self.next);
        let mut rewire = false;
        let mut unseeded = false;
        for (kind, target) in notices {
            match kind {
                control::PLANNER_DEAD if self.primary => {
                    self.planner_dead = true;
                    self.seen.push(None, next, "control");
                }
                control::AGENT_DEAD | control::AGENT_ALIVE => {
                    let Some(&d) = f.index.get(&target) else { continue };
                    if d == i {
                        continue;
                    }
                    let now_dead = kind == control::AGENT_DEAD;
                    if self.dead[d] != now_dead {
                        self.dead[d] = now_dead;
                        rewire = true;
                    }
                    if self.bypass {
                        // Acted upon when it was one of this agent's sources.
                        if now_dead && self.bp.sources.contains(&d) {
                            self.seen.push(Some(target), next, "control");
                        }
                    } else if let Some(l) = self.leads.iter_mut().find(|l| l.dense == d) {
                        l.feed.lenient = true;
                        if now_dead && !l.state.dead {
                            l.state.dead = true;
                            unseeded |= l.last().is_none();
                            self.seen.push(Some(target), next, "control");
                        } else if !now_dead && l.state.dead {
                            l.state.dead = false;
                            l.state.rejoining = true;
                        }
                    }
                }
                _ => {}
            }
        }
        if unseeded {
            self.seed_ghosts();
        }
        let (f, i, next) = (&self.f, self.i, self.next);
        let mut req = Vec::new();
        if !rewire {
            return req;
        }
        let keep = self.p.lockstep || self.script.is_some();
        if self.bypass {
            // The new sources are read from tick `next` on (in lockstep the broker holds the
            // clock, so none of them has published it yet); the unneeded ones are closed.
            let nb = BypassPlan::new(f, i, &self.dead);
            if nb != self.bp {
                for l in self.leads.iter().filter(|l| !nb.sources.contains(&l.dense)) {
                    req.push(Request::CloseLeader(l.dense));
                }
                let replay = self.script.is_some();
                for l in std::mem::take(&mut self.leads) {
                    if nb.sources.contains(&l.dense) {
                        self.leads.push(l);
                    } else if replay {
                        self.spare.insert(l.dense, l.feed); // still subscribed: keeps receiving
                    }
                }
                for &j in &nb.sources {
                    if !self.leads.iter().any(|l| l.dense == j) {
                        let mut feed =
                            self.spare.take(j).unwrap_or_else(|| Feed::new(format!("agent {}", f.ids[j]), keep));
                        feed.lenient = true;
                        feed.skip_to(next);
                        self.leads.push(Lead { feed, dense: j, state: SourceState::default(), seed: None });
                        req.push(Request::OpenLeader(j));
                    }
                }
                if !self.primary && nb.plan && self.plan.is_none() {
                    let mut feed = self.spare_plan.take().unwrap_or_else(|| Feed::new("planner".into(), keep));
                    feed.lenient = true;
                    feed.skip_to(next);
                    self.plan = Some(feed);
                    req.push(Request::OpenPlan);
                } else if !self.primary && !nb.plan && self.plan.is_some() {
                    let old = self.plan.take();
                    if replay {
                        self.spare_plan = old;
                    }
                    req.push(Request::ClosePlan);
                }
                self.bp = nb;
            }
        } else {
            let new_rw = if self.p.policy == FaultPolicy::Reweight { safe_reweight(f, i, &self.dead) } else { None };
            if new_rw != self.rw {
                // Glide from the row flown so far (held or reweighted) into the new one: a
                // second death in the same row never steps p_des (issue 9).
                self.glide_from = self.rw.clone();
                self.blend_from = Some(next);
            }
            self.rw = new_rw;
            self.orphan = !self.primary && crate::shared::topology(f, &self.dead, self.p.policy).wakers[i].is_empty();
            if self.orphan && self.p.lockstep && !self.acks {
                // lockstep: pace by the broker's acks, as the planner does (window rule).
                // Acks already sent are gone; what this agent published is at most a window
                // ahead of the record, so count its last tick as recorded.
                self.acks = true;
                self.acked = next.checked_sub(1);
                req.push(Request::OpenAcks);
            }
            if self.orphan && !self.p.lockstep && self.plan.is_none() {
                // No live leader left to pace this agent: follow the planner's ticks.
                let mut feed = self.spare_plan.take().unwrap_or_else(|| Feed::new("planner".into(), keep));
                feed.lenient = true;
                self.plan = Some(feed);
                req.push(Request::OpenPlan);
            }
        }
        req.push(Request::Rewire);
        req
    }

    /// `hold`/`reweight`/`restart` (session 9): every dead leader this agent never received a
    /// jet of (killed at t = 0 before the clock started, a crash at start) gets a seed for
    /// its ghost — its fault-free [`Reference`] jet of tick `next`, the tick the notice is
    /// applied at: `α_l(t) a_l0 + s(t)` for a primary leader (paper eq. 4), the convex
    /// combination `Σ_j β_Lj p_j` of its leaders' reference jets for the others (eq. 2).
    /// The ghost then brings it to rest as it would the leader's last jet. Physics seeds the
    /// leader's vehicle from the same reference at the same tick, and every node computes it
    /// from the scenario alone, so lockstep gives the same bytes every run. Without it such
    /// a leader had no sample to ghost from: lockstep waited for it until the stall
    /// watchdog. If the replica cannot be planned the leader stays unseeded (and a message
    /// says why): lockstep then waits for it, as before, rather than fly a made-up jet.
    fn seed_ghosts(&mut self) {
        let Some(sc) = self.sc.as_deref() else { return };
        let (next, rate) = (self.next, sc.planner.rate_hz);
        for l in self.leads.iter_mut().filter(|l| l.state.dead && l.last().is_none()) {
            if self.reference.is_none() {
                match Reference::new(sc, &self.f) {
                    Ok(r) => self.reference = Some(Box::new(r)),
                    Err(e) => {
                        eprintln!("{}: no reference jet for leader {}: {e}", self.me, self.f.ids[l.dense]);
                        return;
                    }
                }
            }
            let Some(r) = self.reference.as_mut() else { return };
            match r.jet(&self.f, l.dense, next) {
                Ok(jet) => {
                    let sender = self.f.ids[l.dense];
                    let t = next as f64 / rate;
                    l.seed = Some(JetMsg { tick: next, t, origin_ns: 0, publish_ns: 0, sender, flags: 0, jet: jet.d });
                }
                Err(e) => eprintln!("{}: no reference jet for leader {}: {e}", self.me, self.f.ids[l.dense]),
            }
        }
    }

    /// Every tick that may be published now (`now_ns`: `CLOCK_MONOTONIC`, realtime), into
    /// `out` with its decision; replay: every recorded decision whose samples are in, and the
    /// recorded notices in between (their requests in `req`).
    pub fn advance(&mut self, now_ns: u64, out: &mut Emitted, req: &mut Vec<Request>) -> Result<(), NodeError> {
        if self.script.is_some() {
            return self.advance_replay(out, req);
        }
        if self.primary {
            self.primary_tick(now_ns, out);
            Ok(())
        } else if self.bypass && self.p.lockstep {
            self.bypass_lockstep(out)
        } else if self.bypass {
            if let Some((target, _)) = self.realtime_target(now_ns, true) {
                self.bypass_compose(target, None, out);
            }
            Ok(())
        } else if self.p.lockstep {
            self.led_lockstep(out)
        } else {
            if let Some((target, _)) = self.realtime_target(now_ns, false) {
                self.led_compose(target, None, out);
            }
            Ok(())
        }
    }

    fn advance_replay(&mut self, out: &mut Emitted, req: &mut Vec<Request>) -> Result<(), NodeError> {
        // What a spare source brings before this agent reads it again is never used.
        let next = self.next;
        for feed in self.spare.feeds_mut() {
            feed.skip_to(next);
        }
        if let Some(p) = self.spare_plan.as_mut() {
            p.skip_to(next);
        }
        loop {
            let Some(script) = self.script.as_mut() else { return Ok(()) };
            let Some(ev) = script.front() else {
                // This incarnation's record is done; a restarted agent's replacement goes on.
                if self.reincarnate() {
                    req.push(Request::Rewire);
                    continue;
                }
                return Ok(());
            };
            match ev.clone() {
                Event::Notice { kind, target, .. } => {
                    script.pop_front();
                    req.extend(self.apply_notices([(kind, target)]));
                }
                Event::Tick(c) => {
                    let done = if self.primary {
                        self.primary_replay(&c, out)
                    } else if self.bypass {
                        self.bypass_compose(c.tick, Some(&c), out)
                    } else {
                        self.led_compose(c.tick, Some(&c), out)
                    };
                    if !done {
                        // A recorded sample has not arrived yet, or it never will.
                        return match self.lost(&c) {
                            Some((from, k)) => {
                                Err(NodeError::SampleLost { node: self.me.clone(), from, expected: k, got: k + 1 })
                            }
                            None => Ok(()),
                        };
                    }
                    if let Some(s) = self.script.as_mut() {
                        s.pop_front();
                    }
                }
            }
        }
    }

    /// Replay: an input whose recorded sample for `c` was lost (source, sample tick).
    fn lost(&self, c: &Choice) -> Option<(String, u64)> {
        let jets =
            self.leads.iter().map(|l| (&l.feed.from, l.feed.gone(c.sample(l.dense as u16)), c.sample(l.dense as u16)));
        let plan = self.plan.iter().map(|p| {
            let k = c.sample(PLAN_INPUT);
            (&p.from, !c.hold && p.gone(k), k)
        });
        jets.chain(plan).find(|x| x.1).map(|(from, _, k)| (from.clone(), k))
    }

    // --- primary leaders (eq. 4) -------------------------------------------------------

    fn primary_tick(&mut self, now_ns: u64, out: &mut Emitted) {
        if self.p.lockstep {
            while let Some(m) = self.plan.as_mut().and_then(|p| p.queue.pop_front()) {
                if m.tick < self.next {
                    continue; // a restarted planner repeating a tick already flown
                }
                self.publish_plan(&m, out);
            }
            return;
        }
        let Some(plan) = self.plan.as_ref() else { return };
        if let Some(m) = plan.newest.filter(|m| m.tick >= self.next) {
            self.holding = None;
            self.publish_plan(&m, out);
        } else if let Some(last) = plan.newest {
            // The plan is late. Past the deadline (or once the planner is announced dead),
            // hold α: continue the prefilter with the last QP output, one tick per period.
            let (period, deadline) = (self.p.period_ns, self.p.deadline_ns);
            let due = last.origin_ns + (self.next - last.tick) * period;
            let late = now_ns >= due + deadline - period.min(deadline);
            if (late || self.planner_dead) && self.next < self.p.ticks {
                if self.holding.is_none() {
                    let how = if self.planner_dead { "control" } else { "deadline" };
                    self.seen.push(None, self.next, how);
                    self.holding = Some(last);
                }
                while let Some(h) = self.holding.as_ref() {
                    let due = last.origin_ns + (h.tick + 1 - last.tick) * period;
                    if now_ns < due || h.tick + 1 >= self.p.ticks {
                        break;
                    }
                    self.hold_one(last.tick, out);
                }
            }
        }
    }

    /// Publishes the plan message `m` as this leader's tick (eq. 4, no flags).
    fn publish_plan(&mut self, m: &PlanMsg, out: &mut Emitted) {
        let jet = self.comp.from_plan(&self.f, m);
        let lag0 = out.lags.len();
        out.push(self.next, plan_header(m), 0, &jet, false, lag0);
        self.next = m.tick + 1;
        self.published += 1;
    }

    /// Publishes the held plan's next tick (held from the plan of tick `base`).
    fn hold_one(&mut self, base: u64, out: &mut Emitted) {
        let Some(h) = self.holding.as_mut() else { return };
        hold_plan(h, &self.hold_filter, &self.traj, self.period_s);
        let m = *h;
        let jet = self.comp.from_plan(&self.f, &m);
        let lag0 = out.lags.len();
        out.lag(usize::MAX, m.tick, base);
        out.push(self.next, plan_header(&m), flags::HOLD, &jet, true, lag0);
        self.next = m.tick + 1;
        self.published += 1;
        self.stale += 1;
    }

    fn primary_replay(&mut self, c: &Choice, out: &mut Emitted) -> bool {
        let base = c.sample(PLAN_INPUT);
        let Some(plan) = self.plan.as_mut() else { return true };
        if !c.hold {
            let Some(m) = plan.take_at(base) else { return false };
            self.holding = None;
            self.publish_plan(&m, out);
            return true;
        }
        if self.holding.is_none() {
            let Some(m) = plan.take_at(base) else { return false };
            let how = if self.planner_dead { "control" } else { "deadline" };
            self.seen.push(None, self.next, how);
            self.holding = Some(m);
        }
        while self.holding.as_ref().is_some_and(|h| h.tick + 1 < c.tick) {
            if let Some(h) = self.holding.as_mut() {
                hold_plan(h, &self.hold_filter, &self.traj, self.period_s);
            }
        }
        self.hold_one(base, out);
        true
    }

    // --- led agents, reweight/hold (eq. 2) ------------------------------------------------

    fn led_lockstep(&mut self, out: &mut Emitted) -> Result<(), NodeError> {
        if self.p.rejoin && self.published == 0 {
            // A restarted agent joins at the newest tick all its leaders have in common.
            if let Some(k) = self
                .leads
                .iter()
                .map(|l| l.feed.front_tick())
                .collect::<Option<Vec<u64>>>()
                .and_then(|v| v.into_iter().max())
            {
                self.next = self.next.max(k);
                for l in self.leads.iter_mut() {
                    l.feed.skip_to(self.next);
                }
            }
        }
        loop {
            let next = self.next;
            for l in self.leads.iter_mut().filter(|l| l.state.ghosting()) {
                l.feed.skip_to(next);
            }
            let ready = self
                .leads
                .iter()
                .all(|l| l.feed.front_tick() == Some(next) || (l.state.ghosting() && l.last().is_some()));
            // An orphan (no live leader) is paced like the planner: by the broker's acks.
            let w = self.p.window;
            let paced = !self.orphan || next < w || self.acked.is_some_and(|a| a + w >= next);
            if !ready || !paced || next >= self.p.ticks {
                break;
            }
            let mut h: Option<Header> = None;
            self.jets.clear();
            self.live.clear();
            for l in self.leads.iter_mut() {
                if l.feed.front_tick() == Some(next) {
                    let Some(m) = l.feed.queue.pop_front() else { unreachable!("front checked") };
                    l.state.got_real();
                    h.get_or_insert(Header { tick: next, t: m.t, origin_ns: m.origin_ns });
                    self.jets.push(m.jet3());
                    self.live.push(true);
                } else {
                    let last = l.last().copied();
                    let Some(g) = l.state.ghost(last.as_ref(), next, self.omega, self.period_s) else {
                        unreachable!("ready: every ghost source has a sample or a seed")
                    };
                    self.jets.push(g);
                    self.live.push(false);
                }
            }
            let (h, jet, flag) = self.compose_gathered(next, h);
            let lag0 = out.lags.len();
            out.push(next, h, flag, &jet, false, lag0);
            self.next += 1;
            self.published += 1;
        }
        // A live leader ahead of another means a sample went missing somewhere.
        let next = self.next;
        if let Some(l) = self
            .leads
            .iter()
            .find(|l| !l.state.ghosting() && !l.feed.lenient && l.feed.front_tick().is_some_and(|k| k < next))
        {
            return Err(NodeError::SampleLost {
                node: self.me.clone(),
                from: l.feed.from.clone(),
                expected: next,
                got: l.feed.front_tick().unwrap_or(0),
            });
        }
        Ok(())
    }

    /// Realtime: the newest tick any input brought, once every input has it or the input
    /// deadline after the first arrival passed. `(target, complete)`.
    fn realtime_target(&mut self, now_ns: u64, bypass: bool) -> Option<(u64, bool)> {
        let next = self.next;
        let orphan = self.orphan;
        let plan_newest = self.plan.as_ref().and_then(|p| p.newest);
        let target = if bypass {
            self.leads.iter().filter_map(|l| l.feed.newest.map(|m| m.tick)).chain(plan_newest.map(|m| m.tick)).max()
        } else {
            self.leads
                .iter()
                .filter(|l| !l.state.ghosting() || l.feed.newest.is_some_and(|m| m.tick >= next))
                .filter_map(|l| l.feed.newest.map(|m| m.tick))
                .chain(plan_newest.filter(|_| orphan).map(|m| m.tick))
                .max()
        };
        let target = target.filter(|&k| k >= next && k < self.p.ticks)?;
        let seen_ns = *self.first_seen_ns.get_or_insert(now_ns);
        let (complete, all_present) = if bypass {
            (
                self.leads.iter().all(|l| l.feed.newest.is_some_and(|m| m.tick >= target))
                    && self.plan.as_ref().is_none_or(|p| p.newest.is_some_and(|m| m.tick >= target)),
                self.leads.iter().all(|l| l.feed.newest.is_some())
                    && self.plan.as_ref().is_none_or(|p| p.newest.is_some()),
            )
        } else {
            (
                self.leads.iter().all(|l| l.state.ghosting() || l.feed.newest.is_some_and(|m| m.tick >= target)),
                self.leads.iter().all(|l| l.last().is_some()),
            )
        };
        (all_present && (complete || now_ns.saturating_sub(seen_ns) >= self.p.deadline_ns))
            .then_some((target, complete))
    }

    /// Composes the row of tick `tick` from the gathered `jets`/`live` (paper eq. 2, gliding
    /// into a new row after a fault: [`compose_row`]); the header defaults to the tick's own
    /// time when no live source gave one. Returns the header, the jet and its flags.
    fn compose_gathered(&mut self, tick: u64, h: Option<Header>) -> (Header, Jet3, u32) {
        let h = h.unwrap_or(Header { tick, t: tick as f64 * self.period_s, origin_ns: 0 });
        let glide = self.blend_from.map(|k0| (tick.saturating_sub(k0) as f64 * self.period_s, self.blend_s));
        let (jet, flag) = compose_row(
            &mut self.comp,
            &self.f,
            self.rw.as_deref(),
            self.glide_from.as_deref(),
            glide,
            &self.jets,
            &self.live,
        );
        (h, jet, flag)
    }

    /// The sample of lead `l` a tick uses: realtime its newest; replay the recorded one
    /// (`None`: not arrived yet). A dead leader never heard from gives its seed (`true`).
    fn sample(l: &mut Lead, c: Option<&Choice>) -> Option<(JetMsg, bool)> {
        let got = match c {
            None => l.feed.newest,
            Some(c) => l.feed.take_at(c.sample(l.dense as u16)),
        };
        let seed = l.seed.filter(|m| c.is_none_or(|c| c.sample(l.dense as u16) == m.tick));
        got.map(|m| (m, false)).or(seed.map(|m| (m, true)))
    }

    /// Composes tick `target` of a led agent from its leaders' samples (realtime: the
    /// newest; replay: the recorded `c`). Returns false (replay) while a sample is missing.
    fn led_compose(&mut self, target: u64, c: Option<&Choice>, out: &mut Emitted) -> bool {
        let mut slots = std::mem::take(&mut self.picked);
        slots.clear();
        for l in self.leads.iter_mut() {
            match Self::sample(l, c) {
                Some(m) => slots.push(m),
                None => {
                    self.picked = slots;
                    return false;
                }
            }
        }
        let mut flag = 0;
        self.jets.clear();
        self.live.clear();
        let mut h: Option<Header> = None;
        let lag0 = out.lags.len();
        for (l, (m, seeded)) in self.leads.iter_mut().zip(slots.iter()) {
            out.lag(l.dense, target, m.tick);
            if !seeded && m.tick >= target && (!l.state.ghosting() || m.tick == target) {
                l.state.got_real();
                h.get_or_insert(Header { tick: target, t: m.t, origin_ns: m.origin_ns });
                self.jets.push(m.jet3());
                self.live.push(true);
            } else if l.state.ghosting() {
                self.jets.push(l.state.ghost_from(m, target, self.omega, self.period_s));
                self.live.push(false);
            } else {
                flag = flags::STALE_INPUT;
                self.jets.push(m.jet3().taylor(target as f64 * self.period_s - m.t));
                self.live.push(true);
            }
        }
        if flag != 0 {
            self.stale += 1;
        }
        let (h, jet, f2) = self.compose_gathered(target, h);
        out.push(self.next, h, flag | f2, &jet, false, lag0);
        self.next = target + 1;
        self.first_seen_ns = None;
        self.published += 1;
        self.picked = slots;
        true
    }

    // --- bypass (issue 9.1) ---------------------------------------------------------------

    /// Lockstep: every tick whose inputs (every source's jet and, if needed, the plan) are in,
    /// composed exactly.
    /// Sizes the bypass composition's scratch to what it reads ([`BypassPlan::slots`]: a jet
    /// per source and per recomputed dead ancestor, ≈ the fan-out), on first use and after a
    /// rewiring. (Issue 13: a jet per *dense agent* in every agent composing under `bypass`,
    /// the default policy, was 120 B · N², ≈ 3 GB at 5 000 agents in thread mode's process.)
    fn bypass_scratch(&mut self) {
        let n = self.bp.slots();
        if self.bscratch.len() != n {
            self.bscratch.resize(n, Jet3::default());
        }
    }

    /// Stores `jet` as source `dense`'s input of the bypass composition (a lead the current
    /// plan does not read, one being closed, is not stored).
    fn bypass_put(bp: &BypassPlan, scratch: &mut [Jet3], dense: usize, jet: Jet3) {
        if let Some(x) = bp.slot(dense).and_then(|k| scratch.get_mut(k)) {
            *x = jet;
        }
    }

    fn bypass_lockstep(&mut self, out: &mut Emitted) -> Result<(), NodeError> {
        self.bypass_scratch();
        while self.next < self.p.ticks {
            let k = self.next;
            for l in self.leads.iter_mut().filter(|l| l.feed.lenient) {
                l.feed.skip_to(k);
            }
            if let Some(p) = self.plan.as_mut() {
                p.skip_to(k);
            }
            let ready = self.leads.iter().all(|l| l.feed.front_tick() == Some(k))
                && self.plan.as_ref().is_none_or(|p| p.front_tick() == Some(k));
            if !ready {
                // A live source ahead of another means a sample went missing somewhere.
                if let Some(l) =
                    self.leads.iter().find(|l| !l.feed.lenient && l.feed.front_tick().is_some_and(|t| t < k))
                {
                    return Err(NodeError::SampleLost {
                        node: self.me.clone(),
                        from: l.feed.from.clone(),
                        expected: k,
                        got: l.feed.front_tick().unwrap_or(0),
                    });
                }
                break;
            }
            let mut h: Option<Header> = None;
            for l in self.leads.iter_mut() {
                let Some(m) = l.feed.queue.pop_front() else { unreachable!("front checked") };
                h.get_or_insert(Header { tick: k, t: m.t, origin_ns: m.origin_ns });
                Self::bypass_put(&self.bp, &mut self.bscratch, l.dense, m.jet3());
            }
            let pm = self.plan.as_mut().and_then(|p| p.queue.pop_front());
            if let Some(m) = &pm {
                h.get_or_insert(plan_header(m));
            }
            let s = pm.map(|m| m.s()).unwrap_or_default();
            let alpha: &[Jet1] = pm.as_ref().map(|m| m.alpha()).unwrap_or(&[]);
            let jet = self.bp.compose(&self.f, alpha, &s, &mut self.bscratch);
            let h = h.unwrap_or(Header { tick: k, t: k as f64 * self.period_s, origin_ns: 0 });
            let lag0 = out.lags.len();
            out.push(k, h, 0, &jet, false, lag0);
            self.next = k + 1;
            self.published += 1;
        }
        Ok(())
    }

    /// Realtime (and replay): tick `target` from each source's sample (newest, or recorded),
    /// late ones extrapolated to t_target. Returns false (replay) while a sample is missing.
    fn bypass_compose(&mut self, target: u64, c: Option<&Choice>, out: &mut Emitted) -> bool {
        self.bypass_scratch();
        let t = target as f64 * self.period_s;
        // Replay: every recorded sample must be in before anything is composed.
        if let Some(c) = c {
            let jets_in = self.leads.iter_mut().all(|l| l.feed.take_at(c.sample(l.dense as u16)).is_some());
            let plan_in = self.plan.as_mut().is_none_or(|p| p.take_at(c.sample(PLAN_INPUT)).is_some());
            if !(jets_in && plan_in) {
                return false;
            }
        }
        let pick_jet = |f: &Feed<JetMsg>, d: usize| match c {
            None => f.newest,
            Some(c) => f.queue.front().copied().filter(|m| m.tick == c.sample(d as u16)),
        };
        let mut stale = false;
        let mut h: Option<Header> = None;
        let lag0 = out.lags.len();
        for l in self.leads.iter() {
            let Some(m) = pick_jet(&l.feed, l.dense) else { unreachable!("all present") };
            out.lag(l.dense, target, m.tick);
            if m.tick == target {
                h.get_or_insert(Header { tick: target, t: m.t, origin_ns: m.origin_ns });
                Self::bypass_put(&self.bp, &mut self.bscratch, l.dense, m.jet3());
            } else {
                stale = true;
                Self::bypass_put(&self.bp, &mut self.bscratch, l.dense, m.jet3().taylor(t - m.t));
            }
        }
        let pm = match (c, self.plan.as_ref()) {
            (_, None) => None,
            (None, Some(p)) => p.newest,
            (Some(c), Some(p)) => p.queue.front().copied().filter(|m| m.tick == c.sample(PLAN_INPUT)),
        };
        if let Some(m) = &pm {
            out.lag(usize::MAX, target, m.tick);
        }
        let (alpha, s) = match pm {
            Some(m) if m.tick == target => (m.alpha().to_vec(), m.s()),
            Some(m) => {
                stale = true;
                let dt = t - m.t;
                (m.alpha().iter().map(|a| mlcd_common::jet::taylor1(a, dt)).collect(), m.s().taylor(dt))
            }
            None => (Vec::new(), Jet3::default()),
        };
        if let Some(m) = pm.filter(|m| m.tick == target) {
            h.get_or_insert(plan_header(&m));
        }
        let jet = self.bp.compose(&self.f, &alpha, &s, &mut self.bscratch);
        let h = h.unwrap_or(Header { tick: target, t, origin_ns: 0 });
        out.push(self.next, h, if stale { flags::STALE_INPUT } else { 0 }, &jet, false, lag0);
        self.next = target + 1;
        self.first_seen_ns = None;
        self.published += 1;
        self.stale += u64::from(stale);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mlcd_common::jet::JET_ORDERS;
    use mlcd_common::wire::MAX_PRIMARY;

    const PERIOD: u64 = 100_000_000;
    const DEADLINE: u64 = 50_000_000;

    fn params(lockstep: bool, policy: FaultPolicy) -> AgentParams {
        AgentParams { lockstep, policy, ticks: 100, window: 2, period_ns: PERIOD, deadline_ns: DEADLINE, rejoin: false }
    }

    fn step(id: u32, lockstep: bool, policy: FaultPolicy) -> (AgentStep, Formation) {
        let (sc, f) = mlcd_common::load::load(None).expect("embedded scenario");
        let i = f.index[&id];
        (AgentStep::new(&sc, f.clone(), i, format!("agent-{id}"), params(lockstep, policy)), f)
    }

    fn jet(tick: u64, from: usize) -> JetMsg {
        let mut d = [[0.0; 3]; JET_ORDERS];
        d[0] = [from as f64 + 0.01 * tick as f64, 2.0 * from as f64, 5.0];
        d[1] = [0.1, 0.0, 0.0];
        JetMsg { tick, t: tick as f64 * 0.1, origin_ns: 7, publish_ns: 0, sender: 0, flags: 0, jet: d }
    }

    fn plan(tick: u64, origin_ns: u64) -> PlanMsg {
        let mut alpha = [[0.0; JET_ORDERS]; MAX_PRIMARY];
        for a in alpha.iter_mut() {
            a[0] = 1.0;
        }
        PlanMsg {
            tick,
            t: tick as f64 * 0.1,
            origin_ns,
            n_pl: 7,
            flags: 0,
            solve_us: 0.0,
            s: [[0.0, 0.0, 10.0 + tick as f64 * 0.01], [0.0; 3], [0.0; 3], [0.0; 3], [0.0; 3]],
            alpha,
            alpha_qp: [1.0; MAX_PRIMARY],
        }
    }

    /// A follower with several leaders: 23 in the paper's formation.
    fn leaders(f: &Formation, id: u32) -> Vec<usize> {
        f.rows[f.index[&id]].leaders.clone()
    }

    fn advance(s: &mut AgentStep, now: u64) -> (Emitted, Vec<Request>) {
        let (mut out, mut req) = (Emitted::default(), Vec::new());
        s.advance(now, &mut out, &mut req).expect("advance");
        (out, req)
    }

    #[test]
    fn lockstep_composes_a_tick_once_every_leader_brought_it_exactly() {
        let (mut s, f) = step(23, true, FaultPolicy::Hold);
        let ls = leaders(&f, 23);
        assert!(ls.len() >= 2);
        for &j in &ls[1..] {
            s.push_jet(j, jet(0, j)).expect("push");
        }
        assert!(advance(&mut s, 0).0.emits.is_empty(), "a leader is missing");
        s.push_jet(ls[0], jet(0, ls[0])).expect("push");
        let (out, _) = advance(&mut s, 0);
        assert_eq!(out.emits.len(), 1);
        let e = &out.emits[0];
        let mut c = Composer::new(&f, f.index[&23]);
        let want = c.from_leaders(&f, ls.iter().map(|&j| jet(0, j).jet3()));
        assert_eq!((e.msg.tick, e.msg.flags, e.msg.jet), (0, 0, want.d), "the reference composition");
        assert_eq!(out.choice(e), Choice { tick: 0, hold: false, lags: vec![] });
        // A gap is a lost sample in lockstep.
        let err = s.push_jet(ls[0], jet(2, ls[0])).expect_err("gap");
        assert!(err.to_string().contains("expected tick 1"), "{err}");
    }

    #[test]
    fn realtime_waits_for_the_deadline_then_extrapolates_the_late_leader() {
        let (mut s, f) = step(23, false, FaultPolicy::Hold);
        let ls = leaders(&f, 23);
        for &j in &ls {
            s.push_jet(j, jet(0, j)).expect("push");
        }
        assert_eq!(advance(&mut s, 1_000).0.emits.len(), 1, "complete: at once");
        for &j in &ls[1..] {
            s.push_jet(j, jet(1, j)).expect("push");
        }
        let t0 = 2_000_000;
        assert!(advance(&mut s, t0).0.emits.is_empty(), "within the deadline: wait");
        assert!(advance(&mut s, t0 + DEADLINE - 1).0.emits.is_empty());
        let (out, _) = advance(&mut s, t0 + DEADLINE);
        assert_eq!(out.emits.len(), 1);
        let e = &out.emits[0];
        assert_eq!(e.msg.tick, 1);
        assert_eq!(e.msg.flags, flags::STALE_INPUT);
        assert_eq!(out.lags(e), &[Lag { input: ls[0] as u16, lag: 1 }], "the late leader's tick-0 sample");
        let mut c = Composer::new(&f, f.index[&23]);
        let want = c.from_leaders(
            &f,
            ls.iter().map(|&j| if j == ls[0] { jet(0, j).jet3().taylor(0.1 - 0.0) } else { jet(1, j).jet3() }),
        );
        assert_eq!(e.msg.jet, want.d, "extrapolated to t_1, then composed");
        assert_eq!(s.stale, 1);
        // Newest data wins: a leader that jumps ahead sets the next target.
        s.push_jet(ls[0], jet(3, ls[0])).expect("push");
        for &j in &ls[1..] {
            s.push_jet(j, jet(3, j)).expect("push");
        }
        let (out, _) = advance(&mut s, t0 + 2 * DEADLINE);
        assert_eq!(out.emits.iter().map(|e| e.msg.tick).collect::<Vec<_>>(), [3], "tick 2 skipped");
    }

    #[test]
    fn a_primary_leader_holds_alpha_one_tick_per_period_when_the_plan_is_late() {
        let (sc, f) = mlcd_common::load::load(None).expect("embedded scenario");
        let id = f.ids[f.primary[0]];
        let (mut s, _) = step(id, false, FaultPolicy::Hold);
        s.push_plan(plan(0, 1_000)).expect("push");
        let (out, _) = advance(&mut s, 1_000);
        assert_eq!(out.emits.len(), 1);
        assert!(!out.emits[0].hold);
        assert_eq!(s.timeout(), None);
        // Tick 1 was due at 1_000 + PERIOD; past its deadline the leader holds.
        assert!(advance(&mut s, 1_000 + PERIOD - 1).0.emits.is_empty(), "tick 1 is not due yet");
        let (out, _) = advance(&mut s, 1_000 + 3 * PERIOD + DEADLINE);
        let ticks: Vec<u64> = out.emits.iter().map(|e| e.msg.tick).collect();
        assert_eq!(ticks, [1, 2, 3], "one held tick per period due");
        assert!(out.emits.iter().all(|e| e.hold && e.msg.flags == flags::HOLD));
        assert_eq!(out.lags(&out.emits[2]), &[Lag { input: PLAN_INPUT, lag: 3 }], "held from the tick-0 plan");
        assert_eq!(s.timeout(), Some(Duration::from_nanos(PERIOD)), "holding wakes every period");
        let mut h = plan(0, 1_000);
        let filter = Prefilter::new(sc.planner.smoothing_bandwidth, 1.0 / sc.planner.rate_hz);
        for _ in 0..3 {
            hold_plan(&mut h, &filter, &sc.trajectory, 1.0 / sc.planner.rate_hz);
        }
        let want = Composer::new(&f, f.primary[0]).from_plan(&f, &h);
        assert_eq!(out.emits[2].msg.jet, want.d, "the held plan's jet");
        // The plan is back: published at once, hold over.
        s.push_plan(plan(5, 1_000 + 5 * PERIOD)).expect("push");
        let (out, _) = advance(&mut s, 1_000 + 5 * PERIOD);
        assert_eq!((out.emits.len(), out.emits[0].msg.tick, out.emits[0].hold), (1, 5, false));
    }

    #[test]
    fn a_dead_leaders_notice_makes_it_a_ghost_source_and_asks_for_rewiring() {
        let (mut s, f) = step(23, true, FaultPolicy::Hold);
        let ls = leaders(&f, 23);
        for &j in &ls {
            s.push_jet(j, jet(0, j)).expect("push");
        }
        assert_eq!(advance(&mut s, 0).0.emits.len(), 1);
        let dead = f.ids[ls[0]];
        let req = s.on_notices([(control::AGENT_DEAD, dead)]);
        assert_eq!(req, [Request::Rewire]);
        assert!(s.dead()[ls[0]]);
        assert_eq!(s.timeout(), Some(DEGRADED_WAIT), "degraded lockstep wakes every few ms");
        assert_eq!(s.seen.0.len(), 1);
        for &j in &ls[1..] {
            s.push_jet(j, jet(1, j)).expect("push");
        }
        let (out, _) = advance(&mut s, 0);
        assert_eq!(out.emits.len(), 1, "the dead leader is not waited for");
        assert_eq!(out.emits[0].msg.flags, flags::HOLD);
        // The same notice again changes nothing.
        assert!(s.on_notices([(control::AGENT_DEAD, dead)]).is_empty());
    }

    /// A follower under `policy` whose leader `ls[0]` dies before this agent received any
    /// jet of it (killed at t = 0, a crash at start): its ghost starts from the leader's
    /// reference jet of the notice's tick (`Reference`, eqs. 4 and 2), in lockstep and in
    /// realtime, never from a zero jet, and the tick is not waited for.
    fn dead_before_its_first_jet(policy: FaultPolicy, lockstep: bool, leader_primary: bool) {
        let (sc, f) = mlcd_common::load::load(None).expect("embedded scenario");
        // A follower with a leader of the wanted kind (primary leader or not) among several.
        let (i, j) = (0..f.len())
            .flat_map(|i| f.rows[i].leaders.iter().map(move |&j| (i, j)))
            .find(|&(i, j)| f.rows[i].leaders.len() >= 2 && f.alpha_index[j].is_some() == leader_primary)
            .expect("such a follower");
        let (mut s, _) = step(f.ids[i], lockstep, policy);
        let ls = leaders(&f, f.ids[i]);
        let k0 = ls.iter().position(|&x| x == j).expect("its leader");
        let req = s.on_notices([(control::AGENT_DEAD, f.ids[j])]);
        assert_eq!(req.last(), Some(&Request::Rewire));
        let mut r = Reference::new(&sc, &f).expect("reference");
        let want_seed = r.jet(&f, j, 0).expect("tick 0");
        let seed = s.leads[k0].seed.expect("seeded from its reference jet");
        assert_eq!((seed.tick, seed.jet), (0, want_seed.d), "the reference jet of tick 0");
        assert!(want_seed.pos().iter().any(|x| *x != 0.0), "not a jet at the origin");
        // The live leaders bring ticks 0, 1, 2: each is composed without waiting for j.
        let mut ghost = SourceState::default();
        for k in 0..3u64 {
            for &m in ls.iter().filter(|&&m| m != j) {
                s.push_jet(m, jet(k, m)).expect("push");
            }
            let (out, _) = advance(&mut s, k * PERIOD + 1);
            assert_eq!(out.emits.len(), 1, "tick {k} composed without the dead leader");
            let e = &out.emits[0];
            assert_eq!(e.msg.tick, k);
            // The reference composition: its ghost (from the seed) in place of its jet.
            let g = ghost.ghost_from(&seed, k, sc.planner.smoothing_bandwidth, 1.0 / sc.planner.rate_hz);
            let live: Vec<bool> = ls.iter().map(|&m| m != j).collect();
            let jets: Vec<Jet3> = ls.iter().map(|&m| if m == j { g } else { jet(k, m).jet3() }).collect();
            let mut c = Composer::new(&f, i);
            let rw = if policy == FaultPolicy::Reweight {
                let mut dead = vec![false; f.len()];
                dead[j] = true;
                safe_reweight(&f, i, &dead)
            } else {
                None
            };
            let glide =
                rw.as_ref().map(|_| (k as f64 * 0.1, REWEIGHT_GLIDE_BANDWIDTHS / sc.planner.smoothing_bandwidth));
            let (want, _) = compose_row(&mut c, &f, rw.as_deref(), None, glide, &jets, &live);
            assert_eq!(e.msg.jet, want.d, "{policy:?} lockstep {lockstep} tick {k}: composed with the seeded ghost");
        }
    }

    #[test]
    fn a_leader_dead_before_its_first_jet_is_ghosted_from_its_reference_jet() {
        for policy in [FaultPolicy::Hold, FaultPolicy::Reweight, FaultPolicy::Restart] {
            for lockstep in [true, false] {
                for primary in [true, false] {
                    dead_before_its_first_jet(policy, lockstep, primary);
                }
            }
        }
    }

    #[test]
    fn bypass_seeds_nothing_and_keeps_no_scenario() {
        let (mut s, f) = step(23, true, FaultPolicy::Bypass);
        assert!(s.sc.is_none());
        s.on_notices([(control::AGENT_DEAD, f.ids[leaders(&f, 23)[0]])]);
        assert!(s.leads.iter().all(|l| l.seed.is_none()));
        assert!(s.reference.is_none());
    }

    /// The first (follower, leader) edge whose leader itself has leaders (dense indices).
    fn follower_of_an_interior_leader(f: &Formation) -> (usize, usize) {
        (0..f.len())
            .flat_map(|i| f.rows[i].leaders.iter().map(move |&j| (i, j)))
            .find(|&(_, j)| !f.rows[j].leaders.is_empty())
            .expect("an interior leader")
    }

    #[test]
    fn bypass_asks_to_read_the_dead_leaders_sources_and_to_close_its_subscription() {
        let (_, f) = mlcd_common::load::load(None).expect("embedded scenario");
        // A follower of an interior leader (a leader that itself has leaders).
        let (i, j) = follower_of_an_interior_leader(&f);
        let (mut s, _) = step(f.ids[i], true, FaultPolicy::Bypass);
        let req = s.on_notices([(control::AGENT_DEAD, f.ids[j])]);
        let mut dead = vec![false; f.len()];
        dead[j] = true;
        let nb = BypassPlan::new(&f, i, &dead);
        assert!(req.contains(&Request::CloseLeader(j)), "{req:?}");
        for &src in nb.sources.iter().filter(|&&x| !f.rows[i].leaders.contains(&x)) {
            assert!(req.contains(&Request::OpenLeader(src)), "{req:?} lacks {src}");
        }
        assert_eq!(req.last(), Some(&Request::Rewire));
        let mut got = s.sources().0;
        got.sort_unstable();
        assert_eq!(got, nb.sources, "reads the bypass plan's sources");
    }

    #[test]
    fn a_bypassing_follower_composes_exactly_from_a_scratch_of_its_sources_not_of_n() {
        let (_, f) = mlcd_common::load::load(None).expect("embedded scenario");
        // A follower of an interior leader whose own leaders are all interior or primary
        // agents that stay alive.
        let (i, j) = follower_of_an_interior_leader(&f);
        let (mut s, _) = step(f.ids[i], true, FaultPolicy::Bypass);
        s.on_notices([(control::AGENT_DEAD, f.ids[j])]);
        let (sources, plan) = s.sources();
        assert!(!plan, "a dead interior leader needs no plan");
        for &m in &sources {
            s.push_jet(m, jet(0, m)).expect("push");
        }
        let (out, _) = advance(&mut s, 0);
        assert_eq!(out.emits.len(), 1, "tick 0 composed from the new sources");
        assert_eq!(s.bscratch.len(), s.bp.slots(), "the scratch holds what the composition reads");
        assert_eq!(s.bscratch.len(), sources.len() + 1, "its sources and the one dead leader");
        assert!(s.bscratch.len() < f.len() / 4, "not a jet per agent ({} of {})", s.bscratch.len(), f.len());
        // The reference: the dead leader's row over its leaders' jets, then the follower's row.
        let mut given: Vec<Jet3> = (0..f.len()).map(|m| jet(0, m).jet3()).collect();
        let p_j = f.agent_jet(j, &[], &Jet3::default(), |m| &given[m]);
        given[j] = p_j;
        let want = f.agent_jet(i, &[], &Jet3::default(), |m| &given[m]);
        assert_eq!(out.emits[0].msg.jet, want.d, "bit for bit the composition through the dead leader");
    }

    #[test]
    fn a_replay_makes_the_recorded_choices_bit_for_bit() {
        // Realtime: tick 0 on time, tick 1 with a late leader, tick 3 after a skip.
        let (mut rt, f) = step(23, false, FaultPolicy::Hold);
        let ls = leaders(&f, 23);
        let mut all = Vec::new();
        let mut emits = Vec::new();
        let push = |s: &mut AgentStep, j: usize, k: u64, all: &mut Vec<(usize, JetMsg)>| {
            s.push_jet(j, jet(k, j)).expect("push");
            all.push((j, jet(k, j)));
        };
        for &j in &ls {
            push(&mut rt, j, 0, &mut all);
        }
        let record = |out: &Emitted, emits: &mut Vec<(JetMsg, Choice)>| {
            for e in &out.emits {
                emits.push((e.msg, out.choice(e)));
            }
        };
        record(&advance(&mut rt, 0).0, &mut emits);
        for &j in &ls[1..] {
            push(&mut rt, j, 1, &mut all);
        }
        record(&advance(&mut rt, DEADLINE).0, &mut emits);
        record(&advance(&mut rt, 2 * DEADLINE).0, &mut emits);
        push(&mut rt, ls[0], 1, &mut all);
        for &j in &ls {
            push(&mut rt, j, 2, &mut all);
            push(&mut rt, j, 3, &mut all);
        }
        record(&advance(&mut rt, 3 * DEADLINE).0, &mut emits);
        assert_eq!(emits.iter().map(|e| e.0.tick).collect::<Vec<_>>(), [0, 1, 3]);
        // Replay (lockstep clock): every message, in any order; the recorded choices decide.
        let (mut rp, _) = step(23, true, FaultPolicy::Hold);
        let sc = mlcd_common::load::load(None).expect("embedded scenario").0;
        rp.replay(&sc, vec![emits.iter().map(|e| Event::Tick(e.1.clone())).collect()]);
        let mut replayed = Vec::new();
        for (j, m) in &all {
            rp.push_jet(*j, *m).expect("replay accepts gaps");
            let (out, _) = advance(&mut rp, 0);
            replayed.extend(out.emits.iter().map(|e| e.msg));
        }
        assert_eq!(replayed.len(), 3);
        for (a, b) in emits.iter().map(|e| e.0).zip(&replayed) {
            assert_eq!((a.tick, a.t, a.flags, a.jet), (b.tick, b.t, b.flags, b.jet), "tick {}", a.tick);
        }
        assert!(rp.done(), "the record is exhausted");
    }
}
