//! The Gaussian method of the pipeline ([`GaussianEstimate`]): the elliptical-Gaussian estimate is the
//! result (thesis), and a pair whose fitted widths do not match the calibration at its depth is rejected as
//! an artefact or overlapping emitters (thesis §2.6.2).

use crate::io::table::Localization;
use crate::localize::fit::{FitCounts, FitterScratch, FrameData, FrameFitter, RowFit};

/// The Gaussian method: each estimate stands as it is, when its widths pass the width test.
#[derive(Debug, Clone, Copy, Default)]
pub struct GaussianEstimate;

/// The estimates kept in the current frame (indices).
#[derive(Debug, Default)]
struct Kept(Vec<usize>);

impl FrameFitter for GaussianEstimate {
    fn scratch(&self) -> FitterScratch {
        FitterScratch::new(Kept::default())
    }

    fn begin(
        &self,
        _data: &FrameData,
        estimates: &[Localization],
        width_ok: &[bool],
        _residual: bool,
        s: &mut FitterScratch,
        counts: &mut FitCounts,
    ) {
        let kept = &mut s.get::<Kept>().0;
        kept.clear();
        for i in 0..estimates.len() {
            if width_ok[i] {
                kept.push(i);
            } else {
                counts.rejected_shape += 1;
            }
        }
    }

    fn finish(
        &self,
        _data: &FrameData,
        out: &mut Vec<RowFit>,
        s: &mut FitterScratch,
        _counts: &mut FitCounts,
    ) {
        out.clear();
        out.extend(s.get::<Kept>().0.iter().map(|&estimate| RowFit {
            estimate,
            fits: [None, None],
        }));
    }
}
