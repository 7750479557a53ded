//! `formation`: the desired team at six times over the run, projected on the x–y plane
//! (after the paper's "configurations of the MQS at various times").
//!
//! Positions are the desired ones of `agents.csv` (`des_x`, `des_y`, `des_z`); the triangle
//! cells (core, l, m) of the json's `formation.triangles` are drawn as edges; the layers are
//! told apart by marker and colour. Every panel has the same scale and equal x/y units, so the
//! deformation (α) shows as a change of size and shape, centred on each snapshot.

use super::data::{Run, Table};
use super::draw::{self, DrawResult, Figure};
use super::{FigureError, MissingData, Rendered, Skipped};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::collections::{BTreeMap, BTreeSet};

/// Number of snapshots.
const SNAPSHOTS: usize = 6;
/// Panel geometry (px): caption, label areas, margin; used to make x and y units equal.
const CAPTION_H: u32 = 34;
const X_LABEL_H: u32 = 44;
const Y_LABEL_W: u32 = 70;
const MARGIN: u32 = 12;
const LEGEND_H: u32 = 56;

struct Snapshot {
    t: f64,
    /// (id, layer, [x, y, z]).
    agents: Vec<(u32, u32, [f64; 3])>,
}

struct FormationFigure<'a> {
    run: &'a Run,
    snaps: Vec<Snapshot>,
    layers: BTreeSet<u32>,
}

/// Renders `formation` if `agents.csv` has `t`, `agent`, `des_x`, `des_y`.
pub fn render(run: &Run, out: &mut Rendered) -> Result<(), FigureError> {
    let skip = |reason: String| Skipped { figure: "formation".into(), reason };
    let Some(table) = &run.agents else {
        out.skipped.push(skip("agents.csv is absent (a `mlcd plan` run has no per-agent log)".into()));
        return Ok(());
    };
    match snapshots(run, table) {
        Ok(snaps) => {
            let layers = snaps.iter().flat_map(|s| s.agents.iter().map(|a| a.1)).collect();
            draw::write(&run.dir, "formation", &FormationFigure { run, snaps, layers }, out)
        }
        Err(reason) => {
            out.skipped.push(skip(reason.0));
            Ok(())
        }
    }
}

fn snapshots(run: &Run, table: &Table) -> Result<Vec<Snapshot>, MissingData> {
    let file = table.file_name();
    let need = |c: &str| table.col(c).ok_or_else(|| format!("{file} has no `{c}` column"));
    let (t, agent, dx, dy) = (need("t")?, need("agent")?, need("des_x")?, need("des_y")?);
    let dz = table.col("des_z");
    let layer_col = table.col("layer");
    let layer_json = run.info.layers();
    // Rows grouped by their log time to the millisecond (writers may format t differently).
    let mut by_t: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for (r, &tr) in t.iter().enumerate() {
        if tr.is_finite() && tr.abs() < 1e12 {
            by_t.entry((tr * 1000.0).round() as i64).or_default().push(r);
        }
    }
    if by_t.is_empty() {
        return Err(MissingData(format!("{file} has no rows")));
    }
    let times: Vec<&Vec<usize>> = by_t.values().collect();
    let stamps: Vec<f64> = times.iter().map(|rows| t[rows[0]]).collect();
    let picks = pick_times(&stamps, SNAPSHOTS);
    let snaps = picks
        .into_iter()
        .map(|k| {
            let rows = times[k];
            let agents = rows
                .iter()
                .filter(|&&r| dx[r].is_finite() && dy[r].is_finite())
                .map(|&r| {
                    let id = agent[r] as u32;
                    let layer = layer_col.map(|l| l[r] as u32).or_else(|| layer_json.get(&id).copied()).unwrap_or(0);
                    (id, layer, [dx[r], dy[r], dz.map_or(0.0, |z| z[r])])
                })
                .collect();
            Snapshot { t: t[rows[0]], agents }
        })
        .collect();
    Ok(snaps)
}

/// Indices into the sorted `stamps` of up to `n` snapshot times: the first, the last, and
/// between them multiples of a round step (200 s rather than 199.8 s) from the first.
fn pick_times(stamps: &[f64], n: usize) -> BTreeSet<usize> {
    let mut picks = BTreeSet::new();
    let (Some(&t0), Some(&t1)) = (stamps.first(), stamps.last()) else { return picks };
    picks.insert(0);
    picks.insert(stamps.len() - 1);
    if n < 3 || t1 <= t0 {
        return picks;
    }
    let raw = (t1 - t0) / (n - 1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let nice = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .min_by(|a, b| (a - raw).abs().total_cmp(&(b - raw).abs()))
        .unwrap_or(raw);
    let step = if nice * (n - 2) as f64 >= t1 - t0 { raw } else { nice };
    for k in 1..n - 1 {
        let target = t0 + k as f64 * step;
        let i = stamps.partition_point(|&x| x < target);
        let best = [i.saturating_sub(1), i.min(stamps.len() - 1)]
            .into_iter()
            .min_by(|&a, &b| (stamps[a] - target).abs().total_cmp(&(stamps[b] - target).abs()))
            .unwrap_or(0);
        picks.insert(best);
    }
    picks
}

impl FormationFigure<'_> {
    fn grid(&self) -> (usize, usize) {
        let n = self.snaps.len();
        let cols = n.min(3);
        (n.div_ceil(cols), cols)
    }

    /// Half-widths (x, y) that fit every snapshot around its own centre.
    fn half_extent(&self) -> (f64, f64) {
        let mut h = (0.0f64, 0.0f64);
        for s in &self.snaps {
            if let Some(((x0, x1), (y0, y1))) = bbox(s) {
                h.0 = h.0.max(0.5 * (x1 - x0));
                h.1 = h.1.max(0.5 * (y1 - y0));
            }
        }
        (h.0.max(1.0), h.1.max(1.0))
    }
}

fn bbox(s: &Snapshot) -> Option<((f64, f64), (f64, f64))> {
    Some((draw::extent(s.agents.iter().map(|a| a.2[0]))?, draw::extent(s.agents.iter().map(|a| a.2[1]))?))
}

fn layer_color(layer: u32) -> RGBColor {
    match layer {
        1 => draw::ACTUAL,
        2 => draw::palette(0),
        3 => RGBColor(40, 40, 40),
        l => draw::palette(l as usize + 1),
    }
}

fn layer_name(layer: u32) -> String {
    match layer {
        0 => "agents (layer unknown)".into(),
        1 => "layer 1: primary leaders".into(),
        l => format!("layer {l}"),
    }
}

/// Draws the marker of `layer` at pixel `c` (triangles, squares, dots, …).
fn marker<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    layer: u32,
    c: (i32, i32),
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let col = layer_color(layer);
    match layer {
        1 => area.draw(&TriangleMarker::new(c, 8, col.filled())),
        2 => area.draw(&Rectangle::new([(c.0 - 5, c.1 - 5), (c.0 + 5, c.1 + 5)], col.filled())),
        _ => area.draw(&Circle::new(c, 4, col.filled())),
    }
}

impl Figure for FormationFigure<'_> {
    fn size(&self) -> (u32, u32) {
        let (rows, _) = self.grid();
        (1650, 60 + LEGEND_H + 480 * rows as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let root = root.titled(
            &format!("Desired formation at {} times (x–y projection)", self.snaps.len()),
            draw::font(draw::TITLE),
        )?;
        let (_, h) = root.dim_in_pixel();
        let (main, legend) = root.split_vertically(h.saturating_sub(LEGEND_H));
        let (rows, cols) = self.grid();
        let panels = main.split_evenly((rows, cols));
        let (hx, hy) = self.half_extent();
        let tf = draw::tick_format(2.0 * hx.max(hy));
        for (s, area) in self.snaps.iter().zip(&panels) {
            let (pw, ph) = area.dim_in_pixel();
            let plot_w = f64::from(pw.saturating_sub(Y_LABEL_W + 2 * MARGIN).max(10));
            let plot_h = f64::from(ph.saturating_sub(CAPTION_H + X_LABEL_H + 2 * MARGIN).max(10));
            // Equal units: metres per pixel the same on both axes, 8 % padding.
            let mpp = (2.0 * hx / plot_w).max(2.0 * hy / plot_h) * 1.08;
            let (half_x, half_y) = (0.5 * mpp * plot_w, 0.5 * mpp * plot_h);
            let Some(((x0, x1), (y0, y1))) = bbox(s) else { continue };
            let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
            let mean_z = s.agents.iter().map(|a| a.2[2]).sum::<f64>() / s.agents.len().max(1) as f64;
            let mut chart = ChartBuilder::on(area)
                .caption(format!("t = {} s   (mean z = {:.2} m)", tf_time(s.t), mean_z), draw::font(draw::CAPTION))
                .margin(MARGIN)
                .x_label_area_size(X_LABEL_H)
                .y_label_area_size(Y_LABEL_W)
                .build_cartesian_2d((cx - half_x)..(cx + half_x), (cy - half_y)..(cy + half_y))?;
            chart
                .configure_mesh()
                .x_desc("x [m]")
                .y_desc("y [m]")
                .x_labels(6)
                .y_labels(6)
                .x_label_formatter(&tf)
                .y_label_formatter(&tf)
                .label_style(draw::font(draw::LABEL))
                .axis_desc_style(draw::font(draw::DESC))
                .light_line_style(RGBColor(240, 240, 240))
                .bold_line_style(RGBColor(215, 215, 215))
                .draw()?;
            let pos: BTreeMap<u32, (f64, f64)> = s.agents.iter().map(|a| (a.0, (a.2[0], a.2[1]))).collect();
            let edge = ShapeStyle::from(&RGBColor(150, 150, 150)).stroke_width(1);
            for tri in &self.run.info.triangles {
                let v: Option<Vec<(f64, f64)>> =
                    [tri[0], tri[1], tri[2], tri[0]].iter().map(|id| pos.get(id).copied()).collect();
                if let Some(v) = v {
                    chart.draw_series(std::iter::once(PathElement::new(v, edge)))?;
                }
            }
            // Higher layers first so the leaders' markers sit on top.
            for &layer in self.layers.iter().rev() {
                let col = layer_color(layer);
                let pts = s.agents.iter().filter(|a| a.1 == layer).map(|a| (a.2[0], a.2[1]));
                match layer {
                    1 => chart.draw_series(pts.map(|p| TriangleMarker::new(p, 8, col.filled())))?,
                    2 => chart.draw_series(
                        pts.map(|p| EmptyElement::at(p) + Rectangle::new([(-5, -5), (5, 5)], col.filled())),
                    )?,
                    _ => chart.draw_series(pts.map(|p| Circle::new(p, 4, col.filled())))?,
                };
            }
        }
        self.draw_legend(&legend)
    }
}

impl FormationFigure<'_> {
    fn draw_legend<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let (w, h) = area.dim_in_pixel();
        let mut entries: Vec<(Option<u32>, String)> = self.layers.iter().map(|&l| (Some(l), layer_name(l))).collect();
        if !self.run.info.triangles.is_empty() {
            entries.push((None, "triangle cells (core, l, m)".into()));
        }
        let slot = (w as i32 - 80) / entries.len().max(1) as i32;
        let y = h as i32 / 2;
        let style = draw::font(draw::DESC).pos(Pos::new(HPos::Left, VPos::Center));
        for (k, (layer, text)) in entries.iter().enumerate() {
            let x = 60 + k as i32 * slot;
            match layer {
                Some(l) => marker(area, *l, (x, y))?,
                None => area.draw(&PathElement::new(
                    [(x - 14, y), (x + 14, y)],
                    ShapeStyle::from(&RGBColor(150, 150, 150)).stroke_width(2),
                ))?,
            }
            area.draw_text(text, &style, (x + 20, y))?;
        }
        Ok(())
    }
}

/// A snapshot time for a caption: whole seconds when it is one.
fn tf_time(t: f64) -> String {
    if (t - t.round()).abs() < 1e-9 {
        format!("{:.0}", t)
    } else {
        format!("{t:.2}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapshot_times_are_round_and_include_both_ends() {
        let stamps: Vec<f64> = (0..1000).map(f64::from).collect();
        let got: Vec<f64> = pick_times(&stamps, 6).into_iter().map(|i| stamps[i]).collect();
        assert_eq!(got, vec![0.0, 200.0, 400.0, 600.0, 800.0, 999.0]);
        let got: Vec<f64> = pick_times(&[0.0, 1.0, 2.0], 6).into_iter().map(|i| [0.0, 1.0, 2.0][i]).collect();
        assert_eq!(got, vec![0.0, 1.0, 2.0]);
        assert_eq!(pick_times(&[5.0], 6).len(), 1);
    }
}
