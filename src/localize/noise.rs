//! Noise and side lobes of deconvolved frames: how raw-pixel variance reaches a deconvolved pixel
//! ([`NoiseKernel`], the local noise of a detection), the correlation of deconvolved noise
//! ([`wiener_noise_correlation`], for the fits' errors), and the side-lobe envelope of deconvolved PSFs
//! ([`GhostEnvelope`]) that drops detections on a brighter emitter's lobes.

use ndarray::Array2;
use rayon::prelude::*;

use super::{LocalizeError, Localizer};
use crate::localize::deconvolve::Wiener;
use crate::localize::detect::Candidate;

/// Largest value, over all calibration planes, of the deconvolved PSF relative to its peak, on a grid of
/// offsets (rows, cols) from the peak: how bright a side lobe of a deconvolved emitter can be.
#[derive(Debug, Clone)]
pub(super) struct GhostEnvelope {
    /// Half side of the grid (px): offsets −half…half.
    pub(super) half: i64,
    /// `(2·half+1)²` values, row-major, zero offset in the middle.
    pub(super) values: Vec<f32>,
}

impl GhostEnvelope {
    /// Deconvolve every plane of `stack` with the in-focus Wiener filter and take the envelope.
    pub(super) fn new(
        stack: &[Array2<f32>],
        focus: &Array2<f32>,
        origin: (f64, f64),
        nsr: f64,
    ) -> Result<Self, LocalizeError> {
        let wpx = stack
            .iter()
            .chain(std::iter::once(focus))
            .map(|p| p.nrows().max(p.ncols()))
            .max()
            .unwrap_or(1);
        let half = wpx as i64;
        let side = (2 * half + 1) as usize;
        let mut values = vec![0.0f32; side * side];
        values[(half as usize) * side + half as usize] = 1.0;
        if stack.is_empty() {
            return Ok(Self { half, values });
        }
        let n = crate::instrument::psf::fast_size(2 * wpx + 8);
        let off = (n - wpx) / 2;
        // The envelope of one share of the planes (one Wiener plan per share); shares run in parallel (this
        // is part of a localiser's set-up) and the maximum does not depend on their order.
        let share = |planes: &[Array2<f32>]| -> Result<Vec<f32>, LocalizeError> {
            let mut env = vec![0.0f32; side * side];
            let mut w = Wiener::new(n, n, focus.view(), origin, nsr)
                .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?;
            let mut img = Array2::<f32>::zeros((n, n));
            let mut out = Array2::<f32>::zeros((n, n));
            for p in planes {
                img.fill(0.0);
                img.slice_mut(ndarray::s![off..off + p.nrows(), off..off + p.ncols()])
                    .assign(p);
                w.apply_into(img.view(), out.view_mut())
                    .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?;
                fold_peak_envelope(&out, half, &mut env);
            }
            Ok(env)
        };
        // `stack` is not empty here, so `per ≥ 1`.
        let per = stack.len().div_ceil(rayon::current_num_threads().max(1));
        let shares: Vec<Vec<f32>> = stack.par_chunks(per).map(share).collect::<Result<_, _>>()?;
        for env in shares {
            for (v, e) in values.iter_mut().zip(env) {
                *v = v.max(e);
            }
        }
        Ok(Self { half, values })
    }

    /// Envelope at offset `(dr, dc)` px; 0 outside the grid.
    pub(super) fn at(&self, dr: i64, dc: i64) -> f64 {
        if dr.abs() > self.half || dc.abs() > self.half {
            return 0.0;
        }
        let side = 2 * self.half + 1;
        f64::from(self.values[((dr + self.half) * side + dc + self.half) as usize])
    }
}

/// The Wiener filter's squared impulse response as taps: a deconvolved pixel at `p` has noise variance
/// `gain · Σ w·var_raw(p + d)` over the taps `(d, w)`, `Σ w = 1` (truncated to 99.5 % of the energy).
#[derive(Debug, Clone)]
pub(super) struct NoiseKernel {
    /// Noise-variance gain `Σ g²` of the filter (deconvolved variance per unit raw variance).
    pub(super) gain: f64,
    /// The taps by row: `(Δrow, first Δcol, offset into weights, length)`, each row's `Δcol` range
    /// contiguous (gaps between kept taps carry weight 0), rows in increasing `Δrow`.
    pub(super) rows: Vec<(i64, i64, usize, usize)>,
    /// Weights of raw pixels around the deconvolved pixel, row after row; they sum to 1.
    pub(super) weights: Vec<f64>,
}

impl NoiseKernel {
    /// Impulse response of the planned Wiener filter for `psf` (`origin` and `nsr` as in deconvolution).
    pub(super) fn new(
        psf: &Array2<f32>,
        origin: (f64, f64),
        nsr: f64,
    ) -> Result<Self, LocalizeError> {
        let n = crate::instrument::psf::fast_size(2 * psf.nrows().max(psf.ncols()) + 8);
        let mut w = Wiener::new(n, n, psf.view(), origin, nsr)
            .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?;
        let c0 = (n / 2) as i32;
        let mut delta = Array2::<f32>::zeros((n, n));
        delta[(c0 as usize, c0 as usize)] = 1.0;
        let mut resp = Array2::<f32>::zeros((n, n));
        w.apply_into(delta.view(), resp.view_mut())
            .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?;
        // resp(r) = g(r − c0); raw pixel q = p + d reaches p with weight g(−d)² = resp(c0 − d)².
        let mut taps: Vec<(i32, i32, f64)> = resp
            .indexed_iter()
            .map(|((r, c), &v)| (c0 - r as i32, c0 - c as i32, f64::from(v) * f64::from(v)))
            .collect();
        let gain: f64 = taps.iter().map(|t| t.2).sum();
        if !(gain.is_finite() && gain > 0.0) {
            return Err(LocalizeError::Profile(
                "the Wiener filter of an in-focus PSF is zero".into(),
            ));
        }
        taps.sort_by(|a, b| b.2.total_cmp(&a.2));
        let mut acc = 0.0;
        let keep = taps
            .iter()
            .position(|t| {
                acc += t.2;
                acc >= 0.995 * gain
            })
            .map_or(taps.len(), |k| k + 1);
        taps.truncate(keep);
        let kept: f64 = taps.iter().map(|t| t.2).sum();
        for t in &mut taps {
            t.2 /= kept;
        }
        // Row runs over contiguous pixels, so the local mean reads memory in order and vectorises.
        taps.sort_by_key(|t| (t.0, t.1));
        let (mut rows, mut weights) = (Vec::new(), Vec::new());
        for row in taps.chunk_by(|a, b| a.0 == b.0) {
            let (dc0, dc1) = (row[0].1, row[row.len() - 1].1);
            let start = weights.len();
            weights.resize(start + (dc1 - dc0 + 1) as usize, 0.0);
            for t in row {
                weights[start + (t.1 - dc0) as usize] = t.2;
            }
            rows.push((
                i64::from(row[0].0),
                i64::from(dc0),
                start,
                weights.len() - start,
            ));
        }
        Ok(Self {
            gain,
            rows,
            weights,
        })
    }

    /// Weighted mean raw value (e⁻) around `(row, col)` of `raw`, negative values clipped; taps outside the
    /// image are left out (weights renormalised).
    pub(super) fn local_mean(&self, raw: &Array2<f32>, row: i64, col: i64) -> f64 {
        let (h, w) = raw.dim();
        let raw = raw.as_standard_layout();
        let Some(sl) = raw.as_slice() else {
            return 0.0;
        };
        const L: usize = 4;
        let (mut s, mut ws) = ([0.0f64; L], [0.0f64; L]);
        for &(dr, dc0, start, len) in &self.rows {
            let r = row + dr;
            if r < 0 || r >= h as i64 {
                continue;
            }
            // Columns c0 … c1 − 1 of this tap row that lie inside the image.
            let c0 = col + dc0;
            let (a, b) = (c0.max(0), (c0 + len as i64).min(w as i64));
            if a >= b {
                continue;
            }
            let wt = &self.weights[start + (a - c0) as usize..start + (b - c0) as usize];
            let px = &sl[r as usize * w + a as usize..r as usize * w + b as usize];
            let (wc, wr) = wt.as_chunks::<L>();
            let (pc, pr) = px.as_chunks::<L>();
            for (wv, pv) in wc.iter().zip(pc) {
                for t in 0..L {
                    s[t] += wv[t] * f64::from(pv[t].max(0.0));
                    ws[t] += wv[t];
                }
            }
            for (t, (&wv, &pv)) in wr.iter().zip(pr).enumerate() {
                s[t] += wv * f64::from(pv.max(0.0));
                ws[t] += wv;
            }
        }
        let (s, ws): (f64, f64) = (s.iter().sum(), ws.iter().sum());
        if ws > 0.0 {
            s / ws
        } else {
            0.0
        }
    }
}

impl Localizer {
    /// Whether detection `d` of channel `c` is a side lobe of a brighter detection in `others` (the test
    /// of [`Self::drop_ghosts`] with `factor` × `ghost_margin`).
    pub(super) fn is_ghost(
        &self,
        c: usize,
        d: &Candidate,
        others: &[Candidate],
        factor: f64,
    ) -> bool {
        Self::is_ghost_of(
            &self.ghost_envelope[c],
            self.params.ghost_margin * factor,
            d,
            others,
        )
    }

    /// Whether detection `d` is at most `m` × the side-lobe envelope `env` of a brighter one in `others`.
    pub(super) fn is_ghost_of(
        env: &GhostEnvelope,
        m: f64,
        d: &Candidate,
        others: &[Candidate],
    ) -> bool {
        if m <= 0.0 {
            return false;
        }
        let hi = f64::from(d.peak - d.background);
        others.iter().any(|o| {
            let ho = f64::from(o.peak - o.background);
            (o.row != d.row || o.col != d.col)
                && ho > hi
                && hi <= m * env.at(d.row as i64 - o.row as i64, d.col as i64 - o.col as i64) * ho
        })
    }

    /// Noise σ (deconvolved frame units) at raw pixel `(row, col)` of channel `c`: the local raw variance —
    /// background, emitters' shot noise, read noise — through the Wiener filter, at least `frame_noise`.
    pub(super) fn local_noise(
        &self,
        raw: &Array2<f32>,
        row: i64,
        col: i64,
        frame_noise: f64,
        k: &NoiseKernel,
    ) -> f64 {
        let var = (self.excess * k.local_mean(raw, row, col) + self.read_var_e2)
            .max(self.params.min_variance_e2);
        frame_noise.max((k.gain * var).sqrt())
    }

    /// Drop candidates whose peak is below `threshold_sigma` × the local noise (the frame-level robust σ
    /// underestimates the noise near bright emitters, whose own shot noise dominates at low background).
    pub(super) fn drop_below_local_noise(
        &self,
        c: usize,
        raw: &Array2<f32>,
        v: &mut Vec<Candidate>,
    ) {
        let k = self.params.threshold_sigma;
        v.retain(|d| {
            let sd = self.local_noise(
                raw,
                d.row as i64,
                d.col as i64,
                f64::from(d.noise),
                &self.det_kernel[c],
            );
            f64::from(d.peak - d.background) >= k * sd
        });
    }

    /// Remove detections much dimmer than a brighter detection nearby (deconvolution artefacts).
    pub(super) fn drop_ghosts(&self, c: usize, v: &mut Vec<Candidate>) {
        let m = self.params.ghost_margin;
        let env = &self.ghost_envelope[c];
        if m <= 0.0 || v.len() < 2 {
            return;
        }
        let n = v.len();
        let mut keep = vec![true; n];
        for i in 0..n {
            let hi = f64::from(v[i].peak - v[i].background);
            for j in 0..n {
                let hj = f64::from(v[j].peak - v[j].background);
                if i == j || hj <= hi {
                    continue;
                }
                let e = env.at(
                    v[i].row as i64 - v[j].row as i64,
                    v[i].col as i64 - v[j].col as i64,
                );
                if hi <= m * e * hj {
                    keep[i] = false;
                    break;
                }
            }
        }
        let mut k = 0;
        v.retain(|_| {
            k += 1;
            keep[k - 1]
        });
    }
}

/// Normalised autocorrelation (ρ(0) = 1) of the Wiener filter `G = H*/(|H|² + nsr)` for a PSF, on a
/// `(2w−1) × (2w−1)` grid of lags (row-major, zero lag in the middle): the correlation of white noise after
/// deconvolution.
pub(super) fn wiener_noise_correlation(psf: &Array2<f32>, nsr: f64, w: usize) -> Vec<f64> {
    use rustfft::num_complex::Complex64;
    let side = 2 * w - 1;
    let n = crate::instrument::psf::fast_size(psf.nrows().max(psf.ncols()).max(2 * side) * 2);
    let mut buf = vec![Complex64::default(); n * n];
    let sum: f64 = psf.iter().map(|&v| v as f64).sum::<f64>();
    let sum = if sum.abs() > 0.0 { sum } else { 1.0 };
    for ((r, c), &v) in psf.indexed_iter() {
        buf[r * n + c] = Complex64::new(v as f64 / sum, 0.0);
    }
    let mut planner = rustfft::FftPlanner::new();
    let fwd = planner.plan_fft_forward(n);
    let inv = planner.plan_fft_inverse(n);
    crate::util::fft::fft2_square(&mut buf, n, &*fwd);
    for v in buf.iter_mut() {
        let h2 = v.norm_sqr();
        let g2 = h2 / ((h2 + nsr) * (h2 + nsr));
        *v = Complex64::new(g2, 0.0);
    }
    crate::util::fft::fft2_square(&mut buf, n, &*inv);
    let zero = buf[0].re;
    let mut out = vec![0.0; side * side];
    if zero <= 0.0 {
        out[(w - 1) * side + (w - 1)] = 1.0;
        return out;
    }
    for dr in 0..side {
        for dc in 0..side {
            let (lr, lc) = (dr as i64 - (w as i64 - 1), dc as i64 - (w as i64 - 1));
            let (ir, ic) = (
                lr.rem_euclid(n as i64) as usize,
                lc.rem_euclid(n as i64) as usize,
            );
            out[dr * side + dc] = buf[ir * n + ic].re / zero;
        }
    }
    out
}

/// Fold the response `out` around its peak into `env` (a `(2·half + 1)²` grid, row-major, offset (0, 0) at
/// its centre): each cell keeps the maximum of itself and the response at that offset from the peak divided
/// by the peak. A response without a positive finite peak leaves `env` as it is.
pub(crate) fn fold_peak_envelope(out: &Array2<f32>, half: i64, env: &mut [f32]) {
    let side = (2 * half + 1) as usize;
    let (mut pk, mut pr, mut pc) = (f32::NEG_INFINITY, 0i64, 0i64);
    for ((r, c), &v) in out.indexed_iter() {
        if v > pk {
            (pk, pr, pc) = (v, r as i64, c as i64);
        }
    }
    if !(pk.is_finite() && pk > 0.0) {
        return;
    }
    for ((r, c), &v) in out.indexed_iter() {
        let (dr, dc) = (r as i64 - pr, c as i64 - pc);
        if dr.abs() <= half && dc.abs() <= half {
            let k = ((dr + half) as usize) * side + (dc + half) as usize;
            env[k] = env[k].max(v / pk);
        }
    }
}
