//! The vectorised per-pixel sums of the joint fit: the objective (half deviance), its gradient and Fisher
//! matrix, the PSF-scale score's sums, the data's own sums (counts, `d ln d`, `ln d!`), in fixed lane order
//! so that every instruction-set instance gives the same bits.

use std::sync::OnceLock;

use crate::profile::spline::PsfWindow;
use crate::util::fastmath;

/// Four lanes of `f64`: the per-pixel sums below are written as operations on these (each a 4-wide
/// vector instruction after inlining), because LLVM's loop vectoriser does not reorder floating-point
/// reductions and its SLP vectoriser only packs small, fully unrolled bodies (a fused per-pixel loop with
/// lane arrays stayed scalar, measured).
pub(super) type F4 = [f64; 4];

/// Lane-wise `acc += a`.
#[inline(always)]
pub(super) fn add4(acc: &mut F4, a: F4) {
    for l in 0..4 {
        acc[l] += a[l];
    }
}

/// Sum of the lanes (fixed order).
#[inline(always)]
pub(super) fn hsum4(x: F4) -> f64 {
    (x[0] + x[2]) + (x[1] + x[3])
}

/// Floor of `d'/μ` inside the logarithm of [`half_dev32`] (so that `d' = 0` gives `0 · ln(floor) = 0`).
pub(super) const HALF_DEV_TINY: f32 = 1e-30;

/// One pixel's half Poisson deviance `μ − d' + d' ln(d'/μ)` in `f32` (`w` = 1/μ): the objective's
/// per-pixel term. It differs from `μ − d' ln μ` by `d' ln d' − d'`, a constant of the data, so fits and
/// likelihood-ratio comparisons are unchanged; but its terms are ≈ 0.5 instead of ≈ d' ln d', so single
/// precision (8 lanes, no division in the logarithm) keeps the sums within ≈ 1e-4 where they are compared
/// at 1e-3 (`d'·w` carries ≤ 1 ulp: an absolute error ≤ 1.2e-7 · d' per term, random across pixels).
#[inline(always)]
pub(super) fn half_dev32(mu: f32, d: f32, w: f32) -> f32 {
    (mu - d) + d * fastmath::ln_f32((d * w).max(HALF_DEV_TINY))
}

/// [`half_dev32`] in `f64` (the pixels after the last whole 8-pixel chunk).
#[inline(always)]
pub(super) fn half_dev64(mu: f64, d: f64, w: f64) -> f64 {
    (mu - d) + d * fastmath::ln((d * w).max(1e-300))
}

/// The objective of one channel without derivatives: `Σ μ − d' + d' ln(d'/μ)`, `μ = max(nf·v + b + add,
/// 1e-9)`, summed exactly as [`fisher_sums`] sums it (the same terms into the same lanes: equal bit for bit).
#[inline(always)]
pub(super) fn nll_sum(
    v: &[f32],
    [dd, add]: [&[f64]; 2],
    [dd32, add32]: [&[f32]; 2],
    nf: f64,
    b: f64,
) -> f64 {
    let n = v
        .len()
        .min(dd.len())
        .min(add.len())
        .min(dd32.len())
        .min(add32.len());
    let (nf32, b32) = (nf as f32, b as f32);
    let mut acc = [0.0f64; 4];
    let m = n / 8;
    let (vc, dc, ac) = (
        &v.as_chunks::<8>().0[..m],
        &dd32.as_chunks::<8>().0[..m],
        &add32.as_chunks::<8>().0[..m],
    );
    for ((v, d), a) in vc.iter().zip(dc).zip(ac) {
        let mut t = [0.0f32; 8];
        for l in 0..8 {
            let mu = (nf32 * v[l] + b32 + a[l]).max(1e-9);
            t[l] = half_dev32(mu, d[l], 1.0 / mu);
        }
        for half in 0..2 {
            for l in 0..4 {
                acc[l] += f64::from(t[4 * half + l]);
            }
        }
    }
    for k in 8 * m..n {
        let mu = (nf * f64::from(v[k]) + b + add[k]).max(1e-9);
        acc[0] += half_dev64(mu, dd[k], 1.0 / mu);
    }
    hsum4(acc)
}

/// Eight lanes of `f32` (one AVX2 register): the gradient and Fisher sums of [`fisher_sums`].
pub(super) type F8 = [f32; 8];

/// Lane-wise `a·b`.
#[inline(always)]
pub(super) fn mul8(a: F8, b: F8) -> F8 {
    let mut o = [0.0; 8];
    for l in 0..8 {
        o[l] = a[l] * b[l];
    }
    o
}

/// Lane-wise `acc += a·b`.
#[inline(always)]
pub(super) fn mac8(acc: &mut F8, a: F8, b: F8) {
    for l in 0..8 {
        acc[l] += a[l] * b[l];
    }
}

/// Lane-wise `acc += a`.
#[inline(always)]
pub(super) fn add8(acc: &mut F8, a: F8) {
    for l in 0..8 {
        acc[l] += a[l];
    }
}

/// Sum of the lanes in `f64` (fixed order).
#[inline(always)]
pub(super) fn hsum8(x: F8) -> f64 {
    let x = x.map(f64::from);
    ((x[0] + x[4]) + (x[2] + x[6])) + ((x[1] + x[5]) + (x[3] + x[7]))
}

/// One channel's objective `Σ μ − d' + d' ln(d'/μ)` (see [`half_dev32`]), `G = Σ (1 − d'/μ) r` and the
/// upper triangle (row by row) of `S = Σ r rᵀ/μ` for `r = (∂P/∂x, ∂P/∂y, ∂P/∂z, P, 1)` over the first `n` pixels (see
/// [`JointFitter::evaluate`]), in 8-pixel chunks, then the tail (< 8 pixels) in `f64`; the AVX2 kernel
/// ([`fisher_chunks_avx2`]) when the CPU has it, with bit-identical results.
///
/// The objective's terms in `f32` (≈ 0.5 each), summed in `f64` lanes (the fit compares values that differ
/// by 1e-3); `G` and `S` in `f32` lanes (8 per AVX2 instruction): each lane sums ≈ n/8 terms, so the relative
/// rounding of `S` is ≈ 1e-6 and that of `G` ≈ 1e-7·√n of its noise scale `√S`, below 1e-4 σ for the
/// step and the CRLB.
#[inline(always)]
pub(super) fn fisher_sums(
    ps: &PsfWindow,
    dd: [&[f64]; 2],
    dd32: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> (f64, [f64; 5], [f64; 15]) {
    #[cfg(target_arch = "x86_64")]
    if crate::util::simd::simd_active() {
        #[allow(unsafe_code)]
        // SAFETY: `simd_active()` is true only on CPUs with AVX2 and FMA.
        let lanes = unsafe { fisher_chunks_avx2(ps, dd32, nf, b, n) };
        return fisher_tail(ps, dd, nf, b, n, lanes);
    }
    let lanes = fisher_chunks(ps, dd32, nf, b, n);
    fisher_tail(ps, dd, nf, b, n, lanes)
}

/// Lane accumulators of [`fisher_sums`] over its whole 8-pixel chunks: the objective (4 × f64), `G`
/// (5 × 8 f32) and `S` (15 × 8 f32).
pub(super) type FisherLanes = ([f64; 4], [F8; 5], [F8; 15]);

/// The chunks of [`fisher_sums`], portable (the lane arrays vectorise partly).
#[inline(always)]
pub(super) fn fisher_chunks(
    ps: &PsfWindow,
    [dd32, add32]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> FisherLanes {
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let (dd32, add32) = (&dd32[..n], &add32[..n]);
    let mut nll = [0.0f64; 4];
    let mut g = [[0.0f32; 8]; 5];
    let mut h = [[0.0f32; 8]; 15];
    let (vc, _) = v.as_chunks::<8>();
    let m = vc.len();
    let (xc, yc, zc) = (
        &vx.as_chunks::<8>().0[..m],
        &vy.as_chunks::<8>().0[..m],
        &vz.as_chunks::<8>().0[..m],
    );
    let (dc32, ac32) = (
        &dd32.as_chunks::<8>().0[..m],
        &add32.as_chunks::<8>().0[..m],
    );
    let (nf32, b32) = (nf as f32, b as f32);
    for j in 0..m {
        let (v, x, y, z) = (vc[j], xc[j], yc[j], zc[j]);
        let (d32, a32) = (dc32[j], ac32[j]);
        let mut w = [0.0f32; 8];
        let mut gi = [0.0f32; 8];
        let mut t = [0.0f32; 8];
        for l in 0..8 {
            let mu = (nf32 * v[l] + b32 + a32[l]).max(1e-9);
            w[l] = 1.0 / mu;
            gi[l] = 1.0 - d32[l] * w[l];
            t[l] = half_dev32(mu, d32[l], w[l]);
        }
        for half in 0..2 {
            for l in 0..4 {
                nll[l] += f64::from(t[4 * half + l]);
            }
        }
        mac8(&mut g[0], gi, x);
        mac8(&mut g[1], gi, y);
        mac8(&mut g[2], gi, z);
        mac8(&mut g[3], gi, v);
        add8(&mut g[4], gi);
        let (wx, wy, wz, wv) = (mul8(w, x), mul8(w, y), mul8(w, z), mul8(w, v));
        mac8(&mut h[0], wx, x);
        mac8(&mut h[1], wx, y);
        mac8(&mut h[2], wx, z);
        mac8(&mut h[3], wx, v);
        add8(&mut h[4], wx);
        mac8(&mut h[5], wy, y);
        mac8(&mut h[6], wy, z);
        mac8(&mut h[7], wy, v);
        add8(&mut h[8], wy);
        mac8(&mut h[9], wz, z);
        mac8(&mut h[10], wz, v);
        add8(&mut h[11], wz);
        mac8(&mut h[12], wv, v);
        add8(&mut h[13], wv);
        add8(&mut h[14], w);
    }
    (nll, g, h)
}

/// [`fisher_chunks`] with AVX2 intrinsics, written by hand because the compiler's vectorisation of the
/// portable lane arrays (then mixed `f64`/`f32` with the inlined `f64` `ln`) came out as 2-lane and scalar
/// code with shuffles (≈ 20 cycles per pixel, a third of a fit). The same operations in the same order on the same
/// lanes, without fused multiply–adds: the lanes equal the portable ones bit for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
pub(super) fn fisher_chunks_avx2(
    ps: &PsfWindow,
    [dd32, add32]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> FisherLanes {
    use std::arch::x86_64::*;
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let (dd32, add32) = (&dd32[..n], &add32[..n]);
    let m = n / 8;
    let mut nll = _mm256_setzero_pd();
    let mut g = [_mm256_setzero_ps(); 5];
    let mut h = [_mm256_setzero_ps(); 15];
    let (nf8, b8) = (_mm256_set1_ps(nf as f32), _mm256_set1_ps(b as f32));
    let (one8, tiny8) = (_mm256_set1_ps(1.0), _mm256_set1_ps(HALF_DEV_TINY));
    let mac =
        |acc: &mut __m256, a: __m256, b: __m256| *acc = _mm256_add_ps(*acc, _mm256_mul_ps(a, b));
    for j in 0..m {
        let o = 8 * j;
        // SAFETY: o + 8 ≤ 8·m ≤ n, and every slice has length n (sliced above).
        let (v8, x8, y8, z8, d8, a8) = unsafe {
            (
                _mm256_loadu_ps(v.as_ptr().add(o)),
                _mm256_loadu_ps(vx.as_ptr().add(o)),
                _mm256_loadu_ps(vy.as_ptr().add(o)),
                _mm256_loadu_ps(vz.as_ptr().add(o)),
                _mm256_loadu_ps(dd32.as_ptr().add(o)),
                _mm256_loadu_ps(add32.as_ptr().add(o)),
            )
        };
        let (mu8, w, dw) = weights8(v8, a8, d8, nf8, b8);
        let gi = _mm256_sub_ps(one8, dw);
        // The half-deviance terms (see `half_dev32`), summed in f64.
        let t = _mm256_add_ps(
            _mm256_sub_ps(mu8, d8),
            _mm256_mul_ps(d8, fastmath::ln_f32_avx2(_mm256_max_ps(dw, tiny8))),
        );
        nll = _mm256_add_pd(nll, _mm256_cvtps_pd(_mm256_castps256_ps128(t)));
        nll = _mm256_add_pd(nll, _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(t)));
        mac(&mut g[0], gi, x8);
        mac(&mut g[1], gi, y8);
        mac(&mut g[2], gi, z8);
        mac(&mut g[3], gi, v8);
        g[4] = _mm256_add_ps(g[4], gi);
        let (wx, wy, wz, wv) = (
            _mm256_mul_ps(w, x8),
            _mm256_mul_ps(w, y8),
            _mm256_mul_ps(w, z8),
            _mm256_mul_ps(w, v8),
        );
        mac(&mut h[0], wx, x8);
        mac(&mut h[1], wx, y8);
        mac(&mut h[2], wx, z8);
        mac(&mut h[3], wx, v8);
        h[4] = _mm256_add_ps(h[4], wx);
        mac(&mut h[5], wy, y8);
        mac(&mut h[6], wy, z8);
        mac(&mut h[7], wy, v8);
        h[8] = _mm256_add_ps(h[8], wy);
        mac(&mut h[9], wz, z8);
        mac(&mut h[10], wz, v8);
        h[11] = _mm256_add_ps(h[11], wz);
        mac(&mut h[12], wv, v8);
        h[13] = _mm256_add_ps(h[13], wv);
        h[14] = _mm256_add_ps(h[14], w);
    }
    let mut out: FisherLanes = ([0.0; 4], [[0.0; 8]; 5], [[0.0; 8]; 15]);
    // SAFETY: each destination is an array of exactly the stored lanes (4 f64, 8 f32).
    unsafe {
        _mm256_storeu_pd(out.0.as_mut_ptr(), nll);
        for (o, x) in out.1.iter_mut().zip(&g) {
            _mm256_storeu_ps(o.as_mut_ptr(), *x);
        }
        for (o, x) in out.2.iter_mut().zip(&h) {
            _mm256_storeu_ps(o.as_mut_ptr(), *x);
        }
    }
    out
}

/// One 8-pixel chunk's model `μ = max(nf·v + b + a, 1e-9)`, weight `w = 1/μ` and `d'·w` (the AVX2 kernels
/// [`fisher_chunks_avx2`] and [`shape_chunks_avx2`]; the portable loops do the same per lane).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) fn weights8(
    v8: std::arch::x86_64::__m256,
    a8: std::arch::x86_64::__m256,
    d8: std::arch::x86_64::__m256,
    nf8: std::arch::x86_64::__m256,
    b8: std::arch::x86_64::__m256,
) -> (
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
) {
    use std::arch::x86_64::*;
    let mu8 = _mm256_max_ps(
        _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(nf8, v8), b8), a8),
        _mm256_set1_ps(1e-9),
    );
    let w = _mm256_div_ps(_mm256_set1_ps(1.0), mu8);
    (mu8, w, _mm256_mul_ps(d8, w))
}

/// The end of [`fisher_sums`]: the lane sums, plus the last `n mod 8` pixels in `f64`.
#[inline(always)]
pub(super) fn fisher_tail(
    ps: &PsfWindow,
    [dd, add]: [&[f64]; 2],
    nf: f64,
    b: f64,
    n: usize,
    (mut nll, g, h): FisherLanes,
) -> (f64, [f64; 5], [f64; 15]) {
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let mut sr = [0.0f64; 15];
    for (o, x) in sr.iter_mut().zip(&h) {
        *o = hsum8(*x);
    }
    let mut gr = [0.0f64; 5];
    for (o, x) in gr.iter_mut().zip(&g) {
        *o = hsum8(*x);
    }
    for k in n - n % 8..n {
        let mu = (nf * f64::from(v[k]) + b + add[k]).max(1e-9);
        let d = dd[k];
        let w = 1.0 / mu;
        nll[0] += half_dev64(mu, d, w);
        let gi = 1.0 - d * w;
        let r = [vx[k], vy[k], vz[k], v[k], 1.0].map(f64::from);
        let mut q = 0;
        for i in 0..5 {
            gr[i] += gi * r[i];
            let wi = w * r[i];
            for j in i..5 {
                sr[q] += wi * r[j];
                q += 1;
            }
        }
    }
    (hsum4(nll), gr, sr)
}

/// One channel's sums of the PSF-scale test ([`JointFitter::shape_score`]) over the first `n` pixels:
/// with `u = oₓ ∂P/∂x + o_y ∂P/∂y` (the offsets `o` of the pixel centres from the image centre, px),
/// `Σ (1 − d'/μ) u`, `Σ u²/μ` and `Σ u r/μ` for `r = (∂P/∂x, ∂P/∂y, ∂P/∂z, P, 1)`; `f32` lanes over whole
/// 8-pixel chunks (as [`fisher_sums`]), the tail in `f64`.
#[inline(always)]
pub(super) fn shape_sums(
    ps: &PsfWindow,
    [dd, add]: [&[f64]; 2],
    [dd32, add32]: [&[f32]; 2],
    [ox, oy]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> (f64, f64, [f64; 5]) {
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let (dd32, add32, ox, oy) = (&dd32[..n], &add32[..n], &ox[..n], &oy[..n]);
    let m = n / 8;
    #[cfg(target_arch = "x86_64")]
    let lanes = if crate::util::simd::simd_active() {
        #[allow(unsafe_code)]
        // SAFETY: `simd_active()` is true only on CPUs with AVX2 and FMA.
        unsafe {
            shape_chunks_avx2(ps, [dd32, add32], [ox, oy], nf, b, n)
        }
    } else {
        shape_chunks(ps, [dd32, add32], [ox, oy], nf, b, n)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let lanes = shape_chunks(ps, [dd32, add32], [ox, oy], nf, b, n);
    let (gu, suu, sur) = lanes;
    let (mut g, mut q) = (hsum8(gu), hsum8(suu));
    let mut r = sur.map(hsum8);
    for k in 8 * m..n {
        let mu = (nf * f64::from(v[k]) + b + add[k]).max(1e-9);
        let w = 1.0 / mu;
        let (x, y) = (f64::from(vx[k]), f64::from(vy[k]));
        let u = f64::from(ox[k]) * x + f64::from(oy[k]) * y;
        g += (1.0 - dd[k] * w) * u;
        let wu = w * u;
        q += wu * u;
        for (o, t) in r
            .iter_mut()
            .zip([x, y, f64::from(vz[k]), f64::from(v[k]), 1.0])
        {
            *o += wu * t;
        }
    }
    (g, q, r)
}

/// Lane accumulators of [`shape_sums`] over the whole 8-pixel chunks: `Σ (1 − d'/μ) u`, `Σ u²/μ`, `Σ u r/μ`.
pub(super) type ShapeLanes = (F8, F8, [F8; 5]);

/// The chunks of [`shape_sums`], portable.
#[inline(always)]
pub(super) fn shape_chunks(
    ps: &PsfWindow,
    [dd32, add32]: [&[f32]; 2],
    [ox, oy]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> ShapeLanes {
    let m = n / 8;
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    fn chunks(x: &[f32], m: usize) -> &[F8] {
        &x.as_chunks::<8>().0[..m]
    }
    let ch = |x| chunks(x, m);
    let (vc, xc, yc, zc) = (ch(v), ch(vx), ch(vy), ch(vz));
    let (dc, ac, oxc, oyc) = (ch(dd32), ch(add32), ch(ox), ch(oy));
    let (nf32, b32) = (nf as f32, b as f32);
    let (mut gu, mut suu) = ([0.0f32; 8], [0.0f32; 8]);
    let mut sur = [[0.0f32; 8]; 5];
    for j in 0..m {
        let (mut wu, mut gi, mut u) = ([0.0f32; 8], [0.0f32; 8], [0.0f32; 8]);
        for l in 0..8 {
            let mu = (nf32 * vc[j][l] + b32 + ac[j][l]).max(1e-9);
            let w = 1.0 / mu;
            gi[l] = 1.0 - dc[j][l] * w;
            u[l] = oxc[j][l] * xc[j][l] + oyc[j][l] * yc[j][l];
            wu[l] = w * u[l];
        }
        mac8(&mut gu, gi, u);
        mac8(&mut suu, wu, u);
        mac8(&mut sur[0], wu, xc[j]);
        mac8(&mut sur[1], wu, yc[j]);
        mac8(&mut sur[2], wu, zc[j]);
        mac8(&mut sur[3], wu, vc[j]);
        add8(&mut sur[4], wu);
    }
    (gu, suu, sur)
}

/// [`shape_chunks`] with AVX2 intrinsics (as [`fisher_chunks_avx2`]: the same operations in the same order
/// on the same lanes, no fused multiply–adds, so the lanes equal the portable ones bit for bit).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
pub(super) fn shape_chunks_avx2(
    ps: &PsfWindow,
    [dd32, add32]: [&[f32]; 2],
    [ox, oy]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> ShapeLanes {
    use std::arch::x86_64::*;
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let (dd32, add32, ox, oy) = (&dd32[..n], &add32[..n], &ox[..n], &oy[..n]);
    let m = n / 8;
    let (mut gu, mut suu) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let mut sur = [_mm256_setzero_ps(); 5];
    let (nf8, b8) = (_mm256_set1_ps(nf as f32), _mm256_set1_ps(b as f32));
    let one8 = _mm256_set1_ps(1.0);
    let mac =
        |acc: &mut __m256, a: __m256, b: __m256| *acc = _mm256_add_ps(*acc, _mm256_mul_ps(a, b));
    for j in 0..m {
        let o = 8 * j;
        // SAFETY: o + 8 ≤ 8·m ≤ n, and every slice has length n (sliced above).
        let (v8, x8, y8, z8, d8, a8, ox8, oy8) = unsafe {
            (
                _mm256_loadu_ps(v.as_ptr().add(o)),
                _mm256_loadu_ps(vx.as_ptr().add(o)),
                _mm256_loadu_ps(vy.as_ptr().add(o)),
                _mm256_loadu_ps(vz.as_ptr().add(o)),
                _mm256_loadu_ps(dd32.as_ptr().add(o)),
                _mm256_loadu_ps(add32.as_ptr().add(o)),
                _mm256_loadu_ps(ox.as_ptr().add(o)),
                _mm256_loadu_ps(oy.as_ptr().add(o)),
            )
        };
        let (_, w, dw) = weights8(v8, a8, d8, nf8, b8);
        let gi = _mm256_sub_ps(one8, dw);
        let u = _mm256_add_ps(_mm256_mul_ps(ox8, x8), _mm256_mul_ps(oy8, y8));
        let wu = _mm256_mul_ps(w, u);
        mac(&mut gu, gi, u);
        mac(&mut suu, wu, u);
        mac(&mut sur[0], wu, x8);
        mac(&mut sur[1], wu, y8);
        mac(&mut sur[2], wu, z8);
        mac(&mut sur[3], wu, v8);
        sur[4] = _mm256_add_ps(sur[4], wu);
    }
    let mut out: ShapeLanes = ([0.0; 8], [0.0; 8], [[0.0; 8]; 5]);
    // SAFETY: each destination is an array of exactly 8 f32 lanes.
    unsafe {
        _mm256_storeu_ps(out.0.as_mut_ptr(), gu);
        _mm256_storeu_ps(out.1.as_mut_ptr(), suu);
        for (o, x) in out.2.iter_mut().zip(&sur) {
            _mm256_storeu_ps(o.as_mut_ptr(), *x);
        }
    }
    out
}

/// `Σ d − a + var` over the pixels, in four lanes (vectorises; fixed order), the tail in lane 0.
#[inline(always)]
pub(super) fn excess_sum(dd: &[f64], add: &[f64], var: f64) -> f64 {
    let n = dd.len().min(add.len());
    let mut acc = [0.0f64; 4];
    let (dc, dt) = dd[..n].as_chunks::<4>();
    let (ac, at) = add[..n].as_chunks::<4>();
    for (d, a) in dc.iter().zip(ac) {
        for l in 0..4 {
            acc[l] += d[l] - a[l] + var;
        }
    }
    for (d, a) in dt.iter().zip(at) {
        acc[0] += d - a + var;
    }
    hsum4(acc)
}

/// `Σ x` in four lanes (vectorises; fixed order), the tail in lane 0.
#[inline(always)]
pub(super) fn lane_sum(x: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let (xc, xt) = x.as_chunks::<4>();
    for q in xc {
        add4(&mut acc, *q);
    }
    for &q in xt {
        acc[0] += q;
    }
    hsum4(acc)
}

/// `Σ d`, `Σ d ln d` and `Σ ln d!` of a window's data `d = dd · inv_f2`: a table lookup for the counts
/// below 4096 (raw frames), else `ln` and [`ln_factorial`] (fractional data: camera variance, EM scaling).
#[inline(always)]
pub(super) fn data_sums(dd: &[f64], inv_f2: f64) -> (f64, f64, f64) {
    data_sums_with(dd, inv_f2, true)
}

/// [`data_sums`]; `simd` allows the AVX2 kernel for the whole 4-pixel chunks (used only when the CPU has
/// AVX2 and FMA; bit-identical).
#[inline(always)]
pub(super) fn data_sums_with(dd: &[f64], inv_f2: f64, simd: bool) -> (f64, f64, f64) {
    let mut lanes = ([0.0f64; 4], [0.0f64; 4], [0.0f64; 4]);
    let mut start = 0;
    #[cfg(target_arch = "x86_64")]
    if simd && crate::util::simd::simd_active() {
        #[allow(unsafe_code)]
        // SAFETY: `simd_active()` is true only on CPUs with AVX2 and FMA.
        unsafe {
            start = data_sums_avx2(dd, inv_f2, &mut lanes);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    let (s0, s1, s2) = &mut lanes;
    for (k, &x) in dd.iter().enumerate().skip(start) {
        let d = x * inv_f2;
        let [dl, lf] = count_terms(d);
        s0[k % 4] += d;
        s1[k % 4] += dl;
        s2[k % 4] += lf;
    }
    (hsum4(lanes.0), hsum4(lanes.1), hsum4(lanes.2))
}

/// `[d ln d, ln d!]` of one pixel: the table for counts below 4096, else computed.
#[inline(always)]
pub(super) fn count_terms(d: f64) -> [f64; 2] {
    if (0.0..COUNT_TABLE as f64).contains(&d) && d.fract() == 0.0 {
        count_table()[d as usize]
    } else {
        // Fractional (camera variance, EM scaling) or beyond the table; d ≥ 0 (`prepare` clamps).
        [d * fastmath::ln(d.max(1e-300)), ln_factorial(d)]
    }
}

/// The whole 4-pixel chunks of [`data_sums`] into its lane sums, with AVX2: a chunk of table counts reads
/// its four `[d ln d, ln d!]` pairs by index (transposed into two vectors); a chunk with any other value
/// takes the scalar terms. The same terms added to the same lanes in the same order: bit-identical.
/// Returns the pixels done.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
pub(super) fn data_sums_avx2(
    dd: &[f64],
    inv_f2: f64,
    lanes: &mut ([f64; 4], [f64; 4], [f64; 4]),
) -> usize {
    use std::arch::x86_64::*;
    let t = count_table();
    let m = dd.len() / 4 * 4;
    let (f, zero, top) = (
        _mm256_set1_pd(inv_f2),
        _mm256_setzero_pd(),
        _mm256_set1_pd(COUNT_TABLE as f64),
    );
    // SAFETY: the lane arrays hold exactly 4 f64.
    let (mut s0, mut s1, mut s2) = unsafe {
        (
            _mm256_loadu_pd(lanes.0.as_ptr()),
            _mm256_loadu_pd(lanes.1.as_ptr()),
            _mm256_loadu_pd(lanes.2.as_ptr()),
        )
    };
    let mut ix = [0i32; 4];
    for k in (0..m).step_by(4) {
        // SAFETY: k + 3 < m ≤ dd.len().
        let d = _mm256_mul_pd(unsafe { _mm256_loadu_pd(dd.as_ptr().add(k)) }, f);
        let ok = _mm256_and_pd(
            _mm256_and_pd(
                _mm256_cmp_pd::<_CMP_GE_OQ>(d, zero),
                _mm256_cmp_pd::<_CMP_LT_OQ>(d, top),
            ),
            _mm256_cmp_pd::<_CMP_EQ_OQ>(
                _mm256_round_pd::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(d),
                d,
            ),
        );
        let (dl, lf) = if _mm256_movemask_pd(ok) == 0b1111 {
            // SAFETY: every lane is an integer in 0 … 4095 (`ok`), an index into the table.
            unsafe {
                _mm_storeu_si128(ix.as_mut_ptr().cast(), _mm256_cvttpd_epi32(d));
                let p = t.as_ptr().cast::<f64>();
                let (p0, p1, p2, p3) = (
                    _mm_loadu_pd(p.add(2 * ix[0] as usize)),
                    _mm_loadu_pd(p.add(2 * ix[1] as usize)),
                    _mm_loadu_pd(p.add(2 * ix[2] as usize)),
                    _mm_loadu_pd(p.add(2 * ix[3] as usize)),
                );
                let a = _mm256_set_m128d(p2, p0);
                let b = _mm256_set_m128d(p3, p1);
                (_mm256_unpacklo_pd(a, b), _mm256_unpackhi_pd(a, b))
            }
        } else {
            let mut v = [0.0f64; 4];
            // SAFETY: `v` holds 4 f64.
            unsafe { _mm256_storeu_pd(v.as_mut_ptr(), d) };
            let terms = v.map(count_terms);
            // SAFETY: 4-element arrays.
            unsafe {
                (
                    _mm256_loadu_pd(terms.map(|q| q[0]).as_ptr()),
                    _mm256_loadu_pd(terms.map(|q| q[1]).as_ptr()),
                )
            }
        };
        s0 = _mm256_add_pd(s0, d);
        s1 = _mm256_add_pd(s1, dl);
        s2 = _mm256_add_pd(s2, lf);
    }
    // SAFETY: as above.
    unsafe {
        _mm256_storeu_pd(lanes.0.as_mut_ptr(), s0);
        _mm256_storeu_pd(lanes.1.as_mut_ptr(), s1);
        _mm256_storeu_pd(lanes.2.as_mut_ptr(), s2);
    }
    m
}

/// Counts with tabulated `k ln k` and `ln k!` ([`count_table`], [`ln_factorial`]).
pub(super) const COUNT_TABLE: usize = 4096;

/// `(k ln k, ln k!)` for the counts `k < COUNT_TABLE` (`k ln k` as [`data_sums`] computes it otherwise).
pub(super) fn count_table() -> &'static [[f64; 2]] {
    static T: OnceLock<Vec<[f64; 2]>> = OnceLock::new();
    T.get_or_init(|| {
        (0..COUNT_TABLE)
            .map(|k| {
                let d = k as f64;
                [d * fastmath::ln(d.max(1e-300)), libm::lgamma(d + 1.0)]
            })
            .collect()
    })
}

/// `ln Γ(d + 1)` (= `ln d!` for counts): a table for the integers below 4096 (photon counts of raw frames),
/// [`fastmath::ln_gamma`] otherwise (camera variance or EM scaling make `d` fractional).
#[inline(always)]
pub(super) fn ln_factorial(d: f64) -> f64 {
    if (0.0..COUNT_TABLE as f64).contains(&d) && d.fract() == 0.0 {
        count_table()[d as usize][1]
    } else {
        fastmath::ln_gamma(d.max(0.0) + 1.0)
    }
}
