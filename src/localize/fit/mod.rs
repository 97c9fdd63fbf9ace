//! Levenberg–Marquardt spot fitter: sub-pixel position, width, amplitude and background of one emitter in
//! a small window (thesis §2.6.2, Eq. 2.86–2.88), written by hand in the style of Gpufit / Cpufit.
//!
//! # What is fitted
//! A window is `width × height` pixels, row-major (`window[r·width + c]`, rows = y, columns = x), in
//! photoelectrons (or any linear intensity unit for deconvolved images). Pixel `(r, c)` is sampled at its
//! centre `(x, y) = (c + 0.5, r + 0.5)` px, so every position in this module is in pixels relative to the
//! window's top-left corner, first pixel centre at `(0.5, 0.5)` (CONVENTIONS.md). A [`FitModel`] gives the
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
//! < 0.01 standard errors (tests) and it is ≈ 2.5× faster (≈ 3 × 10⁵ fits/s per thread on 9×9
//! windows, `ckm bench fit`). Measured rates: `benches/fit.rs`, BENCHMARKS.md.
//!
//! ```
//! use ckm::localize::fit::{EllipticalGaussian, FitModel, FitOptions, FitStatus, Fitter};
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

mod elliptical;
mod elliptical_free;
#[cfg(target_arch = "x86_64")]
pub(crate) mod simd;
mod single;
mod symmetric;

pub use elliptical::EllipticalGaussian;
pub use elliptical_free::EllipticalGaussianFreeTheta;
pub use single::SingleScratch;
pub use symmetric::SymmetricGaussian;

use rayon::prelude::*;

use crate::util::simd::simd_active;
use crate::util::{fastmath, linalg};
use serde::{Deserialize, Serialize};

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

/// Outcome of one fit; [`FitStatus::code`] is the `status` column of the localisation table.
///
/// Codes: 0 converged, 1 maximum iterations reached, 2 singular (Hessian / Fisher matrix not
/// invertible: a parameter is not determined by the data), 3 fitted position more than 1 px outside the
/// window, 4 invalid input (wrong window size, non-finite pixel or initial guess).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum FitStatus {
    /// The iteration met the tolerance (code 0).
    Converged = 0,
    /// `max_iterations` steps were taken without meeting the tolerance (code 1).
    MaxIterations = 1,
    /// The damped or final Hessian was not positive definite (code 2).
    Singular = 2,
    /// The fitted position lies more than 1 px outside the window, or ran away mid-fit (code 3).
    OutOfWindow = 3,
    /// Wrong window size, a non-finite pixel or a non-finite initial guess (code 4).
    InvalidInput = 4,
}

impl FitStatus {
    /// Numeric status code for tables (see the type docs for the list).
    pub fn code(&self) -> u8 {
        *self as u8
    }

    /// The status with this code, or `None` for an unknown code.
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(Self::Converged),
            1 => Some(Self::MaxIterations),
            2 => Some(Self::Singular),
            3 => Some(Self::OutOfWindow),
            4 => Some(Self::InvalidInput),
            _ => None,
        }
    }

    /// Short lower-case name (`converged`, `max_iterations`, `singular`, `out_of_window`, `invalid_input`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::Converged => "converged",
            Self::MaxIterations => "max_iterations",
            Self::Singular => "singular",
            Self::OutOfWindow => "out_of_window",
            Self::InvalidInput => "invalid_input",
        }
    }
}

impl std::fmt::Display for FitStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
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

/// Pixel-centre coordinates of a `width × height` window in row-major order, with per-parameter planes
/// padded to `stride` (a multiple of [`PixelGrid::LANES`]) so the accumulation loops need no remainder.
#[derive(Debug, Clone, Default)]
pub struct PixelGrid {
    width: usize,
    height: usize,
    stride: usize,
    x: Vec<f64>,
    y: Vec<f64>,
    cols: Vec<u32>,
    rows: Vec<u32>,
}

impl PixelGrid {
    /// Padding granularity of the Jacobian planes (values).
    pub const LANES: usize = 8;

    /// The grid of a `width × height` window: pixel `i = r·width + c` has centre `(c + 0.5, r + 0.5)` px.
    pub fn new(width: usize, height: usize) -> Self {
        let n = width * height;
        let stride = n.div_ceil(Self::LANES) * Self::LANES;
        let mut x = Vec::with_capacity(n);
        let mut y = Vec::with_capacity(n);
        let mut cols = Vec::with_capacity(n);
        let mut rows = Vec::with_capacity(n);
        for r in 0..height {
            for c in 0..width {
                x.push(c as f64 + 0.5);
                y.push(r as f64 + 0.5);
                cols.push(c as u32);
                rows.push(r as u32);
            }
        }
        Self {
            width,
            height,
            stride,
            x,
            y,
            cols,
            rows,
        }
    }

    /// Window width (px, columns).
    pub fn width(&self) -> usize {
        self.width
    }

    /// Window height (px, rows).
    pub fn height(&self) -> usize {
        self.height
    }

    /// Number of pixels `width · height`.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True if the window has no pixels.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Length of one Jacobian plane (≥ `len()`, multiple of [`PixelGrid::LANES`]).
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Pixel-centre x of every pixel, row-major (px).
    pub fn x(&self) -> &[f64] {
        &self.x
    }

    /// Pixel-centre y of every pixel, row-major (px).
    pub fn y(&self) -> &[f64] {
        &self.y
    }

    /// Column index of every pixel, row-major (for separable kernels; truncated to `u32`).
    pub fn cols(&self) -> &[u32] {
        &self.cols
    }

    /// Row index of every pixel, row-major (for separable kernels; truncated to `u32`).
    pub fn rows(&self) -> &[u32] {
        &self.rows
    }
}

/// Largest window side (px) for which the separable Gaussian kernels are used (stack tables).
pub(crate) const SEPARABLE_MAX: usize = 64;

/// `count` Poisson-noise `size × size` windows of one elliptical Gaussian spot, for benchmarks
/// (`benches/fit.rs`, `ckm bench fit`): σ = 1.3 px, background 10 e⁻/px, 1000 / 2000 / 3000 photons for sides
/// ≤ 7, 8–9, ≥ 10 px, centre uniformly within ±0.5 px of the window centre. Returns the windows back to back
/// (row-major) and the true positions (px, centre of the first pixel at 0.5).
pub fn benchmark_windows(
    model: &EllipticalGaussian,
    size: usize,
    count: usize,
    seed: u64,
) -> (Vec<f32>, Vec<(f64, f64)>) {
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Poisson};
    let photons = match size {
        0..=7 => 1000.0,
        8..=9 => 2000.0,
        _ => 3000.0,
    };
    let (sx, sy) = (1.3, 1.3);
    let amp = photons / (2.0 * std::f64::consts::PI * sx * sy);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count * size * size);
    let mut truth = Vec::with_capacity(count);
    let mut grad = [0.0; 6];
    let c = size as f64 * 0.5;
    for _ in 0..count {
        let p = [
            c + rng.gen_range(-0.5..0.5),
            c + rng.gen_range(-0.5..0.5),
            sx,
            sy,
            amp,
            10.0,
        ];
        for i in 0..size * size {
            let (x, y) = ((i % size) as f64 + 0.5, (i / size) as f64 + 0.5);
            let mu = model.value_and_gradient(&p, x, y, &mut grad);
            let v = Poisson::new(mu).map_or(0.0, |d| d.sample(&mut rng));
            out.push(v as f32);
        }
        truth.push((p[0], p[1]));
    }
    (out, truth)
}

/// Column and row factors `exp(−hx·(x − x0)²)`, `exp(−hy·(y − y0)²)` of a separable Gaussian for a grid
/// whose sides are at most [`SEPARABLE_MAX`] px, else `None`.
#[inline(always)]
pub(crate) fn separable_exps(
    grid: &PixelGrid,
    x0: f64,
    y0: f64,
    hx: f64,
    hy: f64,
) -> Option<([f64; SEPARABLE_MAX], [f64; SEPARABLE_MAX])> {
    let (w, h) = (grid.width(), grid.height());
    if w > SEPARABLE_MAX || h > SEPARABLE_MAX {
        return None;
    }
    let mut ex = [0.0; SEPARABLE_MAX];
    let mut ey = [0.0; SEPARABLE_MAX];
    for (c, e) in ex[..w].iter_mut().enumerate() {
        let dx = c as f64 + 0.5 - x0;
        *e = fastmath::exp(-hx * dx * dx);
    }
    for (r, e) in ey[..h].iter_mut().enumerate() {
        let dy = r as f64 + 0.5 - y0;
        *e = fastmath::exp(-hy * dy * dy);
    }
    Some((ex, ey))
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

/// Reusable buffers of a [`Fitter`]: pixel grid, data, model values, weights, residuals, the Jacobian
/// planes and a second set of planes for the standard errors. Sized on the first window of a given shape; fitting further windows of that shape allocates
/// nothing.
#[derive(Debug, Clone, Default)]
pub struct FitScratch {
    grid: PixelGrid,
    data: Vec<f64>,
    values: Vec<f64>,
    weight: Vec<f64>,
    resid: Vec<f64>,
    jac: Vec<f64>,
    aux: Vec<f64>,
    /// Buffers of the single-precision kernels.
    single: SingleScratch,
}

impl FitScratch {
    /// Empty scratch; buffers are sized on first use.
    pub fn new() -> Self {
        Self::default()
    }

    /// Make the buffers fit a `width × height` window and an `n_params`-parameter model.
    fn prepare(&mut self, width: usize, height: usize, n_params: usize) {
        if self.grid.width() != width || self.grid.height() != height || self.grid.is_empty() {
            self.grid = PixelGrid::new(width, height);
            let stride = self.grid.stride();
            // Zero-filled: the padding past width·height must stay 0 in data, weights and residuals.
            self.data = vec![0.0; stride];
            self.values = vec![0.0; stride];
            self.weight = vec![0.0; stride];
            self.resid = vec![0.0; stride];
            self.jac = vec![0.0; stride * n_params];
            self.aux = vec![0.0; stride * n_params];
        } else if self.jac.len() != self.grid.stride() * n_params {
            self.jac = vec![0.0; self.grid.stride() * n_params];
            self.aux = vec![0.0; self.grid.stride() * n_params];
        }
    }
}

/// Objective, gradient and Gauss–Newton/Fisher Hessian at one parameter vector.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Eval<const N: usize> {
    /// χ² (LS) or deviance (MLE).
    pub(crate) obj: f64,
    /// Gradient `J̃ᵀr̃` (half the gradient of the objective).
    pub(crate) g: [f64; N],
    /// `J̃ᵀJ̃`.
    pub(crate) h: [[f64; N]; N],
}

impl<const N: usize> Eval<N> {
    /// All zeros.
    const ZERO: Self = Self {
        obj: 0.0,
        g: [0.0; N],
        h: [[0.0; N]; N],
    };
}

/// Dot product of two slices whose length is a multiple of 8 (8 partial sums, so it vectorises).
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    for (ca, cb) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for k in 0..8 {
            acc[k] += ca[k] * cb[k];
        }
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// Row `k` of `H = JᵀJ` (entries `l ≥ k`, mirrored) and `g[k] = J_kᵀr`.
///
/// Plain pairwise dot products: fusing several products per pass (sharing the loads of plane `k`) was
/// tried and is slower with SSE2, because LLVM's SLP vectoriser then pairs accumulators of different
/// products and spends more instructions on shuffles than the saved loads.
#[inline(always)]
fn hessian_row<const N: usize>(
    jac: &[f64],
    resid: &[f64],
    stride: usize,
    k: usize,
    g: &mut [f64; N],
    h: &mut [[f64; N]; N],
) {
    let jk = &jac[k * stride..(k + 1) * stride];
    g[k] = dot(jk, &resid[..stride]);
    for l in k..N {
        let v = dot(jk, &jac[l * stride..(l + 1) * stride]);
        h[k][l] = v;
        h[l][k] = v;
    }
}

/// Model evaluation and buffers behind the LM iteration ([`lm_loop`]): the double-precision path of any
/// [`FitModel`] ([`F64Backend`]) or a model's single-precision kernel ([`single`]).
pub(crate) trait Backend<const N: usize> {
    /// Model values, residuals and Jacobian at `p` into the backend's buffers; the objective (χ² or
    /// deviance), or `None` if it is not finite (or, for MLE, some `μ ≤ 0`).
    fn evaluate(&mut self, p: &[f64; N]) -> Option<f64>;
    /// `g = J̃ᵀr̃` and `H = J̃ᵀJ̃` of the last [`Backend::evaluate`] into `out` (not `out.obj`); false if
    /// not finite.
    fn normal_equations(&mut self, out: &mut Eval<N>) -> bool;
    /// HC2 sandwich standard errors from the buffers of the last evaluation (which must be at the
    /// result) and `h = JᵀJ` there.
    fn sandwich_std_errors(&mut self, h: &[[f64; N]; N]) -> Option<[f64; N]>;
}

/// The double-precision backend of any [`FitModel`]: Jacobian planes in [`FitScratch`]. `const_term =
/// Σ_{d>0} (d ln d − d)` turns the MLE sum into the deviance.
struct F64Backend<'a, M> {
    model: &'a M,
    s: &'a mut FitScratch,
    objective: Objective,
    const_term: f64,
}

impl<M: FitModel<N>, const N: usize> Backend<N> for F64Backend<'_, M> {
    /// Leaves `s.jac` (weighted for MLE) and `s.resid` at `p`.
    #[inline(always)]
    fn evaluate(&mut self, p: &[f64; N]) -> Option<f64> {
        let s = &mut *self.s;
        let n = s.grid.len();
        let stride = s.grid.stride();
        self.model
            .evaluate_window(p, &s.grid, &mut s.values, &mut s.jac);
        for plane in s.jac.chunks_exact_mut(stride) {
            plane[n..].fill(0.0);
        }
        let obj = match self.objective {
            Objective::LeastSquares => {
                for ((r, &mu), &d) in s.resid[..n]
                    .iter_mut()
                    .zip(&s.values[..n])
                    .zip(&s.data[..n])
                {
                    *r = mu - d;
                }
                dot(&s.resid, &s.resid)
            }
            Objective::PoissonMle => {
                // Over the padded length with μ = 1, d = 0 in the padding (corrected below), so the loops
                // have no remainder and vectorise, with the inlined ln.
                s.values[n..].fill(1.0);
                const L: usize = 4;
                let vc = s.values.as_chunks::<L>().0;
                let dc = &s.data.as_chunks::<L>().0[..vc.len()];
                // Separate simple loops: each vectorises on its own, a fused one does not.
                let (mut bad, mut sum_mu) = ([0.0f64; L], [0.0f64; L]);
                for v in vc {
                    for t in 0..L {
                        sum_mu[t] += v[t];
                        bad[t] += if v[t] > 0.0 { 0.0 } else { 1.0 };
                    }
                }
                if bad.iter().sum::<f64>() > 0.0 {
                    return None;
                }
                let mut sum_dlnmu = [0.0f64; L];
                for (v, d) in vc.iter().zip(dc) {
                    for t in 0..L {
                        sum_dlnmu[t] += d[t] * fastmath::ln(v[t]);
                    }
                }
                for (((w, r), &mu), &d) in s
                    .weight
                    .iter_mut()
                    .zip(s.resid.iter_mut())
                    .zip(&s.values)
                    .zip(&s.data)
                {
                    let wi = 1.0 / mu.sqrt();
                    *w = wi;
                    *r = (mu - d) * wi;
                }
                s.resid[n..].fill(0.0);
                for plane in s.jac.chunks_exact_mut(stride) {
                    for (j, &w) in plane.iter_mut().zip(&s.weight) {
                        *j *= w;
                    }
                }
                let sum_mu: f64 = sum_mu.iter().sum::<f64>() - (stride - n) as f64;
                2.0 * (sum_mu - sum_dlnmu.iter().sum::<f64>() + self.const_term)
            }
        };
        obj.is_finite().then_some(obj)
    }

    #[inline(always)]
    fn normal_equations(&mut self, out: &mut Eval<N>) -> bool {
        let stride = self.s.grid.stride();
        for k in 0..N {
            hessian_row(
                &self.s.jac,
                &self.s.resid,
                stride,
                k,
                &mut out.g,
                &mut out.h,
            );
        }
        out.g.iter().all(|v| v.is_finite()) && out.h.iter().flatten().all(|v| v.is_finite())
    }

    #[inline(always)]
    fn sandwich_std_errors(&mut self, h: &[[f64; N]; N]) -> Option<[f64; N]> {
        sandwich_std_errors(self.s, h)
    }
}

/// Sandwich (HC2) standard errors of a least-squares fit from the scratch buffers at the result: `h` is
/// `JᵀJ`, `s.jac` holds `J`, `s.resid` holds `r` (both zero past the window). Overwrites `s.aux`.
///
/// `se_k² = Σᵢ wᵢ tₖᵢ²` with the influence `tᵢ = (JᵀJ)⁻¹Jᵢ`, leverage `hᵢ = Jᵢᵀtᵢ` and
/// `wᵢ = rᵢ²/(1 − hᵢ)`, i.e. the diagonal of `(JᵀJ)⁻¹ (Σ wᵢ JᵢJᵢᵀ) (JᵀJ)⁻¹`. One pass over the pixels writes
/// `wᵢ tₖᵢ²` into `N` planes (a loop without reductions, which the compiler vectorises across pixels),
/// then `N` plane sums.
#[inline(always)]
fn sandwich_std_errors<const N: usize>(s: &mut FitScratch, h: &[[f64; N]; N]) -> Option<[f64; N]> {
    let n = s.grid.len();
    let stride = s.grid.stride();
    let inv = linalg::inverse(h)?;
    let jac = &s.jac[..N * stride];
    let js: [&[f64]; N] = std::array::from_fn(|k| &jac[k * stride..k * stride + n]);
    let resid = &s.resid[..n];
    let mut outs = planes::<_, N>(&mut s.aux, stride, n);
    // Explicit loops: `array::from_fn` closures are not always inlined here, which made this loop
    // scalar function calls (measured 2× slower).
    for i in 0..n {
        let mut j = [0.0; N];
        for k in 0..N {
            j[k] = js[k][i];
        }
        let mut t = [0.0; N];
        let mut lev = 0.0;
        for k in 0..N {
            let mut v = 0.0;
            for m in 0..N {
                v += inv[k][m] * j[m];
            }
            t[k] = v;
            lev += j[k] * v;
        }
        let w = resid[i] * resid[i] / (1.0 - lev).max(1e-9);
        for k in 0..N {
            outs[k][i] = w * t[k] * t[k];
        }
    }
    let mut se = [0.0; N];
    for (e, out) in se.iter_mut().zip(outs.iter_mut()) {
        let mut acc = [0.0f64; 4];
        let chunks = out.as_chunks::<4>();
        for c in chunks.0 {
            for t in 0..4 {
                acc[t] += c[t];
            }
        }
        let tail: f64 = chunks.1.iter().sum();
        *e = ((acc[0] + acc[2]) + (acc[1] + acc[3]) + tail).sqrt();
    }
    Some(se)
}

/// Bounds of the Marquardt damping λ (keep it from underflowing to 0 or overflowing in long runs).
const LAMBDA_MIN: f64 = 1e-15;
/// See [`LAMBDA_MIN`].
const LAMBDA_MAX: f64 = 1e15;

/// Largest damping λ at which a step's predicted objective decrease is trusted to declare convergence
/// without evaluating the step (the damped step is then within ~1 % of the Gauss–Newton step).
const PREDICT_LAMBDA_MAX: f64 = 1e-2;

/// Margin (px) by which the fitted position may lie outside the window before the fit is
/// [`FitStatus::OutOfWindow`].
pub const OUT_OF_WINDOW_MARGIN_PX: f64 = 1.0;

/// True if `(x, y)` lies more than `margin` px outside a `width × height` window (or is NaN).
#[inline]
fn outside(pos: (f64, f64), width: usize, height: usize, margin: f64) -> bool {
    let (x, y) = pos;
    !(x >= -margin && x <= width as f64 + margin && y >= -margin && y <= height as f64 + margin)
}

/// A reusable Levenberg–Marquardt fitter for one model: owns the model, the options and the scratch
/// buffers, so repeated [`Fitter::fit`] calls on equally sized windows allocate nothing.
#[derive(Debug, Clone)]
pub struct Fitter<M: FitModel<N>, const N: usize> {
    model: M,
    opts: FitOptions,
    scratch: FitScratch,
}

impl<M: FitModel<N>, const N: usize> Fitter<M, N> {
    /// A fitter for `model` with options `opts`.
    ///
    /// # Errors
    /// [`FitError::InvalidOptions`] if `opts` fails [`FitOptions::validate`].
    pub fn new(model: M, opts: FitOptions) -> Result<Self, FitError> {
        opts.validate()?;
        Ok(Self {
            model,
            opts,
            scratch: FitScratch::new(),
        })
    }

    /// The model being fitted.
    pub fn model(&self) -> &M {
        &self.model
    }

    /// The iteration options.
    pub fn options(&self) -> &FitOptions {
        &self.opts
    }

    /// Fit one window (`width × height` px, row-major, rows = y) starting from `init` (parameters in the
    /// model's order) or, if `None`, from [`FitModel::initial_guess`]. Never panics: a wrong window length,
    /// an empty window, fewer pixels than parameters, a non-finite pixel or initial guess give
    /// [`FitStatus::InvalidInput`]; a position more than [`OUT_OF_WINDOW_MARGIN_PX`] outside the window
    /// gives [`FitStatus::OutOfWindow`].
    pub fn fit(
        &mut self,
        window: &[f32],
        width: usize,
        height: usize,
        init: Option<&[f64; N]>,
    ) -> FitResult<N> {
        #[cfg(target_arch = "x86_64")]
        if simd_active() {
            return simd::fit_avx2(self, window, width, height, init);
        }
        self.fit_impl(window, width, height, init)
    }

    /// The body of [`Fitter::fit`], inlined into each instruction-set variant (see [`simd`]).
    #[inline(always)]
    fn fit_impl(
        &mut self,
        window: &[f32],
        width: usize,
        height: usize,
        init: Option<&[f64; N]>,
    ) -> FitResult<N> {
        let n = match width.checked_mul(height) {
            Some(n) if n > N && window.len() == n => n,
            _ => return FitResult::invalid(),
        };
        if !window.iter().all(|v| v.is_finite()) {
            return FitResult::invalid();
        }
        if let Some(r) = self.model.fit_single_precision(
            &self.opts,
            &mut self.scratch.single,
            window,
            width,
            height,
            init,
        ) {
            return r;
        }
        let objective = self.opts.objective;
        let model = &self.model;
        let s = &mut self.scratch;
        s.prepare(width, height, N);

        let mut const_term = 0.0;
        match objective {
            Objective::LeastSquares => {
                for (d, &v) in s.data[..n].iter_mut().zip(window) {
                    *d = f64::from(v);
                }
            }
            Objective::PoissonMle => {
                for (d, &v) in s.data[..n].iter_mut().zip(window) {
                    let c = f64::from(v).max(0.0);
                    *d = c;
                    if c > 0.0 {
                        const_term += c * fastmath::ln(c) - c;
                    }
                }
            }
        }
        let guess = || model.initial_guess(window, width, height);
        let Some(p) = start_point(model, init, guess, width, height, objective) else {
            return FitResult::invalid();
        };
        let mut backend = F64Backend {
            model,
            s,
            objective,
            const_term,
        };
        lm_loop(model, &self.opts, &mut backend, p, width, height, n)
    }
}

/// The constrained starting point of a fit: `init` or `guess()`; `None` if not finite.
#[inline(always)]
pub(crate) fn start_point<M: FitModel<N>, const N: usize>(
    model: &M,
    init: Option<&[f64; N]>,
    guess: impl FnOnce() -> [f64; N],
    width: usize,
    height: usize,
    objective: Objective,
) -> Option<[f64; N]> {
    let mut p = match init {
        Some(p0) => *p0,
        None => guess(),
    };
    if !p.iter().all(|v| v.is_finite()) {
        return None;
    }
    model.constrain(&mut p, width, height, objective);
    Some(p)
}

/// The Levenberg–Marquardt iteration (module docs) from the constrained start `p` on a `width × height`
/// window of `n` pixels whose data the backend holds; standard errors and status as documented on
/// [`Fitter::fit`]. `g` and `H` are computed only at accepted points.
#[inline(always)]
pub(crate) fn lm_loop<M: FitModel<N>, B: Backend<N>, const N: usize>(
    model: &M,
    opts: &FitOptions,
    backend: &mut B,
    mut p: [f64; N],
    width: usize,
    height: usize,
    n: usize,
) -> FitResult<N> {
    let objective = opts.objective;
    let tol = opts.tolerance;
    // Two evaluation slots: `evals[cur]` is at `p`, the other receives trials (no copies).
    let mut evals = [Eval::<N>::ZERO; 2];
    let mut cur = 0;
    match backend.evaluate(&p) {
        Some(obj) => evals[0].obj = obj,
        None => return FitResult::invalid(),
    }
    if !backend.normal_equations(&mut evals[0]) {
        return FitResult::invalid();
    }
    // True while the backend's buffers (Jacobian, residuals) hold the evaluation at `p`.
    let mut scratch_at_p = true;

    let runaway = width.max(height) as f64;
    let mut lambda = opts.lambda_init;
    let mut status = FitStatus::MaxIterations;
    let mut iterations = 0;
    let mut chol = [[0.0; N]; N];
    while iterations < opts.max_iterations {
        iterations += 1;
        let (lo, hi) = evals.split_at_mut(1);
        let (at_p, trial_eval) = if cur == 0 {
            (&lo[0], &mut hi[0])
        } else {
            (&hi[0], &mut lo[0])
        };
        if !linalg::cholesky_damped(&at_p.h, lambda, &mut chol) {
            status = FitStatus::Singular;
            break;
        }
        let delta = linalg::cholesky_solve(&chol, &at_p.g.map(|v| -v));
        let mut trial = p;
        for (t, d) in trial.iter_mut().zip(&delta) {
            *t += d;
        }
        model.constrain(&mut trial, width, height, objective);
        if !trial.iter().all(|v| v.is_finite()) {
            status = FitStatus::Singular;
            break;
        }
        let step: [f64; N] = std::array::from_fn(|k| trial[k] - p[k]);
        if step
            .iter()
            .zip(&p)
            .all(|(d, q)| d.abs() <= tol * (q.abs() + tol))
        {
            // Negligible step: p is the minimum to within the tolerance.
            status = FitStatus::Converged;
            break;
        }
        if lambda <= PREDICT_LAMBDA_MAX {
            // Decrease predicted by the quadratic model, obj(p + d) ≈ obj + 2gᵀd + dᵀHd (LS: χ² with
            // g = Jᵀr, H = JᵀJ; MLE: the deviance's Fisher-scoring model). Below the tolerance, the
            // step is not worth evaluating.
            let mut pred = 0.0;
            for k in 0..N {
                let hd: f64 = (0..N).map(|l| at_p.h[k][l] * step[l]).sum();
                pred -= step[k] * (2.0 * at_p.g[k] + hd);
            }
            if pred >= 0.0 && pred <= tol * at_p.obj {
                status = FitStatus::Converged;
                break;
            }
        }
        let trial_obj = backend.evaluate(&trial);
        scratch_at_p = false;
        let accepted = match trial_obj {
            Some(obj) if obj <= at_p.obj => {
                trial_eval.obj = obj;
                backend.normal_equations(trial_eval)
            }
            _ => false,
        };
        if accepted {
            let small_change = at_p.obj - trial_eval.obj <= tol * trial_eval.obj;
            p = trial;
            cur = 1 - cur;
            scratch_at_p = true;
            lambda = (lambda * 0.1).max(LAMBDA_MIN);
            if small_change {
                status = FitStatus::Converged;
                break;
            }
            if outside(model.position(&p), width, height, runaway) {
                status = FitStatus::OutOfWindow;
                break;
            }
        } else {
            lambda = (lambda * 10.0).min(LAMBDA_MAX);
            if let Some(obj) = trial_obj {
                if obj > at_p.obj && obj - at_p.obj <= tol * at_p.obj {
                    // The objective is flat to within the tolerance around p.
                    status = FitStatus::Converged;
                    break;
                }
            }
        }
    }

    let mut std_errors = [f64::NAN; N];
    if matches!(status, FitStatus::Converged | FitStatus::MaxIterations) {
        let h = &evals[cur].h;
        let errors = match (objective, opts.ls_errors) {
            (Objective::PoissonMle, _) => linalg::inverse_diagonal(h).map(|d| d.map(f64::sqrt)),
            (Objective::LeastSquares, LsErrorModel::Homoscedastic) => {
                let var = evals[cur].obj / (n - N) as f64;
                linalg::inverse_diagonal(h).map(|d| d.map(|v| (v * var).sqrt()))
            }
            (Objective::LeastSquares, LsErrorModel::Sandwich) => {
                // The buffers may hold the last (rejected) trial: re-evaluate at the result (it was
                // evaluated before, so this succeeds).
                if scratch_at_p || backend.evaluate(&p).is_some() {
                    backend.sandwich_std_errors(h)
                } else {
                    None
                }
            }
        };
        match errors {
            Some(e) => std_errors = e,
            None => status = FitStatus::Singular,
        }
    }
    if outside(model.position(&p), width, height, OUT_OF_WINDOW_MARGIN_PX) {
        status = FitStatus::OutOfWindow;
    }
    FitResult {
        params: p,
        std_errors,
        status,
        chi2: evals[cur].obj,
        iterations,
    }
}

/// Fit many square ROIs in parallel: `rois` holds `size × size` windows back to back (each row-major),
/// fitted from the model's initial guess with one [`Fitter`] per rayon worker. `threads = 0` uses the
/// global rayon pool, otherwise a pool of that many threads. Results are in ROI order.
///
/// # Errors
/// [`FitError::InvalidOptions`], [`FitError::RoiLength`] if `size` is 0 or `rois.len()` is not a
/// multiple of `size²`, [`FitError::ThreadPool`].
pub fn fit_batch<M, const N: usize>(
    model: &M,
    opts: &FitOptions,
    rois: &[f32],
    size: usize,
    threads: usize,
) -> Result<Vec<FitResult<N>>, FitError>
where
    M: FitModel<N> + Clone,
{
    batch(model, opts, rois, size, None, threads)
}

/// Like [`fit_batch`] but starting ROI `i` from `inits[i]` (parameters in the model's order, positions in
/// px within that ROI).
///
/// # Errors
/// As [`fit_batch`], plus [`FitError::InitCount`] if `inits.len()` differs from the number of ROIs.
pub fn fit_batch_with_init<M, const N: usize>(
    model: &M,
    opts: &FitOptions,
    rois: &[f32],
    size: usize,
    inits: &[[f64; N]],
    threads: usize,
) -> Result<Vec<FitResult<N>>, FitError>
where
    M: FitModel<N> + Clone,
{
    batch(model, opts, rois, size, Some(inits), threads)
}

/// Shared implementation of the batch entry points.
fn batch<M, const N: usize>(
    model: &M,
    opts: &FitOptions,
    rois: &[f32],
    size: usize,
    inits: Option<&[[f64; N]]>,
    threads: usize,
) -> Result<Vec<FitResult<N>>, FitError>
where
    M: FitModel<N> + Clone,
{
    opts.validate()?;
    let n = size.checked_mul(size).unwrap_or(0);
    if n == 0 || !rois.len().is_multiple_of(n) {
        return Err(FitError::RoiLength {
            len: rois.len(),
            size,
        });
    }
    let count = rois.len() / n;
    if let Some(inits) = inits {
        if inits.len() != count {
            return Err(FitError::InitCount {
                inits: inits.len(),
                rois: count,
            });
        }
    }
    let opts = *opts;
    let make = || Fitter {
        model: model.clone(),
        opts,
        scratch: FitScratch::new(),
    };
    let run = || -> Vec<FitResult<N>> {
        rois.par_chunks_exact(n)
            .enumerate()
            .map_init(make, |f, (i, roi)| {
                f.fit(roi, size, size, inits.and_then(|v| v.get(i)))
            })
            .collect()
    };
    if threads == 0 {
        Ok(run())
    } else {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| FitError::ThreadPool(e.to_string()))?;
        Ok(pool.install(run))
    }
}

/// Poisson Fisher information `I = Σᵢ ∂μᵢ ∂μᵢᵀ / (μᵢ + read_var_e2)` of `model` at `params` over a
/// `width × height` window (e⁻ units; `read_var_e2` is an added Gaussian variance per pixel in e⁻², e.g.
/// `(read_noise_e)²`, or `var_adu/gain²` for sCMOS, the usual shifted-Poisson approximation).
///
/// # Errors
/// [`FitError::EmptyWindow`]; [`FitError::NonPositiveMean`] if `μ + read_var_e2` is not strictly positive
/// and finite at some pixel (or `read_var_e2` is negative / non-finite).
pub fn fisher_poisson<M: FitModel<N>, const N: usize>(
    model: &M,
    params: &[f64; N],
    width: usize,
    height: usize,
    read_var_e2: f64,
) -> Result<[[f64; N]; N], FitError> {
    if width == 0 || height == 0 {
        return Err(FitError::EmptyWindow { width, height });
    }
    if !(read_var_e2.is_finite() && read_var_e2 >= 0.0) {
        return Err(FitError::NonPositiveMean {
            x: f64::NAN,
            y: f64::NAN,
            value: read_var_e2,
        });
    }
    let mut fisher = [[0.0; N]; N];
    let mut grad = [0.0; N];
    for r in 0..height {
        for c in 0..width {
            let (x, y) = (c as f64 + 0.5, r as f64 + 0.5);
            let var = model.value_and_gradient(params, x, y, &mut grad) + read_var_e2;
            if !(var > 0.0 && var.is_finite() && grad.iter().all(|g| g.is_finite())) {
                return Err(FitError::NonPositiveMean { x, y, value: var });
            }
            for k in 0..N {
                let gk = grad[k] / var;
                for l in k..N {
                    fisher[k][l] += gk * grad[l];
                }
            }
        }
    }
    for k in 0..N {
        for l in 0..k {
            fisher[k][l] = fisher[l][k];
        }
    }
    Ok(fisher)
}

/// Cramér–Rao lower bound: the standard deviation `√(I⁻¹)ₖₖ` of each parameter (parameter units) for a
/// Fisher matrix `I` (e.g. from [`fisher_poisson`]).
///
/// # Errors
/// [`FitError::Singular`] if `I` is not positive definite.
pub fn crlb<const N: usize>(fisher: &[[f64; N]; N]) -> Result<[f64; N], FitError> {
    let diag = linalg::inverse_diagonal(fisher).ok_or(FitError::Singular)?;
    Ok(diag.map(f64::sqrt))
}

/// Split a Jacobian buffer into its `K` planes of `stride` values, each trimmed to its first `n` entries.
///
/// # Panics
/// If `jac.len() < K · stride` or `n > stride`.
#[inline(always)]
pub(crate) fn planes<T, const K: usize>(jac: &mut [T], stride: usize, n: usize) -> [&mut [T]; K] {
    assert!(
        jac.len() >= K * stride && n <= stride,
        "Jacobian buffer too short"
    );
    let mut it = jac.chunks_exact_mut(stride);
    std::array::from_fn(|_| {
        let plane: &mut [T] = it.next().unwrap_or_default();
        &mut plane[..n]
    })
}

/// Moments of a window used by the Gaussian models' initial guesses.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SpotMoments {
    /// Background-subtracted centroid x (px).
    pub x: f64,
    /// Background-subtracted centroid y (px).
    pub y: f64,
    /// Peak value minus background (≥ a tiny positive number).
    pub amplitude: f64,
    /// Mean of the border pixels.
    pub background: f64,
    /// Second central moments (px²) of the positive background-subtracted signal.
    pub mxx: f64,
    /// See `mxx`.
    pub myy: f64,
    /// See `mxx`.
    pub mxy: f64,
    /// Sum of the positive background-subtracted signal.
    pub mass: f64,
}

impl SpotMoments {
    /// Moments of a finite `width × height` window (`window.len() == width·height ≥ 1`); all NaN if the
    /// size does not match (never panics).
    pub(crate) fn of(window: &[f32], width: usize, height: usize) -> Self {
        if width == 0 || height == 0 || width.checked_mul(height) != Some(window.len()) {
            return Self {
                x: f64::NAN,
                y: f64::NAN,
                amplitude: f64::NAN,
                background: f64::NAN,
                mxx: f64::NAN,
                myy: f64::NAN,
                mxy: f64::NAN,
                mass: f64::NAN,
            };
        }
        // Pass 1: peak, total, and the background = mean of the border ring (the whole window if it is
        // thinner than 3 px).
        let mut peak = f32::NEG_INFINITY;
        let mut total = 0.0f64;
        for row in window.chunks_exact(width) {
            let mut rs = 0.0f32;
            for &v in row {
                peak = peak.max(v);
                rs += v;
            }
            total += f64::from(rs);
        }
        let background = if width < 3 || height < 3 {
            total / window.len() as f64
        } else {
            let mut ring = 0.0f64;
            for &v in window[..width]
                .iter()
                .chain(&window[(height - 1) * width..])
            {
                ring += f64::from(v);
            }
            for r in 1..height - 1 {
                ring += f64::from(window[r * width]) + f64::from(window[r * width + width - 1]);
            }
            ring / (2 * width + 2 * (height - 2)) as f64
        };
        let amplitude = (f64::from(peak) - background).max(1e-9 * (1.0 + background.abs()));
        // Pass 2: raw moments of the positive background-subtracted signal.
        let (mut m0, mut mx, mut my, mut mxx, mut myy, mut mxy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (r, row) in window.chunks_exact(width).enumerate() {
            let y = r as f64 + 0.5;
            let (mut s0, mut sx, mut sxx) = (0.0, 0.0, 0.0);
            for (c, &v) in row.iter().enumerate() {
                let w = (f64::from(v) - background).max(0.0);
                let x = c as f64 + 0.5;
                s0 += w;
                sx += w * x;
                sxx += w * x * x;
            }
            m0 += s0;
            mx += sx;
            mxx += sxx;
            my += s0 * y;
            myy += s0 * y * y;
            mxy += sx * y;
        }
        if m0 > 0.0 {
            let (x, y) = (mx / m0, my / m0);
            Self {
                x,
                y,
                amplitude,
                background,
                mxx: (mxx / m0 - x * x).max(0.0),
                myy: (myy / m0 - y * y).max(0.0),
                mxy: mxy / m0 - x * y,
                mass: m0,
            }
        } else {
            Self {
                x: width as f64 * 0.5,
                y: height as f64 * 0.5,
                amplitude,
                background,
                mxx: 0.0,
                myy: 0.0,
                mxy: 0.0,
                mass: 0.0,
            }
        }
    }

    /// Geometric-mean Gaussian width `√(σx·σy)` implied by mass and amplitude (`mass = 2π·A·σx·σy`), px,
    /// clamped to `[0.5, max(width, height)/2]`.
    pub(crate) fn sigma_from_mass(&self, width: usize, height: usize) -> f64 {
        let hi = (width.max(height) as f64 * 0.5).max(0.5);
        let s = (self.mass / (2.0 * std::f64::consts::PI * self.amplitude)).sqrt();
        if s.is_finite() {
            s.clamp(0.5, hi)
        } else {
            1.0f64.clamp(0.5, hi)
        }
    }
}

/// Smallest width σ (px) any Gaussian model may take.
pub const SIGMA_MIN_PX: f64 = 0.3;
/// Smallest background (e⁻/px) allowed under [`Objective::PoissonMle`] (keeps `μ > 0`).
pub const MLE_BACKGROUND_MIN: f64 = 1e-3;
/// Smallest amplitude allowed (intensity units); keeps the position derivatives from vanishing exactly.
pub const AMPLITUDE_MIN: f64 = 1e-10;

/// Shared constraint of the Gaussian models: `sigma ∈ [SIGMA_MIN_PX, 2·max(width, height)]`,
/// `amplitude ≥ AMPLITUDE_MIN`, and `background ≥ MLE_BACKGROUND_MIN` for MLE. NaN stays NaN.
#[inline]
pub(crate) fn constrain_gaussian(
    sigmas: &mut [f64],
    amplitude: &mut f64,
    background: &mut f64,
    width: usize,
    height: usize,
    objective: Objective,
) {
    let sigma_max = 2.0 * width.max(height) as f64;
    for s in sigmas {
        *s = s.clamp(SIGMA_MIN_PX, sigma_max.max(SIGMA_MIN_PX));
    }
    // Comparisons (not f64::max) so that NaN stays NaN and is caught by the fitter.
    if *amplitude < AMPLITUDE_MIN {
        *amplitude = AMPLITUDE_MIN;
    }
    if objective == Objective::PoissonMle && *background < MLE_BACKGROUND_MIN {
        *background = MLE_BACKGROUND_MIN;
    }
}

#[cfg(test)]
pub(crate) mod tests;
