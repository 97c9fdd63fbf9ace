//! [`RowStatus`], the codes of the `status` column: the fitter's outcome (0–4) and what the pipeline did
//! after the fit (5–8), each with its one-line description for the tables' metadata.

/// The `status` column's codes: what happened to one localisation. Codes 0–4 are the fitter's outcome
/// (the fitters' status codes, same numbers), 5–8 what the pipeline did after the fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
#[non_exhaustive]
pub enum RowStatus {
    /// The fit met its tolerance (code 0).
    Converged = 0,
    /// A fit hit the iteration limit (code 1).
    MaxIterations = 1,
    /// The fit's Hessian / Fisher matrix was not invertible (code 2).
    Singular = 2,
    /// The fitted position left its window (code 3).
    OutOfWindow = 3,
    /// The fit's input was invalid (code 4).
    InvalidInput = 4,
    /// z was clamped to the calibrated range (code 5).
    ZClamped = 5,
    /// Outside the channel map's triangulation; the global affine map was used (code 6).
    OutsideMap = 6,
    /// The spline MLE's goodness-of-fit flag: deviance or PSF-scale score out of bounds (code 7).
    ModelFlag = 7,
    /// The spline MLE failed; the Gaussian estimate was kept (code 8).
    MleFailed = 8,
}

impl RowStatus {
    /// Every status, in code order.
    pub const ALL: [RowStatus; 9] = [
        Self::Converged,
        Self::MaxIterations,
        Self::Singular,
        Self::OutOfWindow,
        Self::InvalidInput,
        Self::ZClamped,
        Self::OutsideMap,
        Self::ModelFlag,
        Self::MleFailed,
    ];

    /// The numeric code written to the `status` column.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The status with this code, or `None` for a code CKM does not define.
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.code() == code)
    }

    /// One-line description (as in the tables' metadata).
    pub fn description(self) -> &'static str {
        match self {
            Self::Converged => "converged",
            Self::MaxIterations => "a fit hit the iteration limit",
            Self::Singular => "the fit's Hessian was singular",
            Self::OutOfWindow => "the fitted position left its window",
            Self::InvalidInput => "invalid fit input",
            Self::ZClamped => "z clamped to the calibrated range",
            Self::OutsideMap => "outside the channel map triangulation (affine used)",
            Self::ModelFlag => "spline-MLE goodness-of-fit flag (deviance or PSF scale)",
            Self::MleFailed => "spline-MLE failed (Gaussian estimate kept)",
        }
    }
}
