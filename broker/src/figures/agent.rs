//! `agent-<id>`: one vehicle as in the paper's Figure 3 — desired (green) vs actual (red)
//! x, y, z; the four rotor speeds ω_1…ω_4; the thrust magnitude — plus its tracking error
//! ‖p_desired − p_actual‖.
//!
//! The rotor speeds and thrust of a hovering-ish vehicle are nearly constant (ω ≈ 620.6 rad/s,
//! T ≈ 4.59 N for the paper's quadcopter), so each y axis spans at least a sensible minimum
//! (5 rad/s, 0.05 N, 1 m): a real variation shows, rounding noise stays a flat line.

use super::data::{Run, Table};
use super::draw::{self, Curve, DrawResult, Figure, Legend, TimePanel};
use super::{FigureError, MissingData, Rendered, Skipped};
use plotters::coord::Shift;
use plotters::prelude::*;

/// Minimum y spans: position (m), rotor speed (rad/s), thrust (N).
const MIN_SPAN_POS: f64 = 1.0;
const MIN_SPAN_ROTOR: f64 = 5.0;
const MIN_SPAN_THRUST: f64 = 0.05;

/// The rows of `agents.csv` that belong to one agent, column by column.
struct AgentRows {
    cols: Vec<(&'static str, Vec<f64>)>,
}

impl AgentRows {
    fn get(&self, name: &str) -> Option<&[f64]> {
        self.cols.iter().find(|(n, _)| *n == name).map(|(_, v)| v.as_slice())
    }
}

const COLUMNS: [&str; 14] =
    ["t", "des_x", "des_y", "des_z", "x", "y", "z", "error", "w1", "w2", "w3", "w4", "thrust", "layer"];

struct AgentFigure<'a> {
    run: &'a Run,
    id: u32,
    rows: AgentRows,
}

/// Renders `agent-<id>` if `agents.csv` has rows for agent `id`.
pub fn render(run: &Run, id: u32, out: &mut Rendered) -> Result<(), FigureError> {
    let name = format!("agent-{id}");
    let skip = |reason: String| Skipped { figure: name.clone(), reason };
    let Some(table) = &run.agents else {
        out.skipped.push(skip("agents.csv is absent (a `mlcd plan` run has no vehicles)".into()));
        return Ok(());
    };
    match select(table, id) {
        Ok(rows) => draw::write(&run.dir, &name, &AgentFigure { run, id, rows }, out),
        Err(reason) => {
            out.skipped.push(skip(reason.0));
            Ok(())
        }
    }
}

fn select(table: &Table, id: u32) -> Result<AgentRows, MissingData> {
    let file = table.file_name();
    let agent = table.col("agent").ok_or_else(|| format!("{file} has no `agent` column"))?;
    if table.col("t").is_none() {
        return Err(MissingData(format!("{file} has no `t` column")));
    }
    let mine: Vec<usize> = (0..agent.len()).filter(|&r| agent[r] == f64::from(id)).collect();
    if mine.is_empty() {
        let (lo, hi) = draw::extent(agent.iter().copied()).unwrap_or((f64::NAN, f64::NAN));
        return Err(MissingData(format!(
            "{file} has no rows for agent {id} (agents {lo}…{hi} are there; pick one with --agent)"
        )));
    }
    let cols =
        COLUMNS.iter().filter_map(|&c| table.col(c).map(|v| (c, mine.iter().map(|&r| v[r]).collect()))).collect();
    Ok(AgentRows { cols })
}

impl Figure for AgentFigure<'_> {
    fn size(&self) -> (u32, u32) {
        (1800, 1000)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let layer = self.rows.get("layer").and_then(|l| l.first().copied());
        let title = match layer {
            Some(l) => format!("Agent {} (layer {l}): desired vs actual, rotor speeds, thrust", self.id),
            None => format!("Agent {}: desired vs actual, rotor speeds, thrust", self.id),
        };
        let root = root.titled(&title, draw::font(draw::TITLE))?;
        let panels = root.split_evenly((2, 3));
        let t = self.rows.get("t").unwrap_or(&[]);
        let t_range = draw::t_extent(t).unwrap_or((0.0, 1.0));
        let faults = &self.run.info.faults;
        let panel = |caption: String, y_desc: &str, y_range, curves, log_y| TimePanel {
            caption,
            y_desc: y_desc.to_string(),
            t_range,
            y_range,
            log_y,
            curves,
            levels: Vec::new(),
            faults,
            legend: Legend::Inside(SeriesLabelPosition::UpperRight),
        };

        for (k, axis) in ["x", "y", "z"].iter().enumerate() {
            let letter = (b'a' + k as u8) as char;
            let caption = format!("({letter}) {axis}: desired (green) vs actual (red)");
            let (Some(d), Some(a)) = (self.rows.get(&format!("des_{axis}")), self.rows.get(axis)) else {
                draw::note_panel(&panels[k], &caption, &format!("agents.csv has no des_{axis} or {axis} column"))?;
                continue;
            };
            let (lo, hi) = draw::extent(d.iter().chain(a).copied()).unwrap_or((0.0, 1.0));
            // Desired drawn wide underneath, actual narrow on top: both show even when equal.
            // The caption names the colours; a legend would hide the curve.
            let curves = vec![
                Curve::solid(None, draw::thin(t, d, 600), draw::DESIRED, 5),
                Curve::solid(None, draw::thin(t, a, 600), draw::ACTUAL, 2),
            ];
            panel(caption, &format!("{axis} [m]"), draw::padded(lo, hi, MIN_SPAN_POS, 0.0), curves, false)
                .draw(&panels[k])?;
        }

        let caption = "(d) rotor angular speeds".to_string();
        let rotors: Vec<(usize, &[f64])> =
            (1..=4).filter_map(|r| self.rows.get(&format!("w{r}")).map(|v| (r, v))).collect();
        if rotors.is_empty() {
            draw::note_panel(&panels[3], &caption, "agents.csv has no w1 … w4 columns")?;
        } else {
            let (lo, hi) = draw::extent(rotors.iter().flat_map(|(_, v)| v.iter().copied())).unwrap_or((0.0, 1.0));
            let curves = rotors
                .iter()
                .map(|&(r, v)| {
                    Curve::solid(Some(format!("ω{}", draw::sub(r))), draw::thin(t, v, 600), draw::palette(r - 1), 2)
                })
                .collect();
            panel(caption, "ω [rad/s]", draw::padded(lo, hi, MIN_SPAN_ROTOR, 0.0), curves, false).draw(&panels[3])?;
        }

        let caption = "(e) thrust magnitude".to_string();
        match self.rows.get("thrust") {
            None => draw::note_panel(&panels[4], &caption, "agents.csv has no thrust column")?,
            Some(v) => {
                let (lo, hi) = draw::extent(v.iter().copied()).unwrap_or((0.0, 1.0));
                let curves = vec![Curve::solid(None, draw::thin(t, v, 600), draw::palette(0), 2)];
                panel(caption, "thrust [N]", draw::padded(lo, hi, MIN_SPAN_THRUST, 0.0), curves, false)
                    .draw(&panels[4])?;
            }
        }

        let caption = "(f) tracking error ‖p_desired − p_actual‖".to_string();
        match self.rows.get("error") {
            None => draw::note_panel(&panels[5], &caption, "agents.csv has no error column")?,
            Some(v) => {
                let log_y = draw::spans_decades(v.iter().copied(), 2.0);
                let y_range = if log_y {
                    draw::log_range(v.iter().copied())
                } else {
                    let (_, hi) = draw::extent(v.iter().copied()).unwrap_or((0.0, 1.0));
                    (0.0, if hi > 0.0 { hi * 1.1 } else { 1e-3 })
                };
                let curves = vec![Curve::solid(None, draw::thin(t, v, 600), draw::ACTUAL, 2)];
                panel(caption, "error [m]", y_range, curves, log_y).draw(&panels[5])?;
            }
        }
        Ok(())
    }
}
