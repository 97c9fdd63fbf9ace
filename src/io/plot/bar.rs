//! The vertical colour bar of the heat maps ([`super::heat`] under a plot, [`super::heatmap`] over a
//! parameter grid): a gradient from the low (bottom) to the high (top) end of a value range, framed, with
//! tick labels and the bar's label rotated to its right.

use image::{Rgb, RgbImage};

use super::{draw_text, draw_text_up, fill_rect, nice_ticks, text_width, tick_label};
use super::{BLACK, S};

/// Width of a colour bar (px).
pub(super) const BAR_W: i64 = 18;

/// Gap between the bar and its tick labels, and between the tick labels and the bar's label (px).
const TICK_GAP: i64 = 6;
const LABEL_GAP: i64 = 8;

/// The ticks of a colour bar over `(lo, hi)`: values and their labels.
pub(super) fn ticks(lo: f64, hi: f64) -> Vec<(f64, String)> {
    let t = nice_ticks(lo, hi, 6);
    let step = if t.len() > 1 { t[1] - t[0] } else { hi - lo };
    t.iter().map(|&v| (v, tick_label(v, step))).collect()
}

/// Width (px) of the widest tick label.
pub(super) fn labels_width(ticks: &[(f64, String)]) -> i64 {
    ticks
        .iter()
        .map(|(_, s)| i64::from(text_width(s, S)))
        .max()
        .unwrap_or(0)
}

/// Width (px) the bar takes from its left edge to the end of its label, for tick labels `lab_w` wide.
pub(super) fn width(lab_w: i64) -> i64 {
    BAR_W + TICK_GAP + lab_w + LABEL_GAP + i64::from(super::GH * S)
}

/// Draw the bar with its left edge at `bx`, from row `y0` (top, `hi`) to `y1` (bottom, `lo`): the colour
/// `colour(t)` at the fraction `t` ∈ [0, 1] of the range from the bottom, a frame, `ticks` and `label`
/// (placed right of tick labels `lab_w` px wide).
#[allow(clippy::too_many_arguments)]
pub(super) fn draw(
    img: &mut RgbImage,
    bx: i64,
    (y0, y1): (i64, i64),
    (lo, hi): (f64, f64),
    colour: impl Fn(f64) -> Rgb<u8>,
    ticks: &[(f64, String)],
    lab_w: i64,
    label: &str,
) {
    let span = (y1 - y0).max(1) as f64;
    for y in y0..=y1 {
        fill_rect(img, bx, y, BAR_W, 1, colour((y1 - y) as f64 / span));
    }
    for y in [y0, y1] {
        fill_rect(img, bx, y, BAR_W, 1, BLACK);
    }
    for x in [bx, bx + BAR_W - 1] {
        fill_rect(img, x, y0, 1, y1 - y0 + 1, BLACK);
    }
    for (v, lab) in ticks {
        let y = y1 - ((v - lo) / (hi - lo) * span).round() as i64;
        fill_rect(img, bx + BAR_W, y, 4, 1, BLACK);
        draw_text(
            img,
            bx + BAR_W + TICK_GAP,
            y - (7 * S / 2) as i64,
            lab,
            S,
            BLACK,
        );
    }
    let tw = i64::from(text_width(label, S));
    draw_text_up(
        img,
        bx + BAR_W + TICK_GAP + lab_w + LABEL_GAP,
        (y0 + y1) / 2 + tw / 2,
        label,
        S,
        BLACK,
    );
}
