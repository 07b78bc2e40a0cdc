#![doc = include_str!("../README.md")]

use std::path::Path;

use hdrhistogram::Histogram;

/// An RGB colour.
pub type Colour = [u8; 3];

/// Black: text and axes.
pub const BLACK: Colour = [0, 0, 0];
/// The grid lines' grey.
const GRID: Colour = [225, 225, 225];

/// Colours that tell series apart (blue, red, green, orange, purple, brown), in order.
pub const PALETTE: [Colour; 6] = [
    [30, 90, 200],
    [210, 40, 40],
    [40, 150, 60],
    [230, 140, 20],
    [130, 60, 170],
    [120, 80, 40],
];

/// A 3×5 pixel glyph: its rows top to bottom, bit 2 the left column (lower case as capitals;
/// anything else blank).
pub fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '%' => [5, 1, 2, 4, 5],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        '_' => [0, 0, 0, 0, 7],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        ':' => [0, 2, 0, 2, 0],
        '<' => [1, 2, 4, 2, 1],
        '>' => [4, 2, 1, 2, 4],
        '/' => [1, 1, 2, 4, 4],
        '(' => [2, 4, 4, 4, 2],
        ')' => [2, 1, 1, 1, 2],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        _ => [0; 5],
    }
}

/// Where a text's anchor is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Align {
    /// The text starts at the anchor.
    Left,
    /// The text is centred on the anchor.
    Centre,
    /// The text ends at the anchor.
    Right,
}

/// An RGB image being drawn, white to start with; pixels outside it are clipped.
#[derive(Debug, Clone)]
pub struct Canvas {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Canvas {
    /// A white `width × height` canvas.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            rgb: vec![255; (width as usize) * (height as usize) * 3],
        }
    }

    /// Its width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Its height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The colour at (`x`, `y`), `None` outside.
    pub fn pixel(&self, x: u32, y: u32) -> Option<Colour> {
        (x < self.width && y < self.height).then(|| {
            let at = ((y * self.width + x) * 3) as usize;
            [self.rgb[at], self.rgb[at + 1], self.rgb[at + 2]]
        })
    }

    fn set(&mut self, x: i64, y: i64, colour: Colour) {
        if (0..i64::from(self.width)).contains(&x) && (0..i64::from(self.height)).contains(&y) {
            let at = ((y as usize) * self.width as usize + x as usize) * 3;
            self.rgb[at..at + 3].copy_from_slice(&colour);
        }
    }

    /// Fills the pixels `x0..x1 × y0..y1`.
    pub fn fill(&mut self, x0: u32, y0: u32, x1: u32, y1: u32, colour: Colour) {
        for y in y0..y1.min(self.height) {
            for x in x0..x1.min(self.width) {
                self.set(i64::from(x), i64::from(y), colour);
            }
        }
    }

    /// A line from (`x0`, `y0`) to (`x1`, `y1`), `thickness` pixels wide (down and right).
    pub fn line(&mut self, from: (f64, f64), to: (f64, f64), thickness: u32, colour: Colour) {
        let ((x0, y0), (x1, y1)) = (from, to);
        if ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
            return;
        }
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).clamp(1, 1 << 16);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (
                (x0 + (x1 - x0) * t).round() as i64,
                (y0 + (y1 - y0) * t).round() as i64,
            );
            for dy in 0..i64::from(thickness) {
                for dx in 0..i64::from(thickness) {
                    self.set(x + dx, y + dy, colour);
                }
            }
        }
    }

    /// The width of `text` in pixels at `scale` pixels per font pixel.
    pub fn text_width(text: &str, scale: u32) -> u32 {
        (text.chars().count() as u32 * 4).saturating_sub(1) * scale
    }

    /// `text` in the 3×5 font, `scale` pixels per font pixel, its top at `top`, placed on `x` as
    /// `align` says.
    pub fn text(&mut self, text: &str, x: u32, top: u32, scale: u32, align: Align) {
        let width = Self::text_width(text, scale);
        let mut left = match align {
            Align::Left => x,
            Align::Centre => x.saturating_sub(width / 2),
            Align::Right => x.saturating_sub(width),
        };
        for c in text.chars() {
            for (row, bits) in glyph(c).iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        let (px, py) = (left + col * scale, top + row as u32 * scale);
                        self.fill(px, py, px + scale, py + scale, BLACK);
                    }
                }
            }
            left += 4 * scale;
        }
    }

    /// Writes the canvas as an 8-bit RGB PNG.
    pub fn write_png(&self, path: &Path) -> std::io::Result<()> {
        let file = std::fs::File::create(path)?;
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(std::io::Error::other)?;
        writer
            .write_image_data(&self.rgb)
            .map_err(std::io::Error::other)?;
        writer.finish().map_err(std::io::Error::other)
    }
}

/// One bar of a [`bar_chart`].
#[derive(Debug, Clone, PartialEq)]
pub struct Bar {
    /// Its height as a fraction of the plot's, clamped to 0..=1.
    pub fraction: f64,
    /// The text above it.
    pub above: String,
    /// Lines of text under it (13 characters fit).
    pub below: Vec<String>,
}

/// Pixels per bar of a [`bar_chart`] (a 13-character label fits under it).
pub const BAR_PITCH: u32 = 56;

/// One bar per entry of `bars`, in order, 260 pixels high: its text above it, its lines under it.
pub fn bar_chart(bars: &[Bar]) -> Canvas {
    let (w, h) = (20 + BAR_PITCH * bars.len().max(1) as u32, 260u32);
    let (top, base) = (24u32, h - 36);
    let mut canvas = Canvas::new(w, h);
    for (b, bar) in bars.iter().enumerate() {
        let fraction = if bar.fraction.is_finite() {
            bar.fraction.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let x0 = 20 + BAR_PITCH * b as u32 + 8;
        let bar_top = base - (f64::from(base - top) * fraction) as u32;
        canvas.fill(x0, bar_top, x0 + BAR_PITCH - 16, base, PALETTE[0]);
        let centre = x0 + (BAR_PITCH - 16) / 2;
        canvas.text(&bar.above, centre, bar_top - 13, 2, Align::Centre);
        for (i, line) in bar.below.iter().enumerate() {
            let line: String = line.chars().take(13).collect();
            canvas.text(&line, centre, base + 6 + 10 * i as u32, 1, Align::Centre);
        }
    }
    canvas.fill(16, base, w, base + 1, BLACK);
    canvas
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

    /// The axis' span in its own scale (log₁₀ of the values on a log axis) and its ticks (values).
    fn layout(&self, values: impl Iterator<Item = f64>) -> ((f64, f64), Vec<f64>) {
        let scaled = |v: f64| if self.log { v.log10() } else { v };
        let (lo, hi) = match self.range {
            Some((lo, hi)) => (scaled(lo), scaled(hi)),
            None => values
                .filter(|v| self.usable(*v))
                .map(scaled)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                    (lo.min(v), hi.max(v))
                }),
        };
        let (mut lo, mut hi) = if lo.is_finite() && hi.is_finite() {
            (lo, hi)
        } else {
            (0.0, 1.0)
        };
        if self.log {
            if self.range.is_none() {
                (lo, hi) = (lo.floor(), hi.ceil());
            }
            if hi - lo < 1e-9 {
                hi = lo + 1.0;
            }
            let ticks = (lo.ceil() as i32..=hi.floor() as i32)
                .map(|k| 10f64.powi(k))
                .collect();
            return ((lo, hi), ticks);
        }
        if hi - lo < 1e-12 {
            (lo, hi) = (lo - 0.5, hi + 0.5);
        }
        let rough = (hi - lo) / 5.0;
        let decade = 10f64.powf(rough.log10().floor());
        let step = [1.0, 2.0, 5.0, 10.0]
            .iter()
            .map(|m| m * decade)
            .find(|s| *s >= rough)
            .unwrap_or(10.0 * decade);
        if self.range.is_none() {
            (lo, hi) = ((lo / step).floor() * step, (hi / step).ceil() * step);
        }
        let first = (lo / step).ceil() as i64;
        let ticks = (first..)
            .map(|i| i as f64 * step)
            .take_while(|t| *t <= hi + step * 1e-9)
            .collect();
        ((lo, hi), ticks)
    }
}

/// A tick label: short decimals, powers of ten past 10⁴ or under 10⁻² as `1E5`.
fn tick_label(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(0.01..10_000.0).contains(&a) {
        let e = a.log10().round() as i32;
        let m = v / 10f64.powi(e);
        if (m.abs() - 1.0).abs() < 1e-9 {
            return format!("{}E{e}", if v < 0.0 { "-1" } else { "1" });
        }
        return format!("{m:.1}E{e}");
    }
    let s = format!("{v:.2}");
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

/// Series of points on two axes, with a title, tick labels and a legend under the title.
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

/// The plot area's margins: left, top, right, bottom.
const MARGINS: (f64, f64, f64, f64) = (48.0, 44.0, 16.0, 30.0);

impl LineChart {
    /// A latency CDF chart: `series` of (latency, fraction at or below) points (see [`cdf`]) on a
    /// log₁₀ latency axis titled `latency_title` and a 0..1 fraction axis.
    pub fn latency_cdf(title: &str, latency_title: &str, series: Vec<Series>) -> Self {
        Self {
            title: title.into(),
            x: Axis::log(latency_title),
            y: Axis::linear("fraction").range(0.0, 1.0),
            series,
        }
    }

    /// Draws the chart on a `width × height` canvas.
    pub fn draw(&self, width: u32, height: u32) -> Canvas {
        let mut canvas = Canvas::new(width, height);
        let (ml, mt, mr, mb) = MARGINS;
        let (x0, y0, x1, y1) = (ml, mt, f64::from(width) - mr, f64::from(height) - mb);
        let points = || self.series.iter().flat_map(|s| s.points.iter());
        let ((xl, xh), xticks) = self.x.layout(points().map(|p| p.0));
        let ((yl, yh), yticks) = self.y.layout(points().map(|p| p.1));
        let scale = |axis: &Axis, v: f64| if axis.log { v.log10() } else { v };
        let px = |v: f64| x0 + (x1 - x0) * (scale(&self.x, v) - xl) / (xh - xl);
        let py = |v: f64| y1 - (y1 - y0) * (scale(&self.y, v) - yl) / (yh - yl);

        for &t in &xticks {
            let x = px(t);
            canvas.line((x, y0), (x, y1), 1, GRID);
            canvas.text(&tick_label(t), x as u32, y1 as u32 + 4, 1, Align::Centre);
        }
        for &t in &yticks {
            let y = py(t);
            canvas.line((x0, y), (x1, y), 1, GRID);
            canvas.text(
                &tick_label(t),
                x0 as u32 - 4,
                (y as u32).saturating_sub(2),
                1,
                Align::Right,
            );
        }
        canvas.line((x0, y1), (x1, y1), 1, BLACK);
        canvas.line((x0, y0), (x0, y1), 1, BLACK);
        canvas.text(
            &self.x.title,
            (x0 + x1) as u32 / 2,
            y1 as u32 + 14,
            1,
            Align::Centre,
        );
        canvas.text(&self.y.title, 4, y0 as u32 - 10, 1, Align::Left);
        let title_scale = if Canvas::text_width(&self.title, 2) + 8 <= width {
            2
        } else {
            1
        };
        canvas.text(&self.title, width / 2, 4, title_scale, Align::Centre);

        // The legend: a row of colour swatches and labels under the title.
        let mut lx = x0 as u32;
        for s in &self.series {
            canvas.fill(lx, 18 + 1, lx + 8, 18 + 4, s.colour);
            canvas.text(&s.label, lx + 11, 18, 1, Align::Left);
            lx += 11 + Canvas::text_width(&s.label, 1) + 12;
        }

        let inside = |(x, y): (f64, f64)| {
            (x0 - 1.0..=x1 + 1.0).contains(&x) && (y0 - 1.0..=y1 + 1.0).contains(&y)
        };
        for s in &self.series {
            let mut previous: Option<(f64, f64)> = None;
            for &(x, y) in &s.points {
                if !self.x.usable(x) || !self.y.usable(y) {
                    continue;
                }
                let at = (px(x), py(y).clamp(y0, y1));
                if !inside(at) {
                    previous = None;
                    continue;
                }
                canvas.line(previous.unwrap_or(at), at, 2, s.colour);
                previous = Some(at);
            }
        }
        canvas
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

    fn dark_pixels(canvas: &Canvas, x0: u32, x1: u32, y0: u32, y1: u32, colour: Colour) -> usize {
        (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .filter(|&(x, y)| canvas.pixel(x, y) == Some(colour))
            .count()
    }

    #[test]
    fn bars_have_their_height_and_their_labels() {
        let canvas = bar_chart(&[
            Bar {
                fraction: 1.0,
                above: "100%".into(),
                below: vec!["open-hinge".into(), "(3/3)".into()],
            },
            Bar {
                fraction: 0.0,
                above: "0%".into(),
                below: vec!["push".into(), "(0/2)".into()],
            },
        ]);
        assert_eq!((canvas.width(), canvas.height()), (20 + 2 * BAR_PITCH, 260));
        let h = canvas.height();
        for b in 0..2 {
            let x0 = 20 + BAR_PITCH * b;
            assert!(
                dark_pixels(&canvas, x0, x0 + BAR_PITCH, h - 30, h, BLACK) > 20,
                "bar {b} label"
            );
        }
        // The full bar reaches the top with its "100%" above it; the empty one has no blue.
        assert!(dark_pixels(&canvas, 20, 20 + BAR_PITCH, 0, 24, BLACK) > 20);
        assert_eq!(canvas.pixel(20 + 8 + 20, 30), Some(PALETTE[0]));
        let empty = 20 + BAR_PITCH;
        assert_eq!(
            dark_pixels(&canvas, empty, empty + BAR_PITCH, 0, h, PALETTE[0]),
            0
        );
        assert_eq!(glyph('?'), [0; 5]);
    }

    #[test]
    fn a_log_axis_spans_whole_decades_and_ticks_each() {
        let ((lo, hi), ticks) = Axis::log("t").layout([3.0, 250.0, -1.0, f64::NAN].into_iter());
        assert_eq!((lo, hi), (0.0, 3.0));
        assert_eq!(ticks, vec![1.0, 10.0, 100.0, 1000.0]);
        let ((lo, hi), ticks) = Axis::linear("f").range(0.0, 1.0).layout(std::iter::empty());
        assert_eq!((lo, hi), (0.0, 1.0));
        assert_eq!(ticks.len(), 6);
        let ((lo, hi), _) = Axis::linear("v").layout([0.3, 7.2].into_iter());
        assert!(lo <= 0.3 && (7.2..10.0).contains(&hi), "{lo} {hi}");
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick_label(0.2), "0.2");
        assert_eq!(tick_label(100.0), "100");
        assert_eq!(tick_label(1e5), "1E5");
        assert_eq!(tick_label(0.001), "1E-3");
        assert_eq!(tick_label(0.0), "0");
    }

    #[test]
    fn a_series_is_drawn_where_its_points_are() {
        let chart = LineChart {
            title: "latency".into(),
            x: Axis::log("us"),
            y: Axis::linear("fraction").range(0.0, 1.0),
            series: vec![
                Series::new("rising", PALETTE[1], vec![(1.0, 0.0), (1000.0, 1.0)]),
                Series::new("absent", PALETTE[2], vec![(0.0, 0.5), (f64::NAN, 0.5)]),
            ],
        };
        let canvas = chart.draw(400, 240);
        let (x0, y0, x1, y1) = (48, 44, 400 - 16, 240 - 30);
        // The line runs from the bottom-left to the top-right corner of the plot area.
        assert_eq!(canvas.pixel(x0, y1), Some(PALETTE[1]));
        let (mx, my) = ((x0 + x1) / 2, (y0 + y1) / 2);
        assert!(dark_pixels(&canvas, mx - 3, mx + 3, my - 3, my + 3, PALETTE[1]) > 0);
        assert_eq!(
            dark_pixels(&canvas, x0 + 1, x1, y0, y1, PALETTE[2]),
            0,
            "only its legend swatch"
        );
        assert!(dark_pixels(&canvas, 0, 400, 0, 16, BLACK) > 30, "title");
    }

    #[test]
    fn the_cdf_of_a_histogram_rises_to_one() {
        let mut h = Histogram::<u64>::new(3).unwrap();
        assert!(cdf(&h, 1.0).is_empty());
        for v in [1000u64, 2000, 2000, 4000] {
            h.record(v).unwrap();
        }
        let points = cdf(&h, 1e3);
        assert_eq!(points.len(), 3);
        assert!((points[0].0 - 1.0).abs() < 1e-2 && (points[0].1 - 0.25).abs() < 1e-9);
        assert!((points[1].1 - 0.75).abs() < 1e-9);
        assert_eq!(points[2].1, 1.0);
        assert!(points.windows(2).all(|w| w[0].0 < w[1].0));
    }
}
