//! The fitters of the localisation pipeline, one module per fitter: [`gaussian`] (elliptical Gaussians by
//! Levenberg–Marquardt on the deconvolved frames: the estimate every method starts from, and the Gaussian
//! method) and [`spline_mle`] (the joint biplane Poisson MLE with the calibrated spline PSFs on the raw
//! frames). Both implement [`FrameFitter`], the interface the pipeline calls (`method`), and both iterate
//! with the one Levenberg–Marquardt loop (`lm`) over their own problem. [`FitStatus`] is the outcome of one
//! fit, shared by both.

pub mod gaussian;
pub(crate) mod lm;
mod method;
pub mod spline_mle;

pub use method::{EmitterFit, FitCounts, FitterScratch, FrameData, FrameFitter, RowFit};

use serde::{Deserialize, Serialize};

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
