//! The hand-written AVX2 kernels of the joint spline fit's Poisson likelihood sums, over plain slices, each
//! with its portable twin or the caller's portable loop: the objective (half deviance), gradient and
//! Fisher sums, the PSF-scale score's sums, the deviance moments from a table, the data's count terms from
//! a table; and the 8-lane `ln` they use. Written by hand where the compiler's vectorisation of the
//! portable lanes came out 2-lane or scalar; the same operations in the same order on the same lanes,
//! without fused multiply–adds, so each kernel's lanes equal the portable ones bit for bit.

use super::{add8, mac8, mul8, Avx2Fma, F8};
use crate::util::fastmath;

/// Floor of `d'/μ` inside the logarithm of [`half_dev32`] (so that `d' = 0` gives `0 · ln(floor) = 0`).
pub(crate) const HALF_DEV_TINY: f32 = 1e-30;

/// One pixel's half Poisson deviance `μ − d' + d' ln(d'/μ)` in `f32` (`w` = 1/μ): the objective's
/// per-pixel term. It differs from `μ − d' ln μ` by `d' ln d' − d'`, a constant of the data, so fits and
/// likelihood-ratio comparisons are unchanged; but its terms are ≈ 0.5 instead of ≈ d' ln d', so single
/// precision (8 lanes, no division in the logarithm) keeps the sums within ≈ 1e-4 where they are compared
/// at 1e-3 (`d'·w` carries ≤ 1 ulp: an absolute error ≤ 1.2e-7 · d' per term, random across pixels).
#[inline(always)]
pub(crate) fn half_dev32(mu: f32, d: f32, w: f32) -> f32 {
    (mu - d) + d * fastmath::ln_f32((d * w).max(HALF_DEV_TINY))
}

/// [`half_dev32`] in `f64` (the pixels after the last whole 8-pixel chunk).
#[inline(always)]
pub(crate) fn half_dev64(mu: f64, d: f64, w: f64) -> f64 {
    (mu - d) + d * fastmath::ln((d * w).max(1e-300))
}

/// Lane accumulators of [`fisher_lanes`] over its whole 8-pixel chunks: the objective (4 × f64), `G`
/// (5 × 8 f32) and `S` (15 × 8 f32).
pub(crate) type FisherLanes = ([f64; 4], [F8; 5], [F8; 15]);

/// The lanes of one channel's objective `Σ μ − d' + d' ln(d'/μ)` ([`half_dev32`]), `G = Σ (1 − d'/μ) r`
/// and `S = Σ r rᵀ/μ` (upper triangle, row by row) for `r = (∂P/∂x, ∂P/∂y, ∂P/∂z, P, 1)` over the whole
/// 8-pixel chunks of the first `n` pixels: `psf` = the model's values and derivatives `[v, ∂x, ∂y, ∂z]`,
/// `data` = `[d', v + known]` in `f32`, `μ = max(nf·v + b + add, 1e-9)`. The AVX2 kernel when
/// `avx2` is given, else the portable lanes (equal bit for bit).
#[inline(always)]
pub(crate) fn fisher_lanes(
    avx2: Option<Avx2Fma>,
    psf: [&[f32]; 4],
    data: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> FisherLanes {
    #[cfg(target_arch = "x86_64")]
    if let Some(_t) = avx2 {
        // SAFETY: the token proves AVX2 and FMA (module docs).
        return unsafe { fisher_chunks_avx2(psf, data, nf, b, n) };
    }
    let _ = avx2;
    fisher_chunks(psf, data, nf, b, n)
}

/// The portable lanes of [`fisher_lanes`] (the lane arrays vectorise partly).
#[inline(always)]
pub(crate) fn fisher_chunks(
    [v, vx, vy, vz]: [&[f32]; 4],
    [dd32, add32]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> FisherLanes {
    let (v, vx, vy, vz) = (&v[..n], &vx[..n], &vy[..n], &vz[..n]);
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
fn fisher_chunks_avx2(
    [v, vx, vy, vz]: [&[f32]; 4],
    [dd32, add32]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> FisherLanes {
    use std::arch::x86_64::*;
    let (v, vx, vy, vz) = (&v[..n], &vx[..n], &vy[..n], &vz[..n]);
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
            _mm256_mul_ps(d8, ln8(_mm256_max_ps(dw, tiny8))),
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
fn weights8(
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

/// Lane accumulators of [`shape_lanes`] over the whole 8-pixel chunks: `Σ (1 − d'/μ) u`, `Σ u²/μ`, `Σ u r/μ`.
pub(crate) type ShapeLanes = (F8, F8, [F8; 5]);

/// The lanes of one channel's PSF-scale sums over the whole 8-pixel chunks of the first `n` pixels: with
/// `u = oₓ ∂P/∂x + o_y ∂P/∂y` (`offsets` = the pixel centres' offsets from the image centre, px), `Σ (1 −
/// d'/μ) u`, `Σ u²/μ` and `Σ u r/μ` for `r = (∂P/∂x, ∂P/∂y, ∂P/∂z, P, 1)`; `psf`, `data` as in
/// [`fisher_lanes`]. The AVX2 kernel when `avx2` is given, else the portable lanes (equal bit for bit).
#[inline(always)]
pub(crate) fn shape_lanes(
    avx2: Option<Avx2Fma>,
    psf: [&[f32]; 4],
    data: [&[f32]; 2],
    offsets: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> ShapeLanes {
    #[cfg(target_arch = "x86_64")]
    if let Some(_t) = avx2 {
        // SAFETY: the token proves AVX2 and FMA (module docs).
        return unsafe { shape_chunks_avx2(psf, data, offsets, nf, b, n) };
    }
    let _ = avx2;
    shape_chunks(psf, data, offsets, nf, b, n)
}

/// The portable lanes of [`shape_lanes`].
#[inline(always)]
fn shape_chunks(
    [v, vx, vy, vz]: [&[f32]; 4],
    [dd32, add32]: [&[f32]; 2],
    [ox, oy]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> ShapeLanes {
    let m = n / 8;
    let (v, vx, vy, vz) = (&v[..n], &vx[..n], &vy[..n], &vz[..n]);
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
fn shape_chunks_avx2(
    [v, vx, vy, vz]: [&[f32]; 4],
    [dd32, add32]: [&[f32]; 2],
    [ox, oy]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> ShapeLanes {
    use std::arch::x86_64::*;
    let (v, vx, vy, vz) = (&v[..n], &vx[..n], &vy[..n], &vz[..n]);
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

/// `Σ E` and `Σ Var` lanes of the deviance moments over the whole 8-pixel chunks of a window (the AVX2
/// kernel; with `avx2` absent nothing is done): pixel `k` has expectation `μ = max(nf·v + b + add,
/// 1e-9)·inv_f2` in `f32` (`p` = `(nf, b, inv_f2)`), its cell in the table `cells` (per cell `[E, ΔE, V,
/// ΔV]`) is the bits of `μ` above `lo_bits` shifted by `FRAC_BITS` (clamped to `top_rel`), interpolated
/// linearly; pixel `k` adds to lane `k mod 4`. Returns the pixels done and whether any lies below the table
/// (the caller does the rest, and those pixels, with the portable loop: the same lanes bit for bit).
#[inline(always)]
pub(crate) fn deviance_moment_lanes<const FRAC_BITS: i32>(
    avx2: Option<Avx2Fma>,
    table: (&[[f32; 4]], i32, i32),
    v: &[f32],
    add: &[f32],
    p: (f64, f64, f64),
    lanes: &mut ([f64; 4], [f64; 4]),
) -> (usize, bool) {
    #[cfg(target_arch = "x86_64")]
    if let Some(_t) = avx2 {
        let (cells, lo_bits, top_rel) = table;
        // SAFETY: the token proves AVX2 and FMA (module docs).
        return unsafe {
            deviance_moments_avx2::<FRAC_BITS>(cells, lo_bits, top_rel, v, add, p, lanes)
        };
    }
    let _ = (avx2, table, v, add, p, lanes);
    (0, false)
}

/// The whole 8-pixel chunks of [`deviance_moment_lanes`] with AVX2 into its lanes (each pixel's cell one
/// 16-byte load, the eight transposed): the portable loop's operations in its order, without fused
/// multiply–adds, so the sums are the same bit for bit. Returns the pixels done and whether any lies
/// below the table. Needs a non-empty table.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn deviance_moments_avx2<const FRAC_BITS: i32>(
    cells: &[[f32; 4]],
    lo_bits: i32,
    top_rel: i32,
    v: &[f32],
    add: &[f32],
    (nf, b, f2): (f64, f64, f64),
    lanes: &mut ([f64; 4], [f64; 4]),
) -> (usize, bool) {
    use std::arch::x86_64::*;
    let n = v.len().min(add.len());
    if cells.is_empty() || cells.len() >= (1 << (31 - FRAC_BITS)) {
        return (0, false);
    }
    let cs = _mm256_set1_ps;
    let (nf8, b8, f8, eps8) = (cs(nf as f32), cs(b as f32), cs(f2 as f32), cs(1e-9));
    let (lo8, top8) = (_mm256_set1_epi32(lo_bits), _mm256_set1_epi32(top_rel));
    let fmask8 = _mm256_set1_epi32((1 << FRAC_BITS) - 1);
    let scale8 = cs(1.0 / (1u32 << FRAC_BITS) as f32);
    let zero8 = _mm256_setzero_si256();
    let cells = cells.as_ptr().cast::<f32>();
    // SAFETY: the lane arrays hold exactly 4 f64.
    let (mut se, mut sv) = unsafe {
        (
            _mm256_loadu_pd(lanes.0.as_ptr()),
            _mm256_loadu_pd(lanes.1.as_ptr()),
        )
    };
    let mut neg = _mm256_setzero_si256();
    let m = n / 8 * 8;
    let mut ix = [0i32; 8];
    for k in (0..m).step_by(8) {
        // SAFETY: k + 7 < m ≤ both slices' lengths; each cell index is in 0 … len − 1 (the clamp to
        // `top_rel`), so its 4 values lie inside `cells`.
        unsafe {
            let x8 = _mm256_add_ps(_mm256_mul_ps(nf8, _mm256_loadu_ps(v.as_ptr().add(k))), b8);
            let mu8 = _mm256_mul_ps(
                _mm256_max_ps(
                    _mm256_add_ps(x8, _mm256_loadu_ps(add.as_ptr().add(k))),
                    eps8,
                ),
                f8,
            );
            let rel = _mm256_sub_epi32(_mm256_castps_si256(mu8), lo8);
            let low = _mm256_cmpgt_epi32(zero8, rel);
            neg = _mm256_or_si256(neg, low);
            let r = _mm256_min_epi32(_mm256_max_epi32(rel, zero8), top8);
            let t = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_and_si256(r, fmask8)), scale8);
            _mm256_storeu_si256(
                ix.as_mut_ptr().cast(),
                _mm256_srli_epi32::<{ FRAC_BITS }>(r),
            );
            let row = |j: usize| _mm_loadu_ps(cells.add(4 * ix[j] as usize));
            // [E, ΔE, V, ΔV] of pixels j and j + 4 in one register, then a 4 × 4 transpose per half.
            let a0 = _mm256_set_m128(row(4), row(0));
            let a1 = _mm256_set_m128(row(5), row(1));
            let a2 = _mm256_set_m128(row(6), row(2));
            let a3 = _mm256_set_m128(row(7), row(3));
            let (u0, u1) = (_mm256_unpacklo_ps(a0, a1), _mm256_unpackhi_ps(a0, a1));
            let (u2, u3) = (_mm256_unpacklo_ps(a2, a3), _mm256_unpackhi_ps(a2, a3));
            let e0 = _mm256_shuffle_ps::<0x44>(u0, u2);
            let de = _mm256_shuffle_ps::<0xEE>(u0, u2);
            let v0 = _mm256_shuffle_ps::<0x44>(u1, u3);
            let dv = _mm256_shuffle_ps::<0xEE>(u1, u3);
            let keep = _mm256_castsi256_ps(low);
            let e = _mm256_andnot_ps(keep, _mm256_add_ps(e0, _mm256_mul_ps(t, de)));
            let var = _mm256_andnot_ps(keep, _mm256_add_ps(v0, _mm256_mul_ps(t, dv)));
            se = _mm256_add_pd(se, _mm256_cvtps_pd(_mm256_castps256_ps128(e)));
            se = _mm256_add_pd(se, _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(e)));
            sv = _mm256_add_pd(sv, _mm256_cvtps_pd(_mm256_castps256_ps128(var)));
            sv = _mm256_add_pd(sv, _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(var)));
        }
    }
    // SAFETY: as above.
    unsafe {
        _mm256_storeu_pd(lanes.0.as_mut_ptr(), se);
        _mm256_storeu_pd(lanes.1.as_mut_ptr(), sv);
    }
    (m, _mm256_movemask_ps(_mm256_castsi256_ps(neg)) != 0)
}

/// Lane sums `Σ d`, `Σ d ln d`, `Σ ln d!` of a window's data `d = dd · inv_f2` over its whole 4-pixel chunks
/// (the AVX2 kernel; with `avx2` absent nothing is done): a chunk of integer counts below `table.len()`
/// reads its `[d ln d, ln d!]` from `table`, any other chunk takes `terms(d)`; pixel `k` adds to lane
/// `k mod 4`. Returns the pixels done (the caller's portable loop does the rest: the same lanes bit for bit).
#[inline(always)]
pub(crate) fn count_lanes(
    avx2: Option<Avx2Fma>,
    table: &[[f64; 2]],
    terms: impl Fn(f64) -> [f64; 2],
    dd: &[f64],
    inv_f2: f64,
    lanes: &mut ([f64; 4], [f64; 4], [f64; 4]),
) -> usize {
    #[cfg(target_arch = "x86_64")]
    if let Some(_t) = avx2 {
        // SAFETY: the token proves AVX2 and FMA (module docs).
        return unsafe { count_lanes_avx2(table, terms, dd, inv_f2, lanes) };
    }
    let _ = (avx2, table, terms, dd, inv_f2, lanes);
    0
}

/// The whole 4-pixel chunks of [`count_lanes`] into its lane sums, with AVX2: a chunk of table counts reads
/// its four `[d ln d, ln d!]` pairs by index (transposed into two vectors); a chunk with any other value
/// takes the scalar terms. The same terms added to the same lanes in the same order: bit-identical.
/// Returns the pixels done.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn count_lanes_avx2(
    table: &[[f64; 2]],
    terms: impl Fn(f64) -> [f64; 2],
    dd: &[f64],
    inv_f2: f64,
    lanes: &mut ([f64; 4], [f64; 4], [f64; 4]),
) -> usize {
    use std::arch::x86_64::*;
    let t = table;
    let top_count = table.len() as f64;
    let m = dd.len() / 4 * 4;
    let (f, zero, top) = (
        _mm256_set1_pd(inv_f2),
        _mm256_setzero_pd(),
        _mm256_set1_pd(top_count),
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
            // SAFETY: every lane is an integer in 0 … table.len() − 1 (`ok`), an index into the table.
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
            let terms = v.map(&terms);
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

/// [`fastmath::ln_f32`] of eight lanes with AVX2 intrinsics (the same operations in the same order, no fused
/// multiply–add). AVX2 contexts only.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn ln8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let c = _mm256_set1_ps;
    let bits = _mm256_castps_si256(x);
    let e = _mm256_sub_epi32(
        _mm256_and_si256(_mm256_srli_epi32::<23>(bits), _mm256_set1_epi32(0xff)),
        _mm256_set1_epi32(126),
    );
    let m = _mm256_castsi256_ps(_mm256_or_si256(
        _mm256_and_si256(bits, _mm256_set1_epi32(0x007f_ffff)),
        _mm256_set1_epi32(0x3f00_0000),
    ));
    let small = _mm256_cmp_ps::<_CMP_LT_OQ>(m, c(std::f32::consts::FRAC_1_SQRT_2));
    let e = _mm256_sub_ps(_mm256_cvtepi32_ps(e), _mm256_and_ps(small, c(1.0)));
    let f = _mm256_sub_ps(_mm256_blendv_ps(m, _mm256_add_ps(m, m), small), c(1.0));
    let z = _mm256_mul_ps(f, f);
    let mut y = c(fastmath::LNF_P[0]);
    for &k in &fastmath::LNF_P[1..] {
        y = _mm256_add_ps(_mm256_mul_ps(y, f), c(k));
    }
    let y = _mm256_sub_ps(
        _mm256_add_ps(
            _mm256_mul_ps(_mm256_mul_ps(y, f), z),
            _mm256_mul_ps(e, c(fastmath::LNF_LO)),
        ),
        _mm256_mul_ps(c(0.5), z),
    );
    _mm256_add_ps(_mm256_add_ps(f, y), _mm256_mul_ps(e, c(fastmath::LNF_HI)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`ln8`] of eight lanes, from and to arrays (AVX2 contexts only).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn ln8_lanes(x: &[f32; 8]) -> [f32; 8] {
        use std::arch::x86_64::*;
        let mut out = [0.0f32; 8];
        // SAFETY: `x` and `out` hold 8 f32.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), ln8(_mm256_loadu_ps(x.as_ptr()))) };
        out
    }

    /// The 8-lane `ln` equals [`fastmath::ln_f32`] bit for bit (normal, tiny, huge and near-1 arguments).
    #[test]
    fn ln8_equals_the_scalar_ln() {
        #[cfg(target_arch = "x86_64")]
        if let Some(_t) = Avx2Fma::available() {
            let mut xs: Vec<f32> = (0..80_000)
                .map(|i| 10f32.powf(-37.0 + 75.0 * (i as f32) / 80_000.0))
                .collect();
            xs.extend((0..8_000).map(|i| 0.5 + (i as f32) / 4_000.0));
            xs.extend([
                1.0,
                std::f32::consts::FRAC_1_SQRT_2,
                f32::MIN_POSITIVE,
                f32::MAX,
            ]);
            for c in xs.as_chunks::<8>().0 {
                // SAFETY: the token proves AVX2 and FMA.
                let out = unsafe { ln8_lanes(c) };
                for (o, &x) in out.iter().zip(c) {
                    assert_eq!(o.to_bits(), fastmath::ln_f32(x).to_bits(), "ln {x}");
                }
            }
        }
    }
}
