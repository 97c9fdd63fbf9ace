//! Scoring localisations: against simulated ground truth (SMLM Challenge 2016 metrics) and, without truth,
//! from two acquisitions of the same beads (experimental precision, thesis §4.4, Eq. 4.8).
//!
//! - `matching.rs`: [`score`], optimal gated matching of localisations to truth (Hungarian algorithm on
//!   each connected component, `hungarian.rs`) and the Jaccard, RMSE, bias and efficiency metrics;
//! - `ideal.rs`: [`ideal_scores`], what a CRLB-efficient estimator that finds every emitter can reach
//!   under the same gates;
//! - `precision.rs`: [`repeat_precision`], σ per z bin from repeated acquisitions, with a
//!   Kolmogorov–Smirnov normality test of the differences (`ks.rs`);
//! - `grid.rs`: the fixed-radius neighbour search both matchers use.

mod grid;
mod hungarian;
mod ideal;
mod ks;
mod matching;
mod precision;

#[cfg(test)]
mod tests;

pub use hungarian::Hungarian;
pub use ideal::{
    gate_probability, ideal_scores, ideal_scores_for_setup, IdealScores, MAX_IDEAL_BACKGROUNDS,
};
pub use ks::{kolmogorov_sf, ks_test_normal, normal_cdf, KsTest};
pub use matching::{score, MatchPair, ScoreParams, ScoreReport};
pub use precision::{
    repeat_precision, repeat_precision_alternate_frames, FramePairing, PrecisionBin,
    PrecisionParams, PrecisionReport, RepeatPair,
};

/// Errors from scoring.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ScoreError {
    /// A parameter is NaN, infinite, or out of range.
    #[error("parameter {name} = {value} is invalid: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Value given.
        value: f64,
        /// What is required.
        reason: &'static str,
    },
    /// A cost matrix has the wrong size or a non-finite entry.
    #[error("cost matrix: {0}")]
    CostMatrix(String),
    /// An input table is empty.
    #[error("the {0} table is empty")]
    Empty(&'static str),
    /// A truth row cannot be used for the ideal scores (photons ≤ 0, non-finite z, negative background).
    #[error("truth row with invalid photons / z / background: {0}")]
    InvalidTruth(String),
    /// The Cramér–Rao bound could not be computed.
    #[error(transparent)]
    Bound(#[from] crate::instrument::crlb::CrlbError),
}

/// Ok if `value` is finite and > 0, else [`ScoreError::InvalidParameter`] naming it.
fn positive_finite(name: &'static str, value: f64) -> Result<(), ScoreError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ScoreError::InvalidParameter {
            name,
            value,
            reason: "must be finite and > 0",
        })
    }
}

/// Ok if `value` is finite and ≥ 0, else [`ScoreError::InvalidParameter`] naming it.
fn non_negative_finite(name: &'static str, value: f64) -> Result<(), ScoreError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ScoreError::InvalidParameter {
            name,
            value,
            reason: "must be finite and >= 0",
        })
    }
}
