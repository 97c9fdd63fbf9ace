//! Joint biplane maximum-likelihood localisation with the calibrated spline PSFs on the raw photoelectron
//! frames (no deconvolution) — the thesis' future work (§5), in the style of SMAP / Gpufit.
//!
//! # Model
//! Parameters `θ = [x, y, z, N, b₁, b₂]`: the reference position (px, channel-1 region, cubic translation
//! removed as CONVENTIONS.md defines the reported x, y), depth (nm, calibration axial coordinates), photons in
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
//! ≈ N(0, 1) for a right model (measured sd 1.02–1.03), positive when the spots are wider than the model.
//! A fit is flagged (`gof_flag`, table status 7) when `gof_z > gof_max_z` or `|shape_z| > shape_max_z`;
//! the dataset-level model check ([`crate::localize::ModelCheck`]) also reports the mean `shape_z`, which
//! detects a 3 % α error at 4,000 photons (t ≈ 35 over 180 spots) where the mean deviance does not move
//! (BENCHMARKS.md, "Session 23").

// Per-channel arrays ([0] = reference channel, [1] = second) are indexed together.
#![allow(clippy::needless_range_loop)]

use std::sync::{Arc, OnceLock};

use nalgebra::{Matrix6, Vector6};
use serde::{Deserialize, Serialize};

use crate::localize::fit::FitStatus;
use crate::profile::channel_map::PiecewiseAffine;
use crate::profile::spline::{full_runs, PsfWindow, Run, SplineModel, SplineScratch};
use crate::profile::ztable::LateralTable;
use crate::profile::Profile;
use crate::util::fastmath;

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

/// One channel's image centre (px) and its Jacobian `[[∂px/∂x, ∂px/∂y, ∂px/∂z], [∂py/∂x, ∂py/∂y, ∂py/∂z]]`.
pub type Centre = ((f64, f64), [[f64; 3]; 2]);

/// Where an emitter's image sits in each channel.
pub trait ChannelGeometry: Send + Sync {
    /// Image centres `p_c` (px, in channel c's region, first pixel centre 0.5) of an emitter at reference
    /// position `(x, y)` px and depth `z` nm, with their Jacobians `[[∂px/∂x, ∂px/∂y, ∂px/∂z],
    /// [∂py/∂x, ∂py/∂y, ∂py/∂z]]` (z derivatives per nm).
    fn centres(&self, x: f64, y: f64, z: f64) -> [Centre; 2];
}

/// The geometry of a calibration profile: lateral tables and the piecewise-affine focus map.
#[derive(Debug, Clone)]
pub struct ProfileGeometry {
    pixel_nm: f64,
    lateral: [LateralTable; 2],
    map: PiecewiseAffine,
    s1f: (f64, f64),
    s2f: (f64, f64),
    /// Centring offset (px): the spline's reference point (the calibration beads' Gaussian-fit position)
    /// minus the true emitter position, i.e. the profile's `model_lateral_offset_nm` in pixels.
    centring_px: (f64, f64),
}

impl ProfileGeometry {
    /// From a profile (its focus map, lateral tables, focus plane, predicted centring offset).
    ///
    /// # Errors
    /// Malformed map.
    pub fn new(profile: &Profile) -> Result<Self, MleError> {
        let map = profile
            .focus_map()
            .map_err(|e| MleError::Profile(e.to_string()))?;
        let zf = profile
            .z_nm
            .get(profile.maps.focus_plane)
            .copied()
            .ok_or_else(|| MleError::Profile("focus plane outside the z axis".into()))?;
        let lateral = profile.lateral.clone();
        let s1f = lateral[0].shift_px(zf);
        let s2f = lateral[1].shift_px(zf);
        let pixel_nm = profile.setup.pixel_size_nm;
        // The PSF stacks are registered on the beads' Gaussian-fit positions, which sit
        // `model_lateral_offset_nm` from the true positions; fitting the true position keeps spline-MLE tables
        // in the same coordinates as the Gaussian method's (which subtracts the same offset).
        let off = profile.summary.model_lateral_offset_nm.unwrap_or([0.0; 2]);
        Ok(Self {
            pixel_nm,
            lateral,
            map,
            s1f,
            s2f,
            centring_px: (off[0] / pixel_nm, off[1] / pixel_nm),
        })
    }
}

impl ChannelGeometry for ProfileGeometry {
    fn centres(&self, x: f64, y: f64, z: f64) -> [Centre; 2] {
        let (x, y) = (x + self.centring_px.0, y + self.centring_px.1);
        let (l1, l2) = (&self.lateral[0], &self.lateral[1]);
        let s1 = l1.shift_px(z);
        let d1 = (l1.x.deriv(z), l1.y.deriv(z));
        let s2 = l2.shift_px(z);
        let d2 = (l2.x.deriv(z), l2.y.deriv(z));
        let q = (x + self.s1f.0, y + self.s1f.1);
        let m = self.map.apply(q.0, q.1);
        let j = self.map.jacobian(q.0, q.1);
        [
            ((x + s1.0, y + s1.1), [[1.0, 0.0, d1.0], [0.0, 1.0, d1.1]]),
            (
                (m.x + s2.0 - self.s2f.0, m.y + s2.1 - self.s2f.1),
                [[j[0][0], j[0][1], d2.0], [j[1][0], j[1][1], d2.1]],
            ),
        ]
    }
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
    /// Per-frame buffers of [`JointFitter::begin_frame`] / [`JointFitter::neighbour_refits`]: the Gaussian
    /// rows and the fits of the last pass.
    rows: Vec<crate::io::table::Localization>,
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

/// Per channel, the corners (col, row) px of the up to two fit windows one row's refit reads.
type RowReads = [[Option<(usize, usize)>; 2]; 2];

/// The windows of the neighbour canvas that the rest of the last neighbour pass reads
/// ([`JointFitter::neighbour_refits`]), and the buffers that turn them into row runs of an image. After a
/// refit in the last pass, its image is needed only where a later row's refit (or its
/// [`JointFitter::known_is_negligible`] test) reads the canvas: it is evaluated and added only there.
/// A pixel that row j reads lies in its own windows, so every row before j updated it: each read sees
/// exactly the values of a canvas kept whole (the tables are identical); the rest of the canvas is stale
/// until it is cleared at the end of the frame.
#[derive(Debug, Clone, Default)]
struct CanvasReads {
    /// Per row of the pass, per channel: the corners (col, row, px in the channel region) of the up to two
    /// `window_px`-sided windows the row's refit reads (its start's and, for a trusted fit, the fit's).
    windows: Vec<RowReads>,
    /// The last [`Self::runs_for`] result: runs relative to the image's rectangle.
    runs: Vec<Run>,
    /// Buffers of [`Self::runs_for`]: the windows meeting the rectangle, the rows where their set
    /// changes, and the merged column spans of one such band of rows.
    near: Vec<(usize, usize)>,
    bands: Vec<usize>,
    spans: Vec<(usize, usize)>,
    /// PSF values on `runs` (compact, run after run).
    vals: PsfWindow,
}

impl CanvasReads {
    /// Into `self.runs`: the row runs (relative to `rect` = first column, first row, width, height, px in
    /// channel `c`'s region) of the pixels of `rect` inside a window of a row `from..`; row-sorted and
    /// non-overlapping. A sweep over the rows where the set of windows changes: each band of rows gets the
    /// merged spans of its windows once.
    fn runs_for(&mut self, from: usize, c: usize, rect: (usize, usize, usize, usize), side: usize) {
        self.runs.clear();
        let (c0, r0, bw, bh) = rect;
        if bw == 0 || bh == 0 {
            return;
        }
        let (c1, r1) = (c0 + bw, r0 + bh);
        self.near.clear();
        for w in self.windows.iter().skip(from) {
            for &(wc, wr) in w[c].iter().flatten() {
                if wc < c1 && wc + side > c0 && wr < r1 && wr + side > r0 {
                    self.near.push((wc, wr));
                }
            }
        }
        if self.near.is_empty() {
            return;
        }
        self.bands.clear();
        self.bands.push(r0);
        self.bands.push(r1);
        for &(_, wr) in &self.near {
            self.bands.push(wr.max(r0));
            self.bands.push((wr + side).min(r1));
        }
        self.bands.sort_unstable();
        self.bands.dedup();
        for b in 0..self.bands.len() - 1 {
            let (ra, rb) = (self.bands[b], self.bands[b + 1]);
            self.spans.clear();
            for &(wc, wr) in &self.near {
                if wr <= ra && wr + side > ra {
                    self.spans.push((wc.max(c0), (wc + side).min(c1)));
                }
            }
            if self.spans.is_empty() {
                continue;
            }
            self.spans.sort_unstable();
            // Merge in place: overlapping or touching spans become one.
            let mut k = 0;
            for j in 1..self.spans.len() {
                if self.spans[j].0 <= self.spans[k].1 {
                    self.spans[k].1 = self.spans[k].1.max(self.spans[j].1);
                } else {
                    k += 1;
                    self.spans[k] = self.spans[j];
                }
            }
            self.spans.truncate(k + 1);
            for r in ra..rb {
                for &(a, e) in &self.spans {
                    self.runs.push(Run {
                        row: (r - r0) as u32,
                        c0: (a - c0) as u32,
                        c1: (e - c0) as u32,
                    });
                }
            }
        }
    }

    /// The bounding rectangle (channel-region px) of `self.runs` of an image at `rect`; width 0 when empty.
    fn runs_rect(&self, rect: (usize, usize, usize, usize)) -> (usize, usize, usize, usize) {
        let (Some(first), Some(last)) = (self.runs.first(), self.runs.last()) else {
            return (0, 0, 0, 0);
        };
        let (a, e) = self
            .runs
            .iter()
            .fold((u32::MAX, 0), |(a, e), r| (a.min(r.c0), e.max(r.c1)));
        (
            rect.0 + a as usize,
            rect.1 + first.row as usize,
            (e - a) as usize,
            (last.row - first.row) as usize + 1,
        )
    }
}

/// One fit's expected photoelectrons (no background) over the part of each channel region its model
/// reaches ([`JointFitter::refine_frame`]).
#[derive(Debug, Clone, Default)]
struct FitImage {
    /// Per channel: first column, first row, width, height (px, channel region; width 0 = nothing).
    rect: [(usize, usize, usize, usize); 2],
    /// Per channel: the PSF values (fraction of the photons per pixel, row-major over `rect`) and the
    /// photons they scale to (e⁻, the fit's photons × the channel's share).
    v: [Vec<f32>; 2],
    scale: [f32; 2],
}

impl FitImage {
    /// `canvas += sign · image` (canvas row length: the width of `chan[c]`). In `f32` like the images: the
    /// residue a subtraction leaves (≈ 1e-7 of the sum) is far below a photon.
    fn add_to(&self, canvas: &mut [Vec<f32>; 2], chan: &[ndarray::Array2<f32>; 2], sign: f32) {
        for c in 0..2 {
            let (c0, r0, bw, bh) = self.rect[c];
            let w = chan[c].dim().1;
            let k = sign * self.scale[c];
            for r in 0..bh {
                let o = (r0 + r) * w + c0;
                for (d, &v) in canvas[c][o..o + bw]
                    .iter_mut()
                    .zip(&self.v[c][r * bw..(r + 1) * bw])
                {
                    *d += k * v;
                }
            }
        }
    }

    /// As [`Self::add_to`] on channel `c` only, and there only on `runs` (relative to the image's
    /// rectangle, inside it).
    fn add_runs_to(
        &self,
        canvas: &mut [Vec<f32>; 2],
        chan: &[ndarray::Array2<f32>; 2],
        sign: f32,
        c: usize,
        runs: &[Run],
    ) {
        let (c0, r0, bw, _) = self.rect[c];
        let w = chan[c].dim().1;
        let k = sign * self.scale[c];
        for run in runs {
            let (row, a, e) = (run.row as usize, run.c0 as usize, run.c1 as usize);
            let o = (r0 + row) * w + c0;
            for (d, &v) in canvas[c][o + a..o + e]
                .iter_mut()
                .zip(&self.v[c][row * bw + a..row * bw + e])
            {
                *d += k * v;
            }
        }
    }
}

impl MleScratch {
    /// The fits of the frame's last stage ([`JointFitter::begin_frame`], [`JointFitter::neighbour_refits`]),
    /// one per localisation, in order.
    pub fn last_fits(&self) -> &[MleFit] {
        &self.fits
    }

    /// The frame's model between [`JointFitter::begin_frame`] and [`JointFitter::neighbour_refits`]: per
    /// channel region (row-major, e⁻, no background) the sum of the images of its fits (the tentative
    /// ones only with `begin_frame`'s `model`; and those added by [`JointFitter::add_frame_row`]); `None`
    /// outside.
    pub fn frame_model(&self) -> Option<&[Vec<f32>; 2]> {
        self.model_kept.then_some(&self.canvas)
    }
}

/// A planned joint fitter: spline model, geometry and options (immutable, shared across threads).
pub struct JointFitter<G: ChannelGeometry> {
    model: Arc<SplineModel>,
    geometry: G,
    opts: MleOptions,
    masks: Option<MaskTemplates>,
}

/// A neighbour-aware refit is skipped when the neighbours' known counts `k` in the fit's windows have
/// `Σ k²/μ` below this ([`JointFitter::refine_frame`]): they could move no parameter by more than
/// `√0.001` ≈ 0.03 of its CRLB.
const NEGLIGIBLE_KNOWN: f64 = 1e-3;

/// Signal-to-background levels `β = b / N_c` (background per pixel over the channel's photons) of the
/// pixel masks; a fit takes the level nearest (in log) to its window's estimate.
const MASK_BETAS: [f64; 5] = [1e-5, 1e-4, 1e-3, 1e-2, 1e-1];

/// Gaps of at most this many pixels between two selected runs of a row are filled (one run is cheaper
/// than two short ones).
const MASK_GAP_PX: i32 = 3;

/// Most template planes per channel.
const MASK_PLANES: usize = 64;

/// Precomputed pixel masks: per channel, template depth and β level, the `mask_pixels` pixels of the
/// spline's sample box with the largest Fisher information about (x, y, z) for an emitter at the box's
/// reference point, as row runs `(row, c0, c1)` in sample coordinates.
#[derive(Debug, Clone)]
struct MaskTemplates {
    z0_nm: f64,
    dz_nm: f64,
    planes: usize,
    runs: [Vec<Vec<(i32, i32, i32)>>; 2],
}

impl MaskTemplates {
    /// Build the masks of `k` pixels per channel.
    fn build(model: &SplineModel, k: usize) -> Self {
        let (za, zb) = {
            let (a0, a1) = model.psf[0].z_range_nm();
            let (b0, b1) = model.psf[1].z_range_nm();
            (a0.max(b0), a1.min(b1))
        };
        let nz = model.psf[0].planes().clamp(2, MASK_PLANES);
        let dz = ((zb - za) / (nz - 1) as f64).max(1e-9);
        // Depths in parallel (this is most of a localiser's set-up time); each returns its
        // `MASK_BETAS.len()` masks, collected in depth order.
        let runs: [Vec<Vec<(i32, i32, i32)>>; 2] = std::array::from_fn(|c| {
            use rayon::prelude::*;
            let psf = &model.psf[c];
            let (nx, ny) = psf.window_px();
            let (oy, ox) = psf.origin_px();
            let per_depth: Vec<Vec<Vec<(i32, i32, i32)>>> = (0..nz)
                .into_par_iter()
                .map_init(
                    || {
                        let score: Vec<(f64, u32)> = Vec::new();
                        let sel: Vec<u32> = Vec::new();
                        (PsfWindow::default(), SplineScratch::default(), score, sel)
                    },
                    |(win, sc, score, sel), i| {
                        let z = za + i as f64 * dz;
                        // Pixel (r, q) of this window sits at sample (r, q).
                        psf.eval_window(ox, oy, z, 0, 0, nx, ny, win, sc);
                        MASK_BETAS
                            .iter()
                            .map(|&beta| Self::mask(win, nx, ny, beta, k, score, sel))
                            .collect()
                    },
                )
                .collect();
            per_depth.into_iter().flatten().collect()
        });
        Self {
            z0_nm: za,
            dz_nm: dz,
            planes: nz,
            runs,
        }
    }

    /// The runs `(row, first col, end col)` of the `k` pixels of the `nx × ny` model window `win` with the
    /// largest Fisher-information score at background level `beta`.
    fn mask(
        win: &PsfWindow,
        nx: usize,
        ny: usize,
        beta: f64,
        k: usize,
        score: &mut Vec<(f64, u32)>,
        sel: &mut Vec<u32>,
    ) -> Vec<(i32, i32, i32)> {
        let w = |i: usize| 1.0 / (f64::from(win.v[i]) + beta);
        let norm = |d: &[f32]| {
            let t: f64 = (0..d.len())
                .map(|i| f64::from(d[i]) * f64::from(d[i]) * w(i))
                .sum();
            if t > 0.0 {
                1.0 / t
            } else {
                0.0
            }
        };
        let (nx_, ny_, nz_) = (norm(&win.dx), norm(&win.dy), norm(&win.dz));
        score.clear();
        score.extend((0..nx * ny).map(|i| {
            let sq = |d: &[f32]| f64::from(d[i]) * f64::from(d[i]);
            let g = nx_ * sq(&win.dx) + ny_ * sq(&win.dy) + nz_ * sq(&win.dz);
            (g * w(i), i as u32)
        }));
        let kk = k.min(score.len());
        if kk < score.len() {
            score.select_nth_unstable_by(kk, |a, b| b.0.total_cmp(&a.0));
        }
        sel.clear();
        sel.extend(score[..kk].iter().map(|t| t.1));
        sel.sort_unstable();
        let mut rr: Vec<(i32, i32, i32)> = Vec::new();
        for &p in sel.iter() {
            let (r, q) = ((p as usize / nx) as i32, (p as usize % nx) as i32);
            match rr.last_mut() {
                Some(last) if last.0 == r && q - last.2 <= MASK_GAP_PX => last.2 = q + 1,
                _ => rr.push((r, q, q + 1)),
            }
        }
        rr
    }

    /// Runs of channel `c` at depth `z` and level `beta`.
    fn at(&self, c: usize, z: f64, beta: f64) -> &[(i32, i32, i32)] {
        let k = ((z - self.z0_nm) / self.dz_nm)
            .round()
            .clamp(0.0, (self.planes - 1) as f64) as usize;
        let lb = beta.max(1e-12).log10();
        let mut best = (0, f64::INFINITY);
        for (j, &b) in MASK_BETAS.iter().enumerate() {
            let d = (lb - b.log10()).abs();
            if d < best.1 {
                best = (j, d);
            }
        }
        &self.runs[c][k * MASK_BETAS.len() + best.0]
    }
}

/// The chain rule `T` from one channel's spline basis `r = (∂P/∂x_img, ∂P/∂y_img, ∂P/∂z, P, 1)` to the
/// parameters `(x, y, z, N, b_c)` (rows): photons `nf = N·f_c` in the channel, split `fc`, image-centre
/// Jacobian `jac` ([`Centre`]).
#[inline(always)]
fn chain_rule(nf: f64, fc: f64, jac: &[[f64; 3]; 2]) -> [[f64; 5]; 5] {
    [
        [nf * jac[0][0], nf * jac[1][0], 0.0, 0.0, 0.0],
        [nf * jac[0][1], nf * jac[1][1], 0.0, 0.0, 0.0],
        [nf * jac[0][2], nf * jac[1][2], nf, 0.0, 0.0],
        [0.0, 0.0, 0.0, fc, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0],
    ]
}

/// `0, 1, 2, …` as `f32`: the column offsets within a run of pixels ([`JointFitter::shape_score`]).
static RAMP: [f32; 256] = {
    let mut r = [0.0f32; 256];
    let mut i = 0;
    while i < 256 {
        r[i] = i as f32;
        i += 1;
    }
    r
};

/// Objective state at one parameter vector.
struct Eval {
    /// Parameters of the evaluation.
    at: [f64; N_PARAMS],
    /// The objective: `Σ_c hd_c / F²` (negative log-likelihood up to a constant of the data).
    nll: f64,
    /// Per channel the half deviance `Σ μ − d' + d' ln(d'/μ)` over the fit's pixels (unscaled).
    hd: [f64; 2],
    g: Vector6<f64>,
    h: Matrix6<f64>,
}

impl<G: ChannelGeometry> JointFitter<G> {
    /// Plan a fitter.
    ///
    /// # Errors
    /// Invalid options; a window larger than the spline's sample window.
    pub fn new(model: Arc<SplineModel>, geometry: G, opts: MleOptions) -> Result<Self, MleError> {
        opts.validate()?;
        for c in 0..2 {
            let (nx, ny) = model.psf[c].window_px();
            if opts.window_px > nx.min(ny) {
                return Err(MleError::Options(format!(
                    "fit window {} px is larger than the PSF model's {}×{} px",
                    opts.window_px, nx, ny
                )));
            }
        }
        let masks = (opts.mask_pixels > 0).then(|| MaskTemplates::build(&model, opts.mask_pixels));
        Ok(Self {
            model,
            geometry,
            opts,
            masks,
        })
    }

    /// The options.
    pub fn options(&self) -> &MleOptions {
        &self.opts
    }

    /// The spline model.
    pub fn model(&self) -> &SplineModel {
        &self.model
    }

    /// The geometry.
    pub fn geometry(&self) -> &G {
        &self.geometry
    }

    /// Allocate per-thread buffers.
    pub fn scratch(&self) -> MleScratch {
        let n = self.opts.window_px * self.opts.window_px;
        MleScratch {
            win: [Vec::with_capacity(n), Vec::with_capacity(n)],
            ..MleScratch::default()
        }
    }

    /// Corner (col, row) of the fit window of channel `c` for an emitter at reference `(x, y)`, depth `z`, in
    /// a channel region of `width × height` px: centred on the predicted image, moved inside the region.
    /// `None` if the region is smaller than the window.
    pub fn window_corner(
        &self,
        c: usize,
        x: f64,
        y: f64,
        z: f64,
        width: usize,
        height: usize,
    ) -> Option<(i64, i64)> {
        let w = self.opts.window_px;
        if width < w || height < w {
            return None;
        }
        let (p, _) = self.geometry.centres(x, y, z)[c];
        if !(p.0.is_finite() && p.1.is_finite()) {
            return None;
        }
        let half = (w / 2) as i64;
        let col = (p.0.floor() as i64 - half).clamp(0, (width - w) as i64);
        let row = (p.1.floor() as i64 - half).clamp(0, (height - w) as i64);
        Some((col, row))
    }

    /// Expected photoelectrons `μ` of both windows (corners `corner`, side `side`) for parameters `p`
    /// (without read noise), into `out[c]` (resized to `side²`).
    pub fn expected(
        &self,
        p: &[f64; N_PARAMS],
        corner: [(i64, i64); 2],
        side: usize,
        out: &mut [Vec<f64>; 2],
        s: &mut MleScratch,
    ) {
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        for c in 0..2 {
            let ((px, py), _) = centres[c];
            self.model.psf[c].eval_values(
                px,
                py,
                p[2],
                corner[c].0,
                corner[c].1,
                side,
                side,
                &mut s.psf[c],
                &mut s.spline,
            );
            let nf = p[3] * self.frac(c);
            out[c].clear();
            out[c].extend(s.psf[c].v.iter().map(|&v| nf * f64::from(v) + p[4 + c]));
        }
    }

    /// The model of channel `c` (image centre `(px, py)`, depth `z`) on the current fit pixels (`s.runs[c]`
    /// of window `w`) into `s.psf[c]`, with derivatives if `DERIVS`.
    #[inline(always)]
    fn eval_fit_pixels<const DERIVS: bool>(
        &self,
        c: usize,
        w: &JointWindows,
        (px, py): (f64, f64),
        z: f64,
        s: &mut MleScratch,
    ) {
        self.model.psf[c].eval_runs_inline::<DERIVS>(
            px,
            py,
            z,
            w.corner[c].0,
            w.corner[c].1,
            w.side,
            w.side,
            &s.runs[c],
            &mut s.psf[c],
            &mut s.spline,
        );
    }

    /// Photons and backgrounds by linear least squares at fixed position `(x, y, z)`; with `DERIVS` the
    /// model windows keep the derivatives there too (for an [`Self::lm`] starting at this position).
    #[inline(always)]
    fn linear_init<const DERIVS: bool>(
        &self,
        w: &JointWindows,
        x: f64,
        y: f64,
        z: f64,
        s: &mut MleScratch,
    ) -> [f64; 3] {
        let centres = self.geometry.centres(x, y, z);
        // Normal equations of d = N·f_c·v + b_c: unknowns (N, b1, b2).
        let mut a = nalgebra::Matrix3::<f64>::zeros();
        let mut r = nalgebra::Vector3::<f64>::zeros();
        for c in 0..2 {
            let fc = self.frac(c);
            let (p, _) = centres[c];
            let n = s.npx[c];
            self.eval_fit_pixels::<DERIVS>(c, w, p, z, s);
            // d − known = d' − add when d + v ≥ 0 (the data of the fit); sums in 4 lanes.
            let v = &s.psf[c].v[..n];
            let (dd, add) = (&s.dd[c][..n], &s.add[c][..n]);
            let var = self.uniform_var(w, c);
            let (mut suu, mut su, mut sud, mut sd) = ([0.0; 4], [0.0; 4], [0.0; 4], [0.0; 4]);
            let (vc, vt) = v.as_chunks::<4>();
            let (dc, dt) = dd.as_chunks::<4>();
            let (ac, at) = add.as_chunks::<4>();
            for ((v, d), a) in vc.iter().zip(dc).zip(ac) {
                for l in 0..4 {
                    let u = fc * f64::from(v[l]);
                    let d = d[l] - a[l] + var;
                    suu[l] += u * u;
                    su[l] += u;
                    sud[l] += u * d;
                    sd[l] += d;
                }
            }
            for ((v, d), a) in vt.iter().zip(dt).zip(at) {
                let u = fc * f64::from(*v);
                let d = d - a + var;
                suu[0] += u * u;
                su[0] += u;
                sud[0] += u * d;
                sd[0] += d;
            }
            let sum = |x: [f64; 4]| (x[0] + x[2]) + (x[1] + x[3]);
            a[(0, 0)] += sum(suu);
            a[(0, 1 + c)] += sum(su);
            a[(1 + c, 1 + c)] += n as f64;
            r[0] += sum(sud);
            r[1 + c] += sum(sd);
        }
        a[(1, 0)] = a[(0, 1)];
        a[(2, 0)] = a[(0, 2)];
        let sol = a.try_inverse().map(|ai| ai * r);
        match sol {
            Some(v) if v.iter().all(|t| t.is_finite()) => {
                [v[0].max(1.0), v[1].max(1e-6), v[2].max(1e-6)]
            }
            _ => [1.0, 1e-6, 1e-6],
        }
    }

    /// The uniform part of channel `c`'s read-noise variance inside `add` (0 with a map: then the map's
    /// pixel is in `add` and `d'` alike, and `d' − add` is `d − known` up to the clamp at 0).
    #[inline(always)]
    fn uniform_var(&self, w: &JointWindows, c: usize) -> f64 {
        if w.var_map[c].is_some() {
            0.0
        } else {
            w.var_e2[c]
        }
    }

    /// Fill the per-fit arrays `d'` and `v + known` of both channels (see [`MleScratch`]) on the pixels of
    /// the current runs, in run order.
    #[inline(always)]
    fn prepare(&self, w: &JointWindows, s: &mut MleScratch) {
        let side = w.side;
        for c in 0..2 {
            let (dd, add) = (&mut s.dd[c], &mut s.add[c]);
            dd.clear();
            add.clear();
            for r in &s.runs[c] {
                let o = r.row as usize * side;
                let (a, b) = (o + r.c0 as usize, o + r.c1 as usize);
                match w.var_map[c] {
                    Some(m) => {
                        dd.extend(
                            w.data[c][a..b]
                                .iter()
                                .zip(&m[a..b])
                                .map(|(&d, &v)| (f64::from(d) + f64::from(v)).max(0.0)),
                        );
                        add.extend(m[a..b].iter().map(|&v| f64::from(v)));
                    }
                    None => {
                        let v = w.var_e2[c];
                        dd.extend(w.data[c][a..b].iter().map(|&d| (f64::from(d) + v).max(0.0)));
                        add.resize(add.len() + (b - a), v);
                    }
                }
                if let Some(k) = w.known[c] {
                    let n0 = add.len() - (b - a);
                    for (a, &k) in add[n0..].iter_mut().zip(&k[a..b]) {
                        *a += f64::from(k);
                    }
                }
            }
            s.npx[c] = dd.len();
            s.dd32[c].clear();
            s.dd32[c].extend(dd.iter().map(|&v| v as f32));
            s.add32[c].clear();
            s.add32[c].extend(add.iter().map(|&v| v as f32));
        }
    }

    /// Choose the pixels of the fit for an emitter starting at `(x, y, z)`: the whole windows without
    /// masks; otherwise per channel the template mask of the nearest depth and signal-to-background level
    /// (background from the window's border, photons from its excess), moved onto the predicted image.
    #[inline(always)]
    fn select_mask(&self, w: &JointWindows, x: f64, y: f64, z: f64, s: &mut MleScratch) {
        let side = w.side;
        let Some(masks) = &self.masks else {
            for c in 0..2 {
                if s.runs[c].len() != side
                    || s.runs[c].first().is_some_and(|r| r.c1 as usize != side)
                {
                    full_runs(side, side, &mut s.runs[c]);
                }
            }
            return;
        };
        let centres = self.geometry.centres(x, y, z);
        for c in 0..2 {
            let d = w.data[c];
            // Row sums of the excess `d − known` (f32 lanes within a row, f64 across rows: they only pick
            // one of the masks' five signal-to-background levels), the ring = the first and last rows and
            // columns.
            let row_excess = |r: usize| -> f32 {
                let row = &d[r * side..(r + 1) * side];
                let mut acc = [0.0f32; 8];
                let (rc, rt) = row.as_chunks::<8>();
                match w.known[c] {
                    Some(k) => {
                        let (kc, kt) = k[r * side..(r + 1) * side].as_chunks::<8>();
                        for (x, y) in rc.iter().zip(kc) {
                            for l in 0..8 {
                                acc[l] += x[l] - y[l];
                            }
                        }
                        for (x, y) in rt.iter().zip(kt) {
                            acc[0] += x - y;
                        }
                    }
                    None => {
                        for x in rc {
                            for l in 0..8 {
                                acc[l] += x[l];
                            }
                        }
                        for x in rt {
                            acc[0] += x;
                        }
                    }
                }
                acc.iter().sum()
            };
            let excess = |i: usize| f64::from(d[i]) - w.known[c].map_or(0.0, |k| f64::from(k[i]));
            let (mut sum, mut ring) = (0.0f64, 0.0f64);
            for r in 0..side {
                let e = f64::from(row_excess(r));
                sum += e;
                if r == 0 || r + 1 == side {
                    ring += e;
                } else {
                    ring += excess(r * side) + excess(r * side + side - 1);
                }
            }
            let nring = if side > 1 { 4 * side - 4 } else { 1 };
            let b = (ring / nring.max(1) as f64).max(0.0);
            let nc = (sum - b * (side * side) as f64).max(1.0);
            let ((px, py), _) = centres[c];
            let (oy, ox) = self.model.psf[c].origin_px();
            // Window pixel q sits at sample coordinate q + u0 (see `SplinePsf::eval_runs_inline`).
            let du = (w.corner[c].0 as f64 + ox - px).round();
            let dv = (w.corner[c].1 as f64 + oy - py).round();
            let (du, dv) = if du.is_finite() && dv.is_finite() {
                (du as i32, dv as i32)
            } else {
                (0, 0)
            };
            let out = &mut s.runs[c];
            out.clear();
            for &(r, a, b2) in masks.at(c, z, b / nc) {
                let row = r - dv;
                let (a, b2) = ((a - du).max(0), (b2 - du).min(side as i32));
                if row < 0 || row >= side as i32 || a >= b2 {
                    continue;
                }
                out.push(Run {
                    row: row as u32,
                    c0: a as u32,
                    c1: b2 as u32,
                });
            }
            if out.is_empty() {
                full_runs(side, side, out);
            }
        }
    }

    fn frac(&self, c: usize) -> f64 {
        if c == 0 {
            self.model.channel_fraction
        } else {
            1.0 - self.model.channel_fraction
        }
    }

    /// Negative log-likelihood up to a constant of the data (the half deviance, see [`half_dev32`]),
    /// gradient and Fisher matrix at `p`; `with_derivs` false computes only the objective; `fresh` says that the model windows already hold the model (and,
    /// with `with_derivs`, its derivatives) at `p`'s position on these pixels. Needs [`Self::prepare`] for
    /// these windows.
    ///
    /// Per channel the sums are taken in the basis of the spline's own derivatives `r = (∂P/∂x_img,
    /// ∂P/∂y_img, ∂P/∂z, P, 1)` — `G = Σ (1 − d'/μ) r`, `S = Σ r rᵀ/μ` — and mapped to the parameters
    /// afterwards by the 5 × 5 matrix `T` of the chain rule (image centre Jacobian, photons, split):
    /// `g = T G`, `H = T S Tᵀ`; the per-pixel work is then 20 multiply–adds on loaded values.
    #[inline(always)]
    fn evaluate(
        &self,
        w: &JointWindows,
        p: &[f64; N_PARAMS],
        with_derivs: bool,
        fresh: bool,
        s: &mut MleScratch,
    ) -> Eval {
        let inv_f2 = 1.0 / self.opts.excess_noise;
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        let mut ev = Eval {
            at: *p,
            nll: 0.0,
            hd: [0.0; 2],
            g: Vector6::zeros(),
            h: Matrix6::zeros(),
        };
        for c in 0..2 {
            let fc = self.frac(c);
            let (centre, jac) = centres[c];
            let nf = p[3] * fc;
            let b = p[4 + c];
            let n = s.npx[c];
            if !with_derivs {
                if !fresh {
                    self.eval_fit_pixels::<false>(c, w, centre, p[2], s);
                }
                let hd = nll_sum(
                    &s.psf[c].v[..n],
                    [&s.dd[c][..n], &s.add[c][..n]],
                    [&s.dd32[c][..n], &s.add32[c][..n]],
                    nf,
                    b,
                );
                ev.hd[c] = hd;
                ev.nll += hd;
                continue;
            }
            if !fresh {
                self.eval_fit_pixels::<true>(c, w, centre, p[2], s);
            }
            let (dd, add) = (&s.dd[c][..n], &s.add[c][..n]);
            let (nll, gr, sr) =
                fisher_sums(&s.psf[c], [dd, add], [&s.dd32[c], &s.add32[c]], nf, b, n);
            ev.hd[c] = nll;
            ev.nll += nll;
            let t = chain_rule(nf, fc, &jac);
            // S is stored as its upper triangle, row by row.
            let mut sm = [[0.0f64; 5]; 5];
            let mut k = 0;
            for i in 0..5 {
                for j in i..5 {
                    sm[i][j] = sr[k];
                    sm[j][i] = sr[k];
                    k += 1;
                }
            }
            let idx = [0, 1, 2, 3, 4 + c];
            let mut ts = [[0.0f64; 5]; 5];
            for i in 0..5 {
                let mut gi = 0.0;
                for j in 0..5 {
                    gi += t[i][j] * gr[j];
                    let mut v = 0.0;
                    for q in 0..5 {
                        v += t[i][q] * sm[q][j];
                    }
                    ts[i][j] = v;
                }
                ev.g[idx[i]] += gi * inv_f2;
            }
            for i in 0..5 {
                for j in 0..=i {
                    let mut v = 0.0;
                    for q in 0..5 {
                        v += ts[i][q] * t[j][q];
                    }
                    let v = v * inv_f2;
                    ev.h[(idx[i], idx[j])] += v;
                    if i != j {
                        ev.h[(idx[j], idx[i])] += v;
                    }
                }
            }
        }
        ev.nll *= inv_f2;
        ev
    }

    /// The Fisher matrix and gradient of `ev` (at `p`) for a step of the parameters that are free: a
    /// parameter at a bound of [`Self::constrain`] whose gradient pushes it further out is held there
    /// (its row and column replaced by the identity's, its gradient by 0, so its step is 0), as in a
    /// projected Newton method. Without this, the step of an emitter on background-free data asks for a
    /// negative background, the clamp spoils the other parameters' part of it, and the fit zigzags for
    /// tens of iterations (9 on average at background 0) instead of converging in a few. For KKT points
    /// (held parameters have no further descent) the Newton decrement of the rest is the convergence test.
    #[inline(always)]
    fn free_system(&self, p: &[f64; N_PARAMS], ev: &Eval) -> (Matrix6<f64>, Vector6<f64>) {
        let held = self.held(p, ev);
        let (mut h, mut g) = (ev.h, ev.g);
        for k in 0..N_PARAMS {
            if held[k] {
                for j in 0..N_PARAMS {
                    h[(k, j)] = 0.0;
                    h[(j, k)] = 0.0;
                }
                h[(k, k)] = 1.0;
                g[k] = 0.0;
            }
        }
        (h, g)
    }

    /// The parameters at a bound of [`Self::constrain`] whose gradient in `ev` pushes them further out.
    #[inline(always)]
    fn held(&self, p: &[f64; N_PARAMS], ev: &Eval) -> [bool; N_PARAMS] {
        let (lo, hi) = self.z_range();
        let g = &ev.g;
        [
            false,
            false,
            (p[2] <= lo && g[2] > 0.0) || (p[2] >= hi && g[2] < 0.0),
            p[3] <= 1.0 && g[3] > 0.0,
            p[4] <= 1e-6 && g[4] > 0.0,
            p[5] <= 1e-6 && g[5] > 0.0,
        ]
    }

    fn constrain(&self, p: &mut [f64; N_PARAMS]) {
        let (lo, hi) = self.z_range();
        p[2] = p[2].clamp(lo, hi);
        p[3] = p[3].max(1.0);
        p[4] = p[4].max(1e-6);
        p[5] = p[5].max(1e-6);
    }

    /// Depth range the model covers (nm).
    pub fn z_range(&self) -> (f64, f64) {
        let (a0, a1) = self.model.psf[0].z_range_nm();
        let (b0, b1) = self.model.psf[1].z_range_nm();
        (a0.max(b0), a1.min(b1))
    }

    /// LM from `p` (photons and backgrounds already set); `fresh`: the model windows hold the model and its
    /// derivatives at `p`'s position (from [`Self::linear_init`]).
    #[inline(always)]
    fn lm(
        &self,
        w: &JointWindows,
        mut p: [f64; N_PARAMS],
        fresh: bool,
        s: &mut MleScratch,
    ) -> (MleFit, Eval) {
        let mut cur = self.evaluate(w, &p, true, fresh, s);
        // The system of the free parameters at `cur` (recomputed when the point changes).
        let mut free = self.free_system(&p, &cur);
        s.psf_at_fit = true;
        let mut lambda = self.opts.lambda_init;
        let mut status = FitStatus::MaxIterations;
        let mut it = 0u32;
        // Whether `cur` changed since its Newton decrement was tested.
        let mut new_point = true;
        while it < self.opts.max_iterations {
            if new_point {
                new_point = false;
                // Newton decrement gᵀH⁻¹g/2: the decrease of −ln L that the quadratic model predicts for
                // a full Newton step, and the squared Fisher-metric distance to its optimum over 2. Below
                // the tolerance, a further step would move every parameter by less than √(2·tol) of its
                // CRLB (0.045 σ at 1e-3): stop without evaluating it.
                let (h, g) = &free;
                if let Some(ch) = h.cholesky() {
                    let step = ch.solve(&(-g));
                    let nd = -g.dot(&step);
                    if nd.is_finite() && 0.5 * nd < self.opts.tolerance {
                        status = FitStatus::Converged;
                        break;
                    }
                    if nd.is_finite() && 0.5 * nd < self.opts.final_step {
                        // The quadratic model is accurate this close to the optimum: take its step
                        // without evaluating it (`finish` moves the statistics by the gain the model
                        // predicts for the step as constrained, ≤ nd/2).
                        let mut q = p;
                        for k in 0..N_PARAMS {
                            q[k] += step[k];
                        }
                        self.constrain(&mut q);
                        if q.iter().all(|v| v.is_finite()) {
                            p = q;
                            status = FitStatus::Converged;
                            break;
                        }
                    }
                }
            }
            it += 1;
            let (mut a, g) = free;
            for k in 0..N_PARAMS {
                a[(k, k)] *= 1.0 + lambda;
            }
            let Some(ch) = a.cholesky() else {
                lambda *= 10.0;
                if lambda > 1e10 {
                    status = FitStatus::Singular;
                    break;
                }
                continue;
            };
            let mut d = ch.solve(&(-g));
            // Trust limits: 1 px laterally, 250 nm in z.
            let lat = d[0].abs().max(d[1].abs());
            if lat > 1.0 {
                d[0] /= lat;
                d[1] /= lat;
            }
            d[2] = d[2].clamp(-250.0, 250.0);
            let mut q = p;
            for k in 0..N_PARAMS {
                q[k] += d[k];
            }
            self.constrain(&mut q);
            if !q.iter().all(|v| v.is_finite()) {
                status = FitStatus::InvalidInput;
                break;
            }
            let next = self.evaluate(w, &q, true, false, s);
            let accept = next.nll.is_finite() && next.nll <= cur.nll;
            s.psf_at_fit = accept;
            if accept {
                let dec = cur.nll - next.nll;
                p = q;
                cur = next;
                free = self.free_system(&p, &cur);
                new_point = true;
                lambda = (lambda * 0.1).max(1e-9);
                if dec < self.opts.tolerance {
                    status = FitStatus::Converged;
                    break;
                }
            } else {
                lambda *= 10.0;
                let small = d[0].abs() < 1e-5 && d[1].abs() < 1e-5 && d[2].abs() < 1e-3;
                if (next.nll.is_finite() && next.nll - cur.nll < self.opts.tolerance && small)
                    || lambda > 1e10
                {
                    status = if lambda > 1e10 {
                        FitStatus::Singular
                    } else {
                        FitStatus::Converged
                    };
                    break;
                }
            }
        }
        let fit = MleFit {
            params: p,
            crlb: [f64::NAN; N_PARAMS],
            status,
            iterations: it,
            log_likelihood: f64::NAN,
            deviance: f64::NAN,
            gof_z: f64::NAN,
            shape_z: f64::NAN,
            gof_flag: false,
            searched: false,
            llr: f64::NAN,
        };
        (fit, cur)
    }

    /// Fit from a start `(x px, y px, z nm)` (photons and backgrounds are solved linearly there); falls
    /// back to a coarse z search when that fit does not converge or ends at the end of the z range.
    pub fn fit(&self, w: &JointWindows, start: (f64, f64, f64), s: &mut MleScratch) -> MleFit {
        #[cfg(target_arch = "x86_64")]
        if crate::util::simd::simd_active() {
            return crate::localize::fit::simd::joint_fit_avx2(self, w, start, s);
        }
        self.fit_impl(w, start, s)
    }

    /// The body of [`Self::fit`], inlined into each instruction-set variant (see `crate::localize::fit`'s `simd`).
    #[inline(always)]
    pub(crate) fn fit_impl(
        &self,
        w: &JointWindows,
        start: (f64, f64, f64),
        s: &mut MleScratch,
    ) -> MleFit {
        let n = w.side * w.side;
        if w.data[0].len() != n || w.data[1].len() != n {
            return self.failed(start, FitStatus::InvalidInput);
        }
        for c in 0..2 {
            if w.var_map[c].is_some_and(|m| m.len() != n)
                || w.known[c].is_some_and(|m| m.len() != n)
            {
                return self.failed(start, FitStatus::InvalidInput);
            }
        }
        if !(start.0.is_finite() && start.1.is_finite() && start.2.is_finite()) {
            return self.failed(start, FitStatus::InvalidInput);
        }
        let (zlo, zhi) = self.z_range();
        let z0 = start.2.clamp(zlo, zhi);
        self.select_mask(w, start.0, start.1, z0, s);
        self.prepare(w, s);
        let nb = self.linear_init::<true>(w, start.0, start.1, z0, s);
        let p0 = [start.0, start.1, z0, nb[0], nb[1], nb[2]];
        let (mut best, mut best_ev) = self.lm(w, p0, true, s);
        let masked = self.masks.is_some();
        let at_edge = |f: &MleFit| {
            let m = 0.25 * self.model.psf[0].dz_nm();
            f.params[2] <= zlo + m || f.params[2] >= zhi - m
        };
        if (best.status != FitStatus::Converged || at_edge(&best)) && self.opts.coarse_z_steps >= 2
        {
            // Keep the channel-1 image where the start put it; scan z (on the whole windows: the masks
            // differ between depths).
            if masked {
                for c in 0..2 {
                    full_runs(w.side, w.side, &mut s.runs[c]);
                }
                self.prepare(w, s);
            }
            let (p1, _) = self.geometry.centres(start.0, start.1, z0)[0];
            let k = self.opts.coarse_z_steps;
            let mut top: Option<(f64, [f64; N_PARAMS])> = None;
            for i in 0..k {
                let z = zlo + (zhi - zlo) * i as f64 / (k - 1) as f64;
                let (q1, _) = self.geometry.centres(start.0, start.1, z)[0];
                let (x, y) = (start.0 + p1.0 - q1.0, start.1 + p1.1 - q1.1);
                let nb = self.linear_init::<false>(w, x, y, z, s);
                let p = [x, y, z, nb[0], nb[1], nb[2]];
                let e = self.evaluate(w, &p, false, false, s).nll;
                if e.is_finite() && top.is_none_or(|t| e < t.0) {
                    top = Some((e, p));
                }
            }
            if let Some((_, p)) = top {
                // Likelihoods of both candidates on the same pixels: the whole windows when masked.
                let (e_first, f, e) = if masked {
                    let e_first = self.evaluate(w, &best.params, false, false, s).nll;
                    self.select_mask(w, p[0], p[1], p[2], s);
                    self.prepare(w, s);
                    let (f, e) = self.lm(w, p, false, s);
                    for c in 0..2 {
                        full_runs(w.side, w.side, &mut s.runs[c]);
                    }
                    self.prepare(w, s);
                    let mut e_all = self.evaluate(w, &f.params, false, false, s);
                    e_all.g = e.g;
                    e_all.h = e.h;
                    (e_first, f, e_all)
                } else {
                    let (f, e) = self.lm(w, p, false, s);
                    (best_ev.nll, f, e)
                };
                let better = match (f.status, best.status) {
                    (FitStatus::Converged, FitStatus::Converged) => e.nll < e_first,
                    (FitStatus::Converged, _) => true,
                    (_, FitStatus::Converged) => false,
                    _ => e.nll < e_first,
                };
                if masked {
                    // Back to the pixels of the chosen fit for its statistics.
                    let q = if better { p } else { p0 };
                    self.select_mask(w, q[0], q[1], q[2], s);
                    self.prepare(w, s);
                }
                if better {
                    best = f;
                    best_ev = e;
                }
                best.searched = true;
            }
            // The search overwrote the model windows (and may have changed the pixels).
            s.psf_at_fit = false;
        }
        self.finish(w, best, &best_ev, s)
    }

    fn failed(&self, start: (f64, f64, f64), status: FitStatus) -> MleFit {
        MleFit {
            params: [start.0, start.1, start.2, f64::NAN, f64::NAN, f64::NAN],
            crlb: [f64::NAN; N_PARAMS],
            status,
            iterations: 0,
            log_likelihood: f64::NAN,
            deviance: f64::NAN,
            gof_z: f64::NAN,
            shape_z: f64::NAN,
            gof_flag: false,
            searched: false,
            llr: f64::NAN,
        }
    }

    /// CRLB, log-likelihood, deviance and goodness of fit at the final parameters.
    #[inline(always)]
    fn finish(&self, w: &JointWindows, mut f: MleFit, ev: &Eval, s: &mut MleScratch) -> MleFit {
        if let Some(inv) = ev.h.try_inverse() {
            for k in 0..N_PARAMS {
                let v = inv[(k, k)];
                f.crlb[k] = if v > 0.0 { v.sqrt() } else { f64::NAN };
            }
        }
        // Model values at the fit for the deviance: the psf windows hold the last evaluation; unless that
        // was the accepted step of the fit (on these pixels), re-evaluate. After a final Newton step
        // (`MleOptions::final_step`) the accepted point is `ev.at`, not the fit: the statistics are taken
        // there and moved to the fit by the decrease the quadratic model predicts for the step `δ`,
        // `−gᵀδ − δᵀHδ/2` (≤ `final_step`; the exact change differs by third-order terms).
        let p = if s.psf_at_fit { ev.at } else { f.params };
        let gain = if p == f.params {
            0.0
        } else {
            let d = Vector6::from_fn(|k, _| f.params[k] - p[k]);
            let q = -ev.g.dot(&d) - 0.5 * d.dot(&(ev.h * d));
            if q.is_finite() {
                q.max(0.0)
            } else {
                0.0
            }
        };
        let inv_f2 = 1.0 / self.opts.excess_noise;
        // The half deviances at `p` (and the model windows there): the last evaluation's, else a new one.
        let hd = if s.psf_at_fit {
            ev.hd
        } else {
            self.evaluate(w, &p, false, false, s).hd
        };
        let (mut ll, mut dev, mut e_dev, mut v_dev) = (0.0, 0.0, 0.0, 0.0);
        // ln L₀ − ln L without the lgamma terms (they cancel).
        let mut dll0 = 0.0;
        let table = deviance_table();
        for c in 0..2 {
            let fc = self.frac(c);
            let n = s.npx[c];
            let (dd, add) = (&s.dd[c][..n], &s.add[c][..n]);
            // Mean excess over the known neighbours (d − known, as d' − add).
            let var = self.uniform_var(w, c);
            let b0 = (excess_sum(dd, add, var) / n as f64).max(1e-6);
            let nf = p[3] * fc;
            let b = p[4 + c];
            // The deviance moments from the table (one pass). In counts d = d'/F², μ/F²: the deviance is
            // 2·hd/F² (the ratio d/μ does not depend on F²), and with the data's own Σ d, Σ d ln d, Σ ln d!,
            // ln L = Σ d ln μ − μ − ln d! = −hd/F² − Σ d + Σ d ln d − Σ ln d!.
            let (e, v) = table.moments(&s.psf[c].v[..n], &s.add32[c][..n], (nf, b, inv_f2));
            e_dev += e;
            v_dev += v;
            let (sd, sdl, slf) = data_sums(dd, inv_f2);
            // Σ d ln μ − μ.
            let am = -hd[c] * inv_f2 - sd + sdl;
            // The null model: a uniform background b₀ over the known neighbours (and camera variance).
            let uniform = w.known[c].is_none() && w.var_map[c].is_none();
            let mu0_of = |k: usize| (b0 + add[k]).max(1e-9) * inv_f2;
            let l0 = if n == 0 {
                0.0
            } else if uniform {
                let mu0 = mu0_of(0);
                fastmath::ln(mu0) * sd - n as f64 * mu0
            } else {
                let vd = &mut s.logs;
                vd.clear();
                vd.extend((0..n).map(|k| {
                    let mu0 = mu0_of(k);
                    dd[k] * inv_f2 * fastmath::ln(mu0) - mu0
                }));
                lane_sum(vd)
            };
            ll += am - slf;
            dll0 += l0 - am;
            dev += 2.0 * hd[c] * inv_f2;
        }
        f.log_likelihood = ll + gain;
        f.llr = -2.0 * dll0 + 2.0 * gain;
        f.deviance = dev - 2.0 * gain;
        f.gof_z = (dev - (e_dev - N_PARAMS as f64)) / v_dev.max(1e-12).sqrt();
        // The scale test needs the model's derivatives at `p` on these pixels: the last evaluation's when
        // it was the accepted step (`ev`), else a new one (after a coarse search, rare).
        f.shape_z = if s.psf_at_fit {
            self.shape_score(w, &p, ev, s)
        } else {
            let e = self.evaluate(w, &p, true, false, s);
            self.shape_score(w, &p, &e, s)
        };
        f.gof_flag = f.gof_z > self.opts.gof_max_z || f.shape_z.abs() > self.opts.shape_max_z;
        f
    }

    /// The PSF-scale score `Z` at `p` (see [`MleFit::shape_z`], module docs; `ev` and the model windows `s.psf` with
    /// derivatives at `p` on the current pixels). The dilation `μ_s(X) = N f P(p + (X − p)/s) + b` has
    /// `∂μ/∂s = N f [(X − pₓ) ∂P/∂x + (Y − p_y) ∂P/∂y]` at `s = 1` (∂/∂x of the emitter). With the gradient
    /// `g_s` of `−ln L` in `s`, its Fisher information `I_ss` and the cross terms `I_sθ` with the fitted
    /// parameters (those held at a bound left out, as in [`Self::free_system`]), the efficient score
    /// `g* = g_s − I_sθ H⁻¹ g_θ` has variance `I* = I_ss − I_sθ H⁻¹ I_θs` under the model, whatever the
    /// fitted parameters' remaining distance from the optimum; `Z = −g*/√I*`.
    #[inline(always)]
    fn shape_score(
        &self,
        w: &JointWindows,
        p: &[f64; N_PARAMS],
        ev: &Eval,
        s: &mut MleScratch,
    ) -> f64 {
        let inv_f2 = 1.0 / self.opts.excess_noise;
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        let (mut g_s, mut i_ss) = (0.0f64, 0.0f64);
        let mut i_st = Vector6::<f64>::zeros();
        for c in 0..2 {
            let fc = self.frac(c);
            let ((px, py), jac) = centres[c];
            let nf = p[3] * fc;
            let b = p[4 + c];
            let n = s.npx[c];
            // Pixel centres relative to the image centre, in run order (the buffers only grow).
            if s.runs[c].iter().map(|r| r.len()).sum::<usize>() != n {
                return f64::NAN;
            }
            let [ox, oy] = &mut s.offsets;
            if ox.len() < n {
                ox.resize(n, 0.0);
                oy.resize(n, 0.0);
            }
            let (x0, y0) = (
                w.corner[c].0 as f64 + 0.5 - px,
                w.corner[c].1 as f64 + 0.5 - py,
            );
            let mut k = 0;
            for r in &s.runs[c] {
                let len = r.len();
                oy[k..k + len].fill((y0 + f64::from(r.row)) as f32);
                let xb = (x0 + f64::from(r.c0)) as f32;
                let dst = &mut ox[k..k + len];
                let head = len.min(RAMP.len());
                for (o, &i) in dst[..head].iter_mut().zip(&RAMP) {
                    *o = xb + i;
                }
                for (i, o) in dst.iter_mut().enumerate().skip(head) {
                    *o = xb + i as f32;
                }
                k += len;
            }
            let (gu, suu, sur) = shape_sums(
                &s.psf[c],
                [&s.dd[c], &s.add[c]],
                [&s.dd32[c], &s.add32[c]],
                [&s.offsets[0], &s.offsets[1]],
                nf,
                b,
                n,
            );
            g_s += nf * gu * inv_f2;
            i_ss += nf * nf * suu * inv_f2;
            // The chain rule of `evaluate`, times ∂μ/∂s's factor N f.
            let t = chain_rule(nf, fc, &jac);
            let idx = [0, 1, 2, 3, 4 + c];
            for i in 0..5 {
                let v: f64 = (0..5).map(|j| t[i][j] * sur[j]).sum();
                i_st[idx[i]] += v * nf * inv_f2;
            }
        }
        let (h, g) = self.free_system(p, ev);
        for (k, held) in self.held(p, ev).into_iter().enumerate() {
            if held {
                i_st[k] = 0.0;
            }
        }
        let Some(ch) = h.cholesky() else {
            return f64::NAN;
        };
        let hi = ch.solve(&i_st);
        let g_eff = g_s - hi.dot(&g);
        let i_eff = i_ss - hi.dot(&i_st);
        if i_eff > 0.0 && g_eff.is_finite() {
            -g_eff / i_eff.sqrt()
        } else {
            f64::NAN
        }
    }
}

impl JointFitter<ProfileGeometry> {
    /// The fitter of a calibration profile with options `opts` (the window is capped 2 px below the spline's
    /// sample window, see the body); `excess_noise` = the camera's EM excess-noise factor F² (None without EM gain).
    ///
    /// # Errors
    /// No spline PSF in the profile; malformed map; invalid options.
    pub fn for_profile(
        profile: &Profile,
        opts: &MleOptions,
        excess_noise: Option<f64>,
    ) -> Result<Self, MleError> {
        let model = profile.spline.clone().ok_or_else(|| {
            MleError::Profile(
                "the profile has no spline PSF (its PSF stacks are missing or cannot be interpolated)"
                    .into(),
            )
        })?;
        let (nx, ny) = model.psf[0].window_px();
        let d = *opts;
        let m = nx.min(ny);
        // The largest odd side whose pixels all lie inside the model's sample box when the window is centred
        // on the pixel holding the image centre (whose fractional offset takes up to one pixel): a window as
        // wide as the box puts an edge column outside it, where the model is 0 and the data are not (with
        // background 0 a 159 px window on a 159 px spline left 6 % of the fits at max-iterations and biased
        // the range ends; 157 px: 0.6 %; the default 61 px on the 63 px spline is this cap).
        let mut side = d.window_px.min(if m.is_multiple_of(2) {
            m - 1
        } else {
            m.saturating_sub(2)
        });
        // Nor larger than a channel region (an odd side that fits both).
        let region = profile
            .rects
            .iter()
            .map(|r| r.width.min(r.height))
            .min()
            .unwrap_or(side);
        if side > region {
            side = if region.is_multiple_of(2) {
                region.saturating_sub(1)
            } else {
                region
            };
        }
        let opts = MleOptions {
            window_px: side,
            excess_noise: excess_noise.unwrap_or(1.0),
            ..d
        };
        Self::new(model, ProfileGeometry::new(profile)?, opts)
    }

    /// Refine a localisation of the Gaussian pipeline in place with the joint MLE on the channels'
    /// photoelectron images `chan` (rows = y), uniform read-noise variance `var_e2` (e⁻²) per channel;
    /// `z_offset_nm` is added to the row's z to get calibration z (the nominal focus when z is reported
    /// relative to focus). Position, z, photons, background, uncertainties (the CRLB), `chi2` (deviance) and
    /// status are replaced: status 7 when the goodness-of-fit flag is raised, 1 at the iteration limit, the
    /// row's own code otherwise; when the MLE fails the Gaussian row is kept with status 8.
    pub fn refine(
        &self,
        l: &mut crate::io::table::Localization,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        s: &mut MleScratch,
    ) -> MleFit {
        self.refine_with(l, chan, var_e2, z_offset_nm, None, s)
    }

    /// Refine all localisations of one frame (as [`Self::refine`]) and refit them with their neighbours
    /// known: [`Self::begin_frame`] then [`Self::neighbour_refits`] (see there; `keep` as in
    /// `begin_frame`). Returns the refits done and skipped. Allocation-free once the scratch has grown to
    /// the frame's size.
    pub fn refine_frame(
        &self,
        locs: &mut Vec<crate::io::table::Localization>,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        keep: impl FnMut(usize, &crate::io::table::Localization, &MleFit) -> Option<bool>,
        s: &mut MleScratch,
    ) -> [usize; 2] {
        self.begin_frame(locs, chan, var_e2, z_offset_nm, false, keep, s);
        self.neighbour_refits(locs, chan, var_e2, z_offset_nm, s)
    }

    /// First stage of a frame: refine all its localisations (as [`Self::refine`]), then
    /// `keep(index, refined row, fit)` removes a row (`None`; it is not a neighbour below), keeps it
    /// (`Some(true)`) or keeps it tentatively (`Some(false)`: refitted by [`Self::neighbour_refits`], but
    /// never a neighbour of the others). The trusted fits' images are summed into the frame's canvas (each
    /// fit's image evaluated once) when neighbour refits will follow; with `model` always, and the
    /// tentative rows' images too: [`MleScratch::frame_model`] is then the model of every fitted row (for
    /// residual detection and [`Self::add_frame_row`]) until [`Self::neighbour_refits`], which takes the
    /// tentative images out again. [`MleScratch::last_fits`] holds one fit per remaining row.
    #[allow(clippy::too_many_arguments)]
    pub fn begin_frame(
        &self,
        locs: &mut Vec<crate::io::table::Localization>,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        model: bool,
        mut keep: impl FnMut(usize, &crate::io::table::Localization, &MleFit) -> Option<bool>,
        s: &mut MleScratch,
    ) {
        self.clear_model(chan, s);
        let mut rows = std::mem::take(&mut s.rows);
        let mut fits = std::mem::take(&mut s.fits);
        let mut trusted = std::mem::take(&mut s.trusted);
        trusted.clear();
        rows.clear();
        rows.extend_from_slice(locs);
        fits.clear();
        for l in locs.iter_mut() {
            let f = self.refine_with(l, chan, var_e2, z_offset_nm, None, s);
            fits.push(f);
        }
        // Drop rejected rows (order kept) before they can act as neighbours.
        let mut kept = 0;
        for i in 0..locs.len() {
            if let Some(t) = keep(i, &locs[i], &fits[i]) {
                trusted.push(t);
                locs.swap(kept, i);
                rows.swap(kept, i);
                fits.swap(kept, i);
                kept += 1;
            }
        }
        locs.truncate(kept);
        rows.truncate(kept);
        fits.truncate(kept);
        if model || (self.opts.neighbour_passes > 0 && locs.len() > 1) {
            // The known term of a refit is the sum of the other trusted fits' images: kept as one canvas
            // per channel region (each fit's image evaluated once, then only after its own refit) instead
            // of evaluating every neighbour on every window (quadratic in the emitters per frame).
            // The canvas is all zeros between frames: only the rectangles images were added to are cleared
            // at the end (not the whole region, which can be much larger than the emitters' boxes).
            let mut canvas = std::mem::take(&mut s.canvas);
            let mut images = std::mem::take(&mut s.images);
            let mut touched = std::mem::take(&mut s.touched);
            touched.clear();
            Self::size_canvas(&mut canvas, &mut s.canvas_dims, chan);
            images.resize_with(locs.len().max(images.len()), FitImage::default);
            for i in 0..locs.len() {
                if (trusted[i] || model) && fit_ok(&fits[i]) {
                    self.fit_image(&fits[i], chan, &mut images[i], s);
                    images[i].add_to(&mut canvas, chan, 1.0);
                    touched.push(images[i].rect);
                }
            }
            s.canvas = canvas;
            s.images = images;
            s.touched = touched;
            s.model_kept = true;
            s.tentative_in_model = model;
        }
        s.rows = rows;
        s.fits = fits;
        s.trusted = trusted;
    }

    /// Second stage of a frame ([`Self::begin_frame`], then any [`Self::add_frame_row`]):
    /// `neighbour_passes` times, refit each row with the fitted images of the trusted others (those whose
    /// model window reaches its fit windows) added to the model as known expected counts: a neighbour's
    /// tails inside the window are then explained instead of biasing the fit and inflating its goodness of
    /// fit. A refit that fails keeps the previous pass's result; a refit whose neighbours' counts could not
    /// move the fit (`Σ k²/μ` over its windows below 1e-3, see `known_is_negligible`) is skipped. `locs`
    /// must be aligned with the stage's rows. Returns the refits done and skipped; the frame's model is
    /// dropped afterwards. [`MleScratch::last_fits`] then holds one fit per row.
    pub fn neighbour_refits(
        &self,
        locs: &mut [crate::io::table::Localization],
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        s: &mut MleScratch,
    ) -> [usize; 2] {
        let mut refits = [0usize; 2];
        let n = locs.len().min(s.fits.len());
        if !s.model_kept {
            return refits;
        }
        let pix = self.geometry.pixel_nm;
        let passes = if n > 1 { self.opts.neighbour_passes } else { 0 };
        let mut canvas = std::mem::take(&mut s.canvas);
        let mut images = std::mem::take(&mut s.images);
        let mut touched = std::mem::take(&mut s.touched);
        let rows = std::mem::take(&mut s.rows);
        let mut fits = std::mem::take(&mut s.fits);
        let trusted = std::mem::take(&mut s.trusted);
        if s.tentative_in_model {
            // The tentative rows explained the residual; they are not neighbours of the others.
            for i in 0..n {
                if !trusted[i] && fit_ok(&fits[i]) {
                    images[i].add_to(&mut canvas, chan, -1.0);
                }
            }
        }
        let mut reads = std::mem::take(&mut s.reads);
        for pass in 0..passes {
            // In the last pass the canvas is kept only where the rows still to be refitted read it.
            let last = pass + 1 == passes;
            if last {
                reads.windows.clear();
                for i in 0..n {
                    let w = self.read_windows(&rows[i], &fits[i], trusted[i], chan, z_offset_nm);
                    reads.windows.push(w);
                }
            }
            // `images[i]` added to (sign 1) or taken from the canvas: in the last pass only where rows
            // `from..` read it.
            let update = |canvas: &mut [Vec<f32>; 2],
                          reads: &mut CanvasReads,
                          img: &FitImage,
                          sign: f32,
                          from: usize| {
                if last {
                    for c in 0..2 {
                        reads.runs_for(from, c, img.rect[c], self.opts.window_px);
                        img.add_runs_to(canvas, chan, sign, c, &reads.runs);
                    }
                } else {
                    img.add_to(canvas, chan, sign);
                }
            };
            for i in 0..n {
                let own = trusted[i] && fit_ok(&fits[i]);
                if own {
                    update(&mut canvas, &mut reads, &images[i], -1.0, i);
                }
                if own && self.known_is_negligible(&fits[i], &images[i], &canvas, chan) {
                    // The neighbours cannot move this fit: keep it (its image is unchanged).
                    update(&mut canvas, &mut reads, &images[i], 1.0, i + 1);
                    refits[1] += 1;
                    continue;
                }
                let mut l = rows[i].clone();
                if fit_ok(&fits[i]) {
                    let p = fits[i].params;
                    l.x_nm = p[0] * pix;
                    l.y_nm = p[1] * pix;
                    l.z_nm = p[2] - z_offset_nm;
                }
                let f = self.refine_with(&mut l, chan, var_e2, z_offset_nm, Some(&canvas), s);
                refits[0] += 1;
                let accepted = fit_ok(&f) || !fit_ok(&fits[i]);
                if accepted {
                    locs[i] = l;
                    fits[i] = f;
                }
                if trusted[i] && fit_ok(&fits[i]) {
                    if last && (accepted || !own) {
                        // The new image is not kept: nothing reads it after this pass.
                        self.add_image_for_reads(
                            &fits[i],
                            chan,
                            &mut canvas,
                            &mut reads,
                            i + 1,
                            &mut touched,
                            &mut s.spline,
                        );
                    } else {
                        if accepted || !own {
                            self.fit_image(&fits[i], chan, &mut images[i], s);
                            touched.push(images[i].rect);
                        }
                        update(&mut canvas, &mut reads, &images[i], 1.0, i + 1);
                    }
                }
            }
        }
        s.reads = reads;
        s.canvas = canvas;
        s.images = images;
        s.touched = touched;
        s.rows = rows;
        s.fits = fits;
        s.trusted = trusted;
        Self::clear_touched(s);
        refits
    }

    /// Give each channel's canvas the size of its region in `chan`, all zeros where it is new.
    fn size_canvas(
        canvas: &mut [Vec<f32>; 2],
        dims: &mut [(usize, usize); 2],
        chan: &[ndarray::Array2<f32>; 2],
    ) {
        for c in 0..2 {
            let d = chan[c].dim();
            if dims[c] != d || canvas[c].len() != d.0 * d.1 {
                canvas[c].clear();
                canvas[c].resize(d.0 * d.1, 0.0);
                dims[c] = d;
            }
        }
    }

    /// Zero the rectangles of the canvas written since it was last cleared (the whole canvas when they add
    /// up to more: in a crowded frame the images overlap many times over).
    fn clear_touched(s: &mut MleScratch) {
        for c in 0..2 {
            let area: usize = s.touched.iter().map(|r| r[c].2 * r[c].3).sum();
            if area >= s.canvas[c].len() {
                s.canvas[c].fill(0.0);
                for r in &mut s.touched {
                    r[c] = (0, 0, 0, 0);
                }
            }
        }
        for rect in &s.touched {
            for c in 0..2 {
                let (c0, r0, bw, bh) = rect[c];
                let w = s.canvas_dims[c].1;
                for r in r0..r0 + bh {
                    s.canvas[c][r * w + c0..r * w + c0 + bw].fill(0.0);
                }
            }
        }
        s.touched.clear();
        s.model_kept = false;
        s.tentative_in_model = false;
    }

    /// Drop the frame model of [`Self::begin_frame`] (the canvas back to zeros; `chan` gives the
    /// regions' sizes).
    pub fn clear_model(&self, chan: &[ndarray::Array2<f32>; 2], s: &mut MleScratch) {
        let same = (0..2).all(|c| s.canvas_dims[c] == chan[c].dim());
        if same {
            Self::clear_touched(s);
        } else {
            s.touched.clear();
            s.model_kept = false;
            s.tentative_in_model = false;
            Self::size_canvas(&mut s.canvas, &mut s.canvas_dims, chan);
            for c in 0..2 {
                s.canvas[c].fill(0.0);
            }
        }
    }

    /// Add one more emitter to the frame (residual detection), between [`Self::begin_frame`] and
    /// [`Self::neighbour_refits`]: `l` (the start) is fitted with the frame's model as known counts; when
    /// `accept(row, fit)` holds, its image joins the model, it becomes a trusted row of the frame (after
    /// the others; the caller appends `l` to its rows likewise) and its fit is returned (`l` updated).
    /// `None` (nothing changed) when rejected or without a frame model.
    #[allow(clippy::too_many_arguments)]
    pub fn add_frame_row(
        &self,
        l: &mut crate::io::table::Localization,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        accept: impl Fn(&crate::io::table::Localization, &MleFit) -> bool,
        s: &mut MleScratch,
    ) -> Option<MleFit> {
        if !s.model_kept {
            return None;
        }
        let mut canvas = std::mem::take(&mut s.canvas);
        let f = self.refine_with(l, chan, var_e2, z_offset_nm, Some(&canvas), s);
        if fit_ok(&f) && accept(l, &f) {
            let n = s.fits.len();
            let mut images = std::mem::take(&mut s.images);
            images.resize_with(images.len().max(n + 1), FitImage::default);
            self.fit_image(&f, chan, &mut images[n], s);
            images[n].add_to(&mut canvas, chan, 1.0);
            s.touched.push(images[n].rect);
            s.images = images;
            s.rows.push(l.clone());
            s.fits.push(f);
            s.trusted.push(true);
            s.canvas = canvas;
            Some(f)
        } else {
            s.canvas = canvas;
            None
        }
    }

    /// Whether the other fits' images `canvas` (the refitted one taken out) are too faint in fit `f`'s windows
    /// to move it: `Σ k²/μ` over both windows (k the known counts, μ = the fit's own image `own` +
    /// background + k) below [`NEGLIGIBLE_KNOWN`]. That sum bounds the Fisher-metric length of the shift
    /// of the estimate caused by adding the known term (the projection of `k/√μ` onto the span of the
    /// model's derivatives `∂μ/√μ` is no longer than `k/√μ`), so the refit would move no parameter by
    /// more than `√NEGLIGIBLE_KNOWN` ≈ 0.03 of its CRLB.
    fn known_is_negligible(
        &self,
        f: &MleFit,
        own: &FitImage,
        canvas: &[Vec<f32>; 2],
        chan: &[ndarray::Array2<f32>; 2],
    ) -> bool {
        let side = self.opts.window_px;
        let p = f.params;
        let mut q = 0.0;
        for c in 0..2 {
            let (h, w) = chan[c].dim();
            let Some((wc, wr)) = self.window_corner(c, p[0], p[1], p[2], w, h) else {
                return false;
            };
            let (wc, wr) = (wc as usize, wr as usize);
            let (oc, or, ow, oh) = own.rect[c];
            let b = p[4 + c].max(1e-6);
            for r in wr..wr + side {
                let row = &canvas[c][r * w + wc..r * w + wc + side];
                let inside = r >= or && r < or + oh;
                for (j, &k) in row.iter().enumerate() {
                    let k = f64::from(k.max(0.0));
                    if k == 0.0 {
                        continue;
                    }
                    let col = wc + j;
                    let m = if inside && col >= oc && col < oc + ow {
                        f64::from(own.v[c][(r - or) * ow + col - oc] * own.scale[c])
                    } else {
                        0.0
                    };
                    q += k * k / (m + b + k);
                }
                // The sum only grows: stop at the first row that reaches the limit (in a dense frame
                // that is within the first rows).
                if q >= NEGLIGIBLE_KNOWN {
                    return false;
                }
            }
        }
        true
    }

    /// The image (photons × PSF, no background) of fit `f` over the part of each channel region of `chan`
    /// that its model reaches (the pixels whose spline stencil lies inside the sample box, around the
    /// predicted image centre), into `out`. The PSF is evaluated straight into the image's buffers and
    /// scaled where the image is used (no copy, no zero-filled margin).
    fn fit_image(
        &self,
        f: &MleFit,
        chan: &[ndarray::Array2<f32>; 2],
        out: &mut FitImage,
        s: &mut MleScratch,
    ) {
        let p = f.params;
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        for c in 0..2 {
            // (The buffer keeps its length: most images have the same size, so that evaluating into it
            // needs no zero fill.)
            out.rect[c] = (0, 0, 0, 0);
            let ((px, py), _) = centres[c];
            let Some((c0, r0, bw, bh)) = self.image_rect(c, px, py, chan) else {
                continue;
            };
            let mut win = crate::profile::spline::PsfWindow {
                v: std::mem::take(&mut out.v[c]),
                ..Default::default()
            };
            self.model.psf[c].eval_values(
                px,
                py,
                p[2],
                c0 as i64,
                r0 as i64,
                bw,
                bh,
                &mut win,
                &mut s.spline,
            );
            win.v.truncate(bw * bh);
            out.v[c] = win.v;
            out.scale[c] = (p[3] * self.frac(c)) as f32;
            out.rect[c] = (c0, r0, bw, bh);
        }
    }

    /// The rectangle (first column, first row, width, height; px in channel `c`'s region of `chan`) that the
    /// model of an emitter imaged at `(px, py)` reaches: the pixels whose spline stencil lies inside the
    /// sample box (elsewhere the model is 0). `None` when it misses the region.
    fn image_rect(
        &self,
        c: usize,
        px: f64,
        py: f64,
        chan: &[ndarray::Array2<f32>; 2],
    ) -> Option<(usize, usize, usize, usize)> {
        let (nx, ny) = self.model.psf[c].window_px();
        let (oy, ox) = self.model.psf[c].origin_px();
        let (h, w) = chan[c].dim();
        // Pixel q has sample coordinate q − px + ox (see `SplinePsf::eval_runs_inline`), whose
        // stencil lies inside the box when 0 ≤ q + ⌊ox − px⌋ ≤ n − 2.
        let (fx, fy) = ((ox - px).floor(), (oy - py).floor());
        if !(fx.is_finite() && fy.is_finite()) {
            return None;
        }
        let clip = |a: f64, n: usize| a.clamp(0.0, n as f64) as usize;
        let (c0, c1) = (clip(-fx, w), clip(nx as f64 - 1.0 - fx, w));
        let (r0, r1) = (clip(-fy, h), clip(ny as f64 - 1.0 - fy, h));
        (c0 < c1 && r0 < r1).then_some((c0, r0, c1 - c0, r1 - r0))
    }

    /// Fit `f`'s image added to `canvas` only where rows `from..` of the last neighbour pass read it
    /// (`reads`, see [`CanvasReads`]); the rectangles written are appended to `touched`.
    #[allow(clippy::too_many_arguments)]
    fn add_image_for_reads(
        &self,
        f: &MleFit,
        chan: &[ndarray::Array2<f32>; 2],
        canvas: &mut [Vec<f32>; 2],
        reads: &mut CanvasReads,
        from: usize,
        touched: &mut Vec<[(usize, usize, usize, usize); 2]>,
        spline: &mut SplineScratch,
    ) {
        let p = f.params;
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        let mut written = [(0, 0, 0, 0); 2];
        for c in 0..2 {
            let ((px, py), _) = centres[c];
            let Some(rect) = self.image_rect(c, px, py, chan) else {
                continue;
            };
            reads.runs_for(from, c, rect, self.opts.window_px);
            if reads.runs.is_empty() {
                continue;
            }
            let (c0, r0, bw, bh) = rect;
            self.model.psf[c].eval_values_runs(
                px,
                py,
                p[2],
                c0 as i64,
                r0 as i64,
                bw,
                bh,
                &reads.runs,
                &mut reads.vals,
                spline,
            );
            let w = chan[c].dim().1;
            let k = (p[3] * self.frac(c)) as f32;
            let mut at = 0;
            for run in &reads.runs {
                let (a, e) = (run.c0 as usize, run.c1 as usize);
                let o = (r0 + run.row as usize) * w + c0;
                for (d, &v) in canvas[c][o + a..o + e]
                    .iter_mut()
                    .zip(&reads.vals.v[at..at + e - a])
                {
                    *d += k * v;
                }
                at += e - a;
            }
            written[c] = reads.runs_rect(rect);
        }
        if written.iter().any(|r| r.2 > 0) {
            touched.push(written);
        }
    }

    /// The windows (per channel, up to two corners) that a neighbour refit of the row with Gaussian row
    /// `row` and last fit `fit` reads from the canvas: its start's (as [`Self::refine_with`] derives it)
    /// and, for a `trusted` fit, the fit's own ([`Self::known_is_negligible`]).
    fn read_windows(
        &self,
        row: &crate::io::table::Localization,
        fit: &MleFit,
        trusted: bool,
        chan: &[ndarray::Array2<f32>; 2],
        z_offset_nm: f64,
    ) -> RowReads {
        let pix = self.geometry.pixel_nm;
        let ok = fit_ok(fit);
        let p = fit.params;
        let (x_nm, y_nm, z_nm) = if ok {
            (p[0] * pix, p[1] * pix, p[2] - z_offset_nm)
        } else {
            (row.x_nm, row.y_nm, row.z_nm)
        };
        let start = (x_nm / pix, y_nm / pix, z_nm + z_offset_nm);
        std::array::from_fn(|c| {
            let (h, w) = chan[c].dim();
            let corner = |x: f64, y: f64, z: f64| {
                self.window_corner(c, x, y, z, w, h)
                    .map(|(a, b)| (a as usize, b as usize))
            };
            let a = corner(start.0, start.1, start.2);
            let b = if trusted && ok {
                corner(p[0], p[1], p[2]).filter(|&b| Some(b) != a)
            } else {
                None
            };
            [a, b]
        })
    }

    fn refine_with(
        &self,
        l: &mut crate::io::table::Localization,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        canvas: Option<&[Vec<f32>; 2]>,
        s: &mut MleScratch,
    ) -> MleFit {
        let pix = self.geometry.pixel_nm;
        let start = (l.x_nm / pix, l.y_nm / pix, l.z_nm + z_offset_nm);
        let side = self.opts.window_px;
        let mut corner = [(0i64, 0i64); 2];
        let mut bufs = std::mem::take(&mut s.win);
        for c in 0..2 {
            let (h, w) = chan[c].dim();
            let Some(cr) = self.window_corner(c, start.0, start.1, start.2, w, h) else {
                s.win = bufs;
                l.status = 8;
                return self.failed(start, FitStatus::OutOfWindow);
            };
            corner[c] = cr;
            bufs[c].clear();
            let (c0, r0) = (cr.0 as usize, cr.1 as usize);
            for r in r0..r0 + side {
                let row = chan[c].row(r);
                match row.as_slice() {
                    Some(px) => bufs[c].extend_from_slice(&px[c0..c0 + side]),
                    None => bufs[c].extend((c0..c0 + side).map(|q| row[q])),
                }
            }
        }
        let mut known = std::mem::take(&mut s.known);
        let mut have_known = false;
        if let Some(cv) = canvas {
            for c in 0..2 {
                let w = chan[c].dim().1;
                let (c0, r0) = (corner[c].0 as usize, corner[c].1 as usize);
                known[c].clear();
                for r in 0..side {
                    let o = (r0 + r) * w + c0;
                    // The canvas minus the refitted emitter's own image can round below 0.
                    known[c].extend(cv[c][o..o + side].iter().map(|&v| v.max(0.0)));
                }
                have_known |= known[c].iter().any(|&v| v > 0.0);
            }
        }
        let f = {
            let win = JointWindows {
                data: [&bufs[0], &bufs[1]],
                var_map: [None, None],
                var_e2,
                known: if have_known {
                    [Some(&known[0][..]), Some(&known[1][..])]
                } else {
                    [None, None]
                },
                corner,
                side,
            };
            self.fit(&win, start, s)
        };
        s.win = bufs;
        s.known = known;
        match f.status {
            FitStatus::Converged | FitStatus::MaxIterations => {
                let p = f.params;
                l.x_nm = p[0] * pix;
                l.y_nm = p[1] * pix;
                l.z_nm = p[2] - z_offset_nm;
                l.intensity = p[3];
                l.offset = 0.5 * (p[4] + p[5]);
                l.chi2 = f.deviance;
                let (ux, uy) = (f.crlb[0] * pix, f.crlb[1] * pix);
                l.uncertainty_x_nm = ux;
                l.uncertainty_y_nm = uy;
                l.uncertainty_xy_nm = (0.5 * (ux * ux + uy * uy)).sqrt();
                l.uncertainty_z_nm = f.crlb[2];
                if f.gof_flag {
                    l.status = 7;
                } else if f.status == FitStatus::MaxIterations {
                    l.status = 1;
                } else if l.status == 5 || l.status == 1 {
                    // The disparity was outside the table (or a Gaussian fit hit its limit) but the MLE
                    // converged inside the model's range.
                    l.status = 0;
                }
            }
            _ => l.status = 8,
        }
        f
    }
}

/// Four lanes of `f64`: the per-pixel sums below are written as operations on these (each a 4-wide
/// vector instruction after inlining), because LLVM's loop vectoriser does not reorder floating-point
/// reductions and its SLP vectoriser only packs small, fully unrolled bodies (a fused per-pixel loop with
/// lane arrays stayed scalar, measured).
type F4 = [f64; 4];

/// Lane-wise `acc += a`.
#[inline(always)]
fn add4(acc: &mut F4, a: F4) {
    for l in 0..4 {
        acc[l] += a[l];
    }
}

/// Sum of the lanes (fixed order).
#[inline(always)]
fn hsum4(x: F4) -> f64 {
    (x[0] + x[2]) + (x[1] + x[3])
}

/// Floor of `d'/μ` inside the logarithm of [`half_dev32`] (so that `d' = 0` gives `0 · ln(floor) = 0`).
const HALF_DEV_TINY: f32 = 1e-30;

/// One pixel's half Poisson deviance `μ − d' + d' ln(d'/μ)` in `f32` (`w` = 1/μ): the objective's
/// per-pixel term. It differs from `μ − d' ln μ` by `d' ln d' − d'`, a constant of the data, so fits and
/// likelihood-ratio comparisons are unchanged; but its terms are ≈ 0.5 instead of ≈ d' ln d', so single
/// precision (8 lanes, no division in the logarithm) keeps the sums within ≈ 1e-4 where they are compared
/// at 1e-3 (`d'·w` carries ≤ 1 ulp: an absolute error ≤ 1.2e-7 · d' per term, random across pixels).
#[inline(always)]
fn half_dev32(mu: f32, d: f32, w: f32) -> f32 {
    (mu - d) + d * fastmath::ln_f32((d * w).max(HALF_DEV_TINY))
}

/// [`half_dev32`] in `f64` (the pixels after the last whole 8-pixel chunk).
#[inline(always)]
fn half_dev64(mu: f64, d: f64, w: f64) -> f64 {
    (mu - d) + d * fastmath::ln((d * w).max(1e-300))
}

/// The objective of one channel without derivatives: `Σ μ − d' + d' ln(d'/μ)`, `μ = max(nf·v + b + add,
/// 1e-9)`, summed exactly as [`fisher_sums`] sums it (the same terms into the same lanes: equal bit for bit).
#[inline(always)]
fn nll_sum(v: &[f32], [dd, add]: [&[f64]; 2], [dd32, add32]: [&[f32]; 2], nf: f64, b: f64) -> f64 {
    let n = v
        .len()
        .min(dd.len())
        .min(add.len())
        .min(dd32.len())
        .min(add32.len());
    let (nf32, b32) = (nf as f32, b as f32);
    let mut acc = [0.0f64; 4];
    let m = n / 8;
    let (vc, dc, ac) = (
        &v.as_chunks::<8>().0[..m],
        &dd32.as_chunks::<8>().0[..m],
        &add32.as_chunks::<8>().0[..m],
    );
    for ((v, d), a) in vc.iter().zip(dc).zip(ac) {
        let mut t = [0.0f32; 8];
        for l in 0..8 {
            let mu = (nf32 * v[l] + b32 + a[l]).max(1e-9);
            t[l] = half_dev32(mu, d[l], 1.0 / mu);
        }
        for half in 0..2 {
            for l in 0..4 {
                acc[l] += f64::from(t[4 * half + l]);
            }
        }
    }
    for k in 8 * m..n {
        let mu = (nf * f64::from(v[k]) + b + add[k]).max(1e-9);
        acc[0] += half_dev64(mu, dd[k], 1.0 / mu);
    }
    hsum4(acc)
}

/// Eight lanes of `f32` (one AVX2 register): the gradient and Fisher sums of [`fisher_sums`].
type F8 = [f32; 8];

/// Lane-wise `a·b`.
#[inline(always)]
fn mul8(a: F8, b: F8) -> F8 {
    let mut o = [0.0; 8];
    for l in 0..8 {
        o[l] = a[l] * b[l];
    }
    o
}

/// Lane-wise `acc += a·b`.
#[inline(always)]
fn mac8(acc: &mut F8, a: F8, b: F8) {
    for l in 0..8 {
        acc[l] += a[l] * b[l];
    }
}

/// Lane-wise `acc += a`.
#[inline(always)]
fn add8(acc: &mut F8, a: F8) {
    for l in 0..8 {
        acc[l] += a[l];
    }
}

/// Sum of the lanes in `f64` (fixed order).
#[inline(always)]
fn hsum8(x: F8) -> f64 {
    let x = x.map(f64::from);
    ((x[0] + x[4]) + (x[2] + x[6])) + ((x[1] + x[5]) + (x[3] + x[7]))
}

/// One channel's objective `Σ μ − d' + d' ln(d'/μ)` (see [`half_dev32`]), `G = Σ (1 − d'/μ) r` and the
/// upper triangle (row by row) of `S = Σ r rᵀ/μ` for `r = (∂P/∂x, ∂P/∂y, ∂P/∂z, P, 1)` over the first `n` pixels (see
/// [`JointFitter::evaluate`]), in 8-pixel chunks, then the tail (< 8 pixels) in `f64`; the AVX2 kernel
/// ([`fisher_chunks_avx2`]) when the CPU has it, with bit-identical results.
///
/// The objective's terms in `f32` (≈ 0.5 each), summed in `f64` lanes (the fit compares values that differ
/// by 1e-3); `G` and `S` in `f32` lanes (8 per AVX2 instruction): each lane sums ≈ n/8 terms, so the relative
/// rounding of `S` is ≈ 1e-6 and that of `G` ≈ 1e-7·√n of its noise scale `√S`, below 1e-4 σ for the
/// step and the CRLB.
#[inline(always)]
fn fisher_sums(
    ps: &PsfWindow,
    dd: [&[f64]; 2],
    dd32: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> (f64, [f64; 5], [f64; 15]) {
    #[cfg(target_arch = "x86_64")]
    if crate::util::simd::simd_active() {
        #[allow(unsafe_code)]
        // SAFETY: `simd_active()` is true only on CPUs with AVX2 and FMA.
        let lanes = unsafe { fisher_chunks_avx2(ps, dd32, nf, b, n) };
        return fisher_tail(ps, dd, nf, b, n, lanes);
    }
    let lanes = fisher_chunks(ps, dd32, nf, b, n);
    fisher_tail(ps, dd, nf, b, n, lanes)
}

/// Lane accumulators of [`fisher_sums`] over its whole 8-pixel chunks: the objective (4 × f64), `G`
/// (5 × 8 f32) and `S` (15 × 8 f32).
type FisherLanes = ([f64; 4], [F8; 5], [F8; 15]);

/// The chunks of [`fisher_sums`], portable (the lane arrays vectorise partly).
#[inline(always)]
fn fisher_chunks(
    ps: &PsfWindow,
    [dd32, add32]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> FisherLanes {
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let (dd32, add32) = (&dd32[..n], &add32[..n]);
    let mut nll = [0.0f64; 4];
    let mut g = [[0.0f32; 8]; 5];
    let mut h = [[0.0f32; 8]; 15];
    let (vc, _) = v.as_chunks::<8>();
    let m = vc.len();
    let (xc, yc, zc) = (
        &vx.as_chunks::<8>().0[..m],
        &vy.as_chunks::<8>().0[..m],
        &vz.as_chunks::<8>().0[..m],
    );
    let (dc32, ac32) = (
        &dd32.as_chunks::<8>().0[..m],
        &add32.as_chunks::<8>().0[..m],
    );
    let (nf32, b32) = (nf as f32, b as f32);
    for j in 0..m {
        let (v, x, y, z) = (vc[j], xc[j], yc[j], zc[j]);
        let (d32, a32) = (dc32[j], ac32[j]);
        let mut w = [0.0f32; 8];
        let mut gi = [0.0f32; 8];
        let mut t = [0.0f32; 8];
        for l in 0..8 {
            let mu = (nf32 * v[l] + b32 + a32[l]).max(1e-9);
            w[l] = 1.0 / mu;
            gi[l] = 1.0 - d32[l] * w[l];
            t[l] = half_dev32(mu, d32[l], w[l]);
        }
        for half in 0..2 {
            for l in 0..4 {
                nll[l] += f64::from(t[4 * half + l]);
            }
        }
        mac8(&mut g[0], gi, x);
        mac8(&mut g[1], gi, y);
        mac8(&mut g[2], gi, z);
        mac8(&mut g[3], gi, v);
        add8(&mut g[4], gi);
        let (wx, wy, wz, wv) = (mul8(w, x), mul8(w, y), mul8(w, z), mul8(w, v));
        mac8(&mut h[0], wx, x);
        mac8(&mut h[1], wx, y);
        mac8(&mut h[2], wx, z);
        mac8(&mut h[3], wx, v);
        add8(&mut h[4], wx);
        mac8(&mut h[5], wy, y);
        mac8(&mut h[6], wy, z);
        mac8(&mut h[7], wy, v);
        add8(&mut h[8], wy);
        mac8(&mut h[9], wz, z);
        mac8(&mut h[10], wz, v);
        add8(&mut h[11], wz);
        mac8(&mut h[12], wv, v);
        add8(&mut h[13], wv);
        add8(&mut h[14], w);
    }
    (nll, g, h)
}

/// [`fisher_chunks`] with AVX2 intrinsics, written by hand because the compiler's vectorisation of the
/// portable lane arrays (then mixed `f64`/`f32` with the inlined `f64` `ln`) came out as 2-lane and scalar
/// code with shuffles (≈ 20 cycles per pixel, a third of a fit). The same operations in the same order on the same
/// lanes, without fused multiply–adds: the lanes equal the portable ones bit for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
fn fisher_chunks_avx2(
    ps: &PsfWindow,
    [dd32, add32]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> FisherLanes {
    use std::arch::x86_64::*;
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let (dd32, add32) = (&dd32[..n], &add32[..n]);
    let m = n / 8;
    let mut nll = _mm256_setzero_pd();
    let mut g = [_mm256_setzero_ps(); 5];
    let mut h = [_mm256_setzero_ps(); 15];
    let (nf8, b8) = (_mm256_set1_ps(nf as f32), _mm256_set1_ps(b as f32));
    let (one8, tiny8) = (_mm256_set1_ps(1.0), _mm256_set1_ps(HALF_DEV_TINY));
    let mac =
        |acc: &mut __m256, a: __m256, b: __m256| *acc = _mm256_add_ps(*acc, _mm256_mul_ps(a, b));
    for j in 0..m {
        let o = 8 * j;
        // SAFETY: o + 8 ≤ 8·m ≤ n, and every slice has length n (sliced above).
        let (v8, x8, y8, z8, d8, a8) = unsafe {
            (
                _mm256_loadu_ps(v.as_ptr().add(o)),
                _mm256_loadu_ps(vx.as_ptr().add(o)),
                _mm256_loadu_ps(vy.as_ptr().add(o)),
                _mm256_loadu_ps(vz.as_ptr().add(o)),
                _mm256_loadu_ps(dd32.as_ptr().add(o)),
                _mm256_loadu_ps(add32.as_ptr().add(o)),
            )
        };
        let (mu8, w, dw) = weights8(v8, a8, d8, nf8, b8);
        let gi = _mm256_sub_ps(one8, dw);
        // The half-deviance terms (see `half_dev32`), summed in f64.
        let t = _mm256_add_ps(
            _mm256_sub_ps(mu8, d8),
            _mm256_mul_ps(d8, fastmath::ln_f32_avx2(_mm256_max_ps(dw, tiny8))),
        );
        nll = _mm256_add_pd(nll, _mm256_cvtps_pd(_mm256_castps256_ps128(t)));
        nll = _mm256_add_pd(nll, _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(t)));
        mac(&mut g[0], gi, x8);
        mac(&mut g[1], gi, y8);
        mac(&mut g[2], gi, z8);
        mac(&mut g[3], gi, v8);
        g[4] = _mm256_add_ps(g[4], gi);
        let (wx, wy, wz, wv) = (
            _mm256_mul_ps(w, x8),
            _mm256_mul_ps(w, y8),
            _mm256_mul_ps(w, z8),
            _mm256_mul_ps(w, v8),
        );
        mac(&mut h[0], wx, x8);
        mac(&mut h[1], wx, y8);
        mac(&mut h[2], wx, z8);
        mac(&mut h[3], wx, v8);
        h[4] = _mm256_add_ps(h[4], wx);
        mac(&mut h[5], wy, y8);
        mac(&mut h[6], wy, z8);
        mac(&mut h[7], wy, v8);
        h[8] = _mm256_add_ps(h[8], wy);
        mac(&mut h[9], wz, z8);
        mac(&mut h[10], wz, v8);
        h[11] = _mm256_add_ps(h[11], wz);
        mac(&mut h[12], wv, v8);
        h[13] = _mm256_add_ps(h[13], wv);
        h[14] = _mm256_add_ps(h[14], w);
    }
    let mut out: FisherLanes = ([0.0; 4], [[0.0; 8]; 5], [[0.0; 8]; 15]);
    // SAFETY: each destination is an array of exactly the stored lanes (4 f64, 8 f32).
    unsafe {
        _mm256_storeu_pd(out.0.as_mut_ptr(), nll);
        for (o, x) in out.1.iter_mut().zip(&g) {
            _mm256_storeu_ps(o.as_mut_ptr(), *x);
        }
        for (o, x) in out.2.iter_mut().zip(&h) {
            _mm256_storeu_ps(o.as_mut_ptr(), *x);
        }
    }
    out
}

/// One 8-pixel chunk's model `μ = max(nf·v + b + a, 1e-9)`, weight `w = 1/μ` and `d'·w` (the AVX2 kernels
/// [`fisher_chunks_avx2`] and [`shape_chunks_avx2`]; the portable loops do the same per lane).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn weights8(
    v8: std::arch::x86_64::__m256,
    a8: std::arch::x86_64::__m256,
    d8: std::arch::x86_64::__m256,
    nf8: std::arch::x86_64::__m256,
    b8: std::arch::x86_64::__m256,
) -> (
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
    std::arch::x86_64::__m256,
) {
    use std::arch::x86_64::*;
    let mu8 = _mm256_max_ps(
        _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(nf8, v8), b8), a8),
        _mm256_set1_ps(1e-9),
    );
    let w = _mm256_div_ps(_mm256_set1_ps(1.0), mu8);
    (mu8, w, _mm256_mul_ps(d8, w))
}

/// The end of [`fisher_sums`]: the lane sums, plus the last `n mod 8` pixels in `f64`.
#[inline(always)]
fn fisher_tail(
    ps: &PsfWindow,
    [dd, add]: [&[f64]; 2],
    nf: f64,
    b: f64,
    n: usize,
    (mut nll, g, h): FisherLanes,
) -> (f64, [f64; 5], [f64; 15]) {
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let mut sr = [0.0f64; 15];
    for (o, x) in sr.iter_mut().zip(&h) {
        *o = hsum8(*x);
    }
    let mut gr = [0.0f64; 5];
    for (o, x) in gr.iter_mut().zip(&g) {
        *o = hsum8(*x);
    }
    for k in n - n % 8..n {
        let mu = (nf * f64::from(v[k]) + b + add[k]).max(1e-9);
        let d = dd[k];
        let w = 1.0 / mu;
        nll[0] += half_dev64(mu, d, w);
        let gi = 1.0 - d * w;
        let r = [vx[k], vy[k], vz[k], v[k], 1.0].map(f64::from);
        let mut q = 0;
        for i in 0..5 {
            gr[i] += gi * r[i];
            let wi = w * r[i];
            for j in i..5 {
                sr[q] += wi * r[j];
                q += 1;
            }
        }
    }
    (hsum4(nll), gr, sr)
}

/// One channel's sums of the PSF-scale test ([`JointFitter::shape_score`]) over the first `n` pixels:
/// with `u = oₓ ∂P/∂x + o_y ∂P/∂y` (the offsets `o` of the pixel centres from the image centre, px),
/// `Σ (1 − d'/μ) u`, `Σ u²/μ` and `Σ u r/μ` for `r = (∂P/∂x, ∂P/∂y, ∂P/∂z, P, 1)`; `f32` lanes over whole
/// 8-pixel chunks (as [`fisher_sums`]), the tail in `f64`.
#[inline(always)]
fn shape_sums(
    ps: &PsfWindow,
    [dd, add]: [&[f64]; 2],
    [dd32, add32]: [&[f32]; 2],
    [ox, oy]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> (f64, f64, [f64; 5]) {
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let (dd32, add32, ox, oy) = (&dd32[..n], &add32[..n], &ox[..n], &oy[..n]);
    let m = n / 8;
    #[cfg(target_arch = "x86_64")]
    let lanes = if crate::util::simd::simd_active() {
        #[allow(unsafe_code)]
        // SAFETY: `simd_active()` is true only on CPUs with AVX2 and FMA.
        unsafe {
            shape_chunks_avx2(ps, [dd32, add32], [ox, oy], nf, b, n)
        }
    } else {
        shape_chunks(ps, [dd32, add32], [ox, oy], nf, b, n)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let lanes = shape_chunks(ps, [dd32, add32], [ox, oy], nf, b, n);
    let (gu, suu, sur) = lanes;
    let (mut g, mut q) = (hsum8(gu), hsum8(suu));
    let mut r = sur.map(hsum8);
    for k in 8 * m..n {
        let mu = (nf * f64::from(v[k]) + b + add[k]).max(1e-9);
        let w = 1.0 / mu;
        let (x, y) = (f64::from(vx[k]), f64::from(vy[k]));
        let u = f64::from(ox[k]) * x + f64::from(oy[k]) * y;
        g += (1.0 - dd[k] * w) * u;
        let wu = w * u;
        q += wu * u;
        for (o, t) in r
            .iter_mut()
            .zip([x, y, f64::from(vz[k]), f64::from(v[k]), 1.0])
        {
            *o += wu * t;
        }
    }
    (g, q, r)
}

/// Lane accumulators of [`shape_sums`] over the whole 8-pixel chunks: `Σ (1 − d'/μ) u`, `Σ u²/μ`, `Σ u r/μ`.
type ShapeLanes = (F8, F8, [F8; 5]);

/// The chunks of [`shape_sums`], portable.
#[inline(always)]
fn shape_chunks(
    ps: &PsfWindow,
    [dd32, add32]: [&[f32]; 2],
    [ox, oy]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> ShapeLanes {
    let m = n / 8;
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    fn chunks(x: &[f32], m: usize) -> &[F8] {
        &x.as_chunks::<8>().0[..m]
    }
    let ch = |x| chunks(x, m);
    let (vc, xc, yc, zc) = (ch(v), ch(vx), ch(vy), ch(vz));
    let (dc, ac, oxc, oyc) = (ch(dd32), ch(add32), ch(ox), ch(oy));
    let (nf32, b32) = (nf as f32, b as f32);
    let (mut gu, mut suu) = ([0.0f32; 8], [0.0f32; 8]);
    let mut sur = [[0.0f32; 8]; 5];
    for j in 0..m {
        let (mut wu, mut gi, mut u) = ([0.0f32; 8], [0.0f32; 8], [0.0f32; 8]);
        for l in 0..8 {
            let mu = (nf32 * vc[j][l] + b32 + ac[j][l]).max(1e-9);
            let w = 1.0 / mu;
            gi[l] = 1.0 - dc[j][l] * w;
            u[l] = oxc[j][l] * xc[j][l] + oyc[j][l] * yc[j][l];
            wu[l] = w * u[l];
        }
        mac8(&mut gu, gi, u);
        mac8(&mut suu, wu, u);
        mac8(&mut sur[0], wu, xc[j]);
        mac8(&mut sur[1], wu, yc[j]);
        mac8(&mut sur[2], wu, zc[j]);
        mac8(&mut sur[3], wu, vc[j]);
        add8(&mut sur[4], wu);
    }
    (gu, suu, sur)
}

/// [`shape_chunks`] with AVX2 intrinsics (as [`fisher_chunks_avx2`]: the same operations in the same order
/// on the same lanes, no fused multiply–adds, so the lanes equal the portable ones bit for bit).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
fn shape_chunks_avx2(
    ps: &PsfWindow,
    [dd32, add32]: [&[f32]; 2],
    [ox, oy]: [&[f32]; 2],
    nf: f64,
    b: f64,
    n: usize,
) -> ShapeLanes {
    use std::arch::x86_64::*;
    let (v, vx, vy, vz) = (&ps.v[..n], &ps.dx[..n], &ps.dy[..n], &ps.dz[..n]);
    let (dd32, add32, ox, oy) = (&dd32[..n], &add32[..n], &ox[..n], &oy[..n]);
    let m = n / 8;
    let (mut gu, mut suu) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let mut sur = [_mm256_setzero_ps(); 5];
    let (nf8, b8) = (_mm256_set1_ps(nf as f32), _mm256_set1_ps(b as f32));
    let one8 = _mm256_set1_ps(1.0);
    let mac =
        |acc: &mut __m256, a: __m256, b: __m256| *acc = _mm256_add_ps(*acc, _mm256_mul_ps(a, b));
    for j in 0..m {
        let o = 8 * j;
        // SAFETY: o + 8 ≤ 8·m ≤ n, and every slice has length n (sliced above).
        let (v8, x8, y8, z8, d8, a8, ox8, oy8) = unsafe {
            (
                _mm256_loadu_ps(v.as_ptr().add(o)),
                _mm256_loadu_ps(vx.as_ptr().add(o)),
                _mm256_loadu_ps(vy.as_ptr().add(o)),
                _mm256_loadu_ps(vz.as_ptr().add(o)),
                _mm256_loadu_ps(dd32.as_ptr().add(o)),
                _mm256_loadu_ps(add32.as_ptr().add(o)),
                _mm256_loadu_ps(ox.as_ptr().add(o)),
                _mm256_loadu_ps(oy.as_ptr().add(o)),
            )
        };
        let (_, w, dw) = weights8(v8, a8, d8, nf8, b8);
        let gi = _mm256_sub_ps(one8, dw);
        let u = _mm256_add_ps(_mm256_mul_ps(ox8, x8), _mm256_mul_ps(oy8, y8));
        let wu = _mm256_mul_ps(w, u);
        mac(&mut gu, gi, u);
        mac(&mut suu, wu, u);
        mac(&mut sur[0], wu, x8);
        mac(&mut sur[1], wu, y8);
        mac(&mut sur[2], wu, z8);
        mac(&mut sur[3], wu, v8);
        sur[4] = _mm256_add_ps(sur[4], wu);
    }
    let mut out: ShapeLanes = ([0.0; 8], [0.0; 8], [[0.0; 8]; 5]);
    // SAFETY: each destination is an array of exactly 8 f32 lanes.
    unsafe {
        _mm256_storeu_ps(out.0.as_mut_ptr(), gu);
        _mm256_storeu_ps(out.1.as_mut_ptr(), suu);
        for (o, x) in out.2.iter_mut().zip(&sur) {
            _mm256_storeu_ps(o.as_mut_ptr(), *x);
        }
    }
    out
}

/// `Σ d − a + var` over the pixels, in four lanes (vectorises; fixed order), the tail in lane 0.
#[inline(always)]
fn excess_sum(dd: &[f64], add: &[f64], var: f64) -> f64 {
    let n = dd.len().min(add.len());
    let mut acc = [0.0f64; 4];
    let (dc, dt) = dd[..n].as_chunks::<4>();
    let (ac, at) = add[..n].as_chunks::<4>();
    for (d, a) in dc.iter().zip(ac) {
        for l in 0..4 {
            acc[l] += d[l] - a[l] + var;
        }
    }
    for (d, a) in dt.iter().zip(at) {
        acc[0] += d - a + var;
    }
    hsum4(acc)
}

/// `Σ x` in four lanes (vectorises; fixed order), the tail in lane 0.
#[inline(always)]
fn lane_sum(x: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let (xc, xt) = x.as_chunks::<4>();
    for q in xc {
        add4(&mut acc, *q);
    }
    for &q in xt {
        acc[0] += q;
    }
    hsum4(acc)
}

/// Whether a fit produced usable parameters.
fn fit_ok(f: &MleFit) -> bool {
    matches!(f.status, FitStatus::Converged | FitStatus::MaxIterations)
        && f.params.iter().all(|v| v.is_finite())
}

/// Expectation and variance of one pixel's Poisson deviance term `2[μ − k + k ln(k/μ)]`, `k ~ Poisson(μ)`,
/// tabulated for μ from 2⁻¹⁴ (6.1e-5) to 2¹³ (8,192) at 16 nodes per octave (`2^e·(1 + j/16)`), linear in
/// μ between nodes: a pixel's cell and its position in it are then the bits of its `f32` μ (the exponent
/// and 4 leading mantissa bits, and the rest, which is linear in μ within an octave), without a logarithm.
/// Interpolation error ≤ 2.2e-4 of E and 5.7e-4 of Var (worst near μ = 0.5).
struct DevianceTable {
    /// Bit pattern of the first node, 2⁻¹⁴ as `f32`.
    lo_bits: i32,
    /// Per cell `i` (nodes `i`, `i + 1`) in `f32`: `[E_i, E_{i+1} − E_i, V_i, V_{i+1} − V_i]` (one 16-byte
    /// load per pixel in [`Self::moments_avx2`]).
    cells: Vec<[f32; 4]>,
}

/// Leading mantissa bits of a deviance-table cell index: 16 cells per octave.
const DEV_SUB_BITS: u32 = 4;
/// Mantissa bits of the position within a deviance-table cell.
const DEV_FRAC_BITS: u32 = 23 - DEV_SUB_BITS;
/// Octaves of the deviance table (2⁻¹⁴ … 2¹³).
const DEV_OCTAVES: usize = 27;
/// Exponent of the deviance table's first node.
const DEV_LO_EXP: i32 = -14;

impl DevianceTable {
    fn exact(mu: f64) -> (f64, f64) {
        // Terms beyond k_max carry < 1e-15 of the probability: below the table (μ < 6.1e-5, the far pixels
        // of background-free data, where this is called per pixel) k ≤ 3 suffices (P(4) ≈ μ⁴/24).
        if mu < 1e-4 {
            // k = 0 … 3 in closed form: one logarithm and one exponential (this runs per pixel).
            let (l, p0) = (mu.ln(), (-mu).exp());
            let (mut e, mut e2, mut pk) = (p0 * 2.0 * mu, p0 * 4.0 * mu * mu, p0);
            for (k, ln_k) in [
                (1.0f64, 0.0f64),
                (2.0, std::f64::consts::LN_2),
                (3.0, 1.0986122886681098),
            ] {
                pk *= mu / k;
                let t = 2.0 * (mu - k + k * (ln_k - l));
                e += pk * t;
                e2 += pk * t * t;
            }
            return (e, (e2 - e * e).max(0.0));
        }
        let kmax = (mu + 12.0 * mu.sqrt() + 15.0).ceil() as u64;
        let (mut e, mut e2) = (0.0, 0.0);
        let mut lp = -mu; // ln P(k) for k = 0
        for k in 0..=kmax {
            if k > 0 {
                lp += mu.ln() - (k as f64).ln();
            }
            let kf = k as f64;
            let t = 2.0 * (mu - kf + if k > 0 { kf * (kf / mu).ln() } else { 0.0 });
            let pk = lp.exp();
            e += pk * t;
            e2 += pk * t * t;
        }
        (e, (e2 - e * e).max(0.0))
    }

    /// Node `i` of the table: `2^(DEV_LO_EXP + i / 16) · (1 + (i mod 16)/16)` (exact in `f32`).
    fn node(i: usize) -> f64 {
        let per = 1usize << DEV_SUB_BITS;
        2f64.powi(DEV_LO_EXP + (i / per) as i32) * (1.0 + (i % per) as f64 / per as f64)
    }

    /// The table, from [`Self::exact`] at its nodes (≈ 3 ms).
    fn build() -> Self {
        let n = DEV_OCTAVES << DEV_SUB_BITS;
        let at: Vec<(f64, f64)> = (0..=n).map(|i| Self::exact(Self::node(i))).collect();
        let cells = at
            .windows(2)
            .map(|w| {
                let ((e0, v0), (e1, v1)) = (w[0], w[1]);
                [e0 as f32, (e1 - e0) as f32, v0 as f32, (v1 - v0) as f32]
            })
            .collect();
        Self {
            lo_bits: (Self::node(0) as f32).to_bits() as i32,
            cells,
        }
    }

    /// The largest in-table coordinate (bits above the first node): the end of the last cell.
    #[inline(always)]
    fn top_rel(&self) -> i32 {
        ((self.cells.len() as i32) << DEV_FRAC_BITS) - 1
    }

    /// Cell and position in it of an expectation whose `f32` bit pattern lies `rel` above the first node's
    /// (clamped to the table: the last node's values above it; the callers handle `rel < 0`).
    #[inline(always)]
    fn cell_of(&self, rel: i32) -> (usize, f32) {
        let r = rel.clamp(0, self.top_rel());
        let t = (r & ((1 << DEV_FRAC_BITS) - 1)) as f32 * (1.0 / (1u32 << DEV_FRAC_BITS) as f32);
        ((r >> DEV_FRAC_BITS) as usize, t)
    }

    /// Expectation and variance at `mu` from the table in `f64` (the reference of [`Self::moments`]):
    /// exact below it, the last node's above it (within 2e-5 of E = 1 + 1/(6μ) and 1e-4 of Var = 2).
    #[cfg(test)]
    fn at(&self, mu: f64) -> (f64, f64) {
        let rel = (mu as f32).to_bits() as i32 - self.lo_bits;
        if rel < 0 {
            return Self::exact(mu);
        }
        let (i, _) = self.cell_of(rel);
        let t = ((mu - Self::node(i)) / (Self::node(i + 1) - Self::node(i))).clamp(0.0, 1.0);
        let q = self.cells[i].map(f64::from);
        (q[0] + t * q[1], q[2] + t * q[3])
    }

    /// `Σ E` and `Σ Var` of the deviance terms over a window's pixels with expectations
    /// `μ = max(nf·v + b + add, 1e-9)·inv_f2` (`p` = `(nf, b, inv_f2)`): one pass, `μ` and the
    /// interpolation in `f32` (8 lanes), the sums in `f64`; the AVX2 kernel when the CPU has it
    /// (bit-identical); the rare pixels below the table exactly, after the loop.
    #[inline(always)]
    fn moments(&self, v: &[f32], add: &[f32], p: (f64, f64, f64)) -> (f64, f64) {
        self.moments_with(v, add, p, true)
    }

    /// [`Self::moments`]; `simd` allows the AVX2 kernel (used only when the CPU has AVX2 and FMA).
    #[inline(always)]
    fn moments_with(
        &self,
        v: &[f32],
        add: &[f32],
        (nf, b, f2): (f64, f64, f64),
        simd: bool,
    ) -> (f64, f64) {
        let n = v.len().min(add.len());
        let (v, add) = (&v[..n], &add[..n]);
        let mut lanes = ([0.0f64; 4], [0.0f64; 4]);
        #[cfg(target_arch = "x86_64")]
        let (start, mut below) = if simd && crate::util::simd::simd_active() {
            #[allow(unsafe_code)]
            // SAFETY: `simd_active()` is true only on CPUs with AVX2 and FMA.
            unsafe {
                self.moments_avx2(v, add, (nf, b, f2), &mut lanes)
            }
        } else {
            (0, false)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let (start, mut below) = {
            let _ = simd;
            (0, false)
        };
        let (nf32, b32, f32_) = (nf as f32, b as f32, f2 as f32);
        let mu_at = |k: usize| (nf32 * v[k] + b32 + add[k]).max(1e-9) * f32_;
        let rel_at = |mu: f32| mu.to_bits() as i32 - self.lo_bits;
        // Whole 8-pixel chunks into lanes k mod 4 (as the kernel), then the tail into lane 0.
        let m = n / 8 * 8;
        // (The table is never empty: `build` makes `DEV_OCTAVES << DEV_SUB_BITS` cells.)
        for k in start..n {
            let rel = rel_at(mu_at(k));
            if rel < 0 {
                below = true;
                continue;
            }
            let (i, t) = self.cell_of(rel);
            let q = self.cells[i];
            let (e, var) = (q[0] + t * q[1], q[2] + t * q[3]);
            let l = if k < m { k % 4 } else { 0 };
            lanes.0[l] += f64::from(e);
            lanes.1[l] += f64::from(var);
        }
        let (mut se, mut sv) = (hsum4(lanes.0), hsum4(lanes.1));
        if below {
            for k in 0..n {
                let mu = mu_at(k);
                if rel_at(mu) < 0 {
                    let (e, var) = Self::exact(f64::from(mu));
                    se += e;
                    sv += var;
                }
            }
        }
        (se, sv)
    }

    /// The whole 8-pixel chunks of [`Self::moments`] with AVX2 into its lanes (each pixel's cell one
    /// 16-byte load, the eight transposed): the portable loop's operations in its order, without fused
    /// multiply–adds, so the sums are the same bit for bit. Returns the pixels done and whether any lies
    /// below the table. Needs a non-empty table.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(unsafe_code)]
    fn moments_avx2(
        &self,
        v: &[f32],
        add: &[f32],
        (nf, b, f2): (f64, f64, f64),
        lanes: &mut ([f64; 4], [f64; 4]),
    ) -> (usize, bool) {
        use std::arch::x86_64::*;
        let n = v.len().min(add.len());
        if self.cells.is_empty() || self.cells.len() >= (1 << (31 - DEV_FRAC_BITS)) {
            return (0, false);
        }
        let cs = _mm256_set1_ps;
        let (nf8, b8, f8, eps8) = (cs(nf as f32), cs(b as f32), cs(f2 as f32), cs(1e-9));
        let (lo8, top8) = (
            _mm256_set1_epi32(self.lo_bits),
            _mm256_set1_epi32(self.top_rel()),
        );
        let fmask8 = _mm256_set1_epi32((1 << DEV_FRAC_BITS) - 1);
        let scale8 = cs(1.0 / (1u32 << DEV_FRAC_BITS) as f32);
        let zero8 = _mm256_setzero_si256();
        let cells = self.cells.as_ptr().cast::<f32>();
        // SAFETY: the lane arrays hold exactly 4 f64.
        let (mut se, mut sv) = unsafe {
            (
                _mm256_loadu_pd(lanes.0.as_ptr()),
                _mm256_loadu_pd(lanes.1.as_ptr()),
            )
        };
        let mut neg = _mm256_setzero_si256();
        let m = n / 8 * 8;
        let mut ix = [0i32; 8];
        for k in (0..m).step_by(8) {
            // SAFETY: k + 7 < m ≤ both slices' lengths; each cell index is in 0 … len − 1 (the clamp to
            // `top_rel`), so its 4 values lie inside `cells`.
            unsafe {
                let x8 = _mm256_add_ps(_mm256_mul_ps(nf8, _mm256_loadu_ps(v.as_ptr().add(k))), b8);
                let mu8 = _mm256_mul_ps(
                    _mm256_max_ps(
                        _mm256_add_ps(x8, _mm256_loadu_ps(add.as_ptr().add(k))),
                        eps8,
                    ),
                    f8,
                );
                let rel = _mm256_sub_epi32(_mm256_castps_si256(mu8), lo8);
                let low = _mm256_cmpgt_epi32(zero8, rel);
                neg = _mm256_or_si256(neg, low);
                let r = _mm256_min_epi32(_mm256_max_epi32(rel, zero8), top8);
                let t = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_and_si256(r, fmask8)), scale8);
                _mm256_storeu_si256(
                    ix.as_mut_ptr().cast(),
                    _mm256_srli_epi32::<{ DEV_FRAC_BITS as i32 }>(r),
                );
                let row = |j: usize| _mm_loadu_ps(cells.add(4 * ix[j] as usize));
                // [E, ΔE, V, ΔV] of pixels j and j + 4 in one register, then a 4 × 4 transpose per half.
                let a0 = _mm256_set_m128(row(4), row(0));
                let a1 = _mm256_set_m128(row(5), row(1));
                let a2 = _mm256_set_m128(row(6), row(2));
                let a3 = _mm256_set_m128(row(7), row(3));
                let (u0, u1) = (_mm256_unpacklo_ps(a0, a1), _mm256_unpackhi_ps(a0, a1));
                let (u2, u3) = (_mm256_unpacklo_ps(a2, a3), _mm256_unpackhi_ps(a2, a3));
                let e0 = _mm256_shuffle_ps::<0x44>(u0, u2);
                let de = _mm256_shuffle_ps::<0xEE>(u0, u2);
                let v0 = _mm256_shuffle_ps::<0x44>(u1, u3);
                let dv = _mm256_shuffle_ps::<0xEE>(u1, u3);
                let keep = _mm256_castsi256_ps(low);
                let e = _mm256_andnot_ps(keep, _mm256_add_ps(e0, _mm256_mul_ps(t, de)));
                let var = _mm256_andnot_ps(keep, _mm256_add_ps(v0, _mm256_mul_ps(t, dv)));
                se = _mm256_add_pd(se, _mm256_cvtps_pd(_mm256_castps256_ps128(e)));
                se = _mm256_add_pd(se, _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(e)));
                sv = _mm256_add_pd(sv, _mm256_cvtps_pd(_mm256_castps256_ps128(var)));
                sv = _mm256_add_pd(sv, _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(var)));
            }
        }
        // SAFETY: as above.
        unsafe {
            _mm256_storeu_pd(lanes.0.as_mut_ptr(), se);
            _mm256_storeu_pd(lanes.1.as_mut_ptr(), sv);
        }
        (m, _mm256_movemask_ps(_mm256_castsi256_ps(neg)) != 0)
    }
}

/// `Σ d`, `Σ d ln d` and `Σ ln d!` of a window's data `d = dd · inv_f2`: a table lookup for the counts
/// below 4096 (raw frames), else `ln` and [`ln_factorial`] (fractional data: camera variance, EM scaling).
#[inline(always)]
fn data_sums(dd: &[f64], inv_f2: f64) -> (f64, f64, f64) {
    data_sums_with(dd, inv_f2, true)
}

/// [`data_sums`]; `simd` allows the AVX2 kernel for the whole 4-pixel chunks (used only when the CPU has
/// AVX2 and FMA; bit-identical).
#[inline(always)]
fn data_sums_with(dd: &[f64], inv_f2: f64, simd: bool) -> (f64, f64, f64) {
    let mut lanes = ([0.0f64; 4], [0.0f64; 4], [0.0f64; 4]);
    let mut start = 0;
    #[cfg(target_arch = "x86_64")]
    if simd && crate::util::simd::simd_active() {
        #[allow(unsafe_code)]
        // SAFETY: `simd_active()` is true only on CPUs with AVX2 and FMA.
        unsafe {
            start = data_sums_avx2(dd, inv_f2, &mut lanes);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    let (s0, s1, s2) = &mut lanes;
    for (k, &x) in dd.iter().enumerate().skip(start) {
        let d = x * inv_f2;
        let [dl, lf] = count_terms(d);
        s0[k % 4] += d;
        s1[k % 4] += dl;
        s2[k % 4] += lf;
    }
    (hsum4(lanes.0), hsum4(lanes.1), hsum4(lanes.2))
}

/// `[d ln d, ln d!]` of one pixel: the table for counts below 4096, else computed.
#[inline(always)]
fn count_terms(d: f64) -> [f64; 2] {
    if (0.0..COUNT_TABLE as f64).contains(&d) && d.fract() == 0.0 {
        count_table()[d as usize]
    } else {
        // Fractional (camera variance, EM scaling) or beyond the table; d ≥ 0 (`prepare` clamps).
        [d * fastmath::ln(d.max(1e-300)), ln_factorial(d)]
    }
}

/// The whole 4-pixel chunks of [`data_sums`] into its lane sums, with AVX2: a chunk of table counts reads
/// its four `[d ln d, ln d!]` pairs by index (transposed into two vectors); a chunk with any other value
/// takes the scalar terms. The same terms added to the same lanes in the same order: bit-identical.
/// Returns the pixels done.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
fn data_sums_avx2(dd: &[f64], inv_f2: f64, lanes: &mut ([f64; 4], [f64; 4], [f64; 4])) -> usize {
    use std::arch::x86_64::*;
    let t = count_table();
    let m = dd.len() / 4 * 4;
    let (f, zero, top) = (
        _mm256_set1_pd(inv_f2),
        _mm256_setzero_pd(),
        _mm256_set1_pd(COUNT_TABLE as f64),
    );
    // SAFETY: the lane arrays hold exactly 4 f64.
    let (mut s0, mut s1, mut s2) = unsafe {
        (
            _mm256_loadu_pd(lanes.0.as_ptr()),
            _mm256_loadu_pd(lanes.1.as_ptr()),
            _mm256_loadu_pd(lanes.2.as_ptr()),
        )
    };
    let mut ix = [0i32; 4];
    for k in (0..m).step_by(4) {
        // SAFETY: k + 3 < m ≤ dd.len().
        let d = _mm256_mul_pd(unsafe { _mm256_loadu_pd(dd.as_ptr().add(k)) }, f);
        let ok = _mm256_and_pd(
            _mm256_and_pd(
                _mm256_cmp_pd::<_CMP_GE_OQ>(d, zero),
                _mm256_cmp_pd::<_CMP_LT_OQ>(d, top),
            ),
            _mm256_cmp_pd::<_CMP_EQ_OQ>(
                _mm256_round_pd::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(d),
                d,
            ),
        );
        let (dl, lf) = if _mm256_movemask_pd(ok) == 0b1111 {
            // SAFETY: every lane is an integer in 0 … 4095 (`ok`), an index into the table.
            unsafe {
                _mm_storeu_si128(ix.as_mut_ptr().cast(), _mm256_cvttpd_epi32(d));
                let p = t.as_ptr().cast::<f64>();
                let (p0, p1, p2, p3) = (
                    _mm_loadu_pd(p.add(2 * ix[0] as usize)),
                    _mm_loadu_pd(p.add(2 * ix[1] as usize)),
                    _mm_loadu_pd(p.add(2 * ix[2] as usize)),
                    _mm_loadu_pd(p.add(2 * ix[3] as usize)),
                );
                let a = _mm256_set_m128d(p2, p0);
                let b = _mm256_set_m128d(p3, p1);
                (_mm256_unpacklo_pd(a, b), _mm256_unpackhi_pd(a, b))
            }
        } else {
            let mut v = [0.0f64; 4];
            // SAFETY: `v` holds 4 f64.
            unsafe { _mm256_storeu_pd(v.as_mut_ptr(), d) };
            let terms = v.map(count_terms);
            // SAFETY: 4-element arrays.
            unsafe {
                (
                    _mm256_loadu_pd(terms.map(|q| q[0]).as_ptr()),
                    _mm256_loadu_pd(terms.map(|q| q[1]).as_ptr()),
                )
            }
        };
        s0 = _mm256_add_pd(s0, d);
        s1 = _mm256_add_pd(s1, dl);
        s2 = _mm256_add_pd(s2, lf);
    }
    // SAFETY: as above.
    unsafe {
        _mm256_storeu_pd(lanes.0.as_mut_ptr(), s0);
        _mm256_storeu_pd(lanes.1.as_mut_ptr(), s1);
        _mm256_storeu_pd(lanes.2.as_mut_ptr(), s2);
    }
    m
}

/// Counts with tabulated `k ln k` and `ln k!` ([`count_table`], [`ln_factorial`]).
const COUNT_TABLE: usize = 4096;

/// `(k ln k, ln k!)` for the counts `k < COUNT_TABLE` (`k ln k` as [`data_sums`] computes it otherwise).
fn count_table() -> &'static [[f64; 2]] {
    static T: OnceLock<Vec<[f64; 2]>> = OnceLock::new();
    T.get_or_init(|| {
        (0..COUNT_TABLE)
            .map(|k| {
                let d = k as f64;
                [d * fastmath::ln(d.max(1e-300)), libm::lgamma(d + 1.0)]
            })
            .collect()
    })
}

/// `ln Γ(d + 1)` (= `ln d!` for counts): a table for the integers below 4096 (photon counts of raw frames),
/// [`fastmath::ln_gamma`] otherwise (camera variance or EM scaling make `d` fractional).
#[inline(always)]
fn ln_factorial(d: f64) -> f64 {
    if (0.0..COUNT_TABLE as f64).contains(&d) && d.fract() == 0.0 {
        count_table()[d as usize][1]
    } else {
        fastmath::ln_gamma(d.max(0.0) + 1.0)
    }
}

fn deviance_table() -> &'static DevianceTable {
    static T: OnceLock<DevianceTable> = OnceLock::new();
    T.get_or_init(DevianceTable::build)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The runs of [`CanvasReads::runs_for`] are exactly the pixels of the rectangle inside a window of the
    /// rows from `from` on (brute force over random layouts, windows overlapping, touching, outside, clipped
    /// by the rectangle), row-sorted and non-overlapping; and their bounding rectangle is that of the pixels.
    #[test]
    fn canvas_read_runs_are_the_pixels_the_later_windows_cover() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut reads = CanvasReads::default();
        let side = 7;
        for trial in 0..400 {
            let rows = rng.gen_range(1..7);
            reads.windows.clear();
            for _ in 0..rows {
                let mut w: RowReads = [[None; 2]; 2];
                for c in 0..2 {
                    for k in 0..2 {
                        if rng.gen_bool(0.7) {
                            w[c][k] = Some((rng.gen_range(0..30), rng.gen_range(0..30)));
                        }
                    }
                }
                reads.windows.push(w);
            }
            let rect = (
                rng.gen_range(0..20),
                rng.gen_range(0..20),
                rng.gen_range(0..18),
                rng.gen_range(0..18),
            );
            let from = rng.gen_range(0..=rows);
            let c = trial % 2;
            reads.runs_for(from, c, rect, side);
            let (c0, r0, bw, bh) = rect;
            let inside = |col: usize, row: usize| {
                reads.windows[from..].iter().any(|w| {
                    w[c].iter().flatten().any(|&(wc, wr)| {
                        (wc..wc + side).contains(&col) && (wr..wr + side).contains(&row)
                    })
                })
            };
            let mut want = vec![false; bw * bh];
            for r in 0..bh {
                for q in 0..bw {
                    want[r * bw + q] = inside(c0 + q, r0 + r);
                }
            }
            let mut got = vec![false; bw * bh];
            let mut last = (0u32, 0u32);
            for (i, run) in reads.runs.iter().enumerate() {
                assert!(run.c0 < run.c1 && (run.c1 as usize) <= bw && (run.row as usize) < bh);
                if i > 0 {
                    assert!(
                        (run.row, run.c0) > last,
                        "trial {trial}: runs out of order or overlapping"
                    );
                }
                last = (run.row, run.c1);
                for q in run.c0..run.c1 {
                    assert!(
                        !got[run.row as usize * bw + q as usize],
                        "trial {trial}: pixel twice"
                    );
                    got[run.row as usize * bw + q as usize] = true;
                }
            }
            assert_eq!(got, want, "trial {trial}: rect {rect:?}, from {from}");
            let (mut lo, mut hi) = ((usize::MAX, usize::MAX), (0, 0));
            for r in 0..bh {
                for q in 0..bw {
                    if want[r * bw + q] {
                        lo = (lo.0.min(c0 + q), lo.1.min(r0 + r));
                        hi = (hi.0.max(c0 + q + 1), hi.1.max(r0 + r + 1));
                    }
                }
            }
            let bb = reads.runs_rect(rect);
            if lo.0 == usize::MAX {
                assert_eq!(bb.2, 0);
            } else {
                assert_eq!(bb, (lo.0, lo.1, hi.0 - lo.0, hi.1 - lo.1), "trial {trial}");
            }
        }
    }

    /// The vectorised sums equal a plain per-pixel loop (any window length: chunks and tail), and the
    /// table fill equals the scalar lookup, including pixels below and above the table.
    #[test]
    fn vectorised_sums_match_plain_loops() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [1usize, 3, 4, 8, 37, 361, 1603] {
            let mut ps = PsfWindow::default();
            ps.resize(n);
            for i in 0..n {
                ps.v[i] = rng.gen_range(0.0..0.02);
                ps.dx[i] = rng.gen_range(-0.01..0.01);
                ps.dy[i] = rng.gen_range(-0.01..0.01);
                ps.dz[i] = rng.gen_range(-1e-5..1e-5);
            }
            let dd: Vec<f64> = (0..n).map(|_| f64::from(rng.gen_range(0u8..30))).collect();
            let add: Vec<f64> = (0..n).map(|_| rng.gen_range(0.0..2.0)).collect();
            let (nf, b) = (2000.0, 3.5);
            let (dd32, add32): (Vec<f32>, Vec<f32>) = (
                dd.iter().map(|&v| v as f32).collect(),
                add.iter().map(|&v| v as f32).collect(),
            );
            let (nll, g, h) = fisher_sums(&ps, [&dd, &add], [&dd32, &add32], nf, b, n);
            // The dispatching call (AVX2 kernel on this CPU when it has it) equals the portable chunks
            // bit for bit.
            let lanes = fisher_chunks(&ps, [&dd32, &add32], nf, b, n);
            let (pn, pg, ph) = fisher_tail(&ps, [&dd, &add], nf, b, n, lanes);
            assert_eq!(nll.to_bits(), pn.to_bits(), "n {n}: nll");
            assert!(
                g.iter().zip(&pg).all(|(a, b)| a.to_bits() == b.to_bits()),
                "n {n}: G"
            );
            assert!(
                h.iter().zip(&ph).all(|(a, b)| a.to_bits() == b.to_bits()),
                "n {n}: S"
            );
            // Against plain f64 loops; G and S are summed in f32 lanes (≈ n/8 terms each): within 1e-5 of
            // the sum of the terms' magnitudes (a wrong term or pairing misses by orders of magnitude).
            // The objective without derivatives sums the same terms into the same lanes.
            let ns = nll_sum(&ps.v, [&dd, &add], [&dd32, &add32], nf, b);
            assert_eq!(nll.to_bits(), ns.to_bits(), "n {n}: nll_sum");
            let (mut rn, mut rg, mut rh) = (0.0, [0.0; 5], [[0.0; 5]; 5]);
            let mut an = 0.0;
            let (mut ag, mut ah) = ([0.0f64; 5], [[0.0f64; 5]; 5]);
            for i in 0..n {
                let mu = (nf * f64::from(ps.v[i]) + b + add[i]).max(1e-9);
                let d = dd[i];
                rn += mu - d + if d > 0.0 { d * (d / mu).ln() } else { 0.0 };
                an += mu + d;
                let r = [ps.dx[i], ps.dy[i], ps.dz[i], ps.v[i], 1.0].map(f64::from);
                for a in 0..5 {
                    rg[a] += (1.0 - dd[i] / mu) * r[a];
                    ag[a] += ((1.0 - dd[i] / mu) * r[a]).abs();
                    for c in 0..5 {
                        rh[a][c] += r[a] * r[c] / mu;
                        ah[a][c] += (r[a] * r[c] / mu).abs();
                    }
                }
            }
            // Half-deviance terms in f32: each within ≈ 1e-7 of μ + d (a wrong term misses by O(1)).
            assert!(
                (nll - rn).abs() < 1e-6 * an,
                "n {n}: {nll} vs {rn} (allowance {})",
                1e-6 * an
            );
            let mut k = 0;
            for a in 0..5 {
                assert!(
                    (g[a] - rg[a]).abs() <= 1e-5 * ag[a],
                    "n {n} g{a}: {} vs {}",
                    g[a],
                    rg[a]
                );
                for c in a..5 {
                    assert!(
                        (h[k] - rh[a][c]).abs() <= 1e-5 * ah[a][c],
                        "n {n} S{a}{c}: {} vs {}",
                        h[k],
                        rh[a][c]
                    );
                    k += 1;
                }
            }
            // Data sums: the AVX2 chunks equal the scalar loop bit for bit, with counts, values beyond the
            // table and fractional values (camera variance) in some chunks; and equal a plain loop.
            let mut data: Vec<f64> = dd.clone();
            for (i, x) in data.iter_mut().enumerate() {
                match i % 11 {
                    3 => *x += 0.37,
                    7 => *x = 4096.0 + i as f64,
                    _ => {}
                }
            }
            for (v, inv_f2) in [(&dd, 1.0), (&data, 1.0), (&dd, 0.5)] {
                let a = data_sums_with(v, inv_f2, true);
                let b = data_sums_with(v, inv_f2, false);
                assert_eq!(
                    (a.0.to_bits(), a.1.to_bits(), a.2.to_bits()),
                    (b.0.to_bits(), b.1.to_bits(), b.2.to_bits()),
                    "n {n}: data sums {a:?} vs {b:?}"
                );
                let (mut r0, mut r1, mut r2) = (0.0, 0.0, 0.0);
                for &x in v.iter() {
                    let d = x * inv_f2;
                    r0 += d;
                    r1 += if d > 0.0 { d * d.ln() } else { 0.0 };
                    r2 += libm::lgamma(d + 1.0);
                }
                let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * y.abs().max(1.0);
                assert!(
                    close(a.0, r0) && close(a.1, r1) && close(a.2, r2),
                    "n {n}: {a:?} vs {:?}",
                    (r0, r1, r2)
                );
            }
            // Deviance moments: μ from 1e-9 (below the table, and clamped) to 1e5 (above it). The AVX2
            // kernel (when this CPU runs it) equals the portable loop bit for bit; both equal the per-pixel
            // table lookup in f64 (the f32 coordinate moves a value by < 1e-6 of the sum).
            let t = deviance_table();
            let v: Vec<f32> = (0..n)
                .map(|i| {
                    let x = 10f32.powf(-9.0 + 14.0 * i as f32 / n as f32);
                    if i % 13 == 5 {
                        -x
                    } else {
                        x
                    }
                })
                .collect();
            let add32: Vec<f32> = (0..n)
                .map(|i| if i % 3 == 0 { 0.0 } else { 1e-9 })
                .collect();
            for p in [(1.0, 0.0, 1.0), (2.0, 1e-9, 0.5)] {
                let a = t.moments_with(&v, &add32, p, true);
                let b = t.moments_with(&v, &add32, p, false);
                assert_eq!(
                    (a.0.to_bits(), a.1.to_bits()),
                    (b.0.to_bits(), b.1.to_bits()),
                    "n {n}"
                );
                let (mut re, mut rv, mut scale) = (0.0, 0.0, 0.0);
                for k in 0..n {
                    let mu = ((p.0 * f64::from(v[k]) + p.1 + f64::from(add32[k])).max(1e-9)) * p.2;
                    let (e, var) = t.at(mu);
                    re += e;
                    rv += var;
                    scale += e.abs() + var.abs();
                }
                assert!(
                    (a.0 - re).abs() <= 1e-6 * scale && (a.1 - rv).abs() <= 1e-6 * scale,
                    "n {n}: {a:?} vs {:?}",
                    (re, rv)
                );
            }
        }
    }

    #[test]
    fn deviance_table_matches_exact_and_asymptotics() {
        // The truncated sum below the table equals a long one.
        for &mu in &[1e-9, 3e-6, 9e-5] {
            let (e, v) = DevianceTable::exact(mu);
            let (mut le, mut le2, mut lp) = (0.0, 0.0, -mu);
            for k in 0..40u32 {
                let kf = f64::from(k);
                if k > 0 {
                    lp += mu.ln() - kf.ln();
                }
                let t = 2.0 * (mu - kf + if k > 0 { kf * (kf / mu).ln() } else { 0.0 });
                le += lp.exp() * t;
                le2 += lp.exp() * t * t;
            }
            assert!((e - le).abs() < 1e-12 * le, "E at {mu}: {e} vs {le}");
            assert!((v - (le2 - le * le)).abs() < 1e-10 * v, "Var at {mu}");
        }
        // The table at every cell's midpoint (where linear interpolation errs most) and a quarter in, over
        // the whole range: within 2.5e-4 of E and 6e-4 of Var (relative; absolute below 0.01).
        let t = deviance_table();
        assert_eq!(t.cells.len(), DEV_OCTAVES << DEV_SUB_BITS);
        let (mut worst_e, mut worst_v) = (0.0f64, 0.0f64);
        for i in 0..t.cells.len() {
            for f in [0.25, 0.5] {
                let mu = DevianceTable::node(i)
                    + f * (DevianceTable::node(i + 1) - DevianceTable::node(i));
                let (e, v) = t.at(mu);
                let (ee, vv) = DevianceTable::exact(mu);
                worst_e = worst_e.max((e - ee).abs() / ee.max(0.01));
                worst_v = worst_v.max((v - vv).abs() / vv.max(0.01));
            }
        }
        assert!(
            worst_e < 2.5e-4 && worst_v < 6e-4,
            "worst {worst_e:e} / {worst_v:e}"
        );
        // Nodes are exact; above the table the last node's values, close to the asymptotics.
        for &mu in &[DevianceTable::node(0), 0.5, 1.0, 64.0] {
            let ((e, v), (ee, vv)) = (t.at(mu), DevianceTable::exact(mu));
            assert!(
                (e - ee).abs() < 1e-6 * ee && (v - vv).abs() < 1e-6 * vv,
                "node {mu}"
            );
        }
        for &mu in &[9000.0, 1e5, 1e8] {
            let (e, v) = t.at(mu);
            assert!(
                (e - (1.0 + 1.0 / (6.0 * mu))).abs() < 2.5e-5 && (v - 2.0).abs() < 1e-4,
                "above the table at {mu}: {e} {v}"
            );
        }
        let (e, v) = DevianceTable::exact(200.0);
        assert!((e - 1.0).abs() < 0.01 && (v - 2.0).abs() < 0.1, "{e} {v}");
    }
}
