//! The vectorised per-pixel sums of the joint fit: the objective (half deviance), its gradient and Fisher
//! matrix, the PSF-scale score's sums, the data's own sums (counts, `d ln d`, `ln d!`), in fixed lane order
//! so that every instruction-set instance gives the same bits.

use std::sync::OnceLock;

use crate::profile::spline::PsfWindow;
use crate::util::fastmath;
use crate::util::simd::{self, add4, hsum4, hsum8, Avx2Fma, FisherLanes};
use crate::util::simd::{half_dev32, half_dev64};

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

/// One channel's objective `Σ μ − d' + d' ln(d'/μ)` (see [`half_dev32`]), `G = Σ (1 − d'/μ) r` and the
/// upper triangle (row by row) of `S = Σ r rᵀ/μ` for `r = (∂P/∂x, ∂P/∂y, ∂P/∂z, P, 1)` over the first `n` pixels (see
/// [`JointFitter::evaluate`]), in 8-pixel chunks, then the tail (< 8 pixels) in `f64`; the lanes by
/// [`simd::fisher_lanes`] (its AVX2 kernel when the CPU has it, with bit-identical results).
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
    let psf = [&ps.v[..], &ps.dx[..], &ps.dy[..], &ps.dz[..]];
    let lanes = simd::fisher_lanes(Avx2Fma::active(), psf, dd32, nf, b, n);
    fisher_tail(ps, dd, nf, b, n, lanes)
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
    let lanes = simd::shape_lanes(
        Avx2Fma::active(),
        [v, vx, vy, vz],
        [dd32, add32],
        [ox, oy],
        nf,
        b,
        n,
    );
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

/// [`data_sums`]; `allow_simd` allows the AVX2 kernel for the whole 4-pixel chunks (used only when the CPU has
/// AVX2 and FMA; bit-identical).
#[inline(always)]
pub(super) fn data_sums_with(dd: &[f64], inv_f2: f64, allow_simd: bool) -> (f64, f64, f64) {
    let mut lanes = ([0.0f64; 4], [0.0f64; 4], [0.0f64; 4]);
    let avx2 = Avx2Fma::active().filter(|_| allow_simd);
    let start = simd::count_lanes(avx2, count_table(), count_terms, dd, inv_f2, &mut lanes);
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
