//! A 2-D scatter coloured by class (the t-SNE maps), axes to one scale, legend beside the plot.

use super::lines::tick;
use super::{color, err, Figure, FAMILY};
use plotters::coord::Shift;
use plotters::prelude::*;

pub struct Scatter {
    pub title: String,
    /// (x, y, class index into `classes`).
    pub points: Vec<(f64, f64, usize)>,
    pub classes: Vec<String>,
}

const LEGEND_WIDTH: u32 = 200;

impl Figure for Scatter {
    fn size(&self) -> (u32, u32) {
        (660 + LEGEND_WIDTH, 700)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
        let (plot, legend) = root.split_horizontally(self.size().0 - LEGEND_WIDTH);
        let (x, y) = square_ranges(&self.points);
        let mut chart = ChartBuilder::on(&plot)
            .caption(&self.title, (FAMILY, 20))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(x, y)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .label_style((FAMILY, 13))
            .light_line_style(RGBColor(242, 242, 242))
            .draw()
            .map_err(err)?;
        for k in 0..self.classes.len() {
            let c = color(k);
            let pts = self.points.iter().filter(|p| p.2 == k).map(|p| Circle::new((p.0, p.1), 3, c.mix(0.75).filled()));
            chart.draw_series(pts).map_err(err)?;
        }
        // Drawn by hand beside the plot, where it cannot cover points.
        let text = (FAMILY, 16).into_text_style(&legend);
        for (k, name) in self.classes.iter().enumerate() {
            let y = 60 + 26 * k as i32;
            legend.draw(&Circle::new((14, y), 6, color(k).filled())).map_err(err)?;
            legend.draw_text(name, &text, (28, y - 10)).map_err(err)?;
        }
        Ok(())
    }
}

/// x and y ranges of equal span around the data, so distances read the same in both directions.
fn square_ranges(points: &[(f64, f64, usize)]) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
    let bounds = |f: fn(&(f64, f64, usize)) -> f64| {
        points.iter().map(f).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)))
    };
    let ((x0, x1), (y0, y1)) = (bounds(|p| p.0), bounds(|p| p.1));
    if !(x0.is_finite() && y0.is_finite()) {
        return (-1.0..1.0, -1.0..1.0);
    }
    let half = 0.55 * (x1 - x0).max(y1 - y0).max(1e-9);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    ((cx - half)..(cx + half), (cy - half)..(cy + half))
}
