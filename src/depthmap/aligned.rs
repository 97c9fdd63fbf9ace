//! The prior-aligned aggregation, the sweep's second pass (module docs): a smooth prior is subtracted from
//! every neighbour before the costs are aggregated, so that each neighbour votes at its own depth and a
//! sloped or curved surface is not pulled towards the sharper valleys in the middle of the range.

use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;

use crate::depthmap::kernels::{blur, blurred_ones, gaussian_kernel};
use crate::depthmap::minimum::{vertex_sd, Px, SIDE};
use crate::depthmap::DepthParams;

/// Half-range (nm) of the residual depths the prior-aligned pass searches around its prior.
pub const ALIGNED_RANGE_NM: f64 = 1800.0;

/// Unaggregated per-pixel matching cost β of every sweep depth (NaN where channel 2 is not available), kept
/// for the prior-aligned aggregation pass.
pub(super) struct CostVolume {
    /// β, depth-major: `beta[j·h·w + r·w + c]` (photons²).
    pub(super) beta: Vec<f32>,
    /// Number of sweep depths.
    pub(super) nd: usize,
    /// Rows.
    pub(super) h: usize,
    /// Columns.
    pub(super) w: usize,
    /// First sweep depth (nm).
    pub(super) z0: f64,
    /// Sweep step (nm).
    pub(super) step: f64,
    /// Correlation area (px²) of the cost's noise per sweep depth (module docs).
    pub(super) corr_area: Vec<f64>,
}

/// The second pass of [`crate::depthmap::depth_map`]: the prior is the first pass's smoothed depth
/// `smoothed` (nm) averaged with the confidence `confidence` as weight over σ = `params.aligned_sigma_px`;
/// returns the depth (nm) and its predicted sd (nm).
pub(super) fn second_pass(
    vol: &CostVolume,
    smoothed: ArrayView2<f32>,
    confidence: ArrayView2<f32>,
    params: &DepthParams,
) -> (Array2<f32>, Array2<f32>) {
    let step = vol.step;
    let fit_n = ((params.fit_half_width_nm / step).round() as usize).clamp(1, SIDE);
    let sa = params.aligned_sigma_px;
    let max_steps = ((ALIGNED_RANGE_NM / step).round() as usize).clamp(2, 64);
    let prior = weighted_gaussian(smoothed, confidence, sa);
    aligned_pass(vol, prior.view(), sa, fit_n, max_steps)
}

/// Per-worker buffers of one residual depth.
struct Buf {
    v: Vec<f32>,
    wt: Vec<f32>,
    cost: Vec<f32>,
    nb: Vec<f32>,
    tmp: Vec<f32>,
}

/// Prior-aligned aggregation (module docs): the cost of a residual depth `r` at pixel p is the Gaussian
/// (σ `sigma` px) average over neighbours p′ of `β(p′, prior(p′) + r)`, so that every neighbour votes at
/// its own depth, not at p's. Returns (depth nm = prior + argmin r refined by the parabola fit over
/// `fit_n` steps per side, predicted sd nm). `max_steps`: residuals −max_steps … +max_steps sweep steps.
pub(super) fn aligned_pass(
    vol: &CostVolume,
    prior: ArrayView2<f32>,
    sigma: f64,
    fit_n: usize,
    max_steps: usize,
) -> (Array2<f32>, Array2<f32>) {
    let (h, w) = (vol.h, vol.w);
    let nk = 2 * max_steps + 1;
    let kern = gaussian_kernel(sigma);
    let ones_blur = blurred_ones(h, w, &kern);
    // Fractional sweep index of the prior per pixel.
    let t0: Vec<f32> = prior
        .iter()
        .map(|&z| ((f64::from(z) - vol.z0) / vol.step) as f32)
        .collect();
    let nthreads = rayon::current_num_threads().max(1);
    let nslots = nthreads.min(nk);
    let mut bufs: Vec<Buf> = (0..nslots)
        .map(|_| Buf {
            v: vec![0.0; h * w],
            wt: vec![0.0; h * w],
            cost: vec![0.0; h * w],
            nb: vec![0.0; h * w],
            tmp: vec![0.0; h * w],
        })
        .collect();
    let mut state = vec![Px::new(); h * w];
    let mut k0 = 0;
    while k0 < nk {
        let n = (nk - k0).min(nslots);
        bufs[..n]
            .par_iter_mut()
            .enumerate()
            .for_each(|(i, b)| residual_cost(vol, &t0, k0 + i, max_steps, &kern, &ones_blur, b));
        for (i, b) in bufs[..n].iter().enumerate() {
            let k = (k0 + i) as u32;
            state
                .par_chunks_mut(w)
                .zip(b.cost.par_chunks(w))
                .for_each(|(st, f)| {
                    for (p, &fv) in st.iter_mut().zip(f) {
                        p.update(k, fv, 0.0);
                    }
                });
        }
        k0 += n;
    }
    read_out(vol, &state, prior, sigma, fit_n, max_steps)
}

/// The aggregated cost of residual step `k − max_steps` into `b.cost`: β interpolated at each pixel's prior
/// index `t0` plus the residual, blurred with `kern` and normalised by the valid part of each window
/// (`ones_blur`: the normaliser where all pixels are valid); windows less than half valid get no cost.
fn residual_cost(
    vol: &CostVolume,
    t0: &[f32],
    k: usize,
    max_steps: usize,
    kern: &[f32],
    ones_blur: &[f32],
    b: &mut Buf,
) {
    let (h, w, nd) = (vol.h, vol.w, vol.nd);
    let off = k as f32 - max_steps as f32;
    for (i, &tp) in t0.iter().enumerate() {
        let t = tp + off;
        let (mut v, mut wt) = (0.0, 0.0);
        if t >= 0.0 && t <= (nd - 1) as f32 {
            let i0 = (t as usize).min(nd - 2);
            let f = t - i0 as f32;
            let (a, c) = (vol.beta[i0 * h * w + i], vol.beta[(i0 + 1) * h * w + i]);
            if a.is_finite() && c.is_finite() {
                v = a + f * (c - a);
                wt = 1.0;
            }
        }
        b.v[i] = v * wt;
        b.wt[i] = wt;
    }
    blur(&b.v, &mut b.cost, &mut b.tmp, h, w, kern);
    let norm: &[f32] = if b.wt.iter().all(|&v| v > 0.0) {
        ones_blur
    } else {
        blur(&b.wt, &mut b.nb, &mut b.tmp, h, w, kern);
        &b.nb
    };
    for ((c, &n), &o) in b.cost.iter_mut().zip(norm).zip(ones_blur) {
        *c = if n > 0.5 * o { *c / n } else { f32::MAX };
    }
}

/// Depth (nm) and predicted sd (nm) of every pixel from its streaming minimum over the residual steps;
/// pixels without a cost keep their prior with an infinite sd.
fn read_out(
    vol: &CostVolume,
    state: &[Px],
    prior: ArrayView2<f32>,
    sigma: f64,
    fit_n: usize,
    max_steps: usize,
) -> (Array2<f32>, Array2<f32>) {
    let (h, w, nd) = (vol.h, vol.w, vol.nd);
    let n_eff = 4.0 * std::f64::consts::PI * sigma * sigma;
    let mut depth = Array2::<f32>::zeros((h, w));
    let mut sd = Array2::<f32>::zeros((h, w));
    for (i, p) in state.iter().enumerate() {
        let (r, c) = (i / w, i % w);
        if p.best >= f32::MAX {
            depth[[r, c]] = prior[[r, c]];
            sd[[r, c]] = f32::INFINITY;
            continue;
        }
        let (delta, curv, kk) = p.vertex(fit_n, 1.0);
        let resid = (f64::from(p.j) - max_steps as f64 + delta) * vol.step;
        let z = f64::from(prior[[r, c]]) + resid;
        let jz = (((z - vol.z0) / vol.step).round().max(0.0) as usize).min(nd - 1);
        sd[[r, c]] = vertex_sd(p.best, vol.corr_area[jz], n_eff, curv, kk, vol.step);
        let (lo, hi) = (vol.z0, vol.z0 + (nd - 1) as f64 * vol.step);
        depth[[r, c]] = z.clamp(lo, hi) as f32;
    }
    (depth, sd)
}

/// Confidence-weighted Gaussian smoothing (σ px) of a depth map; pixels without weight in reach keep theirs.
fn weighted_gaussian(d: ArrayView2<f32>, wgt: ArrayView2<f32>, sigma: f64) -> Array2<f32> {
    let (h, w) = d.dim();
    let kern = gaussian_kernel(sigma);
    let wv: Vec<f32> = wgt.iter().map(|&v| v.max(0.0)).collect();
    let dw: Vec<f32> = d.iter().zip(&wv).map(|(&a, &b)| a * b).collect();
    let (mut s, mut n, mut t) = (vec![0.0; h * w], vec![0.0; h * w], vec![0.0; h * w]);
    blur(&dw, &mut s, &mut t, h, w, &kern);
    blur(&wv, &mut n, &mut t, h, w, &kern);
    Array2::from_shape_fn((h, w), |(r, c)| {
        let i = r * w + c;
        if n[i] > 1e-6 {
            s[i] / n[i]
        } else {
            d[[r, c]]
        }
    })
}
