//! Neighbour search on a uniform grid: the closest pair of a team and every pair closer than
//! a distance, in O(N log N) time (a sort) instead of the O(N²) all-pairs pass.
//!
//! Points are bucketed into cubes of side `h` by `c = ⌊(p − lo) / h⌋ + 1` (`lo` the corner of
//! the team's bounding box). Two points closer than `h` lie in the same or in adjacent cubes
//! (their cube indices differ by at most one per axis), so scanning every cube against itself
//! and its 13 neighbours that come after it in (x, y, z) order finds **every** pair at
//! distance `< h`, each once. [`closest_pair`] starts from `h` ≈ the mean spacing of the team
//! (a [`PairFinder`] kept across ticks starts from 1.25 × the last closest distance) and
//! doubles `h` until the best pair found is closer than `h` (by a margin of 1e-9 h, for the
//! rounding of `p / h`) — then no unseen pair can be closer, and the answer is exact.
//!
//! The grid is a sorted array, not a hash map: cube `(x, y, z)` is the key
//! `x·2⁴² + y·2²¹ + z`, the points are sorted by key, and a neighbouring column
//! `(x + dx, y + dy, z − 1 … z + 1)` is one contiguous key range at a constant offset from the
//! cube's own key, so one cursor per column walks forward through the sorted cubes (no search,
//! no allocation once the buffers have grown).
//!
//! Results are bit-identical to the brute-force pass: the squared distance of a pair is
//! computed as `Σ_c (a_c − b_c)²` with `a` the lower index, exactly as the all-pairs loop does,
//! and ties are broken by the lexicographically smallest `(i, j)`, which is the pair the
//! all-pairs loop (strict `<`, `i` then `j` ascending) keeps. Which `h` found it does not
//! matter: the minimum and its tie-break are properties of the points alone.

/// Bits per axis of a cube key.
const AXIS_BITS: u32 = 21;

/// The columns after a cube in key order: `(dx, dy, lowest dz)`; each spans dz … +1.
const COLUMNS: [(i64, i64, i64); 5] = [(0, 0, 1), (0, 1, -1), (1, -1, -1), (1, 0, -1), (1, 1, -1)];

fn sq(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

fn bounds(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for c in 0..3 {
            lo[c] = lo[c].min(p[c]);
            hi[c] = hi[c].max(p[c]);
        }
    }
    (lo, hi)
}

/// The closest-pair search with its buffers and its starting cube size kept from one call to
/// the next: a world calls it every tick on slowly moving points, so the first `h` tried
/// (1.25 × the last closest distance) is nearly always the last one needed.
#[derive(Debug, Default, Clone)]
pub struct PairFinder {
    /// (cube key, point index), sorted.
    keyed: Vec<(u64, u32)>,
    /// The points in `keyed` order.
    sorted: Vec<[f64; 3]>,
    /// (cube key, first position in `keyed`) of every occupied cube, then a sentinel.
    cubes: Vec<(u64, u32)>,
    /// The cube side to try first.
    hint: Option<f64>,
}

impl PairFinder {
    /// A finder without a hint (the first call starts from the mean spacing).
    pub fn new() -> Self {
        Self::default()
    }

    /// Sorts `points` into cubes of side `h` with corner `lo`.
    fn build(&mut self, points: &[[f64; 3]], lo: [f64; 3], h: f64) {
        let key = |p: &[f64; 3]| {
            let mut k = 0u64;
            for c in 0..3 {
                // ≥ 1 so that the column of dy = −1 or dz = −1 never borrows from the axis above.
                let i = ((p[c] - lo[c]) / h).floor() as u64 + 1;
                k = (k << AXIS_BITS) | i;
            }
            k
        };
        self.keyed.clear();
        self.keyed.extend(points.iter().enumerate().map(|(i, p)| (key(p), i as u32)));
        self.keyed.sort_unstable();
        self.sorted.clear();
        self.sorted.extend(self.keyed.iter().map(|&(_, i)| points[i as usize]));
        self.cubes.clear();
        for (at, &(k, _)) in self.keyed.iter().enumerate() {
            if self.cubes.last().is_none_or(|&(last, _)| last != k) {
                self.cubes.push((k, at as u32));
            }
        }
        self.cubes.push((u64::MAX, self.keyed.len() as u32));
    }

    /// Calls `visit(i, j, |p_i − p_j|²)` once for every pair `i < j` in the same or adjacent
    /// cubes of the grid [`build`](Self::build) made (a superset of the pairs closer than `h`).
    fn scan(&self, mut visit: impl FnMut(usize, usize, f64)) {
        let (keyed, sorted, cubes) = (&self.keyed, &self.sorted, &self.cubes);
        let occupied = cubes.len() - 1;
        let offset = |(dx, dy, dz): (i64, i64, i64)| (dx << (2 * AXIS_BITS)) + (dy << AXIS_BITS) + dz;
        let mut cursor = [0usize; COLUMNS.len()];
        let mut pair = |a: usize, b: usize| {
            let (ia, ib) = (keyed[a].1 as usize, keyed[b].1 as usize);
            let (i, j, pi, pj) = if ia < ib { (ia, ib, a, b) } else { (ib, ia, b, a) };
            visit(i, j, sq(sorted[pi], sorted[pj]));
        };
        for c in 0..occupied {
            let (key, start) = cubes[c];
            let end = cubes[c + 1].1 as usize;
            let start = start as usize;
            for a in start..end {
                for b in a + 1..end {
                    pair(a, b);
                }
            }
            for (col, &(dx, dy, dz)) in COLUMNS.iter().enumerate() {
                let lower = (key as i64 + offset((dx, dy, dz))) as u64;
                let upper = (key as i64 + offset((dx, dy, 1))) as u64;
                // Lower bounds grow with the cube's key: the cursor only moves forward.
                while cubes[cursor[col]].0 < lower {
                    cursor[col] += 1;
                }
                let mut n = cursor[col];
                while cubes[n].0 <= upper {
                    let (from, to) = (cubes[n].1 as usize, cubes[n + 1].1 as usize);
                    for a in start..end {
                        for b in from..to {
                            pair(a, b);
                        }
                    }
                    n += 1;
                }
            }
        }
    }

    /// The closest pair `(distance, i, j)` with `i < j`, exactly as the all-pairs pass finds
    /// it (module docs). `(∞, 0, 0)` for fewer than two points.
    pub fn closest(&mut self, points: &[[f64; 3]]) -> (f64, usize, usize) {
        let n = points.len();
        if n < 2 {
            return (f64::INFINITY, 0, 0);
        }
        if points.iter().any(|p| p.iter().any(|c| !c.is_finite())) {
            return closest_pair_brute(points); // a grid of non-finite coordinates is meaningless
        }
        let (lo, hi) = bounds(points);
        let diag = sq(lo, hi).sqrt();
        if diag == 0.0 {
            return (0.0, 0, 1);
        }
        // Start from the hint, or near the mean spacing of points spread over the box's
        // largest face or volume; never below diag·1e-6, so that a key's axis fits its bits.
        let mut h = self.hint.unwrap_or_else(|| {
            let ext: Vec<f64> = (0..3).map(|c| hi[c] - lo[c]).filter(|e| *e > diag * 1e-9).collect();
            let vol: f64 = ext.iter().product();
            (vol / n as f64).powf(1.0 / ext.len().max(1) as f64)
        });
        h = h.max(diag * 1e-6);
        loop {
            self.build(points, lo, h);
            let mut best: Option<(f64, usize, usize)> = None;
            self.scan(|i, j, d| {
                let better = match best {
                    None => true,
                    Some((b, bi, bj)) => d < b || (d == b && (i, j) < (bi, bj)),
                };
                if better {
                    best = Some((d, i, j));
                }
            });
            match best {
                // A pair within rounding of h could sit two cubes apart: accept only a clear margin.
                Some((d, i, j)) if d.sqrt() < h * (1.0 - 1e-9) => {
                    let d = d.sqrt();
                    self.hint = (d > 0.0).then_some(1.25 * d);
                    return (d, i, j);
                }
                _ if h > diag => {
                    // Every pair shares or neighbours a cube once h exceeds the diagonal.
                    let (d, i, j) = best.unwrap_or((f64::INFINITY, 0, 0));
                    self.hint = None;
                    return (d.sqrt(), i, j);
                }
                _ => h *= 2.0,
            }
        }
    }

    /// Every pair `(i, j)`, `i < j`, closer than `d` (strictly), in ascending order.
    pub fn within(&mut self, points: &[[f64; 3]], d: f64) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        if !(d > 0.0 && d.is_finite()) || points.iter().any(|p| p.iter().any(|c| !c.is_finite())) {
            for i in 0..points.len() {
                for j in i + 1..points.len() {
                    if sq(points[i], points[j]).sqrt() < d {
                        out.push((i, j));
                    }
                }
            }
            return out;
        }
        if points.len() < 2 {
            return out;
        }
        let (lo, hi) = bounds(points);
        // Cubes a little larger than d, so that no pair within rounding of d is two cubes
        // apart; never below diag·1e-6 (a key's axis fits its bits).
        let h = (d * (1.0 + 1e-9)).max(sq(lo, hi).sqrt() * 1e-6);
        self.build(points, lo, h);
        self.scan(|i, j, s| {
            if s.sqrt() < d {
                out.push((i, j));
            }
        });
        out.sort_unstable();
        out
    }
}

/// The closest pair `(distance, i, j)` with `i < j`, exactly as the all-pairs pass finds it
/// (module docs). `(∞, 0, 0)` for fewer than two points. A caller that asks every tick keeps
/// a [`PairFinder`] instead (same answer, reused buffers, a better first cube size).
pub fn closest_pair(points: &[[f64; 3]]) -> (f64, usize, usize) {
    PairFinder::new().closest(points)
}

/// The all-pairs pass [`closest_pair`] reproduces: O(N²), kept as its reference.
pub fn closest_pair_brute(points: &[[f64; 3]]) -> (f64, usize, usize) {
    let mut best = (f64::INFINITY, 0, 0);
    for i in 0..points.len() {
        for j in i + 1..points.len() {
            let d = sq(points[i], points[j]);
            if d < best.0 {
                best = (d, i, j);
            }
        }
    }
    if best.0.is_finite() {
        best.0 = best.0.sqrt();
    }
    best
}

/// Every pair `(i, j)`, `i < j`, closer than `d` (strictly), in ascending order.
pub fn pairs_within(points: &[[f64; 3]], d: f64) -> Vec<(usize, usize)> {
    PairFinder::new().within(points, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn lattice(n: usize, spacing: f64) -> Vec<[f64; 3]> {
        (0..n).map(|i| [(i % 17) as f64 * spacing, (i / 17 % 13) as f64 * spacing, (i / 221) as f64 * 0.5]).collect()
    }

    #[test]
    fn equals_the_brute_force_pass_on_lattices_ties_and_degenerate_teams() {
        for n in [0, 1, 2, 3, 67, 500] {
            let p = lattice(n, 1.3);
            assert_eq!(closest_pair(&p), closest_pair_brute(&p), "n = {n}");
        }
        // All on one point, and a line.
        assert_eq!(closest_pair(&[[1.0; 3]; 4]), (0.0, 0, 1));
        let line: Vec<[f64; 3]> = (0..50).map(|i| [i as f64 * 0.7, 0.0, 0.0]).collect();
        assert_eq!(closest_pair(&line), closest_pair_brute(&line));
        // An outlier far away (the first h is far too small for it): still exact.
        let mut far = lattice(30, 2.0);
        far.push([1e4, 1e4, 1e4]);
        assert_eq!(closest_pair(&far), closest_pair_brute(&far));
        let nan = [[0.0, 0.0, f64::NAN], [1.0, 0.0, 0.0], [1.5, 0.0, 0.0]];
        assert_eq!(closest_pair(&nan).0, closest_pair_brute(&nan).0);
    }

    #[test]
    fn a_finder_kept_across_moving_points_equals_the_brute_force_pass() {
        // A lattice drifting, shrinking and growing: the hint is sometimes too small
        // (doubling), sometimes too large (more pairs scanned): always exact.
        let base = lattice(600, 1.1);
        let mut finder = PairFinder::new();
        for k in 0..40 {
            let s = 1.0 + 0.3 * (k as f64 * 0.4).sin();
            let p: Vec<[f64; 3]> = base
                .iter()
                .enumerate()
                .map(|(i, q)| [q[0] * s + 0.01 * k as f64, q[1] * s + 1e-3 * (i % 7) as f64, q[2] + 0.05 * s])
                .collect();
            assert_eq!(finder.closest(&p), closest_pair_brute(&p), "step {k}");
            assert_eq!(finder.within(&p, 1.2 * s), pairs_within(&p, 1.2 * s), "step {k}");
        }
        // Coincident points, then spread again.
        assert_eq!(finder.closest(&[[2.0; 3], [2.0; 3], [3.0, 2.0, 2.0]]), (0.0, 0, 1));
        assert_eq!(finder.closest(&base), closest_pair_brute(&base));
    }

    proptest! {
        #[test]
        fn closest_pair_and_pairs_within_match_brute_force(
            pts in proptest::collection::vec((-20.0f64..20.0, -20.0f64..20.0, -3.0f64..3.0), 0..120),
            d in 0.1f64..5.0,
        ) {
            let p: Vec<[f64; 3]> = pts.iter().map(|&(x, y, z)| [x, y, z]).collect();
            prop_assert_eq!(closest_pair(&p), closest_pair_brute(&p));
            let mut brute = Vec::new();
            for i in 0..p.len() {
                for j in i + 1..p.len() {
                    if sq(p[i], p[j]).sqrt() < d {
                        brute.push((i, j));
                    }
                }
            }
            prop_assert_eq!(pairs_within(&p, d), brute);
            // A finder that already holds a hint from other points is just as exact.
            let mut finder = PairFinder::new();
            finder.closest(&lattice(50, d));
            prop_assert_eq!(finder.closest(&p), closest_pair_brute(&p));
        }
    }
}
