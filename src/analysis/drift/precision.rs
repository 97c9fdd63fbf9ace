//! The drift estimate's own precision, from the data: the localisations are split into two independent
//! halves by alternating stripes in x (stripes at least 1 µm wide, wider than a structure, so the two
//! halves share no emitter), the drift is estimated on each half with the same settings, and the rms of the
//! difference of the two trajectories (mean offset removed) is halved: each half has half the data, so its
//! variance is twice that of the full estimate, and the difference of two halves has four times it.

use super::estimate::Cloud;
use super::{residual_rms_nm, Drift, DriftError};

/// Per-axis precision (nm) of an estimator `run` applied to `cloud`, by split halves.
pub(super) fn split_half(
    cloud: &Cloud,
    run: impl Fn(&Cloud) -> Result<Drift, DriftError> + Sync,
) -> Result<[f64; 3], DriftError> {
    let (lo, hi) = cloud
        .pos
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p[0]), b.max(p[0]))
        });
    let width = ((hi - lo) / 16.0).max(1000.0);
    let stripe = |i: usize| (((cloud.pos[i][0] - lo) / width).floor() as i64) % 2 == 0;
    let a = cloud.subset(stripe);
    let b = cloud.subset(|i| !stripe(i));
    if a.len() < cloud.len() / 5 || b.len() < cloud.len() / 5 {
        return Err(DriftError::TooSparse(
            "the field is too small to split into two independent halves for the precision estimate"
                .into(),
        ));
    }
    let (da, db) = rayon::join(|| run(&a), || run(&b));
    let r = residual_rms_nm(&da?, &db?);
    Ok([
        r[0] / 2.0,
        r[1] / 2.0,
        if cloud.use_z { r[2] / 2.0 } else { 0.0 },
    ])
}
