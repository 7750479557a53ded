//! `latency`: how long one planner tick takes to reach each layer and the whole team
//! (`latency_us` of a `mlcd run` summary): one column per stage, one marker per percentile,
//! a log µs axis.

use super::data::{Latency, Run};
use super::draw::{self, DrawResult, Figure};
use super::{FigureError, Rendered, Skipped};
use plotters::coord::Shift;
use plotters::prelude::*;

struct LatencyFigure<'a> {
    stages: &'a [Latency],
    /// Percentile names in display order (union over stages).
    names: Vec<String>,
}

/// Renders `latency` if the json has a non-empty `latency_us`.
pub fn render(run: &Run, out: &mut Rendered) -> Result<(), FigureError> {
    let stages = &run.info.latency;
    if stages.iter().all(|s| !s.values.iter().any(|(_, v)| *v > 0.0)) {
        let reason = match &run.info.path {
            None => "no summary.json or plan.json".to_string(),
            Some(_) if stages.is_empty() => {
                format!("{} has no `latency_us` (only `mlcd run` measures it)", run.info.file_name())
            }
            Some(_) => format!("{} has no positive latency value", run.info.file_name()),
        };
        out.skipped.push(Skipped { figure: "latency".into(), reason });
        return Ok(());
    }
    let mut names: Vec<String> = Vec::new();
    for s in stages {
        for (n, _) in &s.values {
            if !names.contains(n) {
                names.push(n.clone());
            }
        }
    }
    draw::write(&run.dir, "latency", &LatencyFigure { stages, names }, out)
}

/// A latency value for a label: 3 significant digits, µs.
fn format_us(v: f64) -> String {
    if v >= 100.0 {
        format!("{v:.0}")
    } else if v >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

fn stage_label(stage: &str) -> String {
    match stage.strip_prefix("layer_") {
        Some(k) => format!("layer {k}"),
        None if stage == "end_to_end" => "end to end".into(),
        None => stage.replace('_', " "),
    }
}

fn percentile_label(name: &str) -> String {
    match name.strip_prefix('p') {
        Some(d) if d.len() > 2 && d.chars().all(|c| c.is_ascii_digit()) => format!("p{}.{}", &d[..2], &d[2..]),
        _ => name.to_string(),
    }
}

impl Figure for LatencyFigure<'_> {
    fn size(&self) -> (u32, u32) {
        (900.max(300 + 180 * self.stages.len() as u32), 700)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let root = root.titled("Latency: planner tick to each layer and end to end", draw::font(draw::TITLE))?;
        let n = self.stages.len();
        let (lo, hi) = draw::log_range(self.stages.iter().flat_map(|s| s.values.iter().map(|(_, v)| *v)));
        let (y0, y1) = (lo.log10(), hi.log10());
        let mut chart = ChartBuilder::on(&root)
            .margin(16)
            .x_label_area_size(50)
            .y_label_area_size(90)
            // Stage i sits at x = i; ticks fall on the integers (one per stage).
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), y0..y1)?;
        let stages = self.stages;
        let xf = |v: &f64| {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 0.0 {
                stages.get(i as usize).map_or(String::new(), |s| stage_label(&s.stage))
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_x_mesh()
            .disable_y_mesh()
            .x_labels(n)
            .y_labels(draw::decade_labels(y0, y1))
            .x_label_formatter(&xf)
            .y_label_formatter(&draw::plain_pow10_label)
            .x_desc("stage")
            .y_desc("latency [µs]")
            .label_style(draw::font(draw::DESC))
            .axis_desc_style(draw::font(draw::DESC))
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(205, 205, 205))
            .draw()?;
        for (y, major) in draw::log_grid(y0, y1) {
            let c = if major { RGBColor(205, 205, 205) } else { RGBColor(235, 235, 235) };
            chart.draw_series(std::iter::once(PathElement::new([(-0.5, y), (n as f64 - 0.5, y)], c)))?;
        }
        // A grey stem from the smallest to the largest percentile of each stage.
        for (i, s) in stages.iter().enumerate() {
            let logs: Vec<f64> = s.values.iter().filter(|(_, v)| *v > 0.0).map(|(_, v)| v.log10()).collect();
            if let Some((a, b)) = draw::extent(logs) {
                let x = i as f64;
                let style = ShapeStyle::from(&RGBColor(190, 190, 190)).stroke_width(3);
                chart.draw_series(std::iter::once(PathElement::new([(x, a), (x, b)], style)))?;
            }
        }
        for (k, name) in self.names.iter().enumerate() {
            let color = draw::palette(k);
            let pts: Vec<(f64, f64)> = stages
                .iter()
                .enumerate()
                .filter_map(|(i, s)| {
                    s.values.iter().find(|(m, v)| m == name && *v > 0.0).map(|(_, v)| (i as f64, v.log10()))
                })
                .collect();
            // Each dot carries its value, right of the stem.
            let dot = |p: (f64, f64)| {
                let v = 10f64.powf(p.1);
                EmptyElement::at(p)
                    + Circle::new((0, 0), 8, color.filled())
                    + Text::new(format_us(v), (14, -8), draw::font(draw::LABEL))
            };
            chart
                .draw_series(pts.into_iter().map(dot))?
                .label(percentile_label(name))
                .legend(move |(x, y)| Circle::new((x + 8, y), 6, color.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(draw::font(draw::LABEL))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(170, 170, 170))
            .margin(8)
            .draw()?;
        Ok(())
    }
}
