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

/// Lanes of [`clipped_lane_sums`]: lane `t` sums the elements `t`, `t + 8`, … .
const MOMENT_LANES: usize = 8;

/// Per-lane count, `Σ (v − shift)` and `Σ (v − shift)²` over the finite values `v ∈ [lo, hi]` of `chunks`
/// (values and sums in f64): the AVX2 kernel when the CPU has it, else the portable lanes; bit-identical.
fn clipped_lane_sums(
    chunks: &[[f32; MOMENT_LANES]],
    lo: f64,
    hi: f64,
    shift: f64,
) -> [[f64; MOMENT_LANES]; 3] {
    #[cfg(target_arch = "x86_64")]
    if crate::util::simd::simd_active() {
        #[allow(unsafe_code)]
        // SAFETY: `simd_active()` returned true: the CPU has AVX2 and FMA.
        return unsafe { clipped_lane_sums_avx2(chunks, lo, hi, shift) };
    }
    clipped_lane_sums_portable(chunks, lo, hi, shift)
}

/// Portable [`clipped_lane_sums`].
fn clipped_lane_sums_portable(
    chunks: &[[f32; MOMENT_LANES]],
    lo: f64,
    hi: f64,
    shift: f64,
) -> [[f64; MOMENT_LANES]; 3] {
    let mut out = [[0.0f64; MOMENT_LANES]; 3];
    for ch in chunks {
        for t in 0..MOMENT_LANES {
            let v = f64::from(ch[t]);
            // `&`, not `&&`: no branches in the loop body.
            let keep = (v.abs() < f64::INFINITY) & (v >= lo) & (v <= hi);
            let d = if keep { v - shift } else { 0.0 };
            out[0][t] += f64::from(u8::from(keep));
            out[1][t] += d;
            out[2][t] += d * d;
        }
    }
    out
}

/// [`clipped_lane_sums`] with AVX2 (two sets of four `f64` lanes). Written by hand because the compiler
/// turned the portable lanes' select into a branch per lane (≈ 1 ns per pixel); the same operations in
/// the same order as the portable lanes (a rejected value adds `+0`, no fused multiply–add).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
fn clipped_lane_sums_avx2(
    chunks: &[[f32; MOMENT_LANES]],
    lo: f64,
    hi: f64,
    shift: f64,
) -> [[f64; MOMENT_LANES]; 3] {
    use std::arch::x86_64::*;
    let (lo4, hi4, sh4) = (
        _mm256_set1_pd(lo),
        _mm256_set1_pd(hi),
        _mm256_set1_pd(shift),
    );
    let (inf4, one4) = (_mm256_set1_pd(f64::INFINITY), _mm256_set1_pd(1.0));
    let abs_mask = _mm256_castsi256_pd(_mm256_set1_epi64x(i64::MAX));
    let zero = _mm256_setzero_pd();
    let (mut n, mut s, mut s2) = ([zero; 2], [zero; 2], [zero; 2]);
    for ch in chunks {
        for h in 0..2 {
            // SAFETY: `ch` holds 8 f32; `4·h + 4 ≤ 8`.
            let v = _mm256_cvtps_pd(unsafe { _mm_loadu_ps(ch.as_ptr().add(4 * h)) });
            let finite = _mm256_cmp_pd::<_CMP_LT_OQ>(_mm256_and_pd(v, abs_mask), inf4);
            let keep = _mm256_and_pd(
                finite,
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_GE_OQ>(v, lo4),
                    _mm256_cmp_pd::<_CMP_LE_OQ>(v, hi4),
                ),
            );
            let d = _mm256_and_pd(keep, _mm256_sub_pd(v, sh4));
            n[h] = _mm256_add_pd(n[h], _mm256_and_pd(keep, one4));
            s[h] = _mm256_add_pd(s[h], d);
            s2[h] = _mm256_add_pd(s2[h], _mm256_mul_pd(d, d));
        }
    }
    let mut out = [[0.0f64; MOMENT_LANES]; 3];
    for h in 0..2 {
        for (k, acc) in [n[h], s[h], s2[h]].into_iter().enumerate() {
            // SAFETY: `out[k]` holds 8 f64; `4·h + 4 ≤ 8`.
            unsafe { _mm256_storeu_pd(out[k].as_mut_ptr().add(4 * h), acc) };
        }
    }
    out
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
    let simd = crate::util::simd::simd_active();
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
            let (mut top, mut kbest) = (f32::NEG_INFINITY, u16::MAX);
            // Depths 0 … k0 − 1 by the AVX2 kernel (same samples bit for bit, same first-maximum rule),
            // the rest (or all) below.
            let mut k0 = 0;
            #[cfg(target_arch = "x86_64")]
            if simd {
                #[allow(unsafe_code)]
                // SAFETY: `simd` is `simd_active()`: the CPU has AVX2 and FMA.
                let (t, kb, done) =
                    unsafe { depth_scan_avx2(n2s, w2, h2, mx, my, offsets, min_channel) };
                (top, kbest, k0) = (t, kb, done);
            }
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

/// The depth scan of [`joint_statistic_into`] for one channel-1 pixel whose channel-2 position is
/// `(mx, my)`, over the first `8·⌊K/8⌋` depths, eight at a time with AVX2 gathers: returns the largest sample
/// `≥ min_channel` (−∞ if none), its first depth index (`u16::MAX` if none) and the number of depths done.
/// Written by hand because the scalar scan (a bilinear sample per depth, a branchy running maximum) does not
/// vectorise and was ≈ 12 % of a spline-MLE run; the samples are the scalar code's operations in its
/// order (no fused multiply–add), and lanes keep the first maximum, so the result equals the scalar scan's.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
fn depth_scan_avx2(
    n2: &[f32],
    w2: usize,
    h2: usize,
    mx: f32,
    my: f32,
    offsets: &[(f32, f32)],
    min_channel: f32,
) -> (f32, u16, usize) {
    use std::arch::x86_64::*;
    let m = offsets.len() / 8;
    if m == 0 || n2.len() < w2 * h2 || w2 * h2 >= i32::MAX as usize {
        return (f32::NEG_INFINITY, u16::MAX, 0);
    }
    let (mx8, my8, half) = (_mm256_set1_ps(mx), _mm256_set1_ps(my), _mm256_set1_ps(0.5));
    let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
    // `c0 + 1 < w2` ⟺ `fx < w2 − 1` for fx ≥ 0 (exact in f32 below 2^24 px).
    let (xmax, ymax) = (
        _mm256_set1_ps(w2 as f32 - 1.0),
        _mm256_set1_ps(h2 as f32 - 1.0),
    );
    let (minc, w2i) = (_mm256_set1_ps(min_channel), _mm256_set1_epi32(w2 as i32));
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let mut best_v = _mm256_set1_ps(f32::NEG_INFINITY);
    let mut best_k = _mm256_set1_epi32(-1);
    let base = n2.as_ptr();
    for j in 0..m {
        // SAFETY: 8·j + 8 ≤ offsets.len(): 16 f32 of (x, y) pairs.
        let (a, b) = unsafe {
            let p = offsets.as_ptr().add(8 * j).cast::<f32>();
            (_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8)))
        };
        // De-interleave: lanes 0…7 = depths 8j … 8j + 7.
        let ox = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(
            _mm256_shuffle_ps::<0b10_00_10_00>(a, b),
        )));
        let oy = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(
            _mm256_shuffle_ps::<0b11_01_11_01>(a, b),
        )));
        let fx = _mm256_sub_ps(_mm256_add_ps(mx8, ox), half);
        let fy = _mm256_sub_ps(_mm256_add_ps(my8, oy), half);
        let valid = _mm256_and_ps(
            _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(fx, zero),
                _mm256_cmp_ps::<_CMP_GE_OQ>(fy, zero),
            ),
            _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_LT_OQ>(fx, xmax),
                _mm256_cmp_ps::<_CMP_LT_OQ>(fy, ymax),
            ),
        );
        if _mm256_movemask_ps(valid) == 0 {
            continue;
        }
        // Invalid lanes get index 0 and are not gathered (masked).
        let c0 = _mm256_and_si256(_mm256_cvttps_epi32(fx), _mm256_castps_si256(valid));
        let r0 = _mm256_and_si256(_mm256_cvttps_epi32(fy), _mm256_castps_si256(valid));
        let tx = _mm256_sub_ps(fx, _mm256_cvtepi32_ps(c0));
        let ty = _mm256_sub_ps(fy, _mm256_cvtepi32_ps(r0));
        let i = _mm256_add_epi32(_mm256_mullo_epi32(r0, w2i), c0);
        // SAFETY: for valid lanes r0 + 1 < h2 and c0 + 1 < w2, so i, i + 1, i + w2, i + w2 + 1 < w2·h2 ≤
        // n2.len(); other lanes are masked off (not read).
        let (p00, p01, p10, p11) = unsafe {
            let g = |idx: __m256i| _mm256_mask_i32gather_ps::<4>(zero, base, idx, valid);
            let i1 = _mm256_add_epi32(i, _mm256_set1_epi32(1));
            let iw = _mm256_add_epi32(i, w2i);
            let iw1 = _mm256_add_epi32(iw, _mm256_set1_epi32(1));
            (g(i), g(i1), g(iw), g(iw1))
        };
        let (ux, uy) = (_mm256_sub_ps(one, tx), _mm256_sub_ps(one, ty));
        let top_row = _mm256_add_ps(_mm256_mul_ps(ux, p00), _mm256_mul_ps(tx, p01));
        let bot_row = _mm256_add_ps(_mm256_mul_ps(ux, p10), _mm256_mul_ps(tx, p11));
        let v = _mm256_add_ps(_mm256_mul_ps(uy, top_row), _mm256_mul_ps(ty, bot_row));
        let take = _mm256_and_ps(
            valid,
            _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(v, minc),
                _mm256_cmp_ps::<_CMP_GT_OQ>(v, best_v),
            ),
        );
        best_v = _mm256_blendv_ps(best_v, v, take);
        let k = _mm256_add_epi32(_mm256_set1_epi32(8 * j as i32), lane);
        best_k = _mm256_blendv_epi8(best_k, k, _mm256_castps_si256(take));
    }
    let (mut vs, mut ks) = ([0.0f32; 8], [0i32; 8]);
    // SAFETY: 8 lanes into arrays of 8.
    unsafe {
        _mm256_storeu_ps(vs.as_mut_ptr(), best_v);
        _mm256_storeu_si256(ks.as_mut_ptr().cast(), best_k);
    }
    // The largest value, and among lanes holding it the smallest depth (each lane kept its first).
    let (mut top, mut kb) = (f32::NEG_INFINITY, u16::MAX);
    for l in 0..8 {
        if ks[l] < 0 {
            continue;
        }
        let k = ks[l] as u16;
        if vs[l] > top || (vs[l] == top && k < kb) {
            top = vs[l];
            kb = k;
        }
    }
    (top, kb, 8 * m)
}

/// Convenience wrapper: detects candidates in `img` with a fresh [`Detector`].
pub fn candidates(img: ArrayView2<f32>, params: &DetectParams) -> Vec<Candidate> {
    Detector::new().candidates(img, params)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal, Poisson};

    /// Pixel-integrated isotropic Gaussian spot of `photons` at (x, y) px (centre-of-first-pixel = 0.5).
    fn add_spot(img: &mut Array2<f64>, x: f64, y: f64, sigma: f64, photons: f64) {
        let erf_int = |a: f64, b: f64, m: f64| {
            let s = sigma * std::f64::consts::SQRT_2;
            0.5 * (libm::erf((b - m) / s) - libm::erf((a - m) / s))
        };
        let (h, w) = img.dim();
        for r in 0..h {
            let fy = erf_int(r as f64, r as f64 + 1.0, y);
            if fy < 1e-12 {
                continue;
            }
            for c in 0..w {
                img[[r, c]] += photons * fy * erf_int(c as f64, c as f64 + 1.0, x);
            }
        }
    }

    fn poisson_noise(mean: &Array2<f64>, rng: &mut ChaCha8Rng) -> Array2<f32> {
        mean.mapv(|m| {
            if m > 0.0 {
                Poisson::new(m).map_or(0.0, |p| p.sample(rng) as f32)
            } else {
                0.0
            }
        })
    }

    /// Φ̄(x) = P(N(0, 1) > x).
    fn upper_tail(x: f64) -> f64 {
        0.5 * libm::erfc(x / std::f64::consts::SQRT_2)
    }

    fn white_noise(h: usize, w: usize, rng: &mut ChaCha8Rng) -> Array2<f32> {
        let n = Normal::new(0.0, 1.0).expect("normal");
        Array2::from_shape_fn((h, w), |_| n.sample(rng) as f32)
    }

    /// A near-identity affine channel map of an `h × w` region (channel-2 px per channel-1 pixel) and a
    /// 43-depth disparity segment running diagonally (px), for the joint-statistic tests.
    fn skewed_map_and_segment(h: usize, w: usize) -> [Vec<(f32, f32)>; 2] {
        let map = (0..h * w)
            .map(|i| {
                let (x, y) = ((i % w) as f32 + 0.5, (i / w) as f32 + 0.5);
                (1.3 + 0.999 * x - 0.01 * y, -0.7 + 0.01 * x + 0.999 * y)
            })
            .collect();
        let offsets = (0..43)
            .map(|k| (-9.0 + 0.53 * k as f32, 6.0 - 0.37 * k as f32))
            .collect();
        [map, offsets]
    }

    /// Add a Gaussian spot of peak height `amp` at (x, y) px (pixel-centre convention) to `img`.
    fn add_peak(img: &mut Array2<f32>, x: f64, y: f64, sigma: f64, amp: f64) {
        for ((r, c), v) in img.indexed_iter_mut() {
            let d2 = (c as f64 + 0.5 - x).powi(2) + (r as f64 + 0.5 - y).powi(2);
            *v += (amp * (-0.5 * d2 / (sigma * sigma)).exp()) as f32;
        }
    }

    #[test]
    fn joint_statistic_finds_a_pair_below_both_channel_thresholds() {
        // Channel 2 is channel 1 shifted by (7.3, −2.1) px; depth k displaces it by k·(0.5, 0.2) px. An
        // emitter at depth 12 has a normalised peak of 3.8 in each channel: below a 5σ per-channel threshold,
        // (3.8 + 3.8)/√2 = 5.37 jointly (unit noise on the sum).
        let (h, w) = (96, 96);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut n1 = white_noise(h, w, &mut rng);
        let mut n2 = white_noise(h, w, &mut rng);
        // Deconvolved noise is smooth: average 2×2 blocks (then rescale to unit σ) so the spot is not a
        // single-pixel event.
        for img in [&mut n1, &mut n2] {
            let src = img.clone();
            for r in 0..h {
                for c in 0..w {
                    let (r1, c1) = ((r + 1).min(h - 1), (c + 1).min(w - 1));
                    img[[r, c]] = 0.5 * (src[[r, c]] + src[[r1, c]] + src[[r, c1]] + src[[r1, c1]]);
                }
            }
        }
        let shift = (7.3f32, -2.1f32);
        let map: Vec<(f32, f32)> = (0..h * w)
            .map(|i| {
                (
                    (i % w) as f32 + 0.5 + shift.0,
                    (i / w) as f32 + 0.5 + shift.1,
                )
            })
            .collect();
        let offsets: Vec<(f32, f32)> = (0..25).map(|k| (0.5 * k as f32, 0.2 * k as f32)).collect();
        let (x1, y1, k_true) = (40.5, 50.5, 12usize);
        let (x2, y2) = (
            x1 + f64::from(shift.0 + offsets[k_true].0),
            y1 + f64::from(shift.1 + offsets[k_true].1),
        );
        add_peak(&mut n1, x1, y1, 1.5, 3.8);
        add_peak(&mut n2, x2, y2, 1.5, 3.8);
        let mut det = Detector::new();
        let mut peaks = Vec::new();
        for (img, (x, y)) in [(&n1, (x1, y1)), (&n2, (x2, y2))] {
            det.peaks_into(img.view(), 5.0, 3, 2, &mut peaks);
            assert!(
                !peaks
                    .iter()
                    .any(|&(r, c, _)| (c as f64 + 0.5 - x).hypot(r as f64 + 0.5 - y) < 3.0),
                "the spot is above the per-channel threshold: {peaks:?}"
            );
        }
        let mut stat = Array2::<f32>::zeros((h, w));
        let mut best = Vec::new();
        joint_statistic_into(
            n1.view(),
            n2.view(),
            &map,
            &offsets,
            1.5,
            4,
            f64::NEG_INFINITY,
            &mut stat,
            &mut best,
            &mut Vec::new(),
        )
        .expect("shapes match");
        det.peaks_into(stat.view(), 4.8, 3, 4, &mut peaks);
        let hit = peaks
            .iter()
            .find(|&&(r, c, _)| (c as f64 + 0.5 - x1).hypot(r as f64 + 0.5 - y1) < 1.5)
            .copied();
        let (r, c, v) = hit.unwrap_or_else(|| panic!("joint peak missing: {peaks:?}"));
        let k = usize::from(best[r * w + c]);
        // The depth's channel-2 position is within the spot's width of the true one (steps are 0.54 px).
        let dk = f64::from(offsets[k].0 - offsets[k_true].0)
            .hypot(f64::from(offsets[k].1 - offsets[k_true].1));
        assert!(dk <= 2.0, "depth {k}, want {k_true}");
        assert!((4.8..7.0).contains(&v), "joint value {v}");
        // Noise alone rarely reaches 4.8σ jointly on this small frame (the spot is the only strong peak).
        assert!(peaks.len() <= 2, "{} joint peaks", peaks.len());
        // Shape errors are errors, not panics.
        let mut small = Array2::<f32>::zeros((h - 1, w));
        assert!(joint_statistic_into(
            n1.view(),
            n2.view(),
            &map,
            &offsets,
            1.5,
            4,
            f64::NEG_INFINITY,
            &mut small,
            &mut best,
            &mut Vec::new()
        )
        .is_err());
        assert!(joint_statistic_into(
            n1.view(),
            n2.view(),
            &map[1..],
            &offsets,
            1.5,
            4,
            f64::NEG_INFINITY,
            &mut stat,
            &mut best,
            &mut Vec::new()
        )
        .is_err());
    }

    /// The clipped lane sums of the AVX2 kernel equal the portable lanes bit for bit, and both match a plain
    /// f64 loop: values on the clip bounds, outside them, NaN and ±∞ among noise.
    #[test]
    fn clipped_lane_sums_avx2_equals_portable() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut v: Vec<f32> = (0..8 * 517).map(|_| rng.gen_range(-4.0f32..9.0)).collect();
        for (i, x) in v.iter_mut().enumerate() {
            match i % 97 {
                0 => *x = f32::NAN,
                1 => *x = f32::INFINITY,
                2 => *x = f32::NEG_INFINITY,
                3 => *x = -1.5,
                4 => *x = 6.25,
                _ => {}
            }
        }
        let (chunks, rest) = v.as_chunks::<MOMENT_LANES>();
        assert!(rest.is_empty());
        for (lo, hi) in [
            (-1.5, 6.25),
            (f64::NEG_INFINITY, f64::INFINITY),
            (2.0, 2.5),
            (9.5, 10.0),
        ] {
            let shift = if lo.is_finite() { 0.5 * (lo + hi) } else { 1.0 };
            let p = clipped_lane_sums_portable(chunks, lo, hi, shift);
            let kept: Vec<f64> = v
                .iter()
                .map(|&x| f64::from(x))
                .filter(|x| x.is_finite() && *x >= lo && *x <= hi)
                .collect();
            let n: f64 = p[0].iter().sum();
            let s: f64 = p[1].iter().sum();
            let s2: f64 = p[2].iter().sum();
            assert_eq!(n as usize, kept.len(), "[{lo}, {hi}]");
            let (es, es2) = kept.iter().fold((0.0, 0.0), |(a, b), x| {
                (a + (x - shift), b + (x - shift) * (x - shift))
            });
            assert!(
                (s - es).abs() <= 1e-9 * (1.0 + es2),
                "[{lo}, {hi}]: {s} vs {es}"
            );
            assert!(
                (s2 - es2).abs() <= 1e-9 * (1.0 + es2),
                "[{lo}, {hi}]: {s2} vs {es2}"
            );
            #[cfg(target_arch = "x86_64")]
            if crate::util::simd::simd_available() {
                #[allow(unsafe_code)]
                // SAFETY: checked above that the CPU has AVX2 and FMA.
                let a = unsafe { clipped_lane_sums_avx2(chunks, lo, hi, shift) };
                for k in 0..3 {
                    for t in 0..MOMENT_LANES {
                        assert_eq!(
                            a[k][t].to_bits(),
                            p[k][t].to_bits(),
                            "[{lo}, {hi}] sum {k} lane {t}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn joint_statistic_avx2_scan_equals_the_scalar_one() {
        if !crate::util::simd::simd_available() {
            eprintln!("CPU without AVX2/FMA: only the scalar scan exists");
            return;
        }
        // Interpolated samples (fractional map and offsets, a slight rotation), depths running off every
        // edge of channel 2, a depth count that is not a multiple of 8, NaN pixels, and ties (a flat
        // plateau in channel 2).
        let (h, w) = (48usize, 52usize);
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let n1 = white_noise(h, w, &mut rng).mapv(|v| v + 1.0);
        let mut n2 = white_noise(h + 6, w + 9, &mut rng).mapv(|v| 2.0 * v);
        n2[[7, 9]] = f32::NAN;
        for r in 20..24 {
            for c in 30..36 {
                n2[[r, c]] = 4.0;
            }
        }
        let [map, offsets] = skewed_map_and_segment(h, w);
        let run = |simd: bool| {
            crate::util::simd::set_simd_enabled(simd);
            let mut stat = Array2::<f32>::zeros((h, w));
            let mut best = Vec::new();
            joint_statistic_into(
                n1.view(),
                n2.view(),
                &map,
                &offsets,
                1.5,
                1,
                f64::NEG_INFINITY,
                &mut stat,
                &mut best,
                &mut Vec::new(),
            )
            .expect("shapes match");
            crate::util::simd::set_simd_enabled(true);
            (stat, best)
        };
        let (sa, ba) = run(false);
        let (sb, bb) = run(true);
        assert_eq!(ba, bb, "best depths differ");
        assert!(sa.iter().zip(&sb).all(|(a, b)| a.to_bits() == b.to_bits()));
        // Not vacuous: many pixels have a depth, some of them past the first 8·⌊43/8⌋ = 40 depths.
        let found = ba.iter().filter(|&&k| k != u16::MAX).count();
        assert!(found > h * w / 4, "{found} pixels with a depth");
        assert!(ba.iter().any(|&k| k != u16::MAX && k >= 40));
    }

    /// The sliding box maxima equal a brute-force maximum (boxes clipped at the edges, NaN ignored, boxes
    /// wider or taller than the image, single rows and columns).
    #[test]
    fn box_maxima_equal_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let mut buf = Vec::new();
        for &(w, h) in &[(1usize, 1usize), (7, 1), (1, 9), (13, 11), (40, 23)] {
            let mut img = white_noise(h, w, &mut rng);
            img[[h / 2, w / 2]] = f32::NAN;
            let sl = img.as_slice().expect("contiguous");
            for &(bw, bh) in &[(1usize, 1usize), (2, 3), (5, 4), (9, 17), (45, 30)] {
                let off = box_max(sl, w, h, bw, bh, &mut buf);
                for r in 0..h {
                    for c in 0..w {
                        let mut m = f32::NEG_INFINITY;
                        for rr in r..(r + bh).min(h) {
                            for cc in c..(c + bw).min(w) {
                                let v = sl[rr * w + cc];
                                if v > m {
                                    m = v;
                                }
                            }
                        }
                        assert_eq!(
                            buf[off + r * w + c],
                            m,
                            "{w}×{h}, box {bw}×{bh}, ({r}, {c})"
                        );
                    }
                }
            }
        }
    }

    /// Skipping the pixels whose bound cannot exceed the threshold changes no pixel above it and so no
    /// peak above it, and skips most pixels of a noise frame (rotated map, depths off the edges, NaN).
    #[test]
    fn joint_statistic_above_a_threshold_has_the_full_statistics_peaks() {
        let (h, w) = (64usize, 70usize);
        let mut rng = ChaCha8Rng::seed_from_u64(29);
        let mut n1 = white_noise(h, w, &mut rng);
        let mut n2 = white_noise(h + 6, w + 9, &mut rng);
        n2[[7, 9]] = f32::NAN;
        // Two spots, matched across the channels at depths 12 and 30, and one in channel 2 alone.
        let [map, offsets] = skewed_map_and_segment(h, w);
        for &(r, c, k, amp) in &[(20usize, 25usize, 12usize, 6.0f32), (45, 50, 30, 9.0)] {
            n1[[r, c]] += amp;
            let (mx, my) = map[r * w + c];
            let (x2, y2) = (mx + offsets[k].0, my + offsets[k].1);
            let (c2, r2) = ((x2 - 0.5).round() as usize, (y2 - 0.5).round() as usize);
            n2[[r2, c2]] += amp;
        }
        n2[[40, 12]] += 12.0;
        let stat_of = |above: f64| {
            let mut stat = Array2::<f32>::zeros((h, w));
            let (mut best, mut bx) = (Vec::new(), Vec::new());
            joint_statistic_into(
                n1.view(),
                n2.view(),
                &map,
                &offsets,
                1.5,
                2,
                above,
                &mut stat,
                &mut best,
                &mut bx,
            )
            .expect("shapes match");
            (stat, best)
        };
        let (full, full_best) = stat_of(f64::NEG_INFINITY);
        let mut det = Detector::new();
        // (The residual detection's threshold is 6σ.)
        for t in [4.0f64, 5.0, 6.0] {
            let (part, part_best) = stat_of(t);
            let mut skipped = 0;
            for i in 0..h * w {
                let (a, b) = (full.as_slice().unwrap()[i], part.as_slice().unwrap()[i]);
                if f64::from(a) > t {
                    assert_eq!(
                        a.to_bits(),
                        b.to_bits(),
                        "t {t}: pixel {i} above the threshold"
                    );
                    assert_eq!(full_best[i], part_best[i]);
                } else if b == f32::NEG_INFINITY && a > f32::NEG_INFINITY {
                    skipped += 1;
                } else {
                    assert_eq!(a.to_bits(), b.to_bits());
                }
            }
            let (mut pa, mut pb) = (Vec::new(), Vec::new());
            det.peaks_into(full.view(), t, 3, 2, &mut pa);
            det.peaks_into(part.view(), t, 3, 2, &mut pb);
            assert_eq!(pa, pb, "t {t}: peaks differ");
            assert!(!pa.is_empty());
            let computed = full.iter().filter(|v| **v > f32::NEG_INFINITY).count();
            eprintln!(
                "t {t}: {skipped} of {computed} pixels skipped, {} peaks",
                pa.len()
            );
            if t >= 6.0 {
                assert!(
                    skipped * 2 > computed,
                    "t {t}: only {skipped} of {computed} pixels skipped"
                );
            }
        }
    }

    #[test]
    fn joint_statistic_false_alarm_rate_matches_the_closed_form() {
        // White unit noise, depths 2 px apart along x at pixel centres (no interpolation): for a pixel with
        // n1 = a the K channel-2 samples are independent, so
        //   P(stat > T) = ∫_{a ≥ m} φ(a) [1 − (1 − Φ̄(max(m, √2·T − a)))^K] da.
        let (h, w, k_depths, m) = (220usize, 220usize, 16usize, 1.5f64);
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let n1 = white_noise(h, w, &mut rng);
        let n2 = white_noise(h, w + 2 * k_depths, &mut rng);
        let map: Vec<(f32, f32)> = (0..h * w)
            .map(|i| ((i % w) as f32 + 0.5, (i / w) as f32 + 0.5))
            .collect();
        let offsets: Vec<(f32, f32)> = (0..k_depths).map(|k| (2.0 * k as f32, 0.0)).collect();
        let mut stat = Array2::<f32>::zeros((h, w));
        let mut best = Vec::new();
        joint_statistic_into(
            n1.view(),
            n2.view(),
            &map,
            &offsets,
            m as f32,
            0,
            f64::NEG_INFINITY,
            &mut stat,
            &mut best,
            &mut Vec::new(),
        )
        .expect("shapes match");
        let expected = |t: f64| {
            // Simpson's rule over a ∈ [m, 9].
            let (lo, hi, n) = (m, 9.0, 2000usize);
            let dx = (hi - lo) / n as f64;
            let f = |a: f64| {
                let phi = (-0.5 * a * a).exp() / (2.0 * std::f64::consts::PI).sqrt();
                let b = (std::f64::consts::SQRT_2 * t - a).max(m);
                phi * (1.0 - (1.0 - upper_tail(b)).powi(k_depths as i32))
            };
            let mut s = f(lo) + f(hi);
            for i in 1..n {
                s += f(lo + i as f64 * dx) * if i % 2 == 1 { 4.0 } else { 2.0 };
            }
            s * dx / 3.0
        };
        let total = (h * w) as f64;
        for t in [2.5, 3.0, 3.5] {
            let got = stat.iter().filter(|&&v| f64::from(v) > t).count() as f64 / total;
            let want = expected(t);
            eprintln!("T = {t}: rate {got:.5}, closed form {want:.5}");
            // Counts are ≥ 400 here; neighbouring pixels share channel-2 samples, so allow 10 %.
            assert!(
                (got / want - 1.0).abs() < 0.10,
                "T = {t}: rate {got}, closed form {want}"
            );
        }
        // Without the depth search the rate would be the single-sum tail, far lower: the test can tell.
        let single = upper_tail(3.0);
        assert!(expected(3.0) > 3.0 * single);
    }

    #[test]
    fn finds_gaussian_spots_with_accurate_centroids() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let (h, w) = (128, 128);
        let (bg, photons, sigma) = (20.0, 3000.0, 1.0);
        let mut mean = Array2::<f64>::from_elem((h, w), bg);
        let mut truth = Vec::new();
        for i in 0..5 {
            for j in 0..5 {
                let x = 12.0 + 25.0 * j as f64 + rng.gen_range(-0.5..0.5);
                let y = 12.0 + 25.0 * i as f64 + rng.gen_range(-0.5..0.5);
                add_spot(&mut mean, x, y, sigma, photons);
                truth.push((x, y));
            }
        }
        let img = poisson_noise(&mean, &mut rng);
        let params = DetectParams::default();
        let found = candidates(img.view(), &params);
        assert_eq!(found.len(), truth.len(), "found {}", found.len());
        let mut worst = 0.0f64;
        let mut sq = 0.0f64;
        for &(x, y) in &truth {
            let best = found
                .iter()
                .map(|c| ((c.x_px - x).powi(2) + (c.y_px - y).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(best);
            sq += best * best;
        }
        for c in &found {
            let frac = f64::from(c.sum) / photons;
            assert!((0.85..1.05).contains(&frac), "window sum fraction {frac}");
            assert!((f64::from(c.background) / bg - 1.0).abs() < 0.05);
            assert!((f64::from(c.noise) / bg.sqrt() - 1.0).abs() < 0.05);
        }
        let rms = (sq / truth.len() as f64).sqrt();
        eprintln!("gaussian spots: centroid error max {worst:.4} px, rms {rms:.4} px");
        assert!(worst < 0.15, "worst centroid error {worst}");
    }

    #[test]
    fn few_false_positives_on_pure_noise() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (h, w) = (256, 256);
        let nd = Normal::new(100.0, 5.0).unwrap();
        let gauss = Array2::from_shape_fn((h, w), |_| nd.sample(&mut rng) as f32);
        let pois = poisson_noise(&Array2::from_elem((h, w), 100.0), &mut rng);
        // Spatially correlated noise (3×3 box filter of white noise), as after deconvolution.
        let white = Array2::from_shape_fn((h + 2, w + 2), |_| nd.sample(&mut rng) as f32);
        let corr = Array2::from_shape_fn((h, w), |(r, c)| {
            let mut s = 0.0;
            for i in 0..3 {
                for j in 0..3 {
                    s += white[[r + i, c + j]];
                }
            }
            s / 3.0
        });
        let p5 = DetectParams::default();
        let p3 = DetectParams {
            threshold_sigma: 3.0,
            min_separation_px: 1,
            border_px: 0,
            ..DetectParams::default()
        };
        let mut det = Detector::new();
        for (name, img) in [
            ("gaussian", &gauss),
            ("poisson", &pois),
            ("correlated", &corr),
        ] {
            let (b, s) = det.background_noise(img.view());
            eprintln!("pure {name} noise: background {b:.3}, noise {s:.4}");
            let n5 = det.candidates(img.view(), &p5).len();
            let n3 = det.candidates(img.view(), &p3).len();
            eprintln!("pure {name} noise 256²: {n5} candidates at 5σ, {n3} local maxima at 3σ");
            assert!(n5 <= 2, "{name}: {n5} false positives at 5σ");
            // P(>3σ) · 65536 ≈ 88 pixels, most of them local maxima for white noise: this fails if the
            // noise estimate were inflated (then the 5σ test above would be vacuous).
            if name != "correlated" {
                assert!((40..=140).contains(&n3), "{name}: {n3} maxima at 3σ");
            } else {
                assert!((5..=140).contains(&n3), "{name}: {n3} maxima at 3σ");
            }
        }
    }

    #[test]
    fn close_spots_merge_separated_spots_split() {
        let params = DetectParams {
            min_separation_px: 4,
            ..DetectParams::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let nd = Normal::new(0.0, 1.0).unwrap();
        for (dist, expect) in [(2.0, 1usize), (3.0, 1), (5.0, 2), (7.0, 2)] {
            let mut mean = Array2::<f64>::zeros((48, 48));
            add_spot(&mut mean, 20.5, 24.5, 0.7, 400.0);
            add_spot(&mut mean, 20.5 + dist, 24.5, 0.7, 300.0);
            let img = mean.mapv(|v| (v + 10.0 + nd.sample(&mut rng)) as f32);
            let found = candidates(img.view(), &params);
            assert_eq!(found.len(), expect, "distance {dist}: {found:?}");
            // The brighter spot always survives.
            assert!(
                found.iter().any(|c| (c.row, c.col) == (24, 20)),
                "{found:?}"
            );
        }
    }

    #[test]
    fn border_exclusion() {
        let mut mean = Array2::<f64>::from_elem((64, 64), 5.0);
        add_spot(&mut mean, 30.5, 1.5, 0.7, 500.0); // peak pixel row 1
        add_spot(&mut mean, 62.5, 30.5, 0.7, 500.0); // peak pixel col 62
        add_spot(&mut mean, 3.5, 40.5, 0.7, 500.0); // peak pixel col 3
        add_spot(&mut mean, 30.5, 30.5, 0.7, 500.0);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let nd = Normal::new(0.0, 0.5).unwrap();
        let img = mean.mapv(|v| (v + nd.sample(&mut rng)) as f32);
        let pos = |p: &DetectParams| {
            let mut v: Vec<_> = candidates(img.view(), p)
                .iter()
                .map(|c| (c.row, c.col))
                .collect();
            v.sort_unstable();
            v
        };
        let p = |border_px| DetectParams {
            border_px,
            ..DetectParams::default()
        };
        let all = vec![(1, 30), (30, 30), (30, 62), (40, 3)];
        assert_eq!(pos(&p(0)), all);
        assert_eq!(pos(&p(1)), all);
        // Row 1 and col 62 both have one pixel between them and the edge: excluded from border 2 on.
        assert_eq!(pos(&p(2)), vec![(30, 30), (40, 3)]);
        assert_eq!(pos(&p(3)), vec![(30, 30), (40, 3)]); // col 3 is kept up to border 3
        assert_eq!(pos(&p(4)), vec![(30, 30)]);
    }

    #[test]
    fn background_and_noise_estimates() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (h, w) = (128, 128);
        // Gaussian noise with a few bright spots.
        let nd = Normal::new(50.0, 3.0).unwrap();
        let mut mean = Array2::<f64>::zeros((h, w));
        for k in 0..12 {
            add_spot(
                &mut mean,
                10.5 + 9.0 * k as f64,
                15.0 + 8.0 * k as f64,
                1.2,
                2000.0,
            );
        }
        let img =
            Array2::from_shape_fn((h, w), |(r, c)| (mean[[r, c]] + nd.sample(&mut rng)) as f32);
        let (b, s) = estimate_background_noise(img.view());
        eprintln!("gaussian N(50, 3²) + spots: background {b:.3}, noise {s:.4}");
        assert!(
            (b / 50.0 - 1.0).abs() < 0.05 && (s / 3.0 - 1.0).abs() < 0.05,
            "{b} {s}"
        );
        // Poisson backgrounds, including low, quantised counts where a median would be off.
        for lam in [4.3, 10.5, 25.7, 100.0] {
            let mut m = Array2::from_elem((h, w), lam);
            for k in 0..8 {
                add_spot(&mut m, 12.5 + 14.0 * k as f64, 64.5, 1.0, 50.0 * lam);
            }
            let img = poisson_noise(&m, &mut rng);
            let (b, s) = estimate_background_noise(img.view());
            let (eb, es) = (f64::from(b) / lam - 1.0, f64::from(s) / lam.sqrt() - 1.0);
            eprintln!("poisson λ={lam}: background {b:.3} ({eb:+.3}), noise {s:.3} ({es:+.3})");
            assert!(eb.abs() < 0.05 && es.abs() < 0.05, "λ={lam}: {b} {s}");
        }
        // Degenerate inputs.
        assert_eq!(
            estimate_background_noise(Array2::<f32>::zeros((0, 4)).view()),
            (0.0, 0.0)
        );
        assert_eq!(
            estimate_background_noise(Array2::from_elem((4, 4), 7.0f32).view()),
            (7.0, 0.0)
        );
        assert_eq!(
            estimate_background_noise(Array2::from_elem((4, 4), f32::NAN).view()),
            (0.0, 0.0)
        );
        // More than half equal (MAD = 0): falls back to moments and still finds the spread.
        let mut half = Array2::from_elem((20, 20), 3.0f32);
        for (i, v) in half.iter_mut().enumerate().take(150) {
            *v = if i % 2 == 0 { 2.0 } else { 4.0 };
        }
        let (b, s) = estimate_background_noise(half.view());
        assert!((b - 3.0).abs() < 1e-5 && s > 0.5 && s < 0.8, "{b} {s}");
    }

    #[test]
    fn non_finite_pixels_are_ignored() {
        let mut mean = Array2::<f64>::from_elem((40, 40), 10.0);
        add_spot(&mut mean, 20.5, 20.5, 0.8, 500.0);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let nd = Normal::new(0.0, 1.0).unwrap();
        let clean = mean.mapv(|v| (v + nd.sample(&mut rng)) as f32);
        let mut img = clean.clone();
        img[[5, 5]] = f32::INFINITY;
        img[[30, 8]] = f32::NAN;
        img[[21, 20]] = f32::NAN; // inside the spot's window
        img[[10, 30]] = f32::NEG_INFINITY;
        let found = candidates(img.view(), &DetectParams::default());
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!((found[0].row, found[0].col), (20, 20));
        assert!((found[0].x_px - 20.5).abs() < 0.2 && (found[0].y_px - 20.5).abs() < 0.3);
        let (b0, s0) = estimate_background_noise(clean.view());
        let (b1, s1) = estimate_background_noise(img.view());
        assert!((b0 - b1).abs() < 0.02 && (s0 - s1).abs() < 0.02);
        assert!(found[0].sum.is_finite());
    }

    #[test]
    fn ties_and_centroid_convention() {
        // A symmetric 3×3 spot centred on pixel (10, 20): centroid exactly at its centre (20.5, 10.5).
        let mut img = Array2::<f32>::zeros((32, 40));
        for (dr, dc, v) in [
            (0, 0, 9.0),
            (-1, 0, 3.0),
            (1, 0, 3.0),
            (0, -1, 3.0),
            (0, 1, 3.0),
        ] {
            img[[(10 + dr) as usize, (20 + dc) as usize]] = v;
        }
        for (dr, dc) in [(-1, -1), (-1, 1), (1, -1), (1, 1)] {
            img[[(10 + dr) as usize, (20 + dc) as usize]] = 1.0;
        }
        // Flat two-pixel top: exactly one candidate, the first in raster order, even without NMS.
        img[[5, 7]] = 6.0;
        img[[5, 8]] = 6.0;
        let params = DetectParams {
            min_separation_px: 0,
            ..DetectParams::default()
        };
        let found = candidates(img.view(), &params);
        assert_eq!(found.len(), 2, "{found:?}");
        assert_eq!((found[0].row, found[0].col), (10, 20)); // brightest first
        assert!((found[0].x_px - 20.5).abs() < 1e-12 && (found[0].y_px - 10.5).abs() < 1e-12);
        assert!((found[0].sum - 25.0).abs() < 1e-4 && found[0].peak == 9.0);
        assert_eq!((found[1].row, found[1].col), (5, 7));
        assert!((found[1].x_px - 8.0).abs() < 1e-12 && (found[1].y_px - 5.5).abs() < 1e-12);
    }

    #[test]
    fn detector_reuse_and_parameter_validation() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let nd = Normal::new(0.0, 1.0).unwrap();
        let mut det = Detector::new();
        let mut buf = Vec::new();
        for (h, w) in [(64, 80), (30, 30), (64, 80)] {
            let mut mean = Array2::<f64>::from_elem((h, w), 10.0);
            add_spot(&mut mean, 15.3, 12.8, 1.0, 800.0);
            let img = mean.mapv(|v| (v + nd.sample(&mut rng)) as f32);
            let p = DetectParams::default();
            det.candidates_into(img.view(), &p, &mut buf);
            assert_eq!(buf, candidates(img.view(), &p));
            assert_eq!(buf.len(), 1);
        }
        assert!(DetectParams::default().validate().is_ok());
        let bad = DetectParams {
            threshold_sigma: f64::NAN,
            ..DetectParams::default()
        };
        assert!(bad.validate().is_err());
        let img = Array2::<f32>::from_elem((8, 8), 1.0);
        assert!(candidates(img.view(), &bad).is_empty());
        let big = DetectParams {
            centroid_radius_px: MAX_WINDOW_PX + 1,
            ..DetectParams::default()
        };
        assert!(big.validate().is_err());
        assert!(candidates(
            Array2::<f32>::zeros((0, 0)).view(),
            &DetectParams::default()
        )
        .is_empty());
    }
}
