//! `mlcd generate`: a valid, commented scenario for a team of any size (issue 13).
//!
//! Construction (deterministic; no randomness):
//!
//! - **Layer 1**: B boundary leaders on a regular B-gon of radius R in the plane z = 0 (ids
//!   1…B, counter-clockwise), the core at the origin (id B+1). Cell j = (core, j, j+1).
//! - **Layer L+1** (L = 1, 2, …): the points of the cells' triangular lattice with subdivision
//!   2^L that are not on the lattice 2^(L−1). In cell coordinates `p = (i a_l + k a_m)/2^L`
//!   every such point is the midpoint of an edge `p ± e` of the coarser lattice
//!   (e = (1,0), (0,1) or (1,−1) by the parity of (i, k)). Its leaders are agents of layer L
//!   only (the immediately previous layer), all in one closed cell, tried in this order:
//!   1. the edge: `½(p − e) + ½(p + e)`;
//!   2. the other diagonal of the rhombus on that edge: `½(p − f) + ½(p + f)`,
//!      f = (−1,2), (2,−1) or (1,1);
//!   3. along a line: `¾(p + e) + ¼(p − 3e)` or `¾(p − e) + ¼(p + 3e)`.
//!
//!   Among those whose leaders exist, lie in the cell and each lead fewer than K agents so
//!   far, the one whose older leader is newest is taken (first in this order on ties): the
//!   newest layer does most of the leading, so older agents keep capacity. A point with none
//!   is left out. (Leaders from the previous layer only would leave holes at the primary
//!   leaders that grow inward layer by layer.) Layers are added until N agents exist; the last one is filled in
//!   lattice order up to N.
//! - **Spacing**: R is chosen so that the smallest reference distance of the whole team is
//!   `s = 1.25 · 2(δ+ε) / (α_min sin θ)` with θ = 2π/B (α_min = 1 in the file). The cells'
//!   box rule then needs `α ≥ λ_j/sin θ ≤ 0.8 α_min` and every pair's reference distance is
//!   ≥ 1.25·2(δ+ε)/α_min, so α = α_min satisfies every certified pair row
//!   (`safety::pairs`): the file passes `mlcd check --constraints certified` by construction
//!   (tested for N = 7 … 5 000).

use std::collections::HashMap;
use std::fmt::Write as _;

/// The desired trajectory of a generated scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GenTrajectory {
    /// The paper's helix (eq. 32, its default parameters).
    Helix,
    /// A straight line at 0.5 m/s along x.
    Line,
    /// Holding station at the origin.
    Hover,
}

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateSpec {
    /// Number of agents N (≥ B + 1).
    pub agents: usize,
    /// Number of layers P; `None`: as many as needed.
    pub layers: Option<u32>,
    /// Largest number of agents one agent leads, K (≥ 2).
    pub fanout: usize,
    /// Number of boundary leaders B (≥ 3).
    pub boundary: usize,
    /// ε (m).
    pub epsilon: f64,
    /// δ (m).
    pub delta: f64,
    /// The trajectory.
    pub trajectory: GenTrajectory,
}

impl Default for GenerateSpec {
    fn default() -> Self {
        GenerateSpec {
            agents: 67,
            layers: None,
            fanout: 8,
            boundary: 6,
            epsilon: 0.3,
            delta: 0.1,
            trajectory: GenTrajectory::Helix,
        }
    }
}

/// Why a team cannot be generated; names the flag.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct GenerateError(pub String);

/// One generated agent.
#[derive(Debug, Clone, PartialEq)]
pub struct GenAgent {
    /// Id.
    pub id: u32,
    /// Layer (1 = primary).
    pub layer: u32,
    /// True for the core leader.
    pub core: bool,
    /// Reference position (m).
    pub reference: [f64; 3],
    /// Immediate leaders (ids).
    pub leaders: Vec<u32>,
    /// β.
    pub weights: Vec<f64>,
}

/// A generated team and its scenario text.
#[derive(Debug, Clone, PartialEq)]
pub struct Generated {
    /// The agents, in id order.
    pub agents: Vec<GenAgent>,
    /// Number of layers.
    pub layers: u32,
    /// The largest number of agents one agent leads.
    pub max_fanout: usize,
    /// Boundary radius R (m).
    pub radius: f64,
    /// Smallest reference distance (m).
    pub spacing: f64,
    /// The TOML text.
    pub text: String,
}

/// α_min written to the file.
pub const ALPHA_MIN: f64 = 1.0;
/// α_max written to the file.
pub const ALPHA_MAX: f64 = 1.5;
/// The finest lattice: 2^LMAX subdivisions per cell edge.
const LMAX: u32 = 20;

/// Canonical lattice key `(cell, I, K)` in units of 2^−LMAX (the core is `(0, 0, 0)`; a point
/// on the edge core–l is stored in cell l with K = 0).
type Key = (usize, i64, i64);

fn canon(b: usize, cell: usize, i: i64, k: i64) -> Key {
    if i == 0 && k == 0 {
        (0, 0, 0)
    } else if i == 0 {
        ((cell + 1) % b, k, 0)
    } else {
        (cell, i, k)
    }
}

struct Pt {
    layer: u32,
    pos: [f64; 3],
    leaders: Vec<usize>,
    weights: Vec<f64>,
}

/// Generates the team of `spec` (module docs).
pub fn generate(spec: &GenerateSpec) -> Result<Generated, GenerateError> {
    let b = spec.boundary;
    let n = spec.agents;
    if b < 3 {
        return Err(GenerateError(format!("--boundary {b}: need at least 3 boundary leaders")));
    }
    if b > 64 {
        return Err(GenerateError(format!("--boundary {b}: at most 64 boundary leaders")));
    }
    if n < b + 1 {
        return Err(GenerateError(format!(
            "--agents {n}: a team with {b} boundary leaders and a core has at least {} agents",
            b + 1
        )));
    }
    if n > 100_000 {
        return Err(GenerateError(format!("--agents {n}: at most 100 000 agents")));
    }
    if spec.fanout < 2 {
        return Err(GenerateError(format!("--fanout {}: every follower has two leaders, need K ≥ 2", spec.fanout)));
    }
    if !(spec.epsilon.is_finite() && spec.epsilon > 0.0) {
        return Err(GenerateError(format!("--epsilon {}: must be a positive length (m)", spec.epsilon)));
    }
    if !(spec.delta.is_finite() && spec.delta >= 0.0) {
        return Err(GenerateError(format!("--delta {}: must be a non-negative length (m)", spec.delta)));
    }
    if let Some(p) = spec.layers {
        if p == 0 {
            return Err(GenerateError("--layers 0: need at least one layer".into()));
        }
    }
    // Unit-radius geometry first; scaled at the end.
    let theta = 2.0 * std::f64::consts::PI / b as f64;
    let corner = |l: usize| {
        let a = theta * l as f64;
        [a.cos(), a.sin(), 0.0]
    };
    let mut pts: Vec<Pt> = Vec::new();
    let mut index: HashMap<Key, usize> = HashMap::new();
    let mut fan: Vec<usize> = Vec::new();
    for l in 0..b {
        index.insert((l, 1 << LMAX, 0), pts.len());
        pts.push(Pt { layer: 1, pos: corner(l), leaders: vec![], weights: vec![] });
        fan.push(0);
    }
    index.insert((0, 0, 0), pts.len());
    pts.push(Pt { layer: 1, pos: [0.0; 3], leaders: vec![], weights: vec![] });
    fan.push(0);

    let max_layers = spec.layers.unwrap_or(LMAX);
    let mut layer = 1u32;
    while pts.len() < n {
        if layer >= max_layers {
            return Err(GenerateError(match spec.layers {
                Some(p) => format!(
                    "--layers {p}: {} agents fit in {p} layers with fan-out ≤ {}, {n} asked; allow more layers",
                    pts.len(),
                    spec.fanout
                ),
                None => format!("--agents {n}: the lattice ran out of layers at {} agents", pts.len()),
            }));
        }
        let lv = layer; // the new points are on lattice 2^lv
        let m: i64 = 1 << lv;
        let unit = 1i64 << (LMAX - lv);
        let before = pts.len();
        'cells: for cell in 0..b {
            for i in 0..=m {
                for k in 0..=(m - i) {
                    if pts.len() >= n {
                        break 'cells;
                    }
                    if i % 2 == 0 && k % 2 == 0 {
                        continue;
                    }
                    let key = canon(b, cell, i * unit, k * unit);
                    if index.contains_key(&key) {
                        continue;
                    }
                    let (e, f): ((i64, i64), (i64, i64)) = match (i % 2, k % 2) {
                        (1, 0) => ((1, 0), (-1, 2)),
                        (0, 1) => ((0, 1), (2, -1)),
                        _ => ((1, -1), (1, 1)),
                    };
                    let reps: [[((i64, i64), f64); 2]; 4] = [
                        [((i - e.0, k - e.1), 0.5), ((i + e.0, k + e.1), 0.5)],
                        [((i - f.0, k - f.1), 0.5), ((i + f.0, k + f.1), 0.5)],
                        [((i + e.0, k + e.1), 0.75), ((i - 3 * e.0, k - 3 * e.1), 0.25)],
                        [((i - e.0, k - e.1), 0.75), ((i + 3 * e.0, k + 3 * e.1), 0.25)],
                    ];
                    // Valid representations; the one whose older leader is newest wins (the
                    // newest layer does most of the leading, so old agents keep capacity).
                    let mut pick: Option<([usize; 2], [f64; 2], u32)> = None;
                    'reps: for rep in &reps {
                        let mut ids = [0usize; 2];
                        for (slot, &((x, y), _)) in ids.iter_mut().zip(rep.iter()) {
                            if x < 0 || y < 0 || x + y > m {
                                continue 'reps;
                            }
                            let Some(&q) = index.get(&canon(b, cell, x * unit, y * unit)) else { continue 'reps };
                            if pts[q].layer > layer || fan[q] >= spec.fanout {
                                continue 'reps;
                            }
                            *slot = q;
                        }
                        let age = pts[ids[0]].layer.min(pts[ids[1]].layer);
                        if pick.is_none_or(|(_, _, a)| age > a) {
                            pick = Some((ids, [rep[0].1, rep[1].1], age));
                        }
                    }
                    let pick = pick.map(|(ids, w, _)| (ids, w));
                    let Some((ids, w)) = pick else { continue };
                    let (a, c) = (corner(cell), corner((cell + 1) % b));
                    let (u, v) = (i as f64 / m as f64, k as f64 / m as f64);
                    let pos = [u * a[0] + v * c[0], u * a[1] + v * c[1], 0.0];
                    for &q in &ids {
                        fan[q] += 1;
                    }
                    index.insert(key, pts.len());
                    pts.push(Pt { layer: layer + 1, pos, leaders: ids.to_vec(), weights: w.to_vec() });
                    fan.push(0);
                }
            }
        }
        if pts.len() == before {
            return Err(GenerateError(format!(
                "--fanout {}: layer {} gets no agent (every candidate's leaders already lead K agents); \
                 {} agents of {n} placed; raise --fanout",
                spec.fanout,
                layer + 1,
                before
            )));
        }
        layer += 1;
    }
    if let Some(p) = spec.layers {
        if layer < p {
            return Err(GenerateError(format!(
                "--layers {p}: {n} agents fill {layer} layers with fan-out ≤ {}; ask for more agents or fewer layers",
                spec.fanout
            )));
        }
    }

    // Scale: the smallest reference distance becomes s.
    let r = 2.0 * (spec.delta + spec.epsilon);
    let s = 1.25 * r / (ALPHA_MIN * theta.sin().abs().min(1.0));
    let dmin = min_distance(&pts);
    let scale = s / dmin;
    for p in &mut pts {
        for c in &mut p.pos {
            *c *= scale;
        }
    }
    // Ids: boundary 1…B, core B+1, then creation order (layer by layer).
    let agents: Vec<GenAgent> = pts
        .iter()
        .enumerate()
        .map(|(q, p)| GenAgent {
            id: q as u32 + 1,
            layer: p.layer,
            core: q == b,
            reference: p.pos,
            leaders: p.leaders.iter().map(|&x| x as u32 + 1).collect(),
            weights: p.weights.clone(),
        })
        .collect();
    let max_fanout = fan.iter().copied().max().unwrap_or(0);
    let mut g = Generated { agents, layers: layer, max_fanout, radius: scale, spacing: s, text: String::new() };
    g.text = render(spec, &g);
    Ok(g)
}

/// Smallest pairwise distance, on a uniform grid of cell size d₀ (the lattice's first-layer
/// spacing bounds it from above), so it stays O(N).
fn min_distance(pts: &[Pt]) -> f64 {
    // Every point has a neighbour within its lattice spacing; the finest spacing is ≤ the
    // nearest-neighbour distance of the last point, which bounds the grid cell from above.
    let mut best = f64::INFINITY;
    let last = &pts[pts.len() - 1].pos;
    for p in &pts[..pts.len() - 1] {
        best = best.min(crate::formation::dist(p.pos, *last));
    }
    let h = best.max(1e-12);
    let key = |p: &[f64; 3]| ((p[0] / h).floor() as i64, (p[1] / h).floor() as i64);
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (q, p) in pts.iter().enumerate() {
        grid.entry(key(&p.pos)).or_default().push(q);
    }
    for (q, p) in pts.iter().enumerate() {
        let (gx, gy) = key(&p.pos);
        for dx in -1..=1 {
            for dy in -1..=1 {
                if let Some(v) = grid.get(&(gx + dx, gy + dy)) {
                    for &o in v {
                        if o > q {
                            best = best.min(crate::formation::dist(p.pos, pts[o].pos));
                        }
                    }
                }
            }
        }
    }
    best
}

fn render(spec: &GenerateSpec, g: &Generated) -> String {
    let b = spec.boundary;
    let n = g.agents.len();
    let r = 2.0 * (spec.delta + spec.epsilon);
    let a_max = ALPHA_MAX * g.radius + r + 1.0;
    let mut per_layer = vec![0usize; g.layers as usize];
    for a in &g.agents {
        per_layer[a.layer as usize - 1] += 1;
    }
    let traj = match spec.trajectory {
        GenTrajectory::Helix => "helix",
        GenTrajectory::Line => "line",
        GenTrajectory::Hover => "hover",
    };
    let mut o = String::new();
    let _ = writeln!(o, "# gen{n}: generated by `mlcd generate --agents {n} --fanout {} --boundary {b} --epsilon {} --delta {} --trajectory {traj}`{}.", spec.fanout, spec.epsilon, spec.delta, spec.layers.map(|p| format!(" --layers {p}")).unwrap_or_default());
    let _ = writeln!(o, "# Do not edit by hand: regenerate (the output is deterministic for the same arguments).");
    let _ = writeln!(o, "#");
    let _ = writeln!(
        o,
        "# N = {n} agents in p = {} layers ({}), fan-out ≤ {} (largest: {}).",
        g.layers,
        per_layer.iter().enumerate().map(|(i, c)| format!("layer {}: {c}", i + 1)).collect::<Vec<_>>().join(", "),
        spec.fanout,
        g.max_fanout
    );
    let _ = writeln!(
        o,
        "# Layer 1: {b} boundary leaders (ids 1–{b}) on a regular {b}-gon of radius R = {:.4} m in z = 0,",
        g.radius
    );
    let _ = writeln!(o, "#   core {} at the origin; cell j = (core, j, j+1).", b + 1);
    let _ = writeln!(o, "# Layer L+1: the points of each cell's triangular lattice with 2^L subdivisions that are not");
    let _ = writeln!(
        o,
        "#   on the 2^(L−1) lattice. Each is a convex combination of two agents of earlier layers in the same"
    );
    let _ = writeln!(o, "#   cell: the ends of its coarse edge (½, ½), else the other diagonal of the rhombus on that");
    let _ = writeln!(
        o,
        "#   edge (½, ½), or the other diagonal of the rhombus on it, or two agents along its line (¾, ¼),"
    );
    let _ =
        writeln!(o, "#   newest leaders preferred; points whose possible leaders already lead K agents are left out.");
    let _ =
        writeln!(o, "# Spacing: the smallest reference distance is s = 1.25·2(δ+ε)/(α_min sin θ) = {:.4} m", g.spacing);
    let _ =
        writeln!(o, "#   (θ = 360°/{b}, α_min = {ALPHA_MIN}), so each cell's box rule α ≥ λ_j/sin θ stays below α_min");
    let _ =
        writeln!(o, "#   and every pair is ≥ 2(δ+ε) apart at α = α_min: `mlcd check --constraints certified` passes.");
    let _ = writeln!(o);
    let _ = writeln!(o, "[scenario]\nname = \"gen{n}\"\ndescription = \"Generated team of {n} agents in {} layers (mlcd generate)\"\nduration = 60.0\n", g.layers);
    let _ = writeln!(o, "[trajectory]");
    match spec.trajectory {
        GenTrajectory::Helix => {
            let _ =
                writeln!(o, "kind = \"helix\"\nomega = 0.01\namplitude = [0.4, 0.4, 0.6]\noffset = [0.0, 0.0, 0.0]\n");
        }
        GenTrajectory::Line => {
            let _ = writeln!(o, "kind = \"line\"\nstart = [0.0, 0.0, 0.0]\nvelocity = [0.5, 0.0, 0.0]\n");
        }
        GenTrajectory::Hover => {
            let _ = writeln!(o, "kind = \"hover\"\nposition = [0.0, 0.0, 0.0]\n");
        }
    }
    let _ = writeln!(o, "[safety]\n# δ, ε as asked; α ∈ [{ALPHA_MIN}, {ALPHA_MAX}]; a_max = α_max·R + 2(δ+ε) + 1 m contains every leader.");
    let _ = writeln!(
        o,
        "delta = {}\nepsilon = {}\na_max = {a_max:.6}\nalpha_min = {ALPHA_MIN}\nalpha_max = {ALPHA_MAX}\n",
        spec.delta, spec.epsilon
    );
    let _ = writeln!(
        o,
        "[planner]\n# The self-consistent objective: α constant, the team a rigid scaled copy of its reference."
    );
    let _ = writeln!(o, "rate_hz = 10.0\nzeta = 0.001\nobjective = \"centroid\"\nconstraints = \"certified\"\nsmoothing_bandwidth = 1.0\n");
    let _ = writeln!(o, "[vehicle]\nstep = 0.01\nstart = \"flat\"\n\n[runtime]\nlog_hz = 0.5");
    for a in &g.agents {
        let _ = writeln!(o, "\n[[agents]]\nid = {}\nlayer = {}", a.id, a.layer);
        if a.core {
            let _ = writeln!(o, "core = true");
        }
        if a.layer == 1 {
            let p = a.reference;
            let _ = writeln!(o, "reference = [{:?}, {:?}, {:?}]", p[0], p[1], p[2]);
        } else {
            let l: Vec<String> = a.leaders.iter().map(|x| x.to_string()).collect();
            let w: Vec<String> = a.weights.iter().map(|x| format!("{x:?}")).collect();
            let _ = writeln!(o, "leaders = [{}]\nweights = [{}]", l.join(", "), w.join(", "));
        }
    }
    o
}
