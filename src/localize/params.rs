//! The options of localisation ([`LocalizeParams`]): method, detection, pairing, joint and residual
//! detection, the spline MLE's options; their defaults per method and their validation.

use serde::Serialize;

use super::LocalizeError;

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
    /// the raw frames ([`crate::localize::fit::spline_mle`]).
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
    pub mle: crate::localize::fit::spline_mle::MleOptions,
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
/// extra noise candidates.
pub const SPLINE_MLE_JOINT_THRESHOLD_SIGMA: f64 = 5.5;

impl Default for LocalizeParams {
    fn default() -> Self {
        Self {
            method: LocalizeMethod::Gaussian,
            mle: crate::localize::fit::spline_mle::MleOptions::default(),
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
