//! The interface between the pipeline and its fitter ([`FrameFitter`]): what a fitter is given of a frame,
//! what it returns, and the counts it adds to the frame's statistics.
//!
//! The pipeline detects and pairs emitters and fits each pair's channels with the elliptical Gaussian: that
//! *estimate* (position, widths, disparity → z, the uncertainties of the whole chain) is a table row, and
//! every method starts from it. The fitter turns the frame's estimates into results: [`FrameFitter::begin`]
//! with all of them, then — when it keeps a model of the frame's emitters and residual detection is on —
//! [`FrameFitter::add`] for each candidate the pipeline finds in the residual of
//! [`FrameFitter::frame_model`], then [`FrameFitter::finish`], which lists the rows to write: each an
//! estimate with the fits ([`EmitterFit`]) written over it in order. The pipeline writes the rows; it does not
//! know which fitter ran. A new fitter is a module implementing this trait plus one line where
//! [`crate::localize::LocalizeMethod`] chooses it ([`crate::localize::Localizer::new`]).

use std::any::Any;

use ndarray::Array2;

use super::FitStatus;
use crate::io::table::Localization;

/// What a fitter is given of a frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameData<'a> {
    /// Per channel its region of the frame in photoelectrons (rows = y, e⁻), before deconvolution.
    pub chan: &'a [Array2<f32>; 2],
    /// Uniform read-noise variance per channel (e⁻²).
    pub read_var_e2: [f64; 2],
    /// Added to a row's `z_nm` to get the calibration's z (nm): the nominal focus when z is reported
    /// relative to it, else 0.
    pub z_offset_nm: f64,
}

/// One emitter as a fitter reports it, in the table's units; the pipeline writes it over the row of the
/// estimate it started from (all of it when the fit succeeded, only the status otherwise).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmitterFit {
    /// Reference-channel x (nm).
    pub x_nm: f64,
    /// Reference-channel y (nm).
    pub y_nm: f64,
    /// z (nm, as reported: the calibration's z minus [`FrameData::z_offset_nm`]).
    pub z_nm: f64,
    /// Photons of the emitter (both channels).
    pub intensity: f64,
    /// Mean background (e⁻/px) of the channels.
    pub offset: f64,
    /// Goodness of fit (the deviance for a likelihood fit).
    pub chi2: f64,
    /// Standard error of x (nm).
    pub uncertainty_x_nm: f64,
    /// Standard error of y (nm).
    pub uncertainty_y_nm: f64,
    /// Standard error of z (nm).
    pub uncertainty_z_nm: f64,
    /// How the fit ended: converged or at the iteration limit = a result; otherwise it failed.
    pub status: FitStatus,
    /// The fit's model check failed (the model does not explain the data).
    pub flagged: bool,
}

/// One row of a frame's result: estimate `estimate` (the index into the frame's estimates of
/// [`FrameFitter::begin`], then those of the accepted [`FrameFitter::add`] calls in order) with the fits
/// `fits` written over it, first to last.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowFit {
    /// The estimate the row starts from.
    pub estimate: usize,
    /// Fits written over it, in order (none: the estimate as it is).
    pub fits: [Option<EmitterFit>; 2],
}

/// Counts of a frame's fitting step (the pipeline adds them to its frame statistics).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FitCounts {
    /// Estimates rejected because their widths did not match the calibration (and nothing else saved them).
    pub rejected_shape: usize,
    /// Rows rejected because their significance was too low.
    pub rejected_significance: usize,
    /// Neighbour-aware refits done, and skipped because the neighbours could not move the fit.
    pub neighbour_refits: [usize; 2],
    /// Candidates of residual detection kept.
    pub residual_kept: usize,
    /// Rows with a goodness-of-fit z-score (the dataset-level model check), its sum and sum of squares.
    pub gof: (usize, f64, f64),
    /// Rows with a PSF-scale score, its sum and sum of squares.
    pub shape: (usize, f64, f64),
}

/// A fitter's per-thread buffers, of the fitter's own type (made by [`FrameFitter::scratch`]).
pub struct FitterScratch(Box<dyn Any + Send>);

impl FitterScratch {
    /// Buffers `t` (a unit struct or `()` allocates nothing).
    pub fn new<T: Any + Send>(t: T) -> Self {
        Self(Box::new(t))
    }

    /// The buffers as a `T`.
    ///
    /// # Panics
    /// If they are not a `T` (a scratch made by another fitter: a bug of the caller).
    pub fn get<T: Any>(&mut self) -> &mut T {
        self.0
            .downcast_mut()
            .expect("the fitter's own scratch (FrameFitter::scratch)")
    }

    /// The buffers as a `T`, read only.
    ///
    /// # Panics
    /// As [`Self::get`].
    pub fn get_ref<T: Any>(&self) -> &T {
        self.0
            .downcast_ref()
            .expect("the fitter's own scratch (FrameFitter::scratch)")
    }
}

impl std::fmt::Debug for FitterScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FitterScratch")
    }
}

/// A fitter of the localisation pipeline (module docs): immutable and shared by the worker threads, each
/// with its own [`FitterScratch`]. Allocation-free per frame once the scratch has grown.
pub trait FrameFitter: Send + Sync {
    /// Per-thread buffers.
    fn scratch(&self) -> FitterScratch;

    /// Whether a joint pair whose Gaussian fits failed still gets an estimate (from its detections' positions
    /// and the calibrated widths): the fitter judges the rows by its own fits.
    fn takes_unfitted(&self) -> bool {
        false
    }

    /// Whether the fitter keeps a model of the frame's fitted emitters ([`Self::frame_model`]), so that
    /// residual detection can search what it leaves.
    fn models_frame(&self) -> bool {
        false
    }

    /// Start a frame with its estimates (`width_ok[i]`: estimate `i`'s Gaussian widths match the calibration
    /// at its depth); `residual`: [`Self::add`] calls will follow (keep the frame model).
    fn begin(
        &self,
        data: &FrameData,
        estimates: &[Localization],
        width_ok: &[bool],
        residual: bool,
        s: &mut FitterScratch,
        counts: &mut FitCounts,
    );

    /// The model of the frame's fitted emitters after [`Self::begin`] (per channel region, row-major, e⁻,
    /// no background), `None` without one.
    fn frame_model<'s>(&self, s: &'s FitterScratch) -> Option<&'s [Vec<f32>; 2]> {
        let _ = s;
        None
    }

    /// Offer one more emitter, a residual-detection candidate's estimate, fitted with the others' model
    /// known; true when it becomes a row (the next estimate index).
    fn add(&self, data: &FrameData, estimate: &Localization, s: &mut FitterScratch) -> bool {
        let _ = (data, estimate, s);
        false
    }

    /// End the frame: the rows to write, in order, into `out` (cleared first).
    fn finish(
        &self,
        data: &FrameData,
        out: &mut Vec<RowFit>,
        s: &mut FitterScratch,
        counts: &mut FitCounts,
    );

    /// Drop the frame after [`Self::begin`] without [`Self::finish`] (the pipeline failed in between).
    fn abandon(&self, data: &FrameData, s: &mut FitterScratch) {
        let _ = (data, s);
    }
}
