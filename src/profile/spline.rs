//! Experimental 3D PSF model: a tricubic B-spline through a channel's calibrated PSF stack (as SMAP /
//! fit3Dcspline do for astigmatic PSFs), with analytic derivatives in x, y and z.
//!
//! # Model
//! The calibration's PSF stack of a channel (`Profile::psf_stacks[c][k]`, sub-pixel registered and averaged
//! beads, each plane of unit sum, bead reference point at window position `origin_px`) samples the
//! pixel-integrated PSF `P(Δx, Δy, z)` at offsets `Δ = pixel centre − emitter` on the pixel grid and at the
//! calibration depths `z_k = z₀ + k·Δz`. Sample index coordinates are `u = Δx + ox − ½`, `v = Δy + oy − ½`,
//! `w = (z − z₀)/Δz`. The interpolant is the tensor-product cubic B-spline
//! `P(u, v, w) = Σ C[a][b][c]·β(w − a)·β(v − b)·β(u − c)` whose control coefficients `C` are solved so that
//! the spline passes through every sample (separable tridiagonal solves, natural end conditions: zero second
//! derivative at both ends of each axis, which extends the grid by one control point per side). Outside the
//! sampled box the model is 0 laterally and clamped to the end planes in z; negative values (undershoot, or a
//! noisy background-subtracted stack) are clamped to 0.
//!
//! Before interpolation every plane is cleaned of the calibration's noise and pedestal (`clean_plane`): the
//! PSF's support is found on a blurred copy, the far field's median is removed as pedestal, pixels outside the
//! support are set to 0 — noise left in the far field and clipped at 0 would otherwise act as a pedestal of a
//! few % of the unit sum, which the fit pays for in photons (fitted intensities 4–13 % high before).
//!
//! # Evaluation
//! For one emitter on a `w × h` window every pixel shares the same fractional offset, so the 64-term
//! tensor sum is done separably: contract the 4 control planes in z (value and ∂/∂z), then rows in x, then
//! columns in y — about 40 multiply–adds per pixel for value + 3 derivatives, in `f32` (the stored
//! coefficients' precision, 8 lanes per AVX2 instruction; the outputs are `f64`), nothing allocated after the
//! [`SplineScratch`] has grown once.
//!
//! # Storage
//! The control coefficients are built once per calibration (`ckm calibrate`) and stored in the profile as
//! `psf_spline_1.tif`, `psf_spline_2.tif` (32-bit float, `nz + 2` pages of `(ny + 2) × (nx + 2)`) with
//! `psf_spline.json` (grid, origin, photon split between the channels, residuals); profiles without these
//! files get the spline built on load.

use std::path::Path;

use ndarray::Array2;
use serde::{Deserialize, Serialize};

/// Default Gaussian smoothing (σ, nm) of calibrated stacks along z before interpolation.
pub const DEFAULT_Z_SMOOTH_NM: f64 = 250.0;

/// Schema string of `psf_spline.json`.
pub const SPLINE_SCHEMA: &str = "ckm-psf-spline/1";

/// Errors building or reading a spline PSF.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SplineError {
    /// The stack cannot be interpolated (too few planes, uneven z, wrong sizes, no finite plane).
    #[error("PSF spline: {0}")]
    Input(String),
    /// Reading or writing the stored spline failed.
    #[error("{path}: {problem}")]
    File {
        /// File involved.
        path: String,
        /// What went wrong.
        problem: String,
    },
}

/// Four views of length `n` of `t` shifted by 0 … 3 (`[c + a]` for `c < n`): equal-length slices, so the
/// loops over them have no bounds checks and vectorise.
#[inline(always)]
fn shifted4(t: &[f32], n: usize) -> (&[f32], &[f32], &[f32], &[f32]) {
    (&t[..n], &t[1..n + 1], &t[2..n + 2], &t[3..n + 3])
}

/// Four rows `stride` apart of `n` values from `base`.
#[inline(always)]
fn strided4(p: &[f32], base: usize, stride: usize, n: usize) -> (&[f32], &[f32], &[f32], &[f32]) {
    let (b1, b2, b3) = (base + stride, base + 2 * stride, base + 3 * stride);
    (
        &p[base..base + n],
        &p[b1..b1 + n],
        &p[b2..b2 + n],
        &p[b3..b3 + n],
    )
}

/// Control rows whose coefficients [`SplinePsf::eval_runs_inline`] requests ahead of their use.
const PREFETCH_ROWS: usize = 4;

/// Longest control-row segment (coefficients) that [`SplinePsf::eval_runs_inline`] prefetches.
const PREFETCH_MAX_COLS: usize = 64;

/// Ask the CPU to bring every cache line of `p` into its caches (a hint: no effect on any value).
#[inline(always)]
fn prefetch(p: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // 16 f32 per 64-byte line; the last element too, as the slice need not start on a line. (A nested
        // function, not a closure, like the other helpers of the AVX2 instances.)
        #[inline(always)]
        fn hint(r: &f32) {
            // SAFETY: a prefetch of a valid address (an element of `p`) reads nothing and cannot fault.
            #[allow(unsafe_code, unused_unsafe)]
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>((r as *const f32).cast::<i8>())
            };
        }
        let mut i = 0;
        while i < p.len() {
            hint(&p[i]);
            i += 16;
        }
        if let Some(r) = p.last() {
            hint(r);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Slack after the coefficients and the contraction buffers: the loops of
/// [`SplinePsf::eval_runs_inline`] work in whole 8-lane chunks and read (and, in the buffers, write) up to
/// 7 values past a row's end, plus the 3 of the x stencil.
const LANE_PAD: usize = 16;

/// `n` rounded up to whole 8-lane chunks.
#[inline(always)]
fn pad8(n: usize) -> usize {
    n.div_ceil(8) * 8
}

/// The `n / 8` whole chunks of `p` (length ≥ `8·⌈n/8⌉` rounds down to them).
#[inline(always)]
fn chunks8(p: &[f32], m: usize) -> &[[f32; 8]] {
    &p.as_chunks::<8>().0[..m]
}

/// Four views of `k8` whole chunks.
type Chunks4<'a> = (
    &'a [[f32; 8]],
    &'a [[f32; 8]],
    &'a [[f32; 8]],
    &'a [[f32; 8]],
);

/// Four views of `8·k8` values as `k8` whole chunks each.
#[inline(always)]
fn chunks4<'a>(
    (a, b, c, d): (&'a [f32], &'a [f32], &'a [f32], &'a [f32]),
    k8: usize,
) -> Chunks4<'a> {
    (
        chunks8(a, k8),
        chunks8(b, k8),
        chunks8(c, k8),
        chunks8(d, k8),
    )
}

/// [`shifted4`] from `base` as `k8` whole chunks each.
#[inline(always)]
fn shifted_chunks8(p: &[f32], base: usize, k8: usize) -> Chunks4<'_> {
    chunks4(shifted4(&p[base..base + 8 * k8 + 3], 8 * k8), k8)
}

/// [`strided4`] as `k8` whole chunks each.
#[inline(always)]
fn strided_chunks8(p: &[f32], base: usize, stride: usize, k8: usize) -> Chunks4<'_> {
    chunks4(strided4(p, base, stride, 8 * k8), k8)
}

/// `w₀·a₀ + w₁·a₁ + w₂·a₂ + w₃·a₃` of one 8-lane chunk (the B-spline stencil; left to right, as the
/// scalar reference).
#[inline(always)]
fn stencil8(w: [f32; 4], a0: &[f32; 8], a1: &[f32; 8], a2: &[f32; 8], a3: &[f32; 8]) -> [f32; 8] {
    let mut o = [0.0f32; 8];
    for l in 0..8 {
        o[l] = w[0] * a0[l] + w[1] * a1[l] + w[2] * a2[l] + w[3] * a3[l];
    }
    o
}

/// `write8!(out, |j| chunk)`: `out[c] = chunk(c / 8)[c mod 8]` for the `out.len()` values, whole chunks
/// straight into `out`, the last partial one through a local chunk (so that nothing past `out` is
/// written). A macro, not a function taking a closure: closures are not inlined into the AVX2 instances
/// reliably, and a call per chunk costs more than the chunk.
macro_rules! write8 {
    ($out:expr, |$j:ident| $chunk:expr) => {{
        let (oc, ot) = $out.as_chunks_mut::<8>();
        let m = oc.len();
        for $j in 0..m {
            oc[$j] = $chunk;
        }
        if !ot.is_empty() {
            let $j = m;
            let v: [f32; 8] = $chunk;
            for (o, v) in ot.iter_mut().zip(v) {
                *o = v;
            }
        }
    }};
}

/// Negative values of a chunk set to 0 (a PSF is not negative).
#[inline(always)]
fn clamp8(v: [f32; 8]) -> [f32; 8] {
    let mut o = [0.0f32; 8];
    for l in 0..8 {
        o[l] = if v[l] > 0.0 { v[l] } else { 0.0 };
    }
    o
}

/// `d` where `g > 0`, else 0, lane by lane (`neg`: `−d`).
#[inline(always)]
fn select8(g: [f32; 8], d: [f32; 8], neg: bool) -> [f32; 8] {
    let mut o = [0.0f32; 8];
    for l in 0..8 {
        let v = if neg { -d[l] } else { d[l] };
        o[l] = if g[l] > 0.0 { v } else { 0.0 };
    }
    o
}

/// Control row `q`'s coefficient segment of [`SplinePsf::eval_runs_inline`] (`crange` its column ranges,
/// `(iv0, iu0)` the window's control offset, `ex` the plane width): the plane offset of its first column
/// and its length, `None` if no pixel uses the row.
#[inline(always)]
fn segment(
    crange: &[(usize, usize)],
    q: usize,
    (iv0, iu0): (i64, i64),
    ex: usize,
) -> Option<(usize, usize)> {
    let &(lo, hi) = crange.get(q)?;
    (lo < hi).then(|| {
        (
            (iv0 + q as i64) as usize * ex + (iu0 + lo as i64) as usize,
            hi - lo + 3,
        )
    })
}

/// Prefetch control row `q`'s segment (if short, see [`PREFETCH_MAX_COLS`]) in the 4 planes from offset
/// `plane0`, `pe` apart.
#[inline(always)]
fn prefetch_segment(
    coef: &[f32],
    crange: &[(usize, usize)],
    q: usize,
    offs: (i64, i64),
    ex: usize,
    plane0: usize,
    pe: usize,
) {
    if let Some((o, ncx)) = segment(crange, q, offs, ex) {
        if ncx <= PREFETCH_MAX_COLS {
            for j in 0..4 {
                prefetch(src_plane(coef, plane0 + j * pe + o, ncx));
            }
        }
    }
}

/// `n` coefficients from `o` (a slice the z loops can zip without bounds checks).
#[inline(always)]
fn src_plane(coef: &[f32], o: usize, n: usize) -> &[f32] {
    &coef[o..o + n]
}

/// Pixels `c0 … c1 − 1` of row `row` of a fit window (window coordinates, px): the unit of
/// the spline MLE's pixel masks (`SplinePsf::eval_runs_inline`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Run {
    /// Window row.
    pub row: u32,
    /// First column.
    pub c0: u32,
    /// One past the last column.
    pub c1: u32,
}

impl Run {
    /// Pixels in the run.
    #[inline(always)]
    pub fn len(&self) -> usize {
        (self.c1 - self.c0) as usize
    }

    /// Whether the run holds no pixel.
    pub fn is_empty(&self) -> bool {
        self.c1 <= self.c0
    }
}

/// Runs covering a whole `w × h` window, row by row.
pub fn full_runs(w: usize, h: usize, out: &mut Vec<Run>) {
    out.clear();
    out.extend((0..h as u32).map(|row| Run {
        row,
        c0: 0,
        c1: w as u32,
    }));
}

/// The uniform cubic B-spline basis at local coordinate `t ∈ [0, 1]`: weights of control points
/// `i − 1 … i + 2` of cell `i`, and their derivatives d/dt.
#[inline]
fn basis(t: f64) -> ([f64; 4], [f64; 4]) {
    let t2 = t * t;
    let t3 = t2 * t;
    let s = 1.0 - t;
    (
        [
            s * s * s / 6.0,
            (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
            (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
            t3 / 6.0,
        ],
        [
            -0.5 * s * s,
            1.5 * t2 - 2.0 * t,
            -1.5 * t2 + t + 0.5,
            0.5 * t2,
        ],
    )
}

/// Control coefficients (length `n + 2`, with the natural end extension) of the interpolating cubic spline
/// through `f` (length `n ≥ 3`), written to `out`. `work` is scratch of length ≥ n.
fn interpolate_line(f: &[f64], out: &mut [f64], work: &mut [f64]) {
    let n = f.len();
    // Natural ends give C₀ = f₀ and C_{n−1} = f_{n−1}; the interior solves C_{i−1} + 4C_i + C_{i+1} = 6f_i.
    let c = &mut out[1..n + 1];
    c[0] = f[0];
    c[n - 1] = f[n - 1];
    let m = n - 2;
    if m > 0 {
        // Thomas algorithm for the (1, 4, 1) system on unknowns 1..n−2: cp = modified super-diagonal,
        // c[i + 1] = modified right-hand side, then back substitution.
        let cp = &mut work[..m];
        let mut prev = 0.0;
        for i in 0..m {
            let mut r = 6.0 * f[i + 1];
            if i == 0 {
                r -= c[0];
            }
            if i == m - 1 {
                r -= c[n - 1];
            }
            let denom = if i == 0 { 4.0 } else { 4.0 - cp[i - 1] };
            cp[i] = 1.0 / denom;
            let rr = (r - if i == 0 { 0.0 } else { prev }) / denom;
            c[i + 1] = rr;
            prev = rr;
        }
        for i in (0..m - 1).rev() {
            c[i + 1] -= cp[i] * c[i + 2];
        }
    }
    out[0] = 2.0 * out[1] - out[2];
    out[n + 1] = 2.0 * out[n] - out[n - 1];
}

/// Gaussian smoothing (σ in planes, mirrored ends) of every pixel's profile along z of `f` (`nz` planes of
/// `plane` values): the planes of a calibrated stack carry independent noise, which an interpolating spline would
/// turn into a noisy ∂/∂z (inflating the apparent z information); the cubic-mask PSF changes slowly with z.
fn smooth_along_z(f: &mut [f64], plane: usize, nz: usize, sigma: f64) {
    if sigma <= 0.0 || nz < 3 {
        return;
    }
    let half = ((3.0 * sigma).ceil() as usize).min(nz - 1);
    let w: Vec<f64> = (0..=half)
        .map(|d| (-0.5 * (d as f64 / sigma).powi(2)).exp())
        .collect();
    let mirror = |k: i64| -> usize {
        let n = nz as i64;
        let m = if k < 0 {
            -k
        } else if k >= n {
            2 * (n - 1) - k
        } else {
            k
        };
        m.clamp(0, n - 1) as usize
    };
    let mut line = vec![0.0; nz];
    for i in 0..plane {
        for k in 0..nz {
            let (mut s, mut ws) = (0.0, 0.0);
            for d in -(half as i64)..=(half as i64) {
                let wt = w[d.unsigned_abs() as usize];
                s += wt * f[mirror(k as i64 + d) * plane + i];
                ws += wt;
            }
            line[k] = s / ws;
        }
        for k in 0..nz {
            f[k * plane + i] = line[k];
        }
    }
}

/// Lateral Gaussian σ (px) of the blurred plane on which [`clean_plane`] finds the PSF's support.
const SUPPORT_BLUR_PX: f64 = 1.5;
/// Support threshold of [`clean_plane`]: the blurred plane above this many σ of its noise.
const SUPPORT_SIGMA: f64 = 3.0;
/// Dilation (px, square) of the thresholded support in [`clean_plane`].
const SUPPORT_DILATE_PX: usize = 2;

/// Clean a background-subtracted PSF plane (`ny × nx`, row-major) of the calibration's noise and pedestal,
/// then scale it to unit sum. A plane averaged from a few beads carries their shot noise (≈ 1e-6 of the
/// unit sum per pixel at 10⁶ photons) over the whole window; left in the model it is structured model error
/// at high photon counts, and any rule that clips it (negative values set to 0, a low percentile taken as
/// pedestal) turns it into a positive pedestal that the fit pays for in photons (≈ 9 % over a 159² window).
/// So: the noise σ from the median absolute second difference along rows, centred on the dimmer half of the
/// plane blurred by a Gaussian of [`SUPPORT_BLUR_PX`]; the **support** = pixels where the blurred plane is
/// more than [`SUPPORT_SIGMA`] σ of the blurred noise above its median, dilated by [`SUPPORT_DILATE_PX`]; the
/// **pedestal** = the median outside that support (the far field's mean level: the calibration's background
/// estimate off, or a faint halo the background estimate of a frame cannot tell from background), subtracted;
/// the support found again, now above 0; pixels outside it set to 0, negative pixels inside it to 0 (a PSF is
/// non-negative). A noise-free plane (σ = 0) only has its negative pixels set to 0.
fn clean_plane(p: &mut [f64], nx: usize, ny: usize) {
    if p.is_empty() || p.len() != nx * ny {
        return;
    }
    // Separable blur kernel and the blurred noise's σ factor (Σ w² of the 2D kernel = (Σ w_i²)²).
    let half = (3.0 * SUPPORT_BLUR_PX).ceil() as usize;
    let mut w: Vec<f64> = (0..=2 * half)
        .map(|i| {
            let x = i as f64 - half as f64;
            (-x * x / (2.0 * SUPPORT_BLUR_PX * SUPPORT_BLUR_PX)).exp()
        })
        .collect();
    let ws: f64 = w.iter().sum();
    w.iter_mut().for_each(|v| *v /= ws);
    let w2: f64 = w.iter().map(|v| v * v).sum();
    let mut tmp = vec![0.0; p.len()];
    let mut blur = vec![0.0; p.len()];
    blur_plane(p, nx, ny, &w, &mut tmp, &mut blur);
    let mut sorted = blur.clone();
    let m = sorted.len() / 2;
    let blur_median = *sorted.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1;
    // Noise σ: second differences along rows (variance 6 σ², zero on a linear ramp) centred on the dimmer
    // half of the blurred plane — the far field, where they hold noise only, even when the PSF fills much of
    // a small window.
    let mut d: Vec<f64> = Vec::with_capacity(p.len());
    for r in 0..ny {
        for c in 1..nx.saturating_sub(1) {
            let i = r * nx + c;
            if blur[i] <= blur_median {
                d.push((p[i - 1] - 2.0 * p[i] + p[i + 1]).abs());
            }
        }
    }
    let sigma = if d.is_empty() {
        0.0
    } else {
        let m = d.len() / 2;
        1.4826 * *d.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1 / 6f64.sqrt()
    };
    // Noise-free plane (σ = 0): nothing to separate, every pixel is support.
    let mut grown = vec![true; p.len()];
    if sigma.is_finite() && sigma > 0.0 {
        let threshold = SUPPORT_SIGMA * sigma * w2;
        let mut support = vec![false; p.len()];
        // Support where the blurred plane exceeds `level` by the threshold, dilated into `grown`.
        let mut mark = |blur: &[f64], level: f64, grown: &mut [bool]| {
            for (s, &b) in support.iter_mut().zip(blur) {
                *s = b - level > threshold;
            }
            dilate(&support, nx, ny, SUPPORT_DILATE_PX, grown);
        };
        // First relative to the blurred plane's median (most of a window is far field), so that a positive
        // pedestal does not make the whole window support.
        mark(&blur, blur_median, &mut grown);
        let mut outside: Vec<f64> = p
            .iter()
            .zip(&grown)
            .filter(|(_, &g)| !g)
            .map(|(&v, _)| v)
            .collect();
        // A pedestal needs a far field to be measured on (a fifth of the window).
        if outside.len() * 5 >= p.len() {
            let m = outside.len() / 2;
            let ped = *outside.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1;
            p.iter_mut().for_each(|v| *v -= ped);
            blur_plane(p, nx, ny, &w, &mut tmp, &mut blur);
            mark(&blur, 0.0, &mut grown);
        }
    }
    let mut sum = 0.0;
    for (v, &g) in p.iter_mut().zip(&grown) {
        *v = if g { v.max(0.0) } else { 0.0 };
        sum += *v;
    }
    if sum > 0.0 && sum.is_finite() {
        p.iter_mut().for_each(|v| *v /= sum);
    }
}

/// `out` = `p` (`ny × nx`) convolved with the separable kernel `w` (odd length) along x then y, edges clamped.
fn blur_plane(p: &[f64], nx: usize, ny: usize, w: &[f64], tmp: &mut [f64], out: &mut [f64]) {
    let half = (w.len() / 2) as i64;
    let clampi = |i: i64, n: usize| i.clamp(0, n as i64 - 1) as usize;
    for r in 0..ny {
        for c in 0..nx {
            tmp[r * nx + c] = w
                .iter()
                .enumerate()
                .map(|(k, &wk)| wk * p[r * nx + clampi(c as i64 + k as i64 - half, nx)])
                .sum();
        }
    }
    for r in 0..ny {
        for c in 0..nx {
            out[r * nx + c] = w
                .iter()
                .enumerate()
                .map(|(k, &wk)| wk * tmp[clampi(r as i64 + k as i64 - half, ny) * nx + c])
                .sum();
        }
    }
}

/// `out` = `m` (`ny × nx`) dilated by a `(2·rad + 1)²` square.
fn dilate(m: &[bool], nx: usize, ny: usize, rad: usize, out: &mut [bool]) {
    for r in 0..ny {
        for c in 0..nx {
            let (r0, r1) = (r.saturating_sub(rad), (r + rad).min(ny - 1));
            let (c0, c1) = (c.saturating_sub(rad), (c + rad).min(nx - 1));
            out[r * nx + c] = (r0..=r1).any(|rr| m[rr * nx + c0..=rr * nx + c1].iter().any(|&b| b));
        }
    }
}

/// Metadata of a stored spline (`psf_spline.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplineInfo {
    /// Schema (`ckm-psf-spline/1`).
    pub schema: String,
    /// Samples per channel: (nx, ny, nz).
    pub samples: (usize, usize, usize),
    /// Depth of the first plane (nm).
    pub z0_nm: f64,
    /// Plane spacing (nm).
    pub dz_nm: f64,
    /// Bead reference point (row, col; px, first pixel centre 0.5) in each channel's window.
    pub origin_px: [(f64, f64); 2],
    /// Fraction of an emitter's photons detected in channel 1 (the rest in channel 2).
    pub channel_fraction: f64,
    /// Rms residual (relative to the peak) of the model against held-out calibration beads, per channel,
    /// when measured at calibration.
    pub held_out_rms_rel: [Option<f64>; 2],
    /// Gaussian smoothing σ (nm) applied to the stacks along z before interpolation; absent in files written
    /// before it was recorded (unknown: such profiles used 0 or 250 nm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_smooth_nm: Option<f64>,
}

/// A tricubic B-spline PSF of one channel (see the module docs).
#[derive(Debug, Clone)]
pub struct SplinePsf {
    nx: usize,
    ny: usize,
    nz: usize,
    z0_nm: f64,
    dz_nm: f64,
    /// (row, col) px of the reference point in the sample window.
    origin_px: (f64, f64),
    /// Control coefficients `(nz + 2) × (ny + 2) × (nx + 2)`, x fastest; single precision, as stored in the
    /// profile (a model built at calibration and the same model read back are then identical, and the
    /// evaluation reads half the memory: the 4 planes of one depth cell are ≈ 70 kB for a 63 px window);
    /// then [`LANE_PAD`] zeros (the 8-lane loops read whole chunks).
    coef: Vec<f32>,
}

/// Buffers of [`SplinePsf::eval_window`]; grows once, then reused.
#[derive(Debug, Clone, Default)]
pub struct SplineScratch {
    /// Column range `[lo, hi)` of the pixels that use each control row ([`SplinePsf::eval_runs_inline`]).
    crange: Vec<(usize, usize)>,
    /// Runs covering the last whole window ([`SplinePsf::eval_window`]).
    full: Vec<Run>,
    /// z-contracted control rows (value, ∂/∂z) and their x contractions (value, ∂/∂x, ∂/∂z), in `f32`.
    t: Vec<f32>,
    tz: Vec<f32>,
    ux: Vec<f32>,
    udx: Vec<f32>,
    uz: Vec<f32>,
}

/// Values and derivatives of the PSF on a window (row-major, pixel `r·w + c`), in `f32` (the precision
/// of the stored coefficients and of the contractions).
#[derive(Debug, Clone, Default)]
pub struct PsfWindow {
    /// PSF value (fraction of the photons in the stack window landing in the pixel).
    pub v: Vec<f32>,
    /// ∂v/∂x of the emitter (per px).
    pub dx: Vec<f32>,
    /// ∂v/∂y of the emitter (per px).
    pub dy: Vec<f32>,
    /// ∂v/∂z of the emitter (per nm).
    pub dz: Vec<f32>,
}

impl PsfWindow {
    /// Resize all planes to `n` pixels.
    pub fn resize(&mut self, n: usize) {
        self.v.resize(n, 0.0);
        self.dx.resize(n, 0.0);
        self.dy.resize(n, 0.0);
        self.dz.resize(n, 0.0);
    }
}

impl SplinePsf {
    /// Build the interpolant through a stack (`planes[k]` at depth `z_nm[k]`, uniformly spaced, square or
    /// rectangular windows of one size, reference point `origin_px` (row, col)). Non-finite planes (no bead
    /// found at calibration) are filled by linear interpolation between the nearest finite planes.
    ///
    /// # Errors
    /// Fewer than 4 planes, windows smaller than 4 px, planes of different sizes, uneven z spacing, no finite
    /// plane.
    pub fn build(
        planes: &[Array2<f32>],
        z_nm: &[f64],
        origin_px: (f64, f64),
        z_smooth_nm: f64,
    ) -> Result<Self, SplineError> {
        let nz = planes.len();
        if !(z_smooth_nm.is_finite() && z_smooth_nm >= 0.0) {
            return Err(SplineError::Input(format!(
                "z smoothing must be finite and ≥ 0 nm, got {z_smooth_nm}"
            )));
        }
        if nz < 4 || z_nm.len() != nz {
            return Err(SplineError::Input(format!(
                "need ≥ 4 planes with one depth each, got {nz} planes and {} depths",
                z_nm.len()
            )));
        }
        let (ny, nx) = planes[0].dim();
        if nx < 4 || ny < 4 {
            return Err(SplineError::Input(format!("{nx}×{ny} px window too small")));
        }
        if planes.iter().any(|p| p.dim() != (ny, nx)) {
            return Err(SplineError::Input("planes differ in size".into()));
        }
        let dz = (z_nm[nz - 1] - z_nm[0]) / (nz - 1) as f64;
        if !(dz.is_finite() && dz > 0.0)
            || z_nm
                .iter()
                .enumerate()
                .any(|(k, &z)| (z - z_nm[0] - k as f64 * dz).abs() > 1e-3 * dz)
        {
            return Err(SplineError::Input(
                "calibration depths must increase in equal steps".into(),
            ));
        }
        let finite: Vec<bool> = planes
            .iter()
            .map(|p| p.iter().all(|v| v.is_finite()))
            .collect();
        if !finite.iter().any(|&f| f) {
            return Err(SplineError::Input("no finite PSF plane".into()));
        }
        // Samples f[k][r][c], gaps filled along z.
        let plane = nx * ny;
        let mut f = vec![0.0f64; nz * plane];
        for k in 0..nz {
            let src = if finite[k] {
                (k, k, 0.0)
            } else {
                let lo = (0..k).rev().find(|&j| finite[j]);
                let hi = (k + 1..nz).find(|&j| finite[j]);
                match (lo, hi) {
                    (Some(a), Some(b)) => (a, b, (k - a) as f64 / (b - a) as f64),
                    (Some(a), None) => (a, a, 0.0),
                    (None, Some(b)) => (b, b, 0.0),
                    (None, None) => unreachable!("a finite plane exists"),
                }
            };
            let (a, b, w) = src;
            for ((r, c), &va) in planes[a].indexed_iter() {
                let vb = planes[b][(r, c)];
                f[k * plane + r * nx + c] = (1.0 - w) * f64::from(va) + w * f64::from(vb);
            }
            clean_plane(&mut f[k * plane..(k + 1) * plane], nx, ny);
        }
        smooth_along_z(&mut f, plane, nz, z_smooth_nm / dz);
        let (ex, ey, ez) = (nx + 2, ny + 2, nz + 2);
        let mut work = vec![0.0; nx.max(ny).max(nz)];
        // Along x: f (nz, ny, nx) → a (nz, ny, ex).
        let mut a = vec![0.0; nz * ny * ex];
        for k in 0..nz {
            for r in 0..ny {
                let i0 = (k * ny + r) * nx;
                let o0 = (k * ny + r) * ex;
                interpolate_line(&f[i0..i0 + nx], &mut a[o0..o0 + ex], &mut work);
            }
        }
        // Along y: a (nz, ny, ex) → b (nz, ey, ex).
        let mut b = vec![0.0; nz * ey * ex];
        let mut line = vec![0.0; ny.max(nz)];
        let mut outl = vec![0.0; ey.max(ez)];
        for k in 0..nz {
            for c in 0..ex {
                for r in 0..ny {
                    line[r] = a[(k * ny + r) * ex + c];
                }
                interpolate_line(&line[..ny], &mut outl[..ey], &mut work);
                for r in 0..ey {
                    b[(k * ey + r) * ex + c] = outl[r];
                }
            }
        }
        // Along z: b (nz, ey, ex) → coef (ez, ey, ex).
        let mut coef = vec![0.0f32; ez * ey * ex];
        let pe = ey * ex;
        for i in 0..pe {
            for k in 0..nz {
                line[k] = b[k * pe + i];
            }
            interpolate_line(&line[..nz], &mut outl[..ez], &mut work);
            for k in 0..ez {
                coef[k * pe + i] = outl[k] as f32;
            }
        }
        coef.resize(coef.len() + LANE_PAD, 0.0);
        Ok(Self {
            nx,
            ny,
            nz,
            z0_nm: z_nm[0],
            dz_nm: dz,
            origin_px,
            coef,
        })
    }

    /// Sample window size (nx, ny) px.
    pub fn window_px(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// Depth range covered by the planes (nm).
    pub fn z_range_nm(&self) -> (f64, f64) {
        (self.z0_nm, self.z0_nm + (self.nz - 1) as f64 * self.dz_nm)
    }

    /// Plane spacing (nm).
    pub fn dz_nm(&self) -> f64 {
        self.dz_nm
    }

    /// Depth samples (planes) of the model.
    pub fn planes(&self) -> usize {
        self.nz
    }

    /// Reference point (row, col) px in the sample window.
    pub fn origin_px(&self) -> (f64, f64) {
        self.origin_px
    }

    /// Model value at offset `(dx, dy)` px (pixel centre − emitter) and depth `z` (nm); 0 outside the window.
    pub fn value(&self, dx: f64, dy: f64, z: f64) -> f64 {
        let mut s = SplineScratch::default();
        let mut out = PsfWindow::default();
        // A 1×1 window whose pixel centre is at (0.5, 0.5) with the emitter at (0.5 − dx, 0.5 − dy).
        self.eval_window(0.5 - dx, 0.5 - dy, z, 0, 0, 1, 1, &mut out, &mut s);
        f64::from(out.v[0])
    }

    /// Evaluate the PSF and its derivatives on a `w × h` window whose pixel `(r, c)` has its centre at
    /// `(col0 + c + 0.5, row0 + r + 0.5)` px, for an emitter at `(x, y)` px and depth `z_nm` (clamped to the
    /// planes' range; ∂/∂z is that of the end plane outside it). Pixels outside the sampled window get 0.
    #[allow(clippy::too_many_arguments)]
    pub fn eval_window(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        self.eval_window_dispatch::<true>(x, y, z_nm, col0, row0, w, h, out, s);
    }

    /// [`Self::eval_runs_dispatch`] on runs covering the whole window (kept in the scratch), whose output is
    /// then row-major: the body of [`Self::eval_window`] (`DERIVS`) and [`Self::eval_values`].
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn eval_window_dispatch<const DERIVS: bool>(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        let mut runs = std::mem::take(&mut s.full);
        if runs.len() != h || runs.first().is_some_and(|r| r.c1 as usize != w) {
            full_runs(w, h, &mut runs);
        }
        self.eval_runs_dispatch::<DERIVS>(x, y, z_nm, col0, row0, w, h, &runs, out, s);
        s.full = runs;
    }

    /// [`Self::eval_runs_inline`] by its AVX2 instance when the CPU has AVX2, else the portable one.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn eval_runs_dispatch<const DERIVS: bool>(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        runs: &[Run],
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        #[cfg(target_arch = "x86_64")]
        if crate::util::simd::simd_active() {
            #[allow(unsafe_code)]
            // SAFETY: `simd_active()` returned true: the CPU has AVX2 and FMA.
            unsafe {
                self.eval_runs_avx2::<DERIVS>(x, y, z_nm, col0, row0, w, h, runs, out, s);
            }
            return;
        }
        self.eval_runs_inline::<DERIVS>(x, y, z_nm, col0, row0, w, h, runs, out, s);
    }

    /// [`Self::eval_runs_inline`] compiled for AVX2 (eight `f32` lanes; the same operations in the same
    /// order, no fused multiply–add, so the values equal the portable ones): the public entry points call
    /// it when the CPU has AVX2 (the joint fit inlines the body into its own AVX2 instance).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    fn eval_runs_avx2<const DERIVS: bool>(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        runs: &[Run],
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        self.eval_runs_inline::<DERIVS>(x, y, z_nm, col0, row0, w, h, runs, out, s);
    }

    /// As [`Self::eval_window`] but only the values `out.v` (the derivative planes are left as they were):
    /// a third of the work.
    #[allow(clippy::too_many_arguments)]
    pub fn eval_values(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        self.eval_window_dispatch::<false>(x, y, z_nm, col0, row0, w, h, out, s);
    }

    /// As [`Self::eval_values`] but only on the pixels of `runs` (row-sorted, non-overlapping runs of the
    /// `w × h` window whose first pixel is `(col0, row0)`): `out.v` holds their values, run after run
    /// (`Σ (c1 − c0)` values; each equal to the whole window's value at that pixel).
    #[allow(clippy::too_many_arguments)]
    pub fn eval_values_runs(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        runs: &[Run],
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        self.eval_runs_dispatch::<false>(x, y, z_nm, col0, row0, w, h, runs, out, s);
    }

    /// As [`Self::eval_window`] (values only unless `DERIVS`) but only on the pixels of `runs` (row-sorted, non-overlapping runs of
    /// a `w × h` window whose first pixel is `(col0, row0)`): the outputs are compact, run after run, `Σ
    /// (c1 − c0)` values. The z and x contractions are done once per control row, over the columns that the
    /// runs of the four pixel rows using it need. The loops work in whole 8-lane chunks of pixel columns
    /// (`[f32; 8]` arrays: one AVX2 instruction each, no branches — the clamp of negative values is a
    /// select — and no scalar remainder loop; masks have ≈ 20-pixel runs and ≈ 25-column control rows, where
    /// the compiler's remainder loops did most of the work); the output is only zero-filled when part of a
    /// run lies outside the sampled box.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(crate) fn eval_runs_inline<const DERIVS: bool>(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        runs: &[Run],
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        let n: usize = runs.iter().map(|r| r.len()).sum();
        if DERIVS {
            out.resize(n);
        } else {
            out.v.resize(n, 0.0);
        }
        let zero_all = |out: &mut PsfWindow| {
            out.v[..n].fill(0.0);
            if DERIVS {
                out.dx[..n].fill(0.0);
                out.dy[..n].fill(0.0);
                out.dz[..n].fill(0.0);
            }
        };
        if !(x.is_finite() && y.is_finite() && z_nm.is_finite()) {
            zero_all(out);
            return;
        }
        let ex = self.nx + 2;
        let wz = ((z_nm - self.z0_nm) / self.dz_nm).clamp(0.0, (self.nz - 1) as f64);
        let kz = (wz.floor() as usize).min(self.nz - 2);
        let (bz, mut dbz) = basis(wz - kz as f64);
        for d in &mut dbz {
            *d /= self.dz_nm;
        }
        let u0 = col0 as f64 + self.origin_px.1 - x;
        let v0 = row0 as f64 + self.origin_px.0 - y;
        let (fu, fv) = (u0.floor(), v0.floor());
        let (bx, dbx) = basis(u0 - fu);
        let (by, dby) = basis(v0 - fv);
        let (iu0, iv0) = (fu as i64, fv as i64);
        // Valid pixel columns: 0 ≤ iu0 + c ≤ nx − 2 (control columns iu0 + c … iu0 + c + 3); rows likewise.
        let c_lo = (-iu0).max(0);
        let c_hi = (self.nx as i64 - 2 - iu0).min(w as i64 - 1);
        let r_lo = (-iv0).max(0);
        let r_hi = (self.ny as i64 - 2 - iv0).min(h as i64 - 1);
        if c_lo > c_hi || r_lo > r_hi {
            zero_all(out);
            return;
        }
        let (c_lo, c_hi1) = (c_lo as usize, (c_hi + 1) as usize);
        let (r_lo, r_hi) = (r_lo as usize, r_hi as usize);
        // Control rows 0 … h + 2 (relative; extended index iv0 + q): the column range their pixels need.
        s.crange.clear();
        s.crange.resize(h + 3, (usize::MAX, 0));
        let mut clipped = false;
        for r in runs {
            let (row, a, b) = (
                r.row as usize,
                (r.c0 as usize).max(c_lo),
                (r.c1 as usize).min(c_hi1),
            );
            if row < r_lo || row > r_hi || a >= b {
                clipped = true;
                continue;
            }
            clipped |= a > r.c0 as usize || b < r.c1 as usize;
            for q in &mut s.crange[row..row + 4] {
                q.0 = q.0.min(a);
                q.1 = q.1.max(b);
            }
        }
        if clipped {
            zero_all(out);
        }
        let stride = w + 3;
        let m = (h + 3) * stride + LANE_PAD;
        // Grown only, never shrunk: a scratch serves fit windows and larger images in turn, and resizing
        // down and up again zero-filled the difference every time (every value used is written first).
        for b in [&mut s.t, &mut s.ux] {
            if b.len() < m {
                b.resize(m, 0.0);
            }
        }
        if DERIVS {
            for b in [&mut s.tz, &mut s.udx, &mut s.uz] {
                if b.len() < m {
                    b.resize(m, 0.0);
                }
            }
        }
        let pe = ex * (self.ny + 2);
        // The contractions run in `f32` (the precision of the stored coefficients; 8 lanes per AVX2
        // instruction instead of 4): the model's rounding, ≈ 1e-7 of the peak, is far below any photon
        // noise, and the likelihood sums of the fit stay in `f64`.
        let f = |w: [f64; 4]| w.map(|v| v as f32);
        let (bz, dbz, bx, dbx, by, dby) = (f(bz), f(dbz), f(bx), f(dbx), f(by), f(dby));
        // The coefficients of one depth cell are four planes of ≈ 100 kB, and consecutive fits are at
        // unrelated depths: the first evaluation of a fit reads them from memory. Each control row's four
        // short segments are requested `PREFETCH_ROWS` rows ahead, so that those misses overlap the
        // contractions of the rows before (no effect on the values).
        // Long rows (whole windows: the neighbour canvas) are left to the hardware prefetcher, which
        // follows them well; there the hints only cost issue slots and fill buffers. (Plain functions, not
        // closures: closures are not reliably inlined into the AVX2 instances.)
        for q in 0..PREFETCH_ROWS {
            prefetch_segment(&self.coef, &s.crange, q, (iv0, iu0), ex, kz * pe, pe);
        }
        for q in 0..s.crange.len() {
            prefetch_segment(
                &self.coef,
                &s.crange,
                q + PREFETCH_ROWS,
                (iv0, iu0),
                ex,
                kz * pe,
                pe,
            );
            let Some((o, ncx)) = segment(&s.crange, q, (iv0, iu0), ex) else {
                continue;
            };
            // 1. Contract z over control columns lo … hi + 2 of this control row (the `ncx` from `o`):
            // value and ∂/∂z in one pass over the 4 planes.
            let (lo, hi) = s.crange[q];
            let base = q * stride + lo;
            // Whole 8-lane chunks: the last one reads up to 7 coefficients past the row (the next row's, or
            // the padding) and writes as far into the buffers' slack; those columns are never used.
            let n8 = pad8(ncx);
            let k8 = n8 / 8;
            let (c0, c1, c2, c3) = (
                chunks8(src_plane(&self.coef, kz * pe + o, n8), k8),
                chunks8(src_plane(&self.coef, (kz + 1) * pe + o, n8), k8),
                chunks8(src_plane(&self.coef, (kz + 2) * pe + o, n8), k8),
                chunks8(src_plane(&self.coef, (kz + 3) * pe + o, n8), k8),
            );
            let t = &mut s.t[base..base + n8].as_chunks_mut::<8>().0[..k8];
            if DERIVS {
                let tz = &mut s.tz[base..base + n8].as_chunks_mut::<8>().0[..k8];
                for j in 0..k8 {
                    t[j] = stencil8(bz, &c0[j], &c1[j], &c2[j], &c3[j]);
                    tz[j] = stencil8(dbz, &c0[j], &c1[j], &c2[j], &c3[j]);
                }
            } else {
                for j in 0..k8 {
                    t[j] = stencil8(bz, &c0[j], &c1[j], &c2[j], &c3[j]);
                }
            }
            // 2. Contract x for pixel columns lo … hi − 1 (whole chunks, reading ≤ 10 values past them).
            let ncol = hi - lo;
            let n8 = pad8(ncol);
            let k8 = n8 / 8;
            let (t0, t1, t2, t3) = shifted_chunks8(&s.t, base, k8);
            let ux = &mut s.ux[base..base + n8].as_chunks_mut::<8>().0[..k8];
            if DERIVS {
                let udx = &mut s.udx[base..base + n8].as_chunks_mut::<8>().0[..k8];
                for j in 0..k8 {
                    ux[j] = stencil8(bx, &t0[j], &t1[j], &t2[j], &t3[j]);
                    udx[j] = stencil8(dbx, &t0[j], &t1[j], &t2[j], &t3[j]);
                }
                let (t0, t1, t2, t3) = shifted_chunks8(&s.tz, base, k8);
                let uz = &mut s.uz[base..base + n8].as_chunks_mut::<8>().0[..k8];
                for j in 0..k8 {
                    uz[j] = stencil8(bx, &t0[j], &t1[j], &t2[j], &t3[j]);
                }
            } else {
                for j in 0..k8 {
                    ux[j] = stencil8(bx, &t0[j], &t1[j], &t2[j], &t3[j]);
                }
            }
        }
        // 3. Contract y into the run pixels. Emitter derivatives are −∂/∂u, −∂/∂v. A PSF is not negative:
        // undershoot of the interpolant (or of a noisy, background-subtracted stack) is clamped to 0, with
        // zero derivatives, so that no pixel has a spuriously tiny expectation with a finite slope (which
        // would dominate Poisson weights 1/μ).
        //
        // Whole 8-lane chunks of the inputs (reading ≤ 7 values past a run in the buffers' slack). Without
        // clipping, the outputs get whole chunks too: the last one spills ≤ 7 values into the next run's
        // place, which that run then overwrites (runs are written in output order), and past the last run
        // into 8 values of slack (removed below). With clipping (pixels outside the sampled box, which
        // must keep the zeros of `zero_all`) each run gets exactly its values (`write8!`'s partial chunk).
        let pad = !clipped;
        if pad {
            out.v.resize(n + 8, 0.0);
            if DERIVS {
                for b in [&mut out.dx, &mut out.dy, &mut out.dz] {
                    b.resize(n + 8, 0.0);
                }
            }
        }
        let mut k0 = 0;
        for r in runs {
            let len = r.len();
            let (row, a, b) = (
                r.row as usize,
                (r.c0 as usize).max(c_lo),
                (r.c1 as usize).min(c_hi1),
            );
            if row < r_lo || row > r_hi || a >= b {
                k0 += len;
                continue;
            }
            let o = k0 + (a - r.c0 as usize);
            k0 += len;
            let ncol = b - a;
            let base = row * stride + a;
            let k8 = pad8(ncol) / 8;
            let wl = if pad { 8 * k8 } else { ncol };
            let (a0, a1, a2, a3) = strided_chunks8(&s.ux, base, stride, k8);
            write8!(&mut out.v[o..o + wl], |j| clamp8(stencil8(
                by, &a0[j], &a1[j], &a2[j], &a3[j]
            )));
            if !DERIVS {
                continue;
            }
            // Separate loops, each a select on the clamped value (recomputed for a partial last chunk,
            // whose lanes past the run `out` does not hold).
            let ov = &out.v[o..o + wl];
            let (vc, _) = ov.as_chunks::<8>();
            // (Whole chunks only in `out.v` when padded: then no chunk needs the recomputation.)
            let l = k8 - 1;
            let last = if pad {
                [0.0; 8]
            } else {
                clamp8(stencil8(by, &a0[l], &a1[l], &a2[l], &a3[l]))
            };
            let (b0, b1, b2, b3) = strided_chunks8(&s.udx, base, stride, k8);
            write8!(&mut out.dx[o..o + wl], |j| select8(
                if j < vc.len() { vc[j] } else { last },
                stencil8(by, &b0[j], &b1[j], &b2[j], &b3[j]),
                true
            ));
            write8!(&mut out.dy[o..o + wl], |j| select8(
                if j < vc.len() { vc[j] } else { last },
                stencil8(dby, &a0[j], &a1[j], &a2[j], &a3[j]),
                true
            ));
            let (b0, b1, b2, b3) = strided_chunks8(&s.uz, base, stride, k8);
            write8!(&mut out.dz[o..o + wl], |j| select8(
                if j < vc.len() { vc[j] } else { last },
                stencil8(by, &b0[j], &b1[j], &b2[j], &b3[j]),
                false
            ));
        }
        if pad {
            out.v.truncate(n);
            if DERIVS {
                for b in [&mut out.dx, &mut out.dy, &mut out.dz] {
                    b.truncate(n);
                }
            }
        }
    }

    /// Control coefficients as `nz + 2` planes of `(ny + 2) × (nx + 2)` (for storage).
    pub fn to_planes(&self) -> Vec<Array2<f32>> {
        let (ex, ey) = (self.nx + 2, self.ny + 2);
        (0..self.nz + 2)
            .map(|k| Array2::from_shape_fn((ey, ex), |(r, c)| self.coef[(k * ey + r) * ex + c]))
            .collect()
    }

    /// Rebuild from stored control planes (see [`SplinePsf::to_planes`]).
    ///
    /// # Errors
    /// Plane count or sizes inconsistent with `samples`, non-finite values.
    pub fn from_planes(
        planes: &[Array2<f32>],
        samples: (usize, usize, usize),
        z0_nm: f64,
        dz_nm: f64,
        origin_px: (f64, f64),
    ) -> Result<Self, SplineError> {
        let (nx, ny, nz) = samples;
        if nx < 4 || ny < 4 || nz < 4 || planes.len() != nz + 2 {
            return Err(SplineError::Input(format!(
                "{} control planes for {nx}×{ny}×{nz} samples",
                planes.len()
            )));
        }
        if !(dz_nm.is_finite() && dz_nm > 0.0 && z0_nm.is_finite()) {
            return Err(SplineError::Input("bad z grid".into()));
        }
        let mut coef = Vec::with_capacity((nx + 2) * (ny + 2) * (nz + 2));
        for p in planes {
            if p.dim() != (ny + 2, nx + 2) {
                return Err(SplineError::Input("control plane of the wrong size".into()));
            }
            for &v in p.iter() {
                if !v.is_finite() {
                    return Err(SplineError::Input("non-finite control coefficient".into()));
                }
                coef.push(v);
            }
        }
        coef.resize(coef.len() + LANE_PAD, 0.0);
        Ok(Self {
            nx,
            ny,
            nz,
            z0_nm,
            dz_nm,
            origin_px,
            coef,
        })
    }
}

/// The spline PSFs of both channels with the photon split: what the joint MLE needs from a calibration.
#[derive(Debug, Clone)]
pub struct SplineModel {
    /// Per channel.
    pub psf: [SplinePsf; 2],
    /// Fraction of photons in channel 1.
    pub channel_fraction: f64,
    /// Held-out residuals (see [`SplineInfo::held_out_rms_rel`]).
    pub held_out_rms_rel: [Option<f64>; 2],
    /// Gaussian smoothing σ (nm) of the stacks along z before interpolation (see
    /// [`SplineInfo::z_smooth_nm`]); `None` when unknown (a file that did not record it).
    pub z_smooth_nm: Option<f64>,
}

impl SplineModel {
    /// Build both channels' splines from a profile's stacks.
    ///
    /// # Errors
    /// As [`SplinePsf::build`]; a fraction outside (0, 1).
    pub fn build(
        stacks: &[Vec<Array2<f32>>],
        z_nm: &[f64],
        origin_px: [(f64, f64); 2],
        channel_fraction: f64,
        z_smooth_nm: f64,
    ) -> Result<Self, SplineError> {
        if stacks.len() != 2 {
            return Err(SplineError::Input(format!(
                "{} PSF stacks, need 2",
                stacks.len()
            )));
        }
        if !(channel_fraction > 0.0 && channel_fraction < 1.0) {
            return Err(SplineError::Input(format!(
                "channel fraction {channel_fraction} outside (0, 1)"
            )));
        }
        Ok(Self {
            psf: [
                SplinePsf::build(&stacks[0], z_nm, origin_px[0], z_smooth_nm)?,
                SplinePsf::build(&stacks[1], z_nm, origin_px[1], z_smooth_nm)?,
            ],
            channel_fraction,
            held_out_rms_rel: [None; 2],
            z_smooth_nm: Some(z_smooth_nm),
        })
    }

    /// Write `psf_spline.json`, `psf_spline_1.tif`, `psf_spline_2.tif` into `dir`.
    ///
    /// # Errors
    /// I/O errors.
    pub fn save(&self, dir: &Path) -> Result<(), SplineError> {
        let p0 = &self.psf[0];
        let info = SplineInfo {
            schema: SPLINE_SCHEMA.into(),
            samples: (p0.nx, p0.ny, p0.nz),
            z0_nm: p0.z0_nm,
            dz_nm: p0.dz_nm,
            origin_px: [self.psf[0].origin_px, self.psf[1].origin_px],
            channel_fraction: self.channel_fraction,
            held_out_rms_rel: self.held_out_rms_rel,
            z_smooth_nm: self.z_smooth_nm,
        };
        let err = |p: &Path, e: String| SplineError::File {
            path: p.display().to_string(),
            problem: e,
        };
        for c in 0..2 {
            let p = dir.join(format!("psf_spline_{}.tif", c + 1));
            crate::io::tiff::write_stack_f32(&p, &self.psf[c].to_planes())
                .map_err(|e| err(&p, e.to_string()))?;
        }
        let p = dir.join("psf_spline.json");
        let json = serde_json::to_string_pretty(&info).map_err(|e| err(&p, e.to_string()))?;
        crate::util::write_atomic(&p, json.as_bytes()).map_err(|e| err(&p, e.to_string()))
    }

    /// Read a stored spline from `dir`; `Ok(None)` if `psf_spline.json` is absent.
    ///
    /// # Errors
    /// Malformed or inconsistent files.
    pub fn load(dir: &Path) -> Result<Option<Self>, SplineError> {
        let p = dir.join("psf_spline.json");
        if !p.exists() {
            return Ok(None);
        }
        let err = |p: &Path, e: String| SplineError::File {
            path: p.display().to_string(),
            problem: e,
        };
        let text = std::fs::read_to_string(&p).map_err(|e| err(&p, e.to_string()))?;
        let info: SplineInfo = serde_json::from_str(&text).map_err(|e| err(&p, e.to_string()))?;
        if info.schema != SPLINE_SCHEMA {
            return Err(err(
                &p,
                format!("schema {:?}, expected {SPLINE_SCHEMA:?}", info.schema),
            ));
        }
        if !(info.channel_fraction > 0.0 && info.channel_fraction < 1.0) {
            return Err(err(&p, "channel_fraction outside (0, 1)".into()));
        }
        let mut psf = Vec::new();
        for c in 0..2 {
            let pc = dir.join(format!("psf_spline_{}.tif", c + 1));
            let planes = crate::io::tiff::read_stack(&pc).map_err(|e| err(&pc, e.to_string()))?;
            psf.push(
                SplinePsf::from_planes(
                    &planes,
                    info.samples,
                    info.z0_nm,
                    info.dz_nm,
                    info.origin_px[c],
                )
                .map_err(|e| err(&pc, e.to_string()))?,
            );
        }
        let p2 = psf.pop();
        let p1 = psf.pop();
        match (p1, p2) {
            (Some(a), Some(b)) => Ok(Some(Self {
                psf: [a, b],
                channel_fraction: info.channel_fraction,
                held_out_rms_rel: info.held_out_rms_rel,
                z_smooth_nm: info.z_smooth_nm,
            })),
            _ => Err(err(&p, "missing channel".into())),
        }
    }
}

/// Fraction of photons in channel 1 from bead windows of both channels: for each pair of equal-size,
/// background-subtracted windows (channel 1, channel 2) of the same bead at the same plane, `s₁/(s₁ + s₂)`;
/// the median over pairs. `None` without a pair of positive sums.
pub fn channel_fraction_from_sums(pairs: &[(f64, f64)]) -> Option<f64> {
    let mut v: Vec<f64> = pairs
        .iter()
        .filter(|(a, b)| a.is_finite() && b.is_finite() && *a > 0.0 && *b > 0.0)
        .map(|(a, b)| a / (a + b))
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Some(v[v.len() / 2])
}

/// Sum of `img − bg` (e⁻) over the `(2·half + 1)²` pixels around `(x, y)` px (centre convention), clipped to
/// the image.
pub fn window_sum(img: &Array2<f32>, x: f64, y: f64, half: i64, bg: f32) -> f64 {
    let (h, w) = img.dim();
    if !(x.is_finite() && y.is_finite()) {
        return f64::NAN;
    }
    let (c0, r0) = (x.floor() as i64, y.floor() as i64);
    let mut s = 0.0;
    for r in (r0 - half).max(0)..(r0 + half + 1).min(h as i64) {
        for c in (c0 - half).max(0)..(c0 + half + 1).min(w as i64) {
            s += f64::from(img[(r as usize, c as usize)] - bg);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_interpolation_passes_through_samples_and_is_natural() {
        let f: Vec<f64> = (0..9)
            .map(|i| ((i as f64) * 0.7).sin() + 0.1 * i as f64)
            .collect();
        let mut c = vec![0.0; 11];
        let mut w = vec![0.0; 9];
        interpolate_line(&f, &mut c, &mut w);
        for i in 0..9 {
            let v = (c[i] + 4.0 * c[i + 1] + c[i + 2]) / 6.0;
            assert!((v - f[i]).abs() < 1e-12, "sample {i}: {v} vs {}", f[i]);
        }
        assert!((c[0] - 2.0 * c[1] + c[2]).abs() < 1e-12);
        assert!((c[8] - 2.0 * c[9] + c[10]).abs() < 1e-12);
    }

    #[test]
    fn reproduces_a_bilinear_field_and_zeroes_a_noise_free_pedestal() {
        // The natural spline reproduces linear functions exactly; planes are renormalised to unit sum, so
        // use a field that does not change with z and compare with it normalised.
        let (nx, ny, nz) = (7, 6, 5);
        let g = |u: f64, v: f64| 2.0 + 0.3 * u - 0.2 * v + 0.01 * u * v;
        let sum: f64 = (0..ny)
            .flat_map(|r| (0..nx).map(move |c| g(c as f64, r as f64)))
            .sum();
        let planes: Vec<Array2<f32>> = (0..nz)
            .map(|_| Array2::from_shape_fn((ny, nx), |(r, c)| (g(c as f64, r as f64) / sum) as f32))
            .collect();
        let z: Vec<f64> = (0..nz).map(|k| -100.0 + 50.0 * k as f64).collect();
        let s = SplinePsf::build(&planes, &z, (0.5, 0.5), 0.0).unwrap();
        // Offsets: sample (c, r) is at Δ = c + 0.5 − ox = c.
        for &(u, v, w) in &[
            (1.3, 2.7, 1.5),
            (0.0, 0.0, 0.0),
            (5.9, 4.2, 3.99),
            (3.0, 3.0, 2.0),
        ] {
            let got = s.value(u, v, -100.0 + 50.0 * w);
            let want = g(u, v) / sum;
            assert!((got - want).abs() < 1e-6, "{u},{v},{w}: {got} vs {want}");
        }
        assert_eq!(s.value(-0.5, 1.0, 0.0), 0.0);
        assert_eq!(s.value(6.5, 1.0, 0.0), 0.0);
        // A noise-free plane with a negative pedestal: the pedestal goes, the spot keeps its shape.
        let mut p: Vec<f64> = (0..400)
            .map(|i| if i < 40 { 0.02 } else { -1e-4 })
            .collect();
        clean_plane(&mut p, 20, 20);
        assert!(p[100].abs() < 1e-12 && (p.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((p[0] - 0.025).abs() < 1e-9, "{}", p[0]);
    }

    #[test]
    fn cleaned_planes_keep_the_spot_and_drop_noise_and_pedestal() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        // A 95² unit-sum Gaussian spot (σ 3 px) with the noise of a few averaged 10⁶-photon beads and a
        // pedestal of either sign. Clipping the noise (the previous rule: 5th percentile as pedestal, negatives
        // at 0) scaled the spot by 1 / (1 + 95² · ≈ 2σ) ≈ 0.96 here.
        let n = 95;
        let truth: Vec<f64> = (0..n * n)
            .map(|i| {
                let (r, c) = ((i / n) as f64 - 40.3, (i % n) as f64 - 51.6);
                (-(r * r + c * c) / 18.0).exp() / (18.0 * std::f64::consts::PI)
            })
            .collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let noise = Normal::new(0.0, 2e-6).unwrap();
        for ped in [-3e-6, 0.0, 3e-6] {
            let mut p: Vec<f64> = truth
                .iter()
                .map(|&t| t + ped + noise.sample(&mut rng))
                .collect();
            clean_plane(&mut p, n, n);
            assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-9);
            let core =
                |v: &[f64]| -> f64 { (0..n * n).filter(|&i| truth[i] > 1e-4).map(|i| v[i]).sum() };
            let ratio = core(&p) / core(&truth);
            assert!(
                (ratio - 1.0).abs() < 0.005,
                "pedestal {ped}: core ratio {ratio}"
            );
            let far = (0..n * n)
                .filter(|&i| truth[i] < 1e-9)
                .map(|i| p[i].abs())
                .sum::<f64>();
            assert!(far < 2e-3, "pedestal {ped}: far field keeps {far}");
        }
    }

    #[test]
    fn run_masks_give_the_window_values_of_their_pixels() {
        let (nx, ny, nz) = (11, 9, 6);
        let planes: Vec<Array2<f32>> = (0..nz)
            .map(|k| {
                Array2::from_shape_fn((ny, nx), |(r, c)| {
                    let (dx, dy) = (c as f64 - 5.0 - 0.3 * k as f64, r as f64 - 4.0);
                    (-(dx * dx + 0.7 * dy * dy) / (2.0 * (1.2 + 0.1 * k as f64))).exp() as f32
                })
            })
            .collect();
        let z: Vec<f64> = (0..nz).map(|k| 100.0 * k as f64).collect();
        let s = SplinePsf::build(&planes, &z, (4.5, 5.5), 0.0).unwrap();
        let mut sc = SplineScratch::default();
        let (x, y, zz) = (5.37, 4.21, 230.0);
        for (col0, row0, w, h) in [(0i64, 0i64, 9usize, 7usize), (-3, 2, 10, 9)] {
            let mut full = PsfWindow::default();
            s.eval_window(x, y, zz, col0, row0, w, h, &mut full, &mut sc);
            // Runs covering the window: identical values.
            let mut runs = Vec::new();
            full_runs(w, h, &mut runs);
            let mut o = PsfWindow::default();
            s.eval_runs_inline::<true>(x, y, zz, col0, row0, w, h, &runs, &mut o, &mut sc);
            assert_eq!(
                (&o.v, &o.dx, &o.dy, &o.dz),
                (&full.v, &full.dx, &full.dy, &full.dz)
            );
            // A sparse mask (several runs per row, rows skipped), into buffers holding other values.
            let runs = vec![
                Run {
                    row: 0,
                    c0: 1,
                    c1: 3,
                },
                Run {
                    row: 0,
                    c0: 6,
                    c1: 7,
                },
                Run {
                    row: 2,
                    c0: 0,
                    c1: w as u32,
                },
                Run {
                    row: 3,
                    c0: 2,
                    c1: 5,
                },
                Run {
                    row: (h - 1) as u32,
                    c0: 4,
                    c1: w as u32,
                },
            ];
            let n: usize = runs.iter().map(|r| r.len()).sum();
            for derivs in [true, false] {
                let mut o = PsfWindow {
                    v: vec![9.0; n],
                    dx: vec![9.0; n],
                    dy: vec![9.0; n],
                    dz: vec![9.0; n],
                };
                if derivs {
                    s.eval_runs_inline::<true>(x, y, zz, col0, row0, w, h, &runs, &mut o, &mut sc);
                } else {
                    s.eval_runs_inline::<false>(x, y, zz, col0, row0, w, h, &runs, &mut o, &mut sc);
                }
                let mut k = 0;
                for r in &runs {
                    for c in r.c0..r.c1 {
                        let i = r.row as usize * w + c as usize;
                        assert_eq!(o.v[k], full.v[i], "{col0} {row0}: pixel ({}, {c})", r.row);
                        if derivs {
                            assert_eq!(
                                (o.dx[k], o.dy[k], o.dz[k]),
                                (full.dx[i], full.dy[i], full.dz[i])
                            );
                        }
                        k += 1;
                    }
                }
                assert_eq!(o.v.len(), n);
                if !derivs {
                    // The public values-only entry (the AVX2 instance on CPUs that have it) agrees.
                    let mut p = PsfWindow {
                        v: vec![7.0; n + 3],
                        ..PsfWindow::default()
                    };
                    s.eval_values_runs(x, y, zz, col0, row0, w, h, &runs, &mut p, &mut sc);
                    assert_eq!(p.v, o.v, "{col0} {row0}: eval_values_runs");
                }
            }
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let (nx, ny, nz) = (9, 9, 7);
        let planes: Vec<Array2<f32>> = (0..nz)
            .map(|k| {
                Array2::from_shape_fn((ny, nx), |(r, c)| {
                    let (dx, dy) = (c as f64 - 4.0 - 0.2 * k as f64, r as f64 - 4.0);
                    (-(dx * dx + dy * dy) / (2.0 * (1.0 + 0.1 * k as f64))).exp() as f32
                })
            })
            .collect();
        let z: Vec<f64> = (0..nz).map(|k| 100.0 * k as f64).collect();
        let s = SplinePsf::build(&planes, &z, (4.5, 4.5), 0.0).unwrap();
        let mut out = PsfWindow::default();
        let mut sc = SplineScratch::default();
        let (x, y, zz) = (3.37, 4.81, 270.0);
        s.eval_window(x, y, zz, 0, 0, 7, 7, &mut out, &mut sc);
        // The value-only evaluation gives the same values, also on a window reaching outside the box.
        let mut vo = PsfWindow::default();
        s.eval_values(x, y, zz, 0, 0, 7, 7, &mut vo, &mut sc);
        assert_eq!(vo.v, out.v);
        // Columns 0 and 1 of this window lie left of the sampled box (u = c − 1.87): zero even in a buffer
        // that held other values.
        let (mut a, mut b) = (PsfWindow::default(), PsfWindow::default());
        b.v = vec![7.0; 81];
        s.eval_window(x, y, zz, -3, 2, 9, 9, &mut a, &mut sc);
        s.eval_values(x, y, zz, -3, 2, 9, 9, &mut b, &mut sc);
        assert_eq!(a.v, b.v);
        assert!((0..9).all(|r| a.v[9 * r] == 0.0 && a.v[9 * r + 1] == 0.0));
        assert!(a.v.iter().any(|&v| v > 0.0));
        let val = |x: f64, y: f64, z: f64, i: usize| {
            let mut o = PsfWindow::default();
            let mut sc = SplineScratch::default();
            s.eval_window(x, y, z, 0, 0, 7, 7, &mut o, &mut sc);
            f64::from(o.v[i])
        };
        // The evaluation rounds to f32 (≈ 6e-8 of values ≤ 1): steps of 3e-3 px and 1 nm keep the
        // difference quotients' rounding error below 2e-5 and 6e-8 and their truncation error below 2e-6
        // (a wrong sign or scale of a derivative misses by orders of magnitude more).
        let mut checked = 0;
        for i in 0..49 {
            let h = 3e-3;
            let fx = (val(x + h, y, zz, i) - val(x - h, y, zz, i)) / (2.0 * h);
            let fy = (val(x, y + h, zz, i) - val(x, y - h, zz, i)) / (2.0 * h);
            let fz = (val(x, y, zz + 1.0, i) - val(x, y, zz - 1.0, i)) / 2.0;
            assert!(
                (fx - f64::from(out.dx[i])).abs() < 5e-5,
                "dx {i}: {fx} vs {}",
                out.dx[i]
            );
            assert!(
                (fy - f64::from(out.dy[i])).abs() < 5e-5,
                "dy {i}: {fy} vs {}",
                out.dy[i]
            );
            assert!(
                (fz - f64::from(out.dz[i])).abs() < 3e-7,
                "dz {i}: {fz} vs {}",
                out.dz[i]
            );
            if out.v[i] > 1e-3 {
                checked += 1;
            }
        }
        assert!(checked > 10);
    }
}
