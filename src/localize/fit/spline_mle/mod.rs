//! The joint spline MLE: biplane maximum-likelihood localisation with the calibrated spline PSFs on the raw photoelectron
//! frames (no deconvolution) — the thesis' future work (§5), in the style of SMAP / Gpufit.
//!
//! # Model
//! Parameters `θ = [x, y, z, N, b₁, b₂]`: the reference position (px, channel-1 region, cubic translation
//! removed as `docs/conventions.md` defines the reported x, y), depth (nm, calibration axial coordinates), photons in
//! both channels' PSF windows (e⁻) and each channel's background (e⁻/px). Channel `c` sees the emitter at the
//! image centre `p_c(x, y, z)` given by a [`ChannelGeometry`]; for a calibration profile
//! ([`ProfileGeometry`]) `p₁ = r + s₁(z)` and `p₂ = F(r + s₁(z_f)) + s₂(z) − s₂(z_f)` with `r = (x, y) + o`,
//! `o` the profile's predicted centring offset (`model_lateral_offset_nm`: the PSF stacks are registered on the
//! beads' Gaussian-fit positions, which sit `o` from the true ones), `s_c` the lateral tables, `F` the
//! piecewise-affine channel map at the focus plane `z_f` (its local Jacobian gives ∂p₂/∂(x, y)). Pixel `i` of channel `c` has expectation
//! `μᵢ = N·f_c·P_c(pixelᵢ − p_c, z) + b_c` with `P_c` the channel's [`crate::profile::spline::SplinePsf`],
//! `f₁ = f`, `f₂ = 1 − f` the calibrated photon split.
//!
//! # Likelihood
//! Poisson, with the sCMOS read-noise approximation of Huang et al. (2013): pixel variance `vᵢ` (e⁻²,
//! `var/gain²`) is added to data and model, `d'ᵢ = max(dᵢ + vᵢ, 0)`, `μ'ᵢ = μᵢ + vᵢ`, and
//! `−ln L = Σ μ'ᵢ − d'ᵢ ln μ'ᵢ + ln Γ(d'ᵢ + 1)`. With EM gain the counts are divided by the excess-noise
//! factor `F²` (Poisson in `d'/F²`), which scales the log-likelihood and the Fisher information by `1/F²`.
//! The fit minimises the half deviance `Σ μ' − d' + d' ln(d'/μ')` (`−ln L` minus a constant of the data),
//! whose per-pixel terms are small enough for single precision (8 lanes) with `f64` sums.
//!
//! # Fit
//! Levenberg–Marquardt with the Fisher information as the Hessian (Fisher scoring, as Gpufit's MLE):
//! `g = Σ (1 − d'/μ') ∂μ`, `H = Σ ∂μ ∂μᵀ/μ'`, step `(H + λ·diag H) δ = −g`, `λ ÷ 10` on an accepted step and
//! `× 10` on a rejected one; steps are limited to 1 px laterally and 250 nm in z; z is clamped to the spline's
//! range, `N ≥ 1`, `b ≥ 1e-6`. Converged when the Newton decrement `gᵀH⁻¹g/2` (the decrease of `−ln L` a
//! full Newton step predicts; half the squared Fisher-metric distance to the optimum) or the decrease of an
//! accepted step falls below `tolerance` (absolute, log-likelihood units): the default 1e-3 leaves every
//! parameter within `√(2·1e-3)` ≈ 0.045 of its CRLB from the optimum, and saves the evaluation of steps that
//! could only move it by less. Between that and `final_step` (default 0.3, ≈ 0.77 CRLB) the fit ends with
//! the full Newton step without evaluating it (Fisher scoring contracts the remaining distance several-fold
//! per step; ≈ 0.03 CRLB rms is left from the fully converged fit), which saves about half of the model
//! evaluations after the start's. The reported
//! uncertainties are the CRLB `√diag(H⁻¹)` at the last evaluated point (the fitted parameters, or within that
//! last step of them). Photons and backgrounds are first solved linearly at the starting position; if the fit
//! from the caller's start does not converge, a coarse search over z (channel-1 image fixed) restarts it.
//!
//! # Goodness of fit
//! The deviance `D = 2 Σ [μ' − d' + d' ln(d'/μ')]` is compared with its expectation under the fitted model
//! (`Σ E[Dᵢ] − 6`, per-pixel Poisson expectations and variances from a table):
//! `gof_z = (D − E[D]) / √Var[D]`; overlapping emitters or a wrong PSF push it up.
//!
//! The deviance spreads a model error over all the window's pixels (thousands of degrees of freedom); an
//! error the fit can partly absorb is invisible to it. A cubic mask 3 % stronger than calibrated is such a
//! case: its translation law is absorbed by z and x, y, and what remains is a spot ≈ 1–3 % wider than the
//! model. The **PSF-scale score** `shape_z` tests that one direction: the efficient score (Rao) test of a
//! dilation `s` of both channels' PSFs about their image centres, `μ_s(X) = N f P(p + (X − p)/s) + b`,
//! with the fitted parameters projected out through the Fisher matrix (`JointFitter::shape_score`). It is
//! ≈ N(0, 1) for a right model (sd ≈ 1.03), positive when the spots are wider than the model.
//! A fit is flagged (`gof_flag`, the table's `RowStatus::ModelFlag`) when `gof_z > gof_max_z` or `|shape_z| > shape_max_z`;
//! the dataset-level model check ([`crate::localize::ModelCheck`]) also reports the mean `shape_z`, which
//! detects a 3 % α error at 4,000 photons where the mean deviance does not move.
//!
//! # Where things are
//! `geometry` (channel images of an emitter), `model` (the planned fitter, fit pixels, objective, gradient,
//! Fisher matrix), `masks` (the informative pixels), `sums` (the vectorised per-pixel sums), `iterate` (the
//! Levenberg–Marquardt iteration and the z search), `gof` (CRLB, significance, deviance and PSF-scale tests),
//! `frame` and `canvas` (a frame's fits with their neighbours known, emitters added by residual detection),
//! `method` (the pipeline's spline-MLE method: which fits become rows).

// Per-channel arrays ([0] = reference channel, [1] = second) are indexed together.
#![allow(clippy::needless_range_loop)]

mod canvas;
mod frame;
mod geometry;
mod gof;
mod iterate;
mod masks;
mod method;
mod model;
mod sums;
#[cfg(test)]
mod tests;

pub use frame::Start;
pub use geometry::{Centre, ChannelGeometry, ProfileGeometry};
pub use method::SplineMle;
pub use model::JointFitter;

use serde::{Deserialize, Serialize};

use super::FitStatus;
use crate::profile::spline::{PsfWindow, Run, SplineScratch};
use canvas::{CanvasReads, FitImage};

/// Number of fitted parameters (`[x, y, z, N, b₁, b₂]`).
pub const N_PARAMS: usize = 6;

/// Errors of the joint MLE set-up (bad spots are a per-fit [`FitStatus`], not errors).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MleError {
    /// An option is out of range.
    #[error("spline MLE: {0}")]
    Options(String),
    /// The calibration cannot be used.
    #[error("spline MLE calibration: {0}")]
    Profile(String),
}

/// Options of the joint fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MleOptions {
    /// Side of the square fit window in each channel (px, odd); default 95 (the cubic PSF is broad: 17 px hold
    /// only 27–55 % of its energy, 31 px lose ≈ 2× in precision against 61 px;
    /// [`JointFitter::for_profile`] caps it at the spline's sample window, e.g. 61 px for the default 63 px
    /// one, and at the channel regions). With `mask_pixels` the cost depends on that, not on the window.
    pub window_px: usize,
    /// Iteration limit (accepted + rejected steps); default 40.
    pub max_iterations: u32,
    /// Convergence: the Newton decrement `gᵀH⁻¹g/2` or an accepted step's decrease of `−ln L` below this
    /// (log-likelihood units); default 1e-3 (parameters within ≈ 0.045 CRLB of the optimum).
    pub tolerance: f64,
    /// Final Newton step: at an accepted point whose Newton decrement `gᵀH⁻¹g/2` is below this (but not
    /// below `tolerance`), the fit ends with the full Newton step from there instead of evaluating it (the
    /// statistics are taken at the evaluated point, corrected by the decrease the step predicts); default
    /// 0.3 (the point is then within ≈ 0.77 CRLB of the optimum, and the step leaves ≈ 0.03 CRLB rms; 0 =
    /// every step is evaluated). Saves about half of the evaluations after the start's (0.1: a third).
    pub final_step: f64,
    /// Initial Marquardt λ; default 1e-3.
    pub lambda_init: f64,
    /// EM excess-noise factor F² (1 without EM gain); default 1.
    pub excess_noise: f64,
    /// A fit is flagged (goodness of fit) when `gof_z` exceeds this; default 4.
    pub gof_max_z: f64,
    /// A fit is also flagged when the PSF-scale score `|shape_z|` exceeds this ([`MleFit::shape_z`]);
    /// default 4 (a 6·10⁻⁵ false-alarm rate for a right model; a large value such as 1e9 turns the test off).
    pub shape_max_z: f64,
    /// Depths of the coarse z search when the fit from the start fails; default 27.
    pub coarse_z_steps: usize,
    /// Neighbour-aware refits of a frame ([`JointFitter::refine_frame`]): after the independent fits, each
    /// emitter is refitted this many times with the other emitters' fitted images as a known term; default 1
    /// (0 = independent fits only).
    pub neighbour_passes: usize,
    /// Smallest significance [`MleFit::llr`] of a kept localisation ([`JointFitter::refine_frame`] callers
    /// drop the others); default 36, a 6σ matched-filter detection (√llr ≈ SNR). Side lobes and ghosts of
    /// bright neighbours, explained by the neighbour-aware refit, fall below it.
    pub min_llr: f64,
    /// A pair failing the Gaussian pipeline's width test is kept when its MLE goodness of fit `gof_z` is at
    /// most this (the model explains its windows as one emitter); default 4.
    pub shape_gof_z: f64,
    /// Pixels per channel that the fit uses (0 = the whole window): the most informative ones for an emitter
    /// at the start position, depth and signal-to-background ratio, from masks of the spline model's Fisher
    /// information precomputed when the fitter is planned. The cubic PSF's information lies along its two
    /// arms, so ≈ 1,600 pixels keep almost all of a 95² window's (`crlb` module, `diag_pixel_mask_information`);
    /// default 1,600.
    pub mask_pixels: usize,
}

impl Default for MleOptions {
    fn default() -> Self {
        Self {
            window_px: 95,
            max_iterations: 40,
            tolerance: 1e-3,
            final_step: 0.3,
            lambda_init: 1e-3,
            excess_noise: 1.0,
            gof_max_z: 4.0,
            shape_max_z: 4.0,
            coarse_z_steps: 27,
            neighbour_passes: 1,
            min_llr: 36.0,
            shape_gof_z: 4.0,
            mask_pixels: 1600,
        }
    }
}

impl MleOptions {
    /// Check ranges.
    ///
    /// # Errors
    /// An out-of-range option, named.
    pub fn validate(&self) -> Result<(), MleError> {
        if self.window_px < 5 || self.window_px.is_multiple_of(2) {
            return Err(MleError::Options(format!(
                "window must be odd and ≥ 5 px, got {}",
                self.window_px
            )));
        }
        if self.max_iterations == 0 {
            return Err(MleError::Options("max_iterations must be ≥ 1".into()));
        }
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.tolerance) || !pos(self.lambda_init) || !pos(self.gof_max_z) {
            return Err(MleError::Options(
                "tolerance, lambda_init and gof_max_z must be finite and > 0".into(),
            ));
        }
        if !(self.final_step.is_finite() && self.final_step >= 0.0) {
            return Err(MleError::Options(format!(
                "final_step must be finite and ≥ 0, got {}",
                self.final_step
            )));
        }
        if self.shape_gof_z.is_nan() {
            return Err(MleError::Options("shape_gof_z must not be NaN".into()));
        }
        if self.shape_max_z.is_nan() || self.shape_max_z <= 0.0 {
            return Err(MleError::Options(format!(
                "shape_max_z must be > 0 (1e9 = off), got {}",
                self.shape_max_z
            )));
        }
        if !(self.min_llr.is_finite() && self.min_llr >= 0.0) {
            return Err(MleError::Options(format!(
                "min_llr must be finite and ≥ 0, got {}",
                self.min_llr
            )));
        }
        if !(self.excess_noise.is_finite() && self.excess_noise >= 1.0) {
            return Err(MleError::Options(format!(
                "excess noise factor F² must be ≥ 1, got {}",
                self.excess_noise
            )));
        }
        Ok(())
    }
}

/// The data of one joint fit: a square window per channel (photoelectrons, row-major) and where it sits.
#[derive(Debug, Clone, Copy)]
pub struct JointWindows<'a> {
    /// Window pixels per channel (e⁻), `side²` values each.
    pub data: [&'a [f32]; 2],
    /// Per-pixel read-noise variance per channel (e⁻², sCMOS `var/gain²`); `None` = the uniform value.
    pub var_map: [Option<&'a [f32]>; 2],
    /// Uniform read-noise variance per channel (e⁻²) when there is no map.
    pub var_e2: [f64; 2],
    /// Expected photoelectrons per pixel of other, already-fitted emitters (e⁻, `side²` values per channel),
    /// added to the model as a known term (neighbour-aware refits); `None` = nothing known.
    pub known: [Option<&'a [f32]>; 2],
    /// Column and row (px, channel region) of each window's first pixel.
    pub corner: [(i64, i64); 2],
    /// Window side (px).
    pub side: usize,
}

/// Result of one joint fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MleFit {
    /// `[x px, y px, z nm, photons, background₁, background₂]`.
    pub params: [f64; N_PARAMS],
    /// CRLB of each parameter at the fit (same units), NaN if the Fisher matrix is singular.
    pub crlb: [f64; N_PARAMS],
    /// Fit status.
    pub status: FitStatus,
    /// Linear solves.
    pub iterations: u32,
    /// Log-likelihood `ln L` at the fit (including `−ln Γ(d' + 1)`).
    pub log_likelihood: f64,
    /// Poisson deviance against the saturated model.
    pub deviance: f64,
    /// Standardised deviance `(D − E[D])/√Var[D]` (see the module docs).
    pub gof_z: f64,
    /// PSF-scale score `Z` (dimensionless, ≈ N(0, 1) when the model is right; > 0 = the spots are wider
    /// than the model): the efficient score test of a dilation of both channels' PSFs about their
    /// centres (see the module docs). NaN when it cannot be computed.
    pub shape_z: f64,
    /// Whether `gof_z` exceeds `gof_max_z` or `|shape_z|` exceeds `shape_max_z` (the model does not explain
    /// the data).
    pub gof_flag: bool,
    /// Whether the coarse z search was used.
    pub searched: bool,
    /// Significance of the emitter: `2·(ln L − ln L₀)` against the same windows without it (each channel's
    /// background refitted as its mean excess over the known neighbours); ≈ SNR² of a matched filter.
    pub llr: f64,
}

/// Per-thread buffers of a [`JointFitter`].
#[derive(Debug, Clone, Default)]
pub struct MleScratch {
    psf: [PsfWindow; 2],
    /// Whether `psf` holds the model at the parameters the last [`JointFitter::lm`] returned, on the current
    /// runs (its last evaluation was an accepted step): the final statistics then need no re-evaluation.
    psf_at_fit: bool,
    /// Pixels of the current fit per channel (window coordinates) and their count.
    runs: [Vec<Run>; 2],
    npx: [usize; 2],
    spline: SplineScratch,
    /// Per fit: effective counts `d' = max(d + v, 0)` and the model's fixed term `v + known` per channel.
    dd: [Vec<f64>; 2],
    add: [Vec<f64>; 2],
    /// The same in `f32`, for the gradient and Fisher sums ([`fisher_sums`]).
    dd32: [Vec<f32>; 2],
    add32: [Vec<f32>; 2],
    /// Per-pixel null-model terms of the final statistics with a non-uniform background
    /// ([`JointFitter::finish`]).
    logs: Vec<f64>,
    /// Per fit pixel its centre's offset from the image centre (px, x then y; [`JointFitter::shape_score`]).
    offsets: [Vec<f32>; 2],
    /// Window buffers (filled by [`JointFitter::refine`]; free for callers otherwise).
    pub win: [Vec<f32>; 2],
    /// Known neighbour images of the current windows ([`JointFitter::refine_frame`]).
    known: [Vec<f32>; 2],
    /// Per-frame buffers of [`JointFitter::begin_frame`] / [`JointFitter::neighbour_refits`]: the rows'
    /// starts and the fits of the last pass.
    rows: Vec<Start>,
    /// Per row of the frame, the index of its start in `begin_frame`'s (rows it kept), and whether a
    /// neighbour-aware refit replaced its first fit.
    kept: Vec<usize>,
    changed: Vec<bool>,
    fits: Vec<MleFit>,
    /// Which rows of the frame may act as neighbours.
    trusted: Vec<bool>,
    /// Neighbour-aware refits: the sum of the trusted fits' images over each whole channel region (e⁻,
    /// row-major), the fit being refitted taken out, and each fit's image where the model reaches.
    canvas: [Vec<f32>; 2],
    images: Vec<FitImage>,
    /// Rectangles of the canvas written in this frame (cleared at its end, or by the next
    /// [`JointFitter::begin_frame`] / [`JointFitter::clear_model`] if a frame stopped early).
    touched: Vec<[(usize, usize, usize, usize); 2]>,
    /// Whether `canvas` holds the frame's fits (between [`JointFitter::begin_frame`] and the end of
    /// [`JointFitter::neighbour_refits`]), and the channel regions' sizes (rows, columns) it was written for.
    model_kept: bool,
    canvas_dims: [(usize, usize); 2],
    /// Whether the canvas holds the tentative rows' images too ([`JointFitter::begin_frame`] with `model`).
    tentative_in_model: bool,
    /// Where the rest of the last neighbour pass reads the canvas ([`JointFitter::neighbour_refits`]).
    reads: CanvasReads,
}
