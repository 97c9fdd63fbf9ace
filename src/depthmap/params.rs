//! The parameters of a depth map and their validation: the sweep range and step, the aggregation σ, the NSR
//! choice, the intensity composition, the sub-step fit, the second pass and the smoothing.

use serde::{Deserialize, Serialize};

use crate::depthmap::calibration::DepthCalibration;
use crate::depthmap::{param, DepthError};

/// Default half-width (nm) of the sub-step parabola fit around the cost minimum (module docs): three steps of
/// the usual 300 nm calibration spacing, which integrates the skewed bottom of the cost valley.
pub const FIT_HALF_WIDTH_NM: f64 = 900.0;
/// Default σ (px) of the prior-aligned aggregation pass (module docs): between the σ with the lowest error
/// at high and at low SNR on the simulated scenes.
pub const ALIGNED_SIGMA_PX: f64 = 10.0;
/// Largest number of sweep depths.
pub const MAX_DEPTHS: usize = 4096;

/// How the Wiener noise-to-signal ratio of each depth's filter is chosen. The default of [`DepthParams`] is
/// `Auto` (module docs): on the simulated scenes of `tests/depthmap.rs` it gives lower depth errors than
/// any one constant at both 60 and 30 dB.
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

/// Parameters of [`depth_map`](crate::depthmap::depth_map).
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
    /// off by default: it does not lower the errors on the simulated scenes).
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

/// Validate the sweep parameters of [`depth_map`](crate::depthmap::depth_map) against `cal` and list the sweep depths (nm); the checks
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
