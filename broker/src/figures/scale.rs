//! `bench-scale`: how the runtime's figures grow with the team size N (`mlcd bench scale`),
//! on log–log axes: one curve per measured quantity and mode (process mode solid with
//! circles, thread mode dashed with triangles, the same colour for the same quantity), one
//! marker per N that ran. A slope of 1 is linear growth.

use super::draw::{self, DrawResult, Figure};
use super::{FigureError, Rendered};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::Path;

/// One curve: a name with its unit, and (N, value) points (values > 0 only are drawn).
pub struct Series {
    /// Legend text, with the unit.
    pub label: String,
    /// (N, value).
    pub pts: Vec<(f64, f64)>,
    /// Index into the palette (the quantity).
    pub colour: usize,
    /// Dashed with triangle markers (thread mode) rather than solid with circles.
    pub dashed: bool,
}

/// The shared palette's 8 colours, then black and brown: the figure has more quantities.
fn colour(i: usize) -> RGBColor {
    const MORE: [RGBColor; 2] = [RGBColor(0, 0, 0), RGBColor(140, 70, 30)];
    if i < 8 {
        draw::palette(i)
    } else {
        MORE[(i - 8) % MORE.len()]
    }
}

struct ScaleFigure<'a> {
    series: &'a [Series],
    title: String,
}

/// Writes `bench-scale.png` and `bench-scale.svg` into `dir`.
pub fn render(dir: &Path, title: &str, series: &[Series]) -> Result<Rendered, FigureError> {
    super::register_font()?;
    let mut out = Rendered::default();
    draw::write(dir, "bench-scale", &ScaleFigure { series, title: title.to_string() }, &mut out)?;
    Ok(out)
}

impl Figure for ScaleFigure<'_> {
    fn size(&self) -> (u32, u32) {
        (1200, 800)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let logs: Vec<Vec<(f64, f64)>> = self
            .series
            .iter()
            .map(|s| s.pts.iter().filter(|p| p.0 > 0.0 && p.1 > 0.0).map(|p| (p.0.log10(), p.1.log10())).collect())
            .collect();
        let all: Vec<(f64, f64)> = logs.iter().flatten().copied().collect();
        if all.is_empty() {
            return draw::note_panel(root, &self.title, "no size of the benchmark produced a number");
        }
        let (x0, x1) = draw::padded(
            all.iter().map(|p| p.0).fold(f64::INFINITY, f64::min),
            all.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max),
            0.5,
            0.08,
        );
        // Room on the right for the legend, clear of the largest N's markers.
        let x1 = x1 + 0.45 * (x1 - x0);
        let (y0, y1) = draw::padded(
            all.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
            all.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max),
            1.0,
            0.08,
        );
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, draw::font(draw::CAPTION))
            .margin(12)
            .x_label_area_size(48)
            .y_label_area_size(80)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        chart
            .configure_mesh()
            .x_desc("agents N")
            .y_desc("value (unit in the legend)")
            .x_labels(8)
            .x_label_formatter(&draw::plain_pow10_label)
            .y_label_formatter(&draw::pow10_label)
            .axis_desc_style(draw::font(draw::DESC))
            .label_style(draw::font(draw::LABEL))
            .draw()?;
        for (s, pts) in self.series.iter().zip(&logs) {
            if pts.is_empty() {
                continue;
            }
            let c = colour(s.colour);
            if s.dashed {
                chart
                    .draw_series(DashedLineSeries::new(pts.iter().copied(), 8, 5, c.stroke_width(2)))?
                    .label(s.label.clone())
                    .legend(move |(x, y)| DashedPathElement::new(vec![(x, y), (x + 20, y)], 5, 3, c.stroke_width(2)));
                chart.draw_series(pts.iter().map(|&p| TriangleMarker::new(p, 5, c.filled())))?;
            } else {
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))?
                    .label(s.label.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
                chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(draw::font(draw::LABEL))
            .draw()?;
        Ok(())
    }
}
