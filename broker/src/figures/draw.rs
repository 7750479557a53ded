//! What every figure shares: writing one drawing as PNG and SVG, the time-series panel,
//! decimation for drawing, axis ranges and tick labels, colours.

use super::data::Fault;
use super::{FigureError, Rendered};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// The result of drawing on a backend.
pub type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// A figure that can be drawn on any plotters backend.
pub trait Figure {
    /// Size in pixels (the SVG has the same nominal size).
    fn size(&self) -> (u32, u32);
    /// Draws the whole figure on `root` (already filled white).
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB>;
}

/// Writes `fig` as `<dir>/<name>.png` and `<dir>/<name>.svg` and records both in `out`.
pub fn write(dir: &Path, name: &str, fig: &impl Figure, out: &mut Rendered) -> Result<(), FigureError> {
    let size = fig.size();
    let png = dir.join(format!("{name}.png"));
    let svg = dir.join(format!("{name}.svg"));
    let fail =
        |path: &PathBuf, message: String| FigureError::Draw { figure: name.to_string(), path: path.clone(), message };
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_on(&root, fig).map_err(|e| fail(&png, e.to_string()))?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_on(&root, fig).map_err(|e| fail(&svg, e.to_string()))?;
    }
    out.written.push(png);
    out.written.push(svg);
    Ok(())
}

fn draw_on<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fig: &impl Figure) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    fig.draw(&root.margin(10, 4, 4, 4))?;
    root.present()
}

/// Font sizes (px).
pub const TITLE: u32 = 26;
/// Panel caption size.
pub const CAPTION: u32 = 21;
/// Axis description size.
pub const DESC: u32 = 18;
/// Tick label size.
pub const LABEL: u32 = 15;

/// The sans-serif font at `size` px.
pub fn font(size: u32) -> TextStyle<'static> {
    ("sans-serif", size).into_font().color(&BLACK)
}

/// Desired (paper Fig. 3: green).
pub const DESIRED: RGBColor = RGBColor(0, 150, 60);
/// Actual (paper Fig. 3: red).
pub const ACTUAL: RGBColor = RGBColor(215, 25, 28);
/// Fault markers.
pub const FAULT: RGBColor = RGBColor(140, 60, 170);
/// Bounds and limits.
pub const BOUND: RGBColor = RGBColor(60, 60, 60);

/// A qualitative palette (colour-blind friendly, after Okabe & Ito), cycled.
pub fn palette(i: usize) -> RGBColor {
    const P: [RGBColor; 8] = [
        RGBColor(0, 114, 178),
        RGBColor(230, 159, 0),
        RGBColor(0, 158, 115),
        RGBColor(204, 121, 167),
        RGBColor(86, 180, 233),
        RGBColor(213, 94, 0),
        RGBColor(120, 120, 120),
        RGBColor(240, 200, 30),
    ];
    P[i % P.len()]
}

/// `n` as Unicode subscript digits (`12` → `₁₂`).
pub fn sub(n: usize) -> String {
    n.to_string().chars().map(|c| char::from_u32(0x2080 + c.to_digit(10).unwrap_or(0)).unwrap_or(c)).collect()
}

/// `n` as Unicode superscript (`-14` → `⁻¹⁴`).
pub fn sup(n: i32) -> String {
    n.to_string()
        .chars()
        .map(|c| match c {
            '-' => '⁻',
            '1' => '¹',
            '2' => '²',
            '3' => '³',
            d => char::from_u32(0x2070 + d.to_digit(10).unwrap_or(0)).unwrap_or(d),
        })
        .collect()
}

/// Thins `(t, y)` to at most about `2·buckets` points for drawing, keeping each bucket's
/// minimum and maximum (in time order), so spikes survive. Non-finite points are dropped.
pub fn thin(t: &[f64], y: &[f64], buckets: usize) -> Vec<(f64, f64)> {
    let pts: Vec<(f64, f64)> =
        t.iter().zip(y).map(|(&a, &b)| (a, b)).filter(|(a, b)| a.is_finite() && b.is_finite()).collect();
    if pts.len() <= 2 * buckets.max(1) {
        return pts;
    }
    let per = pts.len().div_ceil(buckets);
    let mut out = Vec::with_capacity(2 * buckets + 2);
    for chunk in pts.chunks(per) {
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in chunk.iter().enumerate() {
            if p.1 < chunk[lo].1 {
                lo = i;
            }
            if p.1 > chunk[hi].1 {
                hi = i;
            }
        }
        let (a, b) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        out.push(chunk[a]);
        if b != a {
            out.push(chunk[b]);
        }
    }
    out
}

/// The finite range of `values`, `None` if there is none.
pub fn extent(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    values.into_iter().filter(|v| v.is_finite()).fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// A y range around `[lo, hi]` padded by 6 % of its span on each side, and at least
/// `max(min_span, rel·|mid|)` wide, so a nearly constant signal is drawn as what it is (a
/// flat line mid-panel) instead of its rounding noise blown up to full height.
pub fn padded(lo: f64, hi: f64, min_span: f64, rel: f64) -> (f64, f64) {
    let mid = 0.5 * (lo + hi);
    let span = (hi - lo).max(min_span).max(rel * mid.abs());
    let span = if span > 0.0 { span } else { 1.0 };
    let half = 0.5 * span * 1.12;
    if hi - lo >= min_span.max(rel * mid.abs()) {
        let pad = 0.06 * (hi - lo);
        (lo - pad, hi + pad)
    } else {
        (mid - half, mid + half)
    }
}

/// A tick formatter for a linear axis spanning `span`: enough decimals to tell ticks apart,
/// trailing zeros trimmed, no `-0`.
pub fn tick_format(span: f64) -> impl Fn(&f64) -> String {
    let decimals =
        if span > 0.0 && span.is_finite() { (1.0 - (span / 10.0).log10().floor()).clamp(0.0, 8.0) } else { 2.0 };
    let decimals = decimals as usize;
    move |v: &f64| {
        let s = format!("{v:.decimals$}");
        let s = if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s };
        if s == "-0" {
            "0".into()
        } else {
            s
        }
    }
}

/// Tick label of a log10 axis value: `10⁻¹⁴` at integers, `3×10⁻¹⁴` style otherwise.
pub fn pow10_label(v: &f64) -> String {
    let e = v.floor();
    let m = 10f64.powf(v - e);
    if (m - 1.0).abs() < 0.05 || (m - 10.0).abs() < 0.3 {
        let e = if (m - 10.0).abs() < 0.3 { e + 1.0 } else { e };
        format!("10{}", sup(e as i32))
    } else {
        format!("{m:.0}×10{}", sup(e as i32))
    }
}

/// One curve of a panel.
pub struct Curve {
    /// Legend text (no legend entry when `None`).
    pub label: Option<String>,
    /// Points (t, value) in data units (not log10), already thinned.
    pub pts: Vec<(f64, f64)>,
    /// Colour.
    pub color: RGBColor,
    /// Stroke width (px).
    pub width: u32,
    /// Dashed line.
    pub dashed: bool,
}

impl Curve {
    /// A solid curve.
    pub fn solid(label: Option<String>, pts: Vec<(f64, f64)>, color: RGBColor, width: u32) -> Self {
        Curve { label, pts, color, width, dashed: false }
    }
}

/// A horizontal reference line (a bound).
pub struct Level {
    /// Legend text.
    pub label: Option<String>,
    /// Value.
    pub y: f64,
    /// Colour.
    pub color: RGBColor,
}

/// A time-series panel: curves, dashed bounds, fault markers, legend.
pub struct TimePanel<'a> {
    /// Caption above the panel.
    pub caption: String,
    /// y-axis description with unit.
    pub y_desc: String,
    /// Time range (s).
    pub t_range: (f64, f64),
    /// y range in data units (positive when `log_y`).
    pub y_range: (f64, f64),
    /// Logarithmic y axis (values ≤ 0 are not drawn).
    pub log_y: bool,
    /// The curves.
    pub curves: Vec<Curve>,
    /// Dashed horizontal bounds.
    pub levels: Vec<Level>,
    /// Faults: a dashed vertical line each.
    pub faults: &'a [Fault],
    /// Where the legend goes (none if no curve has a label).
    pub legend: Legend,
}

/// Where a panel's legend goes.
#[derive(Clone)]
pub enum Legend {
    /// Over the plot, at this corner.
    Inside(SeriesLabelPosition),
    /// In a column this many pixels wide right of the plot, so it never hides a curve
    /// (give stacked panels the same width so their time axes line up).
    Right(u32),
}

impl TimePanel<'_> {
    /// Draws the panel on `area`.
    pub fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        // (label, colour, dashed) of every legend entry.
        let entries: Vec<(&str, RGBColor, bool)> = self
            .levels
            .iter()
            .filter_map(|l| l.label.as_deref().map(|s| (s, l.color, true)))
            .chain(self.curves.iter().filter_map(|c| c.label.as_deref().map(|s| (s, c.color, c.dashed))))
            .collect();
        let inside = match &self.legend {
            Legend::Inside(p) => Some(p.clone()),
            Legend::Right(_) => None,
        };
        let (area, column) = if let (Legend::Right(width), false) = (&self.legend, entries.is_empty()) {
            let (w, _) = area.dim_in_pixel();
            let (a, b) = area.split_horizontally(w.saturating_sub(*width));
            (a, Some(b))
        } else {
            (area.clone(), None)
        };
        let area = &area;
        let ly = |v: f64| if self.log_y { v.log10() } else { v };
        let (y0, y1) = (ly(self.y_range.0), ly(self.y_range.1));
        let (t0, t1) =
            if self.t_range.1 > self.t_range.0 { self.t_range } else { (self.t_range.0, self.t_range.0 + 1.0) };
        let mut chart = ChartBuilder::on(area)
            .caption(&self.caption, font(CAPTION))
            .margin(12)
            .x_label_area_size(46)
            .y_label_area_size(if self.log_y { 78 } else { 86 })
            .build_cartesian_2d(t0..t1, y0..y1)?;
        let tf = tick_format(t1 - t0);
        let yf = tick_format(y1 - y0);
        let ylab = |v: &f64| if self.log_y { pow10_label(v) } else { yf(v) };
        let mut mesh = chart.configure_mesh();
        mesh.x_desc("t [s]")
            .y_desc(self.y_desc.as_str())
            .x_labels(8)
            .y_labels(7)
            .x_label_formatter(&tf)
            .y_label_formatter(&ylab)
            .label_style(font(LABEL))
            .axis_desc_style(font(DESC))
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(205, 205, 205));
        if self.log_y {
            // Labels at whole decades, grid at 1…9 × 10ᵏ (drawn below).
            mesh.y_labels(decade_labels(y0, y1)).disable_y_mesh();
        }
        mesh.draw()?;
        if self.log_y {
            for (y, major) in log_grid(y0, y1) {
                let c = if major { RGBColor(205, 205, 205) } else { RGBColor(235, 235, 235) };
                chart.draw_series(std::iter::once(PathElement::new([(t0, y), (t1, y)], c)))?;
            }
        }

        let keep = |&(t, v): &(f64, f64)| -> Option<(f64, f64)> {
            if self.log_y && v <= 0.0 {
                return None;
            }
            Some((t, ly(v)))
        };
        let mut any_label = false;
        for lv in &self.levels {
            if self.log_y && lv.y <= 0.0 {
                continue;
            }
            let style = ShapeStyle::from(&lv.color).stroke_width(2);
            let a = chart.draw_series(DashedLineSeries::new([(t0, ly(lv.y)), (t1, ly(lv.y))], 10, 6, style))?;
            if let (Some(l), Some(_)) = (&lv.label, &inside) {
                any_label = true;
                a.label(l.as_str()).legend(move |c| dashed_sample(c, style));
            }
        }
        for c in &self.curves {
            let style = ShapeStyle::from(&c.color).stroke_width(c.width);
            let pts: Vec<(f64, f64)> = c.pts.iter().filter_map(keep).collect();
            let a = if c.dashed {
                chart.draw_series(DashedLineSeries::new(pts, 10, 6, style))?
            } else {
                chart.draw_series(LineSeries::new(pts, style))?
            };
            if let (Some(l), Some(_)) = (&c.label, &inside) {
                any_label = true;
                if c.dashed {
                    a.label(l.as_str()).legend(move |c| dashed_sample(c, style));
                } else {
                    a.label(l.as_str())
                        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], style.stroke_width(3)));
                }
            }
        }
        let fstyle = ShapeStyle::from(&FAULT).stroke_width(2);
        for f in self.faults.iter().filter(|f| f.at >= t0 && f.at <= t1) {
            chart.draw_series(DashedLineSeries::new([(f.at, y0), (f.at, y1)], 6, 4, fstyle))?;
            // The label sits on a pale box just below the top, right of the line.
            let w = 9 * f.label.chars().count() as i32 + 8;
            let label = EmptyElement::at((f.at, y1))
                + Rectangle::new([(3, 3), (3 + w, 22)], WHITE.mix(0.85).filled())
                + Text::new(f.label.clone(), (7, 5), font(LABEL).color(&FAULT));
            chart.draw_series(std::iter::once(label))?;
        }
        if let Some(column) = column {
            let style = font(LABEL).pos(plotters::style::text_anchor::Pos::new(
                plotters::style::text_anchor::HPos::Left,
                plotters::style::text_anchor::VPos::Center,
            ));
            for (k, (text, color, dashed)) in entries.iter().enumerate() {
                let y = 70 + 24 * k as i32;
                let line = ShapeStyle::from(color).stroke_width(3);
                if *dashed {
                    column.draw(&dashed_sample((8, y), ShapeStyle::from(color).stroke_width(2)))?;
                } else {
                    column.draw(&PathElement::new([(8, y), (32, y)], line))?;
                }
                column.draw_text(text, &style, (40, y))?;
            }
        }
        if let (true, Some(pos)) = (any_label, inside) {
            chart
                .configure_series_labels()
                .position(pos)
                .label_font(font(LABEL))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(170, 170, 170))
                .margin(8)
                .draw()?;
        }
        Ok(())
    }
}

/// A dashed legend sample, 24 px wide, at `c`.
fn dashed_sample((x, y): (i32, i32), style: ShapeStyle) -> DashedPathElement<std::array::IntoIter<(i32, i32), 2>, u32> {
    DashedPathElement::new([(x, y), (x + 24, y)], 7, 4, style)
}

/// Draws `msg` centred in `area` (for a panel whose data is missing).
pub fn note_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, caption: &str, msg: &str) -> DrawResult<DB> {
    use plotters::style::text_anchor::{HPos, Pos, VPos};
    let (w, h) = area.dim_in_pixel();
    let centre = Pos::new(HPos::Center, VPos::Center);
    let (x, y) = (w as i32 / 2, h as i32 / 2);
    area.draw_text(caption, &font(CAPTION).pos(centre), (x, y - 20))?;
    area.draw_text(msg, &font(LABEL).color(&BOUND).pos(centre), (x, y + 14))?;
    Ok(())
}

/// Tick label of a log10 axis value as a plain number (`1000`, `30`, `0.5`).
pub fn plain_pow10_label(v: &f64) -> String {
    let x = 10f64.powf(*v);
    if x >= 1.0 {
        format!("{:.0}", x)
    } else {
        let s = format!("{x:.6}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// A label-count hint that makes plotters put one label per decade on a log10 axis.
pub fn decade_labels(y0: f64, y1: f64) -> usize {
    ((y1 - y0).round().max(1.0) as usize) + 1
}

/// Grid lines of a log10 axis over `[y0, y1]`: (log10 value, is a decade); the 2…9 × 10ᵏ
/// lines only when the axis spans at most six decades.
pub fn log_grid(y0: f64, y1: f64) -> Vec<(f64, bool)> {
    let mut v = Vec::new();
    let (k0, k1) = (y0.floor() as i32, y1.ceil() as i32);
    for k in k0..=k1 {
        for m in 1..10 {
            if m > 1 && y1 - y0 > 6.0 {
                break;
            }
            let y = f64::from(k) + f64::from(m).log10();
            if y >= y0 - 1e-9 && y <= y1 + 1e-9 {
                v.push((y, m == 1));
            }
        }
    }
    v
}

/// Is a positive series spread over more than `decades` decades (then plot it on a log axis)?
pub fn spans_decades(values: impl IntoIterator<Item = f64>, decades: f64) -> bool {
    match extent(values.into_iter().filter(|v| *v > 0.0)) {
        Some((lo, hi)) => hi / lo > 10f64.powf(decades),
        None => false,
    }
}

/// A log-axis range covering the positive values, widened to whole decades.
pub fn log_range(values: impl IntoIterator<Item = f64>) -> (f64, f64) {
    match extent(values.into_iter().filter(|v| *v > 0.0)) {
        Some((lo, hi)) => {
            let (a, b) = (lo.log10().floor(), hi.log10().ceil());
            let b = if b <= a { a + 1.0 } else { b };
            (10f64.powf(a), 10f64.powf(b))
        }
        None => (1e-3, 1.0),
    }
}

/// The time extent of a table column `t`, or `None`.
pub fn t_extent(t: &[f64]) -> Option<(f64, f64)> {
    extent(t.iter().copied())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thin_keeps_extremes_and_bounds_the_count() {
        let t: Vec<f64> = (0..10_000).map(|i| i as f64 * 0.1).collect();
        let mut y: Vec<f64> = t.iter().map(|x| x.sin()).collect();
        y[4321] = 50.0;
        y[777] = f64::NAN;
        let p = thin(&t, &y, 500);
        assert!(p.len() <= 1000 && p.len() >= 500, "{}", p.len());
        assert!(p.iter().any(|&(a, b)| (a - 432.1).abs() < 1e-9 && b == 50.0));
        assert!(p.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(p.iter().all(|(_, b)| b.is_finite()));
    }

    #[test]
    fn padded_range_has_a_minimum_span_for_flat_signals() {
        let (lo, hi) = padded(620.6, 620.6000001, 5.0, 0.0);
        assert!(hi - lo >= 5.0 && lo < 620.6 && hi > 620.6);
        let (lo, hi) = padded(1.0, 3.0, 0.1, 0.0);
        assert!((lo - 0.88).abs() < 1e-12 && (hi - 3.12).abs() < 1e-12);
    }

    #[test]
    fn tick_labels_are_short_and_distinct() {
        let f = tick_format(0.05);
        assert_eq!(f(&4.565), "4.565");
        assert_eq!(f(&4.57), "4.57");
        let f = tick_format(1000.0);
        assert_eq!(f(&200.0), "200");
        assert_eq!(f(&-0.0), "0");
        assert_eq!(pow10_label(&-14.0), "10⁻¹⁴");
        assert_eq!(pow10_label(&2.0), "10²");
        assert_eq!(sub(12), "₁₂");
    }
}
