//! Heat maps of a value over a grid of two parameters, with a colour bar and a marked cell, and [`tile`] to
//! put several figures into one image.
//!
//! A [`Heatmap`] has one cell per (column, row) of its `x_values` × `y_values` grid; the grid may be uneven
//! (cells are equal-sized, labelled with their values). Values map linearly onto a [`Colormap`] over
//! `range` (default: the finite values' minimum … maximum); values above the range saturate and the colour
//! bar's top label says so; non-finite values are drawn grey.

use image::{Rgb, RgbImage};

use super::{
    bar, draw_text, draw_text_up, fill_rect, hline, text_width, vline, BLACK, GH, MAX_SIDE_PX,
    MIN_SIDE_PX, S, WHITE,
};
use crate::io::colormap::Colormap;

/// Colour of cells without a value.
const NO_VALUE: Rgb<u8> = Rgb([190, 190, 190]);

/// A heat map of `values` over (x, y).
#[derive(Debug, Clone, PartialEq)]
pub struct Heatmap {
    /// Title drawn above the map.
    pub title: String,
    /// Label of the horizontal axis (with its unit).
    pub x_label: String,
    /// Label of the vertical axis.
    pub y_label: String,
    /// Label of the colour bar (the value and its unit).
    pub value_label: String,
    /// Column values, left to right.
    pub x_values: Vec<f64>,
    /// Row values, bottom to top.
    pub y_values: Vec<f64>,
    /// `y_values.len() × x_values.len()` values, row-major (row = y index); non-finite = no value.
    pub values: Vec<f64>,
    /// Colour range; `None` = the finite values' extent. Values above it saturate.
    pub range: Option<(f64, f64)>,
    /// Colour map.
    pub colormap: Colormap,
    /// Cell `(column, row)` to mark with a ring.
    pub marker: Option<(usize, usize)>,
}

/// Render `h` into a `width × height` RGB image (sides clamped as for [`super::render`]).
pub fn render_heatmap(h: &Heatmap, width: u32, height: u32) -> RgbImage {
    let (w, hh) = (
        width.clamp(MIN_SIDE_PX, MAX_SIDE_PX),
        height.clamp(MIN_SIDE_PX, MAX_SIDE_PX),
    );
    let mut img = RgbImage::from_pixel(w, hh, WHITE);
    let (nx, ny) = (h.x_values.len(), h.y_values.len());
    let (lo, hi) = h.range.unwrap_or_else(|| {
        let f = h.values.iter().copied().filter(|v| v.is_finite());
        let lo = f.clone().fold(f64::INFINITY, f64::min);
        let hi = f.fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    });
    let (lo, hi) = if lo.is_finite() && hi.is_finite() && hi > lo {
        (lo, hi)
    } else if lo.is_finite() {
        (lo - 0.5, lo + 0.5)
    } else {
        (0.0, 1.0)
    };
    let saturated = h.values.iter().any(|&v| v.is_finite() && v > hi);

    let line_h = (GH * S) as i64;
    let ylabels: Vec<String> = h.y_values.iter().map(|&v| short(v)).collect();
    let ylab_w = ylabels.iter().map(|s| text_width(s, S)).max().unwrap_or(0) as i64;
    let bar_ticks = bar::ticks(lo, hi);
    let bar_lab_w = bar::labels_width(&bar_ticks).max(i64::from(text_width(">=", S)));
    // Layout: [y label][row labels] map [gap][bar][tick labels][bar label].
    let left = 4 + line_h + 6 + ylab_w + 8;
    let right = 16 + bar::width(bar_lab_w) + 6;
    let top = if h.title.is_empty() { 12 } else { line_h + 16 };
    let bottom = line_h * 2 + 20;
    let (x0, x1) = (left, (w as i64 - right).max(left + nx.max(1) as i64));
    let (y0, y1) = (top, (hh as i64 - bottom).max(top + ny.max(1) as i64));
    let cw = (x1 - x0) as f64 / nx.max(1) as f64;
    let ch = (y1 - y0) as f64 / ny.max(1) as f64;
    let lut = h.colormap.lut();
    let colour = |v: f64| -> Rgb<u8> {
        if !v.is_finite() {
            return NO_VALUE;
        }
        let t = ((v - lo) / (hi - lo)).clamp(0.0, 1.0);
        Rgb(lut[(t * 255.0).round() as usize])
    };
    // Cells: row 0 at the bottom.
    for r in 0..ny {
        for c in 0..nx {
            let v = h.values.get(r * nx + c).copied().unwrap_or(f64::NAN);
            let cx0 = x0 + (c as f64 * cw).round() as i64;
            let cx1 = x0 + ((c + 1) as f64 * cw).round() as i64;
            let cy1 = y1 - (r as f64 * ch).round() as i64;
            let cy0 = y1 - ((r + 1) as f64 * ch).round() as i64;
            fill_rect(&mut img, cx0, cy0, cx1 - cx0, cy1 - cy0, colour(v));
        }
    }
    if let Some((c, r)) = h.marker.filter(|&(c, r)| c < nx && r < ny) {
        let cx = x0 as f64 + (c as f64 + 0.5) * cw;
        let cy = y1 as f64 - (r as f64 + 0.5) * ch;
        let rad = (0.42 * cw.min(ch)).clamp(4.0, 40.0);
        ring(&mut img, cx, cy, rad, 2.0, WHITE);
        ring(&mut img, cx, cy, rad + 2.0, 1.2, BLACK);
    }
    // Frame.
    hline(&mut img, x0, x1, y0, BLACK);
    hline(&mut img, x0, x1, y1, BLACK);
    vline(&mut img, x0, y0, y1, BLACK);
    vline(&mut img, x1, y0, y1, BLACK);
    // Row labels (every k-th so they do not overlap).
    let rstride = ((line_h as f64 + 2.0) / ch).ceil().max(1.0) as usize;
    for (r, lab) in ylabels.iter().enumerate().step_by(rstride) {
        let cy = y1 - ((r as f64 + 0.5) * ch).round() as i64;
        hline(&mut img, x0 - 5, x0, cy, BLACK);
        let tw = text_width(lab, S) as i64;
        draw_text(
            &mut img,
            x0 - 8 - tw,
            cy - (7 * S / 2) as i64,
            lab,
            S,
            BLACK,
        );
    }
    // Column labels.
    let xlabels: Vec<String> = h.x_values.iter().map(|&v| short(v)).collect();
    let xlab_w = xlabels.iter().map(|s| text_width(s, S)).max().unwrap_or(0) as f64;
    let cstride = ((xlab_w + 10.0) / cw).ceil().max(1.0) as usize;
    for (c, lab) in xlabels.iter().enumerate().step_by(cstride) {
        let cx = x0 + ((c as f64 + 0.5) * cw).round() as i64;
        vline(&mut img, cx, y1, y1 + 5, BLACK);
        let tw = text_width(lab, S) as i64;
        draw_text(&mut img, cx - tw / 2, y1 + 9, lab, S, BLACK);
    }
    // Colour bar.
    let bx0 = x1 + 16;
    bar::draw(
        &mut img,
        bx0,
        (y0, y1),
        (lo, hi),
        |t| Rgb(lut[(t * 255.0).round() as usize]),
        &bar_ticks,
        bar_lab_w,
        &h.value_label,
    );
    if saturated {
        draw_text(
            &mut img,
            bx0 + bar::BAR_W + 6,
            y0 - line_h - 2,
            ">=",
            S,
            BLACK,
        );
    }
    // Titles and axis labels.
    let tw = text_width(&h.title, S) as i64;
    draw_text(&mut img, (w as i64 - tw) / 2, 6, &h.title, S, BLACK);
    let tw = text_width(&h.x_label, S) as i64;
    draw_text(
        &mut img,
        (x0 + x1) / 2 - tw / 2,
        y1 + 9 + line_h + 4,
        &h.x_label,
        S,
        BLACK,
    );
    let tw = text_width(&h.y_label, S) as i64;
    draw_text_up(&mut img, 4, (y0 + y1) / 2 + tw / 2, &h.y_label, S, BLACK);
    img
}

/// A ring of radius `r` and half-width `hw` (px) centred at (cx, cy).
fn ring(img: &mut RgbImage, cx: f64, cy: f64, r: f64, hw: f64, c: Rgb<u8>) {
    let ri = (r + hw).ceil() as i64;
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            let d = ((dx * dx + dy * dy) as f64).sqrt();
            if (d - r).abs() <= hw {
                super::put(img, cx.round() as i64 + dx, cy.round() as i64 + dy, c);
            }
        }
    }
}

/// Short label of a grid value (at most 3 significant decimals, no trailing zeros).
fn short(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

/// One image of `width × height` (white) with each `(x, y, panel)` copied in with its top-left corner at
/// (x, y), clipped.
pub fn tile(panels: &[(u32, u32, &RgbImage)], width: u32, height: u32) -> RgbImage {
    let mut out = RgbImage::from_pixel(width.max(1), height.max(1), WHITE);
    for &(x, y, p) in panels {
        for (px, py, c) in p.enumerate_pixels() {
            let (tx, ty) = (x as u64 + px as u64, y as u64 + py as u64);
            if tx < width as u64 && ty < height as u64 {
                out.put_pixel(tx as u32, ty as u32, *c);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(marker: Option<(usize, usize)>) -> Heatmap {
        Heatmap {
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            value_label: "v".into(),
            x_values: vec![0.0, 1.0, 2.0],
            y_values: vec![10.0, 20.0],
            values: vec![1.0, 2.0, 3.0, 4.0, f64::NAN, 100.0],
            range: Some((1.0, 4.0)),
            colormap: Colormap::Viridis,
            marker,
        }
    }

    #[test]
    fn cells_take_their_colour_and_the_marker_is_drawn() {
        let img = render_heatmap(&map(None), 600, 400);
        let lut = Colormap::Viridis.lut();
        // Sample the image at the first/last columns' rows: find pixels with the low and high colours.
        let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
        assert!(has(lut[0]), "lowest value colour missing");
        assert!(has(lut[255]), "saturated / highest colour missing");
        assert!(has(NO_VALUE.0), "missing value not grey");
        let marked = render_heatmap(&map(Some((1, 0))), 600, 400);
        assert_ne!(img, marked);
        let t = tile(&[(0, 0, &img), (600, 0, &marked)], 1200, 400);
        assert_eq!(t.get_pixel(650, 200), marked.get_pixel(50, 200));
        assert_eq!(t.dimensions(), (1200, 400));
        assert_eq!(short(3.0), "3");
        assert_eq!(short(2.5), "2.5");
    }
}
