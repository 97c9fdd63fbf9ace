//! A minimal PNG plotter for diagnostic figures: line and scatter plots, and grey-scale image panels.
//!
//! CKM writes a few diagnostic figures (`ckm calibration plots`) and must not pull in a plotting stack for
//! them, so this module draws directly into an [`image::RgbImage`]:
//!
//! * [`Plot`] holds a title, axis labels and a list of [`Series`] (data coordinates, any unit). Each series is
//!   drawn as a polyline ([`Style::Line`]) or as filled markers ([`Style::Points`]) in its own colour.
//!   Non-finite points (NaN, ±∞) are skipped; in a line they break the line, so one series can hold many
//!   separate segments (e.g. residual vectors) separated by a NaN point.
//! * [`render`] lays out the figure: title on top, y label written bottom-to-top on the left, x label below,
//!   axes with "nice" ticks (steps of 1, 2 or 5 × 10ᵏ, [`nice_ticks`]) and light grid lines, and a legend in
//!   the top-right corner of the plot area listing every series with a non-empty name.
//!   The axis ranges are the finite data's bounding box plus a 4 % margin; a degenerate range (one value)
//!   is widened to ±1 (or ±10 % of the value).
//! * [`render_heat_map`] draws a [`Plot`] over a [`HeatLayer`] (a grid of values in a colour map) with a
//!   colour bar with ticks and its label on the right.
//! * [`grey_panels`] puts 2D arrays (rows = y, cols = x, e.g. PSFs) side by side as grey-scale images,
//!   linearly or log-scaled, each magnified by an integer factor and captioned.
//! * [`render_heatmap`] draws a value over a grid of two parameters with a colour bar ([`Heatmap`]), and
//!   [`tile`] puts several figures into one image.
//! * [`save_png`] / [`save_image_png`] encode to PNG and write atomically ([`crate::util::write_atomic`]).
//!
//! Text uses a built-in 5×8 bitmap font (printable ASCII plus `µ`, `σ`, `²`, `·`, `−`, `×`); other
//! characters are drawn as blanks. Image coordinates: pixel (x, y) with y down; data y grows upwards.
//!
//! ```
//! use ckm::io::plot::{render, Plot, Series, Style};
//! let p = Plot {
//!     title: "demo".into(),
//!     x_label: "z [nm]".into(),
//!     y_label: "d [nm]".into(),
//!     series: vec![Series {
//!         name: "line".into(),
//!         points: vec![(0.0, 0.0), (1.0, 1.0)],
//!         style: Style::Line,
//!         color: [200, 0, 0],
//!     }],
//! };
//! let img = render(&p, 400, 300);
//! assert_eq!(img.dimensions(), (400, 300));
//! ```

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use ndarray::ArrayView2;

mod bar;
mod font;
mod heat;
mod heatmap;

pub(crate) use font::draw_text;
use font::{draw_text_up, text_width};
pub use heat::{render_heat_map, HeatLayer};
pub use heatmap::{render_heatmap, tile, Heatmap};

/// Errors writing figures.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlotError {
    /// The PNG encoder failed.
    #[error("PNG encoding failed: {0}")]
    Encode(String),
    /// The file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// Destination.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// A 2 px polyline through the points in order; a non-finite point breaks the line.
    Line,
    /// A filled disc (radius 2.5 px) at each point.
    Points,
}

/// One data series (coordinates in the plot's data units).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text; empty = not listed in the legend.
    pub name: String,
    /// (x, y) points in data units; non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
    /// Line or markers.
    pub style: Style,
    /// sRGB colour.
    pub color: [u8; 3],
}

/// A line / scatter plot.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Plot {
    /// Title drawn above the plot area.
    pub title: String,
    /// Label of the horizontal axis (with its unit, e.g. `z [nm]`).
    pub x_label: String,
    /// Label of the vertical axis.
    pub y_label: String,
    /// The series, drawn in order (later ones on top).
    pub series: Vec<Series>,
}

/// Default figure size of [`save_png`] (px).
pub const DEFAULT_SIZE_PX: (u32, u32) = (900, 600);

/// Smallest figure side [`render`] produces (px); smaller requests are enlarged to this.
pub const MIN_SIDE_PX: u32 = 160;

/// Largest figure side [`render`] produces (px); larger requests are reduced to this.
pub const MAX_SIDE_PX: u32 = 8192;

/// A qualitative palette (Okabe–Ito, colour-blind safe) for series colours.
pub const PALETTE: [[u8; 3]; 8] = [
    [0, 114, 178],
    [213, 94, 0],
    [0, 158, 115],
    [204, 121, 167],
    [230, 159, 0],
    [86, 180, 233],
    [120, 120, 120],
    [0, 0, 0],
];

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
/// Font scale (each glyph pixel is `S × S` image pixels).
const S: u32 = 2;
/// Glyph advance (px) at scale 1.
pub(super) const ADV: u32 = 6;
/// Glyph height (px) at scale 1 (including the descender row).
pub(super) const GH: u32 = 8;

/// "Nice" tick positions covering `[lo, hi]`: multiples of a step of 1, 2 or 5 × 10ᵏ chosen so that there
/// are at most `max_ticks` (≥ 2) ticks inside the interval. Returns an empty list for a non-finite or empty
/// interval.
pub fn nice_ticks(lo: f64, hi: f64, max_ticks: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return Vec::new();
    }
    let step = nice_step(lo, hi, max_ticks);
    if !(step.is_finite() && step > 0.0) {
        return Vec::new();
    }
    // A little slack so that rounding in `lo / step` does not drop a tick sitting on an end.
    let first = (lo / step - 1e-9).ceil();
    let last = (hi / step + 1e-9).floor();
    let n = (last - first) as i64 + 1;
    if !(1..=10_000).contains(&n) {
        return Vec::new();
    }
    (0..n)
        .map(|k| {
            let v = (first + k as f64) * step;
            // Avoid "-0".
            if v == 0.0 {
                0.0
            } else {
                v
            }
        })
        .collect()
}

/// The 1-2-5 step of [`nice_ticks`].
fn nice_step(lo: f64, hi: f64, max_ticks: usize) -> f64 {
    let max_ticks = max_ticks.max(2) as f64;
    let raw = (hi - lo) / (max_ticks - 1.0);
    let mag = 10f64.powf(raw.log10().floor());
    for m in [1.0, 2.0, 5.0, 10.0] {
        let step = m * mag;
        // Number of multiples of `step` inside [lo, hi].
        let count = (hi / step + 1e-9).floor() - (lo / step - 1e-9).ceil() + 1.0;
        if count <= max_ticks {
            return step;
        }
    }
    20.0 * mag
}

/// Tick label for value `v` on an axis with tick step `step`: as many decimals as the step needs, or an
/// exponent form for very large or very small magnitudes.
pub fn tick_label(v: f64, step: f64) -> String {
    if !v.is_finite() {
        return String::new();
    }
    let a = v.abs().max(step.abs());
    if a >= 1e6 || (step.abs() < 1e-4 && step != 0.0) {
        return format!("{v:.1e}");
    }
    let decimals = if step > 0.0 {
        (-step.log10().floor()).max(0.0) as usize
    } else {
        0
    };
    format!("{v:.decimals$}")
}

/// The data range of one axis: finite bounding box, widened when degenerate, plus a 4 % margin.
fn axis_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    if hi - lo <= 1e-12 * lo.abs().max(hi.abs()) || hi <= lo {
        let w = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        return (lo - w, hi + w);
    }
    let m = 0.04 * (hi - lo);
    (lo - m, hi + m)
}

/// Render `plot` into a `width × height` RGB image (each side clamped to [`MIN_SIDE_PX`]…[`MAX_SIDE_PX`]).
pub fn render(plot: &Plot, width: u32, height: u32) -> RgbImage {
    render_layers(plot, None, width, height)
}

/// [`render`], over a heat map when `heat` is given (axes = the grid's extent, colour bar on the right).
fn render_layers(plot: &Plot, heat: Option<&HeatLayer>, width: u32, height: u32) -> RgbImage {
    let (w, h) = (
        width.clamp(MIN_SIDE_PX, MAX_SIDE_PX),
        height.clamp(MIN_SIDE_PX, MAX_SIDE_PX),
    );
    let mut img = RgbImage::from_pixel(w, h, WHITE);
    let pts = || {
        plot.series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|p| p.0.is_finite() && p.1.is_finite())
    };
    let ((x0, x1), (y0, y1)) = match heat {
        Some(hm) => (hm.x_range, hm.y_range),
        None => (
            axis_range(pts().map(|p| p.0)),
            axis_range(pts().map(|p| p.1)),
        ),
    };
    let xt = nice_ticks(x0, x1, 8);
    let yt = nice_ticks(y0, y1, 7);
    let xstep = if xt.len() > 1 { xt[1] - xt[0] } else { x1 - x0 };
    let ystep = if yt.len() > 1 { yt[1] - yt[0] } else { y1 - y0 };
    let ylabels: Vec<String> = yt.iter().map(|&v| tick_label(v, ystep)).collect();
    let ylab_w = ylabels.iter().map(|s| text_width(s, S)).max().unwrap_or(0);

    // Layout: [y label][tick labels][axis] ... plot ... [margin].
    let line_h = GH * S;
    let left = (4 + line_h + 6 + ylab_w + 8).min(w / 2);
    let right = 20 + heat.map_or(0, HeatLayer::bar_width);
    let top = if plot.title.is_empty() {
        12
    } else {
        line_h + 16
    };
    let bottom = (line_h * 2 + 20).min(h / 2);
    let (px0, px1) = (left, w.saturating_sub(right).max(left + 1));
    let (py0, py1) = (top.min(h / 2), h.saturating_sub(bottom).max(top + 1));
    let area = Area {
        px0: px0 as f64,
        px1: px1 as f64,
        py0: py0 as f64,
        py1: py1 as f64,
        x0,
        x1,
        y0,
        y1,
    };

    if let Some(hm) = heat {
        hm.fill(&mut img, &area);
        hm.draw_bar(&mut img, &area);
    }

    // Grid, ticks and tick labels.
    for (&v, lab) in yt.iter().zip(&ylabels) {
        let (_, py) = area.to_px(x0, v);
        let py = py.round() as i64;
        if heat.is_none() {
            hline(&mut img, px0 as i64, px1 as i64, py, GRID);
        }
        hline(&mut img, px0 as i64 - 5, px0 as i64, py, BLACK);
        let tw = text_width(lab, S) as i64;
        draw_text(
            &mut img,
            px0 as i64 - 8 - tw,
            py - (7 * S / 2) as i64,
            lab,
            S,
            BLACK,
        );
    }
    for &v in &xt {
        let (px, _) = area.to_px(v, y0);
        let px = px.round() as i64;
        if heat.is_none() {
            vline(&mut img, px, py0 as i64, py1 as i64, GRID);
        }
        vline(&mut img, px, py1 as i64, py1 as i64 + 5, BLACK);
        let lab = tick_label(v, xstep);
        let tw = text_width(&lab, S) as i64;
        draw_text(&mut img, px - tw / 2, py1 as i64 + 9, &lab, S, BLACK);
    }
    // Frame.
    hline(&mut img, px0 as i64, px1 as i64, py0 as i64, BLACK);
    hline(&mut img, px0 as i64, px1 as i64, py1 as i64, BLACK);
    vline(&mut img, px0 as i64, py0 as i64, py1 as i64, BLACK);
    vline(&mut img, px1 as i64, py0 as i64, py1 as i64, BLACK);

    // Labels and title.
    let tw = text_width(&plot.title, S) as i64;
    draw_text(&mut img, (w as i64 - tw) / 2, 6, &plot.title, S, BLACK);
    let tw = text_width(&plot.x_label, S) as i64;
    draw_text(
        &mut img,
        (px0 + px1) as i64 / 2 - tw / 2,
        py1 as i64 + 9 + line_h as i64 + 4,
        &plot.x_label,
        S,
        BLACK,
    );
    let tw = text_width(&plot.y_label, S) as i64;
    draw_text_up(
        &mut img,
        4,
        (py0 + py1) as i64 / 2 + tw / 2,
        &plot.y_label,
        S,
        BLACK,
    );

    // Series.
    for s in &plot.series {
        let c = Rgb(s.color);
        match s.style {
            Style::Line => {
                let mut prev: Option<(f64, f64)> = None;
                for &(x, y) in &s.points {
                    if !(x.is_finite() && y.is_finite()) {
                        prev = None;
                        continue;
                    }
                    let p = area.to_px(x, y);
                    if let Some(q) = prev {
                        thick_line(&mut img, &area, q, p, c);
                    } else {
                        disc(&mut img, &area, p, 1.0, c);
                    }
                    prev = Some(p);
                }
            }
            Style::Points => {
                for &(x, y) in &s.points {
                    if x.is_finite() && y.is_finite() {
                        disc(&mut img, &area, area.to_px(x, y), 2.5, c);
                    }
                }
            }
        }
    }

    draw_legend(&mut img, plot, &area);
    img
}

/// Legend box in the corner of the plot area that covers the fewest data points (top-right on ties).
fn draw_legend(img: &mut RgbImage, plot: &Plot, area: &Area) {
    let named: Vec<&Series> = plot.series.iter().filter(|s| !s.name.is_empty()).collect();
    if named.is_empty() {
        return;
    }
    let row_h = (GH * S + 4) as i64;
    let sample_w = 24i64;
    let text_w = named
        .iter()
        .map(|s| text_width(&s.name, S))
        .max()
        .unwrap_or(0) as i64;
    let bw = sample_w + 8 + text_w + 12;
    let bh = row_h * named.len() as i64 + 8;
    let (ax0, ax1, ay0, ay1) = (
        area.px0 as i64,
        area.px1 as i64,
        area.py0 as i64,
        area.py1 as i64,
    );
    let corners = [
        (ax1 - 8 - bw, ay0 + 8),
        (ax0 + 8, ay0 + 8),
        (ax1 - 8 - bw, ay1 - 8 - bh),
        (ax0 + 8, ay1 - 8 - bh),
    ];
    let covered = |&(bx, by): &(i64, i64)| -> usize {
        plot.series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .filter(|p| {
                let (u, v) = area.to_px(p.0, p.1);
                (bx as f64..=(bx + bw) as f64).contains(&u)
                    && (by as f64..=(by + bh) as f64).contains(&v)
            })
            .count()
    };
    let mut best = corners[0];
    let mut best_n = covered(&best);
    for c in &corners[1..] {
        let n = covered(c);
        if n < best_n {
            best = *c;
            best_n = n;
        }
    }
    let (bx, by) = best;
    fill_rect(img, bx, by, bw, bh, WHITE);
    hline(img, bx, bx + bw, by, BLACK);
    hline(img, bx, bx + bw, by + bh, BLACK);
    vline(img, bx, by, by + bh, BLACK);
    vline(img, bx + bw, by, by + bh, BLACK);
    let full = Area::whole(img);
    for (i, s) in named.iter().enumerate() {
        let cy = by + 4 + row_h * i as i64 + row_h / 2 - 2;
        let c = Rgb(s.color);
        let (sx0, sx1) = ((bx + 6) as f64, (bx + 6 + sample_w) as f64);
        match s.style {
            Style::Line => thick_line(img, &full, (sx0, cy as f64), (sx1, cy as f64), c),
            Style::Points => {
                for k in 0..3 {
                    let x = sx0 + 4.0 + k as f64 * 8.0;
                    disc(img, &full, (x, cy as f64), 2.5, c);
                }
            }
        }
        draw_text(
            img,
            bx + 6 + sample_w + 8,
            cy - (7 * S / 2) as i64,
            &s.name,
            S,
            BLACK,
        );
    }
}

/// The plot area in image pixels and the data ranges it shows.
struct Area {
    px0: f64,
    px1: f64,
    py0: f64,
    py1: f64,
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl Area {
    /// The whole image as a clip area (data = pixels).
    fn whole(img: &RgbImage) -> Area {
        let (w, h) = (img.width() as f64, img.height() as f64);
        Area {
            px0: 0.0,
            px1: w - 1.0,
            py0: 0.0,
            py1: h - 1.0,
            x0: 0.0,
            x1: w - 1.0,
            y0: 0.0,
            y1: h - 1.0,
        }
    }

    /// Image position of data point (x, y).
    fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let u = self.px0 + (x - self.x0) / (self.x1 - self.x0) * (self.px1 - self.px0);
        let v = self.py1 - (y - self.y0) / (self.y1 - self.y0) * (self.py1 - self.py0);
        (u, v)
    }

    fn contains(&self, x: i64, y: i64) -> bool {
        (x as f64) >= self.px0
            && (x as f64) <= self.px1
            && (y as f64) >= self.py0
            && (y as f64) <= self.py1
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u64) < img.width() as u64 && (y as u64) < img.height() as u64 {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn hline(img: &mut RgbImage, x0: i64, x1: i64, y: i64, c: Rgb<u8>) {
    for x in x0.min(x1)..=x0.max(x1) {
        put(img, x, y, c);
    }
}

fn vline(img: &mut RgbImage, x: i64, y0: i64, y1: i64, c: Rgb<u8>) {
    for y in y0.min(y1)..=y0.max(y1) {
        put(img, x, y, c);
    }
}

pub(super) fn fill_rect(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, c: Rgb<u8>) {
    for yy in y..y + h {
        hline(img, x, x + w - 1, yy, c);
    }
}

/// Filled disc of radius `r` px centred at `p`, clipped to `clip`.
fn disc(img: &mut RgbImage, clip: &Area, p: (f64, f64), r: f64, c: Rgb<u8>) {
    let ri = r.ceil() as i64;
    let (cx, cy) = (p.0.round() as i64, p.1.round() as i64);
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            let (x, y) = (cx + dx, cy + dy);
            let (ex, ey) = (x as f64 - p.0, y as f64 - p.1);
            if ex * ex + ey * ey <= r * r + 0.25 && clip.contains(x, y) {
                put(img, x, y, c);
            }
        }
    }
}

/// A 2 px wide segment from `a` to `b` (image px), clipped to `clip`.
fn thick_line(img: &mut RgbImage, clip: &Area, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len = dx.hypot(dy);
    // Both ends lie inside the plot area (the ranges come from the data), so `len` is bounded by the
    // image diagonal; guard anyway against pathological input.
    if !len.is_finite() {
        return;
    }
    let n = (len.ceil() as i64).clamp(1, 1 << 16);
    for k in 0..=n {
        let t = k as f64 / n as f64;
        let (x, y) = (a.0 + t * dx, a.1 + t * dy);
        for (ox, oy) in [(0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (-0.5, 0.0), (0.0, -0.5)] {
            let (xi, yi) = ((x + ox).round() as i64, (y + oy).round() as i64);
            if clip.contains(xi, yi) {
                put(img, xi, yi, c);
            }
        }
    }
}

/// Grey-scale panels side by side: each array (rows = y, cols = x, any linear unit) magnified `zoom`× (≥ 1)
/// with its caption above. With `log_decades = Some(k)` (k > 0), values are shown as
/// `log10(max(v, max·10⁻ᵏ))`, black at `max·10⁻ᵏ` and below, white at the maximum; with `None` linearly from
/// 0 (or the minimum, if negative) to the maximum. Each panel is scaled to its own maximum. Non-finite
/// pixels are drawn red.
pub fn grey_panels(
    panels: &[(&str, ArrayView2<'_, f32>)],
    zoom: u32,
    log_decades: Option<f64>,
) -> RgbImage {
    let log_decades = log_decades.filter(|k| k.is_finite() && *k > 0.0);
    let zoom = zoom.clamp(1, 64);
    let gap = 16u32;
    let caption_h = GH * S + 8;
    let sizes: Vec<(u32, u32)> = panels
        .iter()
        .map(|(cap, a)| {
            let w = (a.ncols() as u32).saturating_mul(zoom).min(MAX_SIDE_PX);
            let h = (a.nrows() as u32).saturating_mul(zoom).min(MAX_SIDE_PX);
            (w.max(text_width(cap, S)), h)
        })
        .collect();
    let total_w = (sizes.iter().map(|s| s.0 + gap).sum::<u32>() + gap).clamp(1, MAX_SIDE_PX);
    let total_h =
        (sizes.iter().map(|s| s.1).max().unwrap_or(0) + caption_h + 2 * gap).clamp(1, MAX_SIDE_PX);
    let mut img = RgbImage::from_pixel(total_w, total_h, WHITE);
    let mut x = gap as i64;
    for ((cap, a), &(pw, _)) in panels.iter().zip(&sizes) {
        draw_text(&mut img, x, gap as i64 / 2, cap, S, BLACK);
        let finite = a.iter().copied().filter(|v| v.is_finite());
        let (lo, hi) = finite.fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
        let (lo, hi) = (lo as f64, hi as f64);
        let map = |v: f32| -> Option<u8> {
            if !v.is_finite() {
                return None;
            }
            let v = v as f64;
            let t = if let Some(k) = log_decades {
                if hi <= 0.0 {
                    0.0
                } else {
                    let floor = hi * 10f64.powf(-k);
                    (v.max(floor) / floor).log10() / k
                }
            } else {
                let base = lo.min(0.0);
                if hi > base {
                    (v - base) / (hi - base)
                } else {
                    0.0
                }
            };
            Some((t.clamp(0.0, 1.0) * 255.0).round() as u8)
        };
        let y0 = (gap / 2 + caption_h) as i64;
        for ((r, c), &v) in a.indexed_iter() {
            let col = match map(v) {
                Some(g) => Rgb([g, g, g]),
                None => Rgb([255, 0, 0]),
            };
            fill_rect(
                &mut img,
                x + (c as u32 * zoom) as i64,
                y0 + (r as u32 * zoom) as i64,
                zoom as i64,
                zoom as i64,
                col,
            );
        }
        x += (pw + gap) as i64;
    }
    img
}

/// Encode an image as PNG bytes.
///
/// # Errors
/// [`PlotError::Encode`] if the encoder fails.
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>, PlotError> {
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img.clone())
        .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(|e| PlotError::Encode(e.to_string()))?;
    Ok(out)
}

/// Encode `img` as PNG and write it to `path` atomically.
///
/// # Errors
/// Encoding or I/O errors.
pub fn save_image_png(img: &RgbImage, path: &Path) -> Result<(), PlotError> {
    let bytes = encode_png(img)?;
    crate::util::write_atomic(path, &bytes).map_err(|source| PlotError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Render `plot` at [`DEFAULT_SIZE_PX`] and write it to `path` as PNG, atomically.
///
/// # Errors
/// Encoding or I/O errors.
pub fn save_png(plot: &Plot, path: &Path) -> Result<(), PlotError> {
    save_image_png(&render(plot, DEFAULT_SIZE_PX.0, DEFAULT_SIZE_PX.1), path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_step_125(step: f64) -> bool {
        let mag = 10f64.powf((step.log10() + 1e-9).floor());
        let m = step / mag;
        [1.0, 2.0, 5.0].iter().any(|&k| (m - k).abs() < 1e-6)
    }

    #[test]
    fn ticks_are_nice_and_cover_the_range() {
        for &(lo, hi, n) in &[
            (0.0, 1.0, 6),
            (-6000.0, 6000.0, 8),
            (0.013, 0.0172, 5),
            (-3.3, 7.9, 7),
            (1e6, 1.0003e6, 6),
            (-0.5, -0.1, 4),
        ] {
            let t = nice_ticks(lo, hi, n);
            assert!(t.len() >= 2 && t.len() <= n, "{lo} {hi} {n}: {t:?}");
            let step = t[1] - t[0];
            assert!(is_step_125(step), "step {step} of {t:?}");
            for w in t.windows(2) {
                assert!(((w[1] - w[0]) - step).abs() < 1e-9 * step.abs().max(1.0));
            }
            let eps = 1e-6 * step;
            assert!(t[0] >= lo - eps && *t.last().unwrap() <= hi + eps);
            // No gap of a whole step at either end: the ticks span the range up to one step.
            assert!(t[0] - lo < step + 1e-9 && hi - t.last().unwrap() < step + 1e-9);
            // Multiples of the step.
            for v in &t {
                assert!(((v / step).round() - v / step).abs() < 1e-6);
            }
        }
        // Known cases.
        assert_eq!(
            nice_ticks(0.0, 10.0, 6),
            vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        );
        assert_eq!(nice_ticks(-6000.0, 6000.0, 8).len(), 7);
        assert!(nice_ticks(1.0, 1.0, 5).is_empty());
        assert!(nice_ticks(f64::NAN, 1.0, 5).is_empty());
        assert_eq!(tick_label(0.25, 0.05), "0.25");
        assert_eq!(tick_label(-6000.0, 2000.0), "-6000");
        assert_eq!(tick_label(0.0, 0.5), "0.0");
    }

    fn count_color(img: &RgbImage, c: [u8; 3], x0: u32, x1: u32, y0: u32, y1: u32) -> usize {
        let mut n = 0;
        for y in y0..y1.min(img.height()) {
            for x in x0..x1.min(img.width()) {
                if img.get_pixel(x, y).0 == c {
                    n += 1;
                }
            }
        }
        n
    }

    #[test]
    fn series_pixels_where_expected() {
        // A horizontal line at y = 0 from x = 0 to 10, and one marker at (10, 10); NaNs skipped.
        let red = [220, 0, 0];
        let blue = [0, 0, 220];
        let p = Plot {
            title: "Test".into(),
            x_label: "x [nm]".into(),
            y_label: "y [nm]".into(),
            series: vec![
                Series {
                    name: String::new(),
                    points: vec![(0.0, 0.0), (f64::NAN, 3.0), (5.0, 0.0), (10.0, 0.0)],
                    style: Style::Line,
                    color: red,
                },
                Series {
                    name: String::new(),
                    points: vec![(10.0, 10.0), (f64::INFINITY, 1.0)],
                    style: Style::Points,
                    color: blue,
                },
            ],
        };
        let img = render(&p, 600, 400);
        // Independent layout arithmetic: x range [−0.4, 10.4], y range [−0.4, 10.4] (4 % margins). Find
        // the plot frame from the image: the black frame's left/right/top/bottom lines.
        // The frame: the only columns / rows that are black over more than half the image.
        let black = [0, 0, 0];
        let cols: Vec<u32> = (0..600)
            .filter(|&x| count_color(&img, black, x, x + 1, 0, 400) > 200)
            .collect();
        let rows: Vec<u32> = (0..400)
            .filter(|&y| count_color(&img, black, 0, 600, y, y + 1) > 300)
            .collect();
        assert_eq!((cols.len(), rows.len()), (2, 2), "{cols:?} {rows:?}");
        let (fx0, fx1, fy0, fy1) = (cols[0], cols[1], rows[0], rows[1]);
        let to_px = |x: f64, y: f64| {
            let u = fx0 as f64 + (x + 0.4) / 10.8 * (fx1 - fx0) as f64;
            let v = fy1 as f64 - (y + 0.4) / 10.8 * (fy1 - fy0) as f64;
            (u.round() as u32, v.round() as u32)
        };
        // The red line: the NaN point breaks it, so it runs along y = 0 from x = 5 to 10 only, with a dot
        // for the lone first point at x = 0 and nothing in between.
        let (_, ly) = to_px(0.0, 0.0);
        for xv in [0.0, 5.1, 6.5, 7.5, 9.9] {
            let (lx, _) = to_px(xv, 0.0);
            assert!(
                count_color(&img, red, lx, lx + 1, ly - 2, ly + 3) >= 1,
                "no line pixel at x = {xv}"
            );
        }
        let (g0, _) = to_px(0.3, 0.0);
        let (g1, _) = to_px(4.7, 0.0);
        assert_eq!(count_color(&img, red, g0, g1, ly - 5, ly + 6), 0);
        // Nothing red away from the line (the NaN point at y = 3 must not be drawn).
        let (_, y3) = to_px(0.0, 3.0);
        assert_eq!(count_color(&img, red, fx0, fx1, y3 - 10, y3 + 10), 0);
        // The blue marker at (10, 10): a disc of ~ 21 px.
        let (mx, my) = to_px(10.0, 10.0);
        let n = count_color(&img, blue, mx - 4, mx + 5, my - 4, my + 5);
        assert!((15..=30).contains(&n), "{n} marker pixels");
        assert_eq!(count_color(&img, blue, 0, 600, 0, 400), n);
        // Title text is drawn (black pixels in the top strip, centred).
        assert!(count_color(&img, [0, 0, 0], 250, 350, 0, fy0.saturating_sub(2)) > 20);
    }

    #[test]
    fn legend_lists_named_series() {
        let green = [0, 150, 0];
        let mk = |name: &str| Plot {
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            series: vec![Series {
                name: name.into(),
                points: vec![(0.0, 0.0)],
                style: Style::Points,
                color: green,
            }],
        };
        let with = render(&mk("beads"), 400, 300);
        let without = render(&mk(""), 400, 300);
        let a = count_color(&with, green, 0, 400, 0, 300);
        let b = count_color(&without, green, 0, 400, 0, 300);
        // One data marker in both; three legend markers more with a name.
        assert!(a > b + 30 && b > 5, "{a} vs {b}");
    }

    #[test]
    fn png_decodes_and_degenerate_input_is_safe() {
        let p = Plot {
            title: "µm σ² −1 ×".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            series: vec![Series {
                name: "s".into(),
                points: vec![(1.0, 1.0), (f64::NAN, f64::NAN)],
                style: Style::Line,
                color: PALETTE[0],
            }],
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        save_png(&p, &path).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), DEFAULT_SIZE_PX);
        // Empty plot, tiny and huge sizes are clamped.
        let e = render(&Plot::default(), 1, 1);
        assert_eq!(e.dimensions(), (MIN_SIDE_PX, MIN_SIDE_PX));
        let bytes = encode_png(&e).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }

    #[test]
    fn grey_panels_scale() {
        let mut a = ndarray::Array2::<f32>::zeros((3, 4));
        a[(1, 2)] = 1.0;
        a[(0, 0)] = 1e-2;
        a[(2, 3)] = f32::NAN;
        let img = grey_panels(&[("a", a.view()), ("b", a.view())], 5, Some(4.0));
        // The maximum is white, 1e-2 is half way in four decades (log10(100)/4 = 0.5), zero is black.
        let caption_h = GH * S + 8;
        let (x0, y0) = (16u32, 8 + caption_h);
        let at = |r: u32, c: u32| img.get_pixel(x0 + c * 5 + 2, y0 + r * 5 + 2).0;
        assert_eq!(at(1, 2), [255, 255, 255]);
        let g = at(0, 0);
        assert!(
            (127..=128).contains(&g[0]) && g[0] == g[1] && g[1] == g[2],
            "{g:?}"
        );
        assert_eq!(at(0, 1), [0, 0, 0]);
        assert_eq!(at(2, 3), [255, 0, 0]);
        let lin = grey_panels(&[("a", a.view())], 5, None);
        assert_eq!(lin.get_pixel(x0 + 2, y0 + 2).0, [3, 3, 3]);
    }
}
