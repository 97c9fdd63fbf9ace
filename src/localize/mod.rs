//! Point localisation (thesis §2.6.2, §2.7.2, §4.4): deconvolve → detect → pair → fit → disparity → z → x, y.
//!
//! Per frame and channel: photoelectrons from the setup's camera; **Wiener deconvolution** with the channel's
//! in-focus PSF from the calibration (same NSR as the calibration, so the disparity tables apply);
//! **detection** (robust background/noise, threshold, local maxima, weighted centroid); **pairing**: a
//! channel-1 detection `q₁` and a channel-2 detection `q₂` are candidates when `q₂ − F(q₁)` (F the focus
//! channel map) lies within `pair_max_perp_px` of the calibrated disparity segment (direction `u`, extent the
//! usable z range), then mutual-best assignment; **joint biplane detection** (`joint_detection`, default with
//! the spline MLE): both channels' detection images normalised by their noise σ are summed along the disparity
//! segment — channel 2 sampled at `F(q₁) + o(z_k)` for depths `z_k` 0.5 px of disparity apart, `o` the
//! calibrated disparity along `u` and the lateral tables' offset across it — and the best depth per pixel is
//! thresholded at `joint_threshold_sigma` ([`crate::localize::detect::joint_statistic_into`]); its peaks not already
//! paired become pairs (channel-2 peak within 1.5 px of the prediction, side-lobe test with a 3× margin, the
//! threshold met with each channel's local noise), so emitters too faint for the per-channel threshold in one
//! or both channels are found; **residual detection** (`residual_detection`, default with the spline MLE,
//! which then runs the joint statistic here instead of on the frame's detection images): after the frame's
//! first spline-MLE fits, their model images are subtracted from the raw channels, the residual is filtered
//! with a near-matched Wiener filter (`residual_nsr`; the deconvolution at the fitting NSR keeps only ≈ 60 %
//! of the matched filter's signal-to-noise ratio for the cubic PSF), normalised by the camera's noise and
//! searched with the joint statistic at `residual_threshold_sigma`; each new pair is fitted by the MLE with
//! the others' images known and added when significant and fitting well, then the neighbour-aware refits
//! refit every row with all the others known and the added rows are judged again (and dropped within
//! 1 px of another row: two rows on one emitter);
//! **fit**: elliptical Gaussian with the calibrated orientation
//! by Levenberg–Marquardt on each deconvolved channel (unweighted least squares, thesis Eq. 2.87);
//! **z** from the signed disparity `u·(p₂ − F(p₁))` through the per-section tables; **x, y** from each channel
//! with the cubic translation removed (lateral tables, referred to the reference channel at its turning point)
//! and combined with the variance-minimising weight. **Intensity**: each channel's fitted Gaussian volume on
//! the deconvolved frame, divided by the profile's intensity scale at the localisation's depth (the flux the
//! same fit measures per photon of the calibrated PSF; [`intensity_scale`]), summed over the channels — so it is
//! photons (the volume alone is 0.38–0.43 × the photons: deconvolution with the in-focus PSF leaves much of a
//! cubic-mask image's light outside the fitted main lobe).
//!
//! **Uncertainties**: each fit's position errors come from the least-squares sandwich with the *coloured* noise
//! of deconvolved frames (`Cov = A⁻¹ Jᵀ R J A⁻¹`, `R` = the frame's robust noise variance × the Wiener filter's
//! normalised autocorrelation), and are propagated through the whole chain (disparity → z → lateral correction
//! → combination) with a numerical Jacobian, so `uncertainty_x/y/z` include the coupling between z error and
//! lateral correction (thesis Eq. 4.14 is the z part).
//!
//! Status codes of the `status` column: 0 converged; 1 a fit hit the iteration limit; 5 disparity outside
//! the calibrated range (z clamped to the range end); 6 emitter outside the channel map's triangulation
//! (global affine used); with `--method spline-mle` also 7 the joint MLE's goodness-of-fit flag (the spline
//! PSF does not explain the data: overlapping emitters, artefacts) and 8 the joint MLE failed (the Gaussian
//! estimate is kept). Fits that failed (singular, out of window, invalid) produce no row; they are counted
//! in [`FrameStats`].

// Per-channel arrays ([0] = reference channel, [1] = second) are indexed together.
#![allow(clippy::needless_range_loop)]

pub mod deconvolve;
pub mod detect;
pub mod fit;
pub mod metadata;
pub mod mle;
pub mod pair;

use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;
use serde::Serialize;

use crate::instrument::camera::Camera;
use crate::io::table::Localization;
use crate::io::tiff::FrameSource;
use crate::localize::deconvolve::Wiener;
use crate::localize::detect::{Candidate, DetectParams, Detector};
use crate::localize::fit::{EllipticalGaussian, FitOptions, FitStatus, Fitter};
use crate::profile::channel_map::PiecewiseAffine;
use crate::profile::ztable::ZLookup;
use crate::profile::Profile;
use crate::util::geometry::{Affine2, Rect};

/// Errors of localisation.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LocalizeError {
    /// Invalid option or input.
    #[error("{0}")]
    Input(String),
    /// The calibration profile cannot be used.
    #[error("calibration: {0}")]
    Profile(String),
    /// Reading frames failed.
    #[error("reading frames: {0}")]
    Read(String),
    /// The consumer of the results failed (e.g. writing the output).
    #[error("{0}")]
    Sink(String),
    /// The run was cancelled.
    #[error("cancelled")]
    Cancelled,
}

/// How the reported lateral position combines the two channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LateralMode {
    /// Variance-minimising weighted mean of both corrected channels (default).
    Weighted,
    /// Plain mean of both corrected channels (thesis).
    Average,
    /// Only the reference channel.
    Reference,
}

/// Localisation method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LocalizeMethod {
    /// Elliptical Gaussians on deconvolved frames, disparity → z tables (thesis; default).
    #[default]
    Gaussian,
    /// The Gaussian estimate refined by the joint biplane Poisson MLE with the calibrated spline PSFs on
    /// the raw frames ([`crate::localize::mle`]).
    SplineMle,
}

/// Options of localisation.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct LocalizeParams {
    /// Method (default Gaussian).
    #[serde(default)]
    pub method: LocalizeMethod,
    /// Options of the joint spline MLE (method `SplineMle`; the EM excess noise comes from the camera).
    #[serde(default)]
    pub mle: crate::localize::mle::MleOptions,
    /// Detection threshold on the deconvolved image (robust σ above background).
    pub threshold_sigma: f64,
    /// Largest distance (px) of a channel-2 detection from the predicted disparity segment.
    pub pair_max_perp_px: f64,
    /// Allowance (nm of disparity) beyond the table's range when pairing.
    pub pair_margin_nm: f64,
    /// Report z relative to the calibrated nominal focus instead of the stack's axial coordinates.
    pub z_relative_to_focus: bool,
    /// Lateral combination.
    pub lateral: LateralMode,
    /// Fit iteration limit.
    pub max_iterations: u32,
    /// Deconvolution ghosts (side lobes of bright, defocused emitters): a detection is dropped when its
    /// peak above background is at most `ghost_margin` × the calibrated lobe envelope at its offset from a
    /// brighter detection × that detection's peak (the envelope is the largest relative deconvolved PSF
    /// value over all calibration planes, aligned on the deconvolved peak). 0 disables the test.
    pub ghost_margin: f64,
    /// Largest ratio between the two channels' detected intensities of a pair.
    pub pair_max_intensity_ratio: f64,
    /// Largest ratio between a fitted width and the calibrated width at the estimated z (either way); spots
    /// outside are rejected as artefacts or overlapping emitters (thesis §2.6.2 suggests this test).
    pub max_width_ratio: f64,
    /// Floor of the per-pixel raw variance (e⁻²) in the noise model, so that the detection threshold of an
    /// empty, noise-free frame (no background, no read noise) is not zero.
    pub min_variance_e2: f64,
    /// Noise-to-signal ratio of the Wiener filter the *detection* runs on (dimensionless, as the
    /// calibration's NSR, relative to `|H(0)|² = 1`); `None` detects on the fitting deconvolution. A larger
    /// NSR moves the filter towards the matched filter `H*` (the SNR-optimal detector for a known PSF).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detect_nsr: Option<f64>,
    /// Joint biplane detection: candidates also come from the sum of both channels' noise-normalised
    /// detection images along the calibrated disparity segment (module docs), so that emitters below
    /// `threshold_sigma` in one or both channels are found; pairs already formed are kept.
    #[serde(default)]
    pub joint_detection: bool,
    /// Threshold (σ of the joint statistic, dimensionless) of joint detection.
    #[serde(default = "default_joint_threshold")]
    pub joint_threshold_sigma: f64,
    /// Residual detection (spline MLE with joint detection): after the frame's fits, their model images
    /// are subtracted from the raw channels and the residual is searched again with the joint statistic on
    /// a near-matched filter (`residual_nsr`), with the camera's noise; the new candidates are fitted with
    /// the others' images as known counts. Finds faint emitters that the deconvolved detection images miss.
    /// When on, joint detection searches only the residual (not the frame's detection images).
    #[serde(default)]
    pub residual_detection: bool,
    /// Threshold (σ of the joint statistic, dimensionless) of residual detection.
    #[serde(default = "default_residual_threshold")]
    pub residual_threshold_sigma: f64,
    /// NSR of the residual detection filter (dimensionless, relative to `|H(0)|² = 1`; large = matched
    /// filter).
    #[serde(default = "default_residual_nsr")]
    pub residual_nsr: f64,
}

/// Default [`LocalizeParams::residual_threshold_sigma`].
fn default_residual_threshold() -> f64 {
    RESIDUAL_THRESHOLD_SIGMA
}

/// Default [`LocalizeParams::residual_nsr`].
fn default_residual_nsr() -> f64 {
    RESIDUAL_NSR
}

/// Default threshold (σ) of residual detection.
pub const RESIDUAL_THRESHOLD_SIGMA: f64 = 6.0;
/// Default NSR of the residual detection filter.
pub const RESIDUAL_NSR: f64 = 1.0;

/// Default [`LocalizeParams::joint_threshold_sigma`].
fn default_joint_threshold() -> f64 {
    JOINT_THRESHOLD_SIGMA
}

/// Default threshold (σ) of joint detection.
pub const JOINT_THRESHOLD_SIGMA: f64 = 6.5;
/// Default threshold (σ) of joint detection with the spline MLE: its significance test rejects the
/// extra noise candidates (movie study in BENCHMARKS.md, session 10).
pub const SPLINE_MLE_JOINT_THRESHOLD_SIGMA: f64 = 5.5;
/// Factor on `ghost_margin` in the side-lobe test among residual candidates.
const RESIDUAL_GHOST_FACTOR: f64 = 1.0;
/// A row added by residual detection closer than this (px, lateral) to another row of the frame fits the
/// same emitter (the residual of a first fit not yet corrected for its neighbours) and is dropped.
const RESIDUAL_DUPLICATE_PX: f64 = 1.0;

/// The tests of a row added by residual detection (those of a first-pass row that failed the width
/// test, and inside the calibrated range): its MLE did not fail, no clamped z, significant, fitting well.
fn added_row_ok(
    l: &Localization,
    f: &crate::localize::mle::MleFit,
    o: &crate::localize::mle::MleOptions,
) -> bool {
    l.status != 8 && l.status != 5 && f.llr >= o.min_llr && f.gof_z <= o.shape_gof_z
}

/// Whether `l` lies within [`RESIDUAL_DUPLICATE_PX`] (`pixel_nm` per px) of one of `others`.
fn duplicate_of(l: &Localization, others: &[Localization], pixel_nm: f64) -> bool {
    let d = RESIDUAL_DUPLICATE_PX * pixel_nm;
    others
        .iter()
        .any(|o| (o.x_nm - l.x_nm).powi(2) + (o.y_nm - l.y_nm).powi(2) < d * d)
}
/// Factor on `ghost_margin` in the side-lobe test of joint candidates.
const JOINT_GHOST_FACTOR: f64 = 3.0;
/// Each channel's least normalised peak (σ) for joint detection.
const JOINT_MIN_CHANNEL_SIGMA: f32 = 1.5;
/// Disparity step (px along the disparity direction) between the depths of joint detection.
const JOINT_STEP_PX: f64 = 0.5;
/// Radius (px) around the predicted channel-2 position searched for its peak.
const JOINT_SEARCH_PX: f64 = 1.5;
/// A joint candidate closer than this (px, in either channel) to a paired detection is the same emitter.
const JOINT_DEDUP_PX: f64 = 3.0;

impl Default for LocalizeParams {
    fn default() -> Self {
        Self {
            method: LocalizeMethod::Gaussian,
            mle: crate::localize::mle::MleOptions::default(),
            threshold_sigma: 6.0,
            pair_max_perp_px: 1.5,
            pair_margin_nm: 300.0,
            z_relative_to_focus: false,
            lateral: LateralMode::Weighted,
            max_iterations: 30,
            ghost_margin: 1.5,
            pair_max_intensity_ratio: 4.0,
            max_width_ratio: 1.6,
            min_variance_e2: 1.0,
            detect_nsr: None,
            joint_detection: false,
            joint_threshold_sigma: JOINT_THRESHOLD_SIGMA,
            residual_detection: false,
            residual_threshold_sigma: RESIDUAL_THRESHOLD_SIGMA,
            residual_nsr: RESIDUAL_NSR,
        }
    }
}

impl LocalizeParams {
    /// The defaults for `method`: the Gaussian pipeline detects at 6σ; the spline MLE at 5σ per channel
    /// with residual detection (the joint statistic on the residual of the first fits, at
    /// [`RESIDUAL_THRESHOLD_SIGMA`]; with `residual_detection` off, on the frame's detection images at
    /// [`SPLINE_MLE_JOINT_THRESHOLD_SIGMA`]) (its significance test and
    /// width-or-fit rule, not the detection thresholds, reject ghosts and side lobes, so fainter true
    /// emitters can be let through).
    pub fn for_method(method: LocalizeMethod) -> Self {
        let d = Self::default();
        match method {
            LocalizeMethod::Gaussian => d,
            LocalizeMethod::SplineMle => Self {
                method,
                threshold_sigma: 5.0,
                joint_detection: true,
                joint_threshold_sigma: SPLINE_MLE_JOINT_THRESHOLD_SIGMA,
                residual_detection: true,
                ..d
            },
        }
    }

    /// Validate ranges.
    ///
    /// # Errors
    /// Non-finite or out-of-range values, naming the option.
    pub fn validate(&self) -> Result<(), LocalizeError> {
        let bad = |n: &str, v: f64| {
            Err(LocalizeError::Input(format!(
                "{n} must be finite and > 0, got {v}"
            )))
        };
        if !(self.threshold_sigma.is_finite() && self.threshold_sigma > 0.0) {
            return bad("--threshold-sigma", self.threshold_sigma);
        }
        if !(self.pair_max_perp_px.is_finite() && self.pair_max_perp_px > 0.0) {
            return bad("--pair-max-px", self.pair_max_perp_px);
        }
        if !(self.pair_margin_nm.is_finite() && self.pair_margin_nm >= 0.0) {
            return bad("--pair-margin-nm", self.pair_margin_nm);
        }
        if !(self.ghost_margin.is_finite() && self.ghost_margin >= 0.0) {
            return Err(LocalizeError::Input(format!(
                "--ghost-margin must be finite and ≥ 0, got {}",
                self.ghost_margin
            )));
        }
        if !(self.pair_max_intensity_ratio.is_finite() && self.pair_max_intensity_ratio >= 1.0) {
            return Err(LocalizeError::Input(
                "--pair-max-intensity-ratio must be ≥ 1".into(),
            ));
        }
        if !(self.max_width_ratio.is_finite() && self.max_width_ratio > 1.0) {
            return Err(LocalizeError::Input("--max-width-ratio must be > 1".into()));
        }
        if !(self.min_variance_e2.is_finite() && self.min_variance_e2 >= 0.0) {
            return Err(LocalizeError::Input(format!(
                "--min-variance-e2 must be finite and ≥ 0, got {}",
                self.min_variance_e2
            )));
        }
        if self.max_iterations == 0 {
            return Err(LocalizeError::Input("--max-iterations must be ≥ 1".into()));
        }
        if !(self.joint_threshold_sigma.is_finite() && self.joint_threshold_sigma > 0.0) {
            return bad("--joint-threshold-sigma", self.joint_threshold_sigma);
        }
        if !(self.residual_threshold_sigma.is_finite() && self.residual_threshold_sigma > 0.0) {
            return bad("--residual-threshold-sigma", self.residual_threshold_sigma);
        }
        if !(self.residual_nsr.is_finite() && self.residual_nsr > 0.0 && self.residual_nsr <= 1e6) {
            return Err(LocalizeError::Input(format!(
                "--residual-nsr must be finite, > 0 and ≤ 1e6, got {}",
                self.residual_nsr
            )));
        }
        if self.method == LocalizeMethod::SplineMle {
            self.mle
                .validate()
                .map_err(|e| LocalizeError::Input(e.to_string()))?;
        }
        if let Some(v) = self.detect_nsr {
            if !(v.is_finite() && v > 0.0 && v <= 1e6) {
                return Err(LocalizeError::Input(format!(
                    "--detect-nsr must be finite, > 0 and ≤ 1e6, got {v}"
                )));
            }
        }
        Ok(())
    }
}

/// Counts of one frame (or, summed, of a run).
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct FrameStats {
    /// Frames processed.
    pub frames: usize,
    /// Detections per channel.
    pub detections: [usize; 2],
    /// Pairs formed.
    pub pairs: usize,
    /// Unpaired detections per channel.
    pub unpaired: [usize; 2],
    /// Pairs by outcome: [converged, max-iterations, singular, out-of-window, invalid].
    pub fits_by_status: [usize; 5],
    /// Localisations written.
    pub localizations: usize,
    /// Localisations whose disparity was outside the table (z clamped).
    pub z_clamped: usize,
    /// Pairs rejected because their fitted widths did not match the calibration at their z (with the
    /// spline MLE: only pairs whose MLE failed; the others are judged by their significance).
    pub rejected_shape: usize,
    /// Spline-MLE localisations dropped because their significance was below `mle.min_llr`.
    #[serde(default)]
    pub rejected_significance: usize,
    /// Pairs added by joint detection (not among `pairs`).
    #[serde(default)]
    pub joint_pairs: usize,
    /// Joint pairs whose Gaussian fits failed, started from the joint detection's estimate instead.
    #[serde(default)]
    pub joint_unfitted: usize,
    /// Spline-MLE rows with a finite goodness-of-fit z-score `gof_z` (the dataset-level model check).
    #[serde(default)]
    pub gof_n: usize,
    /// Sum of those rows' `gof_z`.
    #[serde(default)]
    pub gof_sum: f64,
    /// Sum of their `gof_z²`.
    #[serde(default)]
    pub gof_sum_sq: f64,
    /// Those rows with a finite PSF-scale score `shape_z` ([`crate::localize::mle::MleFit::shape_z`]).
    #[serde(default)]
    pub shape_n: usize,
    /// Sum of their `shape_z`.
    #[serde(default)]
    pub shape_sum: f64,
    /// Sum of their `shape_z²`.
    #[serde(default)]
    pub shape_sum_sq: f64,
    /// Spline-MLE neighbour-aware refits done, and skipped because the neighbours' counts in the windows
    /// could not move the fit.
    #[serde(default)]
    pub neighbour_refits: [usize; 2],
    /// Candidates of residual detection fitted, and those kept (significant, fitting well).
    #[serde(default)]
    pub residual: [usize; 2],
}

/// The `status` column's codes and their meaning (module docs), as the tables' JSON metadata lists them.
pub fn status_codes_json() -> serde_json::Value {
    use crate::io::table::RowStatus;
    let emitted = [
        RowStatus::Converged,
        RowStatus::MaxIterations,
        RowStatus::ZClamped,
        RowStatus::OutsideMap,
        RowStatus::ModelFlag,
        RowStatus::MleFailed,
    ];
    serde_json::Value::Object(
        emitted
            .into_iter()
            .map(|s| (s.code().to_string(), s.description().into()))
            .collect(),
    )
}

/// Dataset-level check of the spline PSF model (issue 7): per-localisation goodness of fit is limited by
/// each spot's shot noise, but a model error (optics or calibration not matching the data) shifts the
/// *mean* of the deviance z-scores `gof_z`, which are ≈ N(0, 1) when the model is right; `t` is that mean
/// in units of its standard error. The mean also carries the calibration's own imperfection (PSF tails
/// beyond the spline window, neighbours in a crowded stack): measured +0.97 on a sparse movie with the
/// 30-bead 1e6-photon calibration and matched optics, −0.13 with an isolated 1e7-photon one (BENCHMARKS.md),
/// so it is a relative measure — compare data against a reference acquisition with the same calibration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ModelCheck {
    /// Spline-MLE localisations with a goodness-of-fit z-score.
    pub localizations: usize,
    /// Mean `gof_z` (dimensionless; ≈ 0 when the PSF model is right).
    pub mean_gof_z: f64,
    /// Standard deviation of `gof_z` (≈ 1 when the model is right).
    pub sd_gof_z: f64,
    /// `mean / (sd / √n)`: the mean's significance.
    pub t: f64,
    /// Localisations with a PSF-scale score `shape_z`.
    pub shape_localizations: usize,
    /// Mean `shape_z` (dimensionless; ≈ 0 when the PSF model is right, > 0 = spots wider than the model).
    pub mean_shape_z: f64,
    /// Standard deviation of `shape_z` (≈ 1 when the model is right).
    pub sd_shape_z: f64,
    /// `mean_shape_z / (sd_shape_z / √n)`: that mean's significance (NaN without 3 scores).
    pub shape_t: f64,
}

/// Mean, standard deviation and `mean / (sd / √n)` of `n` values from their sum and sum of squares
/// (NaN for fewer than 3 values).
fn mean_sd_t(n: usize, sum: f64, sum_sq: f64) -> (f64, f64, f64) {
    if n < 3 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let nf = n as f64;
    let mean = sum / nf;
    let sd = ((sum_sq - nf * mean * mean) / (nf - 1.0)).max(0.0).sqrt();
    let t = if sd > 0.0 {
        mean / (sd / nf.sqrt())
    } else {
        0.0
    };
    (mean, sd, t)
}

impl FrameStats {
    /// Add another frame's counts.
    pub fn add(&mut self, o: &FrameStats) {
        self.frames += o.frames;
        for c in 0..2 {
            self.detections[c] += o.detections[c];
            self.unpaired[c] += o.unpaired[c];
        }
        self.pairs += o.pairs;
        self.joint_pairs += o.joint_pairs;
        self.joint_unfitted += o.joint_unfitted;
        for i in 0..5 {
            self.fits_by_status[i] += o.fits_by_status[i];
        }
        self.localizations += o.localizations;
        self.z_clamped += o.z_clamped;
        self.rejected_shape += o.rejected_shape;
        self.rejected_significance += o.rejected_significance;
        self.neighbour_refits[0] += o.neighbour_refits[0];
        self.neighbour_refits[1] += o.neighbour_refits[1];
        self.residual[0] += o.residual[0];
        self.residual[1] += o.residual[1];
        self.gof_n += o.gof_n;
        self.gof_sum += o.gof_sum;
        self.gof_sum_sq += o.gof_sum_sq;
        self.shape_n += o.shape_n;
        self.shape_sum += o.shape_sum;
        self.shape_sum_sq += o.shape_sum_sq;
    }

    /// The dataset-level model check of the spline-MLE rows, `None` without at least 3 of them.
    pub fn model_check(&self) -> Option<ModelCheck> {
        if self.gof_n < 3 {
            return None;
        }
        let (mean, sd, t) = mean_sd_t(self.gof_n, self.gof_sum, self.gof_sum_sq);
        let (ms, ss, ts) = mean_sd_t(self.shape_n, self.shape_sum, self.shape_sum_sq);
        Some(ModelCheck {
            localizations: self.gof_n,
            mean_gof_z: mean,
            sd_gof_z: sd,
            t,
            shape_localizations: self.shape_n,
            mean_shape_z: ms,
            sd_shape_z: ss,
            shape_t: ts,
        })
    }
}

/// The result of one frame.
#[derive(Debug, Clone, Default)]
pub struct FrameResult {
    /// Localisations (frame numbers 0-based).
    pub locs: Vec<Localization>,
    /// Counts.
    pub stats: FrameStats,
}

/// A planned localiser for one calibration profile: immutable and shareable across threads.
pub struct Localizer {
    profile: Profile,
    params: LocalizeParams,
    camera: Camera,
    map: PiecewiseAffine,
    map_inv_affine: Affine2,
    rects: [Rect; 2],
    pixel_nm: f64,
    fit_window: usize,
    focus_z: f64,
    /// Disparity range (nm) of the table, for pairing.
    d_range: (f64, f64),
    u: (f64, f64),
    /// Per channel: normalised autocorrelation of the Wiener filter's impulse response on a
    /// `(2w−1) × (2w−1)` grid (w = fit window), the correlation of the noise in deconvolved frames.
    noise_corr: [Vec<f64>; 2],
    /// Per channel: how raw-pixel variance reaches a deconvolved pixel (signal shot noise included).
    noise_kernel: [NoiseKernel; 2],
    /// NSR of the detection filter (the fitting NSR unless `detect_nsr` is set).
    det_nsr: f64,
    /// Per channel: the noise kernel of the detection filter.
    det_kernel: [NoiseKernel; 2],
    /// Per channel: side-lobe envelope of calibration PSFs through the detection filter (ghost test).
    ghost_envelope: [GhostEnvelope; 2],
    /// Variance of photoelectron counts per mean (EM excess-noise factor F², 1 without EM gain).
    excess: f64,
    /// Read-noise variance (e⁻²).
    read_var_e2: f64,
    /// The joint spline MLE (method `SplineMle`).
    mle: Option<crate::localize::mle::JointFitter<crate::localize::mle::ProfileGeometry>>,
    /// Joint biplane detection (`joint_detection`).
    joint: Option<JointDetection>,
    /// Per channel: the noise kernel of the residual detection filter (`residual_detection` with the
    /// spline MLE and joint detection).
    res_kernel: Option<[NoiseKernel; 2]>,
    /// Per channel: side-lobe envelope of calibration PSFs through the residual filter (the matched
    /// filter's long cross-shaped lobes: one faint emitter would otherwise give several candidates).
    res_envelope: Option<[GhostEnvelope; 2]>,
    /// Gaussian-method flux per photon versus depth (the profile's, or computed from its PSF stacks).
    intensity_scale: crate::profile::IntensityScale,
}

/// Which images joint detection searches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum JointSource {
    /// The frame's detection images (before any fit).
    Detection,
    /// The residual after the frame's spline-MLE fits, through the residual detection filter.
    Residual,
}

impl JointSource {
    /// Channel `c`'s image searched (`separate`: the detection filter differs from the fitting one).
    fn image(self, s: &LocalizeScratch, separate: bool, c: usize) -> &Array2<f32> {
        match self {
            JointSource::Residual => &s.rdet[c],
            JointSource::Detection if separate => &s.det[c],
            JointSource::Detection => &s.decon[c],
        }
    }
}

/// The planned geometry of joint biplane detection.
#[derive(Debug, Clone)]
struct JointDetection {
    /// Channel-2 position (px) of the centre of every channel-1 pixel (row-major) through the focus map.
    map: Vec<(f32, f32)>,
    /// Per depth: the channel-2 displacement (px) of an emitter's image from `map`.
    offsets: Vec<(f32, f32)>,
    /// The depths (nm, calibration frame).
    z_nm: Vec<f64>,
}

impl JointDetection {
    /// Depths at [`JOINT_STEP_PX`] of disparity over the table's range; the displacement of channel 2 at
    /// each: along the disparity direction `u` the calibrated disparity, across it the lateral tables'
    /// prediction (an emitter at reference position `a` is imaged at `p₁ = a + s₁(z)` and
    /// `p₂ = F(a + s₁(z_f)) + s₂(z) − s₂(z_f)`, so `p₂ − F(p₁) ≈ A·(s₁(z_f) − s₁(z)) + s₂(z) − s₂(z_f)` with
    /// `A` the map's linear part, as the pairing chain inverts it).
    fn new(profile: &Profile, map: &PiecewiseAffine) -> Self {
        let pix = profile.setup.pixel_size_nm;
        let t = &profile.z_table;
        let (zlo, zhi) = t.z_range_nm;
        let span_px = ((t.curve.eval(zhi) - t.curve.eval(zlo)).abs() / pix).max(JOINT_STEP_PX);
        let n = ((span_px / JOINT_STEP_PX).ceil() as usize + 1).max(2);
        let (u0, u1) = profile.maps.disparity_dir;
        let l1 = &profile.lateral[0];
        let l2 = &profile.lateral[1];
        let zf = profile
            .z_nm
            .get(profile.maps.focus_plane)
            .copied()
            .unwrap_or(0.5 * (zlo + zhi));
        let (s1f, s2f) = (l1.shift_px(zf), l2.shift_px(zf));
        let g = map.global();
        let mut offsets = Vec::with_capacity(n);
        let mut z_nm = Vec::with_capacity(n);
        for k in 0..n {
            let z = zlo + (zhi - zlo) * k as f64 / (n - 1) as f64;
            let along = t.curve.eval(z) / pix;
            let (s1, s2) = (l1.shift_px(z), l2.shift_px(z));
            let a = g.apply_linear(s1f.0 - s1.0, s1f.1 - s1.1);
            let full = (a.0 + s2.0 - s2f.0, a.1 + s2.1 - s2f.1);
            let perp = full.0 * u1 - full.1 * u0;
            let o = (along * u0 + perp * u1, along * u1 - perp * u0);
            let ok = o.0.is_finite() && o.1.is_finite();
            offsets.push(if ok {
                (o.0 as f32, o.1 as f32)
            } else {
                ((along * u0) as f32, (along * u1) as f32)
            });
            z_nm.push(z);
        }
        let r = profile.rects[0];
        let mut m = Vec::with_capacity(r.width * r.height);
        for i in 0..r.height {
            for j in 0..r.width {
                let q = map.apply(j as f64 + 0.5, i as f64 + 0.5);
                m.push((q.x as f32, q.y as f32));
            }
        }
        Self {
            map: m,
            offsets,
            z_nm,
        }
    }
}

/// Largest value, over all calibration planes, of the deconvolved PSF relative to its peak, on a grid of
/// offsets (rows, cols) from the peak: how bright a side lobe of a deconvolved emitter can be.
#[derive(Debug, Clone)]
struct GhostEnvelope {
    /// Half side of the grid (px): offsets −half…half.
    half: i64,
    /// `(2·half+1)²` values, row-major, zero offset in the middle.
    values: Vec<f32>,
}

impl GhostEnvelope {
    /// Deconvolve every plane of `stack` with the in-focus Wiener filter and take the envelope.
    fn new(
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
                let (mut pk, mut pr, mut pc) = (f32::NEG_INFINITY, 0i64, 0i64);
                for ((r, c), &v) in out.indexed_iter() {
                    if v > pk {
                        (pk, pr, pc) = (v, r as i64, c as i64);
                    }
                }
                if !(pk.is_finite() && pk > 0.0) {
                    continue;
                }
                for ((r, c), &v) in out.indexed_iter() {
                    let (dr, dc) = (r as i64 - pr, c as i64 - pc);
                    if dr.abs() <= half && dc.abs() <= half {
                        let k = ((dr + half) as usize) * side + (dc + half) as usize;
                        env[k] = env[k].max(v / pk);
                    }
                }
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
    fn at(&self, dr: i64, dc: i64) -> f64 {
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
struct NoiseKernel {
    /// Noise-variance gain `Σ g²` of the filter (deconvolved variance per unit raw variance).
    gain: f64,
    /// The taps by row: `(Δrow, first Δcol, offset into weights, length)`, each row's `Δcol` range
    /// contiguous (gaps between kept taps carry weight 0), rows in increasing `Δrow`.
    rows: Vec<(i64, i64, usize, usize)>,
    /// Weights of raw pixels around the deconvolved pixel, row after row; they sum to 1.
    weights: Vec<f64>,
}

impl NoiseKernel {
    /// Impulse response of the planned Wiener filter for `psf` (`origin` and `nsr` as in deconvolution).
    fn new(psf: &Array2<f32>, origin: (f64, f64), nsr: f64) -> Result<Self, LocalizeError> {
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
    fn local_mean(&self, raw: &Array2<f32>, row: i64, col: i64) -> f64 {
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

/// Per-thread buffers of a [`Localizer`].
pub struct LocalizeScratch {
    wiener: Vec<Wiener>,
    /// Detection filters (only when the detection NSR differs from the fitting one).
    wiener_det: Vec<Wiener>,
    /// Detection images (empty unless `wiener_det` is planned).
    det: [Array2<f32>; 2],
    electrons: Array2<f32>,
    chan: [Array2<f32>; 2],
    decon: [Array2<f32>; 2],
    detector: Detector,
    cands: [Vec<Candidate>; 2],
    fitters: Vec<Fitter<EllipticalGaussian, 6>>,
    window: Vec<f32>,
    /// Model Jacobian of the current fit window (coloured-noise errors), reused across fits.
    jac: Vec<[f64; 6]>,
    /// Width-test outcome of each localisation of the current frame (spline MLE).
    shape: Vec<bool>,
    /// The same for the localisations the spline MLE kept after its first pass.
    kept_shape: Vec<bool>,
    /// Which rows added by residual detection duplicate another row after the refits.
    duplicate: Vec<bool>,
    mle: crate::localize::mle::MleScratch,
    /// Joint detection: the channels' noise-normalised detection images (empty without joint detection).
    norm: [Array2<f32>; 2],
    /// Joint detection statistic on the channel-1 grid, its best depth per pixel and its peaks.
    jstat: Array2<f32>,
    jbest: Vec<u16>,
    /// Sliding maxima of the channel-2 detection image ([`crate::localize::detect::joint_statistic_into`]).
    jbox: Vec<f32>,
    jpeaks: Vec<(usize, usize, f32)>,
    /// Residual detection: its filters, the residual channels (e⁻) and their filtered images (empty
    /// without residual detection).
    wiener_res: Vec<Wiener>,
    res: [Array2<f32>; 2],
    rdet: [Array2<f32>; 2],
}

/// One channel's fit of an emitter (px in its region).
#[derive(Debug, Clone, Copy)]
struct SpotFit {
    x: f64,
    y: f64,
    sx: f64,
    sy: f64,
    amp: f64,
    bg: f64,
    ex: f64,
    ey: f64,
    chi2: f64,
    status: FitStatus,
}

impl SpotFit {
    /// The fitted Gaussian's volume × (1 + `nsr`): the flux (photoelectrons) of the deconvolved spot, before
    /// the profile's intensity scale.
    fn flux(&self, nsr: f64) -> f64 {
        self.amp * 2.0 * std::f64::consts::PI * self.sx * self.sy * (1.0 + nsr)
    }
}

impl Localizer {
    /// Plan a localiser.
    ///
    /// # Errors
    /// Invalid options; a profile without PSFs (loaded with `load_summary`) or with a malformed map.
    pub fn new(profile: &Profile, params: &LocalizeParams) -> Result<Self, LocalizeError> {
        params.validate()?;
        if profile.psf_focus.len() != 2 {
            return Err(LocalizeError::Profile(
                "the profile's in-focus PSFs are not loaded".into(),
            ));
        }
        let camera = Camera::from_spec(&profile.setup.camera, None, None)
            .map_err(|e| LocalizeError::Profile(format!("camera: {e}")))?;
        let map = profile
            .focus_map()
            .map_err(|e| LocalizeError::Profile(e.to_string()))?;
        let map_inv_affine = map
            .global()
            .inverse()
            .ok_or_else(|| LocalizeError::Profile("singular channel map".into()))?;
        let t = &profile.z_table;
        let d_range = (t.curve.eval(t.z_range_nm.0), t.curve.eval(t.z_range_nm.1));
        let noise_kernel = [
            NoiseKernel::new(
                &profile.psf_focus[0],
                profile.psf.origin_px[0],
                profile.psf.nsr,
            )?,
            NoiseKernel::new(
                &profile.psf_focus[1],
                profile.psf.origin_px[1],
                profile.psf.nsr,
            )?,
        ];
        let det_nsr = params.detect_nsr.unwrap_or(profile.psf.nsr);
        let det_kernel = if det_nsr == profile.psf.nsr {
            noise_kernel.clone()
        } else {
            [
                NoiseKernel::new(&profile.psf_focus[0], profile.psf.origin_px[0], det_nsr)?,
                NoiseKernel::new(&profile.psf_focus[1], profile.psf.origin_px[1], det_nsr)?,
            ]
        };
        let ghost_envelope = [
            GhostEnvelope::new(
                profile.psf_stacks.first().map_or(&[][..], |v| &v[..]),
                &profile.psf_focus[0],
                profile.psf.origin_px[0],
                det_nsr,
            )?,
            GhostEnvelope::new(
                profile.psf_stacks.get(1).map_or(&[][..], |v| &v[..]),
                &profile.psf_focus[1],
                profile.psf.origin_px[1],
                det_nsr,
            )?,
        ];
        let mle = match params.method {
            LocalizeMethod::Gaussian => None,
            LocalizeMethod::SplineMle => Some(
                crate::localize::mle::JointFitter::for_profile(
                    profile,
                    &params.mle,
                    camera.em_excess_noise(),
                )
                .map_err(|e| LocalizeError::Profile(e.to_string()))?,
            ),
        };
        let joint = params
            .joint_detection
            .then(|| JointDetection::new(profile, &map));
        let (res_kernel, res_envelope) =
            if params.residual_detection && joint.is_some() && mle.is_some() {
                let nsr = params.residual_nsr;
                let (focus, origin) = (&profile.psf_focus, profile.psf.origin_px);
                let kernel = |c: usize| NoiseKernel::new(&focus[c], origin[c], nsr);
                let envelope = |c: usize| {
                    let stack = profile.psf_stacks.get(c).map_or(&[][..], |v| &v[..]);
                    GhostEnvelope::new(stack, &focus[c], origin[c], nsr)
                };
                (
                    Some([kernel(0)?, kernel(1)?]),
                    Some([envelope(0)?, envelope(1)?]),
                )
            } else {
                (None, None)
            };
        let mut loc = Self {
            intensity_scale: profile
                .summary
                .intensity_scale
                .clone()
                .unwrap_or_else(crate::profile::IntensityScale::identity),
            mle,
            joint,
            res_kernel,
            res_envelope,
            ghost_envelope,
            profile: profile.clone(),
            params: params.clone(),
            map,
            map_inv_affine,
            rects: profile.rects,
            pixel_nm: profile.setup.pixel_size_nm,
            fit_window: profile.psf.fit_window_px,
            focus_z: profile.summary.nominal_focus_nm,
            d_range,
            u: profile.maps.disparity_dir,
            noise_corr: [
                wiener_noise_correlation(
                    &profile.psf_focus[0],
                    profile.psf.nsr,
                    profile.psf.fit_window_px,
                ),
                wiener_noise_correlation(
                    &profile.psf_focus[1],
                    profile.psf.nsr,
                    profile.psf.fit_window_px,
                ),
            ],
            noise_kernel,
            det_nsr,
            det_kernel,
            excess: camera.em_excess_noise().unwrap_or(1.0),
            read_var_e2: camera.read_noise_e().powi(2),
            camera,
        };
        if profile.summary.intensity_scale.is_none() {
            // A profile from before the table existed: measure it now (a failure keeps flux per photon 1).
            if let Ok(t) = loc.measure_intensity_scale() {
                loc.intensity_scale = t;
            }
        }
        Ok(loc)
    }

    /// The Gaussian method's flux per photon of each channel's calibrated PSF at up to
    /// [`INTENSITY_SCALE_DEPTHS`] depths over the disparity table's range: the calibrated PSF at that depth
    /// (the spline model's window when the profile has one — the light the spline MLE counts — else the PSF
    /// stack's plane; unit sum × 10⁶ photons) alone in an empty channel, Wiener-deconvolved and fitted at the
    /// deconvolved peak exactly as in [`Localizer::frame`]; flux = the fit's volume × (1 + NSR), as the table
    /// reported it before this correction, divided by the photons placed in the channel.
    fn measure_intensity_scale(&self) -> Result<crate::profile::IntensityScale, LocalizeError> {
        let p = &self.profile;
        if p.psf_stacks.len() != 2 || p.z_nm.is_empty() {
            return Err(LocalizeError::Profile("no PSF stacks".into()));
        }
        let (zlo, zhi) = p.z_table.z_range_nm;
        let finite = |c: usize, k: usize| {
            p.psf_stacks[c]
                .get(k)
                .is_some_and(|a| !a.is_empty() && a.iter().all(|v| v.is_finite()))
        };
        let planes: Vec<usize> = (0..p.z_nm.len())
            .filter(|&k| p.z_nm[k] >= zlo && p.z_nm[k] <= zhi && finite(0, k) && finite(1, k))
            .collect();
        if planes.is_empty() {
            return Err(LocalizeError::Profile(
                "no PSF plane in the table's range".into(),
            ));
        }
        let n = planes.len().min(INTENSITY_SCALE_DEPTHS);
        let chosen: Vec<usize> = (0..n)
            .map(|i| {
                planes[if n == 1 {
                    0
                } else {
                    i * (planes.len() - 1) / (n - 1)
                }]
            })
            .collect();
        let mut s = self.scratch()?;
        let nsr = p.psf.nsr;
        const PHOTONS: f64 = 1e6;
        let mut out = crate::profile::IntensityScale::identity();
        let (mut win, mut ss) = (
            crate::profile::spline::PsfWindow::default(),
            crate::profile::spline::SplineScratch::default(),
        );
        for &k in &chosen {
            let mut ratio = [f64::NAN; 2];
            for c in 0..2 {
                let (h, w) = s.chan[c].dim();
                s.chan[c].fill(0.0);
                let mut placed = 0.0;
                if let Some(sp) = &p.spline {
                    // The spline's window (larger than the stacks': the light the spline MLE counts too).
                    sp.psf[c].eval_window(
                        0.5 * w as f64 + 0.3,
                        0.5 * h as f64 + 0.3,
                        p.z_nm[k],
                        0,
                        0,
                        w,
                        h,
                        &mut win,
                        &mut ss,
                    );
                    for (o, &v) in s.chan[c].iter_mut().zip(&win.v) {
                        let e = f64::from(v.max(0.0)) * PHOTONS;
                        *o = e as f32;
                        placed += e;
                    }
                } else {
                    let plane = &p.psf_stacks[c][k];
                    let (ph, pw) = plane.dim();
                    let (r0, c0) = (h as i64 / 2 - ph as i64 / 2, w as i64 / 2 - pw as i64 / 2);
                    for ((r, q), &v) in plane.indexed_iter() {
                        let (fr, fc) = (r0 + r as i64, c0 + q as i64);
                        if fr >= 0 && fc >= 0 && (fr as usize) < h && (fc as usize) < w {
                            let e = f64::from(v.max(0.0)) * PHOTONS;
                            s.chan[c][(fr as usize, fc as usize)] = e as f32;
                            placed += e;
                        }
                    }
                }
                s.wiener[c]
                    .apply_into(s.chan[c].view(), s.decon[c].view_mut())
                    .map_err(|e| LocalizeError::Profile(format!("deconvolution: {e}")))?;
                let (mut best, mut at) = (f32::NEG_INFINITY, (0.0, 0.0));
                for ((r, q), &v) in s.decon[c].indexed_iter() {
                    if v > best {
                        best = v;
                        at = (q as f64 + 0.5, r as f64 + 0.5);
                    }
                }
                if let Ok(f) = self.fit(c, at, 1.0, &mut s) {
                    if placed > 0.0 {
                        ratio[c] = f.flux(nsr) / placed;
                    }
                }
            }
            if ratio.iter().all(|r| r.is_finite() && *r > 0.0) {
                out.z_nm.push(p.z_nm[k]);
                out.per_photon[0].push(ratio[0]);
                out.per_photon[1].push(ratio[1]);
            }
        }
        if out.z_nm.is_empty() {
            return Err(LocalizeError::Profile(
                "the PSF stacks could not be fitted".into(),
            ));
        }
        Ok(out)
    }

    /// Whether joint detection searches the frame's detection images (on, and residual detection off).
    fn joint_on_frame(&self) -> bool {
        self.joint.is_some() && self.res_kernel.is_none()
    }

    /// Whether detection runs on its own filter (a detection NSR different from the fitting NSR).
    fn separate_detection(&self) -> bool {
        self.det_nsr != self.profile.psf.nsr
    }

    /// The profile.
    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// Frame size (width, height) px the localiser expects.
    pub fn frame_size(&self) -> (usize, usize) {
        self.profile.frame_size_px
    }

    /// Allocate per-thread buffers (plans the Wiener filters).
    ///
    /// # Errors
    /// Wiener planning errors.
    pub fn scratch(&self) -> Result<LocalizeScratch, LocalizeError> {
        let (fw, fh) = self.frame_size();
        let mut wiener = Vec::new();
        let mut wiener_det = Vec::new();
        let mut wiener_res = Vec::new();
        let mut fitters = Vec::new();
        let opts = FitOptions {
            max_iterations: self.params.max_iterations,
            ..FitOptions::default()
        };
        for c in 0..2 {
            let r = self.rects[c];
            wiener.push(
                Wiener::new(
                    r.height,
                    r.width,
                    self.profile.psf_focus[c].view(),
                    self.profile.psf.origin_px[c],
                    self.profile.psf.nsr,
                )
                .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?,
            );
            if self.res_kernel.is_some() {
                wiener_res.push(
                    Wiener::new(
                        r.height,
                        r.width,
                        self.profile.psf_focus[c].view(),
                        self.profile.psf.origin_px[c],
                        self.params.residual_nsr,
                    )
                    .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?,
                );
            }
            if self.separate_detection() {
                wiener_det.push(
                    Wiener::new(
                        r.height,
                        r.width,
                        self.profile.psf_focus[c].view(),
                        self.profile.psf.origin_px[c],
                        self.det_nsr,
                    )
                    .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?,
                );
            }
            let m = EllipticalGaussian::new(self.profile.fit_theta_rad[c])
                .map_err(|e| LocalizeError::Profile(format!("fit model: {e}")))?;
            fitters.push(
                Fitter::new(m, opts).map_err(|e| LocalizeError::Profile(format!("fitter: {e}")))?,
            );
        }
        let z = |r: &Rect| Array2::<f32>::zeros((r.height, r.width));
        // Residual detection's planes per channel (empty without it).
        let res_planes = || {
            if self.res_kernel.is_some() {
                [z(&self.rects[0]), z(&self.rects[1])]
            } else {
                [Array2::zeros((0, 0)), Array2::zeros((0, 0))]
            }
        };
        let zd = |r: &Rect| {
            if self.separate_detection() {
                z(r)
            } else {
                Array2::<f32>::zeros((0, 0))
            }
        };
        Ok(LocalizeScratch {
            wiener,
            wiener_det,
            det: [zd(&self.rects[0]), zd(&self.rects[1])],
            electrons: Array2::zeros((fh, fw)),
            chan: [z(&self.rects[0]), z(&self.rects[1])],
            decon: [z(&self.rects[0]), z(&self.rects[1])],
            detector: Detector::new(),
            cands: [Vec::new(), Vec::new()],
            fitters,
            window: Vec::with_capacity(self.fit_window * self.fit_window),
            jac: vec![[0.0; 6]; self.fit_window * self.fit_window],
            shape: Vec::new(),
            kept_shape: Vec::new(),
            duplicate: Vec::new(),
            mle: self.mle.as_ref().map(|m| m.scratch()).unwrap_or_default(),
            norm: if self.joint.is_some() {
                [z(&self.rects[0]), z(&self.rects[1])]
            } else {
                [Array2::zeros((0, 0)), Array2::zeros((0, 0))]
            },
            jstat: if self.joint.is_some() {
                z(&self.rects[0])
            } else {
                Array2::zeros((0, 0))
            },
            jbest: Vec::new(),
            jbox: Vec::new(),
            jpeaks: Vec::new(),
            res: res_planes(),
            rdet: res_planes(),
            wiener_res,
        })
    }

    /// Localise one frame (ADU, full frame, rows = y); `frame` is the 0-based frame number.
    ///
    /// # Errors
    /// A frame whose size does not match the calibration, or non-finite pixels.
    pub fn frame(
        &self,
        frame: u32,
        adu: ArrayView2<f32>,
        s: &mut LocalizeScratch,
    ) -> Result<FrameResult, LocalizeError> {
        let (fw, fh) = self.frame_size();
        if adu.dim() != (fh, fw) {
            return Err(LocalizeError::Input(format!(
                "frame {} is {}×{} px but the calibration is for {fw}×{fh} px",
                frame + 1,
                adu.ncols(),
                adu.nrows()
            )));
        }
        if adu.iter().any(|v| !v.is_finite()) {
            return Err(LocalizeError::Input(format!(
                "frame {} has non-finite pixel values",
                frame + 1
            )));
        }
        self.camera
            .to_photoelectrons_into(adu, s.electrons.view_mut())
            .map_err(|e| LocalizeError::Input(format!("camera: {e}")))?;
        let mut stats = FrameStats {
            frames: 1,
            ..FrameStats::default()
        };
        let mut noise = [0.0f32; 2];
        // Background and noise σ of each channel's detection image (joint detection).
        let mut det_bg_noise = [(0.0f32, 0.0f32); 2];
        let border = self.fit_window / 2 + 1;
        for c in 0..2 {
            let r = self.rects[c];
            s.chan[c].assign(
                &s.electrons
                    .slice(ndarray::s![r.y..r.y + r.height, r.x..r.x + r.width]),
            );
            s.wiener[c]
                .apply_into(s.chan[c].view(), s.decon[c].view_mut())
                .map_err(|e| LocalizeError::Input(format!("deconvolution: {e}")))?;
            let separate = self.separate_detection();
            if separate {
                s.wiener_det[c]
                    .apply_into(s.chan[c].view(), s.det[c].view_mut())
                    .map_err(|e| LocalizeError::Input(format!("deconvolution: {e}")))?;
            }
            let dp = DetectParams {
                threshold_sigma: self.params.threshold_sigma,
                min_separation_px: 3,
                centroid_radius_px: 2,
                border_px: border,
                min_noise: (self.det_kernel[c].gain
                    * (self.read_var_e2.max(self.params.min_variance_e2)))
                .sqrt(),
            };
            let mut v = std::mem::take(&mut s.cands[c]);
            let img = if separate { &s.det[c] } else { &s.decon[c] };
            s.detector.candidates_into(img.view(), &dp, &mut v);
            if self.joint_on_frame() {
                det_bg_noise[c] = match v.first() {
                    Some(d) => (d.background, d.noise),
                    None => {
                        let (b, n) = s.detector.background_noise(img.view());
                        (b, n.max(dp.min_noise as f32))
                    }
                };
            }
            self.drop_below_local_noise(c, &s.chan[c], &mut v);
            self.drop_ghosts(c, &mut v);
            noise[c] = if separate {
                s.detector.background_noise(s.decon[c].view()).1
            } else {
                v.first().map_or(0.0, |c| c.noise)
            };
            stats.detections[c] = v.len();
            s.cands[c] = v;
        }
        // Pairing along the disparity segment.
        let mut pairs: Vec<(usize, usize, Option<usize>)> = self
            .pair(&s.cands[0], &s.cands[1])
            .into_iter()
            .map(|(a, b)| (a, b, None))
            .collect();
        stats.pairs = pairs.len();
        stats.unpaired = [
            s.cands[0].len() - pairs.len(),
            s.cands[1].len() - pairs.len(),
        ];
        // With residual detection the joint statistic runs on the residual instead (after the first fits).
        if let Some(j) = self.joint.as_ref().filter(|_| self.joint_on_frame()) {
            let before = pairs.len();
            self.joint_pairs(
                j,
                JointSource::Detection,
                det_bg_noise,
                border,
                &mut pairs,
                s,
            )?;
            stats.joint_pairs = pairs.len() - before;
        }
        let mut locs = Vec::with_capacity(pairs.len());
        for &(a, b, joint) in &pairs {
            let f1 = self.fit(
                0,
                (s.cands[0][a].x_px, s.cands[0][a].y_px),
                noise[0] as f64,
                s,
            );
            let f2 = self.fit(
                1,
                (s.cands[1][b].x_px, s.cands[1][b].y_px),
                noise[1] as f64,
                s,
            );
            let worst = match (f1, f2) {
                (Ok(x), Ok(y)) => {
                    if x.status == FitStatus::MaxIterations || y.status == FitStatus::MaxIterations
                    {
                        FitStatus::MaxIterations
                    } else {
                        FitStatus::Converged
                    }
                }
                (Err(e), _) | (_, Err(e)) => e,
            };
            stats.fits_by_status[worst.code() as usize] += 1;
            // A joint pair whose Gaussian fits fail still goes to the spline MLE, from the detection's
            // positions (its widths judged by the MLE's significance and fit, not by the width test).
            let (f1, f2, fitted) = match (f1, f2, joint, &self.mle) {
                (Ok(f1), Ok(f2), _, _) => (f1, f2, true),
                (f1, f2, Some(k), Some(_)) => {
                    stats.joint_unfitted += 1;
                    let z = self.joint.as_ref().map_or(0.0, |j| j.z_nm[k]);
                    let f1 = f1.unwrap_or_else(|_| self.unfitted(0, &s.cands[0][a], z));
                    let f2 = f2.unwrap_or_else(|_| self.unfitted(1, &s.cands[1][b], z));
                    (f1, f2, false)
                }
                _ => continue,
            };
            let bkgstd = 0.5 * (noise[0] + noise[1]) as f64;
            let l = self.assemble(frame, &f1, &f2, bkgstd);
            let shape = fitted && self.shape_ok(l.z_nm, &f1, &f2);
            if self.mle.is_none() && !shape {
                stats.rejected_shape += 1;
                continue;
            }
            s.shape.push(shape);
            locs.push(l);
        }
        if let Some(m) = &self.mle {
            let zoff = if self.params.z_relative_to_focus {
                self.focus_z
            } else {
                0.0
            };
            // The Gaussian width test alone rejects many faint true emitters whose Gaussian widths are noisy,
            // so a pair failing it is kept when the MLE explains its windows as a single emitter: before the
            // neighbour-aware refits it must be significant (`min_llr`; its goodness of fit is not judged
            // yet, unmodelled neighbours inflate it) and is refitted tentatively — never a neighbour of the
            // others, which a spurious row would corrupt — and after them `gof_z ≤ shape_gof_z`. A Gaussian
            // row kept because its MLE failed (status 8) must pass the width test.
            let o = &self.params.mle;
            let shapes = std::mem::take(&mut s.shape);
            let mut kept_shape = std::mem::take(&mut s.kept_shape);
            kept_shape.clear();

            let (mut bad_shape, mut bad_llr) = (0, 0);
            // (`res_kernel` exists only with joint detection.)
            let with_model = self.res_kernel.is_some();
            m.begin_frame(
                &mut locs,
                &s.chan,
                [self.read_var_e2; 2],
                zoff,
                with_model,
                |i, l, f| {
                    if shapes[i] {
                        kept_shape.push(true);
                        Some(true)
                    } else if l.status != 8 && f.llr >= o.min_llr {
                        kept_shape.push(false);
                        Some(false)
                    } else {
                        bad_shape += 1;
                        None
                    }
                },
                &mut s.mle,
            );
            // Residual detection adds rows (after these, in `locs` and in the frame's rows) before the
            // neighbour-aware refits, which then refit every row with all the others known.
            let first_added = locs.len();
            if let (Some(j), true) = (&self.joint, with_model) {
                let tried =
                    self.residual_pass(m, j, frame, zoff, border, noise, &mut pairs, &mut locs, s);
                match tried {
                    Ok(n) => stats.residual[0] += n,
                    Err(e) => {
                        m.clear_model(&s.chan, &mut s.mle);
                        return Err(e);
                    }
                }
            }
            let refits =
                m.neighbour_refits(&mut locs, &s.chan, [self.read_var_e2; 2], zoff, &mut s.mle);
            // Then every MLE row must be significant (`min_llr`: side lobes and ghosts of bright neighbours,
            // which the neighbour-aware refit explains, fall below it), and a pair failing the width test
            // must fit well; an added row must pass that too and lie inside the calibrated range.
            let fits = s.mle.last_fits();
            // An added row that the refits moved onto another row's emitter.
            let mut dup = std::mem::take(&mut s.duplicate);
            dup.clear();
            let pix = self.profile.setup.pixel_size_nm;
            dup.extend((first_added..locs.len()).map(|i| duplicate_of(&locs[i], &locs[..i], pix)));
            let mut k = 0;
            let (mut gn, mut gs, mut gq) = (0usize, 0.0f64, 0.0f64);
            let (mut sn, mut ss, mut sq) = (0usize, 0.0f64, 0.0f64);
            let mut added_kept = 0;
            locs.retain(|l| {
                let f = &fits[k];
                let (added, shape) = (
                    k >= first_added,
                    kept_shape.get(k).copied().unwrap_or(false),
                );
                k += 1;
                let keep = if added {
                    let ok = added_row_ok(l, f, o) && !dup[k - 1 - first_added];
                    added_kept += usize::from(ok);
                    ok
                } else if l.status == 8 {
                    true
                } else if f.llr < o.min_llr {
                    bad_llr += 1;
                    false
                } else if !shape && (f.gof_z.is_nan() || f.gof_z > o.shape_gof_z) {
                    bad_shape += 1;
                    false
                } else {
                    true
                };
                if !keep {
                    false
                } else if l.status == 8 {
                    true
                } else {
                    // Rows failing the width test are kept only with a small gof_z: they would bias the
                    // dataset's mean downwards, so only the others enter the model check.
                    if f.gof_z.is_finite() && shape {
                        gn += 1;
                        gs += f.gof_z;
                        gq += f.gof_z * f.gof_z;
                        if f.shape_z.is_finite() {
                            sn += 1;
                            ss += f.shape_z;
                            sq += f.shape_z * f.shape_z;
                        }
                    }
                    true
                }
            });
            s.duplicate = dup;
            stats.residual[1] += added_kept;
            stats.gof_n += gn;
            stats.gof_sum += gs;
            stats.gof_sum_sq += gq;
            stats.shape_n += sn;
            stats.shape_sum += ss;
            stats.shape_sum_sq += sq;
            s.shape = shapes;
            s.kept_shape = kept_shape;
            stats.rejected_shape += bad_shape;
            stats.rejected_significance += bad_llr;
            stats.neighbour_refits[0] += refits[0];
            stats.neighbour_refits[1] += refits[1];
        }
        s.shape.clear();
        stats.z_clamped += locs.iter().filter(|l| l.status == 5).count();
        stats.localizations = locs.len();
        Ok(FrameResult { locs, stats })
    }

    /// Residual detection (`residual_detection`): the frame model of the first spline-MLE fits
    /// (`begin_frame`, the rows kept tentatively included) subtracted from each raw
    /// channel, the residual filtered with the residual filter, normalised by the camera's noise at its
    /// robust background level, the joint statistic thresholded at `residual_threshold_sigma` and its peaks
    /// not near a detection of the first pass (either channel within 3 px) nor a side lobe of a brighter
    /// residual peak paired as in joint detection; each is started from the Gaussian fits (or the detection),
    /// fitted by the MLE with the frame model as known counts and, when significant (`mle.min_llr`), fitting
    /// well (`gof_z ≤ mle.shape_gof_z`) and inside the calibrated range, added to the model and appended to
    /// `locs` (the neighbour-aware refits then refit it with the others and judge it again). Returns the
    /// candidates tried.
    #[allow(clippy::too_many_arguments)]
    fn residual_pass(
        &self,
        m: &crate::localize::mle::JointFitter<crate::localize::mle::ProfileGeometry>,
        j: &JointDetection,
        frame: u32,
        zoff: f64,
        border: usize,
        noise: [f32; 2],
        pairs: &mut Vec<(usize, usize, Option<usize>)>,
        locs: &mut Vec<Localization>,
        s: &mut LocalizeScratch,
    ) -> Result<usize, LocalizeError> {
        let Some(kernel) = &self.res_kernel else {
            return Ok(0);
        };
        let mut bg_noise = [(0.0f32, 0.0f32); 2];
        for c in 0..2 {
            s.res[c].assign(&s.chan[c]);
            if let (Some(model), Some(r)) = (s.mle.frame_model(), s.res[c].as_slice_mut()) {
                if model[c].len() == r.len() {
                    for (v, &k) in r.iter_mut().zip(&model[c]) {
                        *v -= k;
                    }
                }
            }
            s.wiener_res[c]
                .apply_into(s.res[c].view(), s.rdet[c].view_mut())
                .map_err(|e| LocalizeError::Input(format!("deconvolution: {e}")))?;
            // The background level from the residual's robust statistics; its noise from the camera model
            // (a robust σ would count the residual's faint emitters as noise: with many of them missed by
            // the first pass it was 1.1–1.5× the model's and hid them).
            let (b, _) = s.detector.background_noise(s.rdet[c].view());
            // The camera's noise at the background (the filter's DC gain is 1 / (1 + NSR)).
            let be = f64::from(b) * (1.0 + self.params.residual_nsr);
            let var =
                (self.excess * be.max(0.0) + self.read_var_e2).max(self.params.min_variance_e2);
            bg_noise[c] = (b, (kernel[c].gain * var).sqrt() as f32);
        }
        let first = pairs.len();
        self.joint_pairs(j, JointSource::Residual, bg_noise, border, pairs, s)?;
        let o = &self.params.mle;
        let pix = self.profile.setup.pixel_size_nm;
        for i in first..pairs.len() {
            let (a, b, k) = pairs[i];
            let z = k.map_or(0.0, |k| j.z_nm.get(k).copied().unwrap_or(0.0));
            let (d1, d2) = (s.cands[0][a], s.cands[1][b]);
            let f1 = self
                .fit(0, (d1.x_px, d1.y_px), f64::from(noise[0]), s)
                .unwrap_or_else(|_| self.unfitted(0, &d1, z));
            let f2 = self
                .fit(1, (d2.x_px, d2.y_px), f64::from(noise[1]), s)
                .unwrap_or_else(|_| self.unfitted(1, &d2, z));
            let mut l = self.assemble(frame, &f1, &f2, 0.5 * f64::from(noise[0] + noise[1]));
            let rows = &locs[..];
            let accept = |l: &Localization, f: &crate::localize::mle::MleFit| {
                added_row_ok(l, f, o) && !duplicate_of(l, rows, pix)
            };
            if m.add_frame_row(
                &mut l,
                &s.chan,
                [self.read_var_e2; 2],
                zoff,
                accept,
                &mut s.mle,
            )
            .is_some()
            {
                locs.push(l);
            }
        }
        Ok(pairs.len() - first)
    }

    /// A stand-in for a failed Gaussian fit of channel `c` at detection `d` of an emitter at depth `z_nm`
    /// (calibration frame): the centroid, the calibrated widths at `z_nm`, the peak above background.
    fn unfitted(&self, c: usize, d: &Candidate, z_nm: f64) -> SpotFit {
        let zs = &self.profile.z_nm;
        let w = (0..zs.len())
            .min_by(|&a, &b| (zs[a] - z_nm).abs().total_cmp(&(zs[b] - z_nm).abs()))
            .and_then(|k| self.profile.widths_px[c].get(k).copied())
            .filter(|w| w.0.is_finite() && w.1.is_finite() && w.0 > 0.0 && w.1 > 0.0)
            .unwrap_or((1.5, 1.5));
        SpotFit {
            x: d.x_px,
            y: d.y_px,
            sx: w.0,
            sy: w.1,
            amp: f64::from(d.peak - d.background).max(0.0),
            bg: f64::from(d.background),
            ex: f64::NAN,
            ey: f64::NAN,
            chi2: f64::NAN,
            status: FitStatus::Converged,
        }
    }

    /// Joint biplane detection (module docs): pairs `(channel-1 index, channel-2 index, Some(depth))` of
    /// emitters found by the joint statistic and not already among `pairs` are appended to `pairs`, their
    /// detections to `s.cands`. `bg_noise` = each channel's detection-image background and noise σ.
    #[allow(clippy::too_many_arguments)]
    fn joint_pairs(
        &self,
        j: &JointDetection,
        src: JointSource,
        bg_noise: [(f32, f32); 2],
        border: usize,
        pairs: &mut Vec<(usize, usize, Option<usize>)>,
        s: &mut LocalizeScratch,
    ) -> Result<(), LocalizeError> {
        if bg_noise.iter().any(|&(b, n)| !(b.is_finite() && n > 0.0)) {
            return Ok(());
        }
        let (kernel, t) = match (src, &self.res_kernel) {
            (JointSource::Detection, _) => (&self.det_kernel, self.params.joint_threshold_sigma),
            (JointSource::Residual, Some(k)) => (k, self.params.residual_threshold_sigma),
            (JointSource::Residual, None) => return Ok(()),
        };
        let separate = self.separate_detection();
        let first = [s.cands[0].len(), s.cands[1].len()];
        let mut norm = std::mem::take(&mut s.norm);
        for c in 0..2 {
            let (b, n) = bg_noise[c];
            let inv = 1.0 / n;
            ndarray::Zip::from(&mut norm[c])
                .and(src.image(s, separate, c))
                .for_each(|o, &v| *o = (v - b) * inv);
        }
        s.norm = norm;
        crate::localize::detect::joint_statistic_into(
            s.norm[0].view(),
            s.norm[1].view(),
            &j.map,
            &j.offsets,
            JOINT_MIN_CHANNEL_SIGMA,
            border,
            t,
            &mut s.jstat,
            &mut s.jbest,
            &mut s.jbox,
        )
        .map_err(|e| LocalizeError::Input(format!("joint detection: {e}")))?;
        let mut peaks = std::mem::take(&mut s.jpeaks);
        s.detector
            .peaks_into(s.jstat.view(), t, 3, border, &mut peaks);
        let (h2, w2) = s.norm[1].dim();
        let w1 = s.norm[0].ncols();
        let dd2 = JOINT_DEDUP_PX * JOINT_DEDUP_PX;
        let near =
            |a: &Candidate, x: f64, y: f64| (a.x_px - x).powi(2) + (a.y_px - y).powi(2) <= dd2;
        let rad = JOINT_SEARCH_PX.ceil() as i64;
        for &(r, c, _) in &peaks {
            let Some(&k) = s.jbest.get(r * w1 + c) else {
                continue;
            };
            let k = usize::from(k);
            if k >= j.offsets.len() {
                continue;
            }
            let (mx, my) = j.map[r * w1 + c];
            let (px, py) = (
                f64::from(mx + j.offsets[k].0),
                f64::from(my + j.offsets[k].1),
            );
            // The channel-2 peak: the brightest pixel whose centre lies within the search radius.
            let mut top: Option<(f32, usize, usize)> = None;
            let (pr, pc) = (py.floor() as i64, px.floor() as i64);
            for rr in pr - rad..=pr + rad {
                for cc in pc - rad..=pc + rad {
                    let d2 = (cc as f64 + 0.5 - px).powi(2) + (rr as f64 + 0.5 - py).powi(2);
                    if d2 > JOINT_SEARCH_PX * JOINT_SEARCH_PX
                        || rr < border as i64
                        || cc < border as i64
                        || rr + border as i64 >= h2 as i64
                        || cc + border as i64 >= w2 as i64
                    {
                        continue;
                    }
                    let v = s.norm[1][(rr as usize, cc as usize)];
                    if v.is_finite() && top.is_none_or(|t| v > t.0) {
                        top = Some((v, rr as usize, cc as usize));
                    }
                }
            }
            let Some((_, r2, c2)) = top else { continue };
            // Cheapest tests first (at background 0 the deconvolution's structure gives many peaks).
            let img = |c: usize| src.image(s, separate, c);
            let d1 = crate::localize::detect::candidate_at(
                img(0).view(),
                r,
                c,
                2,
                bg_noise[0].0,
                bg_noise[0].1,
            );
            let d2 = crate::localize::detect::candidate_at(
                img(1).view(),
                r2,
                c2,
                2,
                bg_noise[1].0,
                bg_noise[1].1,
            );
            // Already paired (per channel or by a brighter joint peak)?
            if pairs.iter().any(|&(a, b, _)| {
                near(&s.cands[0][a], d1.x_px, d1.y_px) || near(&s.cands[1][b], d2.x_px, d2.y_px)
            }) {
                continue;
            }
            // Side lobes of bright emitters in both channels can line up along the segment at some depth:
            // a joint candidate must clear a wider margin than a per-channel detection.
            // (Not in the residual: the fitted emitters' images, lobes included, are subtracted there.)
            let gm = JOINT_GHOST_FACTOR;
            if src == JointSource::Detection
                && (self.is_ghost(0, &d1, &s.cands[0], gm)
                    || self.is_ghost(1, &d2, &s.cands[1], gm))
            {
                continue;
            }
            // In the residual, lobes of the brighter residual candidates (the matched filter's cross).
            if let (JointSource::Residual, Some(env)) = (src, &self.res_envelope) {
                let m = self.params.ghost_margin * RESIDUAL_GHOST_FACTOR;
                if Self::is_ghost_of(&env[0], m, &d1, &s.cands[0][first[0]..])
                    || Self::is_ghost_of(&env[1], m, &d2, &s.cands[1][first[1]..])
                {
                    continue;
                }
            }
            // Significance with the local noise of each channel (emitters' own shot noise included).
            let mut zs = [0.0f64; 2];
            for (ch, (rr, cc)) in [(r, c), (r2, c2)].into_iter().enumerate() {
                let (b, n) = bg_noise[ch];
                let sd =
                    self.local_noise(&s.chan[ch], rr as i64, cc as i64, f64::from(n), &kernel[ch]);
                zs[ch] = f64::from(img(ch)[(rr, cc)] - b) / sd;
            }
            let min = f64::from(JOINT_MIN_CHANNEL_SIGMA);
            if zs[0] < min || zs[1] < min || (zs[0] + zs[1]) * std::f64::consts::FRAC_1_SQRT_2 < t {
                continue;
            }
            s.cands[0].push(d1);
            s.cands[1].push(d2);
            pairs.push((s.cands[0].len() - 1, s.cands[1].len() - 1, Some(k)));
        }
        s.jpeaks = peaks;
        Ok(())
    }

    /// Whether detection `d` of channel `c` is a side lobe of a brighter detection in `others` (the test
    /// of [`Self::drop_ghosts`] with `factor` × `ghost_margin`).
    fn is_ghost(&self, c: usize, d: &Candidate, others: &[Candidate], factor: f64) -> bool {
        Self::is_ghost_of(
            &self.ghost_envelope[c],
            self.params.ghost_margin * factor,
            d,
            others,
        )
    }

    /// Whether detection `d` is at most `m` × the side-lobe envelope `env` of a brighter one in `others`.
    fn is_ghost_of(env: &GhostEnvelope, m: f64, d: &Candidate, others: &[Candidate]) -> bool {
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

    /// Widths of both fits within `max_width_ratio` of the calibrated widths at the plane nearest `z`.
    fn shape_ok(&self, z_reported: f64, f1: &SpotFit, f2: &SpotFit) -> bool {
        let z = if self.params.z_relative_to_focus {
            z_reported + self.focus_z
        } else {
            z_reported
        };
        let zs = &self.profile.z_nm;
        let Some(k) =
            (0..zs.len()).min_by(|&a, &b| (zs[a] - z).abs().total_cmp(&(zs[b] - z).abs()))
        else {
            return true;
        };
        let r = self.params.max_width_ratio;
        let ok = |got: f64, want: f64| {
            !want.is_finite() || want <= 0.0 || (got / want <= r && want / got <= r)
        };
        let w1 = self.profile.widths_px[0][k];
        let w2 = self.profile.widths_px[1][k];
        ok(f1.sx, w1.0) && ok(f1.sy, w1.1) && ok(f2.sx, w2.0) && ok(f2.sy, w2.1)
    }

    /// Remove detections much dimmer than a brighter detection nearby (deconvolution artefacts).
    /// Noise σ (deconvolved frame units) at raw pixel `(row, col)` of channel `c`: the local raw variance —
    /// background, emitters' shot noise, read noise — through the Wiener filter, at least `frame_noise`.
    fn local_noise(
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
    fn drop_below_local_noise(&self, c: usize, raw: &Array2<f32>, v: &mut Vec<Candidate>) {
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

    fn drop_ghosts(&self, c: usize, v: &mut Vec<Candidate>) {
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

    /// Mutual-best pairs (indices) by distance from the disparity segment.
    fn pair(&self, a: &[Candidate], b: &[Candidate]) -> Vec<(usize, usize)> {
        let p = self.pixel_nm;
        let (u0, u1) = self.u;
        let (dlo, dhi) = (
            self.d_range.0.min(self.d_range.1) - self.params.pair_margin_nm,
            self.d_range.0.max(self.d_range.1) + self.params.pair_margin_nm,
        );
        let mut cand: Vec<(f64, usize, usize)> = Vec::new();
        for (i, ca) in a.iter().enumerate() {
            let m = self.map.apply(ca.x_px, ca.y_px);
            for (j, cb) in b.iter().enumerate() {
                let (dx, dy) = (cb.x_px - m.x, cb.y_px - m.y);
                let along = (dx * u0 + dy * u1) * p;
                if along < dlo || along > dhi {
                    continue;
                }
                let perp = (dx * u1 - dy * u0).abs();
                let ratio = (ca.sum.max(1e-3) / cb.sum.max(1e-3)) as f64;
                let rmax = self.params.pair_max_intensity_ratio;
                if perp <= self.params.pair_max_perp_px && ratio <= rmax && ratio >= 1.0 / rmax {
                    cand.push((perp, i, j));
                }
            }
        }
        cand.sort_by(|x, y| x.0.total_cmp(&y.0));
        let mut used_a = vec![false; a.len()];
        let mut used_b = vec![false; b.len()];
        let mut out = Vec::new();
        for (_, i, j) in cand {
            if !used_a[i] && !used_b[j] {
                used_a[i] = true;
                used_b[j] = true;
                out.push((i, j));
            }
        }
        out
    }

    /// Fit channel `c` around `pos` (px); Err(status) when the fit gives no position.
    fn fit(
        &self,
        c: usize,
        pos: (f64, f64),
        noise_sd: f64,
        s: &mut LocalizeScratch,
    ) -> Result<SpotFit, FitStatus> {
        let win = self.fit_window;
        let img = &s.decon[c];
        let (h, w) = img.dim();
        let half = (win / 2) as i64;
        let c0 = pos.0.floor() as i64 - half;
        let r0 = pos.1.floor() as i64 - half;
        if c0 < 0 || r0 < 0 || c0 + win as i64 > w as i64 || r0 + win as i64 > h as i64 {
            return Err(FitStatus::OutOfWindow);
        }
        s.window.clear();
        for r in 0..win {
            for cc in 0..win {
                s.window.push(img[(r0 as usize + r, c0 as usize + cc)]);
            }
        }
        let (mn, mx) = s
            .window
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        let wid = self.profile.widths_px[c]
            .get(self.profile.psf.deconvolution_plane[c])
            .copied()
            .filter(|w| w.0.is_finite() && w.1.is_finite())
            .unwrap_or((1.5, 1.5));
        let init = [
            pos.0 - c0 as f64,
            pos.1 - r0 as f64,
            wid.0,
            wid.1,
            (mx - mn) as f64,
            mn as f64,
        ];
        let r = s.fitters[c].fit(&s.window, win, win, Some(&init));
        match r.status {
            FitStatus::Converged | FitStatus::MaxIterations => {}
            st => return Err(st),
        }
        let p = r.params;
        if !(p[0].is_finite() && p[1].is_finite()) {
            return Err(FitStatus::InvalidInput);
        }
        // Noise of the deconvolved window: the frame's robust level, or (if larger) the local raw variance —
        // background, the emitter's own shot noise and read noise — carried through the Wiener filter.
        let (row, col) = (pos.1.floor() as i64, pos.0.floor() as i64);
        let noise_sd = self.local_noise(&s.chan[c], row, col, noise_sd, &self.noise_kernel[c]);
        let (ex, ey) = self
            .colored_noise_errors(c, &p, win, noise_sd, &mut s.jac)
            .unwrap_or((r.std_errors[0], r.std_errors[1]));
        Ok(SpotFit {
            x: p[0] + c0 as f64,
            y: p[1] + r0 as f64,
            sx: p[2].abs(),
            sy: p[3].abs(),
            amp: p[4],
            bg: p[5],
            ex,
            ey,
            chi2: r.chi2,
            status: r.status,
        })
    }

    /// Position errors (px) of an unweighted least-squares fit on a deconvolved frame whose noise has standard
    /// deviation `noise_sd` and the Wiener filter's correlation: `Cov = A⁻¹ (Jᵀ R J) A⁻¹` with `A = JᵀJ`,
    /// `R = σ²ρ` (sandwich with the coloured noise). `None` if the normal matrix is singular.
    fn colored_noise_errors(
        &self,
        c: usize,
        p: &[f64; 6],
        win: usize,
        noise_sd: f64,
        jac: &mut Vec<[f64; 6]>,
    ) -> Option<(f64, f64)> {
        if !(noise_sd.is_finite() && noise_sd > 0.0) {
            return None;
        }
        let (sn, cs) = self.profile.fit_theta_rad[c].sin_cos();
        let n = win * win;
        jac.resize(n, [0.0; 6]);
        for r in 0..win {
            for q in 0..win {
                let (dx, dy) = (q as f64 + 0.5 - p[0], r as f64 + 0.5 - p[1]);
                let u = cs * dx + sn * dy;
                let v = -sn * dx + cs * dy;
                let (sx2, sy2) = (p[2] * p[2], p[3] * p[3]);
                let e = (-0.5 * (u * u / sx2 + v * v / sy2)).exp();
                let ae = p[4] * e;
                jac[r * win + q] = [
                    ae * (u * cs / sx2 - v * sn / sy2),
                    ae * (u * sn / sx2 + v * cs / sy2),
                    ae * u * u / (sx2 * p[2]),
                    ae * v * v / (sy2 * p[3]),
                    e,
                    1.0,
                ];
            }
        }
        let mut a = nalgebra::Matrix6::<f64>::zeros();
        for ji in jac.iter() {
            for m in 0..6 {
                for l in 0..6 {
                    a[(m, l)] += ji[m] * ji[l];
                }
            }
        }
        let ai = a.try_inverse()?;
        // Only the x and y variances are needed: (A⁻¹BA⁻¹)₀₀ = t₀ᵀ R t₀ with t₀ = J·(A⁻¹)₍:,₀₎ (and t₁
        // for y), B = JᵀRJ. Store t₀, t₁ in the first two Jacobian columns (row i of J is not needed
        // again once its t entries are computed).
        for ji in jac.iter_mut() {
            let (mut t0, mut t1) = (0.0, 0.0);
            for m in 0..6 {
                t0 += ji[m] * ai[(m, 0)];
                t1 += ji[m] * ai[(m, 1)];
            }
            ji[0] = t0;
            ji[1] = t1;
        }
        // tᵀRt with R[i, j] = ρ(Δrow, Δcol) (2win−1)² table: for pixel i and row rr of j, the ρ
        // entries of that row are contiguous, starting at column offset win − 1 − qᵢ.
        let rho = &self.noise_corr[c];
        let side = 2 * win - 1;
        let (mut vx, mut vy) = (0.0, 0.0);
        for i in 0..n {
            let (ri, qi) = (i / win, i % win);
            let (mut ux, mut uy) = (0.0, 0.0);
            for rr in 0..win {
                let base = (rr + win - 1 - ri) * side + (win - 1 - qi);
                let rho_row = &rho[base..base + win];
                let jrow = &jac[rr * win..(rr + 1) * win];
                for (w, jj) in rho_row.iter().zip(jrow) {
                    ux += w * jj[0];
                    uy += w * jj[1];
                }
            }
            vx += jac[i][0] * ux;
            vy += jac[i][1] * uy;
        }
        let var = noise_sd * noise_sd;
        let (vx, vy) = (vx * var, vy * var);
        (vx > 0.0 && vy > 0.0).then(|| (vx.sqrt(), vy.sqrt()))
    }

    /// Disparity (nm), z lookup and the two channels' corrected reference positions (px) for measured positions.
    fn chain(
        &self,
        p1: (f64, f64),
        p2: (f64, f64),
    ) -> (f64, ZLookup, (f64, f64), (f64, f64), bool) {
        let pix = self.pixel_nm;
        let m = self.map.apply(p1.0, p1.1);
        let d = ((p2.0 - m.x) * self.u.0 + (p2.1 - m.y) * self.u.1) * pix;
        let zl = self
            .profile
            .sections
            .z_of(&self.profile.z_table, p1.0 * pix, p1.1 * pix, d);
        let z = zl.z_nm;
        let l1 = &self.profile.lateral[0];
        let l2 = &self.profile.lateral[1];
        let s1 = l1.shift_px(z);
        let a = (p1.0 - s1.0, p1.1 - s1.1);
        // Channel 2 → its position at the focus plane → channel 1 at the focus plane → turning point.
        let zf = self.profile.z_nm[self.profile.maps.focus_plane];
        let s2 = l2.shift_px(z);
        let s2f = l2.shift_px(zf);
        let q = (p2.0 - s2.0 + s2f.0, p2.1 - s2.1 + s2f.1);
        let back = self
            .map
            .inverse_apply(q.0, q.1)
            .map(|mp| (mp.x, mp.y))
            .unwrap_or_else(|| self.map_inv_affine.apply(q.0, q.1));
        let s1f = l1.shift_px(zf);
        let b = (back.0 - s1f.0, back.1 - s1f.1);
        (d, zl, a, b, m.inside)
    }

    /// Build the localisation row with propagated uncertainties.
    fn assemble(&self, frame: u32, f1: &SpotFit, f2: &SpotFit, bkgstd: f64) -> Localization {
        let pix = self.pixel_nm;
        let (d, zl, a, b, inside) = self.chain((f1.x, f1.y), (f2.x, f2.y));
        // Input errors (px): least-squares errors under the deconvolved frames' coloured noise.
        let sig = [f1.ex, f1.ey, f2.ex, f2.ey];
        let sig: Vec<f64> = sig
            .iter()
            .map(|v| if v.is_finite() && *v > 0.0 { *v } else { 0.05 })
            .collect();
        // Numerical Jacobian of (z, ax, ay, bx, by) with respect to (p1x, p1y, p2x, p2y).
        let base = [f1.x, f1.y, f2.x, f2.y];
        let mut jac = [[0.0f64; 4]; 5];
        for i in 0..4 {
            let h = (0.05 * sig[i]).max(1e-4);
            let mut pp = base;
            let mut pm = base;
            pp[i] += h;
            pm[i] -= h;
            let (_, zp, ap, bp, _) = self.chain((pp[0], pp[1]), (pp[2], pp[3]));
            let (_, zm, am, bm, _) = self.chain((pm[0], pm[1]), (pm[2], pm[3]));
            let vp = [zp.z_nm, ap.0, ap.1, bp.0, bp.1];
            let vm = [zm.z_nm, am.0, am.1, bm.0, bm.1];
            for o in 0..5 {
                jac[o][i] = (vp[o] - vm[o]) / (2.0 * h);
            }
        }
        // Covariance of the outputs (inputs independent).
        let cov = |o1: usize, o2: usize| -> f64 {
            (0..4)
                .map(|i| jac[o1][i] * jac[o2][i] * sig[i] * sig[i])
                .sum()
        };
        let combine = |ia: usize, ib: usize, va: f64, vb: f64| -> (f64, f64) {
            let (vaa, vbb, vab) = (cov(ia, ia), cov(ib, ib), cov(ia, ib));
            let w = match self.params.lateral {
                LateralMode::Reference => 1.0,
                LateralMode::Average => 0.5,
                LateralMode::Weighted => {
                    let den = vaa + vbb - 2.0 * vab;
                    if den > 0.0 {
                        ((vbb - vab) / den).clamp(0.0, 1.0)
                    } else {
                        0.5
                    }
                }
            };
            let var = w * w * vaa + (1.0 - w) * (1.0 - w) * vbb + 2.0 * w * (1.0 - w) * vab;
            (w * va + (1.0 - w) * vb, var.max(0.0).sqrt())
        };
        let (x_px, sx_px) = combine(1, 3, a.0, b.0);
        let (y_px, sy_px) = combine(2, 4, a.1, b.1);
        let sz = cov(0, 0).max(0.0).sqrt();
        let z = if self.params.z_relative_to_focus {
            zl.z_nm - self.focus_z
        } else {
            zl.z_nm
        };
        let nsr = self.profile.psf.nsr;
        let status = if zl.clamped {
            5
        } else if !inside {
            6
        } else {
            f1.status.code().max(f2.status.code())
        };
        let (ux, uy) = (sx_px * pix, sy_px * pix);
        let off = self
            .profile
            .summary
            .model_lateral_offset_nm
            .unwrap_or([0.0; 2]);
        Localization {
            frame,
            x_nm: x_px * pix - off[0],
            y_nm: y_px * pix - off[1],
            z_nm: z,
            sigma1_nm: f1.sx * pix,
            sigma2_nm: f1.sy * pix,
            intensity: f1.flux(nsr) / self.intensity_scale.at(0, zl.z_nm)
                + f2.flux(nsr) / self.intensity_scale.at(1, zl.z_nm),
            offset: 0.5 * (f1.bg + f2.bg),
            bkgstd,
            chi2: f1.chi2 + f2.chi2,
            uncertainty_xy_nm: (0.5 * (ux * ux + uy * uy)).sqrt(),
            uncertainty_z_nm: sz,
            uncertainty_x_nm: ux,
            uncertainty_y_nm: uy,
            disparity_nm: d,
            status,
        }
    }
}

/// Depths at which [`intensity_scale`] measures the Gaussian method's photometry.
pub const INTENSITY_SCALE_DEPTHS: usize = 16;

/// The Gaussian method's flux per photon of each channel's calibrated PSF versus depth (stored in the
/// profile's summary by `ckm calibrate`; see `Localizer::measure_intensity_scale`).
///
/// # Errors
/// Localiser construction failures; no PSF plane in the disparity table's range could be fitted.
pub fn intensity_scale(profile: &Profile) -> Result<crate::profile::IntensityScale, LocalizeError> {
    let mut plain = profile.clone();
    plain.summary.intensity_scale = Some(crate::profile::IntensityScale::identity());
    Localizer::new(&plain, &LocalizeParams::default())?.measure_intensity_scale()
}

/// Predicted offset (x, y; nm) between the pipeline's lateral position and the true position of an emitter:
/// the setup's PSF model is rendered noise-free at the first channel's turning point at a grid of sub-pixel
/// positions over the first channel, deconvolved and fitted exactly as in [`Localizer::frame`]; the mean
/// difference is the offset (the lateral tables are zero at the turning point by construction).
///
/// # Errors
/// PSF planning or fit failures (no position could be fitted).
pub fn model_lateral_offset_nm(profile: &Profile) -> Result<[f64; 2], LocalizeError> {
    use crate::instrument::simulate::{BiplaneRenderer, ChannelTransform, Emitter};
    let mut plain = profile.clone();
    plain.summary.model_lateral_offset_nm = None;
    let loc = Localizer::new(&plain, &LocalizeParams::default())?;
    let pix = loc.pixel_nm;
    let (fw, fh) = loc.frame_size();
    let r1 = loc.rects[0];
    let z = profile.summary.channel_focus_nm[0];
    let z = if z.is_finite() {
        z
    } else {
        profile.z_nm[profile.maps.focus_plane]
    };
    let (wn, hn) = (r1.width as f64 * pix, r1.height as f64 * pix);
    let sim = |e: String| LocalizeError::Profile(format!("PSF model: {e}"));
    let renderer = BiplaneRenderer::new(
        &profile.setup,
        fw,
        fh,
        z - 1.0,
        z + 1.0,
        ChannelTransform::identity(wn, hn, pix),
    )
    .map_err(|e| sim(e.to_string()))?;
    let mut rs = renderer.scratch();
    let mut s = loc.scratch()?;
    let mut frame = Array2::<f64>::zeros((fh, fw));
    let margin = (loc.fit_window as f64).max(0.2 * r1.width.min(r1.height) as f64);
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for gy in 0..3 {
        for gx in 0..3 {
            // Positions spread over the field with sub-pixel phases 0, 1/3, 2/3.
            let px = margin + (r1.width as f64 - 2.0 * margin) * gx as f64 / 2.0 + gx as f64 / 3.0;
            let py = margin + (r1.height as f64 - 2.0 * margin) * gy as f64 / 2.0 + gy as f64 / 3.0;
            let e = Emitter {
                x_nm: px * pix,
                y_nm: py * pix,
                z_nm: z,
                photons: 1e6,
            };
            renderer
                .render_frame(&[e], 0.0, &mut rs, &mut frame)
                .map_err(|e| sim(e.to_string()))?;
            for i in 0..r1.height {
                for j in 0..r1.width {
                    s.chan[0][(i, j)] = frame[(r1.y + i, r1.x + j)] as f32;
                }
            }
            s.wiener[0]
                .apply_into(s.chan[0].view(), s.decon[0].view_mut())
                .map_err(|e| LocalizeError::Profile(format!("deconvolution: {e}")))?;
            // Start the fit at the deconvolved peak near the expected position (the cubic PSF's peak).
            let (mut best, mut at) = (f32::NEG_INFINITY, (px, py));
            let rad = 6i64;
            for dr in -rad..=rad {
                for dc in -rad..=rad {
                    let (r, c) = (py.floor() as i64 + dr, px.floor() as i64 + dc);
                    if r >= 0 && c >= 0 && (r as usize) < r1.height && (c as usize) < r1.width {
                        let v = s.decon[0][(r as usize, c as usize)];
                        if v > best {
                            best = v;
                            at = (c as f64 + 0.5, r as f64 + 0.5);
                        }
                    }
                }
            }
            if let Ok(f) = loc.fit(0, at, 1.0, &mut s) {
                let sh = profile.lateral[0].shift_px(z);
                sx += (f.x - sh.0 - px) * pix;
                sy += (f.y - sh.1 - py) * pix;
                n += 1;
            }
        }
    }
    if n == 0 {
        return Err(LocalizeError::Profile(
            "the PSF model could not be localised".into(),
        ));
    }
    Ok([sx / n as f64, sy / n as f64])
}

/// Normalised autocorrelation (ρ(0) = 1) of the Wiener filter `G = H*/(|H|² + nsr)` for a PSF, on a
/// `(2w−1) × (2w−1)` grid of lags (row-major, zero lag in the middle): the correlation of white noise after
/// deconvolution.
fn wiener_noise_correlation(psf: &Array2<f32>, nsr: f64, w: usize) -> Vec<f64> {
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

/// Totals of a run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RunStats {
    /// Summed counts.
    pub totals: FrameStats,
    /// Unpaired detections per frame (0-based frame, [channel 1, channel 2]).
    pub unpaired_per_frame: Vec<[usize; 2]>,
    /// Wall time (s).
    pub seconds: f64,
}

/// Frames in [`run`]'s pipeline at most, per worker: read and queued, being localised, or localised and
/// waiting for an earlier frame to reach the sink. Bounds the memory (frame buffers and results) whatever
/// the length of the movie; 8 per worker keeps every worker busy across frames of uneven cost.
pub const PIPELINE_FRAMES_PER_WORKER: usize = 8;

/// A frame a worker localised ([`WorkerReport::Frame`]).
struct FrameDone {
    /// Position in reading order, and frame index in the source (0-based).
    seq: usize,
    id: usize,
    result: Result<FrameResult, LocalizeError>,
    /// The frame's buffer, returned for reuse.
    buf: Array2<f32>,
}

/// A worker's report to [`run`]'s coordinator.
enum WorkerReport {
    /// A localised frame (boxed: the variants differ much in size).
    Frame(Box<FrameDone>),
    /// The worker could not plan its buffers and stopped.
    Failed(LocalizeError),
    /// Localising a frame panicked (a bug): the payload, re-raised on the calling thread.
    Panicked(Box<dyn std::any::Any + Send>),
}

/// Localise frames from a source in order, streaming: the calling thread reads frames and hands them to
/// one worker thread per thread of the rayon pool (`--threads`), each with its own scratch; results reach
/// `sink` in frame order. There is no barrier between frames (a worker takes the next frame as soon as it
/// is done; reading and the sink overlap the localisation), and at most [`PIPELINE_FRAMES_PER_WORKER`]
/// frames per worker are in flight, so memory is bounded whatever the movie's length. `range` = (first,
/// end) 0-based, end exclusive. `progress(frames_done)` after each frame reaches the sink; `cancel()` is
/// polled before each frame is read. After a read error the frames read before it still reach the sink,
/// then the error is returned.
///
/// # Errors
/// Read errors, frame-size mismatch, sink errors, cancellation.
pub fn run(
    loc: &Localizer,
    source: &mut dyn FrameSource,
    range: Option<(usize, usize)>,
    sink: &mut dyn FnMut(u32, FrameResult) -> Result<(), LocalizeError>,
    progress: &dyn Fn(usize),
    cancel: &dyn Fn() -> bool,
) -> Result<RunStats, LocalizeError> {
    use std::sync::mpsc;
    let t0 = std::time::Instant::now();
    let (fw, fh) = loc.frame_size();
    if source.width() != fw || source.height() != fh {
        return Err(LocalizeError::Input(format!(
            "frames are {}×{} px but the calibration is for {fw}×{fh} px",
            source.width(),
            source.height()
        )));
    }
    let (first, end) = range.unwrap_or((0, usize::MAX));
    let threads = rayon::current_num_threads().max(1);
    let window = PIPELINE_FRAMES_PER_WORKER * threads;
    std::thread::scope(|sc| {
        // Never full: at most `window` frames are in the pipeline, so `send` does not block.
        let (work_tx, work_rx) = mpsc::sync_channel::<(usize, usize, Array2<f32>)>(window);
        let work_rx = std::sync::Arc::new(std::sync::Mutex::new(work_rx));
        let (done_tx, done_rx) = mpsc::channel::<WorkerReport>();
        for _ in 0..threads {
            let (work_rx, done_tx) = (work_rx.clone(), done_tx.clone());
            sc.spawn(move || {
                // Planned here, so that the workers plan their Wiener filters in parallel.
                let mut s = match loc.scratch() {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = done_tx.send(WorkerReport::Failed(e));
                        return;
                    }
                };
                loop {
                    // The lock is held only while waiting for the next frame.
                    let job = match work_rx.lock() {
                        Ok(rx) => rx.recv(),
                        Err(_) => return,
                    };
                    // Disconnected: the coordinator is done (finished, failed or cancelled).
                    let Ok((seq, id, buf)) = job else { return };
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        loc.frame(id as u32, buf.view(), &mut s)
                    }));
                    let report = match r {
                        Ok(result) => WorkerReport::Frame(Box::new(FrameDone {
                            seq,
                            id,
                            result,
                            buf,
                        })),
                        Err(p) => WorkerReport::Panicked(p),
                    };
                    let stop = matches!(report, WorkerReport::Panicked(_));
                    if done_tx.send(report).is_err() || stop {
                        return;
                    }
                }
            });
        }
        drop(done_tx);
        let mut stats = RunStats::default();
        // Free frame buffers (returned by the workers), and results waiting for an earlier frame.
        let mut free: Vec<Array2<f32>> = Vec::with_capacity(window);
        let mut pending: std::collections::BTreeMap<
            usize,
            (usize, Result<FrameResult, LocalizeError>),
        > = std::collections::BTreeMap::new();
        let (mut index, mut sent, mut sunk) = (0usize, 0usize, 0usize);
        let mut read_err = None;
        let mut more = true;
        loop {
            while more && index < end && sent - sunk < window {
                if cancel() {
                    return Err(LocalizeError::Cancelled);
                }
                let mut buf = free.pop().unwrap_or_else(|| Array2::zeros((fh, fw)));
                match source.next_frame_into(&mut buf) {
                    Ok(true) => {}
                    Ok(false) => more = false,
                    Err(e) => {
                        read_err = Some(LocalizeError::Read(e.to_string()));
                        more = false;
                    }
                }
                if !more {
                    free.push(buf);
                    break;
                }
                if index >= first {
                    if work_tx.send((sent, index, buf)).is_err() {
                        return Err(LocalizeError::Input("localisation workers stopped".into()));
                    }
                    sent += 1;
                } else {
                    free.push(buf);
                }
                index += 1;
            }
            if sent == sunk {
                break;
            }
            match done_rx.recv() {
                Ok(WorkerReport::Frame(d)) => {
                    let d = *d;
                    free.push(d.buf);
                    pending.insert(d.seq, (d.id, d.result));
                }
                Ok(WorkerReport::Failed(e)) => return Err(e),
                Ok(WorkerReport::Panicked(p)) => std::panic::resume_unwind(p),
                Err(_) => return Err(LocalizeError::Input("localisation workers stopped".into())),
            }
            while let Some((id, r)) = pending.remove(&sunk) {
                let r = r?;
                stats.totals.add(&r.stats);
                stats.unpaired_per_frame.push(r.stats.unpaired);
                sink(id as u32, r)?;
                sunk += 1;
                progress(sunk);
            }
        }
        if let Some(e) = read_err {
            return Err(e);
        }
        if sunk == 0 {
            return Err(LocalizeError::Input(
                "no frames to localise (empty stack or range)".into(),
            ));
        }
        stats.seconds = t0.elapsed().as_secs_f64();
        Ok(stats)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The metadata's status list is the table's status enum: the codes the pipeline emits, with the
    /// descriptions readers see, and the fitter's codes are the table's.
    #[test]
    fn status_codes_are_the_row_status_enum() {
        use crate::io::table::RowStatus;
        assert_eq!(
            status_codes_json(),
            serde_json::json!({
                "0": "converged",
                "1": "a fit hit the iteration limit",
                "5": "z clamped to the calibrated range",
                "6": "outside the channel map triangulation (affine used)",
                "7": "spline-MLE goodness-of-fit flag (deviance or PSF scale)",
                "8": "spline-MLE failed (Gaussian estimate kept)",
            })
        );
        for f in [
            FitStatus::Converged,
            FitStatus::MaxIterations,
            FitStatus::Singular,
            FitStatus::OutOfWindow,
            FitStatus::InvalidInput,
        ] {
            let row = RowStatus::from_code(f.code()).expect("a row status per fit status");
            assert_eq!(row.code(), f.code());
        }
        assert_eq!(RowStatus::from_code(9), None);
        for (i, s) in RowStatus::ALL.iter().enumerate() {
            assert_eq!(usize::from(s.code()), i);
        }
    }

    /// The noise kernel's local mean is a weighted mean with weights summing to 1: a constant image gives the
    /// constant everywhere (corners included, where taps fall outside and the weights are renormalised),
    /// negative values count as 0, and an impulse is spread with total weight 1 over the positions that see it.
    #[test]
    fn noise_kernel_local_mean_is_a_normalised_weighted_mean() {
        let psf = Array2::from_shape_fn((15, 15), |(r, c)| {
            let (dy, dx) = (r as f64 - 7.0, c as f64 - 7.0);
            (-(dx * dx + 0.5 * dy * dy) / 8.0).exp() as f32
        });
        let k = NoiseKernel::new(&psf, (7.5, 7.5), 1e-2).expect("kernel");
        assert!(k.gain > 0.0 && k.rows.len() > 1);
        let total: f64 = k.weights.iter().sum();
        assert!((total - 1.0).abs() < 1e-12, "{total}");
        let (h, w) = (60usize, 70usize);
        let flat = Array2::from_elem((h, w), 7.25f32);
        for (r, c) in [(30, 35), (0, 0), (59, 69), (2, 68), (45, 1)] {
            let m = k.local_mean(&flat, r, c);
            assert!((m - 7.25).abs() < 1e-9, "({r}, {c}): {m}");
        }
        let neg = Array2::from_elem((h, w), -3.0f32);
        assert_eq!(k.local_mean(&neg, 30, 35), 0.0);
        let mut imp = Array2::<f32>::zeros((h, w));
        imp[(30, 35)] = 1.0;
        let spread: f64 = (0..h as i64)
            .flat_map(|r| (0..w as i64).map(move |c| (r, c)))
            .map(|(r, c)| k.local_mean(&imp, r, c))
            .sum();
        assert!((spread - 1.0).abs() < 1e-9, "{spread}");
        // Against the plain definition (every tap with a 2-D bounds test) on a random image, at positions
        // whose taps leave the image on each side.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let img = Array2::from_shape_fn((h, w), |_| rng.gen_range(-2.0f32..10.0));
        let taps: Vec<(i64, i64, f64)> = k
            .rows
            .iter()
            .flat_map(|&(dr, dc0, start, len)| {
                (0..len).map(move |j| (dr, dc0 + j as i64, start + j))
            })
            .map(|(dr, dc, i)| (dr, dc, k.weights[i]))
            .collect();
        for (r, c) in [
            (30, 35),
            (0, 0),
            (59, 69),
            (3, 66),
            (57, 2),
            (30, 0),
            (0, 35),
        ] {
            let (mut s, mut ws) = (0.0, 0.0);
            for &(dr, dc, wt) in &taps {
                let (rr, cc) = (r + dr, c + dc);
                if rr >= 0 && cc >= 0 && rr < h as i64 && cc < w as i64 {
                    s += wt * f64::from(img[(rr as usize, cc as usize)].max(0.0));
                    ws += wt;
                }
            }
            let m = k.local_mean(&img, r, c);
            assert!(
                (m - s / ws).abs() < 1e-9 * (s / ws),
                "({r}, {c}): {m} vs {}",
                s / ws
            );
        }
    }

    /// The spline-MLE options are checked with the other options (a clear input error, before any
    /// calibration is loaded); the Gaussian method ignores them.
    #[test]
    fn spline_mle_options_are_validated_with_the_params() {
        let mut p = LocalizeParams::for_method(LocalizeMethod::SplineMle);
        assert!(p.validate().is_ok());
        p.mle.min_llr = -1.0;
        let e = p.validate().unwrap_err();
        assert!(
            matches!(&e, LocalizeError::Input(m) if m.contains("min_llr")),
            "{e}"
        );
        p.mle.min_llr = 36.0;
        p.mle.shape_gof_z = f64::NAN;
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("shape_gof_z"));
        let g = LocalizeParams {
            mle: p.mle,
            ..LocalizeParams::default()
        };
        assert!(g.validate().is_ok());
    }

    #[test]
    fn model_check_is_the_significance_of_the_mean_gof_z() {
        // Two frames' sums combine; z-scores 0, 1, 2, 3, 4 → mean 2, sd √2.5, t = 2 / (√2.5 / √5) = 2√2.
        let mut a = FrameStats::default();
        let mut b = FrameStats::default();
        for (s, v) in [(&mut a, [0.0, 1.0]), (&mut b, [2.0, 3.0])] {
            for z in v {
                s.gof_n += 1;
                s.gof_sum += z;
                s.gof_sum_sq += z * z;
            }
        }
        assert!(a.model_check().is_none(), "fewer than 3 rows");
        a.add(&b);
        a.gof_n += 1;
        a.gof_sum += 4.0;
        a.gof_sum_sq += 16.0;
        let m = a.model_check().expect("5 rows");
        assert_eq!(m.localizations, 5);
        assert!((m.mean_gof_z - 2.0).abs() < 1e-12);
        assert!((m.sd_gof_z - 2.5f64.sqrt()).abs() < 1e-12);
        assert!((m.t - 2.0 * 2.0f64.sqrt()).abs() < 1e-12);
        // 1000 rows with mean 0.3 and unit spread: t = 0.3·√1000.
        let n = 1000usize;
        let s = FrameStats {
            gof_n: n,
            gof_sum: 0.3 * n as f64,
            gof_sum_sq: (0.3 * 0.3 * n as f64) + (n as f64 - 1.0),
            ..FrameStats::default()
        };
        let m = s.model_check().expect("rows");
        assert!((m.sd_gof_z - 1.0).abs() < 1e-9 && (m.t - 0.3 * (n as f64).sqrt()).abs() < 1e-6);
    }
}
