//! Plot helpers shared by the experiment figures: the font, and mean with min-max band curves.
use anyhow::{bail, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

/// Fonts tried for labels (Debian's fonts-dejavu-core, installed by scripts/setup.sh).
const FONTS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Registers a TTF as "sans-serif" (plotters has no built-in font with `ab_glyph`).
pub fn load_font() -> Result<()> {
    for f in FONTS {
        if let Ok(bytes) = std::fs::read(f) {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return Ok(());
            }
        }
    }
    bail!("no font for the plot labels: install fonts-dejavu-core (scripts/setup.sh does)")
}

/// One labelled group of curves (one curve per seed), drawn as mean and min-max band.
pub struct Group {
    pub label: String,
    /// Per seed: (x, y) points.
    pub curves: Vec<Vec<(f64, f64)>>,
}

/// Mean, min and max over the curves of a group at the x values all curves share.
pub fn aggregate(curves: &[Vec<(f64, f64)>]) -> Vec<(f64, f64, f64, f64)> {
    let Some(first) = curves.first() else {
        return vec![];
    };
    first
        .iter()
        .filter_map(|&(x, _)| {
            let ys: Vec<f64> = curves
                .iter()
                .filter_map(|c| c.iter().find(|p| p.0 == x).map(|p| p.1))
                .collect();
            if ys.len() < curves.len() {
                return None;
            }
            let mean = ys.iter().sum::<f64>() / ys.len() as f64;
            let lo = ys.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            Some((x, mean, lo, hi))
        })
        .collect()
}

/// Colour of group `i` (fixed order, so a method keeps its colour across figures).
pub fn color(i: usize) -> RGBColor {
    const C: [RGBColor; 6] = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
    ];
    C[i % C.len()]
}

/// Draws groups as mean lines with min-max bands into `area`.
pub fn draw_groups(
    area: &DrawingArea<BitMapBackend, Shift>,
    groups: &[Group],
    title: &str,
    xlabel: &str,
    ylabel: &str,
    y_range: Option<(f64, f64)>,
) -> Result<()> {
    let pts = groups.iter().flat_map(|g| g.curves.iter().flatten());
    let (mut x1, mut y0, mut y1) = (1e-9f64, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts {
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !y0.is_finite() {
        (y0, y1) = (0.0, 1.0);
    }
    if y1 - y0 < 1e-9 {
        y1 = y0 + 1.0;
    }
    let (y0, y1) = y_range.unwrap_or((y0 - 0.05 * (y1 - y0), y1 + 0.05 * (y1 - y0)));
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x1 * 1.02, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc(xlabel)
        .y_desc(ylabel)
        .label_style(("sans-serif", 14))
        .draw()?;
    for (i, g) in groups.iter().enumerate() {
        let c = color(i);
        let agg = aggregate(&g.curves);
        if g.curves.len() > 1 {
            let mut band: Vec<(f64, f64)> = agg.iter().map(|p| (p.0, p.3)).collect();
            band.extend(agg.iter().rev().map(|p| (p.0, p.2)));
            chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.18).filled())))?;
        }
        let name = format!("{} (n={})", g.label, g.curves.len());
        chart
            .draw_series(LineSeries::new(
                agg.iter().map(|p| (p.0, p.1)),
                c.stroke_width(2),
            ))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    Ok(())
}
