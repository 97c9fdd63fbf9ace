//! The 8-lane kernels of the spline evaluation: chunked views of coefficient rows, the B-spline stencil
//! on one chunk, the clamp and select of the outputs, and prefetch hints for the coefficients. Plain
//! `[f32; 8]` arrays: each operation is one AVX2 instruction in the evaluation's AVX2 instance.

use crate::util::simd::prefetch;

/// Four views of length `n` of `t` shifted by 0 … 3 (`[c + a]` for `c < n`): equal-length slices, so the
/// loops over them have no bounds checks and vectorise.
#[inline(always)]
pub(super) fn shifted4(t: &[f32], n: usize) -> (&[f32], &[f32], &[f32], &[f32]) {
    (&t[..n], &t[1..n + 1], &t[2..n + 2], &t[3..n + 3])
}

/// Four rows `stride` apart of `n` values from `base`.
#[inline(always)]
pub(super) fn strided4(
    p: &[f32],
    base: usize,
    stride: usize,
    n: usize,
) -> (&[f32], &[f32], &[f32], &[f32]) {
    let (b1, b2, b3) = (base + stride, base + 2 * stride, base + 3 * stride);
    (
        &p[base..base + n],
        &p[b1..b1 + n],
        &p[b2..b2 + n],
        &p[b3..b3 + n],
    )
}

/// Control rows whose coefficients [`SplinePsf::eval_runs_inline`] requests ahead of their use.
pub(super) const PREFETCH_ROWS: usize = 4;

/// Longest control-row segment (coefficients) that [`SplinePsf::eval_runs_inline`] prefetches.
pub(super) const PREFETCH_MAX_COLS: usize = 64;

/// `n` rounded up to whole 8-lane chunks.
#[inline(always)]
pub(super) fn pad8(n: usize) -> usize {
    n.div_ceil(8) * 8
}

/// The `n / 8` whole chunks of `p` (length ≥ `8·⌈n/8⌉` rounds down to them).
#[inline(always)]
pub(super) fn chunks8(p: &[f32], m: usize) -> &[[f32; 8]] {
    &p.as_chunks::<8>().0[..m]
}

/// Four views of `k8` whole chunks.
pub(super) type Chunks4<'a> = (
    &'a [[f32; 8]],
    &'a [[f32; 8]],
    &'a [[f32; 8]],
    &'a [[f32; 8]],
);

/// Four views of `8·k8` values as `k8` whole chunks each.
#[inline(always)]
pub(super) fn chunks4<'a>(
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
pub(super) fn shifted_chunks8(p: &[f32], base: usize, k8: usize) -> Chunks4<'_> {
    chunks4(shifted4(&p[base..base + 8 * k8 + 3], 8 * k8), k8)
}

/// [`strided4`] as `k8` whole chunks each.
#[inline(always)]
pub(super) fn strided_chunks8(p: &[f32], base: usize, stride: usize, k8: usize) -> Chunks4<'_> {
    chunks4(strided4(p, base, stride, 8 * k8), k8)
}

/// `w₀·a₀ + w₁·a₁ + w₂·a₂ + w₃·a₃` of one 8-lane chunk (the B-spline stencil; left to right, as the
/// scalar reference).
#[inline(always)]
pub(super) fn stencil8(
    w: [f32; 4],
    a0: &[f32; 8],
    a1: &[f32; 8],
    a2: &[f32; 8],
    a3: &[f32; 8],
) -> [f32; 8] {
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
pub(super) use write8;

/// Negative values of a chunk set to 0 (a PSF is not negative).
#[inline(always)]
pub(super) fn clamp8(v: [f32; 8]) -> [f32; 8] {
    let mut o = [0.0f32; 8];
    for l in 0..8 {
        o[l] = if v[l] > 0.0 { v[l] } else { 0.0 };
    }
    o
}

/// `d` where `g > 0`, else 0, lane by lane (`neg`: `−d`).
#[inline(always)]
pub(super) fn select8(g: [f32; 8], d: [f32; 8], neg: bool) -> [f32; 8] {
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
pub(super) fn segment(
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
pub(super) fn prefetch_segment(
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
pub(super) fn src_plane(coef: &[f32], o: usize, n: usize) -> &[f32] {
    &coef[o..o + n]
}
