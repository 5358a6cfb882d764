//! PNG plots with plotters: the embedded font, a shared palette and a grid of line-chart
//! panels.
//!
//! The font (DejaVu Sans, `supervisor/assets/`, license next to it) is compiled into the
//! binary and registered as `sans-serif`, so plots never read system fonts. Call
//! [`init_fonts`] (idempotent) before drawing; [`panels_png`] does it.

use plotters::prelude::*;
use plotters::style::FontStyle;
use std::path::Path;
use std::sync::OnceLock;

/// DejaVu Sans, embedded.
pub const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Family name the embedded font is registered under.
pub const FAMILY: &str = "sans-serif";

/// Series colours (colour-blind-safe Okabe–Ito palette without black).
pub const PALETTE: [RGBColor; 7] = [
    RGBColor(0, 114, 178),
    RGBColor(230, 159, 0),
    RGBColor(0, 158, 115),
    RGBColor(213, 94, 0),
    RGBColor(204, 121, 167),
    RGBColor(86, 180, 233),
    RGBColor(240, 228, 66),
];

/// Errors of plotting.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The embedded font cannot be registered.
    #[error("the embedded plot font is invalid")]
    Font,
    /// Drawing or writing the image failed.
    #[error("plot {path}: {detail}")]
    Draw {
        /// The image file.
        path: String,
        /// What failed.
        detail: String,
    },
}

/// Registers the embedded font (once per process).
pub fn init_fonts() -> Result<(), PlotError> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok { Ok(()) } else { Err(PlotError::Font) }
}

/// One line of a panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend label (shown once per label per panel; empty = no legend entry).
    pub label: String,
    /// Colour.
    pub color: RGBColor,
    /// Opacity, 0–1.
    pub alpha: f64,
    /// Line width, pixels.
    pub width: u32,
    /// Points `(x, y)`.
    pub points: Vec<(f64, f64)>,
}

/// One chart of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Caption.
    pub title: String,
    /// X axis label (with unit).
    pub x_label: String,
    /// Y axis label (with unit).
    pub y_label: String,
    /// Lines, drawn in order.
    pub series: Vec<Series>,
}

fn bounds(p: &Panel) -> (f64, f64, f64, f64) {
    let (mut x0, mut x1, mut y0, mut y1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for s in &p.series {
        for &(x, y) in &s.points {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
    }
    if !x0.is_finite() {
        return (0.0, 1.0, 0.0, 1.0);
    }
    let pad = |a: f64, b: f64| {
        let d = ((b - a) * 0.05).max(0.5);
        (a - d, b + d)
    };
    let (x0, x1) = pad(x0, x1);
    let (y0, y1) = pad(y0, y1);
    (x0, x1, y0, y1)
}

/// The error of drawing into `path`.
fn draw_error(path: &Path) -> impl Fn(String) -> PlotError + '_ {
    move |e| PlotError::Draw {
        path: path.display().to_string(),
        detail: e,
    }
}

/// A white PNG canvas of `size` pixels at `path` under `title` (fonts registered).
fn titled_canvas<'a>(
    path: &'a Path,
    title: &str,
    title_px: u32,
    size: (u32, u32),
) -> Result<DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>, PlotError> {
    init_fonts()?;
    let err = draw_error(path);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    root.titled(title, (FAMILY, title_px).into_font())
        .map_err(|e| err(e.to_string()))
}

/// Draws `panels` in a grid of `cols` columns under `title` into a PNG of `size` pixels.
pub fn panels_png(
    path: &Path,
    title: &str,
    cols: usize,
    panels: &[Panel],
    size: (u32, u32),
) -> Result<(), PlotError> {
    let err = draw_error(path);
    let root = titled_canvas(path, title, 26, size)?;
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let areas = root.split_evenly((rows, cols));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let (x0, x1, y0, y1) = bounds(panel);
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, (FAMILY, 18).into_font())
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(52)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc(&panel.x_label)
            .y_desc(&panel.y_label)
            .label_style((FAMILY, 13).into_font())
            .axis_desc_style((FAMILY, 14).into_font())
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        let mut seen: Vec<&str> = Vec::new();
        for s in &panel.series {
            let style = ShapeStyle {
                color: s.color.mix(s.alpha),
                filled: false,
                stroke_width: s.width,
            };
            let drawn = chart
                .draw_series(LineSeries::new(s.points.iter().copied(), style))
                .map_err(|e| err(e.to_string()))?;
            if !s.label.is_empty() && !seen.contains(&s.label.as_str()) {
                seen.push(&s.label);
                let legend = ShapeStyle {
                    color: s.color.to_rgba(),
                    filled: true,
                    stroke_width: 3,
                };
                drawn
                    .label(s.label.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], legend));
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .label_font((FAMILY, 13).into_font())
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// One bar chart of [`bars_png`]: a value per category.
#[derive(Debug, Clone, PartialEq)]
pub struct BarPanel {
    /// Caption.
    pub title: String,
    /// Y axis label (with unit).
    pub y_label: String,
    /// Value of each category (same order as the categories).
    pub values: Vec<f64>,
}

/// Draws one bar chart per panel, one above the other, over the same `categories` (x axis,
/// labelled `x_label`), each bar in its category's palette colour with its value on top.
pub fn bars_png(
    path: &Path,
    title: &str,
    x_label: &str,
    categories: &[String],
    panels: &[BarPanel],
    size: (u32, u32),
) -> Result<(), PlotError> {
    let err = draw_error(path);
    let root = titled_canvas(path, title, 24, size)?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    let n = categories.len().max(1);
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let top = panel
            .values
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max);
        let top = if top > 0.0 { top * 1.15 } else { 1.0 };
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, (FAMILY, 18).into_font())
            .margin(10)
            .x_label_area_size(50)
            .y_label_area_size(60)
            .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0.0f64..top)
            .map_err(|e| err(e.to_string()))?;
        let names = categories.to_vec();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .x_desc(x_label)
            .y_desc(&panel.y_label)
            .label_style((FAMILY, 12).into_font())
            .axis_desc_style((FAMILY, 14).into_font())
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (i, &v) in panel.values.iter().enumerate() {
            if !v.is_finite() {
                continue;
            }
            let x = i as f64;
            let color = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x - 0.35, 0.0), (x + 0.35, v)],
                    color.filled(),
                )))
                .map_err(|e| err(e.to_string()))?;
            let label = if v.fract().abs() < 1e-9 {
                format!("{v:.0}")
            } else {
                format!("{v:.2}")
            };
            chart
                .draw_series(std::iter::once(Text::new(
                    label,
                    (x - 0.2, v + top * 0.06),
                    (FAMILY, 13).into_font(),
                )))
                .map_err(|e| err(e.to_string()))?;
        }
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// What a [`Layer`] draws at its points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mark {
    /// Filled dots of this radius, pixels.
    Dot(u32),
    /// Crosses of this half-size, pixels.
    Cross(u32),
    /// Each point list is a polyline of this width, pixels.
    Line(u32),
}

/// One layer of a [`MapPanel`]: marks in one colour with one legend entry.
#[derive(Debug, Clone, PartialEq)]
pub struct Layer {
    /// Legend label (empty = none).
    pub label: String,
    /// Colour.
    pub color: RGBColor,
    /// Opacity, 0–1.
    pub alpha: f64,
    /// The mark.
    pub mark: Mark,
    /// Point lists (one polyline each for [`Mark::Line`]; otherwise all points are marks).
    pub points: Vec<Vec<(f64, f64)>>,
}

/// A shaded rectangle of a [`MapPanel`] (e.g. a grid cell), with a value in 0–1 that picks
/// its colour on the panel's heat scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeatCell {
    /// Lower corner.
    pub lo: (f64, f64),
    /// Upper corner.
    pub hi: (f64, f64),
    /// Value, 0–1.
    pub value: f64,
}

/// One map of [`maps_png`]: shaded cells under marker layers, in fixed axis ranges.
#[derive(Debug, Clone, PartialEq)]
pub struct MapPanel {
    /// Caption.
    pub title: String,
    /// X axis label (with unit).
    pub x_label: String,
    /// Y axis label (with unit).
    pub y_label: String,
    /// X range.
    pub x_range: (f64, f64),
    /// Y range.
    pub y_range: (f64, f64),
    /// Shaded cells, drawn first.
    pub cells: Vec<HeatCell>,
    /// Legend name of the heat scale (e.g. "Pr(hit)"); empty = no scale in the legend.
    pub heat_label: String,
    /// Layers, drawn in order over the cells.
    pub layers: Vec<Layer>,
}

/// The heat scale: 0 = pale yellow, 1 = dark red.
pub fn heat_color(v: f64) -> RGBColor {
    let v = v.clamp(0.0, 1.0);
    let stops = [
        (255.0, 247.0, 188.0),
        (254.0, 153.0, 41.0),
        (204.0, 36.0, 29.0),
        (103.0, 0.0, 13.0),
    ];
    let x = v * (stops.len() - 1) as f64;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f64;
    let (a, b) = (stops[i], stops[i + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Draws `panels` in a grid of `cols` columns under `title`: cells on the heat scale (by
/// the square root of their value, so that small probabilities stay visible; its legend
/// shows 0.01, 0.1, 0.5 and 1) and marker layers with a legend.
pub fn maps_png(
    path: &Path,
    title: &str,
    cols: usize,
    panels: &[MapPanel],
    size: (u32, u32),
) -> Result<(), PlotError> {
    let err = draw_error(path);
    let root = titled_canvas(path, title, 24, size)?;
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let areas = root.split_evenly((rows, cols));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, (FAMILY, 17).into_font())
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(panel.x_range.0..panel.x_range.1, panel.y_range.0..panel.y_range.1)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc(&panel.x_label)
            .y_desc(&panel.y_label)
            .label_style((FAMILY, 12).into_font())
            .axis_desc_style((FAMILY, 13).into_font())
            .light_line_style(RGBColor(238, 238, 238))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        chart
            .draw_series(
                panel
                    .cells
                    .iter()
                    .map(|c| Rectangle::new([c.lo, c.hi], heat_color(c.value.max(0.0).sqrt()).filled())),
            )
            .map_err(|e| err(e.to_string()))?;
        if !panel.heat_label.is_empty() {
            for v in [0.01, 0.1, 0.5, 1.0] {
                let color = heat_color(f64::sqrt(v));
                chart
                    .draw_series(std::iter::empty::<Rectangle<(f64, f64)>>())
                    .map_err(|e| err(e.to_string()))?
                    .label(format!("{} {v}", panel.heat_label))
                    .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], color.filled()));
            }
        }
        for layer in &panel.layers {
            let color = layer.color.mix(layer.alpha);
            let drawn =
                match layer.mark {
                    Mark::Dot(r) => chart
                        .draw_series(
                            layer
                                .points
                                .iter()
                                .flatten()
                                .map(|&p| Circle::new(p, r, color.filled())),
                        )
                        .map_err(|e| err(e.to_string()))?,
                    Mark::Cross(r) => chart
                        .draw_series(
                            layer
                                .points
                                .iter()
                                .flatten()
                                .map(|&p| Cross::new(p, r, ShapeStyle::from(&color).stroke_width(2))),
                        )
                        .map_err(|e| err(e.to_string()))?,
                    Mark::Line(w) => chart
                        .draw_series(layer.points.iter().map(|line| {
                            PathElement::new(line.clone(), ShapeStyle::from(&color).stroke_width(w))
                        }))
                        .map_err(|e| err(e.to_string()))?,
                };
            if !layer.label.is_empty() {
                let c = layer.color.to_rgba();
                let mark = layer.mark;
                drawn.label(layer.label.clone()).legend(
                    move |(x, y)| -> DynElement<'static, BitMapBackend, (i32, i32)> {
                        match mark {
                            Mark::Line(_) => {
                                PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(3)).into_dyn()
                            }
                            Mark::Cross(_) => Cross::new((x + 7, y), 4, c.stroke_width(2)).into_dyn(),
                            Mark::Dot(_) => Circle::new((x + 7, y), 4, c.filled()).into_dyn(),
                        }
                    },
                );
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .label_font((FAMILY, 12).into_font())
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// One row of [`timeline_png`]: a phase from `start` to `end` (s), labelled.
#[derive(Debug, Clone, PartialEq)]
pub struct Span {
    /// Row name.
    pub name: String,
    /// Start, s.
    pub start: f64,
    /// End, s (= start for an instant).
    pub end: f64,
    /// Text next to the bar (e.g. the measured latency).
    pub note: String,
}

/// A Gantt-style timeline: one row per span, top to bottom, on a time axis labelled
/// `x_label`.
pub fn timeline_png(
    path: &Path,
    title: &str,
    x_label: &str,
    spans: &[Span],
    size: (u32, u32),
) -> Result<(), PlotError> {
    let err = draw_error(path);
    let root = titled_canvas(path, title, 22, size)?;
    let t0 = spans.iter().map(|s| s.start).fold(0.0f64, f64::min);
    // The time axis runs far enough for every note to fit right of its bar: a note of
    // `c` characters (about 7 px each at this font size) after a gap of 1 % of the axis
    // takes the share `f` of the plot's width, so the axis must reach
    // `t0 + (end − t0) / (1 − f)`.
    let plot_px = f64::from(size.0.saturating_sub(190).max(100));
    let t1 = spans
        .iter()
        .map(|s| {
            let f = (0.01 + 7.0 * s.note.chars().count() as f64 / plot_px).min(0.8);
            t0 + (s.end.max(s.start) - t0) / (1.0 - f)
        })
        .fold(1.0f64, f64::max)
        .max(spans.iter().map(|s| s.end.max(s.start)).fold(1.0f64, f64::max) * 1.1);
    let n = spans.len().max(1) as f64;
    let names: Vec<String> = spans.iter().map(|s| s.name.clone()).collect();
    let mut chart = ChartBuilder::on(&root)
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(150)
        .build_cartesian_2d(t0..t1, -0.5f64..(n - 0.5))
        .map_err(|e| err(e.to_string()))?;
    let rows = names.len();
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(rows.max(1))
        .y_label_formatter(&|y| {
            let i = y.round();
            if (y - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < rows {
                names[rows - 1 - i as usize].clone()
            } else {
                String::new()
            }
        })
        .x_desc(x_label)
        .label_style((FAMILY, 13).into_font())
        .axis_desc_style((FAMILY, 14).into_font())
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    let min_w = (t1 - t0) * 0.004;
    for (k, s) in spans.iter().enumerate() {
        let y = (rows - 1 - k) as f64;
        let color = PALETTE[k % PALETTE.len()];
        let end = s.end.max(s.start + min_w);
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(s.start, y - 0.3), (end, y + 0.3)],
                color.filled(),
            )))
            .map_err(|e| err(e.to_string()))?;
        chart
            .draw_series(std::iter::once(Text::new(
                s.note.clone(),
                (end + (t1 - t0) * 0.01, y + 0.15),
                (FAMILY, 13).into_font(),
            )))
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_a_png_with_the_embedded_font() {
        let path = std::env::temp_dir().join(format!("sg-plot-{}.png", std::process::id()));
        let panel = Panel {
            title: "test".into(),
            x_label: "x (m)".into(),
            y_label: "z (m)".into(),
            series: vec![Series {
                label: "line".into(),
                color: PALETTE[0],
                alpha: 1.0,
                width: 2,
                points: vec![(0.0, 0.0), (1.0, 2.0)],
            }],
        };
        panels_png(&path, "title", 2, &[panel.clone(), panel], (400, 200)).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let _ = std::fs::remove_file(&path);
    }
}
