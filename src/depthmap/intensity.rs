//! The extended-depth-of-field intensity (module docs, "Intensity"): which recovery composes it at each
//! sweep depth, the noise of the two-channel Wiener fusion, and the conventional single-PSF recovery it is
//! compared with.

use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;

use crate::depthmap::calibration::DepthCalibration;
use crate::depthmap::kernels::sample_cubic;
use crate::depthmap::{param, DepthError, IntensityMode};
use crate::localize::deconvolve::Wiener;

/// Which recovery composes the intensity at one sweep depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Compose {
    /// Channel 1's Wiener recovery.
    Channel1,
    /// Channel 2's Wiener recovery (resampled into the reference frame).
    Channel2,
    /// The mean of both recoveries (the channels' focal planes are equally far).
    Mean,
    /// The two-channel Wiener fusion (the sum of both channels' shares).
    Fused,
}

impl Compose {
    /// The composition at depth `z` (nm) for `mode`, with the channels' focal planes at `focus_nm` and the
    /// sweep step `step` (nm): [`IntensityMode::InFocusChannel`] takes the channel whose focal plane is
    /// nearer, the mean where they are within half a step of equally far.
    pub(super) fn at(mode: IntensityMode, z: f64, focus_nm: [f64; 2], step: f64) -> Compose {
        let (d1, d2) = ((z - focus_nm[0]).abs(), (z - focus_nm[1]).abs());
        if mode == IntensityMode::Fused {
            Compose::Fused
        } else if (d1 - d2).abs() <= 0.5 * step {
            Compose::Mean
        } else if d1 < d2 {
            Compose::Channel1
        } else {
            Compose::Channel2
        }
    }

    /// The composed intensity of recoveries `v1`, `v2` (for [`Compose::Fused`] the two channels' shares).
    #[inline]
    pub(super) fn value(self, v1: f32, v2: f32) -> f32 {
        match self {
            Compose::Channel1 => v1,
            Compose::Channel2 => v2,
            Compose::Mean => 0.5 * (v1 + v2),
            Compose::Fused => v1 + v2,
        }
    }

    /// Noise variance (photons²) the composition passes, from the filters' noise gains `gains`, the
    /// channels' noise variances `noise_var` and the fused recovery's noise variance `fused_var`.
    pub(super) fn noise_var(self, gains: [f64; 2], noise_var: [f64; 2], fused_var: f64) -> f64 {
        match self {
            Compose::Channel1 => gains[0] * noise_var[0],
            Compose::Channel2 => gains[1] * noise_var[1],
            Compose::Mean => 0.25 * (gains[0] * noise_var[0] + gains[1] * noise_var[1]),
            Compose::Fused => fused_var,
        }
    }
}

/// Noise variance of the fused recovery per depth: `mean_u Σ_c |H_c|² σ_c² / (|H₁|² + |H₂|² + K)²` from the
/// OTF powers `hs` of both channels per depth, their noise variances `noise_var` and the fusion NSR `k`.
pub(super) fn fused_noise_var(
    hs: &[Vec<Vec<(f64, f64)>>; 2],
    noise_var: [f64; 2],
    k: f64,
) -> Vec<f64> {
    hs[0]
        .par_iter()
        .zip(hs[1].par_iter())
        .map(|(a, b)| {
            let (mut s, mut m) = (0.0, 0.0);
            for (&(h1, mult), &(h2, _)) in a.iter().zip(b) {
                let d = h1 + h2 + k;
                if d > 0.0 {
                    s += mult * (h1 * noise_var[0] + h2 * noise_var[1]) / (d * d);
                }
                m += mult;
            }
            s / m
        })
        .collect()
}

/// Conventional wavefront-coding recovery of one channel (thesis Fig. 4.8b/c): Wiener deconvolution with the
/// single PSF of the channel's own focal plane at constant `nsr`, returned in the first channel's reference
/// frame (channel 2 resampled with the map of that plane) so it can be compared with [`depth_map`](crate::depthmap::depth_map) output.
///
/// # Errors
/// Wrong channel size, channel not 1 or 2, deconvolution errors.
pub fn single_psf_recovery<'a>(
    cal: &DepthCalibration,
    ch1: ArrayView2<'a, f32>,
    ch2: ArrayView2<'a, f32>,
    channel: usize,
    nsr: f64,
) -> Result<Array2<f32>, DepthError> {
    let (h, w) = cal.channel_shape;
    if !(1..=2).contains(&channel) {
        return param("channel", format!("must be 1 or 2, got {channel}"));
    }
    let c = channel - 1;
    let img = if c == 0 { ch1 } else { ch2 };
    if img.dim() != (h, w) {
        return Err(DepthError::FrameSize {
            channel,
            got_rows: img.nrows(),
            got_cols: img.ncols(),
            rows: h,
            cols: w,
        });
    }
    let k = cal.nearest(cal.focus_nm[c]);
    let s1 = cal.shift1_px[k];
    let origin = if c == 0 {
        (cal.origin_px[0].0 - s1.1, cal.origin_px[0].1 - s1.0)
    } else {
        cal.origin_px[1]
    };
    let mut wf = Wiener::new(h, w, cal.psf[c][k].view(), origin, nsr)?;
    let rec = wf.apply(img)?;
    if c == 0 {
        return Ok(rec);
    }
    let flat: Vec<f32> = rec.iter().copied().collect();
    Ok(Array2::from_shape_fn((h, w), |(r, cc)| {
        let m = cal.maps[k].apply(cc as f64 + 0.5 + s1.0, r as f64 + 0.5 + s1.1);
        sample_cubic(&flat, h, w, (m.x - 0.5) as f32, (m.y - 0.5) as f32).unwrap_or(f32::NAN)
    }))
}
