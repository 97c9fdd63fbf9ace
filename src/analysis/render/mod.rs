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
//! [`render_png`] writes a PNG atomically; [`render_png_bytes`] returns the PNG for HTTP responses. The
//! annotation strip and its font are in `annotation.rs`.

use std::path::{Path, PathBuf};

use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder, Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use crate::io::table::{write_atomic, Localization};

mod annotation;
#[cfg(test)]
mod tests;

use annotation::Layout;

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
