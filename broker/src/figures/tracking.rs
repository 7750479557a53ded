//! `tracking`: the tracking-error envelope over the team,
//! `max_i ‖p_i,desired − p_i,actual‖` and the mean over i, against time, with the bound δ of
//! eq. (28) dashed when the json states it. The y axis is logarithmic when the errors span
//! more than two decades (a converged controller reaches 1e-14 m).

use super::data::Run;
use super::draw::{self, Curve, DrawResult, Figure, Legend, Level, TimePanel};
use super::{FigureError, Rendered, Skipped};
use plotters::coord::Shift;
use plotters::prelude::*;

struct TrackingFigure<'a> {
    run: &'a Run,
    t: &'a [f64],
    max: Option<&'a [f64]>,
    mean: Option<&'a [f64]>,
}

/// Renders `tracking` if `tracking.csv` has `t` and `err_max` or `err_mean`.
pub fn render(run: &Run, out: &mut Rendered) -> Result<(), FigureError> {
    let skip = |reason: String| Skipped { figure: "tracking".into(), reason };
    let Some(tb) = &run.tracking else {
        out.skipped.push(skip("tracking.csv is absent (a `mlcd plan` run has no vehicles)".into()));
        return Ok(());
    };
    let (max, mean) = (tb.col("err_max"), tb.col("err_mean"));
    let reason = match tb.col("t") {
        None => Some("tracking.csv has no `t` column".to_string()),
        Some(_) if max.is_none() && mean.is_none() => Some("tracking.csv has no err_max or err_mean column".into()),
        Some(_) if tb.rows() == 0 => Some("tracking.csv has no rows".into()),
        Some(_) => None,
    };
    match (reason, tb.col("t")) {
        (None, Some(t)) => draw::write(&run.dir, "tracking", &TrackingFigure { run, t, max, mean }, out),
        (r, _) => {
            out.skipped.push(skip(r.unwrap_or_default()));
            Ok(())
        }
    }
}

impl Figure for TrackingFigure<'_> {
    fn size(&self) -> (u32, u32) {
        (1500, 640)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let root = root.titled("Tracking error over the team", draw::font(draw::TITLE))?;
        let mut curves = Vec::new();
        if let Some(v) = self.max {
            curves.push(Curve::solid(Some("max over agents".into()), draw::thin(self.t, v, 800), draw::ACTUAL, 2));
        }
        if let Some(v) = self.mean {
            curves.push(Curve::solid(Some("mean over agents".into()), draw::thin(self.t, v, 800), draw::palette(0), 2));
        }
        let delta = self.run.info.delta;
        let values = || curves.iter().flat_map(|c| c.pts.iter().map(|p| p.1)).chain(delta);
        let log_y = draw::spans_decades(values(), 2.0);
        let y_range = if log_y {
            draw::log_range(values())
        } else {
            let hi = draw::extent(values()).map_or(1.0, |e| e.1);
            (0.0, if hi > 0.0 { hi * 1.12 } else { 1e-3 })
        };
        let levels = delta
            .map(|d| Level { label: Some(format!("tracking bound δ = {d} m (eq. 28)")), y: d, color: draw::BOUND })
            .into_iter()
            .collect();
        let caption = if log_y {
            "‖p_desired − p_actual‖ (log scale; zeros not drawn)"
        } else {
            "‖p_desired − p_actual‖"
        };
        TimePanel {
            caption: caption.into(),
            y_desc: "tracking error [m]".into(),
            t_range: draw::t_extent(self.t).unwrap_or((0.0, 1.0)),
            y_range,
            log_y,
            curves,
            levels,
            faults: &self.run.info.faults,
            legend: Legend::Right(260),
        }
        .draw(&root)
    }
}
