//! The elliptical-Gaussian fitter: Levenberg–Marquardt estimate of the sub-pixel position, widths,
//! amplitude and background of one emitter in a small window (thesis §2.6.2, Eq. 2.86–2.88), written by hand
//! in the style of Gpufit / Cpufit.
//!
//! # What is fitted
//! A window is `width × height` pixels, row-major (`window[r·width + c]`, rows = y, columns = x), in
//! photoelectrons (or any linear intensity unit for deconvolved images). Pixel `(r, c)` is sampled at its
//! centre `(x, y) = (c + 0.5, r + 0.5)` px, so every position in this module is in pixels relative to the
//! window's top-left corner, first pixel centre at `(0.5, 0.5)` (`docs/conventions.md`). A [`FitModel`] gives the
//! expected value `μ(p; x, y)` of a pixel and its analytic gradient `∂μ/∂p`; three models are provided,
//! each in its own file with its parameter order documented:
//!
//! | model | parameters |
//! |---|---|
//! | [`EllipticalGaussian`] (fixed orientation θ) | `[x0, y0, sigma_x, sigma_y, amplitude, background]` |
//! | [`EllipticalGaussianFreeTheta`] | `[x0, y0, sigma_x, sigma_y, amplitude, background, theta]` |
//! | [`SymmetricGaussian`] | `[x0, y0, sigma, amplitude, background]` |
//!
//! # Objectives
//! * [`Objective::LeastSquares`] (default; thesis Eq. 2.87, for deconvolved images):
//!   minimise `χ² = Σᵢ (μᵢ − dᵢ)²`. Gauss–Newton approximation: gradient `g = Jᵀr`, Hessian `H = JᵀJ`,
//!   with `r = μ − d` and `J = ∂μ/∂p`.
//! * [`Objective::PoissonMle`] (raw photon-count ROIs; Laurence & Chromy 2010, Gpufit): minimise the
//!   Poisson deviance `D = 2 Σᵢ [μᵢ − dᵢ − dᵢ ln(μᵢ/dᵢ)]` (the log-likelihood ratio against the saturated
//!   model; terms with `dᵢ = 0` are `2μᵢ`). Gradient `g = Σ (1 − dᵢ/μᵢ) ∂μᵢ`, Hessian replaced by the
//!   Fisher information `H = Σ ∂μᵢ ∂μᵢᵀ / μᵢ` (Fisher scoring: always positive semi-definite, and at the
//!   optimum it is exactly the matrix whose inverse is the Cramér–Rao bound). Requires `μ > 0`
//!   everywhere; the Gaussian models keep `background ≥ 1e-3` for this objective. Negative data values
//!   (read noise after offset subtraction) are treated as 0 counts.
//!
//! Both reduce to a weighted linear least-squares step: with `s = 1` (LS) or `s = 1/√μ` (MLE),
//! `J̃ = s·J`, `r̃ = s·(μ − d)`: `H = J̃ᵀJ̃`, `g = J̃ᵀr̃`.
//!
//! # The iteration (Marquardt 1963, as in Gpufit)
//! Start from [`FitModel::initial_guess`] (or a caller's guess), apply [`FitModel::constrain`], evaluate
//! the objective, `g` and `H`. Each iteration solves `(H + λ·diag H) δ = −g` by Cholesky and sets
//! `p' = constrain(p + δ)`. Before evaluating `p'` the fit stops as converged if the step is negligible
//! in every parameter (`|δₖ| ≤ tol·(|pₖ| + tol)`), or if (with `λ ≤ 1e-2`, i.e. an almost Gauss–Newton
//! step) the quadratic model predicts an objective decrease `−(2gᵀδ + δᵀHδ) ≤ tol·obj`: evaluating a step
//! that cannot change the objective by more than the tolerance would only confirm convergence (this
//! saves one of typically four window evaluations). Otherwise the objective, gradient and Hessian at `p'`
//! are computed in one pass over the window. If the objective did not increase the step is accepted and
//! `λ ← λ/10`, and the fit has converged if the decrease was at most `tol·obj_new`; otherwise the step is
//! rejected, `λ ← 10λ` (the stored `g`, `H` at `p` are reused), and the fit has converged if the increase
//! was at most `tol·obj`. `FitResult::iterations` counts the linear solves.
//!
//! # Results
//! Every fit returns a [`FitResult`] with a [`FitStatus`] (the `status` column of the localisation table;
//! a bad spot is a status, never an error or a panic), `chi2` (χ² for LS, deviance for MLE), the
//! iteration count and per-parameter standard errors. For MLE they are `√(diag(I⁻¹))` with `I` the Fisher
//! information at the fitted parameters (the CRLB). For LS, the classical `√(diag((JᵀJ)⁻¹)·σ̂²)` with
//! `σ̂² = χ²/(n − N)` ([`LsErrorModel::Homoscedastic`]) assumes equal noise in every pixel; photon noise is
//! larger at the spot's peak, where the position information is, and on a 2000-photon spot over a
//! 10 e⁻/px background that formula reports about half the true position error. The default is
//! therefore the leverage-corrected, heteroscedasticity-consistent sandwich estimate (HC2,
//! [`LsErrorModel::Sandwich`]), which is unbiased when the noise is homoscedastic too and matches the
//! observed scatter of fits on photon-noise spots (tests). [`fisher_poisson`] computes the Fisher matrix
//! for any model and parameters, with an additive per-pixel variance for camera read noise, and [`crlb`]
//! turns it into standard deviations.
//!
//! # Speed
//! The hot path allocates nothing: a [`Fitter`] owns a [`FitScratch`] (pixel grid, data, model values and
//! the Jacobian stored as one zero-padded plane per parameter) sized on the first window and reused. The
//! models evaluate a whole window at once ([`FitModel::evaluate_window`]) with an inlinable `exp` (and,
//! for MLE, `ln`) so the per-pixel loops vectorise, and use row/column separability when θ = 0. `H` and
//! `g` are dot products of the Jacobian planes, computed only at accepted points (a rejected trial
//! costs one model evaluation). [`fit_batch`] runs many square ROIs in parallel with one fitter per
//! rayon worker.
//!
//! The least-squares fit of [`EllipticalGaussian`] — the localisation pipeline's fit — runs a
//! hand-written single-precision kernel (`single.rs`, [`FitPrecision::Auto`]): `f32` planes (eight
//! pixels per AVX2 instruction), an `f32` exponential, no stored background column, and the initial
//! moments vectorised; the LM iteration stays in `f64`. Its fits agree with the `f64` path to
//! < 0.01 standard errors (tests) and it is ≈ 2.5× faster (`ckm bench fit`, `benches/fit.rs`).
//!
//! ```
//! use ckm::localize::fit::gaussian::{EllipticalGaussian, FitModel, FitOptions, Fitter};
//! use ckm::localize::fit::FitStatus;
//! let model = EllipticalGaussian::new(0.3).unwrap();
//! let truth = [4.2, 4.7, 1.4, 1.0, 120.0, 8.0];
//! let (w, h) = (9, 9);
//! let mut grad = [0.0; 6];
//! let window: Vec<f32> = (0..w * h)
//!     .map(|i| {
//!         let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
//!         model.value_and_gradient(&truth, x, y, &mut grad) as f32
//!     })
//!     .collect();
//! let mut fitter = Fitter::new(model, FitOptions::default()).unwrap();
//! let r = fitter.fit(&window, w, h, None);
//! assert_eq!(r.status, FitStatus::Converged);
//! assert!((r.params[0] - 4.2).abs() < 1e-4 && (r.params[1] - 4.7).abs() < 1e-4);
//! ```

// Small fixed-size matrices and per-pixel planes read most clearly with explicit indices.
#![allow(clippy::needless_range_loop)]

mod batch;
mod elliptical;
mod elliptical_free;
mod fisher;
mod fitter;
mod grid;
mod method;
mod moments;
mod single;
mod symmetric;
#[cfg(test)]
mod tests;

pub use batch::{benchmark_windows, fit_batch, fit_batch_with_init};
pub use elliptical::EllipticalGaussian;
pub use elliptical_free::EllipticalGaussianFreeTheta;
pub use fisher::{crlb, fisher_poisson};
pub use fitter::{Fitter, OUT_OF_WINDOW_MARGIN_PX};
pub use grid::{FitScratch, PixelGrid};
pub use method::GaussianEstimate;
pub use moments::{AMPLITUDE_MIN, MLE_BACKGROUND_MIN, SIGMA_MIN_PX};
pub use single::SingleScratch;
pub use symmetric::SymmetricGaussian;

use super::lm::Eval;
use fitter::{lm_loop, start_point, Backend};
use grid::{planes, separable_exps, SEPARABLE_MAX};
use moments::{constrain_gaussian, SpotMoments};
use serde::{Deserialize, Serialize};

use super::FitStatus;
use crate::util::{fastmath, linalg};

/// Errors of the `fit` module (bad options, batch layout, Fisher/CRLB failures). Bad spots are not errors:
/// they are reported per fit as a [`FitStatus`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FitError {
    /// A field of [`FitOptions`] is out of range.
    #[error("invalid fit options: {0}")]
    InvalidOptions(&'static str),
    /// A model parameter given at construction is invalid (e.g. a non-finite angle).
    #[error("invalid model: {0}")]
    InvalidModel(&'static str),
    /// The batch buffer is not a whole number of `size × size` ROIs, or `size` is 0.
    #[error("ROI buffer of {len} values is not a whole number of {size}×{size} ROIs")]
    RoiLength {
        /// Length of the ROI buffer (values).
        len: usize,
        /// ROI side (px).
        size: usize,
    },
    /// The number of initial guesses differs from the number of ROIs.
    #[error("{inits} initial guesses for {rois} ROIs")]
    InitCount {
        /// Number of initial guesses given.
        inits: usize,
        /// Number of ROIs.
        rois: usize,
    },
    /// The window is empty (`width` or `height` is 0).
    #[error("empty {width}×{height} window")]
    EmptyWindow {
        /// Window width (px).
        width: usize,
        /// Window height (px).
        height: usize,
    },
    /// The model (plus read-noise variance) is not strictly positive and finite at a pixel, so the Poisson
    /// Fisher information is undefined.
    #[error("non-positive or non-finite expected value {value} at pixel centre ({x}, {y}) px")]
    NonPositiveMean {
        /// Pixel-centre x (px).
        x: f64,
        /// Pixel-centre y (px).
        y: f64,
        /// Expected value plus read variance at that pixel (e⁻).
        value: f64,
    },
    /// The Fisher matrix is singular (some parameter is not identifiable), so there is no finite CRLB.
    #[error("singular Fisher information matrix")]
    Singular,
    /// The rayon thread pool could not be built.
    #[error("cannot build thread pool: {0}")]
    ThreadPool(String),
}

/// The quantity minimised by the fitter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// Unweighted least squares `Σ (μ − d)²` (thesis Eq. 2.87); the default, for deconvolved images.
    #[default]
    LeastSquares,
    /// Poisson maximum likelihood (deviance `2Σ[μ − d − d ln(μ/d)]`), for raw photon-count ROIs (e⁻).
    PoissonMle,
}

/// Options of the Levenberg–Marquardt iteration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitOptions {
    /// Maximum number of LM steps (accepted or rejected) per fit; default 30.
    pub max_iterations: u32,
    /// Objective function; default [`Objective::LeastSquares`].
    pub objective: Objective,
    /// Relative tolerance on the objective change and on the step size (dimensionless); default 1e-6.
    pub tolerance: f64,
    /// Initial Marquardt damping λ (dimensionless, multiplies `diag H`); default 1e-3.
    pub lambda_init: f64,
    /// How least-squares standard errors are estimated; default [`LsErrorModel::Sandwich`]. Ignored for
    /// [`Objective::PoissonMle`] (which reports the Fisher-information CRLB).
    pub ls_errors: LsErrorModel,
    /// Floating-point precision of the model kernel; default [`FitPrecision::Auto`].
    pub precision: FitPrecision,
}

/// Arithmetic of the per-pixel model kernel and the sums over the window.
///
/// The LM iteration itself (damping, the linear solves, the convergence tests) is always in `f64`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitPrecision {
    /// Single precision (8 lanes per AVX2 instruction) where the model has such a kernel
    /// ([`EllipticalGaussian`] with least squares), the tolerance is at least
    /// [`SINGLE_PRECISION_MIN_TOLERANCE`] and the window's values are below 1e15 in magnitude; `f64`
    /// otherwise. The default: the fitted parameters differ from the `f64` path by < 0.01 of their
    /// standard error (tests), far below any statistical effect.
    #[default]
    Auto,
    /// Always `f64` (reference path, e.g. for tolerances below 1e-6).
    Double,
}

/// Smallest relative tolerance [`FitPrecision::Auto`] runs in single precision: objective sums in `f32`
/// carry relative rounding errors of ≈ 1e-7, so tighter tolerances need `f64`.
pub const SINGLE_PRECISION_MIN_TOLERANCE: f64 = 1e-6;

/// Noise model behind the standard errors of a least-squares fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LsErrorModel {
    /// Heteroscedasticity-consistent ("sandwich", HC2 of MacKinnon & White 1985) covariance
    /// `(JᵀJ)⁻¹ (Σᵢ rᵢ²/(1 − hᵢ) JᵢJᵢᵀ) (JᵀJ)⁻¹` with leverages `hᵢ = Jᵢᵀ(JᵀJ)⁻¹Jᵢ`: right whether or not
    /// the pixel noise variance depends on the signal (photon noise does: a spot's peak is much noisier
    /// than its background). The `1/(1 − hᵢ)` factor undoes the shrinkage of residuals at the
    /// high-leverage peak pixels, which carry the position information. The default.
    #[default]
    Sandwich,
    /// Classical `σ̂²·(JᵀJ)⁻¹` with `σ̂² = χ²/(n − N)`: assumes the same noise variance in every pixel; on
    /// photon-noise spots it underestimates the position error (by ≈ 2× at 2000 photons on a background
    /// of 10 e⁻/px, see the tests).
    Homoscedastic,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            objective: Objective::LeastSquares,
            tolerance: 1e-6,
            lambda_init: 1e-3,
            ls_errors: LsErrorModel::Sandwich,
            precision: FitPrecision::Auto,
        }
    }
}

impl FitOptions {
    /// Check ranges: `tolerance` finite and ≥ 0, `lambda_init` finite and > 0.
    ///
    /// # Errors
    /// [`FitError::InvalidOptions`] naming the offending field.
    pub fn validate(&self) -> Result<(), FitError> {
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return Err(FitError::InvalidOptions(
                "tolerance must be finite and >= 0",
            ));
        }
        if !(self.lambda_init.is_finite() && self.lambda_init > 0.0) {
            return Err(FitError::InvalidOptions(
                "lambda_init must be finite and > 0",
            ));
        }
        Ok(())
    }
}

/// Result of one fit of an `N`-parameter model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitResult<const N: usize> {
    /// Fitted parameters in the model's documented order (positions in px within the window).
    pub params: [f64; N],
    /// Standard error of each parameter (same units as `params`); NaN if not available.
    pub std_errors: [f64; N],
    /// Outcome of the fit.
    pub status: FitStatus,
    /// Final objective: residual sum of squares (LS) or Poisson deviance (MLE); NaN for invalid input.
    pub chi2: f64,
    /// Number of LM linear solves: accepted and rejected steps, plus the final step found negligible.
    pub iterations: u32,
}

impl<const N: usize> FitResult<N> {
    /// A result for input that could not be fitted: status [`FitStatus::InvalidInput`], NaN values.
    fn invalid() -> Self {
        Self {
            params: [f64::NAN; N],
            std_errors: [f64::NAN; N],
            status: FitStatus::InvalidInput,
            chi2: f64::NAN,
            iterations: 0,
        }
    }

    /// True if the status is [`FitStatus::Converged`].
    pub fn is_converged(&self) -> bool {
        self.status == FitStatus::Converged
    }
}

/// A spot model with analytic derivatives and `N` parameters, pluggable into [`Fitter`].
///
/// Coordinates are pixel-centre coordinates in px within the window, first pixel centre at (0.5, 0.5).
/// Implementations document their parameter order; the Jacobian must be exact (it is checked against
/// finite differences in the tests of every model).
pub trait FitModel<const N: usize>: Sync {
    /// Parameter names in order (for messages and tables).
    const PARAM_NAMES: [&'static str; N];

    /// Expected value `μ` at pixel centre `(x, y)` px; writes `∂μ/∂pₖ` into `grad[k]`.
    fn value_and_gradient(&self, params: &[f64; N], x: f64, y: f64, grad: &mut [f64; N]) -> f64;

    /// Values and Jacobian over a whole window: `values[i] = μ(xᵢ, yᵢ)` and `jac[k·stride + i] = ∂μᵢ/∂pₖ`
    /// for pixels `i < grid.len()` (row-major), `stride = grid.stride()`. Entries past `grid.len()` in each
    /// plane are ignored. The default calls [`FitModel::value_and_gradient`] per pixel; models override it
    /// with a vectorisable kernel.
    ///
    /// # Panics
    /// If `values.len() < grid.len()` or `jac.len() < N · grid.stride()`.
    fn evaluate_window(
        &self,
        params: &[f64; N],
        grid: &PixelGrid,
        values: &mut [f64],
        jac: &mut [f64],
    ) {
        let stride = grid.stride();
        let mut grad = [0.0; N];
        for (i, (&x, &y)) in grid.x().iter().zip(grid.y()).enumerate() {
            values[i] = self.value_and_gradient(params, x, y, &mut grad);
            for (k, g) in grad.iter().enumerate() {
                jac[k * stride + i] = *g;
            }
        }
    }

    /// A starting point computed from the window alone (`window.len() == width·height`, finite values;
    /// other input may give non-finite parameters but must not panic).
    fn initial_guess(&self, window: &[f32], width: usize, height: usize) -> [f64; N];

    /// Project parameters onto the model's feasible set in place (e.g. widths ≥ 0.3 px, amplitude > 0,
    /// and for [`Objective::PoissonMle`] a strictly positive background). Non-finite values stay non-finite.
    fn constrain(&self, params: &mut [f64; N], width: usize, height: usize, objective: Objective);

    /// Emitter position `(x, y)` in px within the window.
    fn position(&self, params: &[f64; N]) -> (f64, f64);

    /// The whole fit with this model's single-precision kernel, if it has one and `opts` allow it (see
    /// [`FitPrecision`]); `None` makes [`Fitter`] run the double-precision path. Called with a window
    /// already checked (length `width·height > N`, finite values). The default has no such kernel.
    #[inline(always)]
    fn fit_single_precision(
        &self,
        opts: &FitOptions,
        scratch: &mut SingleScratch,
        window: &[f32],
        width: usize,
        height: usize,
        init: Option<&[f64; N]>,
    ) -> Option<FitResult<N>> {
        let _ = (opts, scratch, window, width, height, init);
        None
    }
}
