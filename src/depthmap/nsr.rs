//! The Wiener noise-to-signal ratio of every depth's filters (module docs, "The depth-dependent NSR
//! default") and the noise those filters pass: the noise gain per depth, the image-optimal constant NSR of
//! each channel, and the correlation area of the cost's noise.

use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;
use realfft::num_complex::Complex;
use rustfft::FftPlanner;

use crate::depthmap::calibration::DepthCalibration;
use crate::depthmap::intensity::fused_noise_var;
use crate::depthmap::spectra::{FftBuf, Plans};
use crate::depthmap::{DepthError, DepthParams, NsrMode};
use crate::localize::deconvolve::fast_fft_len;

/// Factor between the matching NSR of [`NsrMode::Auto`] and the image-MSE-optimal Wiener NSR `K₀` it is
/// derived from (module docs; the depth error on the simulated scenes is flat for factors 10 … 40).
pub const MATCH_NSR_FACTOR: f64 = 20.0;

/// The NSRs of a sweep and the noise they pass.
pub(super) struct NsrPlan {
    /// NSR per channel per sweep depth.
    pub(super) nsr: [Vec<f64>; 2],
    /// Noise gain (output/input variance for white noise) of each filter, per channel per depth.
    pub(super) gains: [Vec<f64>; 2],
    /// Constant NSR of the two-channel Wiener fusion of the intensity.
    pub(super) fused: f64,
    /// Noise variance (photons²) of the fused intensity per depth.
    pub(super) fused_var: Vec<f64>,
    /// Correlation area (px²) of the cost's noise per depth (module docs).
    pub(super) corr_area: Vec<f64>,
}

/// The NSRs for the sweep `depths` (nm) of frames whose spectra on the canvas `plans` are `spectra`, with
/// per-pixel noise variances `noise_var` (photons²) over `n_px` pixels per channel.
///
/// # Errors
/// FFT errors.
pub(super) fn plan(
    cal: &DepthCalibration,
    params: &DepthParams,
    depths: &[f64],
    (plans, fb): (&Plans, &mut FftBuf),
    spectra: &[Vec<Complex<f32>>; 2],
    noise_var: [f64; 2],
    n_px: f64,
) -> Result<NsrPlan, DepthError> {
    let nd = depths.len();
    let (ph, pw) = cal.psf[0][0].dim();
    // NSR per channel per depth and the image-optimal NSR K₀ of each channel (for the fused intensity).
    let ns = fast_fft_len(2 * ph.max(pw));
    let hs_at = |c: usize, z: f64| {
        let mut p = Array2::<f32>::zeros((ph, pw));
        cal.psf_at(c, z, &mut p);
        otf_power(p.view(), ns)
    };
    let hs: [Vec<Vec<(f64, f64)>>; 2] = [
        depths.par_iter().map(|&z| hs_at(0, z)).collect(),
        depths.par_iter().map(|&z| hs_at(1, z)).collect(),
    ];
    let mut nsr: [Vec<f64>; 2] = [vec![0.0; nd], vec![0.0; nd]];
    let mut gains: [Vec<f64>; 2] = [vec![0.0; nd], vec![0.0; nd]];
    let mut k0s = [0.0f64; 2];
    for c in 0..2 {
        let kf = cal.nearest(cal.focus_nm[c]);
        k0s[c] = optimal_constant_nsr(
            plans,
            fb,
            cal.psf[c][kf].view(),
            &spectra[c],
            noise_var[c] * n_px,
        )?;
    }
    // Fused-intensity NSR (one per sweep): the object's noise-to-signal ratio as both channels estimate it,
    // regularised by the same factor as the matching filters (module docs).
    let nsr_fused = match params.nsr {
        NsrMode::Constant(k) => {
            for c in 0..2 {
                nsr[c] = vec![k; nd];
                gains[c] = hs[c].par_iter().map(|h| noise_gain(h, k)).collect();
            }
            k
        }
        NsrMode::Auto | NsrMode::AutoScaled(_) => {
            let mut targets = [0.0; 2];
            for c in 0..2 {
                let kf = cal.nearest(cal.focus_nm[c]);
                targets[c] = noise_gain(&hs_at(c, cal.z_nm[kf]), k0s[c]);
            }
            let target = (targets[0] * targets[1]).sqrt();
            let scale = MATCH_NSR_FACTOR
                * match params.nsr {
                    NsrMode::AutoScaled(s) => s,
                    _ => 1.0,
                };
            for c in 0..2 {
                let v: Vec<(f64, f64)> = hs[c]
                    .par_iter()
                    .map(|h| {
                        let k = nsr_for_gain(h, target) * scale;
                        (k, noise_gain(h, k))
                    })
                    .collect();
                nsr[c] = v.iter().map(|p| p.0).collect();
                gains[c] = v.iter().map(|p| p.1).collect();
            }
            scale * (k0s[0] * k0s[1]).sqrt()
        }
    };
    let fused_var = fused_noise_var(&hs, noise_var, nsr_fused);
    let corr_area = correlation_areas(&hs, &nsr, noise_var);
    Ok(NsrPlan {
        nsr,
        gains,
        fused: nsr_fused,
        fused_var,
        corr_area,
    })
}

/// Correlation area (px²) of the cost integrand e² for the noise e of the difference image of each depth
/// (module docs): noise power P = σ₁²|G₁W₂|² + σ₂²|G₂W₁|² = |H₁|²|H₂|²(σ₁²|H₂|² + σ₂²|H₁|²)/(D₁D₂)², from the
/// OTF powers `hs` and NSRs `nsr` of both channels per depth.
fn correlation_areas(
    hs: &[Vec<Vec<(f64, f64)>>; 2],
    nsr: &[Vec<f64>; 2],
    noise_var: [f64; 2],
) -> Vec<f64> {
    (0..hs[0].len())
        .into_par_iter()
        .map(|j| {
            let (k1, k2) = (nsr[0][j], nsr[1][j]);
            let (mut s1, mut s2, mut m) = (0.0, 0.0, 0.0);
            for (&(h1, mult), &(h2, _)) in hs[0][j].iter().zip(&hs[1][j]) {
                let (d1, d2) = (h1 + k1, h2 + k2);
                let pw = if d1 > 0.0 && d2 > 0.0 {
                    h1 * h2 * (noise_var[0] * h2 + noise_var[1] * h1) / (d1 * d1 * d2 * d2)
                } else {
                    0.0
                };
                s1 += mult * pw;
                s2 += mult * pw * pw;
                m += mult;
            }
            if s1 > 0.0 {
                (m * s2 / (s1 * s1)).max(1.0)
            } else {
                1.0
            }
        })
        .collect()
}

/// `|H(u)|²` of a unit-sum PSF on a small `n × n` canvas, with the multiplicity of each half-spectrum bin.
fn otf_power(psf: ArrayView2<f32>, n: usize) -> Vec<(f64, f64)> {
    let (ph, pw) = psf.dim();
    let mut planner = FftPlanner::<f64>::new();
    let fft = planner.plan_fft_forward(n);
    let sum: f64 = psf.iter().map(|&v| f64::from(v)).sum();
    let mut buf = vec![realfft::num_complex::Complex64::new(0.0, 0.0); n * n];
    for ((r, c), &v) in psf.indexed_iter() {
        buf[(r % n) * n + (c % n)] += f64::from(v) / sum;
    }
    let _ = (ph, pw);
    crate::util::fft::fft2_square(&mut buf, n, fft.as_ref());
    let mut out = Vec::with_capacity(n * (n / 2 + 1));
    for r in 0..n {
        for k in 0..=n / 2 {
            let mult = if k == 0 || k == n / 2 { 1.0 } else { 2.0 };
            out.push((buf[r * n + k].norm_sqr(), mult));
        }
    }
    out
}

/// Noise gain `mean_u |G|²` of the Wiener filter with NSR `k` for the power spectrum `hs`.
pub(super) fn noise_gain(hs: &[(f64, f64)], k: f64) -> f64 {
    let (mut s, mut m) = (0.0, 0.0);
    for &(h, mult) in hs {
        let d = h + k;
        if d > 0.0 {
            s += mult * h / (d * d);
        }
        m += mult;
    }
    s / m
}

/// NSR whose noise gain equals `target` (bisection in log NSR over 1e-9 … 1e3).
pub(super) fn nsr_for_gain(hs: &[(f64, f64)], target: f64) -> f64 {
    let (mut lo, mut hi) = (-9.0f64, 3.0f64);
    if noise_gain(hs, 10f64.powf(lo)) <= target {
        return 10f64.powf(lo);
    }
    if noise_gain(hs, 10f64.powf(hi)) >= target {
        return 10f64.powf(hi);
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if noise_gain(hs, 10f64.powf(mid)) > target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    10f64.powf(0.5 * (lo + hi))
}

/// The constant Wiener NSR that minimises the expected squared recovery error of this image with `psf`:
/// `Σ_u (K/(|H|²+K))² S(u) + |H|²/(|H|²+K)² · Nσ²` with the object power `S = max(|F|² − Nσ², 0)/|H|²`
/// estimated from the image spectrum `spec` (`noise_power` = Nσ², the white-noise level of `|F|²`); searched
/// on a 0.1-decade grid over 1e-8 … 1.
fn optimal_constant_nsr(
    plans: &Plans,
    b: &mut FftBuf,
    psf: ArrayView2<f32>,
    spec: &[Complex<f32>],
    noise_power: f64,
) -> Result<f64, DepthError> {
    let (ph, pw) = psf.dim();
    let sum: f64 = psf.iter().map(|&v| f64::from(v)).sum();
    let inv = if sum > 0.0 { (1.0 / sum) as f32 } else { 0.0 };
    plans.forward(b, |r, buf| {
        buf.iter_mut().for_each(|v| *v = 0.0);
        if r < ph {
            for c in 0..pw {
                buf[c] = psf[[r, c]] * inv;
            }
        }
    })?;
    let hp = plans.hp;
    let wc = plans.wc();
    let mut terms: Vec<(f64, f64, f64)> = Vec::with_capacity(hp * wc);
    for k in 0..wc {
        let mult = if k == 0 || k == plans.wp / 2 {
            1.0
        } else {
            2.0
        };
        for r in 0..hp {
            if k == 0 && r == 0 {
                continue;
            }
            let idx = k * hp + r;
            let h2 = f64::from(b.spec[idx].norm_sqr());
            let f2 = f64::from(spec[idx].norm_sqr());
            // Only bins clearly above the noise count as object power (|F|² of noise is exponential
            // with mean Nσ²; P(|F|² > 4Nσ²) = e⁻⁴), so noise peaks at weak |H| do not fake object power.
            let s = if h2 > 1e-12 && f2 > 4.0 * noise_power {
                (f2 - noise_power) / h2
            } else {
                0.0
            };
            terms.push((h2, s, mult));
        }
    }
    let mse = |kk: f64| -> f64 {
        terms
            .iter()
            .map(|&(h2, s, m)| {
                let d = h2 + kk;
                m * ((kk / d).powi(2) * s + h2 / (d * d) * noise_power)
            })
            .sum()
    };
    let mut best = (f64::INFINITY, 1e-3);
    for i in 0..=80 {
        let kk = 10f64.powf(-8.0 + 0.1 * i as f64);
        let e = mse(kk);
        if e < best.0 {
            best = (e, kk);
        }
    }
    Ok(best.1)
}

/// Per-pixel noise variance (photons²) of a photon-calibrated image: mean photons (Poisson) + read noise².
pub fn noise_variance(image: ArrayView2<f32>, read_noise_e: f64) -> f64 {
    let n = image.len().max(1) as f64;
    let mean: f64 = image.iter().map(|&v| f64::from(v).max(0.0)).sum::<f64>() / n;
    mean + read_noise_e * read_noise_e
}
