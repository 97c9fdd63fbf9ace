//! The hand-written AVX2 kernels of detection, over plain slices, with their portable twins: the lane
//! sums of the sigma clipping (the compiler turned the portable lanes' select into a branch per lane) and
//! the depth scan of the joint statistic (bilinear samples of channel 2 at every depth, eight depths per
//! instruction with gathers). Both give the portable code's results bit for bit.

use super::Avx2Fma;

/// Lanes of [`clipped_lane_sums`]: lane `t` sums the elements `t`, `t + 8`, … .
pub(crate) const MOMENT_LANES: usize = 8;

/// Per-lane count, `Σ (v − shift)` and `Σ (v − shift)²` over the finite values `v ∈ [lo, hi]` of `chunks`
/// (values and sums in f64): the AVX2 kernel when the CPU has it, else the portable lanes; bit-identical.
pub(crate) fn clipped_lane_sums(
    chunks: &[[f32; MOMENT_LANES]],
    lo: f64,
    hi: f64,
    shift: f64,
) -> [[f64; MOMENT_LANES]; 3] {
    clipped_lane_sums_with(Avx2Fma::active(), chunks, lo, hi, shift)
}

/// [`clipped_lane_sums`] by the AVX2 kernel when `avx2` is given, else by the portable lanes.
#[inline]
pub(crate) fn clipped_lane_sums_with(
    avx2: Option<Avx2Fma>,
    chunks: &[[f32; MOMENT_LANES]],
    lo: f64,
    hi: f64,
    shift: f64,
) -> [[f64; MOMENT_LANES]; 3] {
    #[cfg(target_arch = "x86_64")]
    if let Some(_t) = avx2 {
        // SAFETY: the token proves AVX2 and FMA (module docs).
        return unsafe { clipped_lane_sums_avx2(chunks, lo, hi, shift) };
    }
    let _ = avx2;
    clipped_lane_sums_portable(chunks, lo, hi, shift)
}

/// Portable [`clipped_lane_sums`].
pub(crate) fn clipped_lane_sums_portable(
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

/// The first `8·⌊K/8⌋` depths of the joint statistic's depth scan for one channel-1 pixel whose channel-2
/// position is `(mx, my)` ([`depth_scan_avx2`]): `(largest sample ≥ min_channel or −∞, its first depth or
/// `u16::MAX`, depths done)`; `(−∞, u16::MAX, 0)` without `avx2` (the caller scans every depth).
#[inline(always)]
pub(crate) fn depth_scan(
    avx2: Option<Avx2Fma>,
    n2: &[f32],
    (w2, h2): (usize, usize),
    (mx, my): (f32, f32),
    offsets: &[(f32, f32)],
    min_channel: f32,
) -> (f32, u16, usize) {
    #[cfg(target_arch = "x86_64")]
    if let Some(_t) = avx2 {
        // SAFETY: the token proves AVX2 and FMA (module docs).
        return unsafe { depth_scan_avx2(n2, w2, h2, mx, my, offsets, min_channel) };
    }
    let _ = (avx2, n2, w2, h2, mx, my, offsets, min_channel);
    (f32::NEG_INFINITY, u16::MAX, 0)
}

/// The depth scan of the joint statistic (`localize::detect::joint_statistic_into`) for one channel-1 pixel whose channel-2 position is
/// `(mx, my)`, over the first `8·⌊K/8⌋` depths, eight at a time with AVX2 gathers: returns the largest sample
/// `≥ min_channel` (−∞ if none), its first depth index (`u16::MAX` if none) and the number of depths done.
/// Written by hand because the scalar scan (a bilinear sample per depth, a branchy running maximum) does not
/// vectorise and was ≈ 12 % of a spline-MLE run; the samples are the scalar code's operations in its
/// order (no fused multiply–add), and lanes keep the first maximum, so the result equals the scalar scan's.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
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
