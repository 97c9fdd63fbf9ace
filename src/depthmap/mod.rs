//! Dense depth maps and extended-depth-of-field intensity images of extended scenes (thesis §2.6.1, §2.7.1).
//!
//! For every candidate depth ρ of a sweep, each channel of one biplane snapshot is Wiener-deconvolved with
//! its calibrated PSF at ρ, the second channel is resampled onto the first with the calibrated channel map of
//! depth ρ, and the squared difference is aggregated with a Gaussian support (thesis Eq. 2.77–2.79):
//!
//! ```text
//! β(x, y, ρ) = [i_r1(x, y, ρ) − i_r2(M_ρ(x, y), ρ)]²,      f(x, y, ρ) = (G_σ ∗ β)(x, y)
//! ```
//!
//! Where the scene is at depth ρ both recovered images agree (β ≈ noise); elsewhere the cubic mask's
//! depth-dependent translation leaves a disparity. Per pixel the depth is `argmin_ρ f` (Eq. 2.83), refined
//! below the sweep step by the vertex of the least-squares parabola through the costs within
//! ±[`FIT_HALF_WIDTH_NM`] of the minimum (rounded to 1 … 8 steps per side, fewer at the sweep ends; the
//! vertex is kept within one step of the minimum). On tilted scenes the cost valley is skewed near its
//! bottom, so the three-point parabola of the thesis pulls the depths towards the middle of the range; the
//! wider fit integrates the valley.
//!
//! # Intensity
//! By default ([`IntensityMode::Fused`]) the intensity at each pixel is the two-channel Wiener estimate at
//! that pixel's depth ρ, `X = (H₁*·Y₁ + H₂*·Y₂) / (|H₁|² + |H₂|² + K)`, which uses each channel where its
//! MTF carries signal instead of one channel at a time: channel 1's share `H₁*·Y₁/D` is recovered in its
//! reference frame, channel 2's share `H₂*·Y₂/D` in its own frame and resampled with the depth's channel map
//! (the denominator assumes the map is locally a translation, so that `|H₂|²` is the same in both frames;
//! the calibrated maps rotate by < 1°). `K = M·√(K₀,₁·K₀,₂)`, the image-optimal constant NSRs of both
//! channels (next section) times the same factor `M` as the matching filters, for the PSF uncertainty of an
//! estimated depth; it is reported in [`DepthResult::intensity_nsr`]. [`IntensityMode::InFocusChannel`]
//! is the thesis' rule (Eq. 2.84): the recovery of the channel whose focal plane (calibrated turning point) is
//! nearer to the recovered depth, the mean of both where they are equally far.
//!
//! # Geometry
//! The calibrated PSF of plane k (`psf_stack_c.tif`) is centred on where a bead at that plane appears on the
//! focus-deconvolved image, i.e. on its reference position plus the channel's cubic translation `s_c(z_k)`
//! (the lateral table). Channel 1 is deconvolved with its origin moved by `−s_1(ρ)`, so its recovered image is
//! in the reference frame of `docs/conventions.md` (translation removed). Channel 2 is recovered with its
//! plane PSF as calibrated and sampled at `M_ρ(p + s_1(ρ))`, where `M_ρ` is the piecewise-affine plane map
//! (channel-1 px at that plane → channel-2 px at that plane) — so a point at depth ρ lands on the same pixel
//! in both. The depth, intensity and confidence maps are therefore in the first channel's reference frame,
//! one value per pixel of its region. Depths between calibration planes use linearly interpolated PSFs, maps
//! and shifts.
//!
//! # The depth-dependent NSR default
//! The thesis found a constant Wiener NSR biased the depth map (≈ 20 % slope error) and used an empirical
//! quartic `NSR(z)` rising towards the ends of the range, where the MTF loses contrast (Eq. 4.6). The reason
//! is visible in the cost: with white noise of variance σ² in both channels, `E[f(ρ)] = signal term +
//! σ²·(g₁(ρ) + g₂(ρ))`, where `g_c(ρ) = mean_u |G_c(u; ρ)|²` is the noise gain of that depth's filter. A
//! constant NSR gives filters for low-MTF depths a larger gain, which adds a ρ-dependent floor to the cost
//! and drags the minimum. [`NsrMode::Auto`] (the default) removes that floor: every filter gets the NSR
//! that gives it the *same* noise gain, so the noise term is constant over ρ. The common gain is that of
//! `M·K₀`, where `K₀` is the image-MSE-optimal constant Wiener NSR at each channel's own focus (object power
//! estimated from the image spectrum above the noise; σ² = mean photons + read noise², the Poisson + read
//! noise of a photon-calibrated frame) and `M` = [`MATCH_NSR_FACTOR`]. `K₀` alone (`M = 1`) is too small for
//! matching: the cost compares two recoveries, whose noise adds and whose high-frequency content is weak
//! where the two channels' MTFs differ, so the matching optimum is more regularised than the image optimum.
//! `M` is the one dimensionless constant left (the depth error on the simulated scenes is flat for `M` =
//! 10 … 40 at 60 and 30 dB), and unlike a constant NSR it lets the regularisation follow the frame's SNR.
//! The resulting `NSR_c(ρ)` rises where the MTF drops, like Eq. 4.6; it is reported per depth in
//! [`DepthResult::nsr`].
//!
//! # Depth response (optional)
//! [`DepthResponse`] renders fronto-parallel textured planes at known depths with the calibration's own
//! PSFs, channel-1 shifts and channel maps (no simulator), at the frame's photon level and noise, runs the
//! matcher on them and inverts the median estimated-vs-true relation (isotonic, piecewise linear). On the
//! simulated scenes the planes' response is close to the identity (the scene errors are not a global
//! depth-scale compression), so the correction is off by default ([`DepthParams::response_correction`]).
//!
//! # Confidence
//! The thesis' suggested future work: a pixel whose cost curve is flat over ρ has no reliable depth. Two
//! factors are multiplied. (1) Curve contrast: `1 − exp(−(Z/Z₀)²)` with the curve contrast in units of its own
//! noise, `Z = (mean_ρ f − min_ρ f) / min_ρ f · √(N/2)`, where `N = 4πσ²` is the number of pixels in the
//! aggregation support (the relative noise of a mean of `N` squared Gaussian values is `√(2/N)`) and
//! `Z₀` = [`CONFIDENCE_Z0`]. (2) Texture: the cost curve of a featureless region is *not* flat at high SNR,
//! because the surrounding texture rings through the wide cubic-mask PSF into the recoveries, so the curve
//! alone gives a confident wrong depth there. The second factor is `1 − exp(−(C²/C_t²)²)` with the local
//! squared contrast of the composed intensity `C² = (var_σ(I) − g·σ²) / mean_σ(I)²` (Gaussian window of the
//! aggregation σ; `g·σ²` the noise variance the chosen filter passes) and `C_t` = [`TEXTURE_CONTRAST`]:
//! the ringing floor in a featureless patch is ≈ 11 % RMS, the texture of the simulated scenes ≥ 20 %.
//!
//! # Depth noise and noise-adaptive smoothing (default)
//! Each pixel's raw depth has a predicted standard deviation [`DepthResult::depth_sd_nm`] from its cost
//! curve: the least-squares parabola `f ≈ c + b·x + a·x²` over `x = −k … k` steps gives the vertex
//! `−b/(2a)` with `sd ≈ σ_f / (2a·√Σx²)` steps, where `σ_f` is the noise of the aggregated cost. At the
//! minimum the cost is noise, and `G_σ ∗ e²` of a correlated Gaussian noise `e` has the relative standard
//! deviation `√(2·A/(4πσ²))`, with `A = N·Σ_u P(u)² / (Σ_u P(u))²` the correlation area (px²) of `e²` for
//! the noise power spectrum `P = σ₁²|G₁W₂|² + σ₂²|G₂W₁|²` of the cost's difference image at that depth. The
//! prediction follows the noise part of the error on average but ranks individual pixels poorly, so it is
//! used for smoothing, not for the confidence.
//!
//! [`DepthParams::adaptive_smoothing`] (on by default) is the guided filter of thesis §4.3 with the depth as
//! its own guide and the per-pixel noise as its ε — i.e. the local linear minimum-mean-square-error
//! estimate (Lee's filter): in a `(2r + 1)²` window (r = the aggregation σ, rounded) with confidence
//! weights, `d̂ = m + s²/(s² + n_i)·(d_i − m)`, where `m` and `V` are the window's weighted mean and variance
//! of the depth, `s² = max(V − n̄, 0)` the depth variation not explained by the noise `n̄` (mean predicted
//! variance in the window) and `n_i` the pixel's own predicted variance. Where the noise is small against
//! the depth relief the depth is left almost unchanged; at low SNR the noisy part is averaged out.
//!
//! # Prior-aligned aggregation (second pass, default)
//! The Gaussian aggregation of the first pass sums the cost curves of all neighbours *at the same ρ*. On a
//! sloped or curved surface each neighbour's valley sits at its own depth, and valleys are sharper in the
//! middle of the range than at its ends (the MTF loses contrast there), so the sum is pulled towards the
//! middle, more so for a larger σ. The second pass removes that bias: a smooth prior `d₀` (the first pass's
//! depth after the noise-adaptive filter, confidence-weighted Gaussian of σ_a) is subtracted from every
//! neighbour before aggregating, i.e. the cost of a residual `r` at pixel p is
//! `f₂(p, r) = G_σa ∗ β(·, d₀(·) + r)` (β, the unaggregated per-pixel cost, linearly interpolated between
//! sweep depths, kept from the first pass), minimised over `r` within ±[`ALIGNED_RANGE_NM`] with the same
//! parabola fit, and the depth is `d₀(p) + r̂(p)`. Each neighbour now votes at its own depth, so the
//! aggregation window can be wider ([`DepthParams::aligned_sigma_px`], default [`ALIGNED_SIGMA_PX`]) for
//! lower noise without the slope bias. The pass keeps the sweep's per-pixel cost volume (4 bytes per pixel
//! and depth) and costs one interpolation and two separable Gaussians per residual step; the confidence
//! stays that of the first pass.
//!
//! # Optional guided filter
//! [`guided_filter`] (He et al., thesis §4.3, ref. 105) with the confidence as per-pixel weight: the local
//! linear model `depth ≈ a·I + b` of the guided filter is fitted by confidence-weighted least squares in each
//! window, so confident pixels carry the fit and low-confidence pixels take the depth their textured
//! neighbours imply. Off by default (it smooths the relief at high SNR).
//!
//! # Cost and memory
//! The two frames are padded and transformed once. Per depth and channel: one forward FFT of the (padded)
//! PSF, one filter product and one inverse FFT; then one resampling, one squared difference and one separable
//! Gaussian. Depths are processed in parallel (rayon), a few at a time, into per-worker buffers allocated
//! once; a streaming per-pixel reduction keeps the minimum, up to 8 costs on either side of it, the running
//! mean and the chosen intensity; only the prior-aligned pass keeps the unaggregated cost of every depth. The
//! fused intensity costs no extra transform (its two shares replace the plain recoveries).
//!
//! # Files
//! `params.rs` (the parameters and their checks), `calibration.rs` (what the sweep needs from a calibration),
//! `spectra.rs` (the Fourier canvas), `nsr.rs` (the NSR of every filter and the noise it passes),
//! `sweep.rs` (the sweep), `minimum.rs` (the streaming minimum and the sub-step fit), `intensity.rs` (how
//! the intensity is composed; the single-PSF recovery), `confidence.rs`, `aligned.rs` (the second pass),
//! `smoothing.rs` (the noise-adaptive and guided filters), `kernels.rs` (interpolation, blur, box sums),
//! `response.rs` (the depth response); [`output`] turns a camera frame into a run and writes its files.

mod aligned;
mod calibration;
mod confidence;
mod intensity;
mod kernels;
mod minimum;
mod nsr;
pub mod output;
mod params;
mod response;
mod smoothing;
mod spectra;
mod sweep;

use ndarray::{Array2, ArrayView2};

pub use aligned::ALIGNED_RANGE_NM;
pub use calibration::DepthCalibration;
pub use confidence::{CONFIDENCE_Z0, TEXTURE_CONTRAST};
pub use intensity::single_psf_recovery;
pub use nsr::{noise_variance, MATCH_NSR_FACTOR};
pub use params::{
    sweep_depths, DepthParams, GuidedParams, IntensityMode, NsrMode, ALIGNED_SIGMA_PX,
    FIT_HALF_WIDTH_NM, MAX_DEPTHS,
};
pub use response::DepthResponse;
pub use smoothing::{guided_filter, noise_adaptive_filter};

/// Errors of the depth-map mode.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DepthError {
    /// A channel image does not have the calibration's channel size.
    #[error("channel {channel} is {got_rows}×{got_cols} px (rows×cols) but the calibration is for {rows}×{cols} px channels")]
    FrameSize {
        /// Channel (1 or 2).
        channel: usize,
        /// Rows of the image.
        got_rows: usize,
        /// Columns of the image.
        got_cols: usize,
        /// Calibrated rows.
        rows: usize,
        /// Calibrated columns.
        cols: usize,
    },
    /// The requested depth range is not covered by calibrated planes.
    #[error("depth range {z_min_nm} … {z_max_nm} nm is outside the calibrated planes {lo_nm} … {hi_nm} nm")]
    RangeOutsideCalibration {
        /// Requested minimum depth (nm).
        z_min_nm: f64,
        /// Requested maximum depth (nm).
        z_max_nm: f64,
        /// First usable calibrated plane (nm).
        lo_nm: f64,
        /// Last usable calibrated plane (nm).
        hi_nm: f64,
    },
    /// A parameter is out of range.
    #[error("{name}: {problem}")]
    Parameter {
        /// Parameter name.
        name: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// The calibration cannot be used for depth maps.
    #[error("calibration: {0}")]
    Calibration(String),
    /// An input pixel is NaN or infinite.
    #[error("channel {channel} has a non-finite pixel at row {row}, col {col}")]
    NonFinite {
        /// Channel (1 or 2).
        channel: usize,
        /// Row.
        row: usize,
        /// Column.
        col: usize,
    },
    /// The FFT library rejected a buffer (internal).
    #[error("FFT failed: {0}")]
    Fft(String),
    /// Conventional deconvolution failed.
    #[error(transparent)]
    Deconv(#[from] crate::localize::deconvolve::DeconvError),
}

fn param<T>(name: &'static str, problem: String) -> Result<T, DepthError> {
    Err(DepthError::Parameter { name, problem })
}

impl From<realfft::FftError> for DepthError {
    fn from(e: realfft::FftError) -> Self {
        DepthError::Fft(e.to_string())
    }
}

/// Output of [`depth_map`]: maps in the first channel's reference frame, plus what was used.
#[derive(Debug, Clone)]
pub struct DepthResult {
    /// Depth per pixel (nm, calibration z); after the noise-adaptive smoothing and the guided filter if
    /// they are on.
    pub depth_nm: Array2<f32>,
    /// Depth before the noise-adaptive and guided smoothing (nm): the prior-aligned pass's per-pixel depth
    /// when it is on, else the first pass's.
    pub raw_depth_nm: Array2<f32>,
    /// Composed extended-depth-of-field intensity (photons per pixel, channel-1 scale).
    pub intensity: Array2<f32>,
    /// Confidence 0…1 from the cost-curve contrast.
    pub confidence: Array2<f32>,
    /// Sweep depths (nm).
    pub depths_nm: Vec<f64>,
    /// NSR used per channel per sweep depth.
    pub nsr: [Vec<f64>; 2],
    /// Noise gain of each filter (output/input variance for white noise) per channel per depth.
    pub noise_gain: [Vec<f64>; 2],
    /// Per-pixel noise variance estimate of each channel (photons², after the gain match).
    pub noise_var: [f64; 2],
    /// Factor applied to channel 2 to match channel 1's mean level.
    pub channel2_gain: f64,
    /// Padded FFT canvas (rows, cols).
    pub canvas_px: (usize, usize),
    /// The depth response used to correct the depth scale (`None` if the correction was off).
    pub response: Option<DepthResponse>,
    /// Aggregated matching cost at the chosen depth (photons², cross-equalised recoveries).
    pub min_cost: Array2<f32>,
    /// Local variance of the composed intensity (photons², Gaussian window of σ_px).
    pub texture_var: Array2<f32>,
    /// Constant NSR of the two-channel Wiener fusion of the intensity ([`IntensityMode::Fused`]).
    pub intensity_nsr: f64,
    /// Predicted standard deviation of the raw depth (nm) from the curvature of the cost curve and the
    /// cost's noise (module docs); infinite where no parabola could be fitted.
    pub depth_sd_nm: Array2<f32>,
}

/// Dense depth map, composed intensity and confidence from one biplane snapshot (module docs).
///
/// `ch1`, `ch2`: the two channel regions (rows = y, cols = x, photons per pixel), each of the calibration's
/// channel size. Depths are on the calibration z axis (nm).
///
/// # Errors
/// [`DepthError::FrameSize`] for a channel of the wrong size, [`DepthError::RangeOutsideCalibration`] for a
/// sweep outside the usable planes, [`DepthError::Parameter`] for a bad σ, step, NSR or guided-filter
/// parameter, [`DepthError::NonFinite`] for a NaN/inf pixel.
pub fn depth_map<'a>(
    cal: &DepthCalibration,
    ch1: ArrayView2<'a, f32>,
    ch2: ArrayView2<'a, f32>,
    params: &DepthParams,
) -> Result<DepthResult, DepthError> {
    let (mut r, vol) = sweep::sweep(cal, ch1, ch2, params, params.aligned_sigma_px > 0.0)?;
    if params.response_correction {
        let n = ch1.len().max(1) as f64;
        let means = [
            ch1.iter().map(|&v| f64::from(v)).sum::<f64>() / n,
            ch2.iter().map(|&v| f64::from(v)).sum::<f64>() / n,
        ];
        let resp = DepthResponse::measure(cal, params, &r.depths_nm, means)?;
        let (lo, hi) = (r.depths_nm[0], r.depths_nm[r.depths_nm.len() - 1]);
        r.raw_depth_nm
            .mapv_inplace(|z| resp.correct(f64::from(z)).clamp(lo, hi) as f32);
        r.response = Some(resp);
    }
    let radius = (params.sigma_px.round() as usize).max(1);
    let smooth = |r: &DepthResult| -> Result<Array2<f32>, DepthError> {
        if params.adaptive_smoothing {
            noise_adaptive_filter(
                r.raw_depth_nm.view(),
                r.depth_sd_nm.view(),
                r.confidence.view(),
                radius,
            )
        } else {
            Ok(r.raw_depth_nm.clone())
        }
    };
    let mut smoothed = smooth(&r)?;
    if let Some(vol) = vol {
        // Second pass (module docs): aggregate each neighbour's cost at its own prior depth.
        let (d2, sd2) = aligned::second_pass(&vol, smoothed.view(), r.confidence.view(), params);
        r.raw_depth_nm = d2;
        r.depth_sd_nm = sd2;
        smoothed = smooth(&r)?;
    }
    r.depth_nm = match params.guided {
        Some(g) => guided_filter(smoothed.view(), r.intensity.view(), r.confidence.view(), g)?,
        None => smoothed,
    };
    Ok(r)
}

#[cfg(test)]
mod tests;
