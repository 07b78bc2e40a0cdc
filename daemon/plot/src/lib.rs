#![doc = include_str!("../README.md")]

use std::{ops::Range, path::Path};

use hdrhistogram::Histogram;
use plotters::{
    coord::{Shift, ranged1d::AsRangedCoord},
    prelude::*,
    style::text_anchor::{HPos, Pos, VPos},
};

/// An RGB colour.
pub type Colour = [u8; 3];

/// Black: text and axes.
pub const BLACK: Colour = [0, 0, 0];

/// Colours that tell series apart (blue, red, green, orange, purple, brown), in order.
pub const PALETTE: [Colour; 6] = [
    [30, 90, 200],
    [210, 40, 40],
    [40, 150, 60],
    [230, 140, 20],
    [130, 60, 170],
    [120, 80, 40],
];

/// The font family of every text (the viewer's).
const FONT: &str = "sans-serif";

/// Why a chart could not be drawn.
#[derive(Debug)]
pub struct PlotError(String);

impl std::fmt::Display for PlotError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "drawing a chart: {}", self.0)
    }
}

impl std::error::Error for PlotError {}

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for PlotError {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        Self(e.to_string())
    }
}

/// A drawn chart: SVG text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Svg(String);

impl Svg {
    /// The SVG text.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Writes the SVG to `path`.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, &self.0)
    }
}

fn rgb(c: Colour) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// Text of `size` pixels anchored at `h`/`v`.
fn text_style(size: u32, h: HPos, v: VPos) -> TextStyle<'static> {
    TextStyle::from((FONT, size).into_font()).pos(Pos::new(h, v))
}

/// One bar of a [`bar_chart`].
#[derive(Debug, Clone, PartialEq)]
pub struct Bar {
    /// Its height as a fraction of the plot's, clamped to 0..=1.
    pub fraction: f64,
    /// The text above it.
    pub above: String,
    /// Lines of text under it.
    pub below: Vec<String>,
}

/// Pixels per bar of a [`bar_chart`].
pub const BAR_PITCH: u32 = 96;

/// One bar per entry of `bars`, in order, 280 pixels high: its text above it, its lines under it.
pub fn bar_chart(bars: &[Bar]) -> Result<Svg, PlotError> {
    let (w, h) = (20 + BAR_PITCH * bars.len().max(1) as u32, 280u32);
    let (top, base) = (30i32, h as i32 - 52);
    let pitch = BAR_PITCH as i32;
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        for (b, bar) in bars.iter().enumerate() {
            let fraction = if bar.fraction.is_finite() {
                bar.fraction.clamp(0.0, 1.0)
            } else {
                0.0
            };
            let x0 = 20 + pitch * b as i32 + 10;
            let x1 = x0 + pitch - 20;
            let bar_top = base - (f64::from(base - top) * fraction) as i32;
            root.draw(&Rectangle::new(
                [(x0, bar_top), (x1, base)],
                rgb(PALETTE[0]).filled(),
            ))?;
            let centre = (x0 + x1) / 2;
            root.draw(&Text::new(
                bar.above.clone(),
                (centre, bar_top - 4),
                text_style(17, HPos::Center, VPos::Bottom),
            ))?;
            for (i, line) in bar.below.iter().enumerate() {
                root.draw(&Text::new(
                    line.clone(),
                    (centre, base + 6 + 16 * i as i32),
                    text_style(14, HPos::Center, VPos::Top),
                ))?;
            }
        }
        root.draw(&PathElement::new(
            vec![(16, base), (w as i32, base)],
            rgb(BLACK),
        ))?;
        root.present()?;
    }
    Ok(Svg(text))
}

/// An axis of a [`LineChart`].
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    /// Its title (with the unit).
    pub title: String,
    /// Log₁₀ scale (non-positive values are left out) instead of linear.
    pub log: bool,
    /// A fixed range; by default the data's (whole decades on a log axis).
    pub range: Option<(f64, f64)>,
}

impl Axis {
    /// A linear axis over the data's range.
    pub fn linear(title: &str) -> Self {
        Self {
            title: title.into(),
            log: false,
            range: None,
        }
    }

    /// A log₁₀ axis over the data's decades.
    pub fn log(title: &str) -> Self {
        Self {
            log: true,
            ..Self::linear(title)
        }
    }

    /// The same axis over `lo..=hi`.
    pub fn range(self, lo: f64, hi: f64) -> Self {
        Self {
            range: Some((lo, hi)),
            ..self
        }
    }

    fn usable(&self, v: f64) -> bool {
        v.is_finite() && (!self.log || v > 0.0)
    }

    /// The axis' range over `values`: the fixed one, else the data's (whole decades on a log
    /// axis, 5 % of margin on a linear one); a degenerate span is widened.
    fn span(&self, values: impl Iterator<Item = f64>) -> Range<f64> {
        if let Some((lo, hi)) = self.range {
            return lo..hi;
        }
        let (lo, hi) = values
            .filter(|v| self.usable(*v))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
        if !lo.is_finite() {
            return if self.log { 1.0..10.0 } else { 0.0..1.0 };
        }
        if self.log {
            let (lo, hi) = (lo.log10().floor(), hi.log10().ceil());
            10f64.powf(lo)..10f64.powf(if hi > lo { hi } else { lo + 1.0 })
        } else if hi > lo {
            let margin = 0.05 * (hi - lo);
            lo - margin..hi + margin
        } else {
            lo - 1.0..hi + 1.0
        }
    }
}

/// A tick's label: plain digits (and a decimal point when needed), exponent form beyond 10⁶.
fn tick_label(v: f64) -> String {
    if v != 0.0 && (v.abs() >= 1e6 || v.abs() < 1e-3) {
        return format!("{v:.0e}");
    }
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_owned()
}

/// One series of a [`LineChart`]: points joined in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Its name in the legend.
    pub label: String,
    /// Its colour.
    pub colour: Colour,
    /// Its (x, y) points.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series named `label` in `colour`.
    pub fn new(label: &str, colour: Colour, points: Vec<(f64, f64)>) -> Self {
        Self {
            label: label.into(),
            colour,
            points,
        }
    }
}

/// Series of points on two axes, with a title, axis titles, tick labels and a legend.
#[derive(Debug, Clone, PartialEq)]
pub struct LineChart {
    /// The title, at the top.
    pub title: String,
    /// The horizontal axis.
    pub x: Axis,
    /// The vertical axis.
    pub y: Axis,
    /// The series, drawn in order.
    pub series: Vec<Series>,
}

impl LineChart {
    /// A latency CDF chart: `series` of (latency, fraction at or below) points (see [`cdf`]) on a
    /// log₁₀ latency axis titled `latency_title` and a 0..1 fraction axis.
    pub fn latency_cdf(title: &str, latency_title: &str, series: Vec<Series>) -> Self {
        Self {
            title: title.into(),
            x: Axis::log(latency_title),
            y: Axis::linear("fraction at or below").range(0.0, 1.0),
            series,
        }
    }

    /// Draws the chart, `width × height` pixels.
    pub fn draw(&self, width: u32, height: u32) -> Result<Svg, PlotError> {
        let points = || self.series.iter().flat_map(|s| s.points.iter().copied());
        let x = self.x.span(points().map(|p| p.0));
        let y = self.y.span(points().map(|p| p.1));
        let mut text = String::new();
        {
            let root = SVGBackend::with_string(&mut text, (width, height)).into_drawing_area();
            root.fill(&WHITE)?;
            match (self.x.log, self.y.log) {
                (false, false) => self.plot(&root, x, y)?,
                (true, false) => self.plot(&root, x.log_scale(), y)?,
                (false, true) => self.plot(&root, x, y.log_scale())?,
                (true, true) => self.plot(&root, x.log_scale(), y.log_scale())?,
            }
            root.present()?;
        }
        Ok(Svg(text))
    }

    /// The axes, the series and the legend on `root`, over coordinates `x` and `y`.
    fn plot<DB, X, Y>(&self, root: &DrawingArea<DB, Shift>, x: X, y: Y) -> Result<(), PlotError>
    where
        DB: DrawingBackend,
        DB::ErrorType: 'static,
        X: AsRangedCoord<Value = f64>,
        Y: AsRangedCoord<Value = f64>,
        X::CoordDescType: plotters::coord::ranged1d::ValueFormatter<f64>,
        Y::CoordDescType: plotters::coord::ranged1d::ValueFormatter<f64>,
    {
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, (FONT, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x, y)?;
        chart
            .configure_mesh()
            .x_desc(&self.x.title)
            .y_desc(&self.y.title)
            .x_label_formatter(&|v| tick_label(*v))
            .y_label_formatter(&|v| tick_label(*v))
            .label_style((FONT, 14))
            .draw()?;
        for s in &self.series {
            let colour = rgb(s.colour);
            let points = s
                .points
                .iter()
                .copied()
                .filter(|&(a, b)| self.x.usable(a) && self.y.usable(b));
            chart
                .draw_series(LineSeries::new(points, colour.stroke_width(2)))?
                .label(&s.label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2))
                });
        }
        if !self.series.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.85))
                .border_style(rgb(BLACK))
                .label_font((FONT, 14))
                .draw()?;
        }
        Ok(())
    }
}

/// The cumulative distribution of `histogram` as points (value / `unit`, fraction of the samples
/// at or below it), one per recorded bucket; empty for an empty histogram. With `unit` 1e3 a
/// histogram of nanoseconds plots in microseconds.
pub fn cdf(histogram: &Histogram<u64>, unit: f64) -> Vec<(f64, f64)> {
    if histogram.is_empty() {
        return Vec::new();
    }
    histogram
        .iter_recorded()
        .map(|v| (v.value_iterated_to() as f64 / unit, v.quantile()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether `svg` has a text element reading `label`.
    fn has_text(svg: &str, label: &str) -> bool {
        svg.contains(&format!(">\n{label}\n</text>"))
    }

    /// The colour as SVG writes it.
    fn svg_colour(c: Colour) -> String {
        format!("#{:02X}{:02X}{:02X}", c[0], c[1], c[2])
    }

    #[test]
    fn a_bar_chart_has_a_bar_and_its_texts_per_entry() {
        let bars = [
            Bar {
                fraction: 0.75,
                above: "75 %".into(),
                below: vec!["pick-place".into(), "3/4".into()],
            },
            Bar {
                fraction: f64::NAN,
                above: "—".into(),
                below: vec!["stack".into()],
            },
        ];
        let svg = bar_chart(&bars).unwrap();
        let text = svg.as_str();
        assert!(
            text.starts_with("<svg") && text.contains(&format!("width=\"{}\"", 20 + 2 * BAR_PITCH))
        );
        assert_eq!(
            text.matches(&format!("fill=\"{}\"", svg_colour(PALETTE[0])))
                .count(),
            2,
            "{text}"
        );
        for label in ["75 %", "pick-place", "3/4", "—", "stack"] {
            assert!(has_text(text, label), "{label} missing: {text}");
        }
    }

    #[test]
    fn a_line_chart_has_titles_a_legend_and_a_line_per_series() {
        let chart = LineChart {
            title: "training loss".into(),
            x: Axis::linear("step"),
            y: Axis::log("loss (mse)"),
            series: vec![
                Series::new(
                    "train",
                    PALETTE[0],
                    vec![(0.0, 1.0), (50.0, 0.1), (100.0, 0.01)],
                ),
                // A non-positive value cannot be on a log axis: it is left out, not drawn at -∞.
                Series::new("validation", PALETTE[1], vec![(0.0, 0.0), (100.0, 0.02)]),
            ],
        };
        let text = chart.draw(640, 360).unwrap();
        let text = text.as_str();
        for label in ["training loss", "step", "loss (mse)", "train", "validation"] {
            assert!(has_text(text, label), "{label} missing: {text}");
        }
        for colour in &PALETTE[..2] {
            assert!(
                text.contains(&format!("stroke=\"{}\"", svg_colour(*colour))),
                "no line in {colour:?}"
            );
        }
        assert!(
            has_text(text, "0.1") && has_text(text, "1"),
            "log ticks: {text}"
        );
    }

    #[test]
    fn a_latency_cdf_keeps_its_unit_and_draws_empty_charts() {
        let mut h = Histogram::<u64>::new(3).unwrap();
        for v in [1_000u64, 2_000, 50_000] {
            h.record(v).unwrap();
        }
        let points = cdf(&h, 1e3);
        assert_eq!(points.last().map(|p| p.1), Some(1.0));
        let chart = LineChart::latency_cdf(
            "one hop",
            "latency (µs)",
            vec![Series::new("iceoryx2", PALETTE[0], points)],
        );
        assert!(has_text(
            chart.draw(480, 300).unwrap().as_str(),
            "latency (µs)"
        ));
        let empty = LineChart::latency_cdf("nothing", "latency (ms)", Vec::new());
        assert!(empty.draw(480, 300).is_ok());
        assert!(cdf(&Histogram::<u64>::new(3).unwrap(), 1.0).is_empty());
    }

    #[test]
    fn ticks_read_as_numbers() {
        assert_eq!(tick_label(10_000.0), "10000");
        assert_eq!(tick_label(0.25), "0.25");
        assert_eq!(tick_label(0.0), "0");
        assert_eq!(tick_label(1e7), "1e7");
    }
}
