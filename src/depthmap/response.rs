//! The depth response (optional, module docs): fronto-parallel textured planes at known depths rendered with
//! the calibration's own PSFs, channel-1 shifts and channel maps (no simulator) at the frame's photon level
//! and noise, matched by the sweep, and the median estimated-vs-true relation inverted.

use ndarray::Array2;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::depthmap::calibration::DepthCalibration;
use crate::depthmap::spectra::{FftBuf, Plans};
use crate::depthmap::sweep::sweep;
use crate::depthmap::{param, DepthError, DepthParams};
use crate::instrument::simulate::BlobField;
use crate::localize::deconvolve::fast_fft_len;

/// Side (px) of the square crop on which the synthetic planes of [`DepthResponse::measure`] are matched.
const RESPONSE_CROP_PX: usize = 64;
/// Number of synthetic planes spread over the sweep.
const RESPONSE_PLANES: usize = 25;
/// Texture of the synthetic planes: blob σ (px) and contrast, as the simulator's extended scenes.
const RESPONSE_TEXTURE_PX: f64 = 1.2;
/// Contrast of the synthetic planes' texture (0…1).
const RESPONSE_CONTRAST: f64 = 0.6;
/// Half-width (nm) of the restricted sweep around each synthetic plane (at least 3 steps).
const RESPONSE_HALF_RANGE_NM: f64 = 900.0;

/// Response of the matcher to fronto-parallel textured planes at known depths, rendered with the
/// calibration's own PSFs, channel-1 shifts and channel maps at the frame's photon level and noise (module
/// docs). [`DepthResponse::correct`] inverts it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthResponse {
    /// True depth of each synthetic plane (nm, increasing).
    pub true_nm: Vec<f64>,
    /// Median raw estimate of each plane after a monotone (isotonic) fit (nm, non-decreasing).
    pub est_nm: Vec<f64>,
    /// Median raw estimate of each plane as measured (nm).
    pub measured_nm: Vec<f64>,
}

impl DepthResponse {
    /// Measures the response for the sweep `depths` (nm, equally spaced) and the parameters of a run, with
    /// synthetic channels whose mean photons per pixel are `means` (the frame's, for its noise level).
    ///
    /// # Errors
    /// Sweep or parameter errors of the synthetic runs.
    pub fn measure(
        cal: &DepthCalibration,
        params: &DepthParams,
        depths: &[f64],
        means: [f64; 2],
    ) -> Result<DepthResponse, DepthError> {
        let nd = depths.len();
        if nd < 3 {
            return param("depths", format!("need ≥ 3 sweep depths, got {nd}"));
        }
        let (h, w) = cal.channel_shape;
        let mut sub = cal.clone();
        sub.channel_shape = (h.min(RESPONSE_CROP_PX), w.min(RESPONSE_CROP_PX));
        let (ch, cw) = sub.channel_shape;
        let step = depths[1] - depths[0];
        let (z0, z1) = (depths[0], depths[nd - 1]);
        let half = RESPONSE_HALF_RANGE_NM.max(3.0 * step);
        let margin = ((3.0 * params.sigma_px).ceil() as usize).clamp(2, ch.min(cw) / 4);
        let ext = 2.0 * cal.psf[0][0].dim().0.max(cal.psf[0][0].dim().1) as f64;
        let field = BlobField::new(
            -ext,
            -ext,
            cw as f64 + ext,
            ch as f64 + ext,
            RESPONSE_TEXTURE_PX,
            0x5EED_DE97,
        );
        let mut true_nm = Vec::with_capacity(RESPONSE_PLANES);
        let mut measured = Vec::with_capacity(RESPONSE_PLANES);
        for i in 0..RESPONSE_PLANES {
            let z = z0 + (z1 - z0) * (i as f64 + 0.5) / RESPONSE_PLANES as f64;
            let jl = (((z - half - z0) / step).floor().max(0.0) as usize).min(nd - 3);
            let jh = (((z + half - z0) / step).ceil() as usize).clamp(jl + 2, nd - 1);
            let [a, b] = synth_plane(&sub, z, &field, means, params.read_noise_e, i as u64)?;
            let p = DepthParams {
                z_min_nm: Some(depths[jl]),
                z_max_nm: Some(depths[jh]),
                z_step_nm: Some(step),
                guided: None,
                response_correction: false,
                ..params.clone()
            };
            let (r, _) = sweep(&sub, a.view(), b.view(), &p, false)?;
            let mut v: Vec<f32> = Vec::with_capacity((ch - 2 * margin) * (cw - 2 * margin));
            for y in margin..ch - margin {
                for x in margin..cw - margin {
                    v.push(r.raw_depth_nm[[y, x]]);
                }
            }
            v.sort_by(f32::total_cmp);
            true_nm.push(z);
            measured.push(f64::from(v[v.len() / 2]));
        }
        let est_nm = isotonic(&measured);
        Ok(DepthResponse {
            true_nm,
            est_nm,
            measured_nm: measured,
        })
    }

    /// True depth (nm) for a raw estimate `est_nm`: the inverse of the monotone response, piecewise linear,
    /// continued with slope 1 beyond the outermost planes.
    pub fn correct(&self, est_nm: f64) -> f64 {
        let (e, t) = (&self.est_nm, &self.true_nm);
        let n = e.len();
        if n == 0 || !est_nm.is_finite() {
            return est_nm;
        }
        if est_nm <= e[0] {
            return t[0] + (est_nm - e[0]);
        }
        if est_nm >= e[n - 1] {
            return t[n - 1] + (est_nm - e[n - 1]);
        }
        let i = e.partition_point(|&v| v <= est_nm).clamp(1, n - 1) - 1;
        let d = e[i + 1] - e[i];
        if d <= 1e-9 {
            0.5 * (t[i] + t[i + 1])
        } else {
            t[i] + (t[i + 1] - t[i]) * (est_nm - e[i]) / d
        }
    }
}

/// Least-squares non-decreasing fit (pool adjacent violators).
pub(super) fn isotonic(v: &[f64]) -> Vec<f64> {
    let mut blocks: Vec<(f64, usize)> = Vec::with_capacity(v.len());
    for &x in v {
        blocks.push((x, 1));
        while blocks.len() > 1 {
            let (b, nb) = blocks[blocks.len() - 1];
            let (a, na) = blocks[blocks.len() - 2];
            if a <= b {
                break;
            }
            blocks.pop();
            let m = (a * na as f64 + b * nb as f64) / (na + nb) as f64;
            if let Some(last) = blocks.last_mut() {
                *last = (m, na + nb);
            }
        }
    }
    blocks
        .iter()
        .flat_map(|&(m, n)| std::iter::repeat_n(m, n))
        .collect()
}

/// Expected channel images plus Gaussian-approximated shot and read noise (photons, the calibration's channel
/// size) of a fronto-parallel plane at depth `z` textured by `field`: channel 1 is the object moved by the
/// interpolated shift `s₁(z)`, channel 2 the object warped by the inverse of the interpolated channel map, each
/// convolved with the nearest plane's PSF about its origin, scaled to the mean photons `means`.
fn synth_plane(
    cal: &DepthCalibration,
    z: f64,
    field: &BlobField,
    means: [f64; 2],
    read_noise_e: f64,
    seed: u64,
) -> Result<[Array2<f32>; 2], DepthError> {
    use rand::SeedableRng;
    let (h, w) = cal.channel_shape;
    let (ph, pw) = cal.psf[0][0].dim();
    let (hp, wp) = (fast_fft_len(h + 2 * ph), fast_fft_len(w + 2 * pw));
    let plans = Plans::new(hp, wp);
    let mut b = plans.buffers();
    let (lo, t) = cal.bracket(z);
    let k = if t < 0.5 { lo } else { lo + 1 };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xC0FF_EE00 ^ seed);
    let mut out: [Array2<f32>; 2] = [Array2::zeros((h, w)), Array2::zeros((h, w))];
    let mut obj = vec![0.0f32; hp * wp];
    for c in 0..2 {
        let (or, oc) = cal.origin_px[c];
        let (dr, dc) = (or - 0.5, oc - 0.5);
        let (nr, nc) = (dr.round(), dc.round());
        let (fr, fc) = (dr - nr, dc - nc);
        plane_object(cal, c, (lo, t), field, (fr, fc), &mut obj, wp);
        convolve(
            &plans,
            &mut b,
            &obj,
            &cal.psf[c][k],
            (nr as i64, nc as i64),
            &mut out[c],
        )?;
        expose(&mut out[c], means[c], read_noise_e, &mut rng);
    }
    Ok(out)
}

/// The object of channel `c` on the canvas (`wp` columns, the PSF window's size of padding before the
/// channel; `frac`: the sub-pixel part of the PSF origin, row/col px) for a plane at the depth between
/// planes `lo` and `lo + 1` with weight `t`: channel 1 samples the texture moved by `s₁`, channel 2 through
/// the inverse of the interpolated map (Newton iterations with the Jacobian of plane `lo`'s map), with its
/// pixel-area factor.
fn plane_object(
    cal: &DepthCalibration,
    c: usize,
    (lo, t): (usize, f64),
    field: &BlobField,
    (fr, fc): (f64, f64),
    obj: &mut [f32],
    wp: usize,
) {
    let (ph, pw) = cal.psf[0][0].dim();
    let (sa, sb) = (cal.shift1_px[lo], cal.shift1_px[lo + 1]);
    let s1 = (sa.0 + t * (sb.0 - sa.0), sa.1 + t * (sb.1 - sa.1));
    obj.par_chunks_mut(wp).enumerate().for_each(|(r, row)| {
        let qy = r as f64 - ph as f64 + 0.5 + fr;
        let mut p: (f64, f64) = (0.0, 0.0);
        for (cc, o) in row.iter_mut().enumerate() {
            let qx = cc as f64 - pw as f64 + 0.5 + fc;
            let (px, py, area) = if c == 0 {
                (qx - s1.0, qy - s1.1, 1.0)
            } else {
                // Newton iterations on Q(p) = q with the Jacobian of the first plane's map.
                if cc == 0 || !p.0.is_finite() {
                    let g = cal.maps[lo].global().inverse();
                    p = match g {
                        Some(g) => {
                            let u = g.apply(qx, qy);
                            (u.0 - sa.0, u.1 - sa.1)
                        }
                        None => (qx, qy),
                    };
                }
                let jac = cal.maps[lo].jacobian(p.0 + sa.0, p.1 + sa.1);
                let det = jac[0][0] * jac[1][1] - jac[0][1] * jac[1][0];
                if det.abs() > 1e-12 {
                    for _ in 0..4 {
                        let m = cal.map_at(lo, t, p.0, p.1);
                        let (ex, ey) = (qx - m.0, qy - m.1);
                        p.0 += (jac[1][1] * ex - jac[0][1] * ey) / det;
                        p.1 += (-jac[1][0] * ex + jac[0][0] * ey) / det;
                    }
                }
                (
                    p.0,
                    p.1,
                    if det.abs() > 1e-12 {
                        1.0 / det.abs()
                    } else {
                        1.0
                    },
                )
            };
            *o = (area * (1.0 + RESPONSE_CONTRAST * field.eval(px, py).tanh())) as f32;
        }
    });
}

/// The canvas `obj` convolved with the unit-sum `psf` placed with its integer origin `(nr, nc)` (row, col
/// px) into `img` (the channel, after the canvas' PSF-sized padding).
fn convolve(
    plans: &Plans,
    b: &mut FftBuf,
    obj: &[f32],
    psf: &Array2<f32>,
    (nr, nc): (i64, i64),
    img: &mut Array2<f32>,
) -> Result<(), DepthError> {
    let (hp, wp) = (plans.hp, plans.wp);
    let (ph, pw) = psf.dim();
    let h = img.nrows();
    let scale = 1.0 / (hp as f64 * wp as f64);
    plans.forward(b, |r, buf| buf.copy_from_slice(&obj[r * wp..(r + 1) * wp]))?;
    let ospec = b.spec.clone();
    let sum: f32 = psf.iter().sum();
    let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
    plans.forward(b, |r, buf| {
        buf.iter_mut().for_each(|v| *v = 0.0);
        let i = (r as i64 + nr).rem_euclid(hp as i64) as usize;
        if i < ph {
            for jx in 0..pw {
                let kk = (jx as i64 - nc).rem_euclid(wp as i64) as usize;
                buf[kk] += psf[[i, jx]] * inv;
            }
        }
    })?;
    debug_assert_eq!(b.spec.len(), hp * plans.wc());
    for (v, o) in b.spec.iter_mut().zip(&ospec) {
        *v = *v * *o * scale as f32;
    }
    plans.inverse(b, h + ph, |r, row| {
        if r >= ph {
            for (x, v) in img.row_mut(r - ph).iter_mut().enumerate() {
                *v = row[x + pw];
            }
        }
    })?;
    Ok(())
}

/// Scale the expected image `img` to the mean photons `mean` (if positive) and add Gaussian-approximated
/// shot and read noise (`read_noise_e` e⁻ RMS) from `rng`.
fn expose(img: &mut Array2<f32>, mean: f64, read_noise_e: f64, rng: &mut rand_chacha::ChaCha8Rng) {
    use rand_distr::{Distribution, StandardNormal};
    let (h, w) = img.dim();
    let m = img.iter().map(|&v| f64::from(v)).sum::<f64>() / (h * w) as f64;
    let level = if mean.is_finite() && mean > 0.0 && m > 0.0 {
        mean / m
    } else {
        1.0
    };
    let rn2 = read_noise_e * read_noise_e;
    for v in img.iter_mut() {
        let e = f64::from(*v) * level;
        let n: f64 = StandardNormal.sample(rng);
        *v = (e + n * (e.max(0.0) + rn2).sqrt()) as f32;
    }
}
