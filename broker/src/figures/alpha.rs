//! `alpha`: α_l(t) of every boundary leader, one panel each (the paper's Figure 2).
//!
//! α_l scales leader l's reference, `p_l = α_l a_l0 + s` (eq. 4); the planner keeps it in the
//! box `α_min ≤ α_l ≤ α_max` (eqs. 30–31), drawn dashed when the json gives `alpha_bounds`.
//! The last α column is the core leader's, identically 0, and is not drawn.

use super::data::{Run, Table};
use super::draw::{self, Curve, DrawResult, Figure, Legend, Level, TimePanel};
use super::{FigureError, MissingData, Rendered, Skipped};
use plotters::coord::Shift;
use plotters::prelude::*;

struct AlphaFigure<'a> {
    run: &'a Run,
    t: &'a [f64],
    alphas: Vec<(usize, &'a [f64])>,
}

/// Renders `alpha` if `alpha.csv` has a `t` column and at least one boundary-leader α.
pub fn render(run: &Run, out: &mut Rendered) -> Result<(), FigureError> {
    let skip = |reason: String| Skipped { figure: "alpha".into(), reason };
    let Some(table) = &run.alpha else {
        out.skipped.push(skip("alpha.csv is absent".into()));
        return Ok(());
    };
    match figure(run, table) {
        Ok(fig) => draw::write(&run.dir, "alpha", &fig, out),
        Err(reason) => {
            out.skipped.push(skip(reason.0));
            Ok(())
        }
    }
}

fn figure<'a>(run: &'a Run, table: &'a Table) -> Result<AlphaFigure<'a>, MissingData> {
    let t = table.col("t").ok_or_else(|| format!("{} has no `t` column", table.file_name()))?;
    if table.rows() == 0 {
        return Err(MissingData(format!("{} has no rows", table.file_name())));
    }
    let mut alphas = table.indexed("alpha_");
    // The last α is the core leader's (always 0): not plotted.
    alphas.pop();
    if alphas.is_empty() {
        return Err(MissingData(format!(
            "{} has no boundary-leader column alpha_1 … alpha_(n_pl−1)",
            table.file_name()
        )));
    }
    Ok(AlphaFigure { run, t, alphas })
}

impl AlphaFigure<'_> {
    fn grid(&self) -> (usize, usize) {
        let n = self.alphas.len();
        let cols = if n == 1 { 1 } else { 2 };
        (n.div_ceil(cols), cols)
    }
}

impl Figure for AlphaFigure<'_> {
    fn size(&self) -> (u32, u32) {
        let (rows, cols) = self.grid();
        (if cols == 1 { 900 } else { 1500 }, 90 + 360 * rows as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let title = if self.run.info.alpha_bounds.is_some() {
            "α_l(t) of each boundary leader l (eq. 4); dashed: the α box α_min, α_max (eqs. 30–31)"
        } else {
            "α_l(t) of each boundary leader l (eq. 4: p_l = α_l a_l0 + s)"
        };
        let root = root.titled(title, draw::font(draw::TITLE))?;
        let (rows, cols) = self.grid();
        let panels = root.split_evenly((rows, cols));
        let t_range = draw::t_extent(self.t).unwrap_or((0.0, 1.0));
        let bounds = self.run.info.alpha_bounds.as_ref();
        for (k, (&(idx, a), area)) in self.alphas.iter().zip(&panels).enumerate() {
            let lo_b = bounds.and_then(|(lo, _)| lo.at(k));
            let hi_b = bounds.and_then(|(_, hi)| hi.at(k));
            let (lo, hi) = draw::extent(a.iter().copied().chain(lo_b).chain(hi_b)).unwrap_or((0.0, 1.0));
            let mut levels = Vec::new();
            if let Some(v) = lo_b {
                levels.push(Level { label: None, y: v, color: draw::BOUND });
            }
            if let Some(v) = hi_b {
                levels.push(Level { label: None, y: v, color: draw::BOUND });
            }
            let sym = format!("α{}", draw::sub(idx));
            let range = match (lo_b, hi_b) {
                (Some(a), Some(b)) => format!(", box [{}, {}]", short(a), short(b)),
                _ => String::new(),
            };
            let panel = TimePanel {
                caption: format!("({}) {sym}(t), boundary leader {idx}{range}", (b'a' + (k % 26) as u8) as char),
                y_desc: format!("{sym} [–]"),
                t_range,
                y_range: draw::padded(lo, hi, 0.2, 0.0),
                log_y: false,
                curves: vec![Curve::solid(None, draw::thin(self.t, a, 700), draw::palette(0), 2)],
                levels,
                faults: &self.run.info.faults,
                legend: Legend::Inside(SeriesLabelPosition::UpperRight),
            };
            panel.draw(area)?;
        }
        Ok(())
    }
}

/// A bound for a legend: up to 4 significant digits.
fn short(v: f64) -> String {
    let s = format!("{v:.4}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}
