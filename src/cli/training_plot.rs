//! The training plot of `ridematch results` (`docs/training-<mode>.svg`): the library computes the
//! paired curves ([`ridematch::eval::results::training_plot`]), this draws them — one colour per
//! configuration, one line style per seed.

use anyhow::{ensure, Result};
use plotters::prelude::*;
use ridematch::eval::results::TrainingPlot;
use std::path::Path;

pub fn draw(plot: &TrainingPlot, path: &Path) -> Result<()> {
    let reference_name = &plot.reference_name;
    let (mut x_max, mut y_min, mut y_max) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
    for c in &plot.curves {
        // Skip the first moving-mean points (a handful of episodes) when scaling the axis.
        for &(x, y) in c.points.iter().skip(c.points.len().min(50)) {
            if y.is_finite() {
                x_max = x_max.max(x);
                y_min = y_min.min(y);
                y_max = y_max.max(y);
            }
        }
    }
    y_min = y_min.min(0.0);
    y_max = y_max.max(0.0);
    ensure!(y_min.is_finite(), "no training curve to plot");
    let pad = (y_max - y_min).max(1.0) * 0.05;
    let root = SVGBackend::new(path, (960, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(&plot.title, ("sans-serif", 17))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..x_max, (y_min - pad)..(y_max + pad))?;
    chart
        .configure_mesh()
        .x_desc("environment steps")
        .y_desc(&plot.y_label)
        .draw()?;
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
    ];
    for c in &plot.curves {
        let colour = palette[c.config_index % palette.len()];
        let seed_rank = c.seed_rank;
        let style = colour.stroke_width(2);
        let points = c.points.clone();
        let label = c.label.clone();
        let legend = move |(x, y): (i32, i32)| {
            PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
        };
        if seed_rank == 0 {
            chart
                .draw_series(LineSeries::new(points, style))?
                .label(label)
                .legend(legend);
        } else {
            let (dash, gap) = if seed_rank == 1 { (8, 4) } else { (2, 3) };
            chart
                .draw_series(DashedLineSeries::new(points, dash, gap, style))?
                .label(label)
                .legend(legend);
        }
    }
    chart
        .draw_series(LineSeries::new(
            vec![(0.0, 0.0), (x_max, 0.0)],
            BLACK.mix(0.7).stroke_width(1),
        ))?
        .label(format!("{reference_name} (0)"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.7)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .position(SeriesLabelPosition::UpperRight)
        .draw()?;
    root.present()?;
    Ok(())
}
