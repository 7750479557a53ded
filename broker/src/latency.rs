//! Latency histograms: every latency stream of a run or a benchmark (hops, layers, end to end,
//! raw transport rounds) goes through one `hdrhistogram` shape and one JSON form.
//!
//! Values are recorded in nanoseconds, 1 ns … 1000 s at 3 significant digits; the JSON reports
//! microseconds. `value_at_quantile` is the nearest-rank quantile of `mlcd_common::stats` on the
//! histogram's rounded values.

use crate::output::summary::{CountStats, LatencyUs};
use hdrhistogram::Histogram;

/// An empty nanosecond histogram, 1 ns … 1000 s, 3 significant digits.
pub fn ns_histogram() -> Histogram<u64> {
    // The bounds are constants that hdrhistogram accepts, so this cannot fail.
    match Histogram::new_with_bounds(1, 1_000_000_000_000, 3) {
        Ok(h) => h,
        Err(e) => unreachable!("constant histogram bounds: {e}"),
    }
}

/// `{p50, p90, p99, p999, max, mean, count}` in µs of a nanosecond histogram; only
/// `{"count": 0}` when it is empty.
pub fn us_stats(h: &Histogram<u64>) -> LatencyUs {
    if h.is_empty() {
        return LatencyUs::default();
    }
    let us = |v: u64| Some(v as f64 / 1000.0);
    LatencyUs {
        p50: us(h.value_at_quantile(0.5)),
        p90: us(h.value_at_quantile(0.9)),
        p99: us(h.value_at_quantile(0.99)),
        p999: us(h.value_at_quantile(0.999)),
        max: us(h.max()),
        mean: Some(h.mean() / 1000.0),
        count: h.len(),
    }
}

/// `{p50, p99, max, mean, count}` of a histogram of counts (not times); only `{"count": 0}`
/// when it is empty.
pub fn count_stats(h: &Histogram<u64>) -> CountStats {
    if h.is_empty() {
        return CountStats::default();
    }
    CountStats {
        p50: Some(h.value_at_quantile(0.5)),
        p99: Some(h.value_at_quantile(0.99)),
        max: Some(h.max()),
        mean: Some(h.mean()),
        count: h.len(),
    }
}
