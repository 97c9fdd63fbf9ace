//! Stage-drift correction of localisation tables in 3D, from the localisations themselves or from fiducials.
//!
//! The drift is a per-frame displacement `d(t) = (dx, dy, dz)` in nm, relative to frame 0 (`d(0) = 0`);
//! a corrected position is `measured − d(frame)`. Files, one per job:
//!
//! - `simulate.rs`: [`simulate`], a table-level simulator with ground truth (3D binding-site structures,
//!   DNA-PAINT-like blinking, anisotropic per-localisation uncertainties, linear + sinusoidal drift);
//! - `grid.rs`: the fixed-radius neighbour search (uniform cell hash; tolerant of repeated coordinates);
//! - `rcc.rs`: the bootstrap, redundant cross-correlation of a few coarse segments from the histogram of
//!   pair displacements (no image, memory linear in the number of localisations);
//! - `estimate.rs`: [`estimate`], `--method auto`: bootstrap, then iterative maximisation of the
//!   precision-weighted 3D overlap of each segment with the rest of the drift-corrected point set, with the
//!   segment lengths for x, y and for z chosen from the data;
//! - `refine.rs`: that maximisation, with the neighbour search reused across iterations;
//! - `precision.rs`: the drift's own precision per axis from two independent halves of the data;
//! - `fiducial.rs`: drift from emitters present in most frames;
//! - `file.rs`: `drift.csv` (`frame,dx_nm,dy_nm,dz_nm`) and Picasso's `_drift.txt`;
//! - `score.rs`: [`merge_scores`], a blink merge against the simulator's truth.

mod estimate;
mod fiducial;
mod file;
mod grid;
mod precision;
mod rcc;
mod refine;
mod score;
mod simulate;

#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};

use crate::io::table::Localization;

pub use estimate::{estimate, DriftChoices, DriftEstimate, DriftMethod, DriftParams};
pub use fiducial::{fiducial_drift, FiducialParams};
pub use file::{parse_drift_csv, picasso_drift_txt, write_drift_csv, DRIFT_CSV_HEADER};
pub use score::{merge_scores, MergeScores};
pub use simulate::{simulate, DriftTruth, SimParams, SimTable};

/// Errors of drift estimation and correction.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DriftError {
    /// The table has no localisations.
    #[error("the table has no localisations")]
    Empty,
    /// All localisations are in one frame: there is no drift to estimate.
    #[error("all localisations are in one frame ({0}, 0-based): drift needs a movie")]
    OneFrame(u32),
    /// A position is NaN or infinite.
    #[error("row {row} (1-based): {column} is not a finite number; remove or fix such rows first")]
    NonFinite {
        /// 1-based row number.
        row: usize,
        /// Column name.
        column: &'static str,
    },
    /// The data cannot support a drift estimate (too few localisations, or too few repeated emitters).
    #[error("too sparse to estimate drift: {0}")]
    TooSparse(String),
    /// No emitter is present in enough frames for the fiducial method.
    #[error("fiducial drift: {0}")]
    NoFiducials(String),
    /// A drift file is malformed (bad header, gaps, non-finite values).
    #[error("drift file: {0}")]
    File(String),
    /// A localisation's frame lies beyond the drift trajectory.
    #[error(
        "row {row} (1-based): frame {frame} (0-based) is beyond the drift's {n_frames} frames"
    )]
    FrameOutOfRange {
        /// 1-based row number.
        row: usize,
        /// 0-based frame.
        frame: u32,
        /// Frames in the drift trajectory.
        n_frames: usize,
    },
    /// A parameter is out of range.
    #[error("parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// A drift trajectory: one displacement per frame (nm), frame 0 first, relative to frame 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Drift {
    /// x drift per frame (nm).
    pub dx_nm: Vec<f64>,
    /// y drift per frame (nm).
    pub dy_nm: Vec<f64>,
    /// z drift per frame (nm).
    pub dz_nm: Vec<f64>,
}

impl Drift {
    /// A zero drift over `n_frames` frames.
    pub fn zeros(n_frames: usize) -> Self {
        Self {
            dx_nm: vec![0.0; n_frames],
            dy_nm: vec![0.0; n_frames],
            dz_nm: vec![0.0; n_frames],
        }
    }

    /// Number of frames.
    pub fn n_frames(&self) -> usize {
        self.dx_nm.len()
    }

    /// The displacement of 0-based `frame` (nm).
    pub fn at(&self, frame: usize) -> [f64; 3] {
        [self.dx_nm[frame], self.dy_nm[frame], self.dz_nm[frame]]
    }

    /// Subtracts the displacement of frame 0 from every frame, so that `d(0) = 0`.
    pub fn anchor_first(&mut self) {
        for v in [&mut self.dx_nm, &mut self.dy_nm, &mut self.dz_nm] {
            if let Some(&v0) = v.first() {
                v.iter_mut().for_each(|x| *x -= v0);
            }
        }
    }

    /// Range (max − min) per axis (nm).
    pub fn range_nm(&self) -> [f64; 3] {
        let r = |v: &[f64]| {
            let (lo, hi) = v
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                    (a.min(x), b.max(x))
                });
            if v.is_empty() {
                0.0
            } else {
                hi - lo
            }
        };
        [r(&self.dx_nm), r(&self.dy_nm), r(&self.dz_nm)]
    }
}

/// Root-mean-square difference per axis between two trajectories of the same length after removing the
/// mean offset (nm): the residual of an estimate against the truth.
pub fn residual_rms_nm(a: &Drift, b: &Drift) -> [f64; 3] {
    let rms = |u: &[f64], v: &[f64]| {
        let n = u.len().min(v.len());
        if n == 0 {
            return f64::NAN;
        }
        let mean = (0..n).map(|i| u[i] - v[i]).sum::<f64>() / n as f64;
        ((0..n).map(|i| (u[i] - v[i] - mean).powi(2)).sum::<f64>() / n as f64).sqrt()
    };
    [
        rms(&a.dx_nm, &b.dx_nm),
        rms(&a.dy_nm, &b.dy_nm),
        rms(&a.dz_nm, &b.dz_nm),
    ]
}

/// Checks that every row has finite x, y and z, and that the table spans at least two frames; returns the
/// number of frames of the movie (largest 0-based frame + 1).
pub fn check_rows(rows: &[Localization]) -> Result<usize, DriftError> {
    let first = rows.first().ok_or(DriftError::Empty)?;
    let (mut lo, mut hi) = (first.frame, first.frame);
    for (i, r) in rows.iter().enumerate() {
        for (v, column) in [(r.x_nm, "x"), (r.y_nm, "y"), (r.z_nm, "z")] {
            if !v.is_finite() {
                return Err(DriftError::NonFinite { row: i + 1, column });
            }
        }
        lo = lo.min(r.frame);
        hi = hi.max(r.frame);
    }
    if lo == hi {
        return Err(DriftError::OneFrame(lo));
    }
    Ok(hi as usize + 1)
}

/// Corrects `rows` in place: `x −= dx(frame)`, `y −= dy(frame)`, `z −= dz(frame)`.
///
/// # Errors
/// [`DriftError::FrameOutOfRange`] if a row's frame is beyond the trajectory (nothing is changed then).
pub fn apply(rows: &mut [Localization], drift: &Drift) -> Result<(), DriftError> {
    let n = drift.n_frames();
    if let Some((i, r)) = rows.iter().enumerate().find(|(_, r)| r.frame as usize >= n) {
        return Err(DriftError::FrameOutOfRange {
            row: i + 1,
            frame: r.frame,
            n_frames: n,
        });
    }
    for r in rows.iter_mut() {
        let d = drift.at(r.frame as usize);
        r.x_nm -= d[0];
        r.y_nm -= d[1];
        r.z_nm -= d[2];
    }
    Ok(())
}
