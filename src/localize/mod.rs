//! Point localisation (thesis §2.6.2, §2.7.2, §4.4): each frame goes deconvolve → detect → pair → fit →
//! convert (disparity → z, lateral correction) → table rows, and [`run`] streams a movie through it.
//!
//! The stages, in the order [`Localizer::frame`] runs them:
//! - [`deconvolve`]: photoelectrons of each channel, Wiener-deconvolved with the channel's in-focus PSF
//!   from the calibration (same NSR as the calibration, so the disparity tables apply);
//! - [`detect`]: robust background and noise, threshold, local maxima, weighted centroid; detections below
//!   the local noise or on a brighter detection's side lobes are dropped (`noise`);
//! - pairing: a channel-1 detection `q₁` and a channel-2 detection `q₂` pair when `q₂ − F(q₁)` (F the
//!   focus channel map) lies within `pair_max_perp_px` of the calibrated disparity segment, mutual best
//!   first; joint biplane detection and residual detection add pairs the per-channel thresholds miss
//!   (`joint`);
//! - [`fit`]: each pair's channels by the elliptical-Gaussian LM on the deconvolved frames (`spots`), the
//!   estimate every method starts from; [`LocalizeMethod`] chooses the fitter that turns the estimates into
//!   results (the Gaussian estimate itself, or the joint spline MLE on the raw frames);
//! - conversion (`convert`): z from the signed disparity through the per-section tables, x, y from both
//!   channels with the cubic translation removed, uncertainties propagated through the whole chain;
//!   intensities in photons through the profile's intensity scale (`intensity`).
//!
//! The `status` column holds [`crate::io::table::RowStatus`] codes ([`status_codes_json`] lists those the
//! pipeline writes). Fits that failed (singular, out of window, invalid) produce no row; they are counted in
//! [`FrameStats`].

// Per-channel arrays ([0] = reference channel, [1] = second) are indexed together.
#![allow(clippy::needless_range_loop)]

pub mod deconvolve;
pub mod detect;
pub mod fit;
pub mod metadata;
pub mod pair;

mod convert;
mod frame;
mod intensity;
mod joint;
mod localizer;
mod noise;
pub(crate) use noise::fold_peak_envelope;
mod params;
mod rows;
mod run;
mod spots;
mod stats;
#[cfg(test)]
mod tests;

pub use intensity::{intensity_scale, model_lateral_offset_nm, INTENSITY_SCALE_DEPTHS};
pub use localizer::{FrameResult, LocalizeScratch, Localizer};
pub use params::{
    LateralMode, LocalizeMethod, LocalizeParams, JOINT_THRESHOLD_SIGMA, RESIDUAL_NSR,
    RESIDUAL_THRESHOLD_SIGMA, SPLINE_MLE_JOINT_THRESHOLD_SIGMA,
};
pub use run::{run, RunStats, PIPELINE_FRAMES_PER_WORKER};
pub use stats::{status_codes_json, FrameStats, ModelCheck, MODEL_WARN_MEAN_Z, MODEL_WARN_T};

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
