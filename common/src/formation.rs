//! The formation: layers, β composition into barycentric weights on the primary leaders,
//! the triangle cells, Δ and the nominal position `p(t) = Δα(t) + s(t)`.
//!
//! Notation follows the paper and `docs/math.md`. Layer sets are cumulative
//! (`W_{k+1} = W_k ∪ {agents new in layer k+1}`), so an agent of layer k is a convex
//! combination (weights β ≥ 0 summing to 1, paper eqs. 2–3) of agents of layers < k.
//! Composing the rows gives every agent barycentric weights `w_i` on W1, and since every row
//! sums to 1, `s(t)` passes through unchanged:
//!
//! ```text
//! p_i(t) = Σ_l w_il (α_l(t) a_l0 + s(t)) = Σ_l w_il α_l a_l0 + s(t)
//! p(t)   = (1/N_p) Σ_i p_i(t) = Δ α(t) + s(t),   Δ[:, l] = a_l0 · (1/N_p) Σ_i w_il   (eqs. 6, 12–17)
//! ```
//!
//! Triangle cell j is (core, boundary l, boundary l+1) with the boundary leaders taken in
//! file order, cyclically. An agent belongs to cell j when its barycentric weights are
//! supported on that cell's three leaders.

use crate::jet::{Jet1, Jet3};
use crate::scenario::{AgentSpec, Scenario, ScenarioError};
use std::collections::BTreeMap;

/// One agent's β row, by dense agent index.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Dense indices of the immediate leaders, in file order.
    pub leaders: Vec<usize>,
    /// β, one per leader.
    pub weights: Vec<f64>,
}

/// Triangle cell j = (core, boundary l, boundary m).
#[derive(Debug, Clone, PartialEq)]
pub struct Triangle {
    /// α index of the first boundary leader.
    pub l: usize,
    /// α index of the second boundary leader.
    pub m: usize,
    /// Dense indices of every agent in the cell (vertices included).
    pub members: Vec<usize>,
    /// `p_min,j`: smallest reference distance between two agents of the cell (m).
    pub p_min: f64,
    /// The pair of agent ids at `p_min`.
    pub p_min_pair: (u32, u32),
    /// θ_j: the angle at the core between a_l0 and a_m0 (rad).
    pub theta: f64,
    /// κ_j = cot(θ_j/2). For θ_j ≤ 90° this is ‖C diag(−1,1) C⁺‖; in general that norm is
    /// max(κ_j, 1/κ_j) (`safety::weyl_constant`).
    pub kappa: f64,
}

/// A validated formation in dense indices. Agents are ordered by layer, then by id, so every
/// agent comes after its leaders.
#[derive(Debug, Clone)]
pub struct Formation {
    /// Agent ids in dense order.
    pub ids: Vec<u32>,
    /// Id → dense index.
    pub index: BTreeMap<u32, usize>,
    /// Layer of each agent (1 = primary).
    pub layer: Vec<u32>,
    /// Number of layers p.
    pub n_layers: u32,
    /// Dense indices of the primary leaders in α order: boundary leaders in file order, then
    /// the core (α index `n_pl − 1`).
    pub primary: Vec<usize>,
    /// α index of each agent if it is a primary leader.
    pub alpha_index: Vec<Option<usize>>,
    /// Reference positions a_i0 (m).
    pub reference: Vec<[f64; 3]>,
    /// β rows (empty for primary leaders).
    pub rows: Vec<Row>,
    /// Composed barycentric weights on W1, one row of `n_pl` per agent.
    pub bary: Vec<Vec<f64>>,
    /// Δ as columns: `delta[l]` is the 3-vector multiplying α_l (eqs. 12–14).
    pub delta: Vec<[f64; 3]>,
    /// The triangle cells.
    pub triangles: Vec<Triangle>,
    /// Which cells each agent belongs to.
    pub cells_of: Vec<Vec<usize>>,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
/// Euclidean norm.
pub fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
/// Distance between two points.
pub fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm(sub(a, b))
}

impl Formation {
    /// Builds the formation of a scenario that passed [`Scenario::validate`], checking the
    /// geometry: degenerate triangles, agents outside every cell, references that disagree
    /// with their β row, coincident agents.
    ///
    /// In order: the dense order and the primary leaders ([`Formation::primary_leaders`]),
    /// the triangle cells ([`Formation::triangle_cells`]), the followers' composed weights
    /// `w_i = Σ_j β_ij w_j` and references ([`Formation::compose_followers`]), each agent's
    /// cells ([`Formation::assign_cells`]), each cell's `p_min,j`
    /// ([`Formation::cell_p_min`]) and Δ ([`Formation::delta_columns`], eqs. 12–14).
    pub fn new(sc: &Scenario) -> Result<Self, ScenarioError> {
        let mut specs: Vec<&AgentSpec> = sc.agents.iter().collect();
        specs.sort_by_key(|a| (a.layer, a.id));
        let mut f = Self::primary_leaders(sc, &specs)?;
        f.triangles = f.triangle_cells(sc)?;
        f.compose_followers(sc, &specs)?;
        f.assign_cells(sc)?;
        f.cell_p_min(sc)?;
        f.delta = f.delta_columns();
        Ok(f)
    }

    /// The dense order (layer, then id) and the primary leaders in α order — boundary in file
    /// order, core last — with their references and unit barycentric rows; followers, cells
    /// and Δ are left empty for the later steps.
    fn primary_leaders(sc: &Scenario, specs: &[&AgentSpec]) -> Result<Self, ScenarioError> {
        let ids: Vec<u32> = specs.iter().map(|a| a.id).collect();
        let index: BTreeMap<u32, usize> = ids.iter().enumerate().map(|(i, &id)| (id, i)).collect();
        let n = ids.len();
        let layer: Vec<u32> = specs.iter().map(|a| a.layer).collect();
        let n_layers = layer.iter().copied().max().unwrap_or(1);

        let mut primary: Vec<usize> =
            sc.agents.iter().filter(|a| a.layer == 1 && !a.core).map(|a| index[&a.id]).collect();
        let boundary = primary.len();
        if boundary < 2 {
            return Err(sc.invalid(format!("need at least 2 boundary leaders (layer 1, not core), found {boundary}")));
        }
        let core_id = sc.agents.iter().find(|a| a.core).map(|a| a.id).ok_or_else(|| sc.invalid("no core leader"))?;
        primary.push(index[&core_id]);
        let n_pl = primary.len();
        let mut alpha_index = vec![None; n];
        for (l, &i) in primary.iter().enumerate() {
            alpha_index[i] = Some(l);
        }

        let mut reference = vec![[0.0; 3]; n];
        let mut bary = vec![vec![0.0; n_pl]; n];
        for (i, a) in specs.iter().enumerate() {
            if let Some(l) = alpha_index[i] {
                let r = a.reference.unwrap_or([0.0; 3]);
                if a.core && norm(r) != 0.0 {
                    return Err(sc.invalid(format!(
                        "agent {}: the core leader's reference must be [0, 0, 0] (paper: a_npl = 0), got {r:?}",
                        a.id
                    )));
                }
                reference[i] = r;
                bary[i][l] = 1.0;
            }
        }
        Ok(Self {
            ids,
            index,
            layer,
            n_layers,
            primary,
            alpha_index,
            reference,
            rows: vec![Row { leaders: vec![], weights: vec![] }; n],
            bary,
            delta: Vec::new(),
            triangles: Vec::new(),
            cells_of: vec![Vec::new(); n],
        })
    }

    /// Triangle cells (core, l, l+1), cyclic over the boundary leaders (two boundary leaders
    /// make one triangle), with θ_j and κ_j = cot(θ_j/2); errors on a degenerate (collinear)
    /// or folded triangle.
    fn triangle_cells(&self, sc: &Scenario) -> Result<Vec<Triangle>, ScenarioError> {
        let boundary = self.n_pl() - 1;
        let core_id = self.ids[self.primary[boundary]];
        let mut triangles = Vec::with_capacity(boundary);
        let mut normal0 = None;
        for l in 0..boundary {
            let m = (l + 1) % boundary;
            if boundary == 2 && l == 1 {
                break; // two boundary leaders make one triangle
            }
            let (al, am) = (self.reference[self.primary[l]], self.reference[self.primary[m]]);
            let nrm = cross(al, am);
            let (id_l, id_m) = (self.ids[self.primary[l]], self.ids[self.primary[m]]);
            if norm(nrm) <= 1e-9 * (norm(al) * norm(am)).max(1e-300) {
                return Err(sc.invalid(format!(
                    "triangle {} (core {core_id}, leaders {id_l}, {id_m}) is degenerate: the three reference positions are collinear",
                    l + 1
                )));
            }
            match normal0 {
                None => normal0 = Some(nrm),
                Some(n0) if dot(n0, nrm) <= 0.0 => {
                    return Err(sc.invalid(format!(
                        "triangle {} (core {core_id}, leaders {id_l}, {id_m}) is folded over the first one: list the boundary \
                         leaders in order around the core",
                        l + 1
                    )));
                }
                _ => {}
            }
            let theta = (dot(al, am) / (norm(al) * norm(am))).clamp(-1.0, 1.0).acos();
            let kappa = 1.0 / (theta / 2.0).tan();
            triangles.push(Triangle { l, m, members: vec![], p_min: f64::INFINITY, p_min_pair: (0, 0), theta, kappa });
        }
        Ok(triangles)
    }

    /// Every follower in dense order (so after its leaders): its β row, its composed weights
    /// on W1 `w_i = Σ_j β_ij w_j` (paper eqs. 2–3) and its reference `a_i0 = Σ_j β_ij a_j0`;
    /// a reference given in the file must agree with it.
    fn compose_followers(&mut self, sc: &Scenario, specs: &[&AgentSpec]) -> Result<(), ScenarioError> {
        let n_pl = self.n_pl();
        for (i, a) in specs.iter().enumerate() {
            if self.alpha_index[i].is_some() {
                continue;
            }
            let leaders: Vec<usize> = a.leaders.iter().map(|l| self.index[l]).collect();
            let mut r = [0.0; 3];
            let mut w = vec![0.0; n_pl];
            for (&j, &b) in leaders.iter().zip(&a.weights) {
                for c in 0..3 {
                    r[c] += b * self.reference[j][c];
                }
                for (wl, bl) in w.iter_mut().zip(&self.bary[j]) {
                    *wl += b * bl;
                }
            }
            if let Some(given) = a.reference {
                let off = dist(given, r);
                if off > 1e-6 * (1.0 + norm(r)) {
                    return Err(sc.invalid(format!(
                        "agent {}: reference {given:?} is not the β-combination of its leaders' references \
                         ({:.6}, {:.6}, {:.6}); it is {off:.3e} m away, so the agent would sit outside its cell",
                        a.id, r[0], r[1], r[2]
                    )));
                }
            }
            self.reference[i] = r;
            self.bary[i] = w;
            self.rows[i] = Row { leaders, weights: a.weights.clone() };
        }
        Ok(())
    }

    /// An agent belongs to cell j when its weights are supported on the cell's three
    /// leaders; an agent in no cell is an error naming the leaders it depends on.
    fn assign_cells(&mut self, sc: &Scenario) -> Result<(), ScenarioError> {
        let core = self.n_pl() - 1;
        for i in 0..self.len() {
            for (j, t) in self.triangles.iter_mut().enumerate() {
                let inside = self.bary[i]
                    .iter()
                    .enumerate()
                    .all(|(q, &w)| q == t.l || q == t.m || q == core || w.abs() <= 1e-12);
                if inside {
                    t.members.push(i);
                    self.cells_of[i].push(j);
                }
            }
            if self.cells_of[i].is_empty() {
                let support: Vec<String> = self.bary[i]
                    .iter()
                    .enumerate()
                    .filter(|(_, w)| w.abs() > 1e-12)
                    .map(|(q, _)| self.ids[self.primary[q]].to_string())
                    .collect();
                return Err(sc.invalid(format!(
                    "agent {} is outside every triangle cell: it depends on primary leaders {} which do not form one \
                     cell (core, l, l+1)",
                    self.ids[i],
                    support.join(", ")
                )));
            }
        }
        Ok(())
    }

    /// `p_min,j`: the smallest reference distance between two agents of cell j and the pair
    /// at it; two agents at one reference position are an error.
    fn cell_p_min(&mut self, sc: &Scenario) -> Result<(), ScenarioError> {
        for (j, t) in self.triangles.iter_mut().enumerate() {
            for (x, &a) in t.members.iter().enumerate() {
                for &b in &t.members[x + 1..] {
                    let d = dist(self.reference[a], self.reference[b]);
                    if d < t.p_min {
                        t.p_min = d;
                        t.p_min_pair = (self.ids[a], self.ids[b]);
                    }
                }
            }
            if t.p_min <= 1e-9 {
                return Err(sc.invalid(format!(
                    "agents {} and {} share a reference position in triangle {}: they would collide",
                    t.p_min_pair.0,
                    t.p_min_pair.1,
                    j + 1
                )));
            }
        }
        Ok(())
    }

    /// Δ (eqs. 12–14): `Δ[:, l] = a_l0 · (1/N_p) Σ_i w_il`, N_p = |W_p| = every agent (the
    /// layer sets are cumulative).
    fn delta_columns(&self) -> Vec<[f64; 3]> {
        let np = self.len() as f64;
        let mut delta = vec![[0.0; 3]; self.n_pl()];
        for (l, col) in delta.iter_mut().enumerate() {
            let mean: f64 = self.bary.iter().map(|w| w[l]).sum::<f64>() / np;
            let a = self.reference[self.primary[l]];
            *col = [a[0] * mean, a[1] * mean, a[2] * mean];
        }
        delta
    }

    /// Number of agents N.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// True when there are no agents (never, for a validated scenario).
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Number of primary leaders n_pl.
    pub fn n_pl(&self) -> usize {
        self.primary.len()
    }

    /// Largest boundary-leader reference distance `a_0 = max_l ‖a_l0‖` (the conservative
    /// reading of Assumption 1).
    pub fn a0(&self) -> f64 {
        self.primary[..self.n_pl() - 1].iter().map(|&i| norm(self.reference[i])).fold(0.0, f64::max)
    }

    /// Nominal position `p = Δα + s` (eqs. 15–17).
    pub fn nominal(&self, alpha: &[f64], s: [f64; 3]) -> [f64; 3] {
        let mut p = s;
        for (col, a) in self.delta.iter().zip(alpha) {
            for c in 0..3 {
                p[c] += col[c] * a;
            }
        }
        p
    }

    /// The desired jet of agent `i` from its inputs: `α_l a_l0 + s` for a primary leader
    /// (eq. 4), `Σ_j β_ij p_j` over its leaders for the others (eq. 2).
    ///
    /// `leader_jet(j)` returns the jet of dense agent j. The distributed agents call this same
    /// function with what they received, so the reference simulation and the swarm perform
    /// identical floating-point operations.
    pub fn agent_jet<'a>(&self, i: usize, alpha: &[Jet1], s: &Jet3, leader_jet: impl Fn(usize) -> &'a Jet3) -> Jet3 {
        match self.alpha_index[i] {
            Some(l) => Jet3::leader(&alpha[l], self.reference[i], s),
            None => {
                compose(self.rows[i].weights.iter().copied().zip(self.rows[i].leaders.iter().map(|&j| leader_jet(j))))
            }
        }
    }

    /// Every agent's desired jet, in dense order, into `out` (length N).
    pub fn desired_jets(&self, alpha: &[Jet1], s: &Jet3, out: &mut [Jet3]) {
        for i in 0..self.len() {
            let (done, rest) = out.split_at_mut(i);
            rest[0] = self.agent_jet(i, alpha, s, |j| &done[j]);
        }
    }
}

/// `Σ_j β_j p_j` over jets, accumulated in the given order (paper eq. 2).
pub fn compose<'a>(terms: impl Iterator<Item = (f64, &'a Jet3)>) -> Jet3 {
    let mut out = Jet3::default();
    for (w, j) in terms {
        out.add_scaled(w, j);
    }
    out
}
