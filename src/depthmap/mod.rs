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
//! vertex is kept within one step of the minimum). On the tilted test scenes the cost valley is skewed near
//! its bottom, so the three-point parabola of the thesis pulls the depths towards the middle of the range
//! (bias +255 nm at −3.3 µm, −306 nm at +3.9 µm at 60 dB); the ±900 nm fit integrates the valley and lowered
//! the 60 dB rms from 168 to 148 nm (BENCHMARKS.md).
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
//! in the reference frame of CONVENTIONS.md (translation removed). Channel 2 is recovered with its plane PSF
//! as calibrated and sampled at `M_ρ(p + s_1(ρ))`, where `M_ρ` is the piecewise-affine plane map (channel-1 px
//! at that plane → channel-2 px at that plane) — so a point at depth ρ lands on the same pixel in both. The
//! depth, intensity and confidence maps are therefore in the first channel's reference frame, one value per
//! pixel of its region. Depths between calibration planes use linearly interpolated PSFs, maps and shifts.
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
//! `M` is the one dimensionless constant left; it was measured on the simulated scenes (depth error flat
//! for `M` = 10 … 40 at 60 and 30 dB, BENCHMARKS.md), and unlike a constant NSR it lets the regularisation
//! follow the frame's SNR (≈ 1.6e-4 at 60 dB, ≈ 2e-3 at 30 dB on the test scene). The resulting `NSR_c(ρ)`
//! rises where the MTF drops, like Eq. 4.6; it is reported per depth in [`DepthResult::nsr`].
//!
//! # Depth response (optional)
//! [`DepthResponse`] renders fronto-parallel textured planes at known depths with the calibration's own
//! PSFs, channel-1 shifts and channel maps (no simulator), at the frame's photon level and noise, runs the
//! matcher on them and inverts the median estimated-vs-true relation (isotonic, piecewise linear). On the
//! simulated scenes the planes' response is within ≈ ±50 nm at 60 dB (the scene errors are not a global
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
//! the ringing floor in a featureless patch is ≈ 11 % RMS, texture of the simulated scenes ≥ 20 %.
//!
//! # Depth noise and noise-adaptive smoothing (default)
//! Each pixel's raw depth has a predicted standard deviation [`DepthResult::depth_sd_nm`] from its cost
//! curve: the least-squares parabola `f ≈ c + b·x + a·x²` over `x = −k … k` steps gives the vertex
//! `−b/(2a)` with `sd ≈ σ_f / (2a·√Σx²)` steps, where `σ_f` is the noise of the aggregated cost. At the
//! minimum the cost is noise, and `G_σ ∗ e²` of a correlated Gaussian noise `e` has the relative standard
//! deviation `√(2·A/(4πσ²))`, with `A = N·Σ_u P(u)² / (Σ_u P(u))²` the correlation area (px²) of `e²` for
//! the noise power spectrum `P = σ₁²|G₁W₂|² + σ₂²|G₂W₁|²` of the cost's difference image at that depth
//! (A ≈ 5 px² at 60 dB, ≈ 9 px² at 30 dB on the test scene). On the test scene the prediction's rms
//! (≈ 260 nm at 30 dB) is close to the measured noise part of the error, but it ranks individual pixels
//! poorly (BENCHMARKS.md), so it is used for smoothing, not for the confidence.
//!
//! [`DepthParams::adaptive_smoothing`] (on by default) is the guided filter of thesis §4.3 with the depth as
//! its own guide and the per-pixel noise as its ε — i.e. the local linear minimum-mean-square-error
//! estimate (Lee's filter): in a `(2r + 1)²` window (r = the aggregation σ, rounded) with confidence
//! weights, `d̂ = m + s²/(s² + n_i)·(d_i − m)`, where `m` and `V` are the window's weighted mean and variance
//! of the depth, `s² = max(V − n̄, 0)` the depth variation not explained by the noise `n̄` (mean predicted
//! variance in the window) and `n_i` the pixel's own predicted variance. Where the noise is small against
//! the depth relief (60 dB) the depth is left almost unchanged; at 30 dB the noisy part is averaged out.
//!
//! # Prior-aligned aggregation (second pass, default)
//! The Gaussian aggregation of the first pass sums the cost curves of all neighbours *at the same ρ*. On a
//! sloped or curved surface each neighbour's valley sits at its own depth, and valleys are sharper in the
//! middle of the range than at its ends (the MTF loses contrast there), so the sum is pulled towards the
//! middle: that was most of the 60 dB error (≈ 150 nm on the tilted test scene), and it grows with σ, which
//! kept σ small and the 30 dB noise high. The second pass removes it: a smooth prior `d₀` (the first pass's
//! depth after the noise-adaptive filter, confidence-weighted Gaussian of σ_a) is subtracted from every
//! neighbour before aggregating, i.e. the cost of a residual `r` at pixel p is
//! `f₂(p, r) = G_σa ∗ β(·, d₀(·) + r)` (β, the unaggregated per-pixel cost, linearly interpolated between
//! sweep depths, kept from the first pass), minimised over `r` within ±[`ALIGNED_RANGE_NM`] with the same
//! parabola fit, and the depth is `d₀(p) + r̂(p)`. Each neighbour now votes at its own depth, so the
//! aggregation window can be wider ([`DepthParams::aligned_sigma_px`], default [`ALIGNED_SIGMA_PX`]) for
//! lower noise without the slope bias. On the test scenes: 60 dB 148 … 151 → 120 … 123 nm, 30 dB
//! 274 … 346 → 199 … 276 nm over five noise seeds (BENCHMARKS.md). The pass keeps the sweep's per-pixel
//! cost volume (4 bytes per pixel and depth) and costs one interpolation and two separable Gaussians per
//! residual step; the confidence stays that of the first pass.
//!
//! # Optional guided filter
//! [`guided_filter`] (He et al., thesis §4.3, ref. 105) with the confidence as per-pixel weight: the local
//! linear model `depth ≈ a·I + b` of the guided filter is fitted by confidence-weighted least squares in each
//! window, so confident pixels carry the fit and low-confidence pixels take the depth their textured
//! neighbours imply. Off by default (it smooths the relief at 60 dB: BENCHMARKS.md).
//!
//! # Cost and memory
//! The two frames are padded and transformed once. Per depth and channel: one forward FFT of the (padded)
//! PSF, one filter product and one inverse FFT; then one resampling, one squared difference and one separable
//! Gaussian. Depths are processed in parallel (rayon), a few at a time, into per-worker buffers allocated
//! once; a streaming per-pixel reduction keeps the minimum, up to 8 costs on either side of it, the running
//! mean and the chosen intensity; only the prior-aligned pass keeps the unaggregated cost of every depth. The fused intensity
//! costs no extra transform (its two shares replace the plain recoveries).

pub mod output;

use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;
use realfft::num_complex::Complex;
use rustfft::FftPlanner;
use serde::{Deserialize, Serialize};

use crate::localize::deconvolve::{fast_fft_len, Wiener};
use crate::profile::channel_map::PiecewiseAffine;
use crate::profile::Profile;

/// Scale `Z₀` of the curve-contrast z-score in the confidence `1 − exp(−(Z/Z₀)²)` (module docs).
pub const CONFIDENCE_Z0: f64 = 6.0;
/// Factor between the matching NSR of [`NsrMode::Auto`] and the image-MSE-optimal Wiener NSR `K₀` it is
/// derived from (module docs; measured on the simulated scenes, flat optimum between 10 and 40).
pub const MATCH_NSR_FACTOR: f64 = 20.0;
/// RMS contrast (relative to the local mean) of the recovered intensity above its noise at which the
/// texture confidence `1 − exp(−(C²/C_t²)²)` is `1 − 1/e` (module docs).
pub const TEXTURE_CONTRAST: f64 = 0.15;
/// Default half-width (nm) of the sub-step parabola fit around the cost minimum (module docs, BENCHMARKS.md:
/// ±900 nm, three steps of the 300 nm calibration spacing, gave 148 … 151 nm depth rms at 60 dB on three noise
/// seeds of the test scene where the three-point parabola gave 167 … 169 nm).
pub const FIT_HALF_WIDTH_NM: f64 = 900.0;
/// Default σ (px) of the prior-aligned aggregation pass (module docs; BENCHMARKS.md: on the test scenes
/// 8 px gave the lowest 60 dB error, 12 px the lowest 30 dB error, 10 px meets both targets with margin).
pub const ALIGNED_SIGMA_PX: f64 = 10.0;
/// Half-range (nm) of the residual depths the prior-aligned pass searches around its prior.
pub const ALIGNED_RANGE_NM: f64 = 1800.0;
/// Spacing (px) of the grid on which the channel maps are evaluated and then bilinearly interpolated.
const MAP_GRID_PX: usize = 8;
/// Raised-cosine taper length (px) that blends the frame edges into the padding.
const TAPER_PX: f64 = 8.0;
/// Largest number of sweep depths.
pub const MAX_DEPTHS: usize = 4096;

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

/// What the depth sweep needs from a calibration: per-plane PSFs and channel maps (thesis §2.7.1 items 1–2).
#[derive(Debug, Clone)]
pub struct DepthCalibration {
    /// Depth of each usable plane (nm, calibration z, strictly increasing).
    pub z_nm: Vec<f64>,
    /// PSF of each channel at each plane (rows = y, cols = x, unit sum).
    pub psf: [Vec<Array2<f32>>; 2],
    /// Zero-shift origin (row, col; px, centre of first pixel 0.5) inside each channel's PSF window.
    pub origin_px: [(f64, f64); 2],
    /// Per plane: channel-1 px at that plane → channel-2 px at that plane.
    pub maps: Vec<PiecewiseAffine>,
    /// Per plane: channel 1's cubic-mask translation relative to its reference frame (x, y px).
    pub shift1_px: Vec<(f64, f64)>,
    /// Focal plane (turning point) of each channel (nm, calibration z).
    pub focus_nm: [f64; 2],
    /// Channel region size (rows, cols) px.
    pub channel_shape: (usize, usize),
}

impl DepthCalibration {
    /// The usable planes of a calibration profile: PSFs finite in both channels and a plane map present.
    ///
    /// # Errors
    /// Fewer than 2 usable planes, inconsistent PSF sizes or a malformed plane map.
    pub fn from_profile(p: &Profile) -> Result<DepthCalibration, DepthError> {
        let np = p.z_nm.len();
        if p.psf_stacks.len() != 2 || p.psf_stacks.iter().any(|s| s.len() != np) {
            return Err(DepthError::Calibration(
                "profile has no PSF stacks for every plane (load it with Profile::load)".into(),
            ));
        }
        if p.plane_maps.len() != np {
            return Err(DepthError::Calibration(format!(
                "plane_maps.json has {} planes, profile has {np}",
                p.plane_maps.len()
            )));
        }
        let mut order: Vec<usize> = (0..np).collect();
        order.sort_by(|&a, &b| p.z_nm[a].total_cmp(&p.z_nm[b]));
        let mut cal = DepthCalibration {
            z_nm: Vec::new(),
            psf: [Vec::new(), Vec::new()],
            origin_px: p.psf.origin_px,
            maps: Vec::new(),
            shift1_px: Vec::new(),
            focus_nm: p.summary.channel_focus_nm,
            channel_shape: (p.rects[0].height, p.rects[0].width),
        };
        for k in order {
            let finite = |c: usize| {
                p.psf_stacks[c][k].iter().all(|v| v.is_finite()) && p.psf_stacks[c][k].sum() > 0.0
            };
            let Some(parts) = &p.plane_maps[k] else {
                continue;
            };
            if !(finite(0) && finite(1)) {
                continue;
            }
            if cal.z_nm.last().is_some_and(|&z| z >= p.z_nm[k]) {
                continue;
            }
            let map = PiecewiseAffine::from_parts(parts.clone())
                .map_err(|e| DepthError::Calibration(format!("plane {k} map: {e}")))?;
            cal.z_nm.push(p.z_nm[k]);
            cal.psf[0].push(p.psf_stacks[0][k].clone());
            cal.psf[1].push(p.psf_stacks[1][k].clone());
            cal.maps.push(map);
            cal.shift1_px.push(p.lateral[0].shift_px(p.z_nm[k]));
        }
        cal.validate()?;
        Ok(cal)
    }

    /// A calibration computed from the simulator's PSF model and a known channel transform (for benchmarks
    /// and tests that must not depend on `calibrate`): PSFs rendered at `z_nm` with the emitter at the window
    /// centre (so no lateral shift table is needed), maps fitted to the transform on a 9×9 grid of points.
    ///
    /// # Errors
    /// PSF model errors, fewer than 2 depths, an even or too small window.
    pub fn from_model(
        setup: &crate::instrument::setup::Setup,
        transform: &crate::instrument::simulate::ChannelTransform,
        channel_px: (usize, usize),
        z_nm: &[f64],
        window_px: usize,
    ) -> Result<DepthCalibration, DepthError> {
        use crate::instrument::psf::{Deriv, PsfModel};
        use crate::util::geometry::Rect;
        if window_px < 9 || window_px.is_multiple_of(2) {
            return param("window_px", format!("must be odd and ≥ 9, got {window_px}"));
        }
        let (w, h) = channel_px;
        let (zlo, zhi) = z_nm
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &z| {
                (a.min(z), b.max(z))
            });
        let pix = setup.pixel_size_nm;
        let base = crate::instrument::simulate::pupil_from_setup(setup);
        let off = [
            setup.channels[0].focus_offset_nm,
            setup.channels[1].focus_offset_nm,
        ];
        let scale = transform.affine.mean_scale();
        let mut p2 = base;
        p2.cubic_angle_rad += transform.affine.rotation_rad();
        let sim = |e: crate::instrument::psf::PsfError| DepthError::Calibration(e.to_string());
        let models = [
            PsfModel::new(&base, pix, zlo - off[0], zhi - off[0], 0).map_err(sim)?,
            PsfModel::new(&p2, pix / scale, zlo - off[1], zhi - off[1], 0).map_err(sim)?,
        ];
        let roi = Rect {
            x: 0,
            y: 0,
            width: window_px,
            height: window_px,
        };
        let half = window_px as f64 / 2.0;
        let mut psf: [Vec<Array2<f32>>; 2] = [Vec::new(), Vec::new()];
        for c in 0..2 {
            let m = &models[c];
            let stack: Vec<Array2<f32>> = z_nm
                .par_iter()
                .map_init(
                    || (m.scratch(), vec![0.0f64; window_px * window_px]),
                    |(s, buf), &z| {
                        let spec = m.spectrum(z - off[c], false, s);
                        let p = m.pixel_nm();
                        m.render_roi(&spec, half * p, half * p, &roi, Deriv::Value, s, buf)
                            .map_err(sim)?;
                        Ok(Array2::from_shape_fn((window_px, window_px), |(r, cc)| {
                            buf[r * window_px + cc] as f32
                        }))
                    },
                )
                .collect::<Result<_, DepthError>>()?;
            psf[c] = stack;
        }
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for i in 0..9 {
            for j in 0..9 {
                let x = w as f64 * j as f64 / 8.0;
                let y = h as f64 * i as f64 / 8.0;
                let (u, v) = transform.apply(x * pix, y * pix);
                src.push((x, y));
                dst.push((u / pix, v / pix));
            }
        }
        let map = PiecewiseAffine::fit(&src, &dst)
            .map_err(|e| DepthError::Calibration(format!("channel map: {e}")))?;
        let cal = DepthCalibration {
            z_nm: z_nm.to_vec(),
            psf,
            origin_px: [(half, half), (half, half)],
            maps: vec![map; z_nm.len()],
            shift1_px: vec![(0.0, 0.0); z_nm.len()],
            focus_nm: off,
            channel_shape: (h, w),
        };
        cal.validate()?;
        Ok(cal)
    }

    fn validate(&self) -> Result<(), DepthError> {
        let n = self.z_nm.len();
        if n < 2 {
            return Err(DepthError::Calibration(format!(
                "{n} usable planes (finite PSFs in both channels and a channel map); need ≥ 2"
            )));
        }
        if self.z_nm.windows(2).any(|w| w[1] <= w[0]) {
            return Err(DepthError::Calibration(
                "plane depths must be strictly increasing".into(),
            ));
        }
        if self.psf.iter().any(|s| s.len() != n)
            || self.maps.len() != n
            || self.shift1_px.len() != n
        {
            return Err(DepthError::Calibration(
                "PSFs, maps and shifts must have one entry per plane".into(),
            ));
        }
        let d = self.psf[0][0].dim();
        if d.0 == 0 || d.1 == 0 || self.psf.iter().flatten().any(|p| p.dim() != d) {
            return Err(DepthError::Calibration(
                "all PSF windows must have the same non-zero size".into(),
            ));
        }
        let (h, w) = self.channel_shape;
        if h < 8 || w < 8 {
            return Err(DepthError::Calibration(format!(
                "channel {h}×{w} px is too small"
            )));
        }
        Ok(())
    }

    /// First and last usable plane depth (nm).
    pub fn range_nm(&self) -> (f64, f64) {
        (self.z_nm[0], self.z_nm[self.z_nm.len() - 1])
    }

    /// Bracketing planes and weight for depth `z` (must be inside the range).
    fn bracket(&self, z: f64) -> (usize, f64) {
        let n = self.z_nm.len();
        let hi = self.z_nm.partition_point(|&v| v <= z).clamp(1, n - 1);
        let lo = hi - 1;
        let t = ((z - self.z_nm[lo]) / (self.z_nm[hi] - self.z_nm[lo])).clamp(0.0, 1.0);
        (lo, t)
    }

    /// Index of the plane nearest to `z`.
    fn nearest(&self, z: f64) -> usize {
        let mut best = 0;
        for (k, &v) in self.z_nm.iter().enumerate() {
            if (v - z).abs() < (self.z_nm[best] - z).abs() {
                best = k;
            }
        }
        best
    }
}

/// How the Wiener noise-to-signal ratio of each depth's filter is chosen. The default of [`DepthParams`] is
/// `Auto` (module docs); on the simulated scenes of `tests/depthmap.rs` it gives lower depth errors than
/// any one constant at both 60 and 30 dB (BENCHMARKS.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "value")]
pub enum NsrMode {
    /// Depth-dependent, derived from the PSFs and the image noise (module docs), the default.
    Auto,
    /// The automatic profile multiplied by a factor (> 0).
    AutoScaled(f64),
    /// One constant NSR (≥ 0) for every depth and channel (as conventional wavefront coding).
    Constant(f64),
}

/// Edge-aware smoothing of the depth map (guided filter weighted by confidence).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GuidedParams {
    /// Window radius (px); the window is `(2r + 1)²`.
    pub radius_px: usize,
    /// Regularisation ε of the guided filter, in units of (intensity / robust intensity range)².
    pub eps: f64,
}

/// Parameters of [`depth_map`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthParams {
    /// First sweep depth (nm); default: the first usable calibration plane.
    pub z_min_nm: Option<f64>,
    /// Last sweep depth (nm); default: the last usable calibration plane.
    pub z_max_nm: Option<f64>,
    /// Sweep step (nm); default: the mean calibration plane spacing.
    pub z_step_nm: Option<f64>,
    /// Standard deviation of the Gaussian cost aggregation (px, thesis Eq. 2.77).
    pub sigma_px: f64,
    /// Wiener NSR choice.
    pub nsr: NsrMode,
    /// RMS read noise (e⁻) for the noise model of the NSR default.
    pub read_noise_e: f64,
    /// Optional confidence-weighted guided-filter smoothing of the depth map.
    pub guided: Option<GuidedParams>,
    /// Correct the depth scale with the matcher's measured response to synthetic planes (module docs;
    /// off by default: it did not lower the errors on the simulated scenes, see BENCHMARKS.md).
    #[serde(default)]
    pub response_correction: bool,
    /// How the intensity image is composed (default: two-channel Wiener fusion).
    #[serde(default)]
    pub intensity: IntensityMode,
    /// Half-width (nm) of the least-squares parabola fitted to the cost curve around its minimum for the
    /// sub-step depth (module docs); rounded to whole sweep steps, 1 … 8 steps on each side.
    #[serde(default = "default_fit_half_width_nm")]
    pub fit_half_width_nm: f64,
    /// Noise-adaptive smoothing of the depth map (module docs: the depth-guided filter with the predicted
    /// per-pixel depth noise as ε); on by default. `raw_depth_nm` is always the unsmoothed depth.
    #[serde(default = "default_adaptive_smoothing")]
    pub adaptive_smoothing: bool,
    /// σ (px) of the prior-aligned second aggregation pass (module docs), also the smoothing of its prior;
    /// 0 = off (the depth of the first pass). Default [`ALIGNED_SIGMA_PX`].
    #[serde(default = "default_aligned_sigma_px")]
    pub aligned_sigma_px: f64,
}

/// Default of [`DepthParams::aligned_sigma_px`]: [`ALIGNED_SIGMA_PX`].
fn default_aligned_sigma_px() -> f64 {
    ALIGNED_SIGMA_PX
}

/// Default of [`DepthParams::adaptive_smoothing`]: on.
fn default_adaptive_smoothing() -> bool {
    true
}

/// Default of [`DepthParams::fit_half_width_nm`]: [`FIT_HALF_WIDTH_NM`].
fn default_fit_half_width_nm() -> f64 {
    FIT_HALF_WIDTH_NM
}

/// How the extended-depth-of-field intensity is composed from the two channels at each pixel's depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IntensityMode {
    /// Two-channel Wiener fusion `X = Σ_c H_c*·Y_c / (Σ_c |H_c|² + K)` with the PSFs of the pixel's depth
    /// (module docs), the default.
    #[default]
    Fused,
    /// The Wiener recovery of the channel whose focal plane is nearer to the pixel's depth, the mean of both
    /// where they are equally far (thesis Eq. 2.84).
    InFocusChannel,
}

impl Default for DepthParams {
    fn default() -> Self {
        DepthParams {
            z_min_nm: None,
            z_max_nm: None,
            z_step_nm: None,
            sigma_px: 6.0,
            nsr: NsrMode::Auto,
            read_noise_e: 0.0,
            guided: None,
            response_correction: false,
            intensity: IntensityMode::Fused,
            fit_half_width_nm: FIT_HALF_WIDTH_NM,
            adaptive_smoothing: true,
            aligned_sigma_px: ALIGNED_SIGMA_PX,
        }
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

// ---------------------------------------------------------------------------------------------------------
// FFT plans and buffers.

impl From<realfft::FftError> for DepthError {
    fn from(e: realfft::FftError) -> Self {
        DepthError::Fft(e.to_string())
    }
}

/// Shared 2D real FFT plans (spectrum transposed: `spec[k·hp + r]`), one per sweep.
type Plans = crate::localize::deconvolve::Fft2Plans<f32>;
/// Per-worker FFT buffers.
type FftBuf = crate::localize::deconvolve::Fft2Buf<f32>;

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
fn frame_spectrum(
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

// ---------------------------------------------------------------------------------------------------------
// NSR planning.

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
fn noise_gain(hs: &[(f64, f64)], k: f64) -> f64 {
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
fn nsr_for_gain(hs: &[(f64, f64)], target: f64) -> f64 {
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

/// Interpolated unit-sum PSF of channel `c` at depth `z` into `out`.
fn psf_at(cal: &DepthCalibration, c: usize, z: f64, out: &mut Array2<f32>) {
    let (lo, t) = cal.bracket(z);
    let (a, b) = (&cal.psf[c][lo], &cal.psf[c][lo + 1]);
    let t = t as f32;
    let mut s = 0.0f64;
    for ((o, &x), &y) in out.iter_mut().zip(a.iter()).zip(b.iter()) {
        *o = (1.0 - t) * x + t * y;
        s += f64::from(*o);
    }
    if s > 0.0 {
        let inv = (1.0 / s) as f32;
        out.mapv_inplace(|v| v * inv);
    }
}

/// Per-pixel noise variance (photons²) of a photon-calibrated image: mean photons (Poisson) + read noise².
pub fn noise_variance(image: ArrayView2<f32>, read_noise_e: f64) -> f64 {
    let n = image.len().max(1) as f64;
    let mean: f64 = image.iter().map(|&v| f64::from(v).max(0.0)).sum::<f64>() / n;
    mean + read_noise_e * read_noise_e
}

// ---------------------------------------------------------------------------------------------------------
// The sweep.

/// Per-depth plan: PSF interpolation, channel-1 shift, map grid, NSRs.
struct DepthPlan {
    z: f64,
    shift1: (f64, f64),
    nsr: [f64; 2],
    /// Which channel composes the intensity: 0, 1, 2 = mean of both, 3 = two-channel Wiener fusion.
    pick: u8,
}

/// Per-worker buffers of one depth.
struct Slot {
    fft: FftBuf,
    psf: Array2<f32>,
    r1: Vec<f32>,
    r2: Vec<f32>,
    beta: Vec<f32>,
    wgt: Vec<f32>,
    tmp: Vec<f32>,
    tmp2: Vec<f32>,
    cost: Vec<f32>,
    comp: Vec<f32>,
    grid: Vec<(f32, f32)>,
    /// Wiener filter `G_c / (hp·wp)` and effective transfer `W_c = |H_c|² / (|H_c|² + K_c)` per channel.
    g: [Vec<Complex<f32>>; 2],
    /// Fused-intensity filter `H_c* / (|H₁|² + |H₂|² + K) / (hp·wp)` per channel (empty unless fusing).
    gf: [Vec<Complex<f32>>; 2],
    wt: [Vec<f32>; 2],
    /// Cross-equalised recoveries used for the cost.
    x1: Vec<f32>,
    x2: Vec<f32>,
}

/// Most costs kept on each side of the running minimum for the sub-step fit.
const SIDE: usize = 8;

/// Streaming per-pixel reduction over depths: the minimum, the [`SIDE`] costs on either side of it (NaN past
/// the sweep ends), the running sum and the intensity candidate at the minimum.
#[derive(Clone, Copy)]
struct Px {
    best: f32,
    j: u32,
    /// Costs at `j − SIDE … j − 1`.
    lo: [f32; SIDE],
    /// Costs at `j + 1 … j + SIDE`.
    hi: [f32; SIDE],
    /// Ring of the last `SIDE` costs seen: the cost of depth `j'` at `j' mod SIDE`.
    prev: [f32; SIDE],
    sum: f32,
    inten: f32,
    /// How many costs after the minimum are still to be recorded.
    need: u8,
}

impl Px {
    fn new() -> Px {
        Px {
            best: f32::INFINITY,
            j: 0,
            lo: [f32::NAN; SIDE],
            hi: [f32::NAN; SIDE],
            prev: [f32::NAN; SIDE],
            sum: 0.0,
            inten: f32::NAN,
            need: 0,
        }
    }

    #[inline]
    fn update(&mut self, j: u32, f: f32, comp: f32) {
        if self.need > 0 {
            self.hi[SIDE - self.need as usize] = f;
            self.need -= 1;
        }
        if f < self.best {
            self.best = f;
            self.j = j;
            // Unwritten ring slots (j < SIDE) are still NaN.
            for (i, v) in self.lo.iter_mut().enumerate() {
                *v = self.prev[(j as usize + i) % SIDE];
            }
            self.hi = [f32::NAN; SIDE];
            self.need = SIDE as u8;
            self.inten = comp;
        }
        self.sum += f;
        self.prev[j as usize % SIDE] = f;
    }

    /// Sub-step offset of the minimum (in sweep steps): vertex of the least-squares parabola through the
    /// minimum and up to `n` (≤ [`SIDE`]) costs on each side (fewer at the sweep ends, at least one); 0 if
    /// there is no neighbour on one side or the fitted curvature is not positive. Clamped to ±`limit`.
    /// Also returns the fitted curvature `a` (cost per step²) and the number `k` of costs used per side.
    fn vertex(&self, n: usize, limit: f64) -> (f64, f64, usize) {
        let mut k = 0;
        while k < n.min(SIDE)
            && self.lo[SIDE - 1 - k].is_finite()
            && self.hi[k].is_finite()
            && self.lo[SIDE - 1 - k] < f32::MAX
            && self.hi[k] < f32::MAX
        {
            k += 1;
        }
        if k == 0 {
            return (0.0, 0.0, 0);
        }
        // f ≈ c + b·x + a·x² on x = −k … k.
        let (mut s0, mut s2, mut s4, mut sf, mut sxf, mut sx2f) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for i in 0..=2 * k {
            let x = i as f64 - k as f64;
            let f = f64::from(if i < k {
                self.lo[SIDE - k + i]
            } else if i == k {
                self.best
            } else {
                self.hi[i - k - 1]
            });
            s0 += 1.0;
            s2 += x * x;
            s4 += x * x * x * x;
            sf += f;
            sxf += x * f;
            sx2f += x * x * f;
        }
        let a = (s0 * sx2f - s2 * sf) / (s0 * s4 - s2 * s2);
        let b = sxf / s2;
        if a > 0.0 {
            ((-b / (2.0 * a)).clamp(-limit, limit), a, k)
        } else {
            (0.0, a, k)
        }
    }
}

/// Keys cubic-convolution weights (a = −0.5) for fractional offset `t` ∈ [0, 1).
#[inline]
fn keys(t: f32) -> [f32; 4] {
    let a = -0.5f32;
    let w = |x: f32| {
        let x = x.abs();
        if x < 1.0 {
            (a + 2.0) * x * x * x - (a + 3.0) * x * x + 1.0
        } else if x < 2.0 {
            a * x * x * x - 5.0 * a * x * x + 8.0 * a * x - 4.0 * a
        } else {
            0.0
        }
    };
    [w(1.0 + t), w(t), w(1.0 - t), w(2.0 - t)]
}

/// Cubic interpolation of a row-major `h × w` image at array coordinates (x = col, y = row); `None` outside
/// `[0, w−1] × [0, h−1]`.
#[inline]
fn sample_cubic(img: &[f32], h: usize, w: usize, x: f32, y: f32) -> Option<f32> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) {
        return None;
    }
    let (x0, y0) = (x.floor(), y.floor());
    let (wx, wy) = (keys(x - x0), keys(y - y0));
    let (x0, y0) = (x0 as isize, y0 as isize);
    let mut acc = 0.0f32;
    for (i, &ay) in wy.iter().enumerate() {
        let r = (y0 - 1 + i as isize).clamp(0, h as isize - 1) as usize;
        let row = &img[r * w..(r + 1) * w];
        let mut s = 0.0f32;
        for (jj, &ax) in wx.iter().enumerate() {
            let c = (x0 - 1 + jj as isize).clamp(0, w as isize - 1) as usize;
            s += ax * row[c];
        }
        acc += ay * s;
    }
    Some(acc)
}

/// Normalised Gaussian kernel of standard deviation `sigma` px, radius ⌈3σ⌉.
fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let rad = (3.0 * sigma).ceil() as usize;
    let v: Vec<f64> = (0..=2 * rad)
        .map(|i| {
            let d = i as f64 - rad as f64;
            (-0.5 * d * d / (sigma * sigma)).exp()
        })
        .collect();
    let s: f64 = v.iter().sum();
    v.iter().map(|x| (x / s) as f32).collect()
}

/// Channel 1's cubic-mask translation (x, y px) at depth `z`, interpolated between planes.
fn shift1_at(cal: &DepthCalibration, z: f64) -> (f64, f64) {
    let (lo, t) = cal.bracket(z);
    let (a, b) = (cal.shift1_px[lo], cal.shift1_px[lo + 1]);
    (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
}

/// Transfer function `H` (transposed half spectrum, `hp × wc`) of the unit-sum `psf` placed on the canvas
/// with its zero-shift point at `origin` (row, col px, centre of first pixel 0.5): integer part by the canvas
/// placement, sub-pixel part by a phase ramp.
fn shifted_otf(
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

/// Texture factor `1 − exp(−(C²/C_t²)²)` of a local squared contrast `C²` (module docs).
fn texture_factor(c2: f64) -> f64 {
    let q = c2 / (TEXTURE_CONTRAST * TEXTURE_CONTRAST);
    1.0 - (-q * q).exp()
}

/// Separable Gaussian blur with zero padding: `out = G ∗ inp` (row-major `h × w`). Both passes are
/// tap-by-tap AXPYs over whole rows (vectorised), not per-pixel dot products.
fn blur(inp: &[f32], out: &mut [f32], tmp: &mut [f32], h: usize, w: usize, k: &[f32]) {
    let r = (k.len() / 2) as isize;
    for y in 0..h {
        let row = &inp[y * w..(y + 1) * w];
        let o = &mut tmp[y * w..(y + 1) * w];
        o.iter_mut().for_each(|v| *v = 0.0);
        for (t, &kv) in k.iter().enumerate() {
            // o[x] += kv · row[x + d] for the x where x + d is inside the row.
            let d = t as isize - r;
            let (x0, x1) = (
                (-d).max(0) as usize,
                (w as isize - d).clamp(0, w as isize) as usize,
            );
            if x0 >= x1 {
                continue;
            }
            let src = &row[(x0 as isize + d) as usize..(x1 as isize + d) as usize];
            for (ov, &v) in o[x0..x1].iter_mut().zip(src) {
                *ov += kv * v;
            }
        }
    }
    out.iter_mut().for_each(|v| *v = 0.0);
    for (t, &kv) in k.iter().enumerate() {
        let dy = t as isize - r;
        for y in 0..h {
            let ys = y as isize + dy;
            if ys < 0 || ys >= h as isize {
                continue;
            }
            let src = &tmp[ys as usize * w..(ys as usize + 1) * w];
            let dst = &mut out[y * w..(y + 1) * w];
            for (d, &s) in dst.iter_mut().zip(src) {
                *d += kv * s;
            }
        }
    }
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
    let (mut r, vol) = sweep(cal, ch1, ch2, params, params.aligned_sigma_px > 0.0)?;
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
        let step = vol.step;
        let fit_n = ((params.fit_half_width_nm / step).round() as usize).clamp(1, SIDE);
        let sa = params.aligned_sigma_px;
        let max_steps = ((ALIGNED_RANGE_NM / step).round() as usize).clamp(2, 64);
        let prior = weighted_gaussian(smoothed.view(), r.confidence.view(), sa);
        let (d2, sd2) = aligned_pass(&vol, prior.view(), sa, fit_n, max_steps);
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

/// Validate the sweep parameters of [`depth_map`] against `cal` and list the sweep depths (nm); the checks
/// `depth_map` makes before any work (the service runs them before queueing).
///
/// # Errors
/// [`DepthError::Parameter`] or [`DepthError::RangeOutsideCalibration`].
pub fn sweep_depths(cal: &DepthCalibration, params: &DepthParams) -> Result<Vec<f64>, DepthError> {
    let sigma = params.sigma_px;
    if !(sigma.is_finite() && (0.3..=64.0).contains(&sigma)) {
        return param("sigma_px", format!("must be in 0.3 … 64 px, got {sigma}"));
    }
    if !(params.read_noise_e.is_finite() && params.read_noise_e >= 0.0) {
        return param(
            "read_noise_e",
            format!("must be finite and ≥ 0, got {}", params.read_noise_e),
        );
    }
    match params.nsr {
        NsrMode::Constant(k) if !(k.is_finite() && k >= 0.0) => {
            return param("nsr", format!("must be finite and ≥ 0, got {k}"))
        }
        NsrMode::AutoScaled(k) if !(k.is_finite() && k > 0.0) => {
            return param("nsr", format!("scale must be finite and > 0, got {k}"))
        }
        _ => {}
    }
    let sa = params.aligned_sigma_px;
    if !(sa == 0.0 || (sa.is_finite() && (0.3..=64.0).contains(&sa))) {
        return param(
            "aligned_sigma_px",
            format!("must be 0 (off) or in 0.3 … 64 px, got {sa}"),
        );
    }
    let fw = params.fit_half_width_nm;
    if !(fw.is_finite() && fw >= 0.0) {
        return param(
            "fit_half_width_nm",
            format!("must be finite and ≥ 0, got {fw}"),
        );
    }
    if let Some(g) = params.guided {
        if g.radius_px == 0 || g.radius_px > 256 {
            return param(
                "guided.radius_px",
                format!("must be 1 … 256, got {}", g.radius_px),
            );
        }
        if !(g.eps.is_finite() && g.eps > 0.0) {
            return param(
                "guided.eps",
                format!("must be finite and > 0, got {}", g.eps),
            );
        }
    }

    // Sweep depths.
    let (lo, hi) = cal.range_nm();
    let z0 = params.z_min_nm.unwrap_or(lo);
    let z1 = params.z_max_nm.unwrap_or(hi);
    if !(z0.is_finite() && z1.is_finite() && z0 < z1) {
        return param(
            "z_min_nm/z_max_nm",
            format!("need finite z_min < z_max, got {z0} … {z1}"),
        );
    }
    let tol = 1e-6 * (hi - lo);
    if z0 < lo - tol || z1 > hi + tol {
        return Err(DepthError::RangeOutsideCalibration {
            z_min_nm: z0,
            z_max_nm: z1,
            lo_nm: lo,
            hi_nm: hi,
        });
    }
    let step = params
        .z_step_nm
        .unwrap_or((hi - lo) / (cal.z_nm.len().max(2) - 1) as f64);
    if !(step.is_finite() && step > 0.0) {
        return param("z_step_nm", format!("must be finite and > 0, got {step}"));
    }
    let nd = ((z1 - z0) / step + 1e-9).floor() as usize + 1;
    if !(3..=MAX_DEPTHS).contains(&nd) {
        return param(
            "z_step_nm",
            format!("gives {nd} depths over {z0} … {z1} nm; need 3 … {MAX_DEPTHS}"),
        );
    }
    Ok((0..nd).map(|j| z0 + j as f64 * step).collect())
}

/// The sweep of [`depth_map`] without the response correction and smoothing (`depth_nm` = `raw_depth_nm`).
fn sweep<'a>(
    cal: &DepthCalibration,
    ch1: ArrayView2<'a, f32>,
    ch2: ArrayView2<'a, f32>,
    params: &DepthParams,
    keep_volume: bool,
) -> Result<(DepthResult, Option<CostVolume>), DepthError> {
    let (h, w) = cal.channel_shape;
    for (i, ch) in [ch1, ch2].iter().enumerate() {
        if ch.dim() != (h, w) {
            return Err(DepthError::FrameSize {
                channel: i + 1,
                got_rows: ch.nrows(),
                got_cols: ch.ncols(),
                rows: h,
                cols: w,
            });
        }
        if let Some(((r, c), _)) = ch.indexed_iter().find(|(_, v)| !v.is_finite()) {
            return Err(DepthError::NonFinite {
                channel: i + 1,
                row: r,
                col: c,
            });
        }
    }
    let depths = sweep_depths(cal, params)?;
    let nd = depths.len();
    // nd ≥ 3 (checked by sweep_depths).
    let step = depths[1] - depths[0];
    let sigma = params.sigma_px;

    // Channel gain match and noise model.
    let n_px = (h * w) as f64;
    let m1 = ch1.iter().map(|&v| f64::from(v)).sum::<f64>() / n_px;
    let m2 = ch2.iter().map(|&v| f64::from(v)).sum::<f64>() / n_px;
    let gain2 = if m1 > 0.0 && m2 > 0.0 { m1 / m2 } else { 1.0 };
    let ch2s = ch2.mapv(|v| v * gain2 as f32);
    let frames: [ArrayView2<f32>; 2] = [ch1.view(), ch2s.view()];
    let rn = params.read_noise_e;
    let noise_var = [
        noise_variance(ch1, rn),
        noise_variance(ch2, rn) * gain2 * gain2,
    ];

    let (ph, pw) = cal.psf[0][0].dim();
    // FFT canvas and frame spectra.
    let hp = fast_fft_len(h + ph.max(16));
    let wp = fast_fft_len(w + pw.max(16));
    let fplans = Plans::new(hp, wp);
    let wc = fplans.wc();
    let mut fb = fplans.buffers();
    let spectra = [
        frame_spectrum(&fplans, &mut fb, frames[0])?,
        frame_spectrum(&fplans, &mut fb, frames[1])?,
    ];

    // NSR per channel per depth and the image-optimal NSR K₀ of each channel (for the fused intensity).
    let ns = fast_fft_len(2 * ph.max(pw));
    let hs_at = |c: usize, z: f64| {
        let mut p = Array2::<f32>::zeros((ph, pw));
        psf_at(cal, c, z, &mut p);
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
            &fplans,
            &mut fb,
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
    let fuse_all = params.intensity == IntensityMode::Fused;
    // Noise variance of the fused recovery per depth: mean_u Σ_c |H_c|² σ_c² / (|H₁|² + |H₂|² + K)².
    let fused_var: Vec<f64> = hs[0]
        .par_iter()
        .zip(hs[1].par_iter())
        .map(|(a, b)| {
            let (mut s, mut m) = (0.0, 0.0);
            for (&(h1, mult), &(h2, _)) in a.iter().zip(b) {
                let d = h1 + h2 + nsr_fused;
                if d > 0.0 {
                    s += mult * (h1 * noise_var[0] + h2 * noise_var[1]) / (d * d);
                }
                m += mult;
            }
            s / m
        })
        .collect();
    // Correlation area (px²) of the cost integrand e² for the noise e of the difference image of each depth
    // (module docs): noise power P = σ₁²|G₁W₂|² + σ₂²|G₂W₁|² = |H₁|²|H₂|²(σ₁²|H₂|² + σ₂²|H₁|²)/(D₁D₂)².
    let corr_area: Vec<f64> = (0..nd)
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
        .collect();
    drop(hs);

    let plans: Vec<DepthPlan> = depths
        .iter()
        .enumerate()
        .map(|(j, &z)| {
            let (d1, d2) = ((z - cal.focus_nm[0]).abs(), (z - cal.focus_nm[1]).abs());
            let pick = if fuse_all {
                3
            } else if (d1 - d2).abs() <= 0.5 * step {
                2
            } else if d1 < d2 {
                0
            } else {
                1
            };
            DepthPlan {
                z,
                shift1: shift1_at(cal, z),
                nsr: [nsr[0][j], nsr[1][j]],
                pick,
            }
        })
        .collect();

    // Map grids per calibration plane: channel-1 px p (grid nodes at multiples of MAP_GRID_PX) →
    // M_k(p + s1(z_k)) in channel-2 px. Interpolated per depth between planes.
    let gx = w.div_ceil(MAP_GRID_PX) + 1;
    let gy = h.div_ceil(MAP_GRID_PX) + 1;
    let plane_grids: Vec<Vec<(f64, f64)>> = (0..cal.z_nm.len())
        .into_par_iter()
        .map(|k| {
            let s = cal.shift1_px[k];
            let mut g = Vec::with_capacity(gx * gy);
            for i in 0..gy {
                for jx in 0..gx {
                    let (x, y) = ((jx * MAP_GRID_PX) as f64, (i * MAP_GRID_PX) as f64);
                    let m = cal.maps[k].apply(x + s.0, y + s.1);
                    g.push((m.x, m.y));
                }
            }
            g
        })
        .collect();

    // Gaussian kernel of the aggregation.
    let kern = gaussian_kernel(sigma);
    let scale = 1.0 / (hp as f64 * wp as f64);

    // Normaliser G ∗ 1 of the cost where every pixel of the window is valid (zero-padded borders).
    let wnorm = blurred_ones(h, w, &kern);

    let nthreads = rayon::current_num_threads().max(1);
    let nslots = nthreads.min(nd);
    let mut slots: Vec<Slot> = (0..nslots)
        .map(|_| Slot {
            fft: fplans.buffers(),
            psf: Array2::zeros((ph, pw)),
            r1: vec![0.0; h * w],
            r2: vec![0.0; h * w],
            beta: vec![0.0; h * w],
            wgt: vec![0.0; h * w],
            tmp: vec![0.0; h * w],
            tmp2: vec![0.0; h * w],
            cost: vec![0.0; h * w],
            comp: vec![0.0; h * w],
            grid: vec![(0.0, 0.0); gx * gy],
            g: [
                vec![Complex::new(0.0, 0.0); hp * wc],
                vec![Complex::new(0.0, 0.0); hp * wc],
            ],
            gf: if fuse_all {
                [
                    vec![Complex::new(0.0, 0.0); hp * wc],
                    vec![Complex::new(0.0, 0.0); hp * wc],
                ]
            } else {
                [Vec::new(), Vec::new()]
            },
            wt: [vec![0.0; hp * wc], vec![0.0; hp * wc]],
            x1: vec![0.0; h * w],
            x2: vec![0.0; h * w],
        })
        .collect();
    let mut state = vec![Px::new(); h * w];
    let mut volume = if keep_volume {
        vec![f32::NAN; nd * h * w]
    } else {
        Vec::new()
    };

    let process = |j: usize, s: &mut Slot| -> Result<(), DepthError> {
        let dp = &plans[j];
        let fuse = dp.pick == 3;
        for c in 0..2 {
            psf_at(cal, c, dp.z, &mut s.psf);
            let origin = if c == 0 {
                (
                    cal.origin_px[0].0 - dp.shift1.1,
                    cal.origin_px[0].1 - dp.shift1.0,
                )
            } else {
                cal.origin_px[1]
            };
            shifted_otf(&fplans, &mut s.fft, &s.psf, origin, &mut s.g[c])?;
        }
        // Filters from the transfers H_c held in g: Wiener G_c, effective transfer W_c and, for the fused
        // intensity, H_c* / (|H₁|² + |H₂|² + K).
        let (k1, k2, kf) = (dp.nsr[0] as f32, dp.nsr[1] as f32, nsr_fused as f32);
        let sc = scale as f32;
        let [g1, g2] = &mut s.g;
        let [w1, w2] = &mut s.wt;
        let [f1, f2] = &mut s.gf;
        for idx in 0..hp * wc {
            let (a, b) = (g1[idx], g2[idx]);
            let (p1, p2) = (a.norm_sqr(), b.norm_sqr());
            let (d1, d2) = (p1 + k1, p2 + k2);
            if d1 > 0.0 {
                g1[idx] = a.conj() * (sc / d1);
                w1[idx] = p1 / d1;
            } else {
                g1[idx] = Complex::new(0.0, 0.0);
                w1[idx] = 0.0;
            }
            if d2 > 0.0 {
                g2[idx] = b.conj() * (sc / d2);
                w2[idx] = p2 / d2;
            } else {
                g2[idx] = Complex::new(0.0, 0.0);
                w2[idx] = 0.0;
            }
            if fuse {
                let df = p1 + p2 + kf;
                let inv = if df > 0.0 { sc / df } else { 0.0 };
                f1[idx] = a.conj() * inv;
                f2[idx] = b.conj() * inv;
            }
        }
        // Recoveries: intensity parts (plain Wiener or the fused filter's share of each channel) and
        // cross-equalised (cost): channel c's recovery low-passed by the other channel's effective transfer, so
        // that both have the transfer W₁·W₂ at the true depth.
        for (c, cross) in [(0usize, false), (1, false), (0, true), (1, true)] {
            let spec = &spectra[c];
            let g = if fuse && !cross { &s.gf[c] } else { &s.g[c] };
            let wo = &s.wt[1 - c];
            for (idx, v) in s.fft.spec.iter_mut().enumerate() {
                let mut x = spec[idx] * g[idx];
                if cross {
                    x *= wo[idx];
                }
                *v = x;
            }
            let out = match (c, cross) {
                (0, false) => &mut s.r1,
                (1, false) => &mut s.r2,
                (0, true) => &mut s.x1,
                _ => &mut s.x2,
            };
            fplans.inverse(&mut s.fft, h, |r, row| {
                out[r * w..(r + 1) * w].copy_from_slice(&row[..w]);
            })?;
        }
        // Map grid for this depth.
        let (lo, t) = cal.bracket(dp.z);
        for (g, (a, b)) in s
            .grid
            .iter_mut()
            .zip(plane_grids[lo].iter().zip(&plane_grids[lo + 1]))
        {
            *g = (
                (a.0 + t * (b.0 - a.0)) as f32,
                (a.1 + t * (b.1 - a.1)) as f32,
            );
        }
        // Resample channel 2, squared difference, intensity candidate.
        let mut any_invalid = false;
        let inv_g = 1.0 / MAP_GRID_PX as f32;
        for r in 0..h {
            let yc = r as f32 + 0.5;
            let gyf = yc * inv_g;
            let iy = (gyf as usize).min(gy - 2);
            let ty = gyf - iy as f32;
            for c in 0..w {
                let xc = c as f32 + 0.5;
                let gxf = xc * inv_g;
                let ix = (gxf as usize).min(gx - 2);
                let tx = gxf - ix as f32;
                let g00 = s.grid[iy * gx + ix];
                let g01 = s.grid[iy * gx + ix + 1];
                let g10 = s.grid[(iy + 1) * gx + ix];
                let g11 = s.grid[(iy + 1) * gx + ix + 1];
                let qx = (1.0 - ty) * ((1.0 - tx) * g00.0 + tx * g01.0)
                    + ty * ((1.0 - tx) * g10.0 + tx * g11.0);
                let qy = (1.0 - ty) * ((1.0 - tx) * g00.1 + tx * g01.1)
                    + ty * ((1.0 - tx) * g10.1 + tx * g11.1);
                let i = r * w + c;
                let v1 = s.r1[i];
                match (
                    sample_cubic(&s.x2, h, w, qx - 0.5, qy - 0.5),
                    sample_cubic(&s.r2, h, w, qx - 0.5, qy - 0.5),
                ) {
                    (Some(u2), Some(v2)) => {
                        let d = s.x1[i] - u2;
                        s.beta[i] = d * d;
                        s.wgt[i] = 1.0;
                        s.comp[i] = match dp.pick {
                            0 => v1,
                            1 => v2,
                            2 => 0.5 * (v1 + v2),
                            _ => v1 + v2,
                        };
                    }
                    _ => {
                        any_invalid = true;
                        s.beta[i] = 0.0;
                        s.wgt[i] = 0.0;
                        s.comp[i] = v1;
                    }
                }
            }
        }
        if any_invalid && fuse {
            // Channel 2 is not available here: channel 1's own Wiener recovery instead of its fused share.
            let spec = &spectra[0];
            for (idx, v) in s.fft.spec.iter_mut().enumerate() {
                *v = spec[idx] * s.g[0][idx];
            }
            let (comp, wgt) = (&mut s.comp, &s.wgt);
            fplans.inverse(&mut s.fft, h, |r, row| {
                for x in 0..w {
                    if wgt[r * w + x] == 0.0 {
                        comp[r * w + x] = row[x];
                    }
                }
            })?;
        }
        blur(&s.beta, &mut s.cost, &mut s.tmp, h, w, &kern);
        let norm: &[f32] = if any_invalid {
            blur(&s.wgt, &mut s.tmp2, &mut s.tmp, h, w, &kern);
            &s.tmp2
        } else {
            &wnorm
        };
        for (f, &n) in s.cost.iter_mut().zip(norm) {
            *f = if n > 1e-3 { *f / n } else { f32::INFINITY };
        }
        Ok(())
    };

    let mut j0 = 0;
    while j0 < nd {
        let n = (nd - j0).min(nslots);
        slots[..n]
            .par_iter_mut()
            .enumerate()
            .try_for_each(|(i, s)| process(j0 + i, s))?;
        for (i, s) in slots[..n].iter().enumerate() {
            let j = (j0 + i) as u32;
            if keep_volume {
                let dst = &mut volume[j as usize * h * w..(j as usize + 1) * h * w];
                for ((d, &b), &wv) in dst.iter_mut().zip(&s.beta).zip(&s.wgt) {
                    *d = if wv > 0.0 { b } else { f32::NAN };
                }
            }
            state
                .par_chunks_mut(w)
                .zip(s.cost.par_chunks(w).zip(s.comp.par_chunks(w)))
                .for_each(|(st, (f, cp))| {
                    for ((p, &fv), &cv) in st.iter_mut().zip(f).zip(cp) {
                        let fv = if fv.is_finite() { fv } else { f32::MAX };
                        p.update(j, fv, cv);
                    }
                });
        }
        j0 += n;
    }

    // Final: parabola refinement and confidence.
    let fit_n = ((params.fit_half_width_nm / step).round() as usize).clamp(1, SIDE);
    let n_eff = 4.0 * std::f64::consts::PI * sigma * sigma;
    let zscale = (n_eff / 2.0).sqrt();
    let mut raw = Array2::<f32>::zeros((h, w));
    let mut inten = Array2::<f32>::zeros((h, w));
    let mut conf = Array2::<f32>::zeros((h, w));
    let mut min_cost = Array2::<f32>::zeros((h, w));
    let mut depth_sd = Array2::<f32>::zeros((h, w));
    for (i, p) in state.iter().enumerate() {
        let (r, c) = (i / w, i % w);
        let (delta, curv, k) = p.vertex(fit_n, 1.0);
        depth_sd[[r, c]] = if p.best < f32::MAX {
            vertex_sd(p.best, corr_area[p.j as usize], n_eff, curv, k, step)
        } else {
            f32::INFINITY
        };
        raw[[r, c]] = (depths[p.j as usize] + delta * step) as f32;
        inten[[r, c]] = p.inten;
        min_cost[[r, c]] = p.best;
        let mean = f64::from(p.sum) / nd as f64;
        let best = f64::from(p.best);
        let z = if best > 0.0 {
            (mean - best) / best * zscale
        } else if mean > 0.0 {
            f64::INFINITY
        } else {
            0.0
        };
        let q = (z / CONFIDENCE_Z0).max(0.0);
        conf[[r, c]] = (1.0 - (-q * q).exp()) as f32;
        if p.best >= f32::MAX {
            conf[[r, c]] = 0.0;
        }
    }
    // Texture confidence: local variance of the composed intensity over the aggregation window, minus the
    // noise the chosen filter passes, relative to the squared local mean (module docs).
    let texture_var = {
        let iv: Vec<f32> = inten
            .iter()
            .map(|v| if v.is_finite() { *v } else { 0.0 })
            .collect();
        let i2: Vec<f32> = iv.iter().map(|v| v * v).collect();
        let ones = vec![1.0f32; h * w];
        let (mut m1, mut m2, mut nn, mut tmp) = (
            vec![0.0; h * w],
            vec![0.0; h * w],
            vec![0.0; h * w],
            vec![0.0; h * w],
        );
        blur(&iv, &mut m1, &mut tmp, h, w, &kern);
        blur(&i2, &mut m2, &mut tmp, h, w, &kern);
        blur(&ones, &mut nn, &mut tmp, h, w, &kern);
        Array2::from_shape_fn((h, w), |(r, c)| {
            let i = r * w + c;
            let (a, b) = (m1[i] / nn[i], m2[i] / nn[i]);
            let var = f64::from((b - a * a).max(0.0));
            let j = state[i].j as usize;
            let g = match plans[j].pick {
                0 => gains[0][j] * noise_var[0],
                1 => gains[1][j] * noise_var[1],
                2 => 0.25 * (gains[0][j] * noise_var[0] + gains[1][j] * noise_var[1]),
                _ => fused_var[j],
            };
            let mean = f64::from(a);
            let c2 = if mean > 0.0 {
                (var - g).max(0.0) / (mean * mean)
            } else {
                0.0
            };
            conf[[r, c]] *= texture_factor(c2) as f32;
            var as f32
        })
    };
    let vol = keep_volume.then(|| CostVolume {
        beta: volume,
        nd,
        h,
        w,
        z0: depths[0],
        step,
        corr_area,
    });
    let res = DepthResult {
        depth_nm: raw.clone(),
        raw_depth_nm: raw,
        intensity: inten,
        confidence: conf,
        depths_nm: depths,
        nsr,
        noise_gain: gains,
        noise_var,
        channel2_gain: gain2,
        canvas_px: (hp, wp),
        response: None,
        min_cost,
        texture_var,
        intensity_nsr: nsr_fused,
        depth_sd_nm: depth_sd,
    };
    Ok((res, vol))
}

/// Unaggregated per-pixel matching cost β of every sweep depth (NaN where channel 2 is not available), kept
/// for the prior-aligned aggregation pass.
struct CostVolume {
    /// β, depth-major: `beta[j·h·w + r·w + c]` (photons²).
    beta: Vec<f32>,
    nd: usize,
    h: usize,
    w: usize,
    /// First sweep depth and step (nm).
    z0: f64,
    step: f64,
    /// Correlation area (px²) of the cost's noise per sweep depth (module docs).
    corr_area: Vec<f64>,
}

/// Prior-aligned aggregation (module docs): the cost of a residual depth `r` at pixel p is the Gaussian
/// (σ `sigma` px) average over neighbours p′ of `β(p′, prior(p′) + r)`, so that every neighbour votes at
/// its own depth, not at p's. Returns (depth nm = prior + argmin r refined by the parabola fit, predicted sd
/// nm). `max_steps`: residuals −max_steps … +max_steps sweep steps.
fn aligned_pass(
    vol: &CostVolume,
    prior: ArrayView2<f32>,
    sigma: f64,
    fit_n: usize,
    max_steps: usize,
) -> (Array2<f32>, Array2<f32>) {
    let (h, w, nd) = (vol.h, vol.w, vol.nd);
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
    struct Buf {
        v: Vec<f32>,
        wt: Vec<f32>,
        cost: Vec<f32>,
        nb: Vec<f32>,
        tmp: Vec<f32>,
    }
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
    let slice = |k: usize, b: &mut Buf| {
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
        blur(&b.v, &mut b.cost, &mut b.tmp, h, w, &kern);
        // Normalise by the valid part of each window; windows less than half valid get no cost.
        let norm: &[f32] = if b.wt.iter().all(|&v| v > 0.0) {
            &ones_blur
        } else {
            blur(&b.wt, &mut b.nb, &mut b.tmp, h, w, &kern);
            &b.nb
        };
        for ((c, &n), &o) in b.cost.iter_mut().zip(norm).zip(&ones_blur) {
            *c = if n > 0.5 * o { *c / n } else { f32::MAX };
        }
    };
    let mut k0 = 0;
    while k0 < nk {
        let n = (nk - k0).min(nslots);
        bufs[..n]
            .par_iter_mut()
            .enumerate()
            .for_each(|(i, b)| slice(k0 + i, b));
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

/// Predicted sd (nm) of a cost-curve vertex (module docs): the least-squares parabola over ±`k` steps with
/// curvature `curv` (cost per step²) through a minimum cost `best` whose noise has the correlation area
/// `corr_area` (px²) in an aggregation support of `n_eff` px: sd(b) = σ_f/√Σx², sd(−b/2a) ≈ sd(b)/(2a).
/// Infinite without a parabola.
fn vertex_sd(best: f32, corr_area: f64, n_eff: f64, curv: f64, k: usize, step_nm: f64) -> f32 {
    if !(curv > 0.0 && k > 0) {
        return f32::INFINITY;
    }
    let sf = f64::from(best).max(0.0) * (2.0 * corr_area / n_eff).sqrt();
    let sx2 = (k * (k + 1) * (2 * k + 1)) as f64 / 3.0;
    (sf / sx2.sqrt() / (2.0 * curv) * step_nm) as f32
}

/// `G ∗ 1` with zero padding (row-major `h × w`): the normaliser of a blur where every pixel is valid.
fn blurred_ones(h: usize, w: usize, kern: &[f32]) -> Vec<f32> {
    let (mut o, mut t) = (vec![0.0; h * w], vec![0.0; h * w]);
    blur(&vec![1.0; h * w], &mut o, &mut t, h, w, kern);
    o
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

// ---------------------------------------------------------------------------------------------------------
// Depth response calibration.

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
        let field = crate::instrument::simulate::BlobField::new(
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
fn isotonic(v: &[f64]) -> Vec<f64> {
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

/// Point `Q(p; z)` where the channel-2 recovery is sampled for reference px `p` at depth `z` (as the sweep):
/// planes `lo`, `lo + 1` blended with weight `t`.
fn map_at(cal: &DepthCalibration, lo: usize, t: f64, x: f64, y: f64) -> (f64, f64) {
    let (sa, sb) = (cal.shift1_px[lo], cal.shift1_px[lo + 1]);
    let a = cal.maps[lo].apply(x + sa.0, y + sa.1);
    let b = cal.maps[lo + 1].apply(x + sb.0, y + sb.1);
    (a.x + t * (b.x - a.x), a.y + t * (b.y - a.y))
}

/// Expected channel images plus Gaussian-approximated shot and read noise (photons, the calibration's channel
/// size) of a fronto-parallel plane at depth `z` textured by `field`: channel 1 is the object moved by the
/// interpolated shift `s₁(z)`, channel 2 the object warped by the inverse of the interpolated channel map, each
/// convolved with the nearest plane's PSF about its origin, scaled to the mean photons `means`.
fn synth_plane(
    cal: &DepthCalibration,
    z: f64,
    field: &crate::instrument::simulate::BlobField,
    means: [f64; 2],
    read_noise_e: f64,
    seed: u64,
) -> Result<[Array2<f32>; 2], DepthError> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let (h, w) = cal.channel_shape;
    let (ph, pw) = cal.psf[0][0].dim();
    let (hp, wp) = (fast_fft_len(h + 2 * ph), fast_fft_len(w + 2 * pw));
    let plans = Plans::new(hp, wp);
    let wc = plans.wc();
    let mut b = plans.buffers();
    let (lo, t) = cal.bracket(z);
    let k = if t < 0.5 { lo } else { lo + 1 };
    let (sa, sb) = (cal.shift1_px[lo], cal.shift1_px[lo + 1]);
    let s1 = (sa.0 + t * (sb.0 - sa.0), sa.1 + t * (sb.1 - sa.1));
    let scale = 1.0 / (hp as f64 * wp as f64);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xC0FF_EE00 ^ seed);
    let mut out: [Array2<f32>; 2] = [Array2::zeros((h, w)), Array2::zeros((h, w))];
    let mut obj = vec![0.0f32; hp * wp];
    for c in 0..2 {
        let (or, oc) = cal.origin_px[c];
        let (dr, dc) = (or - 0.5, oc - 0.5);
        let (nr, nc) = (dr.round(), dc.round());
        let (fr, fc) = (dr - nr, dc - nc);
        let (nr, nc) = (nr as i64, nc as i64);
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
                            let m = map_at(cal, lo, t, p.0, p.1);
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
        plans.forward(&mut b, |r, buf| {
            buf.copy_from_slice(&obj[r * wp..(r + 1) * wp])
        })?;
        let ospec = b.spec.clone();
        let psf = &cal.psf[c][k];
        let sum: f32 = psf.iter().sum();
        let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
        plans.forward(&mut b, |r, buf| {
            buf.iter_mut().for_each(|v| *v = 0.0);
            let i = (r as i64 + nr).rem_euclid(hp as i64) as usize;
            if i < ph {
                for jx in 0..pw {
                    let kk = (jx as i64 - nc).rem_euclid(wp as i64) as usize;
                    buf[kk] += psf[[i, jx]] * inv;
                }
            }
        })?;
        debug_assert_eq!(b.spec.len(), hp * wc);
        for (v, o) in b.spec.iter_mut().zip(&ospec) {
            *v = *v * *o * scale as f32;
        }
        let img = &mut out[c];
        plans.inverse(&mut b, h + ph, |r, row| {
            if r >= ph {
                for (x, v) in img.row_mut(r - ph).iter_mut().enumerate() {
                    *v = row[x + pw];
                }
            }
        })?;
        let m = img.iter().map(|&v| f64::from(v)).sum::<f64>() / (h * w) as f64;
        let level = if means[c].is_finite() && means[c] > 0.0 && m > 0.0 {
            means[c] / m
        } else {
            1.0
        };
        let rn2 = read_noise_e * read_noise_e;
        for v in img.iter_mut() {
            let e = f64::from(*v) * level;
            let n: f64 = StandardNormal.sample(&mut rng);
            *v = (e + n * (e.max(0.0) + rn2).sqrt()) as f32;
        }
    }
    Ok(out)
}

/// Box sums of radius `r` (window clipped at the borders) of a row-major `h × w` image, via an integral image.
fn box_sum(a: &[f64], h: usize, w: usize, r: usize) -> Vec<f64> {
    let mut ii = vec![0.0f64; (h + 1) * (w + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += a[y * w + x];
            ii[(y + 1) * (w + 1) + x + 1] = ii[y * (w + 1) + x + 1] + row;
        }
    }
    let mut out = vec![0.0; h * w];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            out[y * w + x] = ii[y1 * (w + 1) + x1] - ii[y0 * (w + 1) + x1] - ii[y1 * (w + 1) + x0]
                + ii[y0 * (w + 1) + x0];
        }
    }
    out
}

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

/// Conventional wavefront-coding recovery of one channel (thesis Fig. 4.8b/c): Wiener deconvolution with the
/// single PSF of the channel's own focal plane at constant `nsr`, returned in the first channel's reference
/// frame (channel 2 resampled with the map of that plane) so it can be compared with [`depth_map`] output.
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

/// The two channel regions of a camera frame in photoelectrons: `(ADU − offset) × sensitivity`.
///
/// # Errors
/// A region outside the frame.
pub fn channels_photons(
    frame_adu: ArrayView2<f32>,
    rects: &[crate::util::geometry::Rect; 2],
    camera: &crate::instrument::setup::CameraSpec,
) -> Result<[Array2<f32>; 2], DepthError> {
    let (fh, fw) = frame_adu.dim();
    let mut out = Vec::with_capacity(2);
    for (i, r) in rects.iter().enumerate() {
        if !r.fits_in(fw, fh) {
            return param(
                "frame",
                format!(
                    "channel {} region {}×{} px at ({}, {}) does not fit the {fw}×{fh} px frame",
                    i + 1,
                    r.width,
                    r.height,
                    r.x,
                    r.y
                ),
            );
        }
        let (off, sens) = (
            camera.offset_adu as f32,
            camera.sensitivity_e_per_adu as f32,
        );
        out.push(Array2::from_shape_fn((r.height, r.width), |(y, x)| {
            (frame_adu[[r.y + y, r.x + x]] - off) * sens
        }));
    }
    let b = out.pop().unwrap_or_default();
    let a = out.pop().unwrap_or_default();
    Ok([a, b])
}

/// Preview image: the intensity in grey (1st–99th percentile), tinted by depth (turbo colour map over the
/// depth range shown) with opacity ∝ confidence, enlarged to at least 384 px, and a labelled colour bar (µm).
pub fn preview_image(r: &DepthResult) -> image::RgbImage {
    use crate::io::colormap::Colormap;
    let (h, w) = r.depth_nm.dim();
    let pct = |a: &Array2<f32>, q: &[f64]| -> Vec<f64> {
        let mut v: Vec<f32> = a.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return vec![0.0; q.len()];
        }
        v.sort_by(f32::total_cmp);
        q.iter()
            .map(|&f| f64::from(v[((v.len() - 1) as f64 * f).round() as usize]))
            .collect()
    };
    let iq = pct(&r.intensity, &[0.01, 0.99]);
    let (i_lo, i_hi) = (iq[0], if iq[1] > iq[0] { iq[1] } else { iq[0] + 1.0 });
    let (z_lo, z_hi) = match (r.depths_nm.first(), r.depths_nm.last()) {
        (Some(&a), Some(&b)) if b > a => (a, b),
        _ => (0.0, 1.0),
    };
    let k = (384 / h.min(w).max(1)).max(1) as u32;
    let (pw, ph) = (w as u32 * k, h as u32 * k);
    let bar_x = pw + 12;
    let width = bar_x + 16 + 60;
    let mut img = image::RgbImage::from_pixel(width, ph.max(120), image::Rgb([255, 255, 255]));
    for y in 0..h {
        for x in 0..w {
            let g = ((f64::from(r.intensity[[y, x]]) - i_lo) / (i_hi - i_lo)).clamp(0.0, 1.0);
            let t = (f64::from(r.depth_nm[[y, x]]) - z_lo) / (z_hi - z_lo);
            let col = Colormap::Turbo.rgb(t);
            let a = 0.65 * f64::from(r.confidence[[y, x]]).clamp(0.0, 1.0);
            let px = col.map(|c| {
                let v = (1.0 - a) * g + a * c * (0.35 + 0.65 * g);
                (v.clamp(0.0, 1.0) * 255.0).round() as u8
            });
            for dy in 0..k {
                for dx in 0..k {
                    img.put_pixel(x as u32 * k + dx, y as u32 * k + dy, image::Rgb(px));
                }
            }
        }
    }
    let bar_h = ph.max(120) - 20;
    for yy in 0..bar_h {
        let t = 1.0 - f64::from(yy) / f64::from(bar_h.max(2) - 1);
        let c = Colormap::Turbo.rgb(t).map(|v| (v * 255.0).round() as u8);
        for xx in 0..16 {
            img.put_pixel(bar_x + xx, 10 + yy, image::Rgb(c));
        }
    }
    let ticks = crate::io::plot::nice_ticks(z_lo / 1000.0, z_hi / 1000.0, 6);
    let step = if ticks.len() > 1 {
        ticks[1] - ticks[0]
    } else {
        1.0
    };
    for t in &ticks {
        let f = (t * 1000.0 - z_lo) / (z_hi - z_lo);
        let y = 10.0 + (1.0 - f) * f64::from(bar_h - 1);
        let label = crate::io::plot::tick_label(*t, step);
        crate::io::plot::draw_text(
            &mut img,
            i64::from(bar_x + 20),
            y as i64 - 4,
            &label,
            1,
            image::Rgb([0, 0, 0]),
        );
    }
    crate::io::plot::draw_text(
        &mut img,
        i64::from(bar_x),
        i64::from(bar_h + 11),
        "z µm",
        1,
        image::Rgb([0, 0, 0]),
    );
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_sampling_reproduces_quadratics_and_rejects_outside() {
        let (h, w) = (12, 15);
        let f = |x: f32, y: f32| 1.0 + 0.5 * x - 0.25 * y + 0.1 * x * y;
        let img: Vec<f32> = (0..h * w)
            .map(|i| f((i % w) as f32, (i / w) as f32))
            .collect();
        for &(x, y) in &[(3.3f32, 4.7f32), (7.5, 2.25), (10.9, 8.1)] {
            let v = sample_cubic(&img, h, w, x, y).unwrap();
            assert!((v - f(x, y)).abs() < 1e-3, "{v} vs {}", f(x, y));
        }
        assert!(sample_cubic(&img, h, w, -0.1, 3.0).is_none());
        assert!(sample_cubic(&img, h, w, 3.0, 11.2).is_none());
    }

    #[test]
    fn blur_matches_direct_convolution() {
        let (h, w) = (9, 11);
        let img: Vec<f32> = (0..h * w).map(|i| ((i * 37) % 13) as f32).collect();
        let k = [0.1f32, 0.2, 0.4, 0.2, 0.1];
        let (mut out, mut tmp) = (vec![0.0; h * w], vec![0.0; h * w]);
        blur(&img, &mut out, &mut tmp, h, w, &k);
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for (dy, ky) in k.iter().enumerate() {
                    for (dx, kx) in k.iter().enumerate() {
                        let (yy, xx) = (y as isize + dy as isize - 2, x as isize + dx as isize - 2);
                        if yy >= 0 && xx >= 0 && yy < h as isize && xx < w as isize {
                            s += ky * kx * img[yy as usize * w + xx as usize];
                        }
                    }
                }
                assert!((out[y * w + x] - s).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn streaming_minimum_keeps_neighbours_and_fits_the_vertex() {
        let curve = [5.0f32, 4.0, 2.0, 1.0, 3.0, 6.0];
        let mut p = Px::new();
        for (j, &f) in curve.iter().enumerate() {
            p.update(j as u32, f, j as f32 * 10.0);
        }
        assert_eq!(p.j, 3);
        assert_eq!(p.best, 1.0);
        assert_eq!(&p.lo[SIDE - 3..], &[5.0, 4.0, 2.0]);
        assert!(p.lo[..SIDE - 3].iter().all(|v| v.is_nan()));
        assert_eq!(&p.hi[..2], &[3.0, 6.0]);
        assert!(p.hi[2].is_nan());
        assert_eq!(p.inten, 30.0);
        assert!((p.sum - 21.0).abs() < 1e-6);
        // A sampled parabola: every fit width recovers its vertex exactly, also with more depths after the
        // minimum than the ring holds and with a window cut by the sweep end.
        for (n, len) in [(1usize, 30usize), (3, 30), (SIDE, 30), (SIDE, 9)] {
            let mut p = Px::new();
            for j in 0..len {
                let x = j as f32 - 5.3;
                p.update(j as u32, 2.0 + 0.5 * x * x, 0.0);
            }
            assert_eq!(p.j, 5);
            let (d, a, k) = p.vertex(n, 1.0);
            assert!((d - 0.3).abs() < 1e-3, "n = {n}, len = {len}: {d}");
            assert!(
                (a - 0.5).abs() < 1e-4,
                "n = {n}, len = {len}: curvature {a}"
            );
            // Five costs before the minimum at j = 5, len − 6 after it.
            assert_eq!(k, n.min(5).min(len - 6), "n = {n}, len = {len}");
        }
        // No neighbour on one side: no refinement.
        let mut p = Px::new();
        for (j, f) in [1.0f32, 2.0, 3.0].iter().enumerate() {
            p.update(j as u32, *f, 0.0);
        }
        assert_eq!(p.vertex(3, 1.0), (0.0, 0.0, 0));
    }

    /// The noise-adaptive filter leaves noise-free depths alone, averages pure noise down by about the window
    /// size and keeps a depth step that is large against the noise.
    #[test]
    fn aligned_pass_removes_the_slope_bias_of_plain_aggregation() {
        // Per-pixel cost valleys at a curved, sloped surface t(p), sharper at larger depths (as the MTF makes
        // them sharper towards the middle of the range): plain aggregation (a constant prior) is pulled
        // towards the sharper side, the prior-aligned pass is not, even with a prior 250 nm off.
        let (h, w, nd) = (48usize, 48usize, 61usize);
        let (z0, step) = (-3000.0f64, 100.0f64);
        let t = Array2::from_shape_fn((h, w), |(y, x)| {
            (1500.0 * (x as f64 - 24.0) / 24.0 + 300.0 * (y as f64 / 9.0).sin()) as f32
        });
        let mut beta = vec![0.0f32; nd * h * w];
        for j in 0..nd {
            let z = z0 + step * j as f64;
            let a = (z / 3000.0).exp();
            for (i, &tv) in t.iter().enumerate() {
                beta[j * h * w + i] = (a * ((z - f64::from(tv)) / 1000.0).powi(2)) as f32;
            }
        }
        let vol = CostVolume {
            beta,
            nd,
            h,
            w,
            z0,
            step,
            corr_area: vec![5.0; nd],
        };
        let rms = |d: &Array2<f32>| {
            let (mut s, mut n) = (0.0f64, 0usize);
            for y in 12..h - 12 {
                for x in 12..w - 12 {
                    s += f64::from(d[[y, x]] - t[[y, x]]).powi(2);
                    n += 1;
                }
            }
            (s / n as f64).sqrt()
        };
        let flat = Array2::from_elem((h, w), 0.0f32);
        let (plain, _) = aligned_pass(&vol, flat.view(), 4.0, 9, 30);
        let prior = t.mapv(|v| v + 250.0);
        let (aligned, sd) = aligned_pass(&vol, prior.view(), 4.0, 9, 6);
        let (e_plain, e_aligned) = (rms(&plain), rms(&aligned));
        // Measured: plain 91.6 nm, aligned 11.7 nm (the rest is the parabola fit of the skewed valleys).
        assert!(e_plain > 60.0, "plain aggregation rms {e_plain:.1} nm");
        assert!(
            e_aligned < 15.0,
            "aligned rms {e_aligned:.1} nm (plain {e_plain:.1} nm)"
        );
        assert!(sd.iter().all(|v| v.is_finite() && *v >= 0.0));
    }

    #[test]
    fn noise_adaptive_filter_follows_the_noise() {
        let (h, w) = (64usize, 64usize);
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let truth =
            Array2::from_shape_fn((h, w), |(_, x)| if x < 32 { -1000.0f32 } else { 1000.0 });
        let noisy = truth.mapv(|v| {
            let z: f64 = rand_distr::StandardNormal.sample(&mut rng);
            v + 100.0 * z as f32
        });
        let one = Array2::from_elem((h, w), 1.0f32);
        // No noise: unchanged.
        let zero = Array2::zeros((h, w));
        let out = noise_adaptive_filter(noisy.view(), zero.view(), one.view(), 3).expect("filter");
        let dmax = out
            .iter()
            .zip(noisy.iter())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(dmax < 1e-2, "changed by {dmax} nm without noise");
        // The true noise level: the error falls well below 100 nm away from the step, the step survives.
        let sd = Array2::from_elem((h, w), 100.0f32);
        let out = noise_adaptive_filter(noisy.view(), sd.view(), one.view(), 3).expect("filter");
        let rms = |x0: usize, x1: usize| {
            let (mut s, mut n) = (0.0f64, 0usize);
            for y in 0..h {
                for x in x0..x1 {
                    s += f64::from(out[[y, x]] - truth[[y, x]]).powi(2);
                    n += 1;
                }
            }
            (s / n as f64).sqrt()
        };
        let (flat, edge) = (rms(0, 26).max(rms(38, 64)), rms(30, 34));
        assert!(
            flat < 30.0,
            "rms {flat:.1} nm away from the step (noise 100 nm, 7×7 window)"
        );
        assert!(edge < 120.0, "rms {edge:.1} nm at the step");
        // Shape errors are reported.
        let small = Array2::zeros((h, w - 1));
        assert!(noise_adaptive_filter(noisy.view(), small.view(), one.view(), 3).is_err());
        assert!(noise_adaptive_filter(noisy.view(), sd.view(), one.view(), 0).is_err());
    }

    #[test]
    fn response_inversion_is_monotone_and_exact_at_planes() {
        assert_eq!(isotonic(&[1.0, 3.0, 2.0, 4.0]), vec![1.0, 2.5, 2.5, 4.0]);
        // A 5 % compressed response: est = 0.95·true + 20.
        let true_nm: Vec<f64> = (0..9).map(|i| -4000.0 + 1000.0 * i as f64).collect();
        let measured: Vec<f64> = true_nm.iter().map(|z| 0.95 * z + 20.0).collect();
        let r = DepthResponse {
            est_nm: isotonic(&measured),
            true_nm: true_nm.clone(),
            measured_nm: measured,
        };
        for &z in &[-3700.0, -250.0, 0.0, 1234.0, 3999.0] {
            let c = r.correct(0.95 * z + 20.0);
            assert!((c - z).abs() < 1e-6, "{z} → {c}");
        }
        // Beyond the outermost planes: slope 1 from the end point.
        assert!((r.correct(0.95 * 4000.0 + 20.0 + 100.0) - 4100.0).abs() < 1e-6);
        // Flat stretch (pooled violators): a depth inside the stretch, and monotone around it.
        let f = DepthResponse {
            true_nm: vec![0.0, 100.0, 200.0, 300.0],
            est_nm: vec![0.0, 50.0, 50.0, 300.0],
            measured_nm: vec![0.0, 60.0, 40.0, 300.0],
        };
        let c = f.correct(50.0);
        assert!((100.0..=200.0).contains(&c), "{c}");
        assert!(f.correct(49.0) < c && c < f.correct(51.0));
    }

    #[test]
    fn nsr_for_gain_inverts_noise_gain() {
        let hs: Vec<(f64, f64)> = (0..200)
            .map(|i| ((-(i as f64) / 30.0).exp(), 1.0 + (i % 2) as f64))
            .collect();
        for &k in &[1e-4, 1e-2, 0.3] {
            let g = noise_gain(&hs, k);
            let k2 = nsr_for_gain(&hs, g);
            assert!((k2 / k - 1.0).abs() < 1e-6, "{k} → {k2}");
        }
    }

    #[test]
    fn guided_filter_preserves_edges_and_follows_confident_pixels() {
        // Depth steps where the guide steps; the right half has zero confidence and a wrong depth.
        let (h, w) = (20, 40);
        let guide = Array2::from_shape_fn((h, w), |(_, x)| if x < 20 { 0.0f32 } else { 1.0 });
        let depth = Array2::from_shape_fn((h, w), |(y, x)| {
            if x < 20 {
                100.0f32
            } else if y < 10 {
                500.0
            } else {
                -900.0 // unreliable pixels
            }
        });
        let wt = Array2::from_shape_fn(
            (h, w),
            |(y, x)| if x >= 20 && y >= 10 { 0.0f32 } else { 1.0 },
        );
        let out = guided_filter(
            depth.view(),
            guide.view(),
            wt.view(),
            GuidedParams {
                radius_px: 4,
                eps: 1e-4,
            },
        )
        .unwrap();
        // Left half stays at 100 right up to the edge; a pixel next to the unreliable block follows the
        // confident neighbours (500), not its own input.
        assert!((out[[5, 18]] - 100.0).abs() < 1.0, "{}", out[[5, 18]]);
        assert!((out[[11, 30]] - 500.0).abs() < 5.0, "{}", out[[11, 30]]);
    }
}
