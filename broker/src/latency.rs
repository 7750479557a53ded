//! Latency histograms: every latency stream of a run or a benchmark (hops, layers, end to end,
//! raw transport rounds) goes through one `hdrhistogram` shape and one JSON form.
//!
//! Values are recorded in nanoseconds, 1 ns … 1000 s at 3 significant digits; the JSON reports
//! microseconds. `value_at_quantile` is the nearest-rank quantile of `mlcd_common::stats` on the
//! histogram's rounded values.

use hdrhistogram::Histogram;
use serde_json::{json, Value};

/// An empty nanosecond histogram, 1 ns … 1000 s, 3 significant digits.
pub fn ns_histogram() -> Histogram<u64> {
    // The bounds are constants that hdrhistogram accepts, so this cannot fail.
    match Histogram::new_with_bounds(1, 1_000_000_000_000, 3) {
        Ok(h) => h,
        Err(e) => unreachable!("constant histogram bounds: {e}"),
    }
}

/// `{p50, p90, p99, p999, max, mean, count}` in µs of a nanosecond histogram; `{"count": 0}`
/// when it is empty.
pub fn us_json(h: &Histogram<u64>) -> Value {
    if h.is_empty() {
        return json!({ "count": 0 });
    }
    let us = |v: u64| v as f64 / 1000.0;
    json!({
        "p50": us(h.value_at_quantile(0.5)),
        "p90": us(h.value_at_quantile(0.9)),
        "p99": us(h.value_at_quantile(0.99)),
        "p999": us(h.value_at_quantile(0.999)),
        "max": us(h.max()),
        "mean": h.mean() / 1000.0,
        "count": h.len(),
    })
}
