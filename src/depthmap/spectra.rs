//! The sweep's Fourier canvas: the frames embedded in a padded periodic canvas with tapered edges and
//! transformed once, and the transfer function of a PSF placed on the canvas with a sub-pixel origin.

use ndarray::{Array2, ArrayView2};
use realfft::num_complex::Complex;

use crate::depthmap::DepthError;

/// Shared 2D real FFT plans (spectrum transposed: `spec[k·hp + r]`), one per sweep.
pub(super) type Plans = crate::localize::deconvolve::Fft2Plans<f32>;
/// Per-worker FFT buffers.
pub(super) type FftBuf = crate::localize::deconvolve::Fft2Buf<f32>;

/// Raised-cosine taper length (px) that blends the frame edges into the padding.
const TAPER_PX: f64 = 8.0;

/// Phase ramp `e^{+2πi u f / n}` (signed frequency u) that moves a kernel by `−f` samples; real `cos(πf)` at
/// an even Nyquist bin so the filter stays Hermitian.
fn ramp(u: usize, n: usize, f: f64) -> Complex<f32> {
    if n.is_multiple_of(2) && u == n / 2 {
        return Complex::new((std::f64::consts::PI * f).cos() as f32, 0.0);
    }
    let us = if u > n / 2 {
        u as f64 - n as f64
    } else {
        u as f64
    };
    let c = Complex::from_polar(1.0, 2.0 * std::f64::consts::PI * us * f / n as f64);
    Complex::new(c.re as f32, c.im as f32)
}

/// Raised-cosine weights `w[j]`, `j = 0..=gap`, falling from 1 to 0 over `len` px.
fn taper(gap: usize, len: f64) -> Vec<f32> {
    let len = len.min(gap as f64 / 2.0).max(1.0);
    (0..=gap)
        .map(|j| {
            let t = j as f64 / len;
            if t < 1.0 {
                (0.5 * (1.0 + (std::f64::consts::PI * t).cos())) as f32
            } else {
                0.0
            }
        })
        .collect()
}

/// Spectrum of a frame embedded in the periodic canvas: each padding pixel blends the nearest edge values
/// (across the periodic wrap) by a raised cosine into the mean of the border ring.
pub(super) fn frame_spectrum(
    plans: &Plans,
    b: &mut FftBuf,
    frame: ArrayView2<f32>,
) -> Result<Vec<Complex<f32>>, DepthError> {
    let (h, w) = frame.dim();
    let (hp, wp) = (plans.hp, plans.wp);
    let mut ring = 0.0f64;
    for c in 0..w {
        ring += f64::from(frame[[0, c]]) + f64::from(frame[[h - 1, c]]);
    }
    for r in 0..h {
        ring += f64::from(frame[[r, 0]]) + f64::from(frame[[r, w - 1]]);
    }
    let bg = (ring / (2 * (h + w)) as f64) as f32;
    let (gw, gh) = (wp - w, hp - h);
    let tw = taper(gw, TAPER_PX);
    let th = taper(gh, TAPER_PX);
    let extend = |r: usize, buf: &mut [f32]| {
        for (d, s) in buf.iter_mut().zip(frame.row(r)) {
            *d = *s;
        }
        let (first, last) = (buf[0] - bg, buf[w - 1] - bg);
        for j in 1..=gw {
            buf[w - 1 + j] = bg + last * tw[j] + first * tw[gw + 1 - j];
        }
    };
    let mut top = vec![0.0f32; wp];
    let mut bottom = vec![0.0f32; wp];
    extend(0, &mut top);
    extend(h - 1, &mut bottom);
    plans.forward(b, |r, buf| {
        if r < h {
            extend(r, buf);
        } else {
            let j = r + 1 - h;
            let (a, c) = (th[j], th[gh + 1 - j]);
            for ((d, &lo), &hi) in buf.iter_mut().zip(&bottom).zip(&top) {
                *d = bg + (lo - bg) * a + (hi - bg) * c;
            }
        }
    })?;
    Ok(b.spec.clone())
}

/// Transfer function `H` (transposed half spectrum, `hp × wc`) of the unit-sum `psf` placed on the canvas
/// with its zero-shift point at `origin` (row, col px, centre of first pixel 0.5): integer part by the canvas
/// placement, sub-pixel part by a phase ramp.
pub(super) fn shifted_otf(
    fplans: &Plans,
    fft: &mut FftBuf,
    psf: &Array2<f32>,
    origin: (f64, f64),
    out: &mut [Complex<f32>],
) -> Result<(), DepthError> {
    let (ph, pw) = psf.dim();
    let (hp, wp, wc) = (fplans.hp, fplans.wp, fplans.wc());
    let (dr, dc) = (origin.0 - 0.5, origin.1 - 0.5);
    let (nrr, ncc) = (dr.round(), dc.round());
    let (fr, fc) = (dr - nrr, dc - ncc);
    let (nrr, ncc) = (nrr as i64, ncc as i64);
    // Canvas row r holds PSF row i = (r + nrr) mod hp (if < ph); column k holds (k + ncc) mod wp.
    fplans.forward(fft, |r, buf| {
        buf.iter_mut().for_each(|v| *v = 0.0);
        let i = (r as i64 + nrr).rem_euclid(hp as i64) as usize;
        if i < ph {
            for jx in 0..pw {
                let k = (jx as i64 - ncc).rem_euclid(wp as i64) as usize;
                buf[k] += psf[[i, jx]];
            }
        }
    })?;
    for k in 0..wc {
        let rc = ramp(k, wp, fc);
        for r in 0..hp {
            let idx = k * hp + r;
            out[idx] = fft.spec[idx] * rc * ramp(r, hp, fr);
        }
    }
    Ok(())
}
