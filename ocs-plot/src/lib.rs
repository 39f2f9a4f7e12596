//! SVG line plots for the ocs examples: solver runs and closed-loop logs.
//!
//! Two entry points:
//! - [`line_plot`]: one axis, a few named curves (the offline examples);
//! - [`figure`]: stacked [`Panel`]s over one x axis, each with its own y quantity and unit,
//!   shaded x spans (stance phases, a push), horizontal reference lines (a weight line) and
//!   dashed curves (plans). Every panel's legend sits in a strip right of its axes, so it never
//!   covers data.
#![warn(missing_docs)]

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use thiserror::Error;

/// A plot could not be drawn or written.
#[derive(Debug, Error)]
#[error("plot {path}: {message}")]
pub struct PlotError {
    /// The file.
    pub path: String,
    /// What went wrong.
    pub message: String,
}

/// One named curve.
pub struct Series<'a> {
    /// Legend label.
    pub label: &'a str,
    /// Points `(x, y)`.
    pub points: &'a [(f64, f64)],
}

/// Draws the curves into an SVG file with axes, labels and a legend.
pub fn line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series<'_>],
) -> Result<(), PlotError> {
    let panel = Panel {
        y_label: y_label.to_string(),
        curves: series
            .iter()
            .enumerate()
            .map(|(i, s)| Curve::new(s.label, s.points.to_vec()).color(i))
            .collect(),
        ..Panel::default()
    };
    figure(
        path,
        &Figure {
            title: title.to_string(),
            x_label: x_label.to_string(),
            panels: vec![panel],
            ..Figure::default()
        },
    )
}

/// A figure: panels stacked over one shared x axis.
#[derive(Clone, Debug)]
pub struct Figure {
    /// Title above the panels.
    pub title: String,
    /// The x quantity with its unit, e.g. `t [s]`.
    pub x_label: String,
    /// Panels, top to bottom.
    pub panels: Vec<Panel>,
    /// Pixel width. Default 1000.
    pub width: u32,
    /// Pixel height of one panel. Default 300.
    pub panel_height: u32,
    /// Fixed x range; `None` spans the curves.
    pub x_range: Option<(f64, f64)>,
}

impl Default for Figure {
    fn default() -> Self {
        Self {
            title: String::new(),
            x_label: String::new(),
            panels: Vec::new(),
            width: 1000,
            panel_height: 300,
            x_range: None,
        }
    }
}

/// One axis: one y quantity (label with unit), its curves, shaded spans and reference lines.
#[derive(Clone, Debug, Default)]
pub struct Panel {
    /// The y quantity with its unit, e.g. `roll [°]`.
    pub y_label: String,
    /// Curves.
    pub curves: Vec<Curve>,
    /// Shaded x intervals (behind the curves).
    pub spans: Vec<Span>,
    /// Horizontal reference lines (dashed, black).
    pub hlines: Vec<HLine>,
    /// Equal scale on both axes (an overhead path); the y range grows to match.
    pub equal_aspect: bool,
}

/// A curve of a panel.
#[derive(Clone, Debug)]
pub struct Curve {
    /// Legend label; empty for none (e.g. the 2nd..nth of a family of plans).
    pub label: String,
    /// Points `(x, y)`; non-finite points are skipped in the range.
    pub points: Vec<(f64, f64)>,
    /// Palette index.
    pub color: usize,
    /// Dashed (a plan) or solid (what happened).
    pub dashed: bool,
    /// Line width in pixels. Default 2.
    pub width: u32,
}

impl Curve {
    /// A solid curve of palette colour 0.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            label: label.into(),
            points,
            color: 0,
            dashed: false,
            width: 2,
        }
    }

    /// With palette colour `i`.
    pub fn color(mut self, i: usize) -> Self {
        self.color = i;
        self
    }

    /// Dashed.
    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }

    /// Line width in pixels.
    pub fn width(mut self, w: u32) -> Self {
        self.width = w;
        self
    }
}

/// A shaded x interval, e.g. a stance phase or a push.
#[derive(Clone, Debug)]
pub struct Span {
    /// Start.
    pub x0: f64,
    /// End.
    pub x1: f64,
    /// Legend label (shown once per distinct label); empty for none.
    pub label: String,
    /// Darker shading (a disturbance) instead of the light one (phases).
    pub strong: bool,
}

/// A horizontal reference line, e.g. the robot's weight on a force plot.
#[derive(Clone, Debug)]
pub struct HLine {
    /// Height.
    pub y: f64,
    /// Legend label.
    pub label: String,
}

/// Colours that stay apart on white: blue, red, green, purple, orange, teal, brown, grey.
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(127, 127, 127),
];

/// The palette colour `i` (cyclic).
fn pick(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

const LEGEND_WIDTH: i32 = 210;

/// Draws a [`Figure`] into an SVG file.
pub fn figure(path: &Path, fig: &Figure) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    if fig.panels.is_empty() {
        return Err(err(&"no panels"));
    }
    let mut x_range = (f64::INFINITY, f64::NEG_INFINITY);
    for p in &fig.panels {
        for c in &p.curves {
            for &(x, y) in &c.points {
                if x.is_finite() && y.is_finite() {
                    x_range = (x_range.0.min(x), x_range.1.max(x));
                }
            }
        }
    }
    let (mut x0, mut x1) = fig.x_range.unwrap_or(x_range);
    if !(x0.is_finite() && x1.is_finite()) {
        return Err(err(&"no finite points"));
    }
    if fig.x_range.is_none() && fig.panels.iter().any(|p| p.equal_aspect) {
        // A path (not a time axis) that ends on the frame reads as cut off: leave a margin,
        // as the y range has.
        let pad = (x1 - x0) * 0.05;
        (x0, x1) = (x0 - pad, x1 + pad);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let title_h = if fig.title.is_empty() { 0 } else { 36 };
    let height = title_h + fig.panel_height * fig.panels.len() as u32;
    let root = SVGBackend::new(path, (fig.width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let body = if fig.title.is_empty() {
        root.clone()
    } else {
        root.titled(&fig.title, ("sans-serif", 22))
            .map_err(|e| err(&e))?
    };
    let areas = body.split_evenly((fig.panels.len(), 1));
    for (area, panel) in areas.iter().zip(&fig.panels) {
        draw_panel(area, panel, &fig.x_label, (x0, x1)).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

fn draw_panel(
    area: &DrawingArea<SVGBackend<'_>, Shift>,
    panel: &Panel,
    x_label: &str,
    (x0, x1): (f64, f64),
) -> DrawResult {
    let (w, h) = area.dim_in_pixel();
    let (plot, legend) = area.split_horizontally(w as i32 - LEGEND_WIDTH);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for c in &panel.curves {
        for &(x, y) in &c.points {
            if x.is_finite() && y.is_finite() && x >= x0 && x <= x1 {
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
    }
    for l in &panel.hlines {
        y0 = y0.min(l.y);
        y1 = y1.max(l.y);
    }
    if !(y0.is_finite() && y1.is_finite()) {
        (y0, y1) = (-1.0, 1.0);
    }
    if y1 - y0 < 1e-9 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let pad = (y1 - y0) * 0.05;
    (y0, y1) = (y0 - pad, y1 + pad);
    if panel.equal_aspect {
        // Pixels per unit equal on both axes: widen the y range to the plot's aspect.
        let (pw, ph) = ((w as i32 - LEGEND_WIDTH - 90) as f64, (h as f64 - 45.0));
        let want = (x1 - x0) * ph / pw.max(1.0);
        if want > y1 - y0 {
            let mid = 0.5 * (y0 + y1);
            (y0, y1) = (mid - 0.5 * want, mid + 0.5 * want);
        }
    }
    let mut chart = ChartBuilder::on(&plot)
        .margin(8)
        .x_label_area_size(38)
        .y_label_area_size(72)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(panel.y_label.as_str())
        .light_line_style(WHITE.mix(0.0))
        .draw()?;
    let shade = |strong: bool| {
        if strong {
            RGBColor(120, 120, 120).mix(0.35)
        } else {
            RGBColor(160, 160, 160).mix(0.18)
        }
    };
    chart.draw_series(panel.spans.iter().filter_map(|s| {
        let (a, b) = (s.x0.max(x0), s.x1.min(x1));
        (b > a).then(|| Rectangle::new([(a, y0), (b, y1)], shade(s.strong).filled()))
    }))?;
    for l in &panel.hlines {
        chart.draw_series(DashedLineSeries::new(
            [(x0, l.y), (x1, l.y)],
            6,
            4,
            BLACK.mix(0.7).stroke_width(1),
        ))?;
    }
    for c in &panel.curves {
        let style = pick(c.color).stroke_width(c.width);
        // Break the line at non-finite points.
        for run in c
            .points
            .split(|p| !(p.0.is_finite() && p.1.is_finite()))
            .filter(|r| r.len() > 1)
        {
            if c.dashed {
                chart.draw_series(DashedLineSeries::new(run.iter().copied(), 5, 4, style))?;
            } else {
                chart.draw_series(LineSeries::new(run.iter().copied(), style))?;
            }
        }
    }
    // Legend, right of the axes.
    let font = ("sans-serif", 14).into_font();
    let mut y = 18;
    let mut seen: Vec<&str> = Vec::new();
    for s in &panel.spans {
        if s.label.is_empty() || seen.contains(&s.label.as_str()) {
            continue;
        }
        seen.push(&s.label);
        legend.draw(&Rectangle::new(
            [(6, y - 6), (30, y + 6)],
            shade(s.strong).filled(),
        ))?;
        legend.draw(&Text::new(s.label.as_str(), (36, y - 7), font.clone()))?;
        y += 20;
    }
    for l in &panel.hlines {
        for k in 0..3 {
            legend.draw(&PathElement::new(
                vec![(6 + 9 * k, y), (12 + 9 * k, y)],
                BLACK.mix(0.7).stroke_width(1),
            ))?;
        }
        legend.draw(&Text::new(l.label.as_str(), (36, y - 7), font.clone()))?;
        y += 20;
    }
    for c in &panel.curves {
        if c.label.is_empty() {
            continue;
        }
        let style = pick(c.color).stroke_width(c.width);
        if c.dashed {
            for k in 0..3 {
                legend.draw(&PathElement::new(
                    vec![(6 + 9 * k, y), (12 + 9 * k, y)],
                    style,
                ))?;
            }
        } else {
            legend.draw(&PathElement::new(vec![(6, y), (30, y)], style))?;
        }
        legend.draw(&Text::new(c.label.as_str(), (36, y - 7), font.clone()))?;
        y += 20;
    }
    Ok(())
}

/// One group of a [`bar_chart`]: a legend label and one value per category.
pub struct BarGroup<'a> {
    /// Legend label.
    pub label: &'a str,
    /// One value per category (non-finite values draw no bar).
    pub values: &'a [f64],
}

/// A grouped bar chart into an SVG file: one cluster per category, one bar per group in it
/// (e.g. the time of each solver phase, one bar per configuration), a y axis from zero and a
/// legend right of the axes.
pub fn bar_chart(
    path: &Path,
    title: &str,
    y_label: &str,
    categories: &[&str],
    groups: &[BarGroup<'_>],
) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    if categories.is_empty() || groups.is_empty() {
        return Err(err(&"no categories or no groups"));
    }
    if let Some(g) = groups.iter().find(|g| g.values.len() != categories.len()) {
        return Err(err(&format!(
            "group `{}` has {} values for {} categories",
            g.label,
            g.values.len(),
            categories.len()
        )));
    }
    let top = groups
        .iter()
        .flat_map(|g| g.values.iter().copied())
        .filter(|v| v.is_finite())
        .fold(0.0_f64, f64::max);
    let top = if top > 0.0 { top * 1.1 } else { 1.0 };
    let draw = || -> DrawResult {
        let root = SVGBackend::new(path, (900, 420)).into_drawing_area();
        root.fill(&WHITE)?;
        let body = if title.is_empty() {
            root.clone()
        } else {
            root.titled(title, ("sans-serif", 22))?
        };
        let (w, _) = body.dim_in_pixel();
        let (plot, legend) = body.split_horizontally(w as i32 - LEGEND_WIDTH);
        let n = categories.len() as f64;
        let mut chart = ChartBuilder::on(&plot)
            .margin(8)
            .x_label_area_size(38)
            .y_label_area_size(72)
            .build_cartesian_2d(0.0..n, 0.0..top)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_desc(y_label)
            .light_line_style(WHITE.mix(0.0))
            .draw()?;
        let width = 0.8 / groups.len() as f64;
        for (gi, g) in groups.iter().enumerate() {
            chart.draw_series(g.values.iter().enumerate().filter_map(|(ci, &v)| {
                let x = ci as f64 + 0.1 + gi as f64 * width;
                v.is_finite()
                    .then(|| Rectangle::new([(x, 0.0), (x + width * 0.9, v)], pick(gi).filled()))
            }))?;
        }
        let font = ("sans-serif", 14).into_font();
        for (ci, name) in categories.iter().enumerate() {
            let (px, py) = chart.backend_coord(&(ci as f64 + 0.5, 0.0));
            let (ox, oy) = plot.get_base_pixel();
            let at = (px - ox - 4 * name.chars().count() as i32, py - oy + 8);
            plot.draw(&Text::new(name.to_string(), at, font.clone()))?;
        }
        for (gi, g) in groups.iter().enumerate() {
            let y = 18 + 22 * gi as i32;
            legend.draw(&Rectangle::new(
                [(6, y - 6), (26, y + 6)],
                pick(gi).filled(),
            ))?;
            legend.draw(&Text::new(g.label.to_string(), (32, y - 8), font.clone()))?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| err(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bar_chart_names_its_categories_and_groups_and_refuses_ragged_data() {
        let dir = std::env::temp_dir().join(format!("ocs-plot-bars-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bars.svg");
        let cats = ["forward", "LQ", "backward"];
        bar_chart(
            &path,
            "phases",
            "time [ms]",
            &cats,
            &[
                BarGroup {
                    label: "SLQ, 1 thread",
                    values: &[1.0, 4.0, 2.5],
                },
                BarGroup {
                    label: "FastSLQ, 2 threads",
                    values: &[1.0, f64::NAN, 1.5],
                },
            ],
        )
        .unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        for s in cats
            .iter()
            .chain(&["SLQ, 1 thread", "FastSLQ, 2 threads", "time [ms]"])
        {
            assert!(svg.contains(s), "{s} missing");
        }
        // 5 finite bars + 2 legend swatches, each a filled rect.
        assert!(svg.matches("<rect").count() >= 7);
        let ragged = bar_chart(
            &path,
            "",
            "y",
            &cats,
            &[BarGroup {
                label: "short",
                values: &[1.0],
            }],
        );
        assert!(ragged.unwrap_err().to_string().contains("1 values for 3"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_figure_with_every_element_is_written() {
        let dir = std::env::temp_dir().join(format!("ocs-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("fig.svg");
        let pts: Vec<(f64, f64)> = (0..50)
            .map(|k| (k as f64 * 0.1, (k as f64).sin()))
            .collect();
        let mut broken = pts.clone();
        broken[10].1 = f64::NAN;
        let fig = Figure {
            title: "test".into(),
            x_label: "t [s]".into(),
            panels: vec![
                Panel {
                    y_label: "a [m]".into(),
                    curves: vec![
                        Curve::new("actual", pts.clone()),
                        Curve::new("plan", broken).color(1).dashed(),
                    ],
                    spans: vec![Span {
                        x0: 1.0,
                        x1: 2.0,
                        label: "stance".into(),
                        strong: false,
                    }],
                    hlines: vec![HLine {
                        y: 0.5,
                        label: "weight".into(),
                    }],
                    equal_aspect: false,
                },
                Panel {
                    y_label: "b [N]".into(),
                    curves: vec![Curve::new("b", pts)],
                    equal_aspect: true,
                    ..Panel::default()
                },
            ],
            ..Figure::default()
        };
        figure(&path, &fig).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.contains("weight") && svg.contains("stance") && svg.contains("plan"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn no_panels_is_an_error_not_a_panic() {
        let path = std::env::temp_dir().join("ocs-plot-none.svg");
        assert!(figure(&path, &Figure::default()).is_err());
    }
}
