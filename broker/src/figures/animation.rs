//! `formation-anim.svg`: the whole run as an animated SVG (SMIL `<animate>`, no script), which
//! plays in every browser and in a README `<img>`: the team from above (x–y) and from the side
//! (x–z), each vehicle a dot coloured by layer at its actual position (`agents.csv` `x,y,z`),
//! the triangle cells (core, l, m) of the json's `formation.triangles` as translucent polygons,
//! the path of the team's centre s(t) (`plan.csv`) as a faint line, and every fault flashing
//! red where and when it happens (the json's `faults` and `controller_fault_events`).
//!
//! Frames are the logged times of `agents.csv`, at most [`MAX_FRAMES`] evenly picked; the loop
//! lasts [`LOOP_S`] seconds whatever the run's length. Each panel keeps equal x/y units and
//! one fixed view over the whole run, so the motion along s(t) shows as well as the
//! deformation.

use super::data::Run;
use super::{FigureError, Rendered, Skipped};
use std::collections::BTreeMap;
use std::fmt::Write;

/// Most frames drawn (the file grows linearly with them).
pub const MAX_FRAMES: usize = 240;
/// Length of one loop of the animation (s).
pub const LOOP_S: f64 = 24.0;
/// The file name.
pub const FILE: &str = "formation-anim.svg";

const W: f64 = 1200.0;
const H: f64 = 560.0;
const PANEL_TOP: f64 = 60.0;
const PANEL_H: f64 = 430.0;
const PANEL_W: f64 = 570.0;
const GAP: f64 = 20.0;
const BAR_Y: f64 = 520.0;

/// A fault to flash: when, where (agent id, if it is one), and its label.
struct Flash {
    t: f64,
    agent: Option<u32>,
    label: String,
}

/// One panel's projection: metres → px with equal units, y up.
struct View {
    x0: f64,
    left: f64,
    scale: f64,
    v0: f64,
    bottom: f64,
}

impl View {
    fn fit(left: f64, (x0, x1): (f64, f64), (v0, v1): (f64, f64)) -> Self {
        let pad = 20.0;
        let (w, h) = ((x1 - x0).max(1e-6), (v1 - v0).max(1e-6));
        let scale = ((PANEL_W - 2.0 * pad) / w).min((PANEL_H - 2.0 * pad) / h);
        // Centre the content in the panel.
        let left = left + 0.5 * (PANEL_W - scale * w);
        let bottom = PANEL_TOP + PANEL_H - 0.5 * (PANEL_H - scale * h);
        View { x0, left, scale, v0, bottom }
    }
    fn px(&self, x: f64, v: f64) -> (f64, f64) {
        (self.left + (x - self.x0) * self.scale, self.bottom - (v - self.v0) * self.scale)
    }
}

fn hex(l: u32) -> String {
    let c = crate::recording::scene::layer_colour(l);
    format!("#{:02x}{:02x}{:02x}", (c[0] * 255.0) as u8, (c[1] * 255.0) as u8, (c[2] * 255.0) as u8)
}

fn range(it: impl Iterator<Item = f64>) -> (f64, f64) {
    it.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)))
}

/// Renders the animation if `agents.csv` has `t, agent, x, y, z`.
pub fn render(run: &Run, out: &mut Rendered) -> Result<(), FigureError> {
    let skip = |reason: String| Skipped { figure: "formation-anim".into(), reason };
    let Some(table) = &run.agents else {
        out.skipped.push(skip("agents.csv is absent (a `mlcd plan` run has no per-agent log)".into()));
        return Ok(());
    };
    let file = table.file_name();
    let cols = ["t", "agent", "x", "y", "z"].map(|c| table.col(c).ok_or(c));
    let [Ok(t), Ok(agent), Ok(x), Ok(y), Ok(z)] = cols else {
        let missing = cols.iter().filter_map(|c| c.err()).collect::<Vec<_>>().join("`, `");
        out.skipped.push(skip(format!("{file} has no `{missing}` column")));
        return Ok(());
    };
    // Rows by logged time (to the millisecond), then by agent.
    let mut by_t: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for (r, &tr) in t.iter().enumerate() {
        if tr.is_finite() && tr.abs() < 1e12 {
            by_t.entry((tr * 1000.0).round() as i64).or_default().push(r);
        }
    }
    if by_t.is_empty() {
        out.skipped.push(skip(format!("{file} has no rows")));
        return Ok(());
    }
    let all: Vec<&Vec<usize>> = by_t.values().collect();
    let n = all.len().min(MAX_FRAMES);
    let picks: Vec<usize> =
        if n <= 1 { vec![0] } else { (0..n).map(|i| (i * (all.len() - 1) + (n - 1) / 2) / (n - 1)).collect() };
    let picks: Vec<usize> = {
        let mut p = picks;
        p.dedup();
        p
    };
    let layers = run.info.layers();
    let mut ids: Vec<u32> = all.iter().flat_map(|rows| rows.iter().map(|&r| agent[r] as u32)).collect();
    ids.sort_unstable();
    ids.dedup();
    let slot: BTreeMap<u32, usize> = ids.iter().enumerate().map(|(i, &id)| (id, i)).collect();
    // Positions per frame per agent (the last known one when an agent has no row).
    let mut frames: Vec<Vec<[f64; 3]>> = Vec::with_capacity(picks.len());
    let mut times = Vec::with_capacity(picks.len());
    let mut last = vec![[f64::NAN; 3]; ids.len()];
    for &k in &picks {
        for &r in all[k] {
            if let Some(&i) = slot.get(&(agent[r] as u32)) {
                if x[r].is_finite() && y[r].is_finite() && z[r].is_finite() {
                    last[i] = [x[r], y[r], z[r]];
                }
            }
        }
        times.push(t[all[k][0]]);
        frames.push(last.clone());
    }
    let (t0, t1) = (times[0], *times.last().unwrap_or(&times[0]));
    let span = (t1 - t0).max(1e-9);
    let xr = range(frames.iter().flatten().map(|p| p[0]));
    let yr = range(frames.iter().flatten().map(|p| p[1]));
    let zr = range(frames.iter().flatten().map(|p| p[2]));
    if !(xr.0.is_finite() && yr.0.is_finite() && zr.0.is_finite()) {
        out.skipped.push(skip(format!("{file} has no finite position")));
        return Ok(());
    }
    let top = View::fit(GAP, xr, yr);
    let side = View::fit(2.0 * GAP + PANEL_W, xr, zr);
    let views: [(&View, usize); 2] = [(&top, 1), (&side, 2)];

    let mut s = String::with_capacity(1 << 20);
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" viewBox=\"0 0 {W} {H}\" \
         font-family=\"DejaVu Sans, Verdana, sans-serif\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
    );
    let title = run.info.path.as_ref().map(|_| "the team over the whole run").unwrap_or("the team");
    let _ = writeln!(
        s,
        "<text x=\"{}\" y=\"30\" font-size=\"22\" text-anchor=\"middle\">mlcd: {title}, t = {t0:.0}–{t1:.0} s \
         ({} frames, {LOOP_S:.0} s loop)</text>",
        W / 2.0,
        times.len()
    );
    for (i, name) in [(0, "from above (x–y)"), (1, "from the side (x–z)")] {
        let left = GAP + i as f64 * (PANEL_W + GAP);
        let _ = writeln!(
            s,
            "<rect x=\"{left}\" y=\"{PANEL_TOP}\" width=\"{PANEL_W}\" height=\"{PANEL_H}\" fill=\"#fafafa\" \
             stroke=\"#999\"/><text x=\"{}\" y=\"{}\" font-size=\"16\" text-anchor=\"middle\">{name}</text>",
            left + PANEL_W / 2.0,
            PANEL_TOP - 8.0
        );
    }
    let dur = format!("dur=\"{LOOP_S}s\" repeatCount=\"indefinite\"");
    // The centre's path s(t), static.
    if let Some(plan) = &run.plan {
        if let (Some(pt), Some(sx), Some(sy), Some(sz)) =
            (plan.col("t"), plan.col("s_x"), plan.col("s_y"), plan.col("s_z"))
        {
            let step = (pt.len() / 600).max(1);
            for (v, c) in views {
                let mut d = String::new();
                for i in (0..pt.len()).step_by(step) {
                    let p = [sx[i], sy[i], sz[i]];
                    let (a, b) = v.px(p[0], p[c]);
                    if a.is_finite() && b.is_finite() {
                        let _ = write!(d, "{}{a:.1},{b:.1}", if d.is_empty() { "M" } else { "L" });
                    }
                }
                let _ = writeln!(s, "<path d=\"{d}\" fill=\"none\" stroke=\"#bbb\" stroke-width=\"1\"/>");
            }
        }
    }
    // Cells: one polygon per triangle and view, its points animated.
    for tri in &run.info.triangles {
        let Some(ix) = tri.iter().map(|id| slot.get(id).copied()).collect::<Option<Vec<usize>>>() else { continue };
        for (v, c) in views {
            let mut vals = String::new();
            for fr in &frames {
                if !vals.is_empty() {
                    vals.push(';');
                }
                for (j, &i) in ix.iter().enumerate() {
                    let (a, b) = v.px(fr[i][0], fr[i][c]);
                    let _ = write!(vals, "{}{a:.1},{b:.1}", if j > 0 { " " } else { "" });
                }
            }
            let first = vals.split(';').next().unwrap_or_default().to_string();
            let _ = writeln!(
                s,
                "<polygon points=\"{first}\" fill=\"#6a9ae6\" fill-opacity=\"0.15\" stroke=\"#555\" stroke-width=\"0.8\">\
                 <animate attributeName=\"points\" values=\"{vals}\" {dur}/></polygon>"
            );
        }
    }
    // Vehicles.
    for (i, id) in ids.iter().enumerate() {
        let colour = hex(layers.get(id).copied().unwrap_or(1));
        for (v, c) in views {
            let (mut cx, mut cy) = (String::new(), String::new());
            for fr in &frames {
                let (a, b) = v.px(fr[i][0], fr[i][c]);
                let (a, b) = if a.is_finite() && b.is_finite() { (a, b) } else { (-10.0, -10.0) };
                if !cx.is_empty() {
                    cx.push(';');
                    cy.push(';');
                }
                let _ = write!(cx, "{a:.1}");
                let _ = write!(cy, "{b:.1}");
            }
            let (a0, b0) = (cx.split(';').next().unwrap_or("0"), cy.split(';').next().unwrap_or("0"));
            let _ = writeln!(
                s,
                "<circle cx=\"{a0}\" cy=\"{b0}\" r=\"3\" fill=\"{colour}\"><title>agent {id}</title>\
                 <animate attributeName=\"cx\" values=\"{cx}\" {dur}/><animate attributeName=\"cy\" values=\"{cy}\" {dur}/></circle>"
            );
        }
    }
    // Faults: a red ring at the agent (or a red panel border for a node that is not one)
    // flashing three times from the frame of the fault on, and a mark on the time bar.
    let flashes = flashes(run);
    let frame_of = |tf: f64| times.partition_point(|&x| x < tf).min(times.len() - 1);
    for f in &flashes {
        let k = frame_of(f.t);
        let u = ((times[k] - t0) / span).clamp(0.0, 1.0);
        let w = (0.06f64).min(1.0 - u).max(0.0);
        let key = |a: f64| (u + a * w).clamp(0.0, 1.0);
        let (kt, vals) = if u > 0.0 {
            (
                format!("0;{:.4};{:.4};{:.4};{:.4};{:.4};{:.4};1", u, key(0.2), key(0.4), key(0.6), key(0.8), key(1.0)),
                "0;1;0;1;0;1;0;0",
            )
        } else {
            (
                format!("0;{:.4};{:.4};{:.4};{:.4};{:.4};1", key(0.2), key(0.4), key(0.6), key(0.8), key(1.0)),
                "1;0;1;0;1;0;0",
            )
        };
        let anim = format!(
            "<animate attributeName=\"opacity\" values=\"{vals}\" keyTimes=\"{kt}\" calcMode=\"discrete\" {dur}/>"
        );
        match f.agent.and_then(|a| slot.get(&a)) {
            Some(&i) => {
                for (v, c) in views {
                    let p = frames[k][i];
                    let (a, b) = v.px(p[0], p[c]);
                    let _ = writeln!(
                        s,
                        "<g opacity=\"0\"><circle cx=\"{a:.1}\" cy=\"{b:.1}\" r=\"11\" fill=\"none\" stroke=\"#e00\" stroke-width=\"3\"/>\
                         <text x=\"{:.1}\" y=\"{:.1}\" font-size=\"13\" fill=\"#e00\">{}</text>{anim}</g>",
                        a + 13.0,
                        b - 8.0,
                        xml(&f.label)
                    );
                }
            }
            None => {
                let _ = writeln!(
                    s,
                    "<g opacity=\"0\"><rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#e00\" stroke-width=\"4\"/>\
                     <text x=\"{}\" y=\"{}\" font-size=\"15\" fill=\"#e00\">{}</text>{anim}</g>",
                    GAP / 2.0,
                    PANEL_TOP - 4.0,
                    W - GAP,
                    PANEL_H + 8.0,
                    GAP + 8.0,
                    PANEL_TOP + 20.0,
                    xml(&f.label)
                );
            }
        }
    }
    // The time bar: progress and fault marks.
    let (bx, bw) = (GAP, W - 2.0 * GAP);
    let _ = writeln!(
        s,
        "<rect x=\"{bx}\" y=\"{BAR_Y}\" width=\"{bw}\" height=\"8\" fill=\"#eee\" stroke=\"#999\"/>\
         <rect x=\"{bx}\" y=\"{BAR_Y}\" width=\"0\" height=\"8\" fill=\"#4a7bd0\"><animate attributeName=\"width\" values=\"0;{bw}\" {dur}/></rect>\
         <text x=\"{bx}\" y=\"{}\" font-size=\"13\">t = {t0:.0} s</text><text x=\"{}\" y=\"{}\" font-size=\"13\" text-anchor=\"end\">t = {t1:.0} s</text>",
        BAR_Y + 24.0,
        bx + bw,
        BAR_Y + 24.0
    );
    for f in &flashes {
        let u = ((f.t - t0) / span).clamp(0.0, 1.0);
        let _ = writeln!(
            s,
            "<rect x=\"{:.1}\" y=\"{}\" width=\"2\" height=\"14\" fill=\"#e00\"><title>{} at t = {:.2} s</title></rect>",
            bx + u * bw - 1.0,
            BAR_Y - 3.0,
            xml(&f.label),
            f.t
        );
    }
    // Layer legend.
    let mut lx = W / 2.0 - 120.0;
    let mut seen: Vec<u32> = layers.values().copied().collect();
    seen.sort_unstable();
    seen.dedup();
    for l in seen {
        let _ = write!(
            s,
            "<circle cx=\"{lx}\" cy=\"{}\" r=\"5\" fill=\"{}\"/><text x=\"{}\" y=\"{}\" font-size=\"13\">layer {l}</text>",
            BAR_Y + 20.0,
            hex(l),
            lx + 9.0,
            BAR_Y + 24.0
        );
        lx += 80.0;
    }
    s.push_str("\n</svg>\n");
    let path = run.dir.join(FILE);
    crate::output::write_atomic(&run.dir, FILE, &s).map_err(|e| FigureError::Draw {
        figure: "formation-anim".into(),
        path: path.clone(),
        message: e.source.to_string(),
    })?;
    out.written.push(path);
    Ok(())
}

/// The json's `faults` (target and `injected_at`) and `controller_fault_events` (tick, agent;
/// the first per agent), as [`crate::figures::data::Info`] read them.
fn flashes(run: &Run) -> Vec<Flash> {
    let info = &run.info;
    let mut out: Vec<Flash> =
        info.faults.iter().map(|f| Flash { t: f.at, agent: f.agent, label: f.flash.clone() }).collect();
    let rate = info.rate_hz.unwrap_or(0.0);
    let mut seen = std::collections::BTreeSet::new();
    for &(k, a) in &info.controller_faults {
        if rate > 0.0 && seen.insert(a) {
            out.push(Flash { t: k as f64 / rate, agent: Some(a), label: format!("controller fault {a}") });
        }
    }
    out.sort_by(|a, b| a.t.total_cmp(&b.t));
    out
}

fn xml(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}
