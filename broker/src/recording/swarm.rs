//! What a swarm run adds to its recording: each fault's life as log messages (injected,
//! detected by the broker, notice sent, replacement spawned / ready, recovered), the
//! vehicles' states (dead, restarting), the planner's status, and the latency of each tick.

use super::frame::{Level, LogLine, TickLatency, VehicleState};
use crate::launch::supervise::Supervisor;
use mlcd_agents::NodeKind;
use mlcd_common::formation::Formation;

const INJECTED: u8 = 1;
const DETECTED: u8 = 2;
const NOTICE: u8 = 4;
const RESPAWNED: u8 = 8;
const READY: u8 = 16;
const RECOVERED: u8 = 32;

/// Follows the supervisor's fault records and reports each stage once.
#[derive(Debug, Default, Clone)]
pub struct FaultTracker {
    reported: Vec<u8>,
}

fn target_name(t: NodeKind) -> String {
    match t {
        NodeKind::Agent(id) => format!("agent {id}"),
        NodeKind::Planner => "the planner".into(),
        NodeKind::Physics => "physics".into(),
        NodeKind::Probe => "the probe".into(),
    }
}

impl FaultTracker {
    /// New log lines since the last call (at simulated time `t`, the tick being recorded), and
    /// the vehicles' states; returns whether the planner is down (α held). No line is dated
    /// later than `t` (the recording keeps each log channel in time order).
    pub fn update(
        &mut self,
        f: &Formation,
        sup: &Supervisor,
        t: f64,
        logs: &mut Vec<LogLine>,
        states: &mut [VehicleState],
    ) -> bool {
        let ms = |a: Option<u64>, kill: u64| a.map(|a| a.saturating_sub(kill) as f64 * 1e-6).unwrap_or(0.0);
        for (n, r) in sup.faults.iter().enumerate() {
            if n >= self.reported.len() {
                self.reported.push(0);
            }
            let done = &mut self.reported[n];
            let who = target_name(r.target);
            let mut say = |bit: u8, at: f64, level: Level, message: String| {
                if *done & bit == 0 {
                    *done |= bit;
                    logs.push(LogLine { t: at.min(t), level, name: "broker".into(), message });
                }
            };
            say(
                INJECTED,
                r.injected_at,
                Level::Error,
                if r.kind == "kill" {
                    format!("kill: {who} killed by SIGKILL at tick {} (t = {:.2} s)", r.tick, r.injected_at)
                } else {
                    format!("{}: {who} died at tick {} (t = {:.2} s)", r.kind, r.tick, r.injected_at)
                },
            );
            if r.detected_ns.is_some() {
                say(
                    DETECTED,
                    t,
                    Level::Warning,
                    format!(
                        "detected: {who} confirmed dead by {} {:.2} ms after the kill",
                        r.confirmed_by,
                        ms(r.detected_ns, r.kill_ns)
                    ),
                );
            }
            if r.notice_ns.is_some() {
                say(
                    NOTICE,
                    t,
                    Level::Info,
                    format!("notice: followers of {who} told ({:.2} ms after the kill)", ms(r.notice_ns, r.kill_ns)),
                );
            }
            if r.respawn_ns.is_some() {
                say(RESPAWNED, t, Level::Info, format!("restart: a replacement for {who} was spawned"));
            }
            if r.ready_ns.is_some() {
                say(
                    READY,
                    t,
                    Level::Info,
                    format!("restart: the replacement for {who} is ready ({:.1} ms)", ms(r.ready_ns, r.kill_ns)),
                );
            }
            if let Some((k, rt, ns)) = r.recovered {
                say(
                    RECOVERED,
                    rt,
                    Level::Info,
                    format!(
                        "recovered: {who} back in the loop at tick {k} ({:.3} s after the kill)",
                        ns.saturating_sub(r.kill_ns) as f64 * 1e-9
                    ),
                );
            }
            if let NodeKind::Agent(id) = r.target {
                if let Some(&i) = f.index.get(&id) {
                    if r.recovered.is_none() {
                        states[i] = if sup.dead.get(i).copied().unwrap_or(false) || r.respawn_ns.is_none() {
                            VehicleState::Dead
                        } else {
                            VehicleState::Restarting
                        };
                    } else if states[i] != VehicleState::Dead {
                        states[i] = VehicleState::Flying;
                    }
                }
            }
        }
        for (i, d) in sup.dead.iter().enumerate().take(states.len()) {
            if *d {
                states[i] = VehicleState::Dead;
            }
        }
        sup.planner_down
    }
}

/// The latency of one tick, computed like `summary.json`'s `latency_us` (µs): per layer L,
/// planner publish → L's last agent published, and L's largest hop (an agent's publish − its
/// latest input's publish); planner publish → physics had every jet. `pubs[i]` = (jet tick,
/// publish ns) of agent i. `None` when the tick carries no timing (its origin is 0).
pub fn tick_latency(f: &Formation, tick: u64, origin: u64, received: u64, pubs: &[(u64, u64)]) -> Option<TickLatency> {
    if origin == 0 {
        return None;
    }
    let n = f.n_layers as usize;
    let mut layer = vec![0u64; n];
    let mut hop = vec![0u64; n];
    for i in 0..f.len().min(pubs.len()) {
        let (jt, p) = pubs[i];
        if jt != tick {
            continue;
        }
        let l = (f.layer[i].max(1) - 1) as usize;
        if l >= n {
            continue;
        }
        layer[l] = layer[l].max(p.saturating_sub(origin));
        let input = if f.rows[i].leaders.is_empty() {
            origin
        } else {
            f.rows[i].leaders.iter().filter_map(|&j| pubs.get(j).map(|x| x.1)).max().unwrap_or(origin)
        };
        hop[l] = hop[l].max(p.saturating_sub(input));
    }
    let us = |v: u64| v as f64 / 1000.0;
    Some(TickLatency {
        layer_us: layer.into_iter().map(us).collect(),
        hop_us: hop.into_iter().map(us).collect(),
        end_to_end_us: us(received.saturating_sub(origin)),
    })
}
