//! Heat maps: a 2-D grid of values drawn under a [`Plot`]'s axes and series, with a colour bar.

use image::{Rgb, RgbImage};
use ndarray::Array2;

use super::{bar, fill_rect, Area, Plot};
use crate::io::colormap::Colormap;

/// Colour of cells without a value (NaN).
const NO_DATA: Rgb<u8> = Rgb([215, 215, 215]);
/// Gap between the plot area and the colour bar (px).
const BAR_GAP: i64 = 16;

/// A grid of values covering a rectangle of the data plane.
#[derive(Debug, Clone, PartialEq)]
pub struct HeatLayer {
    /// Values: rows along y (row 0 at `y_range.0`), columns along x (column 0 at `x_range.0`); NaN cells are
    /// drawn light grey (no data).
    pub values: Array2<f64>,
    /// Data x of the grid's left and right outer edges.
    pub x_range: (f64, f64),
    /// Data y of the grid's bottom and top outer edges.
    pub y_range: (f64, f64),
    /// Colour map from the low to the high end of the value range.
    pub colormap: Colormap,
    /// Values mapped to the ends of the colour map; `None`: the finite values' minimum and maximum.
    pub value_range: Option<(f64, f64)>,
    /// Label of the colour bar, with its unit (e.g. `map error [nm]`).
    pub label: String,
}

impl HeatLayer {
    /// The values mapped to the colour map's ends (a degenerate range widened to ±1 % or ±1).
    fn range(&self) -> (f64, f64) {
        let (lo, hi) = self.value_range.unwrap_or_else(|| {
            self.values
                .iter()
                .filter(|v| v.is_finite())
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                })
        });
        if !(lo.is_finite() && hi.is_finite()) {
            return (0.0, 1.0);
        }
        if hi > lo {
            (lo, hi)
        } else {
            let d = if lo == 0.0 { 1.0 } else { 0.01 * lo.abs() };
            (lo - d, hi + d)
        }
    }

    fn color(&self, v: f64, (lo, hi): (f64, f64)) -> Rgb<u8> {
        if !v.is_finite() {
            return NO_DATA;
        }
        let c = self.colormap.rgb((v - lo) / (hi - lo));
        Rgb(c.map(|x| (x * 255.0).round() as u8))
    }

    /// Width (px) the colour bar with its tick labels and label takes right of the plot area.
    pub(super) fn bar_width(&self) -> u32 {
        let (lo, hi) = self.range();
        (BAR_GAP + bar::width(bar::labels_width(&bar::ticks(lo, hi))) + 4) as u32
    }

    /// Fill the plot area with the grid's colours (cells outside the grid are left as they are).
    pub(super) fn fill(&self, img: &mut RgbImage, area: &Area) {
        let (ny, nx) = self.values.dim();
        if nx == 0 || ny == 0 {
            return;
        }
        let range = self.range();
        let (x0, x1) = self.x_range;
        let (y0, y1) = self.y_range;
        for py in area.py0.ceil() as i64..=area.py1.floor() as i64 {
            for px in area.px0.ceil() as i64..=area.px1.floor() as i64 {
                let x =
                    area.x0 + (px as f64 - area.px0) / (area.px1 - area.px0) * (area.x1 - area.x0);
                let y =
                    area.y0 + (area.py1 - py as f64) / (area.py1 - area.py0) * (area.y1 - area.y0);
                let u = (x - x0) / (x1 - x0) * nx as f64;
                let v = (y - y0) / (y1 - y0) * ny as f64;
                if !(u >= 0.0 && v >= 0.0 && u < nx as f64 && v < ny as f64) {
                    continue;
                }
                let c = self.color(self.values[[v as usize, u as usize]], range);
                fill_rect(img, px, py, 1, 1, c);
            }
        }
    }

    /// Draw the colour bar right of the plot area (`area.px1`), spanning its height, with ticks and label.
    pub(super) fn draw_bar(&self, img: &mut RgbImage, area: &Area) {
        let (lo, hi) = self.range();
        let ticks = bar::ticks(lo, hi);
        bar::draw(
            img,
            area.px1.round() as i64 + BAR_GAP,
            (area.py0.round() as i64, area.py1.round() as i64),
            (lo, hi),
            |t| self.color(lo + t * (hi - lo), (lo, hi)),
            &ticks,
            bar::labels_width(&ticks),
            &self.label,
        );
    }
}

/// Render `plot` (title, axis labels, series drawn on top) over the heat map `heat`, with a colour bar on
/// the right; the axes span the grid's extent.
pub fn render_heat_map(plot: &Plot, heat: &HeatLayer, width: u32, height: u32) -> RgbImage {
    super::render_layers(plot, Some(heat), width, height)
}
