//! Statistics of a run: the one definition of a percentile every mlcd output uses.
//!
//! # Definition
//! For a sample `x_(1) ≤ … ≤ x_(n)` (sorted, NaN-free) the q-quantile is the **nearest rank**
//!
//! `Q(q) = x_(r)`, `r = max(1, ⌈q · n⌉)`,
//!
//! the smallest sample value such that at least a fraction q of the sample is ≤ it. It is
//! always one of the observed values (never an interpolation), `Q(1) = max`, and p99 of fewer
//! than 100 samples is the maximum — the conservative reading for latencies and errors.
//!
//! Streams too long to keep (latencies of every hop of every tick) go through
//! [`hdrhistogram`](https://docs.rs/hdrhistogram) in the broker; its `value_at_quantile` is the
//! same nearest-rank rule on values rounded to 3 significant digits.

use serde::{Deserialize, Serialize};

/// The nearest rank `r = max(1, ⌈q · n⌉)` (1-based) of the q-quantile of `n ≥ 1` samples;
/// `q` is clamped to [0, 1]. For selection without a full sort (`select_nth_unstable`).
pub fn rank(n: usize, q: f64) -> usize {
    ((q.clamp(0.0, 1.0) * n as f64).ceil() as usize).clamp(1, n.max(1))
}

/// The nearest-rank q-quantile of `sorted` (ascending). `None` for an empty sample.
///
/// `q` is clamped to [0, 1].
pub fn quantile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    Some(sorted[rank(sorted.len(), q) - 1])
}

/// Count, mean, p50/p90/p99 and max of a sample, as every `summary.json` and bench report
/// writes them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct Quantiles {
    /// Number of samples.
    pub count: usize,
    /// Arithmetic mean.
    pub mean: f64,
    /// Nearest-rank median.
    pub p50: f64,
    /// Nearest-rank 90th percentile.
    pub p90: f64,
    /// Nearest-rank 99th percentile.
    pub p99: f64,
    /// Largest sample.
    pub max: f64,
}

impl Quantiles {
    /// The statistics of `sample` (any order; NaNs are dropped). `None` when nothing is left.
    pub fn of(sample: impl IntoIterator<Item = f64>) -> Option<Self> {
        let mut v: Vec<f64> = sample.into_iter().filter(|x| !x.is_nan()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let q = |x: f64| quantile_sorted(&v, x).unwrap_or(f64::NAN);
        Some(Self {
            count: v.len(),
            mean: v.iter().sum::<f64>() / v.len() as f64,
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            max: v[v.len() - 1],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_is_an_observed_value_and_conservative() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(quantile_sorted(&v, 0.5), Some(5.0));
        assert_eq!(quantile_sorted(&v, 0.9), Some(9.0));
        assert_eq!(quantile_sorted(&v, 0.91), Some(10.0));
        assert_eq!(quantile_sorted(&v, 0.99), Some(10.0), "p99 of 10 samples is the max");
        assert_eq!(quantile_sorted(&v, 0.0), Some(1.0));
        assert_eq!(quantile_sorted(&v, 1.0), Some(10.0));
        assert_eq!(quantile_sorted(&[], 0.5), None);
        let h: Vec<f64> = (1..=1000).map(f64::from).collect();
        assert_eq!(quantile_sorted(&h, 0.99), Some(990.0));
    }

    #[test]
    fn quantiles_sort_drop_nans_and_agree_with_the_definition() {
        let q = Quantiles::of([3.0, f64::NAN, 1.0, 2.0, 4.0]).expect("four samples");
        assert_eq!(q.count, 4);
        assert_eq!((q.p50, q.p90, q.p99, q.max), (2.0, 4.0, 4.0, 4.0));
        assert!((q.mean - 2.5).abs() < 1e-15);
        assert_eq!(Quantiles::of([f64::NAN]), None);
    }
}
