//! Neighbour search on a uniform grid: the closest pair of a team and every pair closer than
//! a distance, in O(N) expected time instead of the O(N²) all-pairs pass.
//!
//! Points are bucketed into cubes of side `h` by `⌊p / h⌋`. Two points closer than `h` lie in
//! the same or in adjacent cubes (their cube indices differ by at most one per axis), so
//! scanning the 27 neighbouring cubes of every point finds **every** pair at distance `< h`.
//! [`closest_pair`] starts from `h` ≈ the mean spacing of the team and doubles `h` until the
//! best pair found is closer than `h` (by a margin of 1e-9 h, for the rounding of `p / h`) —
//! then no unseen pair can be closer, and the answer is exact.
//!
//! Results are bit-identical to the brute-force pass: the squared distance of a pair is
//! computed as `Σ_c (a_c − b_c)²` with `a` the lower index, exactly as the all-pairs loop does,
//! and ties are broken by the lexicographically smallest `(i, j)`, which is the pair the
//! all-pairs loop (strict `<`, `i` then `j` ascending) keeps.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

type Cell = (i64, i64, i64);

/// A multiplicative hash for cube indices: the grid is rebuilt every tick, and SipHash (the
/// std default, built against adversarial keys) cost more than the distance pass itself.
#[derive(Default)]
struct CellHasher(u64);

impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }
    fn write_i64(&mut self, v: i64) {
        self.write_u64(v as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(21) ^ v).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

type Grid = HashMap<Cell, Vec<usize>, BuildHasherDefault<CellHasher>>;

fn cell_of(p: [f64; 3], h: f64) -> Cell {
    ((p[0] / h).floor() as i64, (p[1] / h).floor() as i64, (p[2] / h).floor() as i64)
}

fn sq(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// The grid of `points` with cube side `h`: cube → indices, ascending.
fn buckets(points: &[[f64; 3]], h: f64) -> Grid {
    let mut grid = Grid::with_capacity_and_hasher(points.len(), Default::default());
    for (i, &p) in points.iter().enumerate() {
        grid.entry(cell_of(p, h)).or_default().push(i);
    }
    grid
}

/// Calls `visit(i, j, |p_i − p_j|²)` once for every pair `i < j` in the same or adjacent
/// cubes of side `h` (a superset of the pairs closer than `h`).
fn for_near_pairs(points: &[[f64; 3]], h: f64, mut visit: impl FnMut(usize, usize, f64)) {
    let grid = buckets(points, h);
    for (i, &p) in points.iter().enumerate() {
        let (cx, cy, cz) = cell_of(p, h);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(list) = grid.get(&(cx + dx, cy + dy, cz + dz)) else { continue };
                    for &j in list.iter().filter(|&&j| j > i) {
                        visit(i, j, sq(p, points[j]));
                    }
                }
            }
        }
    }
}

/// The closest pair `(distance, i, j)` with `i < j`, exactly as the all-pairs pass finds it
/// (module docs). `(∞, 0, 0)` for fewer than two points.
pub fn closest_pair(points: &[[f64; 3]]) -> (f64, usize, usize) {
    let n = points.len();
    if n < 2 {
        return (f64::INFINITY, 0, 0);
    }
    if points.iter().any(|p| p.iter().any(|c| !c.is_finite())) {
        return closest_pair_brute(points); // a grid of non-finite coordinates is meaningless
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for c in 0..3 {
            lo[c] = lo[c].min(p[c]);
            hi[c] = hi[c].max(p[c]);
        }
    }
    let diag = sq(lo, hi).sqrt();
    if diag == 0.0 {
        return (0.0, 0, 1);
    }
    // Start near the mean spacing of points spread over the box's largest face or volume.
    let ext: Vec<f64> = (0..3).map(|c| hi[c] - lo[c]).filter(|e| *e > diag * 1e-9).collect();
    let vol: f64 = ext.iter().product();
    let mut h = (vol / n as f64).powf(1.0 / ext.len().max(1) as f64).max(diag * 1e-6);
    loop {
        let mut best: Option<(f64, usize, usize)> = None;
        for_near_pairs(points, h, |i, j, d| {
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
            Some((d, i, j)) if d.sqrt() < h * (1.0 - 1e-9) => return (d.sqrt(), i, j),
            _ if h > diag => {
                // Every pair shares or neighbours a cube once h exceeds the diagonal.
                let (d, i, j) = best.unwrap_or((f64::INFINITY, 0, 0));
                return (d.sqrt(), i, j);
            }
            _ => h *= 2.0,
        }
    }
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
    if !(d > 0.0 && d.is_finite()) || points.iter().any(|p| p.iter().any(|c| !c.is_finite())) {
        let mut out = Vec::new();
        for i in 0..points.len() {
            for j in i + 1..points.len() {
                if sq(points[i], points[j]).sqrt() < d {
                    out.push((i, j));
                }
            }
        }
        return out;
    }
    let mut out = Vec::new();
    // Cubes a little larger than d, so that no pair within rounding of d is two cubes apart.
    for_near_pairs(points, d * (1.0 + 1e-9), |i, j, s| {
        if s.sqrt() < d {
            out.push((i, j));
        }
    });
    out.sort_unstable();
    out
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
        }
    }
}
