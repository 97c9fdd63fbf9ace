//! The annotation strip below a rendering: a colour bar labelled with the z range in µm and a white scale
//! bar of a 1-2-5 length, drawn with a built-in 5×7 bitmap font (digits, `.`, `-`, `z`, `µm`, `nm`).

use image::{Rgb, RgbImage};

use super::colour_index;

/// Sizes of the annotation strip for a canvas width (all px).
pub(super) struct Layout {
    /// Canvas width.
    pub(super) width: u32,
    /// Font scale: glyphs are 5s × 7s with a 6s advance.
    pub(super) s: u32,
    /// Margin around the bars.
    pub(super) margin: u32,
    /// Height of the colour and scale bars.
    pub(super) bar_h: u32,
    /// Height of the whole strip.
    pub(super) strip_height: u32,
}

pub(super) const WHITE: Rgb<u8> = Rgb([255, 255, 255]);

impl Layout {
    pub(super) fn new(width: u32) -> Self {
        let s = (width / 320).clamp(1, 4);
        let (margin, bar_h) = (4 * s, 6 * s);
        Self {
            width,
            s,
            margin,
            bar_h,
            strip_height: margin + bar_h + 2 * s + 7 * s + margin,
        }
    }

    /// Draws the colour bar (left half) and scale bar (right half) below row `top`; returns the scale-bar
    /// length (nm).
    pub(super) fn draw(
        &self,
        img: &mut RgbImage,
        top: u32,
        lut: &[[u8; 3]; 256],
        z_range_nm: [f64; 2],
        pixel_nm: f64,
    ) -> f64 {
        let (s, m) = (self.s, self.margin);
        let y0 = top + m;
        let text_y = y0 + self.bar_h + 2 * s;
        let half = self.width / 2;

        // Colour bar with its z labels (µm).
        let (x0, x1) = (m, half.saturating_sub(m).max(m + 2));
        for x in x0..x1 {
            let t = f64::from(x - x0) / f64::from(x1 - x0 - 1);
            fill(img, x, y0, 1, self.bar_h, Rgb(lut[colour_index(t)]));
        }
        let [lo, hi] = z_range_nm.map(|z| z / 1000.0);
        let decimals = if hi - lo >= 10.0 {
            1
        } else if hi - lo >= 1.0 {
            2
        } else {
            3
        };
        draw_text(img, x0, text_y, &format!("z {lo:.decimals$}"), s, WHITE);
        let right = format!("{hi:.decimals$} µm");
        draw_text(
            img,
            x1.saturating_sub(text_width(&right, s)),
            text_y,
            &right,
            s,
            WHITE,
        );

        // Scale bar: the largest 1-2-5 length within 80 % of the right half.
        let available = half.saturating_sub(2 * m).max(1);
        let length_nm = nice_floor(0.8 * f64::from(available) * pixel_nm);
        let length_px = ((length_nm / pixel_nm).round() as u32).clamp(1, available);
        let bar_end = self.width - m;
        let bar_start = bar_end - length_px;
        fill(img, bar_start, y0, length_px, self.bar_h, WHITE);
        let label = format_length(length_nm);
        let tw = text_width(&label, s);
        let centre = bar_start + length_px / 2;
        let tx = centre
            .saturating_sub(tw / 2)
            .clamp(half, bar_end.saturating_sub(tw).max(half));
        draw_text(img, tx, text_y, &label, s, WHITE);
        length_nm
    }
}

/// The largest 1, 2 or 5 × 10^k not above `v` (v > 0).
pub(super) fn nice_floor(v: f64) -> f64 {
    let e = 10f64.powf(v.log10().floor());
    [5.0, 2.0, 1.0]
        .into_iter()
        .map(|m| m * e)
        .find(|x| *x <= v)
        .unwrap_or(e)
}

/// `500 nm`, `2 µm`, `0.5 nm`.
pub(super) fn format_length(nm: f64) -> String {
    if nm >= 1000.0 {
        format!("{} µm", nm / 1000.0)
    } else {
        format!("{nm} nm")
    }
}

pub(super) fn fill(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, c: Rgb<u8>) {
    for yy in y..(y + h).min(img.height()) {
        for xx in x..(x + w).min(img.width()) {
            img.put_pixel(xx, yy, c);
        }
    }
}

/// 5×7 glyph rows (bit 4 = leftmost column) for the characters the labels use.
pub(super) fn glyph(c: char) -> Option<[u8; 7]> {
    Some(match c {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        'µ' | 'μ' => [0x00, 0x00, 0x11, 0x11, 0x13, 0x1D, 0x10],
        'u' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x13, 0x0D],
        'm' => [0x00, 0x00, 0x1A, 0x15, 0x15, 0x11, 0x11],
        'n' => [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11],
        'z' => [0x00, 0x00, 0x1F, 0x02, 0x04, 0x08, 0x1F],
        ' ' => [0x00; 7],
        _ => return None,
    })
}

/// Width (px) of `text` at font scale `s`.
pub(super) fn text_width(text: &str, s: u32) -> u32 {
    (text.chars().count() as u32 * 6 * s).saturating_sub(s)
}

/// Draws `text` with its top-left corner at (x, y); characters without a glyph are left blank. Clipped to
/// the image.
pub(super) fn draw_text(img: &mut RgbImage, x: u32, y: u32, text: &str, s: u32, c: Rgb<u8>) {
    for (k, ch) in text.chars().enumerate() {
        let Some(rows) = glyph(ch) else { continue };
        let gx = x + k as u32 * 6 * s;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5u32 {
                if bits & (0x10 >> col) != 0 {
                    fill(img, gx + col * s, y + r as u32 * s, s, s, c);
                }
            }
        }
    }
}
