//! Fiducial drift: emitters present in most frames (beads) are tracked through the movie and the drift is
//! their precision-weighted mean displacement.
//!
//! Tracks are linked frame to frame against each track's last position ([`crate::analysis::merge::link`]
//! with `to_last`, lateral distance `max_distance_nm`, `max_gap_frames` dark frames allowed); a track
//! present in at least `min_presence` of the frames is a fiducial. With `p_f(t)` the position of fiducial f
//! in frame t and `c_f` its drift-free position, alternating
//! `c_f = mean_t (p_f(t) − d(t))` and `d(t) = Σ_f w_f(t) (p_f(t) − c_f) / Σ_f w_f(t)` (weights 1/σ² per axis)
//! converges in a few rounds. Frames without any fiducial are interpolated. The precision per axis is the
//! rms over frames of `1/√Σ_f w_f(t)`.

use serde::{Deserialize, Serialize};

use super::estimate::{curve, DriftChoices, DriftEstimate, DriftMethod};
use super::{check_rows, Drift, DriftError};
use crate::analysis::merge::{link, MergeParams};
use crate::io::table::Localization;

/// Parameters of the fiducial method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FiducialParams {
    /// Largest lateral step of a fiducial between two of its localisations (nm).
    pub max_distance_nm: f64,
    /// Dark frames allowed inside a fiducial's track.
    pub max_gap_frames: u32,
    /// Fraction of the frames a track must be present in to count as a fiducial.
    pub min_presence: f64,
}

impl Default for FiducialParams {
    fn default() -> Self {
        Self {
            max_distance_nm: 200.0,
            max_gap_frames: 10,
            min_presence: 0.5,
        }
    }
}

/// Drift from fiducials (module docs).
///
/// # Errors
/// [`DriftError::NoFiducials`] when no track is present in enough frames; table errors as
/// [`super::check_rows`].
pub fn fiducial_drift(
    rows: &[Localization],
    p: &FiducialParams,
) -> Result<DriftEstimate, DriftError> {
    let n_frames = check_rows(rows)?;
    if !(p.min_presence > 0.0 && p.min_presence <= 1.0) {
        return Err(DriftError::InvalidParameter {
            name: "min_presence",
            reason: format!("must be in (0, 1], got {}", p.min_presence),
        });
    }
    let lp = MergeParams {
        max_distance_nm: Some(p.max_distance_nm),
        max_gap_frames: p.max_gap_frames,
        to_last: true,
    };
    let (event_of, n_events) =
        link(rows, &lp).map_err(|e| DriftError::NoFiducials(e.to_string()))?;
    let mut count = vec![0usize; n_events];
    for &e in &event_of {
        count[e as usize] += 1;
    }
    let need = (p.min_presence * n_frames as f64).ceil() as usize;
    let mut fid_index = vec![usize::MAX; n_events];
    let mut n_fid = 0;
    for (e, &c) in count.iter().enumerate() {
        if c >= need.max(2) {
            fid_index[e] = n_fid;
            n_fid += 1;
        }
    }
    if n_fid == 0 {
        return Err(DriftError::NoFiducials(format!(
            "no emitter is present in {:.0} % of the {n_frames} frames (longest track: {} frames)",
            100.0 * p.min_presence,
            count.iter().max().copied().unwrap_or(0)
        )));
    }
    let use_z = rows.iter().any(|r| r.z_nm != rows[0].z_nm);
    // (fiducial, frame, position, weight) of every fiducial localisation.
    let obs: Vec<(usize, usize, [f64; 3], [f64; 3])> = rows
        .iter()
        .zip(&event_of)
        .filter(|(_, &e)| fid_index[e as usize] != usize::MAX)
        .map(|(r, &e)| {
            let l = [r.uncertainty_x_nm, r.uncertainty_y_nm, r.uncertainty_xy_nm]
                .into_iter()
                .find(|v| v.is_finite() && *v > 0.0);
            let w = |s: Option<f64>| s.map_or(1.0, |s| 1.0 / (s * s));
            let sz = Some(r.uncertainty_z_nm).filter(|v| v.is_finite() && *v > 0.0);
            (
                fid_index[e as usize],
                r.frame as usize,
                [r.x_nm, r.y_nm, r.z_nm],
                [w(l), w(l), w(sz)],
            )
        })
        .collect();
    let mut d = vec![[0.0f64; 3]; n_frames];
    let mut present = vec![false; n_frames];
    let mut wsum = vec![[0.0f64; 3]; n_frames];
    let mut c = vec![[0.0f64; 3]; n_fid];
    for _ in 0..6 {
        let mut cw = vec![[0.0f64; 3]; n_fid];
        let mut cs = vec![[0.0f64; 3]; n_fid];
        for &(f, t, pos, w) in &obs {
            for a in 0..3 {
                cw[f][a] += w[a];
                cs[f][a] += w[a] * (pos[a] - d[t][a]);
            }
        }
        for f in 0..n_fid {
            c[f] = std::array::from_fn(|a| cs[f][a] / cw[f][a]);
        }
        let mut ds = vec![[0.0f64; 3]; n_frames];
        wsum = vec![[0.0f64; 3]; n_frames];
        for &(f, t, pos, w) in &obs {
            present[t] = true;
            for a in 0..3 {
                wsum[t][a] += w[a];
                ds[t][a] += w[a] * (pos[a] - c[f][a]);
            }
        }
        for t in 0..n_frames {
            if present[t] {
                d[t] = std::array::from_fn(|a| ds[t][a] / wsum[t][a]);
            }
        }
    }
    let frames: Vec<f64> = (0..n_frames)
        .filter(|&t| present[t])
        .map(|t| t as f64)
        .collect();
    let axis = |a: usize| -> Vec<f64> {
        let nodes: Vec<f64> = (0..n_frames)
            .filter(|&t| present[t])
            .map(|t| d[t][a])
            .collect();
        let mut v = curve(&frames, &nodes, n_frames);
        // Present frames keep their own value (the curve passes through them; this avoids rounding).
        for t in 0..n_frames {
            if present[t] {
                v[t] = d[t][a];
            }
        }
        v
    };
    let mut drift = Drift {
        dx_nm: axis(0),
        dy_nm: axis(1),
        dz_nm: if use_z { axis(2) } else { vec![0.0; n_frames] },
    };
    drift.anchor_first();
    let n_present = frames.len().max(1) as f64;
    let precision: [f64; 3] = std::array::from_fn(|a| {
        if a == 2 && !use_z {
            return 0.0;
        }
        ((0..n_frames)
            .filter(|&t| present[t])
            .map(|t| 1.0 / wsum[t][a])
            .sum::<f64>()
            / n_present)
            .sqrt()
    });
    let mut warnings = Vec::new();
    if frames.len() < n_frames {
        warnings.push(format!(
            "{} of {n_frames} frames have no fiducial: their drift is interpolated",
            n_frames - frames.len()
        ));
    }
    Ok(DriftEstimate {
        drift,
        method: DriftMethod::Fiducial,
        precision_nm: precision,
        choices: DriftChoices {
            n_used: obs.len(),
            n_excluded: rows.len() - obs.len(),
            n_frames,
            localizations_per_frame: rows.len() as f64 / n_frames as f64,
            z_estimated: use_z,
            fiducials: n_fid,
            ..DriftChoices::default()
        },
        warnings,
    })
}
