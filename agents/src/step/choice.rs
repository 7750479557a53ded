//! The choices of a realtime run, as values and as bytes (issue 14.4).
//!
//! A realtime node decides, at every tick it publishes, which sample of each input it uses;
//! the decision is the only thing the wall clock adds to the run. A [`Choice`] is one such
//! decision — the tick published, whether it was held, and every input whose sample was not
//! the tick's own (its *lag* `k − k_sample`; a primary leader's held plan has the lag of the
//! plan it holds from) — and a [`Event::Notice`] is a fault notice acted upon before tick
//! `at`. Replaying them in order makes a lockstep run take the same samples: the same
//! floating-point operations, the same bytes.
//!
//! Encoding (little endian), after a 16-byte file header `MLCDCHO1`, version, 0:
//! a record is an 8-byte head `marker: u32, kind: u8, bits: u8, n: u16` and its body.
//! `marker` = 1 + the tick (Tick) or 1 + `at` (Notice), never 0: a zero marker ends the
//! record (the writer fills a preallocated file and writes the marker last, so a node
//! killed mid-record leaves no half record). Tick body: `n` × (`input: u16, lag: i32`);
//! Notice body: `kind: u32, target: u32`. A tick whose inputs were all on time costs 8 bytes.

/// An input whose sample was not the tick's own: `input` is the dense agent (or
/// [`PLAN_INPUT`]), `lag` = tick − sample tick (physics may use a newer sample: negative).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lag {
    /// Dense agent index, or [`PLAN_INPUT`].
    pub input: u16,
    /// Tick − the sample's tick.
    pub lag: i32,
}

/// The plan's input index in a [`Lag`].
pub const PLAN_INPUT: u16 = u16::MAX;

/// The kind of the planner's one notice record (not a control kind): a restarted planner
/// resumed at tick `at` from the plan of tick `sample` (the dead planner's last,
/// `Resume::last`). Its only timing choice: in realtime `at = max(last + 1, the tick due
/// when it started)`.
pub const RESUMED: u32 = 0x4d4c_5200;

/// The planner's restarts in a record of its incarnations ([`crate::choices::read`]):
/// `(last, at)` per replacement, in order — the plan of tick `last` was the dead planner's
/// last, the replacement published from tick `at` on (the ticks between are held).
pub fn resumes(incarnations: &[Vec<Event>]) -> Vec<(u64, u64)> {
    incarnations
        .iter()
        .skip(1)
        .filter_map(|log| {
            log.iter().find_map(|e| match e {
                Event::Notice { at, kind: RESUMED, sample: Some(last), .. } => Some((*last, *at)),
                _ => None,
            })
        })
        .collect()
}

/// One decision of a node.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Event {
    /// Tick `tick` was published (stepped, for physics) from these samples.
    Tick(Choice),
    /// A fault notice (`kind` of [`mlcd_common::wire::control`]) acted upon before tick `at`.
    Notice {
        /// The node's next tick when it applied the notice.
        at: u64,
        /// The notice kind.
        kind: u32,
        /// Its target agent.
        target: u32,
        /// The tick of the target's newest sample when the notice was applied (physics lands
        /// a dead agent's vehicle from it).
        sample: Option<u64>,
    },
}

/// The decision of one tick: which samples it used.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Choice {
    /// The tick published.
    pub tick: u64,
    /// A primary leader held α (the plan was late or dead).
    pub hold: bool,
    /// The inputs not on time (every other input used the sample of `tick`).
    pub lags: Vec<Lag>,
}

impl Choice {
    /// The sample tick of `input` (the tick itself unless it lagged).
    pub fn sample(&self, input: u16) -> u64 {
        let lag = self.lags.iter().find(|l| l.input == input).map_or(0, |l| l.lag);
        (self.tick as i64 - lag as i64).max(0) as u64
    }
}

/// Size of the file header.
pub const FILE_HEAD: usize = 16;
const MAGIC: &[u8; 8] = b"MLCDCHO1";
const KIND_TICK: u8 = 0;
const KIND_NOTICE: u8 = 1;

/// The file header.
pub fn file_head() -> [u8; FILE_HEAD] {
    let mut h = [0u8; FILE_HEAD];
    h[..8].copy_from_slice(MAGIC);
    h[8..12].copy_from_slice(&1u32.to_le_bytes());
    h
}

/// Bytes of a tick record with `n` lagged inputs.
pub fn tick_len(n: usize) -> usize {
    8 + 6 * n
}

/// Bytes of a notice record.
pub const NOTICE_LEN: usize = 24;

/// Encodes a tick record: (head, body). The writer stores the body first, the head last.
pub fn encode_tick(tick: u64, hold: bool, lags: &[Lag], body: &mut Vec<u8>) -> [u8; 8] {
    body.clear();
    for l in lags {
        body.extend_from_slice(&l.input.to_le_bytes());
        body.extend_from_slice(&l.lag.to_le_bytes());
    }
    head(tick, KIND_TICK, u8::from(hold), lags.len() as u16)
}

/// Encodes a notice record: (head, body).
pub fn encode_notice(at: u64, kind: u32, target: u32, sample: Option<u64>) -> ([u8; 8], [u8; 16]) {
    let mut body = [0u8; 16];
    body[..4].copy_from_slice(&kind.to_le_bytes());
    body[4..8].copy_from_slice(&target.to_le_bytes());
    body[8..12].copy_from_slice(&sample.map_or(0, |k| k as u32 + 1).to_le_bytes());
    (head(at, KIND_NOTICE, 0, 0), body)
}

fn head(tick: u64, kind: u8, bits: u8, n: u16) -> [u8; 8] {
    let mut h = [0u8; 8];
    h[..4].copy_from_slice(&((tick + 1) as u32).to_le_bytes());
    h[4] = kind;
    h[5] = bits;
    h[6..].copy_from_slice(&n.to_le_bytes());
    h
}

/// Decodes a choices file (up to its first empty record). Errors say what is wrong.
pub fn decode(bytes: &[u8]) -> Result<Vec<Event>, String> {
    if bytes.len() < FILE_HEAD || &bytes[..8] != MAGIC {
        return Err("not a choices file (no MLCDCHO1 header)".into());
    }
    let mut out = Vec::new();
    let mut at = FILE_HEAD;
    let u32_at = |b: &[u8], o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    while at + 8 <= bytes.len() {
        let marker = u32_at(bytes, at);
        if marker == 0 {
            break;
        }
        let (kind, bits, n) = (bytes[at + 4], bytes[at + 5], u16::from_le_bytes([bytes[at + 6], bytes[at + 7]]));
        let tick = u64::from(marker - 1);
        match kind {
            KIND_TICK => {
                let len = tick_len(n as usize);
                if at + len > bytes.len() {
                    return Err(format!("record at byte {at} is cut short"));
                }
                let lags = (0..n as usize)
                    .map(|j| {
                        let o = at + 8 + 6 * j;
                        Lag { input: u16::from_le_bytes([bytes[o], bytes[o + 1]]), lag: u32_at(bytes, o + 2) as i32 }
                    })
                    .collect();
                out.push(Event::Tick(Choice { tick, hold: bits & 1 != 0, lags }));
                at += len;
            }
            KIND_NOTICE => {
                if at + NOTICE_LEN > bytes.len() {
                    return Err(format!("record at byte {at} is cut short"));
                }
                let sample = u32_at(bytes, at + 16).checked_sub(1).map(u64::from);
                out.push(Event::Notice {
                    at: tick,
                    kind: u32_at(bytes, at + 8),
                    target: u32_at(bytes, at + 12),
                    sample,
                });
                at += NOTICE_LEN;
            }
            k => return Err(format!("record at byte {at} has unknown kind {k}")),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_round_trip_and_a_zero_marker_ends_the_record() {
        let mut bytes = file_head().to_vec();
        let mut body = Vec::new();
        let lags = [Lag { input: 3, lag: 2 }, Lag { input: PLAN_INPUT, lag: -1 }];
        let h = encode_tick(41, true, &lags, &mut body);
        bytes.extend_from_slice(&h);
        bytes.extend_from_slice(&body);
        let (h, b) = encode_notice(42, 3, 17, Some(40));
        bytes.extend_from_slice(&h);
        bytes.extend_from_slice(&b);
        let h = encode_tick(42, false, &[], &mut body);
        bytes.extend_from_slice(&h);
        assert_eq!(bytes.len(), FILE_HEAD + tick_len(2) + NOTICE_LEN + tick_len(0), "8 bytes per on-time tick");
        bytes.extend_from_slice(&[0u8; 64]); // the preallocated, unwritten tail
        let ev = decode(&bytes).expect("decodes");
        assert_eq!(ev.len(), 3);
        let Event::Tick(c) = &ev[0] else { panic!("a tick first") };
        assert_eq!((c.tick, c.hold, c.sample(3), c.sample(PLAN_INPUT), c.sample(5)), (41, true, 39, 42, 41));
        assert_eq!(ev[1], Event::Notice { at: 42, kind: 3, target: 17, sample: Some(40) });
        assert!(decode(b"not a file at all").is_err());
    }
}
