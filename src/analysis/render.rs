//! Super-resolution rendering: the image a user looks at first.
//!
//! [`render`] draws localisations into an RGB image with square pixels of `pixel_nm` (default 10 nm):
//! - **Gaussian** mode (default): each localisation adds a unit-mass 2D Gaussian, integrated exactly over each
//!   pixel (differences of erf), truncated at ⌈3σ⌉ pixels, with σ = its `uncertainty_xy` clamped to
//!   [`min_sigma_px`, `max_sigma_px`] pixels (default [0.5, 10]); a NaN uncertainty uses the lower bound.
//!   **Histogram** mode adds 1 to the pixel containing the localisation.
//! - Colour encodes depth: each pixel's density-weighted mean z, mapped through a perceptual colormap (turbo,
//!   default, or viridis; small built-in tables: 33 turbo knots, a degree-6 viridis polynomial) over the z range (given, or the data's min..max;
//!   a range narrower than 1 nm is widened to ±500 nm about its centre; z outside it takes the end colours).
//! - Brightness is the accumulated density divided by its `saturation_percentile` (default 99.5) over the
//!   non-empty pixels, clipped to 1 — robust against a few very dense pixels.
//! - With `annotate` (default) a strip below the data shows a colour bar labelled with the z range in µm
//!   (`z -1.50` … `2.30 µm`) and a white scale bar of a 1-2-5 length with its label (`500 nm`, `2 µm`),
//!   drawn with a built-in 5×7 bitmap font. The canvas is then at least 256 px wide; the data occupy the
//!   top-left `data_width_px × data_height_px` pixels.
//!
//! Geometry: image column c covers x ∈ [x_min + c·p, x_min + (c+1)·p), row r covers y likewise (rows = y,
//! as in camera frames, so y grows downwards). The extent is given, or the data's bounding box padded by
//! 3 × the largest σ used (1 px in histogram mode). Either side of the data area above `max_size_px`
//! (default 8192) is an error, as is an empty table: rendering nothing is refused with
//! [`RenderError::Empty`] rather than producing a black image that looks like a failed run. Localisations
//! with non-finite x, y or z are skipped.
//!
//! [`render_png`] writes a PNG atomically; [`render_png_bytes`] returns the PNG for HTTP responses.

use std::path::{Path, PathBuf};

use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder, Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use crate::io::table::{write_atomic, Localization};

/// Largest allowed `max_size_px` (bounds memory: ~ 12 bytes per pixel while rendering).
pub const HARD_MAX_SIZE_PX: u32 = 32768;

/// Narrowest canvas when annotations are drawn (px), so the labels fit.
const MIN_ANNOTATED_WIDTH: u32 = 256;

/// Errors from rendering.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RenderError {
    /// No localisation with finite x, y and z.
    #[error("nothing to render: no localisation with finite x, y and z")]
    Empty,
    /// The data area would exceed the size limit.
    #[error(
        "image of {width} x {height} px exceeds the limit of {max} px per side \
         (use a larger pixel_nm or a smaller extent)"
    )]
    TooLarge {
        /// Requested width (px).
        width: u64,
        /// Requested height (px).
        height: u64,
        /// The limit (px).
        max: u32,
    },
    /// An option is NaN or out of range.
    #[error("invalid render option {name} = {value}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// Value given.
        value: f64,
        /// What is required.
        reason: &'static str,
    },
    /// PNG encoding failed.
    #[error("PNG encoding failed: {0}")]
    Encode(String),
    /// Writing the PNG file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}

/// How localisations are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum RenderMode {
    /// Unit-mass Gaussian per localisation, σ from `uncertainty_xy`.
    Gaussian,
    /// One count in the pixel containing the localisation.
    Histogram,
}

/// Colour maps are shared with the depth-map previews ([`crate::io::colormap`]).
pub use crate::io::colormap::Colormap;

/// A rectangle in the sample plane (nm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Extent {
    /// Left edge (nm).
    pub x_min_nm: f64,
    /// Right edge (nm).
    pub x_max_nm: f64,
    /// Top edge (nm; rows grow with y).
    pub y_min_nm: f64,
    /// Bottom edge (nm).
    pub y_max_nm: f64,
}

/// Options of [`render`]; see the module docs for what each does.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderOptions {
    /// Output pixel size (nm). Default 10.
    pub pixel_nm: f64,
    /// Gaussian or histogram. Default Gaussian.
    pub mode: RenderMode,
    /// Area to render (nm); `None` = the data's bounding box plus padding.
    pub extent: Option<Extent>,
    /// z range [low, high] (nm) of the colormap; `None` = the data's min..max.
    pub z_range_nm: Option<[f64; 2]>,
    /// Depth colormap. Default turbo.
    pub colormap: Colormap,
    /// Percentile (%) of non-empty pixel densities shown at full brightness. Default 99.5.
    pub saturation_percentile: f64,
    /// Smallest Gaussian σ (output px). Default 0.5.
    pub min_sigma_px: f64,
    /// Largest Gaussian σ (output px), at most 100. Default 10.
    pub max_sigma_px: f64,
    /// Draw the colour bar and scale bar strip. Default true.
    pub annotate: bool,
    /// Largest width or height of the data area (px), at most [`HARD_MAX_SIZE_PX`]. Default 8192.
    pub max_size_px: u32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            pixel_nm: 10.0,
            mode: RenderMode::Gaussian,
            extent: None,
            z_range_nm: None,
            colormap: Colormap::Turbo,
            saturation_percentile: 99.5,
            min_sigma_px: 0.5,
            max_sigma_px: 10.0,
            annotate: true,
            max_size_px: 8192,
        }
    }
}

fn invalid(name: &'static str, value: f64, reason: &'static str) -> RenderError {
    RenderError::InvalidOption {
        name,
        value,
        reason,
    }
}

impl RenderOptions {
    /// Checks every option is finite and in range.
    pub fn validate(&self) -> Result<(), RenderError> {
        if !(self.pixel_nm.is_finite() && self.pixel_nm > 0.0) {
            return Err(invalid("pixel_nm", self.pixel_nm, "must be finite and > 0"));
        }
        let p = self.saturation_percentile;
        if !(p > 0.0 && p <= 100.0) {
            return Err(invalid("saturation_percentile", p, "must be in (0, 100]"));
        }
        if !(self.min_sigma_px.is_finite() && self.min_sigma_px > 0.0) {
            return Err(invalid(
                "min_sigma_px",
                self.min_sigma_px,
                "must be finite and > 0",
            ));
        }
        if !(self.max_sigma_px >= self.min_sigma_px && self.max_sigma_px <= 100.0) {
            return Err(invalid(
                "max_sigma_px",
                self.max_sigma_px,
                "must be in [min_sigma_px, 100]",
            ));
        }
        if self.max_size_px == 0 || self.max_size_px > HARD_MAX_SIZE_PX {
            return Err(invalid(
                "max_size_px",
                f64::from(self.max_size_px),
                "must be in 1..=32768",
            ));
        }
        if let Some(e) = self.extent {
            for (name, lo, hi) in [
                ("extent x", e.x_min_nm, e.x_max_nm),
                ("extent y", e.y_min_nm, e.y_max_nm),
            ] {
                if !(lo.is_finite() && hi.is_finite() && hi > lo) {
                    return Err(invalid(name, hi - lo, "needs finite min < max"));
                }
            }
        }
        if let Some([lo, hi]) = self.z_range_nm {
            if !(lo.is_finite() && hi.is_finite() && hi > lo) {
                return Err(invalid("z_range_nm", hi - lo, "needs finite low < high"));
            }
        }
        Ok(())
    }

    /// Gaussian σ (output px) for a localisation.
    fn sigma_px(&self, loc: &Localization) -> f64 {
        let s = loc.uncertainty_xy_nm / self.pixel_nm;
        if s.is_nan() {
            self.min_sigma_px
        } else {
            s.clamp(self.min_sigma_px, self.max_sigma_px)
        }
    }
}

/// A rendered image and the geometry needed to interpret it.
#[derive(Debug, Clone, PartialEq)]
pub struct Rendering {
    /// The RGB image (data area top-left, annotation strip below when enabled).
    pub image: RgbImage,
    /// The sample area shown by the data area (nm).
    pub extent: Extent,
    /// Pixel size (nm).
    pub pixel_nm: f64,
    /// Width of the data area (px).
    pub data_width_px: u32,
    /// Height of the data area (px).
    pub data_height_px: u32,
    /// z range of the colormap (nm).
    pub z_range_nm: [f64; 2],
    /// Localisations drawn (finite x, y, z).
    pub rendered: usize,
    /// Length of the scale bar (nm), if drawn.
    pub scale_bar_nm: Option<f64>,
}

impl Rendering {
    /// The image pixel (column, row) containing sample point (`x_nm`, `y_nm`), if inside the data area.
    pub fn pixel_of(&self, x_nm: f64, y_nm: f64) -> Option<(u32, u32)> {
        let c = ((x_nm - self.extent.x_min_nm) / self.pixel_nm).floor();
        let r = ((y_nm - self.extent.y_min_nm) / self.pixel_nm).floor();
        let inside = |v: f64, n: u32| v >= 0.0 && v < f64::from(n);
        (inside(c, self.data_width_px) && inside(r, self.data_height_px))
            .then_some((c as u32, r as u32))
    }
}

/// Density and density-weighted z sums on the data grid.
struct Accumulator {
    width: usize,
    height: usize,
    density: Vec<f32>,
    zsum: Vec<f32>,
    /// Scratch: per-column and per-row Gaussian weights of the current localisation.
    wx: Vec<f64>,
    wy: Vec<f64>,
}

impl Accumulator {
    fn new(width: usize, height: usize, max_sigma_px: f64) -> Self {
        let window = 2 * (3.0 * max_sigma_px).ceil() as usize + 2;
        Self {
            width,
            height,
            density: vec![0.0; width * height],
            zsum: vec![0.0; width * height],
            wx: Vec::with_capacity(window),
            wy: Vec::with_capacity(window),
        }
    }

    /// Adds one count at continuous pixel position (px, py) (pixel c covers [c, c+1)).
    fn add_point(&mut self, px: f64, py: f64, z: f64) {
        if px >= 0.0 && py >= 0.0 && px < self.width as f64 && py < self.height as f64 {
            let i = py as usize * self.width + px as usize;
            self.density[i] += 1.0;
            self.zsum[i] += z as f32;
        }
    }

    /// Adds a unit-mass Gaussian of width `sigma` px at (px, py), integrated over each pixel.
    fn add_gaussian(&mut self, px: f64, py: f64, sigma: f64, z: f64) {
        let rad = (3.0 * sigma).ceil();
        let (w, h) = (self.width as f64, self.height as f64);
        if px + rad < 0.0 || py + rad < 0.0 || px - rad >= w || py - rad >= h {
            return;
        }
        let c0 = (px - rad).floor().max(0.0) as usize;
        let c1 = ((px + rad).floor() as usize).min(self.width - 1);
        let r0 = (py - rad).floor().max(0.0) as usize;
        let r1 = ((py + rad).floor() as usize).min(self.height - 1);
        let k = std::f64::consts::FRAC_1_SQRT_2 / sigma;
        let weights = |lo: usize, hi: usize, centre: f64, out: &mut Vec<f64>| {
            out.clear();
            out.extend((lo..=hi).map(|c| {
                let a = (c as f64 - centre) * k;
                0.5 * (libm::erf(a + k) - libm::erf(a))
            }));
        };
        weights(c0, c1, px, &mut self.wx);
        weights(r0, r1, py, &mut self.wy);
        for (r, wy) in (r0..=r1).zip(&self.wy) {
            let row = r * self.width;
            for (c, wx) in (c0..=c1).zip(&self.wx) {
                let wgt = wx * wy;
                self.density[row + c] += wgt as f32;
                self.zsum[row + c] += (wgt * z) as f32;
            }
        }
    }
}

/// Number of pixels (≥ 1) needed to cover `span_nm`.
fn size_px(span_nm: f64, pixel_nm: f64) -> f64 {
    (span_nm / pixel_nm).ceil().max(1.0)
}

/// Renders `locs` (see the module docs).
///
/// # Errors
/// [`RenderError::Empty`] if no localisation has finite x, y, z; [`RenderError::TooLarge`] if the data area
/// exceeds `max_size_px`; [`RenderError::InvalidOption`] for invalid options.
pub fn render(locs: &[Localization], opts: &RenderOptions) -> Result<Rendering, RenderError> {
    opts.validate()?;
    let valid = || {
        locs.iter()
            .filter(|l| l.x_nm.is_finite() && l.y_nm.is_finite() && l.z_nm.is_finite())
    };
    let rendered = valid().count();
    if rendered == 0 {
        return Err(RenderError::Empty);
    }
    let p = opts.pixel_nm;

    // Top-left corner and size, checked before anything is allocated.
    let (x_min_nm, y_min_nm, wf, hf) = match opts.extent {
        Some(e) => (
            e.x_min_nm,
            e.y_min_nm,
            size_px(e.x_max_nm - e.x_min_nm, p),
            size_px(e.y_max_nm - e.y_min_nm, p),
        ),
        None => {
            let pad_px = match opts.mode {
                RenderMode::Histogram => 1.0,
                RenderMode::Gaussian => {
                    (3.0 * valid().map(|l| opts.sigma_px(l)).fold(0.0, f64::max)).ceil()
                }
            };
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for l in valid() {
                x0 = x0.min(l.x_nm);
                x1 = x1.max(l.x_nm);
                y0 = y0.min(l.y_nm);
                y1 = y1.max(l.y_nm);
            }
            let pad = pad_px * p;
            (
                x0 - pad,
                y0 - pad,
                size_px(x1 - x0 + 2.0 * pad, p),
                size_px(y1 - y0 + 2.0 * pad, p),
            )
        }
    };
    let max = f64::from(opts.max_size_px);
    if !(wf <= max && hf <= max) {
        return Err(RenderError::TooLarge {
            width: wf as u64,
            height: hf as u64,
            max: opts.max_size_px,
        });
    }
    let (w, h) = (wf as usize, hf as usize);

    // z range.
    let z_range_nm = opts.z_range_nm.unwrap_or_else(|| {
        let (lo, hi) = valid().fold((f64::MAX, f64::MIN), |(lo, hi), l| {
            (lo.min(l.z_nm), hi.max(l.z_nm))
        });
        if hi - lo < 1.0 {
            let c = 0.5 * (lo + hi);
            [c - 500.0, c + 500.0]
        } else {
            [lo, hi]
        }
    });

    // Accumulate.
    let mut acc = Accumulator::new(w, h, opts.max_sigma_px);
    for l in valid() {
        let px = (l.x_nm - x_min_nm) / p;
        let py = (l.y_nm - y_min_nm) / p;
        match opts.mode {
            RenderMode::Histogram => acc.add_point(px, py, l.z_nm),
            RenderMode::Gaussian => acc.add_gaussian(px, py, opts.sigma_px(l), l.z_nm),
        }
    }

    // Robust white level.
    let mut nonzero: Vec<f32> = acc.density.iter().copied().filter(|d| *d > 0.0).collect();
    let white = if nonzero.is_empty() {
        1.0
    } else {
        let k =
            ((opts.saturation_percentile / 100.0) * (nonzero.len() - 1) as f64).round() as usize;
        let k = k.min(nonzero.len() - 1);
        let (_, v, _) = nonzero.select_nth_unstable_by(k, f32::total_cmp);
        *v
    };
    drop(nonzero);

    // Compose.
    let annotate = opts.annotate;
    let canvas_w = if annotate {
        (w as u32).max(MIN_ANNOTATED_WIDTH)
    } else {
        w as u32
    };
    let layout = Layout::new(canvas_w);
    let canvas_h = h as u32 + if annotate { layout.strip_height } else { 0 };
    let mut image = RgbImage::new(canvas_w, canvas_h);
    let lut = opts.colormap.lut();
    let [zlo, zhi] = z_range_nm;
    for (i, (&d, &zs)) in acc.density.iter().zip(&acc.zsum).enumerate() {
        if d <= 0.0 {
            continue;
        }
        let t = (f64::from(zs / d) - zlo) / (zhi - zlo);
        let c = lut[colour_index(t)];
        let b = (d / white).min(1.0);
        let px = c.map(|v| (f32::from(v) * b).round() as u8);
        image.put_pixel((i % w) as u32, (i / w) as u32, Rgb(px));
    }
    let scale_bar_nm = if annotate {
        Some(layout.draw(&mut image, h as u32, &lut, z_range_nm, p))
    } else {
        None
    };
    Ok(Rendering {
        image,
        extent: Extent {
            x_min_nm,
            x_max_nm: x_min_nm + wf * p,
            y_min_nm,
            y_max_nm: y_min_nm + hf * p,
        },
        pixel_nm: p,
        data_width_px: w as u32,
        data_height_px: h as u32,
        z_range_nm,
        rendered,
        scale_bar_nm,
    })
}

/// LUT index for a colormap position (clamped; NaN → 0).
fn colour_index(t: f64) -> usize {
    if t.is_nan() {
        0
    } else {
        (t.clamp(0.0, 1.0) * 255.0).round() as usize
    }
}

/// Encodes an RGB image as PNG.
pub fn encode_png(image: &RgbImage) -> Result<Vec<u8>, RenderError> {
    let mut buf = Vec::new();
    PngEncoder::new(&mut buf)
        .write_image(
            image.as_raw(),
            image.width(),
            image.height(),
            ExtendedColorType::Rgb8,
        )
        .map_err(|e| RenderError::Encode(e.to_string()))?;
    Ok(buf)
}

/// Renders `locs` and returns the PNG file bytes (for HTTP responses).
pub fn render_png_bytes(
    locs: &[Localization],
    opts: &RenderOptions,
) -> Result<Vec<u8>, RenderError> {
    encode_png(&render(locs, opts)?.image)
}

/// Renders `locs` and writes a PNG to `path` atomically; returns the rendering.
pub fn render_png(
    locs: &[Localization],
    opts: &RenderOptions,
    path: &Path,
) -> Result<Rendering, RenderError> {
    let r = render(locs, opts)?;
    let bytes = encode_png(&r.image)?;
    write_atomic(path, |w| w.write_all(&bytes)).map_err(|source| RenderError::Io {
        path: path.to_owned(),
        source,
    })?;
    Ok(r)
}

// ---------------------------------------------------------------------------------------------------------
// Annotation strip and bitmap font
// ---------------------------------------------------------------------------------------------------------

/// Sizes of the annotation strip for a canvas width (all px).
struct Layout {
    width: u32,
    /// Font scale: glyphs are 5s × 7s with a 6s advance.
    s: u32,
    margin: u32,
    bar_h: u32,
    strip_height: u32,
}

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);

impl Layout {
    fn new(width: u32) -> Self {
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
    fn draw(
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
fn nice_floor(v: f64) -> f64 {
    let e = 10f64.powf(v.log10().floor());
    [5.0, 2.0, 1.0]
        .into_iter()
        .map(|m| m * e)
        .find(|x| *x <= v)
        .unwrap_or(e)
}

/// `500 nm`, `2 µm`, `0.5 nm`.
fn format_length(nm: f64) -> String {
    if nm >= 1000.0 {
        format!("{} µm", nm / 1000.0)
    } else {
        format!("{nm} nm")
    }
}

fn fill(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, c: Rgb<u8>) {
    for yy in y..(y + h).min(img.height()) {
        for xx in x..(x + w).min(img.width()) {
            img.put_pixel(xx, yy, c);
        }
    }
}

/// 5×7 glyph rows (bit 4 = leftmost column) for the characters the labels use.
fn glyph(c: char) -> Option<[u8; 7]> {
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
fn text_width(text: &str, s: u32) -> u32 {
    (text.chars().count() as u32 * 6 * s).saturating_sub(s)
}

/// Draws `text` with its top-left corner at (x, y); characters without a glyph are left blank. Clipped to
/// the image.
fn draw_text(img: &mut RgbImage, x: u32, y: u32, text: &str, s: u32, c: Rgb<u8>) {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn loc(x: f64, y: f64, z: f64, unc: f64) -> Localization {
        let mut l = Localization::new(0, x, y, z);
        l.uncertainty_xy_nm = unc;
        l
    }

    fn bare(mode: RenderMode) -> RenderOptions {
        RenderOptions {
            mode,
            annotate: false,
            ..RenderOptions::default()
        }
    }

    fn is_black(p: &Rgb<u8>) -> bool {
        p.0 == [0, 0, 0]
    }

    #[test]
    fn size_positions_and_sub_pixel_convention() {
        let ext = Extent {
            x_min_nm: 0.0,
            x_max_nm: 1000.0,
            y_min_nm: 0.0,
            y_max_nm: 500.0,
        };
        // At pixel centres (c + 0.5)·10 nm, and one exactly on a pixel's left/top edge.
        let locs = [
            loc(105.0, 205.0, 0.0, 20.0),
            loc(805.0, 55.0, 100.0, 20.0),
            loc(500.0, 400.0, 50.0, 20.0),
        ];
        let opts = RenderOptions {
            extent: Some(ext),
            ..bare(RenderMode::Histogram)
        };
        let r = render(&locs, &opts).unwrap();
        assert_eq!(r.image.dimensions(), (100, 50));
        assert_eq!(
            (r.data_width_px, r.data_height_px, r.rendered),
            (100, 50, 3)
        );
        for (c, row) in [(10, 20), (80, 5), (50, 40)] {
            assert!(!is_black(r.image.get_pixel(c, row)), "({c}, {row})");
        }
        assert_eq!(r.pixel_of(500.0, 400.0), Some((50, 40)));
        assert_eq!(r.pixel_of(499.99, 400.0), Some((49, 40)));
        let lit = r.image.pixels().filter(|p| !is_black(p)).count();
        assert_eq!(lit, 3);

        // Gaussian: σ = 2 px; the spot is centred on its pixel, its neighbours are dimmer, far pixels black.
        let opts = RenderOptions {
            extent: Some(ext),
            ..bare(RenderMode::Gaussian)
        };
        let r = render(&locs[..1], &opts).unwrap();
        let lum = |c: u32, row: u32| {
            r.image
                .get_pixel(c, row)
                .0
                .iter()
                .map(|v| u32::from(*v))
                .sum::<u32>()
        };
        assert!(lum(10, 20) > lum(12, 20) && lum(12, 20) > lum(14, 20) && lum(14, 20) > 0);
        assert_eq!(lum(8, 20), lum(12, 20));
        assert_eq!(lum(10, 18), lum(10, 22));
        assert_eq!(lum(17, 20), 0);
        assert!(is_black(r.image.get_pixel(90, 45)));

        // With annotations the canvas is at least 256 px wide and has the strip below.
        let r = render(
            &locs,
            &RenderOptions {
                extent: Some(ext),
                ..RenderOptions::default()
            },
        )
        .unwrap();
        let layout = Layout::new(256);
        assert_eq!(r.image.dimensions(), (256, 50 + layout.strip_height));
    }

    #[test]
    fn gaussian_has_unit_mass_and_right_centroid() {
        let mut acc = Accumulator::new(64, 64, 10.0);
        let (px, py, sigma) = (30.3, 21.8, 2.7);
        acc.add_gaussian(px, py, sigma, 7.0);
        let mass: f64 = acc.density.iter().map(|d| f64::from(*d)).sum();
        // Truncated at ⌈3σ⌉ = 9 px ≥ 3σ on each side: mass ≥ (1 − 2·Q(3))² = 0.99461.
        assert!(mass > 0.9946 && mass <= 1.0 + 1e-5, "{mass}");
        let (mut cx, mut cy) = (0.0, 0.0);
        for (i, d) in acc.density.iter().enumerate() {
            cx += f64::from(*d) * ((i % 64) as f64 + 0.5);
            cy += f64::from(*d) * ((i / 64) as f64 + 0.5);
        }
        assert!(
            (cx / mass - px).abs() < 0.02 && (cy / mass - py).abs() < 0.02,
            "{} {}",
            cx / mass,
            cy / mass
        );
        let zmass: f64 = acc.zsum.iter().map(|d| f64::from(*d)).sum();
        assert!((zmass / mass - 7.0).abs() < 1e-4);
        // Near and beyond the edge: clipped, no panic.
        acc.add_gaussian(-3.0, 63.9, 10.0, 0.0);
        acc.add_gaussian(-1e6, 1e9, 10.0, 0.0);
    }

    #[test]
    fn auto_extent_is_padded_bounding_box() {
        // σ = 20 nm / 10 nm = 2 px → pad ⌈6⌉ = 6 px each side; span 1000 nm = 100 px → 112 px.
        let locs = [loc(0.0, 0.0, 0.0, 20.0), loc(1000.0, 300.0, 0.0, 20.0)];
        let r = render(&locs, &bare(RenderMode::Gaussian)).unwrap();
        assert_eq!((r.data_width_px, r.data_height_px), (112, 42));
        assert!(
            (r.extent.x_min_nm + 60.0).abs() < 1e-9 && (r.extent.x_max_nm - 1060.0).abs() < 1e-9
        );
        // Both points are inside and lit.
        for l in &locs {
            let (c, row) = r.pixel_of(l.x_nm, l.y_nm).unwrap();
            assert!(!is_black(r.image.get_pixel(c, row)));
        }
    }

    #[test]
    fn colour_follows_depth() {
        // Three isolated points at increasing z (histogram: each pixel density 1 = full brightness).
        let locs = [
            loc(0.0, 0.0, -500.0, 10.0),
            loc(500.0, 0.0, 0.0, 10.0),
            loc(1000.0, 0.0, 500.0, 10.0),
        ];
        let r = render(&locs, &bare(RenderMode::Histogram)).unwrap();
        assert_eq!(r.z_range_nm, [-500.0, 500.0]);
        let px: Vec<[u8; 3]> = locs
            .iter()
            .map(|l| {
                let (c, row) = r.pixel_of(l.x_nm, l.y_nm).unwrap();
                r.image.get_pixel(c, row).0
            })
            .collect();
        let lut = Colormap::Turbo.lut();
        assert_eq!(px, vec![lut[0], lut[128], lut[255]]);
        // Turbo: deep blue/violet at the bottom, green in the middle, red at the top.
        assert!(px[0][2] > px[0][0], "{:?}", px[0]);
        assert!(px[1][1] > px[1][0] && px[1][1] > px[1][2], "{:?}", px[1]);
        assert!(px[2][0] > px[2][2] && px[2][0] > px[2][1], "{:?}", px[2]);

        // Viridis: luminance increases with z; an explicit z range is honoured (z beyond it clamps).
        let opts = RenderOptions {
            colormap: Colormap::Viridis,
            z_range_nm: Some([-1000.0, 0.0]),
            ..bare(RenderMode::Histogram)
        };
        let r = render(&locs, &opts).unwrap();
        let lum: Vec<f64> = locs
            .iter()
            .map(|l| {
                let (c, row) = r.pixel_of(l.x_nm, l.y_nm).unwrap();
                luminance(r.image.get_pixel(c, row).0)
            })
            .collect();
        assert!(lum[0] < lum[1], "{lum:?}");
        assert_eq!(lum[1], lum[2]);
    }

    fn srgb_to_linear(v: f64) -> f64 {
        if v <= 0.04045 {
            v / 12.92
        } else {
            ((v + 0.055) / 1.055).powf(2.4)
        }
    }

    /// Relative luminance of an 8-bit sRGB colour.
    fn luminance(c: [u8; 3]) -> f64 {
        let lin = |v: u8| srgb_to_linear(f64::from(v) / 255.0);
        0.2126 * lin(c[0]) + 0.7152 * lin(c[1]) + 0.0722 * lin(c[2])
    }

    #[test]
    fn colormaps_match_reference_and_viridis_is_monotone() {
        // matplotlib viridis endpoints and midpoint: #440154, #21918c, #fde725.
        let lut = Colormap::Viridis.lut();
        for (got, want) in [
            (lut[0], [0x44, 0x01, 0x54]),
            (lut[128], [0x21, 0x91, 0x8c]),
            (lut[255], [0xfd, 0xe7, 0x25]),
        ] {
            for ch in 0..3 {
                assert!(got[ch].abs_diff(want[ch]) <= 4, "{got:?} vs {want:?}");
            }
        }
        // Luminance strictly increasing along the continuous map, non-decreasing along the 8-bit LUT.
        let lum_f = |c: [f64; 3]| {
            0.2126 * srgb_to_linear(c[0])
                + 0.7152 * srgb_to_linear(c[1])
                + 0.0722 * srgb_to_linear(c[2])
        };
        let lum: Vec<f64> = (0..=1000)
            .map(|i| lum_f(Colormap::Viridis.rgb(f64::from(i) / 1000.0)))
            .collect();
        assert!(
            lum.windows(2).all(|w| w[1] > w[0]),
            "viridis luminance not increasing"
        );
        // Turbo against its published table (entries 0, 64, 128, 192, 255, ×255 rounded).
        let lut = Colormap::Turbo.lut();
        for (i, want) in [
            (0, [48, 18, 59]),
            (64, [40, 188, 235]),
            (128, [164, 252, 60]),
            (192, [251, 126, 33]),
            (255, [122, 4, 3]),
        ] {
            for ch in 0..3 {
                assert!(
                    lut[i][ch].abs_diff(want[ch]) <= 2,
                    "turbo[{i}] = {:?} vs {want:?}",
                    lut[i]
                );
            }
        }
        // Turbo runs blue → green → red.
        let t = Colormap::Turbo;
        let [r, g, b] = t.rgb(0.15);
        assert!(b > r && b > g, "{r} {g} {b}");
        let [r, g, b] = t.rgb(0.5);
        assert!(g > r && g > b, "{r} {g} {b}");
        let [r, g, b] = t.rgb(0.9);
        assert!(r > g && r > b, "{r} {g} {b}");
        assert_eq!(t.rgb(f64::NAN), t.rgb(0.0));
        assert_eq!(t.rgb(2.0), t.rgb(1.0));
    }

    #[test]
    fn png_bytes_decode_to_the_rendering() {
        let locs: Vec<Localization> = (0..50)
            .map(|i| {
                loc(
                    f64::from(i) * 37.0,
                    f64::from(i % 7) * 51.0,
                    f64::from(i) * 20.0,
                    15.0,
                )
            })
            .collect();
        let r = render(&locs, &RenderOptions::default()).unwrap();
        let bytes = render_png_bytes(&locs, &RenderOptions::default()).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .unwrap()
            .to_rgb8();
        assert_eq!(decoded, r.image);

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("render.png");
        render_png(&locs, &RenderOptions::default(), &path).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn annotation_strip_has_colour_bar_scale_bar_and_labels() {
        let locs = [
            loc(0.0, 0.0, -1500.0, 10.0),
            loc(4000.0, 2000.0, 2300.0, 10.0),
        ];
        let r = render(&locs, &RenderOptions::default()).unwrap();
        let w = r.image.width();
        assert_eq!(w, r.data_width_px.max(256));
        let layout = Layout::new(w);
        let y = r.data_height_px + layout.margin + 1;
        let lut = Colormap::Turbo.lut();
        assert_eq!(r.image.get_pixel(layout.margin, y).0, lut[0]);
        assert_eq!(r.image.get_pixel(w / 2 - layout.margin - 1, y).0, lut[255]);
        // Scale bar: a 1-2-5 length whose white run has the right number of pixels.
        let len = r.scale_bar_nm.unwrap();
        let mantissa = len / 10f64.powf(len.log10().floor());
        assert!(
            [1.0, 2.0, 5.0].iter().any(|m| (mantissa - m).abs() < 1e-9),
            "{len}"
        );
        let white_run = (w / 2..w)
            .filter(|x| r.image.get_pixel(*x, y).0 == [255; 3])
            .count() as f64;
        assert_eq!(white_run, (len / r.pixel_nm).round());
        assert!(white_run <= f64::from(w / 2));
        // Some label pixels are drawn in the text row.
        let text_row = y - 1 + layout.bar_h + 2 * layout.s;
        let lit = (0..w)
            .filter(|x| r.image.get_pixel(*x, text_row + 3).0 == [255; 3])
            .count();
        assert!(lit > 10, "{lit}");
        assert_eq!(format_length(500.0), "500 nm");
        assert_eq!(format_length(2000.0), "2 µm");
        assert_eq!(nice_floor(730.0), 500.0);
        assert_eq!(nice_floor(0.3), 0.2);
        assert_eq!(nice_floor(1000.0), 1000.0);
    }

    #[test]
    fn font_draws_known_glyphs() {
        let mut img = RgbImage::new(12, 8);
        draw_text(&mut img, 0, 0, "1-", 1, WHITE);
        let bits: Vec<String> = (0..7)
            .map(|r| {
                (0..11)
                    .map(|c| {
                        if is_black(img.get_pixel(c, r)) {
                            '.'
                        } else {
                            '#'
                        }
                    })
                    .collect()
            })
            .collect();
        assert_eq!(
            bits,
            vec![
                "..#........",
                ".##........",
                "..#........",
                "..#...#####",
                "..#........",
                "..#........",
                ".###.......",
            ]
        );
        for c in "0123456789.-µumnz ".chars() {
            assert!(glyph(c).is_some(), "{c}");
        }
        assert_eq!(text_width("2 µm", 2), 46);
        // Drawing off the edge clips instead of panicking.
        draw_text(&mut img, 10, 6, "888", 3, WHITE);
    }

    #[test]
    fn errors_for_empty_oversize_and_invalid_options() {
        assert!(matches!(
            render(&[], &RenderOptions::default()),
            Err(RenderError::Empty)
        ));
        let nan = [
            loc(f64::NAN, 0.0, 0.0, 1.0),
            loc(0.0, 0.0, f64::INFINITY, 1.0),
        ];
        assert!(matches!(
            render(&nan, &RenderOptions::default()),
            Err(RenderError::Empty)
        ));
        let far = [loc(0.0, 0.0, 0.0, 10.0), loc(100_000.0, 0.0, 0.0, 10.0)];
        match render(&far, &RenderOptions::default()) {
            Err(RenderError::TooLarge { width, max, .. }) => assert!(width > 10_000 && max == 8192),
            other => panic!("{other:?}"),
        }
        // A larger pixel makes it fit.
        let r = render(
            &far,
            &RenderOptions {
                pixel_nm: 20.0,
                ..RenderOptions::default()
            },
        )
        .unwrap();
        assert!(r.data_width_px <= 8192);
        for opts in [
            RenderOptions {
                pixel_nm: f64::NAN,
                ..RenderOptions::default()
            },
            RenderOptions {
                pixel_nm: 0.0,
                ..RenderOptions::default()
            },
            RenderOptions {
                saturation_percentile: 0.0,
                ..RenderOptions::default()
            },
            RenderOptions {
                max_sigma_px: 0.1,
                ..RenderOptions::default()
            },
            RenderOptions {
                max_size_px: 100_000,
                ..RenderOptions::default()
            },
            RenderOptions {
                z_range_nm: Some([1.0, 1.0]),
                ..RenderOptions::default()
            },
            RenderOptions {
                extent: Some(Extent {
                    x_min_nm: 0.0,
                    x_max_nm: f64::NAN,
                    y_min_nm: 0.0,
                    y_max_nm: 1.0,
                }),
                ..RenderOptions::default()
            },
        ] {
            assert!(
                matches!(render(&far, &opts), Err(RenderError::InvalidOption { .. })),
                "{opts:?}"
            );
        }
    }
}
