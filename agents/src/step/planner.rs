//! The planner's pure step: when tick k may be published, what a restarted planner resumes
//! from, and the plan message of a tick — no IPC.
//!
//! Pacing (the rule the shell applies every time it wakes):
//! - lockstep: tick k may go once the broker has recorded tick k − W (W = the lockstep
//!   window; the first W ticks go at once): `k < W ∨ acked + W ≥ k`. With a batch B > 1
//!   (hysteresis, issue 13): once the window is full the planner waits until at least B ticks
//!   may go (`acked + W + 1 − next ≥ B`, or the rest of the run is shorter), then publishes
//!   all that may go at once, so the shell rings the primary leaders once for B ticks or more
//!   and every layer below finds them all ready in one wake-up. The ticks published and their
//!   contents are the same for every B; only when they go differs;
//! - realtime: tick k is due at `start + k · T` on the wall clock (T the planner period), one
//!   tick per due time.
//!
//! Resume: a replacement planner starts at `max(last + 1, due)` (lockstep: `last + 1`;
//! realtime: the tick due now) from the dead planner's α prefilter state and QP output
//! (`Planner::resume`), so α is C⁴ across the restart.
//!
//! Replay (issue 14.4): the planner is never killed, but it makes the restarts the realtime
//! run recorded ([`PlannerStep::replay`]): after publishing the plan of tick `last` it
//! skips to the recorded resume tick `at` and continues from a fresh planner resumed exactly
//! as the replacement was, `resume(last, x_last, u_last, at)` (the ticks between are held by
//! the primary leaders and the record).

use super::super::planner::Resume;
use mlcd_common::jet::JET_ORDERS;
use mlcd_common::planner::{PlanError, Planner};
use mlcd_common::wire::{PlanMsg, MAX_PRIMARY};

/// Realtime: periods between the clock's start (the broker's START, which wakes every node
/// of the run at once) and tick 0 (issue 13, session 8). At 1 000 processes, tick 0 published
/// at START shared the two cores with the 1 000 START wake-ups and every port's first
/// connection set-up ([`crate::agent`] connects its ports on START), took longer than a
/// period, and physics found up to all 1 000 inputs of tick 0 stale; one period later the
/// first tick is a tick like any other.
pub const REALTIME_LEAD_PERIODS: u64 = 1;

/// The planner's state between wake-ups.
pub struct PlannerStep {
    planner: Planner,
    lockstep: bool,
    window: u64,
    /// Lockstep hysteresis: a batch opens once this many ticks may go (≥ 1).
    batch: u64,
    /// A batch is open: every tick that may go goes, until none may.
    open: bool,
    ticks: u64,
    period_ns: u64,
    /// The next tick to publish.
    pub next: u64,
    /// The last tick the broker recorded (lockstep flow control).
    pub acked: Option<u64>,
    /// When the run's clock started (`CLOCK_MONOTONIC` ns); 0 until [`PlannerStep::start`].
    pub start_ns: u64,
    /// Replay: the recorded restarts `(last, at)` still to make, a fresh planner for each,
    /// and the last plan published (what the replacement resumed from).
    resumes: std::collections::VecDeque<(u64, u64)>,
    fresh: Option<Fresh>,
    last_sent: Option<PlanMsg>,
}

/// Builds a fresh planner (a replacement's, in a replay).
pub type Fresh = Box<dyn Fn() -> Result<Planner, PlanError>>;

/// Why a planner step failed: resuming the dead planner's state, or solving a tick.
#[derive(Debug, thiserror::Error)]
pub enum PlannerStepError {
    /// The replacement could not take over the dead planner's α and prefilter state.
    #[error("resume: {0}")]
    Resume(PlanError),
    /// The tick's QP failed.
    #[error(transparent)]
    Tick(#[from] PlanError),
}

impl PlannerStep {
    /// A planner for `ticks` ticks of `period_ns`, lockstep with window `window` and batch
    /// `batch` (module docs; 0 and 1 both mean every tick as soon as it may go) or realtime.
    pub fn new(planner: Planner, lockstep: bool, window: u64, batch: u64, ticks: u64, period_ns: u64) -> Self {
        Self {
            planner,
            lockstep,
            window,
            batch: batch.clamp(1, window.max(1)),
            open: false,
            ticks,
            period_ns: period_ns.max(1),
            next: 0,
            acked: None,
            start_ns: 0,
            resumes: Default::default(),
            fresh: None,
            last_sent: None,
        }
    }

    /// Replay: make the recorded restarts `(last, at)` (in order, [`super::choice::resumes`]),
    /// each from a planner `fresh` builds.
    pub fn replay(&mut self, resumes: Vec<(u64, u64)>, fresh: Fresh) {
        self.resumes = resumes.into();
        self.fresh = Some(fresh);
    }

    /// Replay: once the plan of a recorded restart's `last` tick is published, continue as
    /// its replacement did. A replacement killed before it published anything (the next
    /// restart resumes from the same `last`) is passed over.
    fn replay_resume(&mut self) -> Result<(), PlannerStepError> {
        while let Some(&(last, at)) = self.resumes.front() {
            let Some(m) = self.last_sent.filter(|m| m.tick == last && self.next == last + 1) else { return Ok(()) };
            self.resumes.pop_front();
            if self.resumes.front().is_some_and(|&(l2, _)| l2 < at) {
                continue;
            }
            let Some(fresh) = self.fresh.as_ref() else { return Ok(()) };
            let mut planner = fresh().map_err(PlannerStepError::Resume)?;
            self.next = at.max(last + 1);
            if self.next < self.ticks {
                planner.resume(last, m.alpha(), m.alpha_qp(), self.next).map_err(PlannerStepError::Resume)?;
            }
            self.planner = planner;
        }
        Ok(())
    }

    /// The clock starts at `now_ns`; a replacement planner (`resume`) continues the dead one.
    /// Realtime: tick k is due at `start + (k + REALTIME_LEAD_PERIODS) · period`
    /// ([`REALTIME_LEAD_PERIODS`]), for a replacement too (from the broker's clock start).
    pub fn start(&mut self, now_ns: u64, resume: Option<&Resume>) -> Result<(), PlannerStepError> {
        let lead = if self.lockstep { 0 } else { REALTIME_LEAD_PERIODS * self.period_ns };
        self.start_ns = now_ns + lead;
        let Some(r) = resume else { return Ok(()) };
        self.start_ns = r.start_ns + lead;
        self.acked = r.acked;
        let due = if self.lockstep { r.last + 1 } else { now_ns.saturating_sub(self.start_ns) / self.period_ns + 1 };
        self.next = due.max(r.last + 1);
        if self.next < self.ticks {
            self.planner.resume(r.last, &r.alpha, &r.alpha_qp, self.next).map_err(PlannerStepError::Resume)?;
        }
        Ok(())
    }

    /// The broker recorded tick `tick`.
    pub fn on_ack(&mut self, tick: u64) {
        self.acked = Some(tick);
    }

    /// Whether every tick has been published.
    pub fn done(&self) -> bool {
        self.next >= self.ticks
    }

    /// Lockstep: how many ticks may go now by the window alone, from [`next`](Self::next):
    /// up to `max(W, acked + W + 1)` exclusive, never past the run.
    pub fn ready(&self) -> u64 {
        let limit = self.window.max(self.acked.map_or(0, |a| a + self.window + 1)).min(self.ticks);
        limit.saturating_sub(self.next)
    }

    /// Whether tick [`next`](Self::next) may be published at `now_ns` (module docs). In
    /// lockstep this is the batch's hysteresis: a closed batch opens when at least `batch`
    /// ticks may go (or all the rest of the run), an open one stays open until none may.
    pub fn may_publish(&mut self, now_ns: u64) -> bool {
        if self.done() {
            return false;
        }
        if self.lockstep {
            let ready = self.ready();
            self.open = ready > 0 && (self.open || ready >= self.batch || self.next + ready >= self.ticks);
            self.open
        } else {
            now_ns >= self.due_ns(self.next)
        }
    }

    /// When tick `k` is due (realtime).
    pub fn due_ns(&self, k: u64) -> u64 {
        self.start_ns + k * self.period_ns
    }

    /// How long the shell may sleep at `now_ns` (realtime: until the next tick is due;
    /// lockstep or before the start: until woken).
    pub fn sleep_ns(&self, now_ns: u64, started: bool) -> Option<u64> {
        (!self.lockstep && started && !self.done()).then(|| self.due_ns(self.next).saturating_sub(now_ns))
    }

    /// Solves tick [`next`](Self::next) and returns its message (the shell stamps
    /// `origin_ns` when it publishes), advancing to the next tick.
    pub fn tick(&mut self) -> Result<PlanMsg, PlannerStepError> {
        let k = self.next;
        let p = self.planner.tick(k)?;
        let n = p.alpha.len().min(MAX_PRIMARY);
        let mut msg = PlanMsg {
            tick: k,
            t: p.t,
            origin_ns: 0,
            n_pl: n as u32,
            flags: 0,
            solve_us: p.solve_us,
            s: p.s.d,
            alpha: [[0.0; JET_ORDERS]; MAX_PRIMARY],
            alpha_qp: [0.0; MAX_PRIMARY],
        };
        msg.alpha[..n].copy_from_slice(&p.alpha[..n]);
        msg.alpha_qp[..n].copy_from_slice(&p.alpha_qp[..n]);
        self.next += 1;
        if !self.resumes.is_empty() {
            self.last_sent = Some(msg);
            self.replay_resume()?;
        }
        Ok(msg)
    }

    /// In lockstep the shell publishes every tick it may; in realtime one per due time.
    pub fn one_per_wake(&self) -> bool {
        !self.lockstep
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(lockstep: bool) -> PlannerStep {
        let (sc, f) = mlcd_common::load::load(None).expect("embedded scenario");
        let planner = Planner::new(&sc, &f).expect("planner");
        PlannerStep::new(planner, lockstep, 2, 1, 10, 100_000_000)
    }

    #[test]
    fn lockstep_publishes_the_window_then_one_tick_per_recorded_tick() {
        let mut s = step(true);
        s.start(5, None).expect("start");
        let mut sent = Vec::new();
        while s.may_publish(0) {
            sent.push(s.tick().expect("tick").tick);
        }
        assert_eq!(sent, [0, 1], "the window goes at once");
        s.on_ack(0);
        assert!(s.may_publish(0));
        assert_eq!(s.tick().expect("tick").tick, 2);
        assert!(!s.may_publish(0), "tick 3 waits for tick 1 to be recorded");
        s.on_ack(7);
        while s.may_publish(0) {
            s.tick().expect("tick");
        }
        assert!(s.done() && !s.may_publish(u64::MAX), "never past the last tick");
        assert_eq!(s.sleep_ns(0, true), None, "lockstep sleeps until woken");
    }

    /// Publishes every tick that may go now; returns them.
    fn burst(s: &mut PlannerStep) -> Vec<u64> {
        let mut sent = Vec::new();
        while s.may_publish(0) {
            sent.push(s.tick().expect("tick").tick);
        }
        sent
    }

    #[test]
    fn a_lockstep_batch_waits_for_half_the_window_then_goes_at_once() {
        let (sc, f) = mlcd_common::load::load(None).expect("embedded scenario");
        let mut s = PlannerStep::new(Planner::new(&sc, &f).expect("planner"), true, 16, 8, 40, 100_000_000);
        s.start(0, None).expect("start");
        assert_eq!(burst(&mut s), (0..16).collect::<Vec<_>>(), "the window goes at once");
        for a in 0..7 {
            s.on_ack(a);
            assert!(burst(&mut s).is_empty(), "{} ticks may go after the ack of {a}: fewer than 8", a + 1);
        }
        s.on_ack(7);
        assert_eq!(burst(&mut s), (16..24).collect::<Vec<_>>(), "8 may go: all of them");
        s.on_ack(20);
        assert_eq!(burst(&mut s), (24..37).collect::<Vec<_>>(), "13 may go: all of them");
        s.on_ack(21);
        assert!(burst(&mut s).is_empty(), "1 may go, 3 are left in the run");
        s.on_ack(23);
        assert_eq!(burst(&mut s), [37, 38, 39], "the rest of the run is shorter than a batch");
        assert!(s.done());
        // The same ticks with the same contents as batch 1 (every tick as soon as it may go).
        let mut one = PlannerStep::new(Planner::new(&sc, &f).expect("planner"), true, 16, 1, 40, 100_000_000);
        let mut two = PlannerStep::new(Planner::new(&sc, &f).expect("planner"), true, 16, 8, 40, 100_000_000);
        one.start(0, None).expect("start");
        two.start(0, None).expect("start");
        one.on_ack(39);
        two.on_ack(39);
        for _ in 0..40 {
            assert!(one.may_publish(0) && two.may_publish(0));
            let (x, y) = (one.tick().expect("tick"), two.tick().expect("tick"));
            assert_eq!((x.tick, x.alpha, x.alpha_qp, x.s), (y.tick, y.alpha, y.alpha_qp, y.s));
        }
    }

    #[test]
    fn realtime_ticks_are_due_on_the_wall_clock() {
        let mut s = step(false);
        s.start(1_000, None).expect("start");
        // Tick 0 is due `REALTIME_LEAD_PERIODS` after the start.
        let t0 = 1_000 + REALTIME_LEAD_PERIODS * 100_000_000;
        assert!(!s.may_publish(1_000) && !s.may_publish(t0 - 1));
        assert!(s.may_publish(t0));
        assert_eq!(s.tick().expect("tick").tick, 0);
        assert!(!s.may_publish(t0 + 99_999_999));
        assert_eq!(s.sleep_ns(t0 + 40_000_000, true), Some(60_000_000));
        assert!(s.may_publish(t0 + 100_000_000));
        assert!(s.one_per_wake());
    }

    #[test]
    fn realtime_tick_0_is_due_one_period_after_the_start_and_lockstep_at_once() {
        let period = 100_000_000;
        let mut rt = step(false);
        rt.start(5, None).expect("start");
        assert_eq!(rt.due_ns(0), 5 + REALTIME_LEAD_PERIODS * period);
        assert_eq!(rt.sleep_ns(5, true), Some(REALTIME_LEAD_PERIODS * period));
        assert_eq!(rt.due_ns(3), 5 + (3 + REALTIME_LEAD_PERIODS) * period);
        let mut ls = step(true);
        ls.start(5, None).expect("start");
        assert_eq!((ls.due_ns(0), ls.sleep_ns(5, true)), (5, None));
    }

    #[test]
    fn a_replacement_resumes_after_the_last_published_tick_with_the_same_numbers() {
        let mut a = step(true);
        a.start(0, None).expect("start");
        a.acked = Some(100);
        let mut last = None;
        for _ in 0..5 {
            last = Some(a.tick().expect("tick"));
        }
        let last = last.expect("five ticks");
        let n = last.n_pl as usize;
        let r = Resume {
            last: last.tick,
            alpha: last.alpha[..n].to_vec(),
            alpha_qp: last.alpha_qp[..n].to_vec(),
            start_ns: 0,
            acked: Some(3),
        };
        let mut b = step(true);
        b.start(0, Some(&r)).expect("resume");
        assert_eq!((b.next, b.acked), (5, Some(3)));
        let (x, y) = (a.tick().expect("tick"), b.tick().expect("tick"));
        assert_eq!(x.tick, y.tick);
        assert_eq!(x.alpha, y.alpha, "the replacement continues exactly");
        assert_eq!(x.alpha_qp, y.alpha_qp);
    }

    #[test]
    fn a_replay_skips_the_dead_planners_gap_and_resumes_as_its_replacement_did() {
        // Realtime: ticks 0..=4, the planner dies; its replacement starts 7.5 periods after
        // the clock (6.5 after tick 0 was due, `REALTIME_LEAD_PERIODS`), so it resumes at
        // tick 7 from the plan of tick 4.
        let mut a = step(false);
        a.start(0, None).expect("start");
        let mut last = None;
        for _ in 0..5 {
            last = Some(a.tick().expect("tick"));
        }
        let last = last.expect("five ticks");
        let r = Resume {
            last: 4,
            alpha: last.alpha().to_vec(),
            alpha_qp: last.alpha_qp().to_vec(),
            start_ns: 0,
            acked: None,
        };
        let mut b = step(false);
        b.start(750_000_000, Some(&r)).expect("resume");
        assert_eq!(b.next, 7, "the tick due when the replacement started");
        let realtime: Vec<PlanMsg> = (0..3).map(|_| b.tick().expect("tick")).collect();
        // Replay (lockstep): never killed, the same plans, the recorded restart.
        let (sc, f) = mlcd_common::load::load(None).expect("embedded scenario");
        let mut c = step(true);
        c.replay(vec![(4, 7)], Box::new(move || Planner::new(&sc, &f)));
        c.start(0, None).expect("start");
        c.acked = Some(100);
        let mut sent = Vec::new();
        while c.may_publish(0) {
            sent.push(c.tick().expect("tick"));
        }
        assert_eq!(sent.iter().map(|m| m.tick).collect::<Vec<_>>(), [0, 1, 2, 3, 4, 7, 8, 9], "no plan in the gap");
        assert_eq!(sent[4].alpha, last.alpha, "the same plan before the death");
        for (x, y) in realtime.iter().zip(&sent[5..]) {
            assert_eq!((x.tick, x.alpha, x.alpha_qp), (y.tick, y.alpha, y.alpha_qp), "tick {}", x.tick);
        }
    }
}
