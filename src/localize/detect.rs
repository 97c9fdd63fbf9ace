//! Candidate detection on deconvolved frames: threshold + local maxima + weighted centroid (thesis §2.6.2).
//!
//! After Wiener deconvolution ([`crate::localize::deconvolve`]) every emitter is a compact, roughly Gaussian spot
//! and the noise is band-limited, which makes plain intensity thresholding viable (§2.6.2). The steps:
//!
//! 1. **Background and noise** ([`estimate_background_noise`]): a robust location/scale estimate of all
//!    finite pixels. Start from the median and `1.4826 · MAD` (of every k-th pixel on frames larger than
//!    2 × 16,384 px: only the start depends on them), then iterate a 3σ-clipped mean and
//!    standard deviation (divided by 0.98658, the standard deviation of a unit Gaussian truncated at
//!    ±3σ) until it settles. The clipped mean is unbiased on low, integer-valued (Poisson) counts,
//!    where a median is quantised. Spots cover a small part of a sparse frame and are clipped. On a
//!    deconvolved frame the noise is spatially correlated; that does not bias these per-pixel
//!    estimates; it only lowers the number of independent noise peaks.
//! 2. **Local maxima** above `background + threshold_sigma · noise`, in the 8-neighbourhood. Ties are
//!    broken by raster order: a pixel must be strictly greater than its neighbours that come before it
//!    (row-major) and at least equal to those after it, so a flat two-pixel top yields its first pixel.
//! 3. **Non-maximum suppression**: maxima are visited from brightest to dimmest (equal values in raster
//!    order); a maximum closer than `min_separation_px` (Euclidean, between peak pixels) to an already
//!    accepted one is dropped.
//! 4. **Border exclusion**: maxima with a peak pixel within `border_px` of the frame edge are not
//!    reported. They still suppress dimmer maxima near them (those are most likely the same spot).
//! 5. **Weighted centroid** of the background-subtracted pixels in the `(2·centroid_radius_px + 1)²`
//!    window around the peak (clipped at the frame edge). Negative weights are clamped to zero for the
//!    position; [`Candidate::sum`] is the unclamped background-subtracted sum (a flux estimate).
//!
//! **Non-finite pixels** (NaN, ±∞) are ignored: never a candidate, not a neighbour in the maximum test,
//! excluded from the background/noise estimate and from centroid sums.
//!
//! Coordinates: rows = y, cols = x; sub-pixel positions use the crate convention that the centre of
//! pixel `(r, c)` is at `(x, y) = (c + 0.5, r + 0.5)` px. Intensities keep the frame's units
//! (photoelectrons in the pipeline).
//!
//! [`Detector`] keeps all scratch buffers so that repeated calls allocate nothing but the output
//! (nothing at all with [`Detector::candidates_into`] once the output has grown); [`candidates`] is a
//! convenience wrapper.

use ndarray::ArrayView2;

use crate::util::simd::{self, clipped_lane_sums, MOMENT_LANES};

/// Errors from validating detection parameters.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DetectError {
    /// A parameter is out of its valid range (name and value given).
    #[error("invalid detection parameter {name} = {value}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Offending value.
        value: f64,
    },
}

/// Largest accepted `min_separation_px` and `centroid_radius_px` (px).
pub const MAX_WINDOW_PX: usize = 256;

/// Clipping half-width of the sigma-clipped noise estimate (in σ).
const CLIP_SIGMA: f64 = 3.0;
/// Standard deviation of a unit Gaussian truncated at ±[`CLIP_SIGMA`].
const CLIP_STD_FACTOR: f64 = 0.986_580;
/// MAD → σ for a Gaussian.
const MAD_TO_SIGMA: f64 = 1.482_602;
/// Frames with more pixels start the sigma clipping from the median and MAD of a regular subsample of
/// about this many pixels (every `⌊n / START_SAMPLE_PX⌋`-th one).
const START_SAMPLE_PX: usize = 16_384;

/// Detection parameters (see the module docs for their exact meaning).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectParams {
    /// Threshold above the background in units of the noise σ (dimensionless). Default 5.
    pub threshold_sigma: f64,
    /// Minimum Euclidean distance between reported peak pixels (px). Default 4.
    pub min_separation_px: usize,
    /// Half-width of the square centroid window (px); the window is `2·r + 1` px wide. Default 2.
    pub centroid_radius_px: usize,
    /// Peaks closer than this to the frame edge are not reported (px). Default 2.
    pub border_px: usize,
    /// Lower bound of the noise σ used for the threshold (frame units): keeps the threshold of an empty,
    /// noise-free frame above zero. Default 0.
    pub min_noise: f64,
}

impl Default for DetectParams {
    fn default() -> Self {
        DetectParams {
            threshold_sigma: 5.0,
            min_separation_px: 4,
            centroid_radius_px: 2,
            border_px: 2,
            min_noise: 0.0,
        }
    }
}

impl DetectParams {
    /// Checks the parameters: finite threshold, windows ≤ [`MAX_WINDOW_PX`].
    ///
    /// [`Detector::candidates`] does not fail: with a NaN threshold it reports nothing, and it clamps
    /// windows to [`MAX_WINDOW_PX`]; call this at the edge to reject such input instead.
    ///
    /// # Errors
    /// [`DetectError::InvalidParameter`] naming the first offending field.
    pub fn validate(&self) -> Result<(), DetectError> {
        if !self.threshold_sigma.is_finite() {
            return Err(DetectError::InvalidParameter {
                name: "threshold_sigma",
                value: self.threshold_sigma,
            });
        }
        for (name, v) in [
            ("min_separation_px", self.min_separation_px),
            ("centroid_radius_px", self.centroid_radius_px),
        ] {
            if v > MAX_WINDOW_PX {
                return Err(DetectError::InvalidParameter {
                    name,
                    value: v as f64,
                });
            }
        }
        Ok(())
    }
}

/// One detected candidate spot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Weighted-centroid x (px, centre of the first pixel = 0.5).
    pub x_px: f64,
    /// Weighted-centroid y (px, centre of the first pixel = 0.5).
    pub y_px: f64,
    /// Row of the peak pixel.
    pub row: usize,
    /// Column of the peak pixel.
    pub col: usize,
    /// Peak pixel value (frame units, background included).
    pub peak: f32,
    /// Frame background level used (frame units per pixel).
    pub background: f32,
    /// Frame noise σ used (frame units per pixel).
    pub noise: f32,
    /// Background-subtracted sum over the centroid window (frame units).
    pub sum: f32,
}

/// Reusable detector holding scratch buffers (pixel copy, maxima list, suppression mask).
#[derive(Debug, Default, Clone)]
pub struct Detector {
    values: Vec<f32>,
    maxima: Vec<(f32, usize)>,
    suppressed: Vec<bool>,
    peaks: Vec<(usize, usize, f32)>,
}

impl Detector {
    /// Creates a detector with empty scratch buffers (they grow on first use).
    pub fn new() -> Self {
        Self::default()
    }

    /// Robust `(background, noise σ)` of the finite pixels of `img` (frame units); `(0, 0)` if none.
    pub fn background_noise(&mut self, img: ArrayView2<f32>) -> (f32, f32) {
        // The median and MAD only start the clipping (its fixed point does not depend on them beyond the
        // 1e-4 σ convergence test), so on large frames they come from a regular subsample: selecting among
        // all pixels cost more than the clipping passes.
        let step = (img.len() / START_SAMPLE_PX).max(1);
        self.fill_finite(img, step);
        if self.values.is_empty() && step > 1 {
            self.fill_finite(img, 1);
        }
        let n = self.values.len();
        if n == 0 {
            return (0.0, 0.0);
        }
        let vals = &mut self.values[..];
        let (_, &mut med, _) = vals.select_nth_unstable_by(n / 2, f32::total_cmp);
        for v in vals.iter_mut() {
            *v = (*v - med).abs();
        }
        let (_, &mut mad, _) = vals.select_nth_unstable_by(n / 2, f32::total_cmp);
        let mut loc = f64::from(med);
        let mut scale = MAD_TO_SIGMA * f64::from(mad);
        if scale <= 0.0 {
            // More than half the pixels are equal: start from the plain moments instead.
            let (m, s) = moments(img, f64::NEG_INFINITY, f64::INFINITY);
            loc = m;
            scale = s;
        }
        if scale <= 0.0 {
            return (loc as f32, 0.0);
        }
        for _ in 0..20 {
            let (lo, hi) = (loc - CLIP_SIGMA * scale, loc + CLIP_SIGMA * scale);
            let (m, s) = moments(img, lo, hi);
            let s = s / CLIP_STD_FACTOR;
            // Converged to 1e-4 of σ: far below any effect on a k·σ threshold (< 1e-3 σ), in fewer passes
            // than 1e-6 (each pass reads the whole frame).
            let converged = (m - loc).abs() <= 1e-4 * scale && (s - scale).abs() <= 1e-4 * scale;
            loc = m;
            scale = s;
            if converged || scale <= 0.0 {
                break;
            }
        }
        (loc as f32, scale.max(0.0) as f32)
    }

    /// Fills `values` with every `step`-th pixel of `img` (raster order) that is finite.
    fn fill_finite(&mut self, img: ArrayView2<f32>, step: usize) {
        self.values.clear();
        match img.as_slice() {
            Some(sl) => self
                .values
                .extend(sl.iter().step_by(step).copied().filter(|v| v.is_finite())),
            None => self
                .values
                .extend(img.iter().step_by(step).copied().filter(|v| v.is_finite())),
        }
    }

    /// Detects candidates in `img` (rows = y, cols = x); allocates only the returned vector.
    pub fn candidates(&mut self, img: ArrayView2<f32>, params: &DetectParams) -> Vec<Candidate> {
        let mut out = Vec::new();
        self.candidates_into(img, params, &mut out);
        out
    }

    /// As [`Detector::candidates`], writing into `out` (cleared first); allocation-free once the
    /// scratch buffers and `out` have grown to size.
    pub fn candidates_into(
        &mut self,
        img: ArrayView2<f32>,
        params: &DetectParams,
        out: &mut Vec<Candidate>,
    ) {
        out.clear();
        let (h, w) = img.dim();
        if h == 0 || w == 0 {
            return;
        }
        let (bg, noise) = self.background_noise(img);
        let noise = noise.max(params.min_noise as f32);
        let threshold = f64::from(bg) + params.threshold_sigma * f64::from(noise);
        if threshold.is_nan() {
            return;
        }

        let mut peaks = std::mem::take(&mut self.peaks);
        self.peaks_into(
            img,
            threshold,
            params.min_separation_px,
            params.border_px,
            &mut peaks,
        );
        let rad = params.centroid_radius_px.min(MAX_WINDOW_PX);
        out.extend(
            peaks
                .iter()
                .map(|&(r, c, peak)| centroid(img, r, c, rad, peak, bg, noise)),
        );
        self.peaks = peaks;
    }

    /// Local maxima of `img` above `threshold` (frame units) after non-maximum suppression, brightest
    /// first: steps 2–4 of the module docs with `min_separation_px` and `border_px` as in
    /// [`DetectParams`]; `out` (cleared first) receives `(row, col, value)`. Allocation-free once the
    /// scratch buffers and `out` have grown.
    pub fn peaks_into(
        &mut self,
        img: ArrayView2<f32>,
        threshold: f64,
        min_separation_px: usize,
        border_px: usize,
        out: &mut Vec<(usize, usize, f32)>,
    ) {
        out.clear();
        let (h, w) = img.dim();
        if h == 0 || w == 0 || threshold.is_nan() {
            return;
        }
        // 1. Local maxima above threshold (raster-order tie break).
        self.maxima.clear();
        for r in 0..h {
            for c in 0..w {
                let v = img[[r, c]];
                if !v.is_finite() || f64::from(v) <= threshold {
                    continue;
                }
                let mut is_max = true;
                'nb: for dr in -1isize..=1 {
                    for dc in -1isize..=1 {
                        if dr == 0 && dc == 0 {
                            continue;
                        }
                        let (rr, cc) = (r as isize + dr, c as isize + dc);
                        if rr < 0 || cc < 0 || rr >= h as isize || cc >= w as isize {
                            continue;
                        }
                        let nv = img[[rr as usize, cc as usize]];
                        if !nv.is_finite() {
                            continue;
                        }
                        let before = dr < 0 || (dr == 0 && dc < 0);
                        if (before && v <= nv) || (!before && v < nv) {
                            is_max = false;
                            break 'nb;
                        }
                    }
                }
                if is_max {
                    self.maxima.push((v, r * w + c));
                }
            }
        }
        self.maxima
            .sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));

        // 2. Greedy non-maximum suppression, border exclusion, centroid.
        self.suppressed.clear();
        self.suppressed.resize(h * w, false);
        let sep = min_separation_px.min(MAX_WINDOW_PX);
        let border = border_px;
        let sep2 = (sep * sep) as isize;
        for &(peak, idx) in &self.maxima {
            if self.suppressed[idx] {
                continue;
            }
            let (r, c) = (idx / w, idx % w);
            if sep > 1 {
                let s = sep as isize - 1;
                for dr in -s..=s {
                    for dc in -s..=s {
                        if dr * dr + dc * dc >= sep2 {
                            continue;
                        }
                        let (rr, cc) = (r as isize + dr, c as isize + dc);
                        if rr >= 0 && cc >= 0 && rr < h as isize && cc < w as isize {
                            self.suppressed[rr as usize * w + cc as usize] = true;
                        }
                    }
                }
            }
            // Excluded if fewer than `border` pixels lie between the peak pixel and an edge.
            if r < border || c < border || r + border >= h || c + border >= w {
                continue;
            }
            out.push((r, c, peak));
        }
    }
}

/// Mean and standard deviation (f64) of finite pixels with values in `[lo, hi]`; `(lo, 0)`-ish if empty.
fn moments(img: ArrayView2<f32>, lo: f64, hi: f64) -> (f64, f64) {
    let (mut n, mut s, mut s2) = (0usize, 0.0f64, 0.0f64);
    // Shift by a rough centre for numerical stability of the one-pass variance.
    let shift = if lo.is_finite() && hi.is_finite() {
        0.5 * (lo + hi)
    } else {
        img.iter()
            .copied()
            .find(|v| v.is_finite())
            .map_or(0.0, f64::from)
    };
    let mut add = |v: f32| {
        let v = f64::from(v);
        if v.is_finite() && v >= lo && v <= hi {
            let d = v - shift;
            n += 1;
            s += d;
            s2 += d * d;
        }
    };
    match img.as_slice() {
        Some(sl) => {
            // Branch-free lane sums over chunks (this runs ≈ 5× per frame and channel inside the sigma
            // clipping), then the remainder.
            let (chunks, rest) = sl.as_chunks::<MOMENT_LANES>();
            let sums = clipped_lane_sums(chunks, lo, hi, shift);
            for &v in rest {
                add(v);
            }
            n += sums[0].iter().sum::<f64>() as usize;
            s += sums[1].iter().sum::<f64>();
            s2 += sums[2].iter().sum::<f64>();
        }
        None => img.iter().for_each(|&v| add(v)),
    }
    if n == 0 {
        return (shift, 0.0);
    }
    let mean = s / n as f64;
    let var = (s2 / n as f64 - mean * mean).max(0.0);
    (shift + mean, var.sqrt())
}

/// Weighted centroid of background-subtracted pixels in the window of half-width `rad` around (r, c).
fn centroid(
    img: ArrayView2<f32>,
    r: usize,
    c: usize,
    rad: usize,
    peak: f32,
    bg: f32,
    noise: f32,
) -> Candidate {
    let (h, w) = img.dim();
    let bgd = f64::from(bg);
    let (mut sum, mut sw, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for rr in r.saturating_sub(rad)..(r + rad + 1).min(h) {
        for cc in c.saturating_sub(rad)..(c + rad + 1).min(w) {
            let v = img[[rr, cc]];
            if !v.is_finite() {
                continue;
            }
            let d = f64::from(v) - bgd;
            sum += d;
            let wgt = d.max(0.0);
            sw += wgt;
            sx += wgt * (cc as f64 + 0.5);
            sy += wgt * (rr as f64 + 0.5);
        }
    }
    let (x_px, y_px) = if sw > 0.0 {
        (sx / sw, sy / sw)
    } else {
        (c as f64 + 0.5, r as f64 + 0.5)
    };
    Candidate {
        x_px,
        y_px,
        row: r,
        col: c,
        peak,
        background: bg,
        noise,
        sum: sum as f32,
    }
}

/// Robust `(background, noise σ)` of the finite pixels of `img` (frame units); allocates a scratch copy.
pub fn estimate_background_noise(img: ArrayView2<f32>) -> (f32, f32) {
    Detector::new().background_noise(img)
}

/// The candidate at peak pixel `(r, c)` of `img`: weighted centroid of the background-subtracted pixels
/// in the `(2·rad + 1)²` window (step 5 of the module docs); `bg`, `noise` as in [`Candidate`].
pub fn candidate_at(
    img: ArrayView2<f32>,
    r: usize,
    c: usize,
    rad: usize,
    bg: f32,
    noise: f32,
) -> Candidate {
    let peak = img.get([r, c]).copied().unwrap_or(f32::NAN);
    centroid(img, r, c, rad.min(MAX_WINDOW_PX), peak, bg, noise)
}

/// Joint biplane detection statistic: for every pixel `p` of channel 1 (row-major index `i`), the largest
/// over the depths `k` of `(n1(p) + n2(map[i] + offsets[k])) / √2`, where `n1`, `n2` are the two
/// channels' noise-normalised detection images (dimensionless, unit noise σ, zero background),
/// `map[i]` the channel-2 position (px, pixel centres at `c + 0.5`) of pixel `i`'s centre and
/// `offsets[k]` the channel-2 displacement (px) of an emitter at depth `k`; `n2` is sampled bilinearly.
/// An emitter whose photons are split between the channels adds its two normalised peaks, so it is
/// `√2` times more significant than in either channel when both get the same share. A depth counts only
/// where both channels reach `min_channel` (σ) — a bright spot in one channel alone then does not
/// raise every channel-1 pixel whose disparity segment crosses it — and only where the channel-2 sample
/// lies inside `n2`. `stat` (channel-1 shape) receives the statistic (`−∞` where no depth counts or
/// within `border` px of the edge), `best` the index of the best depth (`u16::MAX` where none).
///
/// Pixels whose statistic cannot exceed `above` are skipped (`−∞`, `u16::MAX`): their bound is `n1` plus the
/// largest `n2` in the box that holds every sample of their disparity segment (a sliding maximum of `n2`,
/// into `boxmax`). The local maxima above `above` ([`Detector::peaks_into`] with that threshold) are then
/// those of the whole statistic; `above = −∞` computes every pixel. In a sparse frame most pixels' segments
/// hold only noise, and the depth scan runs only near emitters. Allocation-free once `best` and `boxmax`
/// have grown.
///
/// # Errors
/// [`DetectError::InvalidParameter`] when `map` or `stat` does not match the shape of `n1`, or there are
/// more than 65,535 depths.
#[allow(clippy::too_many_arguments)]
pub fn joint_statistic_into(
    n1: ArrayView2<f32>,
    n2: ArrayView2<f32>,
    map: &[(f32, f32)],
    offsets: &[(f32, f32)],
    min_channel: f32,
    border: usize,
    above: f64,
    stat: &mut ndarray::Array2<f32>,
    best: &mut Vec<u16>,
    boxmax: &mut Vec<f32>,
) -> Result<(), DetectError> {
    let (h, w) = n1.dim();
    if map.len() != h * w {
        return Err(DetectError::InvalidParameter {
            name: "map length",
            value: map.len() as f64,
        });
    }
    if stat.dim() != (h, w) {
        return Err(DetectError::InvalidParameter {
            name: "stat rows",
            value: stat.nrows() as f64,
        });
    }
    if offsets.len() >= usize::from(u16::MAX) {
        return Err(DetectError::InvalidParameter {
            name: "depths",
            value: offsets.len() as f64,
        });
    }
    best.clear();
    best.resize(h * w, u16::MAX);
    stat.fill(f32::NEG_INFINITY);
    let (h2, w2) = n2.dim();
    if h2 < 2 || w2 < 2 {
        return Ok(());
    }
    let inv_sqrt2 = std::f32::consts::FRAC_1_SQRT_2;
    // Channel 2 as one row-major slice (no per-sample bounds checks of 2D indexing in the depth loop).
    let n2c = n2.as_standard_layout();
    let Some(n2s) = n2c.as_slice() else {
        return Ok(());
    };
    let avx2 = simd::Avx2Fma::active();
    // The samples of a pixel whose channel-2 position is (mx, my) lie in columns ⌊mx + ox_min − ½⌋ …
    // ⌊mx + ox_max − ½⌋ + 1 (rows likewise): a box of `bw × bh` from the first (one more for rounding).
    let skip = above > f64::NEG_INFINITY && !offsets.is_empty();
    let (ox_min, oy_min) = offsets.iter().fold((f32::INFINITY, f32::INFINITY), |m, o| {
        (m.0.min(o.0), m.1.min(o.1))
    });
    let mut box_off = 0;
    if skip {
        let (ox_max, oy_max) = offsets
            .iter()
            .fold((f32::NEG_INFINITY, f32::NEG_INFINITY), |m, o| {
                (m.0.max(o.0), m.1.max(o.1))
            });
        let span = |a: f32, b: f32| (f64::from(b) - f64::from(a)).ceil().max(0.0) as usize + 3;
        box_off = box_max(
            n2s,
            w2,
            h2,
            span(ox_min, ox_max),
            span(oy_min, oy_max),
            boxmax,
        );
    }
    for r in border..h.saturating_sub(border) {
        for c in border..w.saturating_sub(border) {
            let a = n1[[r, c]];
            if a.is_nan() || a < min_channel {
                continue;
            }
            let (mx, my) = map[r * w + c];
            if skip {
                // The first sample column and row (the kernel's f32 operations: monotone in the offset).
                let (fx, fy) = ((mx + ox_min - 0.5).floor(), (my + oy_min - 0.5).floor());
                // No valid sample: a sample needs column c0 + 1 < w2 and row r0 + 1 < h2.
                if fx >= (w2 - 1) as f32 || fy >= (h2 - 1) as f32 {
                    continue;
                }
                let (c0, r0) = (fx.max(0.0) as usize, fy.max(0.0) as usize);
                let m = boxmax[box_off + r0 * w2 + c0];
                // A bilinear sample is a convex combination of its 4 pixels (f32 rounding: the margin).
                let t = f64::from(a) + f64::from(m);
                let bound = t * std::f64::consts::FRAC_1_SQRT_2 + t.abs() * 1e-5 + 1e-6;
                if !(m >= min_channel && bound > above) {
                    continue;
                }
            }
            // Depths 0 … k0 − 1 by the AVX2 kernel (same samples bit for bit, same first-maximum rule;
            // none without it), the rest (or all) below.
            let (mut top, mut kbest, k0) =
                simd::depth_scan(avx2, n2s, (w2, h2), (mx, my), offsets, min_channel);
            for (k, &(ox, oy)) in offsets.iter().enumerate().skip(k0) {
                // Bilinear sample at pixel-index coordinates (centre of pixel (r, c) at (c + 0.5, r + 0.5)).
                let (fx, fy) = (mx + ox - 0.5, my + oy - 0.5);
                if !(fx >= 0.0 && fy >= 0.0) {
                    continue;
                }
                let (c0, r0) = (fx as usize, fy as usize);
                if c0 + 1 >= w2 || r0 + 1 >= h2 {
                    continue;
                }
                let (tx, ty) = (fx - c0 as f32, fy - r0 as f32);
                let i = r0 * w2 + c0;
                let (p00, p01) = (n2s[i], n2s[i + 1]);
                let (p10, p11) = (n2s[i + w2], n2s[i + w2 + 1]);
                let v =
                    (1.0 - ty) * ((1.0 - tx) * p00 + tx * p01) + ty * ((1.0 - tx) * p10 + tx * p11);
                if v >= min_channel && v > top {
                    top = v;
                    kbest = k as u16;
                }
            }
            if kbest != u16::MAX {
                stat[[r, c]] = (a + top) * inv_sqrt2;
                best[r * w + c] = kbest;
            }
        }
    }
    Ok(())
}

/// `out[r·w + c]` = the largest non-NaN value of `img` (`w × h`, row-major) in rows `r … r + bh − 1` and
/// columns `c … c + bw − 1` (clipped to the image; −∞ where all are NaN): window maxima by doubling
/// (`m_{2s}[c] = max(m_s[c], m_s[c + s])`), row-wise then column-wise, between the two halves of `buf`
/// (plain loops over whole rows with NaN already replaced: they vectorise to `vmaxps`). The result is
/// `buf[..w·h]` or `buf[w·h..]`; its offset is returned.
fn box_max(img: &[f32], w: usize, h: usize, bw: usize, bh: usize, buf: &mut Vec<f32>) -> usize {
    let n = w * h;
    buf.clear();
    buf.extend(
        img[..n]
            .iter()
            .map(|&v| if v.is_nan() { f32::NEG_INFINITY } else { v }),
    );
    buf.resize(2 * n, f32::NEG_INFINITY);
    let max = |a: f32, b: f32| if a > b { a } else { b };
    // The window shifts: 1, 2, 4, … while the window fits, then the rest (window s + d, d ≤ s).
    let shifts = |len: usize| {
        let mut v = [0usize; 64];
        let (mut k, mut s) = (0, 1);
        while 2 * s <= len {
            v[k] = s;
            k += 1;
            s *= 2;
        }
        if s < len {
            v[k] = len - s;
            k += 1;
        }
        (v, k)
    };
    let mut cur = 0; // offset of the current maxima
    let (sx, kx) = shifts(bw.min(w));
    for &d in &sx[..kx] {
        let (lo, hi) = buf.split_at_mut(n);
        let (src, dst) = if cur == 0 { (&*lo, hi) } else { (&*hi, lo) };
        for (s, o) in src.chunks_exact(w).zip(dst.chunks_exact_mut(w)) {
            // Columns whose window reaches past the row keep their clipped maximum.
            for ((o, &a), &b) in o.iter_mut().zip(s).zip(&s[d..]) {
                *o = max(a, b);
            }
            o[w - d..].copy_from_slice(&s[w - d..]);
        }
        cur = n - cur;
    }
    let (sy, ky) = shifts(bh.min(h));
    for &d in &sy[..ky] {
        let (lo, hi) = buf.split_at_mut(n);
        let (src, dst) = if cur == 0 { (&*lo, hi) } else { (&*hi, lo) };
        for ((o, &a), &b) in dst[..n - d * w].iter_mut().zip(src).zip(&src[d * w..]) {
            *o = max(a, b);
        }
        dst[n - d * w..].copy_from_slice(&src[n - d * w..]);
        cur = n - cur;
    }
    cur
}

/// Convenience wrapper: detects candidates in `img` with a fresh [`Detector`].
pub fn candidates(img: ArrayView2<f32>, params: &DetectParams) -> Vec<Candidate> {
    Detector::new().candidates(img, params)
}

#[cfg(test)]
mod tests;
