//! Single-precision least-squares kernel of the fixed-θ [`EllipticalGaussian`](super::EllipticalGaussian),
//! the hot loop of the Gaussian localisation pipeline and of `ckm fit-rois`.
//!
//! Written by hand (instead of making the generic kernel generic over the float type) because it is small
//! and it is where the time goes: per evaluation of a 9×9 window it computes 81 exponentials, five
//! Jacobian planes and 26 sums. Compared with the `f64` path it
//! * stores the pixel grid, data, residuals and Jacobian as `[f32; 8]` chunks, so one AVX2 instruction
//!   handles eight pixels (four in `f64`) and a 9×9 window is eleven chunks;
//! * uses an `f32` exponential ([`exp`], degree-7 polynomial, relative error < 3e-7) instead of the
//!   degree-12 `f64` one;
//! * never stores the background column of the Jacobian (it is 1): its entries of `JᵀJ` and `Jᵀr` are plane
//!   sums and the pixel count;
//! * keeps padding pixels (past `width·height`) at zero through a 0/1 mask folded into the exponential
//!   and the residual.
//!
//! Only the per-pixel arithmetic and the window sums are single precision: the lane sums are added in
//! `f64`, and the LM iteration, the damping, the Cholesky solves and the convergence tests are the shared
//! `f64` code ([`lm_loop`]). Rounding errors of ≈ 1e-7 relative in the gradient move the fitted
//! position by ≈ 1e-7 of its standard error (the minimum of χ² is where the gradient vanishes, and
//! its rounding error is that small relative to the gradient's statistical fluctuation); the tests
//! compare every fit with the `f64` path. No fused multiply–add is used, so the AVX2 instance and the
//! portable one give bit-identical results.

use super::{
    lm_loop, planes, start_point, Backend, EllipticalGaussian, Eval, FitOptions, FitPrecision,
    FitResult, Objective, SpotMoments, SINGLE_PRECISION_MIN_TOLERANCE,
};

/// Pixels per chunk (one AVX2 register of `f32`).
const L: usize = 8;

/// Largest window magnitude the single-precision kernel accepts (squared residuals summed over a
/// window stay far below `f32::MAX`).
const MAX_ABS_VALUE: f32 = 1e15;

/// Reusable single-precision buffers of the specialised kernels (pixel grid, mask, data, residuals,
/// Jacobian planes), sized on the first window of a given shape; opaque.
#[derive(Debug, Clone, Default)]
pub struct SingleScratch {
    width: usize,
    height: usize,
    /// Plane length: `width·height` rounded up to a multiple of [`L`].
    stride: usize,
    x: Vec<f32>,
    y: Vec<f32>,
    /// 1 inside the window, 0 in the padding.
    mask: Vec<f32>,
    /// 1 on the border ring whose mean is the initial background (every pixel of windows thinner
    /// than 3 px), else 0.
    ring: Vec<f32>,
    /// Number of ring pixels.
    ring_count: usize,
    data: Vec<f32>,
    resid: Vec<f32>,
    /// Planes ∂μ/∂x0, ∂μ/∂y0, ∂μ/∂σx, ∂μ/∂σy, ∂μ/∂A, `stride` each (∂μ/∂b = 1 is implicit).
    jac: Vec<f32>,
    /// Six planes of per-pixel terms of the standard errors.
    aux: Vec<f32>,
}

impl SingleScratch {
    /// Size the buffers for a `width × height` window (no-op if they already are).
    fn prepare(&mut self, width: usize, height: usize) {
        if self.width == width && self.height == height && !self.x.is_empty() {
            return;
        }
        let n = width * height;
        let stride = n.div_ceil(L) * L;
        self.width = width;
        self.height = height;
        self.stride = stride;
        self.x = vec![0.0; stride];
        self.y = vec![0.0; stride];
        self.mask = vec![0.0; stride];
        self.ring = vec![0.0; stride];
        let thin = width < 3 || height < 3;
        for i in 0..n {
            let (c, r) = (i % width, i / width);
            self.x[i] = c as f32 + 0.5;
            self.y[i] = r as f32 + 0.5;
            self.mask[i] = 1.0;
            if thin || c == 0 || r == 0 || c == width - 1 || r == height - 1 {
                self.ring[i] = 1.0;
            }
        }
        self.ring_count = self.ring.iter().filter(|&&v| v > 0.0).count();
        self.data = vec![0.0; stride];
        self.resid = vec![0.0; stride];
        self.jac = vec![0.0; 5 * stride];
        self.aux = vec![0.0; 6 * stride];
    }
}

/// `e^x` in single precision for the per-pixel kernel: `x = k·ln2 + r`, `|r| ≤ ln2/2` (Cody–Waite with the
/// Cephes split of ln 2), Taylor polynomial to `r⁷` (truncation < 3e-9), `2^k` from the exponent bits.
/// Relative error < 3e-7 on `[−87, 88]`; the argument is clamped to that range (so `e^−87 ≈ 1.6e−38`
/// instead of a subnormal).
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // 355/512 (9 significant bits, so k·LN2_HI is exact) and the remainder ln 2 − 355/512.
    const LN2_HI: f32 = 355.0 / 512.0;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2^23: adding it rounds to an integer that lands in the low mantissa bits.
    const SHIFT: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + SHIFT;
    let k = t - SHIFT;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let r2 = r * r;
    let r4 = r2 * r2;
    let p01 = 1.0 + r;
    let p23 = 0.5 + r * (1.0 / 6.0);
    let p45 = (1.0 / 24.0) + r * (1.0 / 120.0);
    let p67 = (1.0 / 720.0) + r * (1.0 / 5040.0);
    let p = (p01 + r2 * p23) + r4 * (p45 + r2 * p67);
    let ki = (t.to_bits() as i32).wrapping_sub(SHIFT.to_bits() as i32);
    p * f32::from_bits(((ki + 127) as u32) << 23)
}

/// Horizontal sum of eight `f32` lanes: pairwise in `f32` down to two, added in `f64`.
///
/// The accumulator passes through [`std::hint::black_box`]: otherwise LLVM's SLP vectoriser merges this
/// reduction tree into the accumulation loop and turns the 8-lane loop into 4-lane pieces with shuffles
/// (measured: 2× slower dot products). Only speed depends on it.
#[inline(always)]
fn hsum(acc: [f32; L]) -> f64 {
    let a = std::hint::black_box(acc);
    let (s0, s1) = ((a[0] + a[4]) + (a[2] + a[6]), (a[1] + a[5]) + (a[3] + a[7]));
    f64::from(s0) + f64::from(s1)
}

/// Dot product of two planes whose length is a multiple of [`L`]: lanes accumulated in `f32`, summed in
/// `f64`.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f64 {
    let mut acc = [0.0f32; L];
    for (ca, cb) in a.as_chunks::<L>().0.iter().zip(b.as_chunks::<L>().0) {
        for t in 0..L {
            acc[t] += ca[t] * cb[t];
        }
    }
    hsum(acc)
}

/// The moments of the initial guess ([`SpotMoments::of`], same definitions) from the data in `s`
/// (single-precision sums, vectorised).
#[inline(always)]
fn moments(s: &SingleScratch) -> SpotMoments {
    let m = s.stride;
    let (xs, ys, ms, rg, ds) = (
        &s.x[..m],
        &s.y[..m],
        &s.mask[..m],
        &s.ring[..m],
        &s.data[..m],
    );
    let mut peak = [f32::MIN; L];
    for (cd, cm) in ds.as_chunks::<L>().0.iter().zip(ms.as_chunks::<L>().0) {
        for t in 0..L {
            // Padding pixels count as −f32::MAX.
            let v = cd[t] * cm[t] + (cm[t] - 1.0) * f32::MAX;
            peak[t] = if v > peak[t] { v } else { peak[t] };
        }
    }
    let peak = std::hint::black_box(peak)
        .iter()
        .fold(f32::MIN, |a, &b| a.max(b));
    let background = dot(ds, rg) / s.ring_count as f64;
    let amplitude = (f64::from(peak) - background).max(1e-9 * (1.0 + background.abs()));
    let bg = background as f32;
    let mut acc = [[0.0f32; L]; 6];
    let chunks = xs.as_chunks::<L>().0.iter().zip(ys.as_chunks::<L>().0);
    for ((cx, cy), (cd, cm)) in chunks.zip(ds.as_chunks::<L>().0.iter().zip(ms.as_chunks::<L>().0))
    {
        for t in 0..L {
            let w = (cd[t] - bg).max(0.0) * cm[t];
            let (wx, wy) = (w * cx[t], w * cy[t]);
            acc[0][t] += w;
            acc[1][t] += wx;
            acc[2][t] += wy;
            acc[3][t] += wx * cx[t];
            acc[4][t] += wy * cy[t];
            acc[5][t] += wx * cy[t];
        }
    }
    let [m0, mx, my, mxx, myy, mxy] = std::hint::black_box(acc).map(hsum);
    let (x, y, mxx, myy, mxy) = if m0 > 0.0 {
        let (x, y) = (mx / m0, my / m0);
        (
            x,
            y,
            (mxx / m0 - x * x).max(0.0),
            (myy / m0 - y * y).max(0.0),
            mxy / m0 - x * y,
        )
    } else {
        (s.width as f64 * 0.5, s.height as f64 * 0.5, 0.0, 0.0, 0.0)
    };
    SpotMoments {
        x,
        y,
        amplitude,
        background,
        mxx,
        myy,
        mxy,
        mass: m0.max(0.0),
    }
}

/// The single-precision backend of [`EllipticalGaussian`] under least squares.
struct EllipticalLs<'a> {
    s: &'a mut SingleScratch,
    sin: f32,
    cos: f32,
    /// Pixels in the window.
    n: usize,
}

impl Backend<6> for EllipticalLs<'_> {
    #[inline(always)]
    fn evaluate(&mut self, p: &[f64; 6]) -> Option<f64> {
        let [x0, y0, sx, sy, a, b] = [
            p[0] as f32,
            p[1] as f32,
            p[2] as f32,
            p[3] as f32,
            p[4] as f32,
            p[5] as f32,
        ];
        let (s, c) = (self.sin, self.cos);
        let (ix2, iy2) = (1.0 / (sx * sx), 1.0 / (sy * sy));
        let (isx, isy) = (1.0 / sx, 1.0 / sy);
        let sc = &mut *self.s;
        let m = sc.stride;
        let (xs, ys, ms, ds) = (&sc.x[..m], &sc.y[..m], &sc.mask[..m], &sc.data[..m]);
        let rs = &mut sc.resid[..m];
        let [jx, jy, jsx, jsy, ja] = planes::<_, 5>(&mut sc.jac, m, m);
        let (jx, jy, jsx, jsy, ja) = (
            &mut jx[..m],
            &mut jy[..m],
            &mut jsx[..m],
            &mut jsy[..m],
            &mut ja[..m],
        );
        // One flat loop without reductions, which the compiler vectorises across pixels.
        for i in 0..m {
            let (dx, dy) = (xs[i] - x0, ys[i] - y0);
            let u = c * dx + s * dy;
            let v = c * dy - s * dx;
            let (uu, vv) = (u * ix2, v * iy2);
            let g = exp(-0.5 * (u * uu + v * vv)) * ms[i];
            let ag = a * g;
            let (t1, t2) = (ag * uu, ag * vv);
            rs[i] = (ag + (b - ds[i])) * ms[i];
            jx[i] = c * t1 - s * t2;
            jy[i] = s * t1 + c * t2;
            jsx[i] = t1 * u * isx;
            jsy[i] = t2 * v * isy;
            ja[i] = g;
        }
        let obj = dot(rs, rs);
        obj.is_finite().then_some(obj)
    }

    /// Two passes over the window, each accumulating 13 of the 26 distinct sums (`JᵀJ` of the five
    /// stored planes, their plane sums and `Jᵀr`) in registers: far fewer loads and loop iterations than
    /// 26 separate dot products.
    #[inline(always)]
    fn normal_equations(&mut self, out: &mut Eval<6>) -> bool {
        let sc = &*self.s;
        let m = sc.stride;
        let chunks = |k: usize| sc.jac[k * m..(k + 1) * m].as_chunks::<L>().0;
        let (jx, jy, jsx, jsy, ja) = (chunks(0), chunks(1), chunks(2), chunks(3), chunks(4));
        let r = sc.resid[..m].as_chunks::<L>().0;
        let nch = r.len();
        let (jx, jy, jsx, jsy, ja) = (&jx[..nch], &jy[..nch], &jsx[..nch], &jsy[..nch], &ja[..nch]);
        let mut p = [[0.0f32; L]; 13];
        for k in 0..nch {
            let (x, y, sx, sy, a, rr) = (&jx[k], &jy[k], &jsx[k], &jsy[k], &ja[k], &r[k]);
            for t in 0..L {
                p[0][t] += x[t] * x[t];
                p[1][t] += x[t] * y[t];
                p[2][t] += x[t] * sx[t];
                p[3][t] += x[t] * sy[t];
                p[4][t] += x[t] * a[t];
                p[5][t] += x[t];
                p[6][t] += x[t] * rr[t];
                p[7][t] += y[t] * y[t];
                p[8][t] += y[t] * sx[t];
                p[9][t] += y[t] * sy[t];
                p[10][t] += y[t] * a[t];
                p[11][t] += y[t];
                p[12][t] += y[t] * rr[t];
            }
        }
        let mut q = [[0.0f32; L]; 13];
        for k in 0..nch {
            let (sx, sy, a, rr) = (&jsx[k], &jsy[k], &ja[k], &r[k]);
            for t in 0..L {
                q[0][t] += sx[t] * sx[t];
                q[1][t] += sx[t] * sy[t];
                q[2][t] += sx[t] * a[t];
                q[3][t] += sx[t];
                q[4][t] += sx[t] * rr[t];
                q[5][t] += sy[t] * sy[t];
                q[6][t] += sy[t] * a[t];
                q[7][t] += sy[t];
                q[8][t] += sy[t] * rr[t];
                q[9][t] += a[t] * a[t];
                q[10][t] += a[t];
                q[11][t] += a[t] * rr[t];
                q[12][t] += rr[t];
            }
        }
        let p = std::hint::black_box(p).map(hsum);
        let q = std::hint::black_box(q).map(hsum);
        let (h, g) = (&mut out.h, &mut out.g);
        // Rows of H in parameter order x0, y0, σx, σy, A, b; the b column holds the plane sums.
        let upper = [
            (0, 0, p[0]),
            (0, 1, p[1]),
            (0, 2, p[2]),
            (0, 3, p[3]),
            (0, 4, p[4]),
            (0, 5, p[5]),
            (1, 1, p[7]),
            (1, 2, p[8]),
            (1, 3, p[9]),
            (1, 4, p[10]),
            (1, 5, p[11]),
            (2, 2, q[0]),
            (2, 3, q[1]),
            (2, 4, q[2]),
            (2, 5, q[3]),
            (3, 3, q[5]),
            (3, 4, q[6]),
            (3, 5, q[7]),
            (4, 4, q[9]),
            (4, 5, q[10]),
            (5, 5, self.n as f64),
        ];
        for (k, l, v) in upper {
            h[k][l] = v;
            h[l][k] = v;
        }
        *g = [p[6], p[12], q[4], q[8], q[11], q[12]];
        g.iter().all(|v| v.is_finite()) && h.iter().flatten().all(|v| v.is_finite())
    }

    /// As [`super::sandwich_std_errors`]: `se_k² = Σᵢ rᵢ²/(1 − hᵢ)·tₖᵢ²`, `tᵢ = (JᵀJ)⁻¹Jᵢ`, `hᵢ = Jᵢᵀtᵢ`.
    /// Plane by plane (each pass a flat loop over the pixels, which vectorises; a per-pixel 6×6
    /// product does not): six planes `t_k`, the leverage plane, then six weighted sums.
    #[inline(always)]
    fn sandwich_std_errors(&mut self, h: &[[f64; 6]; 6]) -> Option<[f64; 6]> {
        let inv = crate::util::linalg::inverse(h)?;
        let sc = &mut *self.s;
        let m = sc.stride;
        let (jac, ms) = (&sc.jac[..5 * m], &sc.mask[..m]);
        let (j0, j1, j2) = (&jac[..m], &jac[m..2 * m], &jac[2 * m..3 * m]);
        let (j3, j4) = (&jac[3 * m..4 * m], &jac[4 * m..5 * m]);
        let [t0, t1, t2, t3, t4, t5] = planes::<_, 6>(&mut sc.aux, m, m);
        let mut ts: [&mut [f32]; 6] = [t0, t1, t2, t3, t4, t5];
        for (row, tk) in inv.iter().zip(ts.iter_mut()) {
            let c = [
                row[0] as f32,
                row[1] as f32,
                row[2] as f32,
                row[3] as f32,
                row[4] as f32,
                row[5] as f32,
            ];
            let tk = &mut tk[..m];
            for i in 0..m {
                tk[i] = ((c[0] * j0[i] + c[1] * j1[i]) + (c[2] * j2[i] + c[3] * j3[i]))
                    + (c[4] * j4[i] + c[5] * ms[i]);
            }
        }
        let [t0, t1, t2, t3, t4, t5] = ts;
        let (t0, t1, t2) = (&t0[..m], &t1[..m], &t2[..m]);
        let (t3, t4, t5) = (&t3[..m], &t4[..m], &t5[..m]);
        // The weights w = r²/(1 − h) go into the residual plane (the fit is over).
        let w = &mut sc.resid[..m];
        for i in 0..m {
            let lev = ((j0[i] * t0[i] + j1[i] * t1[i]) + (j2[i] * t2[i] + j3[i] * t3[i]))
                + (j4[i] * t4[i] + ms[i] * t5[i]);
            w[i] = w[i] * w[i] / (1.0 - lev).max(1e-9);
        }
        let w = &*w;
        let mut se = [0.0f64; 6];
        for (e, t) in se.iter_mut().zip([t0, t1, t2, t3, t4, t5]) {
            let mut acc = [0.0f32; L];
            for (cw, ct) in w.as_chunks::<L>().0.iter().zip(t.as_chunks::<L>().0) {
                for q in 0..L {
                    acc[q] += cw[q] * ct[q] * ct[q];
                }
            }
            *e = hsum(acc).sqrt();
        }
        se.iter().all(|v| v.is_finite()).then_some(se)
    }
}

/// The fit of [`EllipticalGaussian::fit_single_precision`](super::FitModel::fit_single_precision):
/// `None` when `opts` or the window need the `f64` path (see [`FitPrecision::Auto`]).
#[inline(always)]
pub(crate) fn fit_elliptical(
    model: &EllipticalGaussian,
    opts: &FitOptions,
    s: &mut SingleScratch,
    window: &[f32],
    width: usize,
    height: usize,
    init: Option<&[f64; 6]>,
) -> Option<FitResult<6>> {
    if opts.precision != FitPrecision::Auto
        || opts.objective != Objective::LeastSquares
        || opts.tolerance < SINGLE_PRECISION_MIN_TOLERANCE
        || window.iter().any(|v| v.abs() > MAX_ABS_VALUE)
    {
        return None;
    }
    s.prepare(width, height);
    s.data[..window.len()].copy_from_slice(window);
    let n = window.len();
    let guess = || model.guess_from_moments(&moments(s), width, height);
    let p = match start_point(model, init, guess, width, height, opts.objective) {
        Some(p) => p,
        None => return Some(FitResult::invalid()),
    };
    let (sin, cos) = model.sin_cos();
    let mut backend = EllipticalLs {
        s,
        sin: sin as f32,
        cos: cos as f32,
        n,
    };
    Some(lm_loop(model, opts, &mut backend, p, width, height, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::fit::gaussian::{benchmark_windows, Fitter};
    use crate::localize::fit::FitStatus;

    /// Fits in single precision agree with the `f64` path on photon-noise spots (several orientations,
    /// square and oblong windows, with and without a starting point): same status, positions and widths
    /// within a small fraction of their standard errors, the same standard errors and χ².
    #[test]
    fn single_precision_matches_double_precision() {
        let mut worst_pos = 0.0f64;
        let mut worst_other = 0.0f64;
        let mut worst_se = 0.0f64;
        let (mut fits, mut status_diff) = (0usize, 0usize);
        for (theta, size) in [(0.5, 9), (0.0, 7), (-1.1, 11), (0.3, 13)] {
            let model = EllipticalGaussian::new(theta).expect("valid θ");
            let auto = FitOptions::default();
            let double = FitOptions {
                precision: FitPrecision::Double,
                ..FitOptions::default()
            };
            let mut fa = Fitter::new(model, auto).expect("options");
            let mut fd = Fitter::new(model, double).expect("options");
            let count = 1500;
            let (windows, _) = benchmark_windows(&model, size, count, 40 + size as u64);
            for (k, w) in windows.chunks_exact(size * size).enumerate() {
                // Every third fit from a given start, as the localiser does; oblong windows by cropping.
                let (ww, wh, win): (usize, usize, Vec<f32>) = if k % 4 == 3 {
                    let rows = size - 2;
                    (size, rows, w[size..size * (rows + 1)].to_vec())
                } else {
                    (size, size, w.to_vec())
                };
                let init = [
                    ww as f64 * 0.5 + 0.2,
                    wh as f64 * 0.5 - 0.1,
                    1.2,
                    1.4,
                    100.0,
                    8.0,
                ];
                let init = (k % 3 == 0).then_some(&init);
                let a = fa.fit(&win, ww, wh, init);
                let d = fd.fit(&win, ww, wh, init);
                fits += 1;
                if a.status != d.status {
                    status_diff += 1;
                    continue;
                }
                if d.status != FitStatus::Converged {
                    continue;
                }
                for q in 0..6 {
                    let rel = (a.params[q] - d.params[q]).abs() / d.std_errors[q];
                    if q < 2 {
                        worst_pos = worst_pos.max(rel);
                    } else {
                        worst_other = worst_other.max(rel);
                    }
                    let se = (a.std_errors[q] - d.std_errors[q]).abs() / d.std_errors[q];
                    worst_se = worst_se.max(se);
                }
                assert!(
                    (a.chi2 - d.chi2).abs() <= 1e-5 * d.chi2,
                    "χ² {} vs {}",
                    a.chi2,
                    d.chi2
                );
            }
        }
        eprintln!(
            "{fits} fits: status differs {status_diff}, worst |Δposition|/se {worst_pos:.2e}, \
             other parameters {worst_other:.2e}, standard errors {worst_se:.2e} (relative)"
        );
        assert!(
            status_diff * 1000 <= fits,
            "{status_diff} of {fits} statuses differ"
        );
        assert!(worst_pos < 0.01, "positions differ by {worst_pos} se");
        assert!(
            worst_other < 0.02,
            "widths/amplitude/background differ by {worst_other} se"
        );
        assert!(
            worst_se < 0.01,
            "standard errors differ by {worst_se} (relative)"
        );
    }

    /// The vectorised single-precision moments equal [`SpotMoments::of`] (thin, square and oblong
    /// windows, negative and empty windows).
    #[test]
    fn moments_match_the_double_precision_ones() {
        let model = EllipticalGaussian::new(0.5).expect("valid θ");
        let (windows, _) = benchmark_windows(&model, 9, 20, 8);
        let mut s = SingleScratch::default();
        let mut cases: Vec<(usize, usize, Vec<f32>)> = windows
            .chunks_exact(81)
            .map(|w| (9, 9, w.to_vec()))
            .collect();
        cases.push((9, 7, windows[9..72].to_vec()));
        cases.push((2, 9, (0..18).map(|i| (i * 7 % 5) as f32).collect()));
        cases.push((5, 5, vec![-3.0; 25]));
        cases.push((4, 4, vec![0.0; 16]));
        for (w, h, win) in cases {
            s.prepare(w, h);
            s.data[..win.len()].copy_from_slice(&win);
            let a = moments(&s);
            let b = SpotMoments::of(&win, w, h);
            let close = |p: f64, q: f64| (p - q).abs() <= 1e-5 * (1.0 + q.abs());
            assert!(
                close(a.x, b.x) && close(a.y, b.y),
                "{w}×{h}: {a:?} vs {b:?}"
            );
            assert!(close(a.amplitude, b.amplitude) && close(a.background, b.background));
            assert!(close(a.mxx, b.mxx) && close(a.myy, b.myy) && close(a.mxy, b.mxy));
            assert!(close(a.mass, b.mass), "{w}×{h}: {a:?} vs {b:?}");
        }
    }

    /// `FitPrecision::Auto` falls back to `f64` where single precision cannot serve: tolerances below
    /// 1e-6, Poisson MLE, huge values (which overflow `f32` sums) — so those fits still converge.
    #[test]
    fn falls_back_to_double_precision_when_needed() {
        let model = EllipticalGaussian::new(0.5).expect("valid θ");
        let (windows, truth) = benchmark_windows(&model, 9, 1, 3);
        let tight = FitOptions {
            tolerance: 1e-14,
            max_iterations: 200,
            ..FitOptions::default()
        };
        let mut f = Fitter::new(model, tight).expect("options");
        let r = f.fit(&windows, 9, 9, None);
        assert_eq!(r.status, FitStatus::Converged);
        assert!((r.params[0] - truth[0].0).abs() < 0.2);
        // Scaled by 1e17: f32 squares would overflow; the f64 path fits the same spot.
        let big: Vec<f32> = windows.iter().map(|v| v * 1e17).collect();
        let mut f = Fitter::new(model, FitOptions::default()).expect("options");
        let rb = f.fit(&big, 9, 9, None);
        let rs = f.fit(&windows, 9, 9, None);
        assert_eq!(rb.status, FitStatus::Converged);
        assert!(
            (rb.params[0] - rs.params[0]).abs() < 1e-4,
            "{rb:?} vs {rs:?}"
        );
    }

    /// The `f32` exponential against the C library's `f64` one over its whole range.
    #[test]
    fn exp_is_accurate_to_single_precision() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let want = f64::from(x).exp();
            let got = f64::from(exp(x));
            worst = worst.max(((got - want) / want).abs());
            x += 0.001_37;
        }
        assert!(worst < 3e-7, "worst relative error {worst:e}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1000.0) > 0.0 && exp(-1000.0) < 1e-37);
        assert!(exp(1000.0).is_finite());
    }
}
