//! Smoothing of the depth map: the noise-adaptive filter (the depth-guided filter with the predicted
//! per-pixel noise as ε, on by default) and the optional confidence-weighted guided filter with the
//! intensity as guide (module docs).

use ndarray::{Array2, ArrayView2};

use crate::depthmap::kernels::box_sum;
use crate::depthmap::{param, DepthError, GuidedParams};

/// Noise-adaptive smoothing of `depth` (module docs): the confidence-weighted guided filter with the depth
/// as its own guide and the per-pixel noise variance `sd_nm²` as ε (local linear MMSE, Lee's filter), window
/// `(2·radius + 1)²`.
///
/// All arrays `rows × cols`; `sd_nm` ≥ 0 (nm, infinite = no information: such pixels take the window mean),
/// `weight` ≥ 0. Pixels whose whole window has zero weight keep their input depth.
///
/// # Errors
/// Shape mismatch or zero radius.
pub fn noise_adaptive_filter(
    depth: ArrayView2<f32>,
    sd_nm: ArrayView2<f32>,
    weight: ArrayView2<f32>,
    radius: usize,
) -> Result<Array2<f32>, DepthError> {
    let (h, w) = depth.dim();
    if sd_nm.dim() != (h, w) || weight.dim() != (h, w) {
        return param(
            "adaptive_smoothing",
            "depth, sd and weight must have one shape".into(),
        );
    }
    if radius == 0 {
        return param("adaptive_smoothing", "radius must be ≥ 1".into());
    }
    let d: Vec<f64> = depth.iter().map(|&v| f64::from(v)).collect();
    // Noise variance (nm²); unknown noise counts as the square of a range far beyond any calibration.
    let nv: Vec<f64> = sd_nm
        .iter()
        .map(|&v| {
            let v = f64::from(v);
            if v.is_finite() {
                (v * v).min(1e12)
            } else {
                1e12
            }
        })
        .collect();
    // Pixels without a noise estimate do not vote for the window's statistics.
    let wt: Vec<f64> = weight
        .iter()
        .zip(&nv)
        .map(|(&c, &n)| if n < 1e12 { f64::from(c).max(0.0) } else { 0.0 })
        .collect();
    let prod = |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(x, y)| x * y).collect() };
    let wd = prod(&wt, &d);
    let sw = box_sum(&wt, h, w, radius);
    let swd = box_sum(&wd, h, w, radius);
    let swdd = box_sum(&prod(&wd, &d), h, w, radius);
    let swn = box_sum(&prod(&wt, &nv), h, w, radius);
    Ok(Array2::from_shape_fn((h, w), |(y, x)| {
        let k = y * w + x;
        if sw[k] <= 1e-9 {
            return depth[[y, x]];
        }
        let m = swd[k] / sw[k];
        let var = (swdd[k] / sw[k] - m * m).max(0.0);
        let s2 = (var - swn[k] / sw[k]).max(0.0);
        let g = if s2 + nv[k] > 0.0 {
            s2 / (s2 + nv[k])
        } else {
            1.0
        };
        (m + g * (d[k] - m)) as f32
    }))
}

/// Confidence-weighted guided filter (He et al. 2013) of `depth` guided by `guide` (module docs).
///
/// All arrays `rows × cols`; `weight` ≥ 0 (the confidence). The guide is normalised by its 1st–99th
/// percentile range, so `eps` is in units of that range squared. Pixels whose whole window has zero weight
/// keep their input depth.
///
/// # Errors
/// Shape mismatch, zero radius or non-positive `eps`.
pub fn guided_filter(
    depth: ArrayView2<f32>,
    guide: ArrayView2<f32>,
    weight: ArrayView2<f32>,
    p: GuidedParams,
) -> Result<Array2<f32>, DepthError> {
    let (h, w) = depth.dim();
    if guide.dim() != (h, w) || weight.dim() != (h, w) {
        return param(
            "guided",
            "depth, guide and weight must have one shape".into(),
        );
    }
    if p.radius_px == 0 || !(p.eps.is_finite() && p.eps > 0.0) {
        return param("guided", format!("need radius ≥ 1 and eps > 0, got {p:?}"));
    }
    let mut sorted: Vec<f32> = guide.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let (g_lo, g_hi) = if sorted.is_empty() {
        (0.0, 1.0)
    } else {
        let q = |f: f64| f64::from(sorted[((sorted.len() - 1) as f64 * f).round() as usize]);
        (q(0.01), q(0.99))
    };
    let range = if g_hi > g_lo { g_hi - g_lo } else { 1.0 };
    let n = h * w;
    let gi: Vec<f64> = guide
        .iter()
        .map(|&v| (f64::from(v) - g_lo) / range)
        .collect();
    let d: Vec<f64> = depth.iter().map(|&v| f64::from(v)).collect();
    let wt: Vec<f64> = weight.iter().map(|&v| f64::from(v).max(0.0)).collect();
    let r = p.radius_px;
    let prod = |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(x, y)| x * y).collect() };
    let sw = box_sum(&wt, h, w, r);
    let wi = prod(&wt, &gi);
    let wd = prod(&wt, &d);
    let swi = box_sum(&wi, h, w, r);
    let swd = box_sum(&wd, h, w, r);
    let swii = box_sum(&prod(&wi, &gi), h, w, r);
    let swid = box_sum(&prod(&wi, &d), h, w, r);
    let mut a = vec![0.0; n];
    let mut b = vec![0.0; n];
    let mut has = vec![0.0; n];
    for k in 0..n {
        if sw[k] > 1e-9 {
            let mi = swi[k] / sw[k];
            let md = swd[k] / sw[k];
            let vi = swii[k] / sw[k] - mi * mi;
            let cid = swid[k] / sw[k] - mi * md;
            a[k] = cid / (vi + p.eps);
            b[k] = md - a[k] * mi;
            has[k] = 1.0;
        }
    }
    let sa = box_sum(&a, h, w, r);
    let sb = box_sum(&b, h, w, r);
    let sh = box_sum(&has, h, w, r);
    Ok(Array2::from_shape_fn((h, w), |(y, x)| {
        let k = y * w + x;
        if sh[k] > 0.5 {
            ((sa[k] * gi[k] + sb[k]) / sh[k]) as f32
        } else {
            d[k] as f32
        }
    }))
}
