//! Counts of a frame and of a run ([`FrameStats`]), and the dataset-level check of the spline PSF model
//! ([`ModelCheck`]) built from the rows' goodness-of-fit scores.

use serde::Serialize;

/// Counts of one frame (or, summed, of a run).
#[derive(Debug, Clone, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct FrameStats {
    /// Frames processed.
    pub frames: usize,
    /// Detections per channel.
    pub detections: [usize; 2],
    /// Pairs formed.
    pub pairs: usize,
    /// Unpaired detections per channel.
    pub unpaired: [usize; 2],
    /// Pairs by outcome: [converged, max-iterations, singular, out-of-window, invalid].
    pub fits_by_status: [usize; 5],
    /// Localisations written.
    pub localizations: usize,
    /// Localisations whose disparity was outside the table (z clamped).
    pub z_clamped: usize,
    /// Pairs rejected because their fitted widths did not match the calibration at their z (with the
    /// spline MLE: only pairs whose MLE failed; the others are judged by their significance).
    pub rejected_shape: usize,
    /// Spline-MLE localisations dropped because their significance was below `mle.min_llr`.
    #[serde(default)]
    pub rejected_significance: usize,
    /// Pairs added by joint detection (not among `pairs`).
    #[serde(default)]
    pub joint_pairs: usize,
    /// Joint pairs whose Gaussian fits failed, started from the joint detection's estimate instead.
    #[serde(default)]
    pub joint_unfitted: usize,
    /// Spline-MLE rows with a finite goodness-of-fit z-score `gof_z` (the dataset-level model check).
    #[serde(default)]
    pub gof_n: usize,
    /// Sum of those rows' `gof_z`.
    #[serde(default)]
    pub gof_sum: f64,
    /// Sum of their `gof_z²`.
    #[serde(default)]
    pub gof_sum_sq: f64,
    /// Those rows with a finite PSF-scale score `shape_z` ([`crate::localize::fit::spline_mle::MleFit::shape_z`]).
    #[serde(default)]
    pub shape_n: usize,
    /// Sum of their `shape_z`.
    #[serde(default)]
    pub shape_sum: f64,
    /// Sum of their `shape_z²`.
    #[serde(default)]
    pub shape_sum_sq: f64,
    /// Spline-MLE neighbour-aware refits done, and skipped because the neighbours' counts in the windows
    /// could not move the fit.
    #[serde(default)]
    pub neighbour_refits: [usize; 2],
    /// Candidates of residual detection fitted, and those kept (significant, fitting well).
    #[serde(default)]
    pub residual: [usize; 2],
}

/// The `status` column's codes and their meaning (module docs), as the tables' JSON metadata lists them.
pub fn status_codes_json() -> serde_json::Value {
    use crate::io::table::RowStatus;
    let emitted = [
        RowStatus::Converged,
        RowStatus::MaxIterations,
        RowStatus::ZClamped,
        RowStatus::OutsideMap,
        RowStatus::ModelFlag,
        RowStatus::MleFailed,
    ];
    serde_json::Value::Object(
        emitted
            .into_iter()
            .map(|s| (s.code().to_string(), s.description().into()))
            .collect(),
    )
}

/// Dataset-level check of the spline PSF model: per-localisation goodness of fit is limited by each spot's
/// shot noise, but a model error (optics or calibration not matching the data) shifts the *mean* of the
/// deviance z-scores `gof_z`, which are ≈ N(0, 1) when the model is right; `t` is that mean in units of its
/// standard error. The mean also carries the calibration's own imperfection (PSF tails beyond the spline
/// window, neighbours in a crowded stack), so it is a relative measure: compare data against a reference
/// acquisition with the same calibration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ModelCheck {
    /// Spline-MLE localisations with a goodness-of-fit z-score.
    pub localizations: usize,
    /// Mean `gof_z` (dimensionless; ≈ 0 when the PSF model is right).
    pub mean_gof_z: f64,
    /// Standard deviation of `gof_z` (≈ 1 when the model is right).
    pub sd_gof_z: f64,
    /// `mean / (sd / √n)`: the mean's significance.
    pub t: f64,
    /// Localisations with a PSF-scale score `shape_z`.
    pub shape_localizations: usize,
    /// Mean `shape_z` (dimensionless; ≈ 0 when the PSF model is right, > 0 = spots wider than the model).
    pub mean_shape_z: f64,
    /// Standard deviation of `shape_z` (≈ 1 when the model is right).
    pub sd_shape_z: f64,
    /// `mean_shape_z / (sd_shape_z / √n)`: that mean's significance (NaN without 3 scores).
    pub shape_t: f64,
}

/// Mean score (deviance or PSF-scale z) from which [`ModelCheck::warnings`] warns: twice the spread a
/// correct model's scores have, more than a good calibration's own imperfection gives (PSF tails beyond the
/// spline window, a few neighbours: a mean of about +1), so the PSF model, not the photons, limits the
/// precision.
pub const MODEL_WARN_MEAN_Z: f64 = 2.0;
/// Significance (`t`) a mean must also reach for [`ModelCheck::warnings`] to warn (not a fluctuation of a
/// few spots).
pub const MODEL_WARN_T: f64 = 5.0;

impl ModelCheck {
    /// What the check says to a user, one sentence each with what to do: empty when the calibrated PSF
    /// explains the data (mean goodness-of-fit z below [`MODEL_WARN_MEAN_Z`] or not significant at
    /// [`MODEL_WARN_T`], and likewise the PSF-scale z in either direction).
    pub fn warnings(&self) -> Vec<String> {
        let mut out = Vec::new();
        if self.mean_gof_z >= MODEL_WARN_MEAN_Z && self.t >= MODEL_WARN_T {
            out.push(format!(
                "the calibrated PSF does not explain these spots (mean goodness-of-fit z {:+.2} over {} \
                 localisations, t = {:.1}; ≈ 0 when it does): precision and z are worse than the reported \
                 uncertainties. Calibrate with a bead stack taken on this instrument with these optics and \
                 focus offsets (check the calibration's warnings and map error with `ckm calibration show`), \
                 or compare with --method gaussian; rows whose own fit fails the test have status 7",
                self.mean_gof_z, self.localizations, self.t
            ));
        }
        if self.shape_localizations >= 3
            && self.mean_shape_z.abs() >= MODEL_WARN_MEAN_Z
            && self.shape_t.abs() >= MODEL_WARN_T
        {
            let (how, why) = if self.mean_shape_z > 0.0 {
                (
                    "wider",
                    "defocus beyond the calibrated range, sample-induced aberration or a calibration from other optics",
                )
            } else {
                (
                    "narrower",
                    "a calibration PSF blurred by drift or vibration during the bead stack, or other optics",
                )
            };
            out.push(format!(
                "spots are {how} than the calibrated PSF (mean PSF-scale z {:+.2}, t = {:.1}), as from {why}: \
                 recalibrate on this instrument, or restrict the analysis to rows with status 0",
                self.mean_shape_z, self.shape_t
            ));
        }
        out
    }
}

/// Mean, standard deviation and `mean / (sd / √n)` of `n` values from their sum and sum of squares
/// (NaN for fewer than 3 values).
fn mean_sd_t(n: usize, sum: f64, sum_sq: f64) -> (f64, f64, f64) {
    if n < 3 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let nf = n as f64;
    let mean = sum / nf;
    let sd = ((sum_sq - nf * mean * mean) / (nf - 1.0)).max(0.0).sqrt();
    let t = if sd > 0.0 {
        mean / (sd / nf.sqrt())
    } else {
        0.0
    };
    (mean, sd, t)
}

impl FrameStats {
    /// Add another frame's counts.
    pub fn add(&mut self, o: &FrameStats) {
        self.frames += o.frames;
        for c in 0..2 {
            self.detections[c] += o.detections[c];
            self.unpaired[c] += o.unpaired[c];
        }
        self.pairs += o.pairs;
        self.joint_pairs += o.joint_pairs;
        self.joint_unfitted += o.joint_unfitted;
        for i in 0..5 {
            self.fits_by_status[i] += o.fits_by_status[i];
        }
        self.localizations += o.localizations;
        self.z_clamped += o.z_clamped;
        self.rejected_shape += o.rejected_shape;
        self.rejected_significance += o.rejected_significance;
        self.neighbour_refits[0] += o.neighbour_refits[0];
        self.neighbour_refits[1] += o.neighbour_refits[1];
        self.residual[0] += o.residual[0];
        self.residual[1] += o.residual[1];
        self.gof_n += o.gof_n;
        self.gof_sum += o.gof_sum;
        self.gof_sum_sq += o.gof_sum_sq;
        self.shape_n += o.shape_n;
        self.shape_sum += o.shape_sum;
        self.shape_sum_sq += o.shape_sum_sq;
    }

    /// Add the counts of a frame's fitting step.
    pub fn add_fit_counts(&mut self, c: &crate::localize::fit::FitCounts) {
        self.rejected_shape += c.rejected_shape;
        self.rejected_significance += c.rejected_significance;
        self.neighbour_refits[0] += c.neighbour_refits[0];
        self.neighbour_refits[1] += c.neighbour_refits[1];
        self.residual[1] += c.residual_kept;
        self.gof_n += c.gof.0;
        self.gof_sum += c.gof.1;
        self.gof_sum_sq += c.gof.2;
        self.shape_n += c.shape.0;
        self.shape_sum += c.shape.1;
        self.shape_sum_sq += c.shape.2;
    }

    /// The dataset-level model check of the spline-MLE rows, `None` without at least 3 of them.
    pub fn model_check(&self) -> Option<ModelCheck> {
        if self.gof_n < 3 {
            return None;
        }
        let (mean, sd, t) = mean_sd_t(self.gof_n, self.gof_sum, self.gof_sum_sq);
        let (ms, ss, ts) = mean_sd_t(self.shape_n, self.shape_sum, self.shape_sum_sq);
        Some(ModelCheck {
            localizations: self.gof_n,
            mean_gof_z: mean,
            sd_gof_z: sd,
            t,
            shape_localizations: self.shape_n,
            mean_shape_z: ms,
            sd_shape_z: ss,
            shape_t: ts,
        })
    }
}
