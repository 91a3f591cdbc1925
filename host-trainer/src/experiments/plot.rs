//! SVG line charts with error bars (plotters' SVG backend: no font or image dependencies).
//! One chart type serves every figure: metric against a swept parameter, one line per method.

use std::path::Path;

use plotters::prelude::*;

use crate::{Error, Result};

/// One line of a chart: `(x, mean, half-width of the error bar)` points.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points in x order.
    pub points: Vec<(f64, f64, f64)>,
    /// Draw dashed (reference lines such as the unshielded policy).
    pub dashed: bool,
}

/// A chart: title, axis labels, lines, an optional marked x value (e.g. the chosen threshold).
#[derive(Debug, Clone)]
pub struct Chart {
    /// Title.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
    /// A vertical marker and its label.
    pub marker: Option<(f64, String)>,
    /// Y range; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
}

const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Write `chart` as an SVG file.
pub fn write_svg(chart: &Chart, path: &Path) -> Result<()> {
    draw(chart, path).map_err(|e| Error::Internal(format!("plot {}: {e}", path.display())))
}

fn draw(chart: &Chart, path: &Path) -> std::result::Result<(), Box<dyn std::error::Error>> {
    let xs = chart.series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    let (x_min, x_max) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
    let (x_min, x_max) = if x_min.is_finite() && x_max > x_min { (x_min, x_max) } else { (0.0, 1.0) };
    let pad = 0.03 * (x_max - x_min);
    let (y_min, y_max) = chart.y_range.unwrap_or_else(|| {
        let ys = chart.series.iter().flat_map(|s| s.points.iter().flat_map(|p| [p.1 - p.2, p.1 + p.2]));
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| (lo.min(y), hi.max(y)));
        if lo.is_finite() && hi > lo { (lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)) } else { (0.0, 1.0) }
    });
    let root = SVGBackend::new(path, (800, 520)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut ctx = ChartBuilder::on(&root)
        .caption(&chart.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d((x_min - pad)..(x_max + pad), y_min..y_max)?;
    ctx.configure_mesh().x_desc(chart.x_label.as_str()).y_desc(chart.y_label.as_str()).draw()?;
    if let Some((x, label)) = &chart.marker {
        let style = ShapeStyle::from(&BLACK.mix(0.6)).stroke_width(1);
        ctx.draw_series(DashedLineSeries::new([(*x, y_min), (*x, y_max)], 4, 4, style))?
            .label(label.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], BLACK.mix(0.6)));
    }
    for (k, s) in chart.series.iter().enumerate() {
        let color = PALETTE[k % PALETTE.len()];
        let style = ShapeStyle::from(&color).stroke_width(2);
        let line = s.points.iter().map(|p| (p.0, p.1));
        let anno = if s.dashed {
            ctx.draw_series(DashedLineSeries::new(line, 8, 5, style))?
        } else {
            ctx.draw_series(LineSeries::new(line, style))?
        };
        anno.label(s.label.as_str()).legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color));
        ctx.draw_series(s.points.iter().map(|p| ErrorBar::new_vertical(p.0, p.1 - p.2, p.1, p.1 + p.2, color, 6)))?;
    }
    ctx.configure_series_labels().border_style(BLACK).background_style(WHITE.mix(0.85)).draw()?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_an_svg_with_every_label() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.svg");
        let chart = Chart {
            title: "Safety".into(),
            x_label: "T".into(),
            y_label: "%".into(),
            series: vec![
                Series { label: "shielded".into(), points: vec![(0.0, 90.0, 2.0), (1.0, 80.0, 3.0)], dashed: false },
                Series { label: "task only".into(), points: vec![(0.0, 20.0, 1.0), (1.0, 20.0, 1.0)], dashed: true },
            ],
            marker: Some((0.5, "chosen T = 0.5".into())),
            y_range: Some((0.0, 100.0)),
        };
        write_svg(&chart, &path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        for label in ["Safety", "shielded", "task only", "chosen T = 0.5"] {
            assert!(text.contains(label), "{label}");
        }
    }
}
