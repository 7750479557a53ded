//! `safety`: the two things that keep agents apart, over time.
//!
//! (a) The minimum pairwise distance of the desired positions (`plan.csv`) and of the actual
//! vehicles (`tracking.csv`) against the collision distance 2ε.
//! (b) σ_min(Q_j)(t), the smallest singular value of triangle j's deformation, against its
//! bound λ_j: eq. (29) asks `σ_min(Q_j) ≥ λ_j = 2(δ+ε)/p_min,j`, which keeps every pair of
//! the cell at least 2ε apart when each vehicle tracks within δ.

use super::data::{Run, Table};
use super::draw::{self, Curve, DrawResult, Figure, Legend, Level, TimePanel};
use super::{FigureError, Rendered, Skipped};
use plotters::coord::Shift;
use plotters::prelude::*;

/// Width of the legend column (px), the same for both panels so their time axes line up.
const LEGEND_W: u32 = 290;
/// Legend entries per triangle are shown up to this many triangles.
const MAX_LEGEND: usize = 12;

/// (t, min_distance) columns.
type Series<'a> = (&'a [f64], &'a [f64]);

/// plan.csv's `t` and its (j, σ_min,j) columns.
type Sigmas<'a> = (&'a [f64], Vec<(usize, &'a [f64])>);

struct SafetyFigure<'a> {
    run: &'a Run,
    /// (desired t, d) and (actual t, d).
    desired: Option<Series<'a>>,
    actual: Option<Series<'a>>,
    /// plan.csv t and σ_j columns.
    sigma: Option<Sigmas<'a>>,
}

/// Renders `safety` from whichever of `plan.csv` and `tracking.csv` are present.
pub fn render(run: &Run, out: &mut Rendered) -> Result<(), FigureError> {
    let skip = |out: &mut Rendered, figure: &str, reason: String| {
        out.skipped.push(Skipped { figure: figure.into(), reason });
    };
    fn series<'t>(table: Option<&'t Table>, file: &str, skipped: &mut Vec<Skipped>) -> Option<Series<'t>> {
        let reason = match table {
            None => format!("{file} is absent"),
            Some(tb) => match (tb.col("t"), tb.col("min_distance")) {
                (Some(t), Some(d)) if tb.rows() > 0 => return Some((t, d)),
                (Some(_), Some(_)) => format!("{file} has no rows"),
                _ => format!("{file} has no `t` or `min_distance` column"),
            },
        };
        skipped.push(Skipped { figure: "safety/distance".into(), reason });
        None
    }
    let desired = series(run.plan.as_ref(), "plan.csv", &mut out.skipped);
    let actual = series(run.tracking.as_ref(), "tracking.csv", &mut out.skipped);
    let sigma = match &run.plan {
        Some(p) => {
            let cols = p.indexed("sigma_");
            match p.col("t") {
                Some(t) if !cols.is_empty() && p.rows() > 0 => Some((t, cols)),
                _ => {
                    skip(out, "safety/sigma", "plan.csv has no `t` or sigma_1 … sigma_T columns".into());
                    None
                }
            }
        }
        None => {
            skip(out, "safety/sigma", "plan.csv is absent".into());
            None
        }
    };
    if desired.is_none() && actual.is_none() && sigma.is_none() {
        skip(out, "safety", "neither plan.csv nor tracking.csv has data to plot".into());
        return Ok(());
    }
    draw::write(&run.dir, "safety", &SafetyFigure { run, desired, actual, sigma }, out)
}

impl Figure for SafetyFigure<'_> {
    fn size(&self) -> (u32, u32) {
        (1500, 1060)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let root = root.titled("Safety: separation and deformation bounds", draw::font(draw::TITLE))?;
        let panels = root.split_evenly((2, 1));
        let info = &self.run.info;
        let t_range = draw::extent(
            [self.desired.map(|d| d.0), self.actual.map(|d| d.0), self.sigma.as_ref().map(|s| s.0)]
                .into_iter()
                .flatten()
                .flat_map(|t| t.iter().copied()),
        )
        .unwrap_or((0.0, 1.0));

        // (a) separation.
        let caption = "(a) minimum pairwise distance".to_string();
        if self.desired.is_none() && self.actual.is_none() {
            draw::note_panel(&panels[0], &caption, "plan.csv and tracking.csv have no min_distance")?;
        } else {
            let mut curves = Vec::new();
            if let Some((t, d)) = self.desired {
                curves.push(Curve::solid(Some("desired (plan.csv)".into()), draw::thin(t, d, 700), draw::DESIRED, 4));
            }
            if let Some((t, d)) = self.actual {
                curves.push(Curve::solid(Some("actual (tracking.csv)".into()), draw::thin(t, d, 700), draw::ACTUAL, 2));
            }
            let mut levels = Vec::new();
            if let Some(c) = info.collision_distance {
                levels.push(Level {
                    label: Some(format!("collision distance 2ε = {c:.3} m")),
                    y: c,
                    color: draw::BOUND,
                });
            }
            let hi = draw::extent(curves.iter().flat_map(|c| c.pts.iter().map(|p| p.1)).chain(info.collision_distance))
                .map_or(1.0, |e| e.1);
            TimePanel {
                caption,
                y_desc: "distance [m]".into(),
                t_range,
                y_range: (0.0, if hi > 0.0 { hi * 1.12 } else { 1.0 }),
                log_y: false,
                curves,
                levels,
                faults: &info.faults,
                legend: Legend::Right(LEGEND_W),
            }
            .draw(&panels[0])?;
        }

        // (b) σ_min(Q_j) vs λ_j.
        let caption = "(b) σ_min(Q_j) per triangle j (solid) vs its bound λ_j (dashed, eq. 29)".to_string();
        match &self.sigma {
            None => draw::note_panel(&panels[1], &caption, "plan.csv has no sigma_1 … sigma_T columns")?,
            Some((t, cols)) => {
                let lambda = info.lambda.as_deref().unwrap_or(&[]);
                let legend = cols.len() <= MAX_LEGEND;
                let mut curves = Vec::new();
                let lambda_ext = draw::extent(lambda.iter().copied());
                // One dark line when every λ_j is the same to 3 decimals, else one per triangle.
                let same = lambda_ext.is_some_and(|(a, b)| b - a < 5e-4);
                for (n, &(j, s)) in cols.iter().enumerate() {
                    let color = draw::palette(n);
                    let label = legend.then(|| format!("σ_min(Q{})", draw::sub(j)));
                    curves.push(Curve::solid(label, draw::thin(t, s, 600), color, 2));
                }
                // The bounds after the curves, so they stay visible where σ comes close.
                match lambda_ext {
                    Some((a, _)) if same => {
                        let pts = vec![(t_range.0, a), (t_range.1, a)];
                        let label = Some(format!("λ_j = {a:.3}, every j (dashed)"));
                        curves.push(Curve { label, pts, color: draw::BOUND, width: 2, dashed: true });
                    }
                    Some((a, b)) => {
                        for (n, &(j, _)) in cols.iter().enumerate() {
                            if let Some(&l) = lambda.get(j - 1) {
                                let pts = vec![(t_range.0, l), (t_range.1, l)];
                                let label = (n == 0).then(|| format!("λ_j = {a:.3} … {b:.3} (dashed)"));
                                curves.push(Curve { label, pts, color: draw::palette(n), width: 2, dashed: true });
                            }
                        }
                    }
                    None => {}
                }
                let (lo, hi) =
                    draw::extent(cols.iter().flat_map(|(_, s)| s.iter().copied()).chain(lambda.iter().copied()))
                        .unwrap_or((0.0, 1.0));
                let (lo, hi) = draw::padded(lo, hi, 0.1, 0.0);
                let caption = if lambda.is_empty() {
                    format!("{caption} — no `lambda` in {}", info.file_name())
                } else {
                    caption
                };
                TimePanel {
                    caption,
                    y_desc: "σ_min [–]".into(),
                    t_range,
                    y_range: (lo.max(0.0), hi),
                    log_y: false,
                    curves,
                    levels: Vec::new(),
                    faults: &info.faults,
                    legend: Legend::Right(LEGEND_W),
                }
                .draw(&panels[1])?;
            }
        }
        Ok(())
    }
}
